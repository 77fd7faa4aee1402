"""Virtual SocketCAN-style bus with bit-exact frame timing, its python-can interface, emulated
AK80-9 and sensor nodes, and the fmpy co-simulation master.

Knows FMUs only through fmpy. Importing this package must stay cheap: a controller imports the
protocol codec from here without pulling in the emulator.
"""

from . import compiled as _compiled

_compiled.install()     # the compiled build of the per-frame modules (can_emulator.compiled)
