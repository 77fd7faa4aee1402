"""The paper's controllers (m03_ctrl.control: paper_pd, virtual_leg) and the Sec. 3 estimator
(m03_ctrl.estimator), checked against hand-computed numbers and, in one short co-simulation of
the M03 FMU with the 3 kg payload (the controller in its own process), against the FMU's true
cable stretch; the same run feeds ``m03 report`` (tests/test_report.py uses its own synthetic
runs)."""
from __future__ import annotations

import csv
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from m03_ctrl.config import load_config
from m03_ctrl.control import (JointMap, PaperPdController, RobotState, VirtualLegController,
                              squat_task, virtual_leg_gains)
from m03_ctrl.estimator import CableSpec, JointErrorEstimator
from m03_plant.params import default_path, load_params

ROOT = Path(__file__).resolve().parents[1]
M03 = load_params(default_path("m03"))
CFG = load_config("m03")


def _controller(cls, K, D):
    jm = JointMap(CFG.motors)
    task = squat_task(CFG.squat, {m.joint: m.kind for m in CFG.motors})
    return cls(jm, task, CFG.gains["squat"], CFG, K=K, D=D), jm


def _state(jm, q_joint, tau, dq_motor=None, pitch=0.0):
    """A RobotState whose motors sit at the motor angles of ``q_joint`` plus the cable stretch
    the torques ``tau`` (motor order) put on the strands (what a standing robot reports)."""
    m = jm.to_motor(q_joint)
    r_m = CFG.cables.motor_pulley_radius
    k_m = {kind: 2 * CFG.cables.EA / CFG.cables.length[kind] * r_m ** 2 for kind in ("knee", "ankle")}
    m = [mi + (t / k_m[mo.kind] if mo.kind in k_m else 0.0) for mi, t, mo in zip(m, tau, CFG.motors)]
    dm = dq_motor or [0.0] * len(m)
    return RobotState(m, dm, list(tau), jm.to_joint(m), jm.to_joint_rate(dm), {},
                      {"pitch": pitch, "pitch_rate": 0.0})


def test_cable_copy_matches_the_plant():
    c = CFG.cables
    assert c.motor_pulley_radius == M03.value("motor_pulley_radius")
    assert c.EA == M03.value("cable_EA")
    assert c.pretension == M03.value("cable_pretension")
    assert c.length == {"knee": M03.value("knee_cable_length"), "ankle": M03.value("ankle_cable_length")}
    assert CFG.paper.leg_length == M03.value("thigh_length") == M03.value("shank_length")
    assert CFG.paper.knee_ref == M03.value("stand_knee_angle")


def test_hookes_law_on_the_pretensioned_pair_by_hand():
    """Knee loop: k = 1.05e5 / 0.17 = 6.176e5 N/m per strand, r_m = 12 mm, r_j = 36 mm, T0 = 300 N.
    1 N*m at the motor: F = 83.33 N < 2 T0, both taut: s = F / 2k = 6.746e-5 m, e1 = s / r_j =
    1.874e-3 rad. 9 N*m: F = 750 N > 600 N, one strand slack: s = (750 - 300) / k = 7.286e-4 m."""
    c = CableSpec(0.012, 0.036, 1.05e5 / 0.17, 300.0)
    assert c.stretch(1.0) == pytest.approx(83.3333 / (2 * 617647.06), rel=1e-5)
    assert c.elastic_error(1.0) == pytest.approx(1.8739e-3, rel=1e-4)
    assert c.stretch(9.0) == pytest.approx(450.0 / 617647.06, rel=1e-6)
    assert c.stretch(-9.0) == -c.stretch(9.0)
    # continuous at the slack limit (|F| = 2 T0 = 600 N, tau = 7.2 N*m)
    assert c.stretch(7.2 + 1e-9) == pytest.approx(c.stretch(7.2 - 1e-9), abs=1e-12)
    assert c.joint_stiffness() == pytest.approx(2 * 617647.06 * 0.036 ** 2)


def test_virtual_leg_gains_by_hand():
    """Eq. (22) with l = 0.25 m, j_kt = -1.0, j_kc = -0.9 rad: W = -0.25 sin(-0.5) = 0.1198564,
    W' = -0.25 sin(-0.45) = 0.1087414; K_l = 7.0e4 N/m, D_l = 2.3e3 N*s/m ->
    K_l W^2 = 1005.58 N*m/rad, D_l W W' = 29.9767 N*m*s/rad."""
    k, d = virtual_leg_gains(7.0e4, 2.3e3, 0.25, -1.0, -0.9)
    assert k == pytest.approx(7.0e4 * 0.1198564 ** 2, rel=1e-6)
    assert k == pytest.approx(1005.58, rel=1e-5)
    assert d == pytest.approx(2.3e3 * 0.1198564 * 0.1087414, rel=1e-6)
    assert d == pytest.approx(29.9767, rel=1e-4)
    # eq. (21) before the small-angle step: tau = W [K_l (l_v - l'_v)] with l_v = 2 l cos(-j/2);
    # for a small error the linearised law agrees to second order
    l, jt, jc = 0.25, -1.0, -1.0 + 1e-3
    exact = 7.0e4 * (-l * math.sin(jt / 2)) * (2 * l * math.cos(-jt / 2) - 2 * l * math.cos(-jc / 2))
    assert k_lin(7.0e4, l, jt) * (jt - jc) == pytest.approx(exact, rel=2e-3)


def k_lin(K, l, jt):
    return virtual_leg_gains(K, 0.0, l, jt, jt)[0]


def test_the_paper_gains_in_si_and_cases_equal_at_the_ready_pose():
    """One paper unit of K_k = 270 N*m/rad at the joint; K_l's unit 270 / W_ref^2 N/m with
    W_ref = -0.25 sin(-0.25) = 0.061850 m: at the ready knee (-0.5 rad) Case 3 = Case 1."""
    pd, _ = _controller(PaperPdController, 2, 2)
    vl, _ = _controller(VirtualLegController, 2, 2)
    assert pd.K_si == 540.0 and pd.D_si == 9.0
    w_ref = 0.25 * math.sin(0.25)
    assert vl.K_si == pytest.approx(540.0 / w_ref ** 2)
    assert vl.knee_gains(-0.5, -0.5) == pytest.approx(pd.knee_gains(-0.5, -0.5))
    # at the squat's -1.0 rad: x (sin 0.5 / sin 0.25)^2 = 3.75
    ratio = (math.sin(0.5) / math.sin(0.25)) ** 2
    assert vl.knee_gains(-1.0, -1.0)[0] == pytest.approx(540.0 * ratio)
    assert pd.knee_gains(-1.0, -1.0)[0] == 540.0


def test_virtual_leg_command_is_eq_22_through_the_mit_law():
    """The knee command (kp, kd, p_des, v_des) through the motor's law
    tau_m = kp (p_des - m) + kd (v_des - dm) gives, at the joint (x 3), eq. (22):
    K_l W^2 (e_k1 + e_k2) - D_l W W' dj_kc, with e_k1 from Hooke's law and j_kc = m/3 - e_k1."""
    vl, jm = _controller(VirtualLegController, 1, 1)
    q = {"hip_l": 0.4, "knee_l": -0.8, "ankle_l": 0.4, "hip_r": 0.4, "knee_r": -0.8, "ankle_r": 0.4}
    tau = [0.5, 2.0, 1.0, 0.5, 2.0, 1.0]
    st = _state(jm, q, tau, dq_motor=[0.0, -0.6, 0.0, 0.0, -0.6, 0.0])
    vl.start(0.0, st)
    # a target 0.02 rad deeper than the knee: evaluate the law at a reference we set
    vl.task.reference = lambda t: {j: ((q[j] - 0.02) if j.startswith("knee") else q[j], 0.0, 0.0)
                                   for j in q}
    out = vl.compute(0.1, st)
    i = 1                                                   # knee_l
    c = out.commands[i]
    m, dm = st.motor_q[i], st.motor_dq[i]
    tau_m = c.kp * (c.p_des - m) + c.kd * (c.v_des - dm)
    e1 = tau[i] / (0.012 * 2 * 1.05e5 / 0.17 * 0.036)
    j_kc = m / 3 - e1
    j_kt = q["knee_l"] - 0.02
    assert j_kc == pytest.approx(q["knee_l"], abs=1e-12)       # the estimate recovers the joint
    K_l, D_l = 270.0 / (0.25 * math.sin(0.25)) ** 2, 4.5 / (0.25 * math.sin(0.25)) ** 2
    W, Wc = -0.25 * math.sin(j_kt / 2), -0.25 * math.sin(j_kc / 2)
    e_k2 = j_kt - m / 3
    expected = K_l * W * W * (e1 + e_k2) - D_l * W * Wc * (dm / 3)
    assert 3 * tau_m == pytest.approx(expected, rel=1e-9)
    assert out.estimates["knee_l.e_k1"] == pytest.approx(e1)
    assert out.estimates["knee_l.e_k2"] == pytest.approx(e_k2)
    assert c.v_des == 0.0 and c.t_ff == 0.0
    # the ankle's target uses the knee's estimated angle: no knee stiffness through its cable
    a = out.commands[2]
    assert a.p_des == pytest.approx(3 * (q["ankle_l"] + j_kc) + 3 * out.estimates["ankle_l.e_a1"])


def test_balance_moves_the_hips_against_the_torso_pitch():
    """Feet flat: pitch = -(hip + knee + ankle); a torso leaning back (+pitch) is brought
    upright by flexing the hips (+): hip p_des rises by kp * e (+ the integral)."""
    pd, jm = _controller(PaperPdController, 2, 2)
    q = {"hip_l": 0.25, "knee_l": -0.5, "ankle_l": 0.25, "hip_r": 0.25, "knee_r": -0.5, "ankle_r": 0.25}
    st0 = _state(jm, q, [0.0] * 6, pitch=0.0)
    pd.start(0.0, st0)
    p0 = pd.compute(0.005, st0).commands[0].p_des
    st1 = _state(jm, q, [0.0] * 6, pitch=0.01)
    p1 = pd.compute(0.010, st1).commands[0].p_des
    assert p1 - p0 == pytest.approx(CFG.balance.kp * 0.01 + CFG.balance.ki * 0.01 * 0.005, rel=1e-6)


# --- one short co-simulation: the estimator against the FMU's truth ----------------------------

@pytest.fixture(scope="module")
def short_run(fmu_files, tmp_path_factory):
    """Case 3 with the 3 kg payload for 1.6 s (1 s standing, 0.6 s of the descent), run as the
    experiment list says (m03_ctrl.experiments.run -> m03 cosim, the controller in its own
    process)."""
    out = tmp_path_factory.mktemp("squat")
    r = subprocess.run([sys.executable, "-m", "m03_ctrl.experiments.run",
                        str(ROOT / "m03_ctrl/experiments/squat.toml"), "--out", str(out),
                        "--only", "case3_payload", "--duration", "1.6",
                        "--fmu", str(fmu_files["m03_fmi3"])],
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    return out


def _load(run):
    cols = json.loads((run / "signals.columns.json").read_text())
    data = np.load(run / "signals.npy")
    sig = {c: data[:, i] for i, c in enumerate(cols)}
    with open(run / "controller.csv") as f:
        rows = list(csv.DictReader(f))
    log = {k: np.array([float(r[k]) if r[k] != "" else np.nan for r in rows])
           for k in rows[0] if k not in ("mode", "event")}
    return sig, log


def test_payload_reaches_the_fmu(short_run):
    sig, _ = _load(short_run / "case3_payload")
    assert sig["mass.total"][0] == pytest.approx(M03.value("total_mass") + 3.0)


def test_estimator_against_the_fmus_true_cable_stretch(short_run):
    """e_k1, e_a1 estimated each period from the motor torque in the MIT reply (Hooke's law)
    against the FMU's strand stretch / joint pulley radius when the reply was made: the error
    is a small part of the stretch itself (quantisation, strand damping, pulley inertia) and
    e_k1 + e_k2 equals the true joint error j_kt - j."""
    sig, log = _load(short_run / "case3_payload")
    for j, n in (("knee_l", "e_k1"), ("knee_r", "e_k1"), ("ankle_l", "e_a1"), ("ankle_r", "e_a1")):
        est = log[f"{j}.{n}_est"]
        t_reply = log["t"] - log[f"{j}.age"]
        true = np.interp(t_reply, sig["time"], sig[f"{j}.cable.elastic_error"])
        # from 50 ms on: the first replies carry the torque transients of entering motor mode,
        # partly taken by the strands' damping and the rotor's inertia, which Hooke's law omits
        ok = np.isfinite(est) & (log["t_loop"] >= 0.05)
        assert ok.sum() > 250                           # 1.6 s at 200 Hz
        err = est[ok] - true[ok]
        size = np.sqrt(np.mean(true[ok] ** 2))
        assert size > 1e-3                           # the cables do stretch (rad at the joint)
        assert np.sqrt(np.mean(err ** 2)) < 0.1 * size, (j, np.sqrt(np.mean(err ** 2)), size)
        # without the estimator (e_1 = 0) the error would be the stretch itself
    # the knee's e_k1 + e_k2 is its joint error against the encoder-free truth
    t = log["t"]
    e = log["knee_l.e_k1_est"] + log["knee_l.e_k2_est"]
    true_err = log["knee_l.q_ref"] - np.interp(t - log["knee_l.age"], sig["time"], sig["knee_l.q_joint"])
    # (from 50 ms on: the first replies carry the torque of entering motor mode, before the
    # first command, while the ready pose is taken where the joints are: e_k1 + e_k2 = 0)
    ok = np.isfinite(e) & (log["t_loop"] >= 0.05)
    assert np.max(np.abs(e[ok] - true_err[ok])) < 3e-3
    assert np.sqrt(np.mean((e[ok] - true_err[ok]) ** 2)) < 0.1 * np.sqrt(np.mean(true_err[ok] ** 2))


def test_short_run_stands_and_the_gains_follow_w_squared(short_run):
    sig, log = _load(short_run / "case3_payload")
    for c in ("foot_l.heel.fn", "foot_l.toe.fn", "foot_r.heel.fn", "foot_r.toe.fn"):
        assert np.min(sig[c][sig["time"] > 0.05]) > 1.0          # every contact stays loaded
    assert np.max(np.abs(sig["base.pitch"])) < 0.1
    # the knee motor's kp is K_l W^2 / 9 of the target at each tick
    K_l = 2 * 270.0 / (0.25 * math.sin(0.25)) ** 2
    W = -0.25 * np.sin(log["knee_l.q_ref"] / 2)
    run = np.isfinite(log["knee_l.q_ref"])
    assert log["knee_l.kp"][run] == pytest.approx(K_l * W[run] ** 2 / 9, rel=1e-9)
    s = json.loads((short_run / "case3_payload/controller.csv.summary.json").read_text())
    assert s["controller"] == {"name": "virtual_leg", "gain_k": 2.0, "gain_d": 2.0}
    assert s["compute_us"]["n"] == s["periods"] > 0


def test_report_on_a_short_real_run(short_run, tmp_path):
    from can_emulator.report import build_report
    res = build_report(short_run, tmp_path / "rep", figures=True)
    run = [r for r in res["runs"] if r["name"] == "case3_payload"][0]
    assert run["case"] == 3 and run["payload_kg"] == 3.0      # from experiment.json
    m = run["metrics"]
    # the report's estimator error is the one computed here directly
    sig, log = _load(short_run / "case3_payload")
    ests = []
    for knee in ("knee_l", "knee_r"):
        est = log[f"{knee}.e_k1_est"]
        true = np.interp(log["t"] - log[f"{knee}.age"], sig["time"], sig[f"{knee}.cable.elastic_error"])
        ok = np.isfinite(est)
        ests.append(np.sqrt(np.mean((est[ok] - true[ok]) ** 2)))
    assert m["est_err_rms"] == pytest.approx(np.mean(ests), rel=1e-9)
    verdicts = {c["claim"][:30]: c["verdict"] for c in res["claims"]}
    assert list(verdicts.values()).count("not assessed") >= 4     # one cell: no pairs, no walks
    assert (tmp_path / "rep/report.md").read_text().count("Verdict") == 6
    for f in ("fig8_knee_errors.png", "fig9_estimate.png", "fig11_knee_tracking_payload.png"):
        assert (tmp_path / "rep" / f).stat().st_size > 5000
    assert not (tmp_path / "rep/fig10_knee_tracking.png").exists()     # no run without payload


@pytest.mark.slow
def test_section5_squat_runs_and_their_report(fmu_files, tmp_path):
    """The eight runs of experiments/squat.toml (about 8 x 40 s here) and m03 report on them:
    every run ends normally with all foot contacts loaded and the torso within 0.05 rad; the
    verdicts are the ones m03_ctrl/README.md reports (correction, payload, estimator: agree;
    convergence within 1 deg: 6 of 8 runs, the two K = 1 runs with the payload 1.1 deg off)."""
    from can_emulator.report import build_report
    r = subprocess.run([sys.executable, "-m", "m03_ctrl.experiments.run",
                        str(ROOT / "m03_ctrl/experiments/squat.toml"), "--out", str(tmp_path / "runs"),
                        "--fmu", str(fmu_files["m03_fmi3"])], capture_output=True, text=True, timeout=3000)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    res = build_report(tmp_path / "runs", tmp_path / "report")
    runs = [x for x in res["runs"] if x["case"]]
    assert len(runs) == 8 and all(x["status"] == "ok" for x in runs)
    for x in runs:
        assert x["metrics"]["foot_fn_min"] > 1.0 and x["metrics"]["pitch_dev_max"] < 0.05, x
    v = [c["verdict"] for c in res["claims"]]
    assert v[:3] == ["agrees", "agrees", "agrees"]
    assert v[3] in ("agrees", "partly") and v[4:] == ["not assessed", "not assessed"]


def test_experiment_runner_derives_the_wiring_and_refuses_what_it_does_not_read(tmp_path):
    from can_emulator.wiring import load_wiring, shipped_wiring
    from m03_ctrl.experiments.run import derived_wiring, main
    text = derived_wiring(shipped_wiring("m03"), {"payload_mass": 3.0},
                          {"controller": "virtual_leg", "gain-k": 1})
    (tmp_path / "w.toml").write_text(text)
    w = load_wiring(tmp_path / "w.toml")                  # the emulator's own checks pass
    assert w.data["fmu"]["start"] == {"payload_mass": 3.0}
    assert w.data["controller"]["command"][-4:] == ["--controller", "virtual_leg", "--gain-k", "1"]
    spec = tmp_path / "s.toml"
    spec.write_text('[base]\nwiring = "m03"\n[grid]\n"start.payload_mass" = [0, 3]\n')
    assert main([str(spec), "--out", str(tmp_path / "o")]) == 2
    spec.write_text('[base]\nwiring = "m03"\n[[run]]\nname = "a"\n')
    assert main([str(spec), "--out", str(tmp_path / "o"), "--only", "b"]) == 2
    assert main([str(ROOT / "m03_ctrl/experiments/squat.toml"), "--out", str(tmp_path / "o"), "--flat"]) == 2
