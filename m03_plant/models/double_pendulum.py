"""Double pendulum (DFKI rig, design A.0): two links on two torque-driven AK80-6, fixed base.

I/O: inputs ``joint{1,2}.tau_cmd``; outputs ``joint{1,2}.q``, ``.dq``, ``.tau``."""
from __future__ import annotations

from ..builder import PlantBuilder


def assemble(pf, effects):
    b = PlantBuilder("double_pendulum", pf.description, pf, effects)
    P = b.p
    J, gr = P("rotor_inertia"), P("gear_ratio")
    b.value("link2_length")  # geometry only
    # motor 2 sits on link 1: its rotor couples to link 1's rotation (DFKI's own plant model)
    rotor2 = (J, P("rotor2_direction") * gr, P("rotor_coupling"))
    for i, parent, pos, rotor in ((1, None, (0, 0), None), (2, "link1", (0, -P("link1_length")), rotor2)):
        m, r = P(f"link{i}_mass"), P(f"link{i}_com")
        i_com = b.derived_quantity(f"link{i}_inertia_com", P(f"link{i}_inertia_joint") - m * r ** 2,
                                   "kg*m2", f"link {i} inertia about its COM = link{i}_inertia_joint"
                                   f" - link{i}_mass * link{i}_com^2 (parallel axes)", strict=False)
        b.link(f"link{i}", parent, f"joint{i}", pos, m, (0, -r), i_com, armature=J * gr ** 2,
               rotor=rotor)
    b.start_dynamics()
    for i in (1, 2):
        b.torque_motor(f"joint{i}", f"joint{i}", P("torque_limit"), f"joint {i}")
    return b, {}
