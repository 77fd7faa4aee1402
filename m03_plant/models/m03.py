"""M03, sagittal reduction: floating torso+hip, per leg hip/knee/ankle pitch, 4 cable-coupled
AK80-9 rotors, heel/toe ground contact, fall contact points (front of each knee, pelvis and
torso corners), optional payload. Conventions: m03_plant.multibody and
the notes of params/m03.toml (also in ``PlantModel.notes``).

Bodies: torso (floating base; origin on the hip axis), payload (welded to torso),
thigh_x (hip_x), shank_x (knee_x), foot_x (ankle_x), knee_x.pulley / ankle_x.pulley (motor
output pulleys on the thigh, coordinates knee_x.motor / ankle_x.motor), x in {l, r}.
"""
from __future__ import annotations

import casadi as ca

from .. import blocks
from ..builder import PlantBuilder
from ._drives import ak80_cable_drive, ak80_pulley

SIDES = ("l", "r")
MOTORS = ("hip_l", "knee_l", "ankle_l", "hip_r", "knee_r", "ankle_r")


def _leg_masses(b):
    """Per-leg rigid parts from the paper's breakdown (Sec. 2.2): (thigh, shank, foot) as
    (mass, com_x, com_z, inertia) in each link frame (origin at the proximal joint), and the
    leg's mass. Quantities derived from several parameters that must stay physical are declared
    with ``b.derived_quantity`` (checked at build and FMU initialisation)."""
    P, D = b.p, b.derived_quantity
    L1, L2 = P("thigh_length"), P("shank_length")
    misc = P("leg_misc_mass")
    f_th, f_sh = P("misc_fraction_thigh"), P("misc_fraction_shank")
    f_foot = D("misc_fraction_foot", 1 - f_th - f_sh, "1",
               "share of leg_misc_mass on the foot = 1 - misc_fraction_thigh - misc_fraction_shank",
               strict=False)
    housing = D("ak80_housing_mass", P("leg_motors_mass") / 2 - P("motor_pulley_mass"), "kg",
                "each AK80-9's mass without its output pulley = leg_motors_mass/2 - motor_pulley_mass",
                strict=False)
    z_motor = -D("thigh_motor_offset", L1 - P("motor_to_knee"), "m",
                 "knee/ankle motor axes below the hip axis = thigh_length - motor_to_knee (the "
                 "motors sit on the thigh)", strict=False)
    r_h = P("motor_housing_radius")
    thigh = blocks.combine_inertia([
        (P("thigh_structure_mass"), 0, -L1 / 2, blocks.rod_inertia(P("thigh_structure_mass"), L1)),
        (misc * f_th, 0, -L1 / 2, blocks.rod_inertia(misc * f_th, L1)),
        (2 * housing, 0, z_motor, 2 * housing * r_h ** 2 / 2),
    ])
    shank = blocks.combine_inertia([
        (P("shank_structure_mass"), 0, -L2 / 2, blocks.rod_inertia(P("shank_structure_mass"), L2)),
        (misc * f_sh, 0, 0, 0),                                           # knee pulley on the axis
    ])
    foot_len = D("foot_length", P("toe_x") - P("heel_x"), "m", "heel to toe = toe_x - heel_x")
    m_foot = P("foot_mass") + misc * f_foot                              # + ankle pulley
    foot = (m_foot, (P("toe_x") + P("heel_x")) / 2, -P("ankle_height") / 2,
            blocks.box_inertia(m_foot, foot_len, P("ankle_height")))
    for part, (m, _, _, i) in (("thigh", thigh), ("shank", shank), ("foot", foot)):
        D(f"{part}_link_mass", m, "kg", f"{part} link mass ({part} parameters + its share of "
          "leg_misc_mass" + (" + the motor housings)" if part == "thigh" else ")"), strict=False)
        D(f"{part}_link_inertia", i, "kg*m2", f"{part} link pitch inertia about its COM "
          "(composite of its parts)", strict=False)
    leg_mass = P("leg_motors_mass") + P("thigh_structure_mass") + P("shank_structure_mass") \
        + P("foot_mass") + misc
    return thigh, shank, foot, leg_mass


def body_contact(b, name, body, offset, outward):
    """A fall contact point (knee front, pelvis and torso corners): the same contact law as the
    feet, with the body_contact_* parameters. Far above the floor when standing, where the law
    gives exactly zero force (so standing dynamics do not change)."""
    P = b.p
    b.contact_point(name, body, offset, P("body_contact_stiffness"), P("body_contact_damping"),
                    P("body_contact_friction"), P("contact_slip_velocity"), outward=outward)


def assemble(pf, effects):
    b = PlantBuilder("m03", pf.description, pf, effects)
    P = b.p
    thigh, shank, foot, leg_mass = _leg_masses(b)
    L1, L2 = P("thigh_length"), P("shank_length")
    m_torso = b.derived_quantity(
        "torso_mass", P("total_mass") - 2 * leg_mass, "kg",
        "torso+hip mass = total_mass - 2 x (leg_motors_mass + thigh_structure_mass + "
        "shank_structure_mass + foot_mass + leg_misc_mass): total_mass must exceed both legs' masses")
    b.floating_base("torso", m_torso, (P("torso_com_x"), P("torso_com_z")), P("torso_inertia"))
    m_pl, a_pl = P("payload_mass"), P("payload_size")
    b.link("payload", "torso", None, (P("payload_com_x"), P("payload_com_z")), m_pl, (0, 0),
           m_pl * a_pl ** 2 / 6)
    z_motor = -(L1 - P("motor_to_knee"))          # thigh_motor_offset (checked in _leg_masses)
    for s in SIDES:
        b.link(f"thigh_{s}", "torso", f"hip_{s}", (0, 0), thigh[0], thigh[1:3], thigh[3],
               armature=P("hip_reflected_inertia"))
        b.link(f"shank_{s}", f"thigh_{s}", f"knee_{s}", (0, -L1), shank[0], shank[1:3], shank[3])
        b.link(f"foot_{s}", f"shank_{s}", f"ankle_{s}", (0, -L2), foot[0], foot[1:3], foot[3])
        for j in ("knee", "ankle"):
            ak80_pulley(b, f"{j}_{s}", f"thigh_{s}", (0, z_motor))
    b.start_dynamics()

    r_m = P("motor_pulley_radius")
    for s in SIDES:
        b.mit_motor(f"hip_{s}", f"hip_{s}", P("hip_peak_torque"), P("hip_no_load_speed"),
                    P("hip_full_torque_speed"), f"hip_{s} pitch", protocol="hip")
        ak80_cable_drive(b, f"knee_{s}", f"knee_{s}", P("knee_cable_ratio"), P("knee_cable_length"))
        # the ankle strands also wrap the knee pulley: length term coupling * r_ankle * knee angle
        r_a = P("ankle_cable_ratio") * r_m
        ak80_cable_drive(b, f"ankle_{s}", f"ankle_{s}", P("ankle_cable_ratio"), P("ankle_cable_length"),
                         route_terms=[(f"knee_{s}", P("ankle_knee_coupling") * r_a)])
        for j in ("hip", "knee", "ankle"):                      # Table 1 ranges as end stops
            c = f"{j}_{s}"
            b.joint_stop(c, P(f"{j}_range_min"), P(f"{j}_range_max"), P("joint_stop_stiffness"),
                         P("joint_stop_damping"))
        for pt, x in (("heel", P("heel_x")), ("toe", P("toe_x"))):
            b.contact_point(f"foot_{s}.{pt}", f"foot_{s}", (x, -P("ankle_height")),
                            P("contact_stiffness"), P("contact_damping"), P("contact_friction"),
                            P("contact_slip_velocity"))
        # fall contact: the front of the knee (shank frame, at the knee axis height)
        body_contact(b, f"shank_{s}.knee", f"shank_{s}", (P("knee_front_x"), 0.0), (1.0, 0.0))
    # fall contact: the torso as its rectangle's four corners (a convex body meets a flat floor
    # first at a corner): pelvis (hip motor housings) below, torso top above the hip axis
    d_t, z_top, z_pel = P("torso_half_depth"), P("torso_top_z"), P("pelvis_bottom_z")
    for pt, sx, top in (("pelvis_front", 1, False), ("pelvis_back", -1, False),
                        ("top_front", 1, True), ("top_back", -1, True)):
        body_contact(b, f"torso.{pt}", "torso", (sx * d_t, z_top if top else z_pel),
                     (float(sx), 1.0 if top else -1.0))

    # base, IMU, centre of mass
    for c, unit in (("x", "m"), ("z", "m"), ("pitch", "rad")):
        b.output(f"base.{c}", b.qc(f"base.{c}"), unit, f"torso+hip {c}")
        b.output(f"base.d{c}", b.dqc(f"base.{c}"), unit + "/s", f"rate of base.{c}")
    imu = (P("imu_x"), P("imu_z"))
    phi = b.qc("base.pitch")
    acc = b.point_acceleration("torso", imu) + ca.vertcat(0, P("gravity"))   # specific force
    c, sn = ca.cos(phi), ca.sin(phi)
    b.output("imu.pitch", phi, "rad", "IMU pitch (torso angle, + = leaning back)")
    b.output("imu.pitch_rate", b.dqc("base.pitch"), "rad/s", "IMU pitch rate")
    b.output("imu.ax", c * acc[0] + sn * acc[1], "m/s2", "accelerometer, torso-frame forward axis")
    b.output("imu.az", -sn * acc[0] + c * acc[1], "m/s2", "accelerometer, torso-frame up axis (+g at rest)")
    mtot, com = b.tree.com(b.q)
    dcom = ca.jacobian(com, b.q) @ b.dq
    for i, c_ in enumerate(("x", "z")):
        b.output(f"com.{c_}", com[i], "m", f"centre of mass {c_}")
        b.output(f"com.d{c_}", dcom[i], "m/s", f"centre of mass velocity {c_}")
    b.output("mass.total", mtot, "kg", "total mass (payload included)")

    # initial state: feet flat at the stand pose; base height and pitch from the contact statics,
    # motor angles from the cable statics (strands carry the gravity torques), at rest
    hip, knee = P("stand_hip_angle"), P("stand_knee_angle")
    pose = {}
    for s in SIDES:
        pose.update({f"hip_{s}": hip, f"knee_{s}": knee, f"ankle_{s}": -(hip + knee),
                     f"knee_{s}.motor": P("knee_cable_ratio") * knee,
                     f"ankle_{s}.motor": P("ankle_cable_ratio") * (-(hip + knee))
                     + P("ankle_cable_ratio") * P("ankle_knee_coupling") * knee})
    height = L1 * ca.cos(hip) + L2 * ca.cos(hip + knee) + P("ankle_height")
    k_c = P("contact_stiffness")
    pen = ca.if_else(k_c > 0, (P("total_mass") + m_pl) * P("gravity") / (4 * k_c), 0.0)
    pose["base.z"] = height - pen
    solve = ["base.z", "base.pitch"] + [f"{j}_{s}.motor" for s in SIDES for j in ("knee", "ankle")]
    balance = ["base.z", "base.pitch"] + [f"{j}_{s}" for s in SIDES for j in ("knee", "ankle")]
    return b, dict(initial_pose=pose, solve_for=solve, balance=balance)
