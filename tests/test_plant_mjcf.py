"""The generated MJCF is a usable MuJoCo model of the same walker (the FMU benchmark's peer):
it loads, its joints are our coordinates, the robot stands from our initial state with the
position actuators holding, and MuJoCo's own contact solver then carries the same weight."""
from __future__ import annotations

import mujoco
import numpy as np
import pytest

from m03_plant.mjcf import generate
from m03_plant.models import build
from m03_plant.simulate import simulate


@pytest.mark.parametrize("payload", [0.0, 3.0])
def test_mujoco_m03_stands_and_carries_the_weight(payload):
    plant = build("m03", {"payload_mass": payload})
    p = np.array(plant.parameter_values())
    x0 = np.array(plant.initial_state(p)).ravel()
    mm = mujoco.MjModel.from_xml_string(generate("m03", {"payload_mass": payload}, kp=40.0, kd=1.0))
    md = mujoco.MjData(mm)
    md.qpos[:] = x0[:mm.nq]
    for i in range(mm.nu):                                     # hold every motor where it is
        md.ctrl[i] = x0[mm.jnt_qposadr[mm.actuator_trnid[i, 0]]]
    for _ in range(1500):
        mujoco.mj_step(mm, md)
    assert md.qpos[plant.coordinates.index("base.z")] == pytest.approx(x0[1], abs=0.01)
    assert abs(md.qpos[plant.coordinates.index("base.pitch")]) < 0.05
    f6 = np.zeros(6)
    fz = 0.0
    for i in range(md.ncon):
        mujoco.mj_contactForce(mm, md, i, f6)
        fz += f6[0] * md.contact[i].frame[2]                   # normal component along world z
    weight = (15.6 + payload) * 9.81
    assert md.ncon == 4
    assert fz == pytest.approx(weight, rel=0.02)               # MuJoCo's contacts carry the robot
    assert mm.body_subtreemass[mm.body("torso").id] == pytest.approx(15.6 + payload, rel=1e-12)


def test_mjcf_names_and_actuators():
    mm = mujoco.MjModel.from_xml_string(generate("m03"))
    plant = build("m03")
    assert [mm.joint(i).name for i in range(mm.njnt)] == list(plant.coordinates)
    assert [mm.actuator(i).name for i in range(mm.nu)] == ["hip_l", "knee_l", "ankle_l",
                                                          "hip_r", "knee_r", "ankle_r"]
    assert mm.actuator("hip_l").forcerange[1] == 83.0 and mm.actuator("knee_l").forcerange[1] == 18.0
    assert mm.ntendon == 4
    dp = mujoco.MjModel.from_xml_string(generate("double_pendulum"))
    assert dp.nu == 2 and all(dp.geom_contype == 0) and all(dp.geom_conaffinity == 0)


# the envelope is MuJoCo-free: push the speed corners out of reach so both clamp only at the peak
NO_ENVELOPE = {"hip_no_load_speed": 1e4, "hip_full_torque_speed": 1e3,
               "ak80_no_load_speed": 1e4, "ak80_full_torque_speed": 1e3}


def _mujoco_rollout(xml, qpos, qvel, ctrl_by_name, t_end, dt, every):
    mm = mujoco.MjModel.from_xml_string(xml)
    md = mujoco.MjData(mm)
    md.qpos[:], md.qvel[:] = qpos, qvel
    for i in range(mm.nu):
        md.ctrl[i] = ctrl_by_name[mm.actuator(i).name]
    out = [md.qpos.copy()]
    for k in range(int(round(t_end / dt))):
        mujoco.mj_step(mm, md)
        if (k + 1) % every == 0:
            out.append(md.qpos.copy())
    return np.array(out), md


def test_m03_in_flight_trajectory_equals_mujoco():
    """13 DOF tumbling in the air for 0.3 s, motors tracking offset targets through the cables:
    our RK4 and MuJoCo's RK4 (tendons for the taut cable loops, position actuators for the MIT
    law with v_des = tau_ff = 0) give the same trajectory."""
    over = {"contact_stiffness": 0.0, "contact_damping": 0.0, **NO_ENVELOPE}
    plant = build("m03", over)
    std = build("m03")
    x0 = np.array(std.initial_state(std.parameter_values())).ravel()
    n = len(plant.coordinates)
    x0[plant.coordinates.index("base.z")] += 1.0
    x0[n:2 * n] = np.random.default_rng(4).uniform(-0.5, 0.5, n)
    kp, kd = 30.0, 0.8
    u = np.zeros(plant.nu)
    targets = {}
    for motor, (_, coord) in plant.motors.items():
        targets[motor] = x0[plant.coordinates.index(coord)] + 0.1
        for k, v in (("p_des", targets[motor]), ("kp", kp), ("kd", kd), ("enable", 1.0)):
            u[plant.index("inputs", f"{motor}.{k}")] = v
    res = simulate(plant, 0.3, 1e-3, inputs=u, x0=x0, substeps=10)
    xml = generate("m03", over, kp=kp, kd=kd, timestep=1e-4, integrator="RK4")
    traj, md = _mujoco_rollout(xml, x0[:n], x0[n:2 * n], targets, 0.3, 1e-4, 10)
    assert md.ncon == 0
    tensions = [res.y(f"{j}_{s}.cable.tension_{d}") for j in ("knee", "ankle") for s in "lr" for d in ("pos", "neg")]
    assert min(t.min() for t in tensions) > 0                  # taut: the tendon model is exact
    moved = np.abs(res.states[-1, :n] - x0[:n]).max()
    err = np.abs(traj - res.states[:, :n]).max()
    print(f"m03 flight vs MuJoCo RK4: max |q - q_mujoco| = {err:.2e} (motion {moved:.2f})")
    assert moved > 0.05 and err < 1e-7


def test_joint_bench_trajectory_equals_mujoco():
    bench_over = {k: v for k, v in NO_ENVELOPE.items() if k.startswith("ak80")}
    plant = build("joint_bench", bench_over)
    x0 = np.array([1.0, 2.99, 0.0, 0.0, 0.0])   # link raised, motor lagging; t_ff filter (t_ff = 0)
    u = {"knee.p_des": 3.0, "knee.kp": 20.0, "knee.kd": 0.3, "knee.enable": 1.0}
    res = simulate(plant, 0.5, 1e-3, inputs=u, x0=x0, substeps=10)
    assert min(res.y("knee.cable.tension_pos").min(), res.y("knee.cable.tension_neg").min()) > 0
    xml = generate("joint_bench", bench_over, kp=20.0, kd=0.3, timestep=1e-4, integrator="RK4")
    traj, _ = _mujoco_rollout(xml, x0[:2], x0[2:4], {"knee": 3.0}, 0.5, 1e-4, 10)
    err = np.abs(traj - res.states[:, :2]).max()
    moved = np.abs(traj[-1] - traj[0]).max()
    print(f"joint bench vs MuJoCo RK4: max |q - q_mujoco| = {err:.2e} (motion {moved:.3f})")
    assert moved > 0.01 and err < 1e-7


def test_mujoco_contacts_use_the_parameters_time_constant_and_friction():
    """MuJoCo's own contact records (what its solver uses after mixing geom and floor) carry each
    point's parameters: the soles' time constant contact_timeconst (0.01 s, not the 0.015 s of
    averaging with the floor's default 0.02 s) and contact_friction 0.8 (not the floor's 1.0);
    the same for the fall points (body_contact_friction 0.5)."""
    plant = build("m03")
    p = np.array(plant.parameter_values())
    x0 = np.array(plant.initial_state(p)).ravel()
    mm = mujoco.MjModel.from_xml_string(generate("m03", contact_timeconst=0.01))
    md = mujoco.MjData(mm)
    md.qpos[:] = x0[:mm.nq]
    md.qpos[plant.coordinates.index("base.z")] -= 0.002           # soles slightly in the floor
    mujoco.mj_forward(mm, md)
    soles = {mm.geom(f"foot_{s}.{pt}").id for s in "lr" for pt in ("heel", "toe")}
    seen = set()
    for i in range(md.ncon):
        c = md.contact[i]
        g = c.geom1 if c.geom1 in soles else c.geom2
        assert g in soles
        seen.add(g)
        assert c.solref[0] == pytest.approx(0.01, rel=1e-12)
        assert c.friction[0] == pytest.approx(0.8, rel=1e-12)
    assert seen == soles
    # the fall points: drop the robot lying on its back onto the floor plane
    md.qpos[:] = 0.0
    md.qpos[plant.coordinates.index("base.pitch")] = np.pi / 2     # torso horizontal, face up
    md.qpos[plant.coordinates.index("base.z")] = 0.0
    mujoco.mj_forward(mm, md)
    fall = [md.contact[i] for i in range(md.ncon)
            if "torso" in mm.geom(md.contact[i].geom1).name + mm.geom(md.contact[i].geom2).name]
    assert fall
    assert all(c.friction[0] == pytest.approx(0.5, rel=1e-12) for c in fall)
