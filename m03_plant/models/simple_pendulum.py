"""Simple pendulum (DFKI rig): one link on one torque-driven AK80-6, fixed base.

I/O: input ``joint1.tau_cmd``; outputs ``joint1.q``, ``joint1.dq``, ``joint1.tau``."""
from __future__ import annotations

from ..builder import PlantBuilder


def assemble(pf, effects):
    b = PlantBuilder("simple_pendulum", pf.description, pf, effects)
    P = b.p
    b.value("link1_length")  # geometry only (drawings / MJCF), the dynamics use the COM
    b.link("link1", None, "joint1", (0, 0), P("link1_mass"), (0, -P("link1_com")),
           P("link1_inertia_com"), armature=P("rotor_inertia") * P("gear_ratio") ** 2)
    b.start_dynamics()
    b.torque_motor("joint1", "joint1", P("torque_limit"), "pendulum")
    return b, {}
