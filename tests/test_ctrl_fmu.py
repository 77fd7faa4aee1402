"""The controller process against the real plant FMUs, through the co-simulation master
(`m03 cosim`: the FMU behind the emulated AK nodes and sensor nodes, ``python -m m03_ctrl`` in
its own process over the lockstep bus). Shown from the plant's own outputs (the run folder's
signals) and the controller's own log:

- the M03 biped stays standing through the squat: all four foot contact points stay loaded, the
  torso stays upright, the base goes down by the squat's kinematic depth and comes back;
- the joint bench is held at a target through its cable, where the statics of the link say;
- a knee motor that faults at 1.5 s (a fault scheduled in the master): the controller holds
  every other motor (the safe action) for safe_time, and the robot stays up meanwhile."""
from __future__ import annotations

import csv
import json
import math
import sys
from pathlib import Path

import numpy as np
import pytest

from can_emulator.cosim import CoSimulation, RunOptions, load_signals
from can_emulator.wiring import load_wiring
from m03_ctrl.config import load_config
from m03_plant.params import default_path, load_params

WIRINGS = Path(__file__).resolve().parents[1] / "can_emulator" / "wirings"


def _cosim(fmu, wiring, out, duration, ctrl_args, faults=()):
    bound = load_wiring(WIRINGS / wiring).bind(fmu_path=fmu)
    cmd = [sys.executable, "-m", "m03_ctrl", "--interface", "can_emulator", "--channel",
           bound.bus.get("channel") or "m03", *ctrl_args, "--log", str(out / "controller.csv")]
    s = CoSimulation(bound, fmu, RunOptions(out=out, duration=duration, controller=cmd,
                                            progress=False, figures=False,
                                            faults=list(faults))).run()
    with open(out / "controller.csv") as f:
        rows = list(csv.DictReader(f))
    return s, load_signals(out), rows


def _col(rows, name):
    return np.array([float(r[name]) if r[name] != "" else math.nan for r in rows])


def test_fmu_biped_stays_standing_through_the_squat(tmp_path, fmu_files):
    fmu = fmu_files.get("m03_fmi3")
    if fmu is None:
        pytest.fail("m03_fmi3.fmu was not built")
    cfg = load_config("m03")
    out = tmp_path / "squat"
    s, sig, rows = _cosim(fmu, "m03.toml", out, 5.6, ["--config", "m03", "--task", "squat"])
    assert s["status"] == "ok", s["reason"]
    ctrl = json.loads((out / "controller.csv.summary.json").read_text())
    assert ctrl["exit_code"] == 0
    assert all(m["missed"] == 0 and m["faults"] == 0 for m in ctrl["motors"].values())
    t = sig["time"]
    t0 = float(rows[0]["t"])                              # bus time of the controller's tick 0
    t_end = float(rows[-1]["t"])                          # ... and of its last tick
    assert t_end - t0 > 5.4
    run = (t >= t0) & (t <= t_end)
    z, pitch = sig["base.z"], sig["base.pitch"]
    fn = np.min([sig[f"foot_{side}.{p}.fn"] for side in "lr" for p in ("heel", "toe")], axis=0)
    assert fn[run].min() > 5.0                            # heels and toes of both feet loaded
    assert abs(pitch[run]).max() < 0.05                   # torso upright (rad)
    # base height: down by the squat's depth and back. Straight-down kinematics of the plan:
    # hip height L1 cos(hip) + L2 cos(hip + knee) from the stand pose to hip +d, knee -2d
    P = load_params(default_path("m03"))
    L1, L2, hip, knee = (P.value(k) for k in ("thigh_length", "shank_length", "stand_hip_angle",
                                               "stand_knee_angle"))
    d = cfg.squat.depth
    drop = (L1 * math.cos(hip) + L2 * math.cos(hip + knee)
            - L1 * math.cos(hip + d) - L2 * math.cos(hip + d + knee - 2 * d))
    i_bottom = int(np.argmin(abs(t - (t0 + 2.75))))        # the middle of the 0.5 s hold
    i_stand = int(np.argmin(abs(t - (t0 + 0.9))))          # standing, after settling (0.9 s)
    i_end = int(np.argmin(abs(t - t_end)))
    assert z[i_stand] - z[i_bottom] == pytest.approx(drop, abs=0.012)
    assert z[i_end] == pytest.approx(z[i_stand], abs=0.005)
    # the knee followed its plan: the joint encoder's knee angle went down 2 d and back
    kj = sig["knee_l.q_joint"]
    assert kj[i_bottom] - kj[i_stand] == pytest.approx(-2 * d, abs=0.03)


def test_joint_bench_fmu_held_at_a_target_through_its_cable(tmp_path, fmu_files):
    """The joint-bench FMU (one AK80-9, 3:1 cable, 1 kg link) behind one node with the shipped
    joint_bench config: the controller moves the joint to -0.4 rad and holds it. The joint (its
    encoder output) settles where the gravity torque of the link balances the cable-reflected
    motor stiffness: q = target - m g l sin(q) / (r^2 kp) (statics, the plant's own numbers)."""
    fmu = fmu_files.get("joint_bench_fmi3")
    if fmu is None:
        pytest.fail("joint_bench_fmi3.fmu was not built")
    cfg = load_config("joint_bench")
    m = cfg.motors[0]
    out = tmp_path / "jb"
    s, sig, rows = _cosim(fmu, "joint_bench.toml", out, 2.5,
                          ["--config", "joint_bench", "--task", "hold", "--target", "-0.4",
                           "--move-time", "0.5", "--duration", "2.4"])
    assert s["status"] == "ok", s["reason"]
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
    t = sig["time"]
    t_last = float(rows[-1]["t"])                         # the last tick (FD comes after it)
    q_end = float(sig["knee.q_joint"][t <= t_last][-1])
    # The link hangs from the joint (COM below it): gravity pulls it back towards 0, so it
    # settles 3.3 mrad short of the target; within the command's position quantum at the joint
    assert abs(q_end - target) > 0.002
    assert q_end == pytest.approx(q, abs=3 * m.ranges.p_quantum / r)
    assert _col(rows, "knee.q_ref")[-1] == pytest.approx(target)
    assert _col(rows, "knee.p_des")[-1] == pytest.approx(r * target)
    # the controller's encoder column saw the FMU's joint encoder
    assert _col(rows, "enc.knee")[-1] == pytest.approx(q_end, abs=2e-3)


def test_fmu_biped_stays_up_through_the_safe_action_after_a_knee_fault(tmp_path, fmu_files):
    """knee_l faults (over-current, scheduled in the master at 1.5 s of bus time) while
    standing: it goes limp, the controller holds every other motor where it was (the safe
    action) for safe_time, then exits motor mode. Over the safe action the robot stays up on its
    other joints."""
    fmu = fmu_files.get("m03_fmi3")
    if fmu is None:
        pytest.fail("m03_fmi3.fmu was not built")
    cfg = load_config("m03")
    out = tmp_path / "fault"
    s, sig, rows = _cosim(fmu, "m03.toml", out, 5.0, ["--config", "m03", "--duration", "5"],
                          faults=[{"at": 1.5, "motor": "knee_l", "motor_fault": "over_current"}])
    assert s["participants"]["controller"]["returncode"] == 5, s["reason"]
    assert s["participants"]["nodes"]["knee_l"]["faults"] == 1
    safe = [float(r["t"]) for r in rows if r["mode"] == "safe"]
    # the next reply carries the fault code; the tick after it acts: within two periods
    assert 1.5 < safe[0] <= 1.5 + 2 * cfg.period + 1e-9
    assert safe[-1] - safe[0] == pytest.approx(cfg.safe_time - cfg.period, abs=1e-6)
    t = sig["time"]
    z0 = float(sig["base.z"][t <= safe[0]][-1])
    during = (t >= safe[0]) & (t <= safe[-1])
    assert sig["base.z"][during].min() > z0 - 0.02                    # sinks less than 2 cm
    assert abs(sig["base.pitch"][during]).max() < 0.15                # and does not tip
