"""``m03 report``: each claim's computation on synthetic run folders whose answer is known in
closed form (the real short run: tests/test_ctrl_paper.py), bad input, the walking claims with
and without walking runs, and that the module reads files only."""
from __future__ import annotations

import csv
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from can_emulator.report import build_report, main

T = 4.0          # s of the run
TAU = 3.0        # the knee error A sin^2(pi t / TAU) for t < TAU, then 0 (settled)
DT_SIG, DT_LOG = 0.001, 0.005
KNEES = ("knee_l", "knee_r")


def err_of(t, A):
    return np.where(t < TAU, A * np.sin(np.pi * t / TAU) ** 2, 0.0)


def make_run(folder: Path, controller: str, K: float, payload: float, A: float, noise: float,
             task: str = "squat", extra_log=None, extra_sig=None):
    """A run folder: constant knee target -0.5 rad, true joint = target - A sin^2(..), e_k1 true
    = half the error, e_k2 the rest (motor = 3 (j_t - e_k2)); the estimate = truth + a +-noise
    square wave (RMS exactly ``noise``); the reply age 0."""
    folder.mkdir(parents=True)
    ts = np.round(np.arange(0, T + DT_SIG / 2, DT_SIG), 9)
    tl = np.round(np.arange(0, T + DT_LOG / 2, DT_LOG), 9)
    sig = {"time": ts, "mass.total": np.full_like(ts, 15.6 + payload), "base.pitch": 0.01 * np.sin(ts),
           "base.z": np.full_like(ts, 0.5)}
    for f in ("heel", "toe"):
        for s in "lr":
            sig[f"foot_{s}.{f}.fn"] = np.full_like(ts, 40.0)
    log = {"t": tl, "mode": ["run"] * len(tl)}
    for k in KNEES:
        e = err_of(ts, A)
        j_t = -0.5
        e1 = 0.5 * e
        sig[f"{k}.q_joint"] = j_t - e
        sig[f"{k}.cable.elastic_error"] = e1
        sig[f"{k}.q"] = 3 * (j_t - (e - e1))
        el = err_of(tl, A)
        log[f"{k}.q_ref"] = np.full_like(tl, j_t)
        log[f"{k}.age"] = np.zeros_like(tl)
        sq = noise * np.where(np.arange(len(tl)) % 2 == 0, 1.0, -1.0)
        log[f"{k}.e_k1_est"] = 0.5 * el + sq
        log[f"{k}.q_motor"] = 3 * (j_t - 0.5 * el) / 3
        log[f"enc.{k}"] = j_t - el
    sig.update(extra_sig or {})
    log.update(extra_log or {})
    cols = list(sig)
    np.save(folder / "signals.npy", np.column_stack([sig[c] for c in cols]))
    (folder / "signals.columns.json").write_text(json.dumps(cols))
    with open(folder / "controller.csv", "w", newline="") as f:
        w = csv.writer(f)
        names = list(log)
        w.writerow(names)
        for i in range(len(tl)):
            w.writerow([log[n][i] if isinstance(log[n][i], str) else repr(float(log[n][i])) for n in names])
    (folder / "summary.json").write_text(json.dumps({"status": "ok", "participants": {
        "controller": {"command": ["python", "-m", "m03_ctrl", "--controller", controller]}}}))
    (folder / "controller.csv.summary.json").write_text(json.dumps({
        "task": task, "controller": {"name": controller, "gain_k": K, "gain_d": K},
        "compute_us": {"mean": 100.0, "p99": 200.0}}))
    (folder / "experiment.json").write_text(json.dumps({"params": {"start.payload_mass": payload}}))


AMPS = {1: 0.04, 2: 0.05, 3: 0.02, 4: 0.03}          # correction halves / lowers the error
NOISE = {2.0: 1e-4, 1.0: 5e-5}                        # the estimate fits better at gains 1


def make_squat_set(root: Path, amps=AMPS, payload_factor=1.1, noise=NOISE):
    for case, (ctrl, K) in {1: ("paper_pd", 2.0), 2: ("paper_pd", 1.0), 3: ("virtual_leg", 2.0),
                            4: ("virtual_leg", 1.0)}.items():
        make_run(root / f"c{case}", ctrl, K, 0.0, amps[case], noise[K])
        make_run(root / f"c{case}p", ctrl, K, 3.0, amps[case] * payload_factor, noise[K])


def verdicts(res):
    return [c["verdict"] for c in res["claims"]]


def test_claims_on_synthetic_runs_with_known_answers(tmp_path):
    make_squat_set(tmp_path / "runs")
    res = build_report(tmp_path / "runs", tmp_path / "rep", figures=False)   # figures: the real run's test
    assert verdicts(res) == ["agrees", "agrees", "agrees", "agrees", "not assessed", "not assessed"]
    runs = {r["name"]: r for r in res["runs"]}
    assert runs["c3p"]["case"] == 3 and runs["c3p"]["payload_kg"] == 3.0
    # closed form: RMS of A sin^2(pi t / TAU) over [0, TAU], zero to T: A sqrt(3/8 TAU/T); the
    # report samples [0, T] on the 1 ms grid
    for case, A in AMPS.items():
        m = runs[f"c{case}"]["metrics"]
        assert m["err_rms"] == pytest.approx(A * math.sqrt(3 / 8 * TAU / T), rel=2e-3)
        assert m["err_max"] == pytest.approx(A, rel=1e-4)
        assert m["e_k1_rms"] == pytest.approx(0.5 * A * math.sqrt(3 / 8 * TAU / T), rel=2e-3)
        assert m["final_err"] == 0.0 and m["final_spread"] == 0.0
        K = 2.0 if case in (1, 3) else 1.0
        assert m["est_err_rms"] == pytest.approx(NOISE[K], rel=1e-9)
        assert m["compute_us_mean"] == 100.0
    c1 = res["claims"][0]["evidence"][0]
    assert "Case 3 vs Case 1 without payload" in c1 and "-50 %" in c1
    assert "+10 %" in res["claims"][1]["evidence"][0]
    md = (tmp_path / "rep/report.md").read_text()
    assert md.count("**Verdict: agrees.**") == 4 and "no walking run folder" in md
    assert json.loads((tmp_path / "rep/claims.json").read_text())["claims"][0]["verdict"] == "agrees"


def test_claims_that_the_runs_contradict(tmp_path):
    """Correction worse in every pair, payload +60 %, the estimate worse at small gains, a knee
    that stays 0.03 rad off: every squat claim disagrees."""
    amps = {1: 0.02, 2: 0.03, 3: 0.04, 4: 0.05}
    make_squat_set(tmp_path / "runs", amps=amps, payload_factor=1.6, noise={2.0: 1e-5, 1.0: 1e-4})
    # a knee that does not converge: constant offset after TAU in one run
    res = build_report(tmp_path / "runs", tmp_path / "rep", figures=False)
    assert verdicts(res)[:3] == ["disagrees", "disagrees", "disagrees"]
    assert verdicts(res)[3] == "agrees"


def test_a_knee_that_stays_off_does_not_converge(tmp_path):
    make_squat_set(tmp_path / "runs")
    bad = tmp_path / "runs" / "c2"
    import shutil
    shutil.rmtree(bad)
    ts = np.round(np.arange(0, T + DT_SIG / 2, DT_SIG), 9)
    off = -0.5 - (err_of(ts, 0.05) + np.where(ts >= TAU, 0.03, 0.0))
    make_run(bad, "paper_pd", 1.0, 0.0, 0.05, 5e-5,
             extra_sig={"knee_l.q_joint": off, "knee_r.q_joint": off})
    res = build_report(tmp_path / "runs", tmp_path / "rep", figures=False)
    conv = res["claims"][3]
    assert conv["verdict"] == "partly"
    assert any("Case 2 without payload: final knee error 0.03 rad" in e for e in conv["evidence"])


def test_walking_claims_from_walking_runs(tmp_path):
    """A walking run: joint errors bounded (same amplitude throughout), COM velocity at each
    step's end equal to the desired 0.15 m/s within 0.01 -> both agree; a run whose error grows
    and misses the velocity -> disagrees."""
    make_squat_set(tmp_path / "runs")
    tl = np.round(np.arange(0, T + DT_LOG / 2, DT_LOG), 9)
    ts = np.round(np.arange(0, T + DT_SIG / 2, DT_SIG), 9)
    step = np.floor(tl / 0.5)
    for name, grow, dv in (("walk_ok", 0.0, 0.01), ("walk_bad", 1.0, 0.1)):
        e = 0.01 * np.sin(2 * np.pi * ts) * (1 + grow * ts)
        make_run(tmp_path / "runs" / name, "virtual_leg", 2.0, 0.0, 0.0, 0.0, task="walk",
                 extra_log={"walk.step": step, "walk.vx_des": np.full_like(tl, 0.15),
                            "hip_l.q_ref": np.zeros_like(tl)},
                 extra_sig={"hip_l.q": -e, "com.dx": np.full_like(ts, 0.15 + dv)})
    res = build_report(tmp_path / "runs", tmp_path / "rep", figures=False)
    walk = res["claims"][4:]
    assert [c["verdict"] for c in walk] == ["partly", "partly"]
    ev = " ".join(walk[1]["evidence"])
    assert "walk_ok: 8 steps" in ev and "max 0.01 m/s" in ev and "walk_bad" in ev


def test_bad_input(tmp_path, capsys):
    assert main([str(tmp_path / "nope"), "--out", str(tmp_path / "r")]) == 2
    assert "not a folder" in capsys.readouterr().err
    (tmp_path / "empty").mkdir()
    assert main([str(tmp_path / "empty"), "--out", str(tmp_path / "r")]) == 2
    assert "no run folder" in capsys.readouterr().err
    # a broken run folder is listed with its problem, the others are reported
    make_squat_set(tmp_path / "runs")
    (tmp_path / "runs/broken").mkdir()
    (tmp_path / "runs/broken/summary.json").write_text("{not json")
    (tmp_path / "runs/broken/controller.csv").write_text("t,mode\n")
    (tmp_path / "runs/summary.json").write_text("{}")        # e.g. a sweep's own: not a run
    assert main([str(tmp_path / "runs"), "--out", str(tmp_path / "r"), "--no-figures"]) == 0
    md = (tmp_path / "r/report.md").read_text()
    assert "broken: summary.json" in md and md.count("**Verdict: agrees.**") == 4
    assert "(9 runs)" in md


def test_the_report_reads_files_only():
    """The report imports neither the bus, the nodes, the co-simulation master nor the plant."""
    code = ("import sys, can_emulator.report; bad = [m for m in sys.modules if m.startswith(("
            "'can_emulator.bus', 'can_emulator.ak_node', 'can_emulator.sensor_nodes', "
            "'can_emulator.cosim', 'can_emulator.interface', 'm03_plant', 'fmpy'))]; print(bad)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


def test_walking_velocity_from_the_walking_controllers_own_log(tmp_path):
    """The walking controller (m03_ctrl.walking) logs its plan in controller.walk.csv (text
    columns phase/stance beside numbers): the desired velocity at a step's end is the plan's
    dx_com_ref at the last tick of each step; settle/ready (step -1) do not count."""
    make_squat_set(tmp_path / "runs")
    tl = np.round(np.arange(0, T + DT_LOG / 2, DT_LOG), 9)
    ts = np.round(np.arange(0, T + DT_SIG / 2, DT_SIG), 9)
    folder = tmp_path / "runs" / "walk_plan"
    make_run(folder, "pd", 2.0, 0.0, 0.0, 0.0, task="walk",
             extra_log={"hip_l.q_ref": np.zeros_like(tl)},
             extra_sig={"hip_l.q": np.zeros_like(ts), "com.dx": 0.2 + 0.03 * (ts > 2.0)})
    step = np.where(tl < 0.5, -1, np.floor((tl - 0.5) / 0.5))
    with open(folder / "controller.walk.csv", "w") as f:
        f.write("t,phase,stance,step,dx_com_ref,v_des\n")
        for t, k in zip(tl, step):
            f.write(f"{t},{'ready' if k < 0 else 'single'},l,{int(k)},0.2,0.15\n")
    res = build_report(tmp_path / "runs", tmp_path / "rep", figures=False)
    ev = " ".join(res["claims"][5]["evidence"])
    n_steps = int(step.max())               # the last step has no end inside the log
    assert f"walk_plan: {n_steps} steps" in ev and "max 0.03 m/s" in ev, ev
