"""The AK80-9 cable drive of M03 (knee/ankle) and of the joint bench, on the shared blocks.

Two halves because a builder first declares bodies, then dynamics:
``ak80_pulley`` adds the motor's output pulley as a body on the motor coordinate ``<name>.motor``
(armature = reflected rotor J_rotor*GR^2; on a moving carrier also the rotor-carrier coupling
scaled by ``rotor_coupling``); ``ak80_cable_drive`` adds the MIT motor on that
coordinate, the two-strand cable loop to the joint pulley (radius = ratio * motor pulley radius,
plus optional route terms such as the ankle cable over the knee pulley), and the joint-encoder
outputs ``<name>.q_joint``/``<name>.dq_joint``.
"""
from __future__ import annotations


def ak80_pulley(b, name: str, parent: str | None, pos):
    P = b.p
    J, gr = P("ak80_rotor_inertia"), P("ak80_gear_ratio")
    b.link(f"{name}.pulley", parent, f"{name}.motor", pos, P("motor_pulley_mass"), (0, 0),
           P("motor_pulley_inertia"), armature=J * gr ** 2,
           rotor=None if parent is None else (J, P("ak80_rotor_direction") * gr, P("rotor_coupling")))


def ak80_cable_drive(b, name: str, joint: str, ratio, length, route_terms=()):
    """MIT motor + cable loop for joint ``joint``. ``route_terms``: extra (coordinate, radius)
    terms of the strand length. Returns (reported motor torque, (T_pos, T_neg))."""
    P = b.p
    r_m = P("motor_pulley_radius")
    tau = b.mit_motor(name, f"{name}.motor", P("ak80_peak_torque"), P("ak80_no_load_speed"),
                      P("ak80_full_torque_speed"), f"{name} AK80-9", protocol="ak80")
    tensions = b.cable_drive(name, f"{name}.motor", r_m, [(joint, ratio * r_m), *route_terms],
                             P("cable_pretension"), P("cable_EA") / length, P("cable_damping"))
    # the paper's elastic error e_1 = m/ratio - j (Sec. 3), with the route terms: strand stretch
    # over the joint pulley radius; = (T_pos - T_neg) / (2 k r_j) while both strands are taut
    r_j = ratio * r_m
    stretch = r_m * b.qc(f"{name}.motor") - r_j * b.qc(joint) - sum(r * b.qc(c) for c, r in route_terms)
    b.output(f"{name}.cable.elastic_error", stretch / r_j, "rad",
             f"{name} cable's elastic joint error e1 = motor/ratio - joint (- route coupling)")
    b.output(f"{name}.q_joint", b.qc(joint), "rad", f"{name} joint absolute encoder")
    b.output(f"{name}.dq_joint", b.dqc(joint), "rad/s", f"{name} joint speed")
    return tau, tensions
