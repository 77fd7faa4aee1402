"""Double pendulum (DFKI rig, design A.0): two links on two torque-driven AK80-6, fixed base.

I/O: inputs ``joint{1,2}.tau_cmd``; outputs ``joint{1,2}.q``, ``.dq``, ``.tau``."""
from __future__ import annotations

from ..builder import PlantBuilder


def assemble(pf, effects):
    b = PlantBuilder("double_pendulum", pf.description, pf, effects)
    P = b.p
    arm = P("rotor_inertia") * P("gear_ratio") ** 2
    b.value("link2_length")  # geometry only
    for i, parent, pos in ((1, None, (0, 0)), (2, "link1", (0, -P("link1_length")))):
        m, r = P(f"link{i}_mass"), P(f"link{i}_com")
        b.link(f"link{i}", parent, f"joint{i}", pos, m, (0, -r),
               P(f"link{i}_inertia_joint") - m * r ** 2, armature=arm)
    b.start_dynamics()
    for i in (1, 2):
        b.torque_motor(f"joint{i}", f"joint{i}", P("torque_limit"), f"joint {i}")
    return b, {}
