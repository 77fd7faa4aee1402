"""The emulator's compiled per-frame code (``native/m03_frame.c``), loaded through ctypes.

The exact frame length (CRC-15 and bit stuffing of every new payload) is on the bus's per-frame
path; it is computed by this small C library, the only implementation the package runs
(``can_emulator.frame_timing`` calls it); the co-simulation master's per-step FMI calls are there
too (``can_emulator.fmu_port``). ``make`` builds it with the system C compiler
(``python -m can_emulator.native build``, part of ``make setup``'s targets ``fmu``/``test``/
``demo``/``bench``, which also builds the Cython-compiled modules of
:mod:`can_emulator.compiled`); on import a missing or stale library is built on demand, and
without a C compiler the import fails naming what to install. The library goes next to its source, else into
the user's cache directory (``$XDG_CACHE_HOME/m03-native``).
"""
from __future__ import annotations

import ctypes
import sys
from pathlib import Path

from . import c_library

SOURCE = Path(__file__).with_name("native") / "m03_frame.c"
LIB_NAME = "libm03frame.so"


class NativeBuildError(ImportError):
    """The compiled library is missing and could not be built (no C compiler, or it failed)."""


def _candidates() -> list[Path]:
    return c_library.candidates(SOURCE, LIB_NAME, "m03-native")


def build(cc: str | None = None) -> Path:
    """Compile the library (next to its source, else the user's cache) and return its path."""
    cc = c_library.compiler(cc)
    if not cc:
        raise NativeBuildError("can_emulator needs its compiled frame-timing library "
                               f"({LIB_NAME}) and there is no C compiler (cc/gcc) on PATH to "
                               "build it: install one (e.g. `apt-get install gcc`), then run "
                               "`make` or `python -m can_emulator.native build`")
    return c_library.compile_library(cc, SOURCE, _candidates(), [], NativeBuildError)


def library_path() -> Path:
    """Path of the built library (built first when missing or older than its source)."""
    for lib in _candidates():
        if c_library.fresh(lib, SOURCE):
            return lib
    return build()


def _load() -> ctypes.CDLL:
    lib = ctypes.CDLL(str(library_path()))
    u8p = ctypes.c_char_p
    for name, args in (("m03_frame_bits", [ctypes.c_uint32, ctypes.c_int, ctypes.c_int,
                                           ctypes.c_int, u8p]),
                       ("m03_can_frame_bits", [u8p]),
                       ("m03_crc15", [u8p, ctypes.c_int]),
                       ("m03_stuff_bits", [u8p, ctypes.c_int])):
        fn = getattr(lib, name)
        fn.argtypes = args
        fn.restype = ctypes.c_int
    vp = ctypes.c_void_p
    for name, args in (("m03_fmu_set_inputs", [vp, vp, vp]),
                       ("m03_fmu_step_read", [vp, ctypes.c_double, ctypes.c_double, vp, vp])):
        fn = getattr(lib, name)     # (the structure and the arrays: fmu_port.py's _Native)
        fn.argtypes = args
        fn.restype = ctypes.c_int
    return lib


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv != ["build"]:
        print("usage: python -m can_emulator.native build", file=sys.stderr)
        return 2
    from . import compiled
    try:
        print(library_path())
        for path in compiled.build_all():     # the Cython-compiled modules (compiled.py)
            print(path)
    except (NativeBuildError, compiled.CompiledBuildError) as exc:
        print(f"can_emulator.native: {exc}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

LIB = _load()
frame_bits = LIB.m03_frame_bits            # (ident, ext, rtr, dlc, data) -> bits
can_frame_bits = LIB.m03_can_frame_bits    # (16-byte struct can_frame) -> bits, or < 0: invalid
crc15_bytes = LIB.m03_crc15                # (big-endian bytes, nbits) -> CRC-15
stuff_bits_bytes = LIB.m03_stuff_bits      # (big-endian bytes, nbits) -> stuff bits
fmu_set_inputs = LIB.m03_fmu_set_inputs   # (m03_fmu*, double* u, int* failed) -> status
fmu_step_read = LIB.m03_fmu_step_read     # (m03_fmu*, double t, double h, double* y, int* failed)
