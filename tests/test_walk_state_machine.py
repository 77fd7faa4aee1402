"""The walking controller's state machine (Figure 6) on a kinematic plant: the measured state is
the controller's own reference of the previous tick (ideal joints, torso upright). Transitions,
step count, footsteps, swing clearance, flat stance feet, early touchdown, back-and-forth."""
from __future__ import annotations

import math

import pytest

from m03_ctrl.config import ConfigError, load_config
from m03_ctrl.control import JointMap, RobotState
from m03_ctrl.kinematics import fk_leg
from m03_ctrl.walking import (DOUBLE, FINAL, HOLD, READY, SETTLE, SINGLE, WalkingController,
                              load_walk_config, planned_duration, velocity_profile)

CFG = load_config("m03")
JM = JointMap(CFG.motors)
WCFG = load_walk_config()
STAND = {"hip_l": 0.25, "knee_l": -0.5, "ankle_l": 0.25, "hip_r": 0.25, "knee_r": -0.5,
         "ankle_r": 0.25}


def _state(q, pitch=0.0):
    m = JM.to_motor(q)
    enc = {j: q[j] for j in ("knee_l", "ankle_l", "knee_r", "ankle_r")}
    return RobotState(m, [0.0] * 6, [0.0] * 6, JM.to_joint(m), {j: 0.0 for j in q}, enc,
                      {"pitch": pitch, "pitch_rate": 0.0})


def _walk(profile, tamper=None):
    ctl = WalkingController(JM, WCFG, profile, 0.005)
    q = dict(STAND)
    ctl.start(0.0, _state(q))
    phases, trace = [], []
    k = 0
    while k * 0.005 < planned_duration(WCFG, len(profile)):
        t = k * 0.005
        meas = dict(q)
        if tamper:
            tamper(ctl, t, meas)
        out = ctl.compute(t, _state(meas))
        if not phases or phases[-1] != ctl.phase:
            phases.append(ctl.phase)
        trace.append((t, ctl.phase, ctl.stance, dict(out.q_ref), ctl._hip_x_ref))
        q = out.q_ref
        k += 1
    return ctl, phases, trace


def test_transitions_steps_and_footsteps_of_a_forward_walk():
    n, v = 6, 0.15
    ctl, phases, trace = _walk(velocity_profile(v, n, False))
    assert phases == [SETTLE, READY] + [DOUBLE, SINGLE] * n + [FINAL, HOLD]
    assert ctl.steps_done == n
    td = [e for e in ctl.events if e[1].startswith("touchdown")]
    assert len(td) == n and all("planned time" in e[1] for e in td)
    # steps converge to v T; the last foot ends ahead by about n v T
    T = WCFG.gait["t_ds"] + WCFG.gait["t_ss"]
    feet = sorted(ctl.foot_x.values())
    assert feet[1] == pytest.approx(n * v * T, abs=0.03)
    geo, h = WCFG.geo, WCFG.gait["hip_height"]
    clear = 0.0
    for t, phase, stance, q, hip_x in trace:
        if phase in (DOUBLE, SINGLE, FINAL):
            legs = {s: (q[f"hip_{s}"], q[f"knee_{s}"], q[f"ankle_{s}"]) for s in "lr"}
            _, _, ax, az, fa = fk_leg(geo, 0.0, *legs[stance])
            assert fa == pytest.approx(0.0, abs=1e-9)           # stance foot flat
            assert az == pytest.approx(-(h - geo.ankle_height), abs=1e-9)
            if phase == SINGLE:
                sw = "l" if stance == "r" else "r"
                _, _, _, z_sw, _ = fk_leg(geo, 0.0, *legs[sw])
                clear = max(clear, z_sw + (h - geo.ankle_height))
    assert WCFG.gait["clearance"] * 0.8 < clear < WCFG.gait["clearance"] * 1.5


def test_early_touchdown_ends_the_swing_when_the_sole_reaches_the_floor():
    t_ss = WCFG.gait["t_ss"]
    hit = {}

    def tamper(ctl, t, meas):
        # during the first swing, from 70 % on, the measured swing knee straightens 0.2 rad:
        # the estimated sole goes through the floor
        if ctl.phase == SINGLE and ctl.steps_done == 0 and t - ctl._phase_t >= 0.7 * t_ss:
            hit.setdefault("t", t)
            meas["knee_l"] += 0.2
            meas["ankle_l"] -= 0.2
    ctl, phases, _ = _walk(velocity_profile(0.15, 2, False), tamper)
    first = [e for e in ctl.events if e[1].startswith("touchdown")][0]
    assert "early" in first[1]
    lift = [e[0] for e in ctl.events if "lift l" in e[1]][0]
    assert hit["t"] <= first[0] <= hit["t"] + 0.03 < lift + t_ss     # well before planned
    assert ctl.steps_done == 2


def test_back_and_forth_profile_turns_around():
    prof = velocity_profile(0.15, 8, True)
    assert prof == [0.15] * 4 + [-0.15] * 4
    ctl, phases, trace = _walk(prof)
    assert ctl.steps_done == 8 and phases[-1] == HOLD
    xs = [hx for *_, hx in trace]
    assert max(xs) > xs[0] + 0.2 and xs[-1] < max(xs) - 0.2     # out and back
    with pytest.raises(ValueError):
        velocity_profile(0.15, 0, False)


def test_the_walking_controller_needs_the_biped_joints():
    bench = load_config("joint_bench")
    with pytest.raises(ConfigError, match="walking needs the joints"):
        WalkingController(JointMap(bench.motors), WCFG, [0.1], 0.005)


def test_walk_command_line_errors_exit_2_before_the_bus(tmp_path):
    import subprocess
    import sys
    bad = tmp_path / "walk.toml"
    bad.write_text(open(WCFG.path).read().replace("t_ss = 0.4", "t_ss = -1"))
    cases = [(["--task", "squat", "--back-and-forth"], "apply to --task walk only"),
             (["--task", "walk", "--velocity", "2"], "--velocity must be within"),
             (["--task", "walk", "--steps", "0"], "--steps at least 1"),
             (["--task", "walk", "--walk-config", str(bad)], "gait.t_ss = -1")]
    for args, msg in cases:
        # a channel nobody serves: the error must come before the bus is opened
        r = subprocess.run([sys.executable, "-m", "m03_ctrl", "--interface", "virtual",
                            "--channel", "walk-test", *args], capture_output=True, text=True,
                           timeout=60)
        assert r.returncode == 2, (args, r.stderr)
        assert msg in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr
