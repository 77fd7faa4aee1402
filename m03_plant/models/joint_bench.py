"""Cable joint bench: one AK80-9 on a fixed frame drives one 3:1 cable joint carrying a link.

Coordinates: ``knee`` (joint) and ``knee.motor`` (motor output shaft); I/O as M03's knee."""
from __future__ import annotations

from ..builder import PlantBuilder
from ._drives import ak80_cable_drive, ak80_pulley


def assemble(pf, effects):
    b = PlantBuilder("joint_bench", pf.description, pf, effects)
    P = b.p
    # joint axis at the origin; motor axis knee_cable_length above it, on the fixed frame
    b.link("link", None, "knee", (0, 0), P("link_mass"), (0, -P("link_com")), P("link_inertia_com"))
    ak80_pulley(b, "knee", None, (0, P("knee_cable_length")))
    b.start_dynamics()
    ak80_cable_drive(b, "knee", "knee", P("knee_cable_ratio"), P("knee_cable_length"))
    q0 = P("initial_joint_angle")
    return b, dict(initial_pose={"knee": q0, "knee.motor": P("knee_cable_ratio") * q0},
                   solve_for=["knee.motor"], balance=["knee"])
