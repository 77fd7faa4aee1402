"""The controller process keeps the real plant standing through the squat: the M03 FMU (fmpy,
in this test process) behind six emulated AK nodes and the sensor nodes, stepped at 1 ms in the
node runner's thread (a stand-in for the co-simulation master), ``python -m m03_ctrl`` in its
own process over the lockstep bus. Shown from the plant's own outputs: all four foot contact
points stay loaded, the torso stays upright, the base goes down by the squat's kinematic depth
and comes back."""
from __future__ import annotations

import math

import pytest
from ctrl_fmu_plant import RECORD, FmuMotorPlant, FmuStepper, fmu_sensor_nodes
from ctrl_harness import lockstep_bus, run_controller

from can_emulator.ak_node import AkNode, AkNodeConfig
from can_emulator.sensor_nodes import JointEncoderNode
from m03_ctrl.config import load_config
from m03_plant.params import default_path, load_params


def test_fmu_biped_stays_standing_through_the_squat(tmp_path, fmu_files):
    fmu = fmu_files.get("m03_fmi3")
    if fmu is None:
        pytest.fail("m03_fmi3.fmu was not built")
    cfg = load_config("m03")
    st = FmuStepper(fmu)
    nodes = [AkNode(AkNodeConfig(motor_id=m.can_id, ranges=m.ranges), FmuMotorPlant(st, m.name))
             for m in cfg.motors]
    try:
        with lockstep_bus() as srv:
            run = run_controller(srv, nodes, ["--task", "squat"], tmp_path / "fmu.csv",
                                 fmu_sensor_nodes(st))
    finally:
        st.close()
    assert run.code == 0, run.err
    assert all(m["missed"] == 0 and m["faults"] == 0 for m in run.summary["motors"].values())
    col = {n: i + 1 for i, n in enumerate(RECORD)}
    t_end = run.col("t")[-1] - st.t_first                 # FMU time of the last control tick
    tr = [x for x in st.trace if x[0] <= t_end]
    assert tr[-1][0] > 5.4
    z = [x[col["base.z"]] for x in tr]
    pitch = [x[col["base.pitch"]] for x in tr]
    fn = [min(x[col[f"foot_{s}.{p}.fn"]] for s in "lr" for p in ("heel", "toe")) for x in tr]
    assert min(fn) > 5.0                                   # heels and toes of both feet loaded
    assert max(abs(p) for p in pitch) < 0.05               # torso upright (rad)
    # base height: down by the squat's depth and back. Straight-down kinematics of the plan:
    # hip height L1 cos(hip) + L2 cos(hip + knee) from the stand pose to hip +d, knee -2d
    P = load_params(default_path("m03"))
    L1, L2, hip, knee = (P.value(k) for k in ("thigh_length", "shank_length", "stand_hip_angle",
                                               "stand_knee_angle"))
    d = cfg.squat.depth
    drop = (L1 * math.cos(hip) + L2 * math.cos(hip + knee)
            - L1 * math.cos(hip + d) - L2 * math.cos(hip + d + knee - 2 * d))
    i_bottom = min(range(len(tr)), key=lambda i: abs(tr[i][0] - 2.75 - (tr[0][0])))
    z_stand = z[int(0.9 / 1e-3)]                           # standing, after settling (0.9 s)
    assert z_stand - z[i_bottom] == pytest.approx(drop, abs=0.012)
    assert z[-1] == pytest.approx(z_stand, abs=0.005)
    # the knee followed its plan: the joint encoder's knee angle went down 2 d and back
    kj = [x[col["knee_l.q_joint"]] for x in tr]
    assert kj[i_bottom] - kj[int(0.9 / 1e-3)] == pytest.approx(-2 * d, abs=0.03)


def test_joint_bench_fmu_held_at_a_target_through_its_cable(tmp_path, fmu_files):
    """The joint-bench FMU (one AK80-9, 3:1 cable, 1 kg link) behind one node with the shipped
    joint_bench config: the controller moves the joint to -0.4 rad and holds it. The joint (its
    encoder output) settles where the gravity torque of the link balances the cable-reflected
    motor stiffness: q = target - m g l sin(q) / (r^2 kp) (statics, the plant's own numbers)."""
    fmu = fmu_files.get("joint_bench_fmi3")
    if fmu is None:
        pytest.fail("joint_bench_fmi3.fmu was not built")
    cfg = load_config("joint_bench")
    st = FmuStepper(fmu, record=("knee.q_joint", "knee.q", "knee.cable.tension_pos",
                                 "knee.cable.tension_neg"))
    m = cfg.motors[0]

    def encoder(t):
        st.advance_to(t)
        return st.get(["knee.q_joint"])[0]
    nodes = [AkNode(AkNodeConfig(motor_id=m.can_id, ranges=m.ranges), FmuMotorPlant(st, m.name))]
    try:
        with lockstep_bus() as srv:
            run = run_controller(srv, nodes, ["--config", "joint_bench", "--task", "hold",
                                              "--target", "-0.4", "--move-time", "0.5",
                                              "--duration", "2.5"], tmp_path / "jb.csv",
                                 [JointEncoderNode("knee_l", encoder)])     # frame 0x110
    finally:
        st.close()
    assert run.code == 0, run.err
    P = load_params(default_path("joint_bench"))
    kp = cfg.gains["hold"]["knee"].kp
    r, mass, l_com, g, ea, length, r_m = (P.value(k) for k in (
        "knee_cable_ratio", "link_mass", "link_com", "gravity", "cable_EA", "knee_cable_length",
        "motor_pulley_radius"))
    # joint stiffness: the motor's kp through the r:1 cable (r^2 kp) in series with the two
    # pretensioned strands (each EA/L at the joint pulley radius r r_m)
    k_joint = 1.0 / (1.0 / (r * r * kp) + 1.0 / (2 * ea / length * (r * r_m) ** 2))
    target = -0.4
    q = target
    for _ in range(50):                                   # fixed point of the statics
        q = target - mass * g * l_com * math.sin(q) / k_joint
    t_end = run.col("t")[-1] - st.t_first                 # the last tick (FD comes after it)
    q_end = [x for x in st.trace if x[0] <= t_end][-1][1]
    # The link hangs from the joint (COM below it): gravity pulls it back towards 0, so it
    # settles 3.3 mrad short of the target; within the command's position quantum at the joint
    assert abs(q_end - target) > 0.002
    assert q_end == pytest.approx(q, abs=3 * m.ranges.p_quantum / r)
    assert run.col("knee.q_ref")[-1] == pytest.approx(target)
    assert run.col("knee.p_des")[-1] == pytest.approx(r * target)
    # the controller's encoder column saw the FMU's joint encoder
    assert run.col("enc.knee")[-1] == pytest.approx(q_end, abs=2e-3)


def test_fmu_biped_stays_up_through_the_safe_action_after_a_knee_fault(tmp_path, fmu_files):
    """knee_l faults (over-current) at 1.5 s while standing: it goes limp, the controller holds
    every other motor where it was (the safe action) for safe_time, then exits motor mode. Over
    the safe action the robot stays up on its other joints."""
    from ctrl_harness import At
    fmu = fmu_files.get("m03_fmi3")
    if fmu is None:
        pytest.fail("m03_fmi3.fmu was not built")
    cfg = load_config("m03")
    st = FmuStepper(fmu)
    nodes = [AkNode(AkNodeConfig(motor_id=m.can_id, ranges=m.ranges), FmuMotorPlant(st, m.name))
             for m in cfg.motors]
    fault = At(1.5, lambda now: nodes[1].inject_fault(2))
    try:
        with lockstep_bus() as srv:
            run = run_controller(srv, nodes, ["--duration", "5"], tmp_path / "f.csv",
                                 fmu_sensor_nodes(st) + [fault])
    finally:
        st.close()
    assert run.code == 5, run.err
    col = {n: i + 1 for i, n in enumerate(RECORD)}
    safe = [float(r["t"]) - st.t_first for r in run.rows if r["mode"] == "safe"]
    assert safe[-1] - safe[0] == pytest.approx(cfg.safe_time - cfg.period, abs=1e-6)
    before = [x for x in st.trace if x[0] <= safe[0]][-1]
    during = [x for x in st.trace if safe[0] <= x[0] <= safe[-1]]
    z0 = before[col["base.z"]]
    assert min(x[col["base.z"]] for x in during) > z0 - 0.02          # sinks less than 2 cm
    assert max(abs(x[col["base.pitch"]]) for x in during) < 0.15      # and does not tip
