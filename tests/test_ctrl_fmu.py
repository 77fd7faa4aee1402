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
    assert min(fn) > 10.0                                  # heels and toes of both feet loaded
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
