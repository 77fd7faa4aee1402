"""Walking kinematics (m03_ctrl/kinematics.py) and the walking config's copy of the plant:
IK against FK (round trip), the Jacobian of eq. (7) against finite differences, and the
geometry, masses, FK and COM against the plant (its parameter file and the FMU's own outputs
at poses the FMU reached under position control)."""
from __future__ import annotations

import math
import random

import pytest
from fmpy import simulate_fmu

from m03_ctrl.config import ConfigError, load_config
from m03_ctrl.control import JointMap
from m03_ctrl.kinematics import (Unreachable, com_offset, fk_leg, ik_leg, jacobian,
                                 joint_rates)
from m03_ctrl.walking import load_walk_config
from m03_plant.params import default_path, load_params

CFG = load_walk_config()
GEO, MM = CFG.geo, CFG.masses


def test_ik_round_trips_through_fk_over_the_workspace():
    rng = random.Random(9)
    n = 0
    while n < 500:
        dx, dz = rng.uniform(-0.3, 0.3), rng.uniform(-0.49, -0.15)
        pitch, foot = rng.uniform(-0.3, 0.3), rng.uniform(-0.4, 0.4)
        try:
            q = ik_leg(GEO, dx, dz, pitch, foot)
        except Unreachable:
            assert math.hypot(dx, dz) > 0.999 * (GEO.thigh + GEO.shank)
            continue
        kx, kz, ax, az, fa = fk_leg(GEO, pitch, *q)
        assert (ax, az, fa) == pytest.approx((dx, dz, foot), abs=1e-12)
        assert q[1] <= 0.0                         # knee flexed (M03's knee in front)
        assert ax * kz - az * kx >= -1e-12          # knee in front of the hip-ankle line
        n += 1


def test_fk_by_hand_at_the_stand_pose():
    # hip 0.25, knee -0.5, ankle 0.25 (m03.toml stand pose): ankle right below the hip at
    # 2 x 0.25 cos(0.25) = 0.48452 m, foot flat
    _, _, ax, az, fa = fk_leg(GEO, 0.0, 0.25, -0.5, 0.25)
    assert (ax, az, fa) == pytest.approx((0.0, -0.5 * math.cos(0.25), 0.0), abs=1e-15)
    assert ik_leg(GEO, 0.0, -0.5 * math.cos(0.25)) == pytest.approx((0.25, -0.5, 0.25), abs=1e-12)


def test_jacobian_and_eq7_joint_rates_against_finite_differences():
    q = (0.3, -0.7, 0.2)
    pitch, h = 0.05, 1e-7
    J = jacobian(GEO, pitch, *q)
    base = fk_leg(GEO, pitch, *q)
    for j in range(3):
        qp = list(q)
        qp[j] += h
        d = fk_leg(GEO, pitch, *qp)
        num = [(d[2] - base[2]) / h, (d[3] - base[3]) / h, (d[4] - base[4]) / h]
        assert [J[i][j] for i in range(3)] == pytest.approx(num, abs=1e-6)
    xdot = (0.12, -0.05, 0.3)
    dq = joint_rates(GEO, pitch, q, xdot)
    back = [sum(J[i][k] * dq[k] for k in range(3)) for i in range(3)]
    assert back == pytest.approx(xdot, abs=1e-12)
    with pytest.raises(Unreachable, match="singular"):
        joint_rates(GEO, 0.0, (0.0, 0.0, 0.0), xdot)
    with pytest.raises(Unreachable, match="outside the leg's reach"):
        ik_leg(GEO, 0.4, -0.4)


def test_walk_config_geometry_and_masses_match_the_plant_parameters():
    v = load_params(default_path("m03")).values()
    assert GEO.thigh == v["thigh_length"] and GEO.shank == v["shank_length"]
    assert GEO.ankle_height == v["ankle_height"]
    assert (GEO.heel_x, GEO.toe_x) == (v["heel_x"], v["toe_x"])
    assert MM.total == pytest.approx(v["total_mass"] + v["payload_mass"], abs=1e-3)
    leg = v["leg_motors_mass"] + v["thigh_structure_mass"] + v["shank_structure_mass"] \
        + v["foot_mass"] + v["leg_misc_mass"]
    assert MM.thigh[0] + MM.shank[0] + MM.foot[0] == pytest.approx(leg, abs=1e-9)
    assert MM.torso[2] == v["torso_com_z"] and MM.torso[1] == v["torso_com_x"]


@pytest.fixture(scope="module")
def fmu_poses(fmu_files):
    """The FMU standing at its initial pose, then pushed to a second, asymmetric pose by joint
    position commands; the FMU's own outputs at both (joint angles, base, COM, sole points)."""
    cfg = load_config("m03")
    jm = JointMap(cfg.motors)
    names = ["base.x", "base.z", "base.pitch", "com.x", "com.z"] + \
        [f"{j}_{s}.q_joint" if j != "hip" else f"hip_{s}.q" for s in "lr" for j in ("hip", "knee", "ankle")] + \
        [f"foot_{s}.{p}.{c}" for s in "lr" for p in ("heel", "toe") for c in ("x", "z")]
    target = {"hip_l": 0.35, "knee_l": -0.7, "ankle_l": 0.35, "hip_r": 0.15, "knee_r": -0.3,
              "ankle_r": 0.15}
    motor = jm.to_motor(target)
    start = {}
    for i, m in enumerate(cfg.motors):           # the motors' MIT inputs, held from t = 0
        hip = m.kind == "hip"
        start.update({f"{m.name}.p_des": motor[i], f"{m.name}.v_des": 0.0,
                      f"{m.name}.kp": 60.0 if hip else 30.0, f"{m.name}.kd": 2.0 if hip else 1.0,
                      f"{m.name}.tau_ff": 0.0, f"{m.name}.enable": True})
    res = simulate_fmu(str(fmu_files["m03_fmi3"]), start_time=0.0, stop_time=0.4, step_size=1e-3,
                       output_interval=1e-3, start_values=start, output=names)
    # the first row: the initial state (the outputs before any step); the last: after 0.4 s
    return [{n: float(res[n][0]) for n in names}, {n: float(res[n][-1]) for n in names}]


def test_fk_and_com_match_the_fmu_at_two_poses(fmu_poses):
    for o in fmu_poses:
        pitch = o["base.pitch"]
        legs = [tuple(o[f"{j}_{s}.q_joint" if j != "hip" else f"hip_{s}.q"]
                      for j in ("hip", "knee", "ankle")) for s in "lr"]
        cx, cz = com_offset(GEO, MM, pitch, legs)
        assert (o["base.x"] + cx, o["base.z"] + cz) == pytest.approx((o["com.x"], o["com.z"]),
                                                                     abs=2e-6)
        for s, q in zip("lr", legs):
            _, _, ax, az, fa = fk_leg(GEO, pitch, *q)
            for pt, px in (("heel", GEO.heel_x), ("toe", GEO.toe_x)):
                x = o["base.x"] + ax + math.cos(fa) * px + math.sin(fa) * GEO.ankle_height
                z = o["base.z"] + az + math.sin(fa) * px - math.cos(fa) * GEO.ankle_height
                assert (x, z) == pytest.approx((o[f"foot_{s}.{pt}.x"], o[f"foot_{s}.{pt}.z"]),
                                               abs=1e-9)
    # the second pose really differs (left leg deeper than right)
    assert fmu_poses[1]["knee_l.q_joint"] < fmu_poses[1]["knee_r.q_joint"] - 0.2


def test_walk_config_errors_are_one_line(tmp_path):
    good = (load_walk_config().path)
    text = open(good).read()
    cases = {
        "hip_height = 0.50": "hip_height = 0.9",
        "[masses]": "[massez]",
        "t_ss = 0.4": "t_ss = 'slow'",
        "zmp_max = 0.10": "zmp_max = 0.01",
    }
    for old, new in cases.items():
        assert old in text
        p = tmp_path / "w.toml"
        p.write_text(text.replace(old, new))
        with pytest.raises(ConfigError) as e:
            load_walk_config(p)
        assert "\n" not in str(e.value) and str(p) in str(e.value)
    p = tmp_path / "w.toml"
    p.write_text(text + "\n[extra]\nx = 1\n")
    with pytest.raises(ConfigError, match="unknown table"):
        load_walk_config(p)
    with pytest.raises(ConfigError, match="cannot read"):
        load_walk_config(tmp_path / "missing.toml")
