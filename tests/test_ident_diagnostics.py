"""Diagnostics of the residual left by the loop, the ``unexplained`` verdict, the Ljung-Box test's
no-verdict case on short held-out sets, and the loop cap's note.

Independent references: white Gaussian noise and an AR(1) process with a known autocorrelation
(the Ljung-Box p-value must call the first white and the second not); a log whose truth holds an
effect the candidate set cannot express (the structure must be found against the regressor the
effect depends on, and ``unexplained`` must be true); a log with two undeclared effects and a cap
of one (the loop must say that the cap ended it); a log with an effect outside the library (the
report's headline and `m03 ident`'s summary must say why the fit is unexplained)."""
from __future__ import annotations

import json
import tomllib

import numpy as np
import pytest
import tomli_w

from ident_cases import make_case, run_case
from m03_plant.ident import run
from m03_plant.ident.diagnostics import LB_LAGS, analyse, ljung_box

COULOMB = [("coulomb_friction", "joint1", {"fc": 0.15})]


def test_ljung_box_white_vs_correlated_vs_too_short():
    rng = np.random.default_rng(0)
    white = rng.normal(size=400)
    assert ljung_box(white)["tested"] and ljung_box(white)["p"] > 0.05
    ar = np.zeros(400)
    for k in range(1, ar.size):   # AR(1), lag-1 autocorrelation 0.7
        ar[k] = 0.7 * ar[k - 1] + rng.normal()
    lb = ljung_box(ar)
    assert lb["p"] < 1e-6 and abs(lb["acf"][0] - 0.7) < 0.1
    # too few samples: no verdict (not "white")
    short = ljung_box(white[: 3 * LB_LAGS - 1])
    assert short["tested"] is False and short["p"] is None and short["acf"] == []
    assert f"needs at least {3 * LB_LAGS}" in short["note"]
    assert ljung_box(np.zeros(100))["tested"] is False


def test_analyse_finds_structure_against_its_regressor():
    rng = np.random.default_rng(1)
    n = 3000
    t = np.arange(n) * 0.01
    v = np.sin(0.7 * t) + 0.3 * np.sin(2.3 * t)
    q = np.cos(0.4 * t)
    mask = np.zeros(n, bool)
    mask[::3] = True
    friction_left = 0.1 * np.tanh(v / 0.02) + 0.02 * rng.normal(size=n)
    d = analyse(friction_left[None], mask, t, ["tau"], {"v": v, "q": q}, 5, 0.01)["tau"]
    assert d["structured"] and d["best_regressor"] == "v" and d["best_r2"] > 0.8
    white = 0.02 * rng.normal(size=n)
    d = analyse(white[None], mask, t, ["tau"], {"v": v, "q": q}, 1, 0.01)["tau"]
    assert not d["structured"] and d["whiteness"]["tested"] and d["whiteness"]["p"] > 0.01


def test_clean_case_leaves_a_white_residual(tmp_path):
    rep = run_case(tmp_path, "simple_pendulum", COULOMB)
    assert [s["effect"] for s in rep["steps"]] == ["coulomb_friction"]
    d = rep["diagnostics"]["joint1.tau_cmd"]
    assert d["ljung_box_tested"] and d["ljung_box_p"] > 0.01, d
    # the binned r2 corrected for the residual's effective sample count (a smooth residual's bin
    # means explain (bins - 1) / n_eff of its variance by chance)
    assert not d["structured"] and d["best_r2_adjusted"] < 0.1 and d["best_r2"] < 0.25
    assert rep["unexplained"] is False
    assert rep["stopped"] == "nothing_pays"
    assert "no remaining candidate paid" in (tmp_path / "out" / "report.md").read_text()


def _restrict_candidates(mp, candidates):
    doc = tomllib.loads(mp.read_text())
    doc["fit"]["candidates"] = candidates
    mp.write_text(tomli_w.dumps(doc))


def test_effect_the_candidates_cannot_express_is_unexplained(tmp_path):
    # Coulomb friction in the data, but neither it nor a friction law that contains it is a candidate
    log, mp = make_case(tmp_path, "simple_pendulum", COULOMB)
    _restrict_candidates(mp, ["torque_offset", "position_ripple", "time_delay"])
    rep = run("simple_pendulum", log, mp, out=tmp_path / "out", figures=False)
    assert not any(s["effect"].endswith("friction") for s in rep["steps"])
    d = rep["diagnostics"]["joint1.tau_cmd"]
    # the missing friction shows against the velocity ...
    # (the rate state derived from the position or the logged velocity: the same quantity)
    assert d["structured"] and d["best_regressor"] in ("dq.joint1", "joint1.dq"), d
    assert d["r2_vs"]["dq.joint1"] > 0.25
    # ... and the report says the model does not explain the data
    assert rep["unexplained"] is True
    assert any(n.startswith("Not explained") and "structure remains in joint1.tau_cmd" in n for n in rep["notes"])
    assert any(b.startswith("structure remains in joint1.tau_cmd") for b in rep["unexplained_because"])
    assert "Unexplained: **yes** (" in (tmp_path / "out" / "report.md").read_text()


def test_short_holdout_gives_no_whiteness_verdict(tmp_path):
    # 4 s with a 0.15 s filter window: 1.2 s held out = 8 decimated samples, too few for Ljung-Box
    rep = run_case(tmp_path, "simple_pendulum", COULOMB, t_end=4.0, window_s=0.15)
    d = rep["diagnostics"]["joint1.tau_cmd"]
    assert d["ljung_box_tested"] is False and d["ljung_box_p"] is None and d["acf"] == []
    assert d["ljung_box_n"] < 3 * LB_LAGS
    assert any("Ljung-Box) gives no verdict for joint1.tau_cmd" in n for n in rep["notes"])
    md = (tmp_path / "out" / "report.md").read_text()
    assert "Ljung-Box: no verdict" in md


def test_loop_cap_is_reported(tmp_path):
    # two undeclared effects, a cap of one: the loop adds one and must say the cap ended it
    effects = COULOMB + [("torque_offset", "joint1", {"tau0": 0.25})]
    rep = run_case(tmp_path, "simple_pendulum", effects, max_steps=1)
    assert len(rep["steps"]) == 1
    assert rep["stopped"] == "max_steps" and rep["max_steps"] == 1
    assert any("stopped at its cap of max_steps = 1" in n for n in rep["notes"])
    assert "The loop stopped at its cap" in (tmp_path / "out" / "report.md").read_text()
    # uncapped, the loop finds both and stops because nothing else pays
    rep2 = run_case(tmp_path / "uncapped", "simple_pendulum", effects)
    assert {s["effect"] for s in rep2["steps"]} == {"coulomb_friction", "torque_offset"}
    assert rep2["stopped"] == "nothing_pays"


@pytest.mark.slow
def test_calibration_no_false_adds_on_effect_free_logs(tmp_path):
    """The decision rule's false-add rate on effect-free logs (simple pendulum, 12 seeds, AK
    noise): nothing added on any (README, calibration: 0 of 28 across three plants), and the
    truth model's residual is never called unexplained."""
    adds, flagged = [], []
    for seed in range(1, 13):
        rep = run_case(tmp_path / f"s{seed}", "simple_pendulum", [], seed=seed)
        adds += [(seed, s["effect"]) for s in rep["steps"]]
        flagged += [seed] if rep["unexplained"] else []
    assert adds == [] and flagged == [], (adds, flagged)


@pytest.mark.slow
def test_parameter_std_matches_the_spread_over_seeds(tmp_path):
    """The reported standard deviation of the identified Coulomb level against the spread of the
    estimates over eight noise seeds of the same case (an independent measure of it): within a
    factor of two."""
    import numpy as np

    vals, stds = [], []
    for seed in range(1, 9):
        # the truth model declared (Coulomb friction in [fit] effects, its level free), no search
        log, mp = make_case(tmp_path / f"s{seed}", "simple_pendulum", COULOMB, seed=seed)
        doc = tomllib.loads(mp.read_text())
        doc["fit"]["effects"] = [["coulomb_friction", "joint1"]]
        doc["fit"]["free"] = doc["fit"]["free"] + ["joint1.coulomb_friction.fc"]
        mp.write_text(tomli_w.dumps(doc))
        rep = run("simple_pendulum", log, mp, figures=False, max_steps=0)
        row = rep["final"]["parameters"]["joint1.coulomb_friction.fc"]
        vals.append(row["value"])
        stds.append(row["std"])
    spread = float(np.std(vals, ddof=1))
    assert 0.5 <= float(np.median(stds)) / spread <= 2.0, (vals, stds)


def test_a_column_in_degrees_declared_as_rad_is_named_not_left_to_the_effects(tmp_path):
    """Angles logged in degrees under a map that says rad: no effect can explain the error, so
    the report (and the CLI) says to check the map's units instead of only 'unexplained'."""
    import csv
    from pathlib import Path
    import json
    import math
    import subprocess
    import sys
    log, mp = make_case(tmp_path / "deg", "simple_pendulum", [], seed=3)
    rows = list(csv.reader(open(log)))
    hdr = rows[0]
    ang = [hdr.index("joint1.q"), hdr.index("joint1.dq")]
    with open(log, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(hdr)
        for r in rows[1:]:
            w.writerow([repr(math.degrees(float(v))) if i in ang else v for i, v in enumerate(r)])
    rep = run("simple_pendulum", log, mp, out=tmp_path / "out", figures=False)
    assert rep["unexplained"]
    assert rep["implausible_error"]["joint1.tau_cmd"] > 10, rep["implausible_error"]
    assert any("Check the map's [signals] units" in n for n in rep["notes"])
    # the same log as recorded (rad): nothing implausible
    log2, mp2 = make_case(tmp_path / "rad", "simple_pendulum", [], seed=3)
    rep2 = run("simple_pendulum", log2, mp2, out=tmp_path / "out2", figures=False)
    assert rep2["implausible_error"] == {}
    m03 = str(Path(sys.executable).with_name("m03"))
    cli = subprocess.run([m03, "ident", "--plant", "simple_pendulum", "--data", str(log),
                          "--columns", str(mp), "--out", str(tmp_path / "out3"), "--no-figures", "-q"],
                         capture_output=True, text=True)
    assert cli.returncode == 0, cli.stderr
    assert "warning" in json.loads(cli.stdout) and "m03 ident: warning" in cli.stderr


def _quadratic_drag_log(path):
    """A simple pendulum (the plant's documented parameters) with aerodynamic drag c|w|w, which
    is no effect of the library, in a user's own layout: time in ms, the angle in degrees,
    semicolons. 10 s at 500 Hz, RK4 at 0.2 ms, the AK noise on angle and torque."""
    m, r, i_com, i_rotor, gr, g, c = 0.676, 0.45, 0.002, 6.07e-5, 6, 9.81, 0.05
    inertia = i_com + m * r * r + i_rotor * gr * gr
    h, sub = 2e-4, 10
    t = np.arange(int(round(10.0 / h)) + 1) * h
    tau = (1.2 * np.sin(2 * np.pi * 0.7 * t) + 0.8 * np.sin(2 * np.pi * 1.9 * t + 1)
           + 0.5 * np.sin(2 * np.pi * 3.1 * t + 2))

    def f(x, u):
        return np.array([x[1], (u - m * g * r * np.sin(x[0]) - c * abs(x[1]) * x[1]) / inertia])
    x, q = np.zeros(2), np.empty(t.size)
    for k in range(t.size):
        q[k] = x[0]
        k1 = f(x, tau[k]); k2 = f(x + h / 2 * k1, tau[k]); k3 = f(x + h / 2 * k2, tau[k])
        k4 = f(x + h * k3, tau[k])
        x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    rng = np.random.default_rng(1)
    q, tau, t = q[::sub], tau[::sub], t[::sub]
    q_deg = np.degrees(q + rng.normal(0, 2e-4, q.size))
    tau_m = tau + rng.normal(0, 0.025, tau.size)
    path.write_text("t_ms;angle_deg;motor_torque\n" + "".join(
        f"{a * 1000:.3f};{b:.6f};{c_:.6f}\n" for a, b, c_ in zip(t, q_deg, tau_m)))
    return path


def test_report_headline_says_why_a_fit_is_unexplained(tmp_path, capsys):
    # an effect outside the library (quadratic drag): whatever stands in for it, the report's
    # headline gives the reasons the fit is not explained, the same as report.json's list; it
    # said "Unexplained structure left: yes" also when the only reason was a flagged parameter
    # and the diagnostics saw no structure
    log = _quadratic_drag_log(tmp_path / "mylog.csv")
    mp = tmp_path / "mymap.toml"
    mp.write_text('[time]\ncolumn = "t_ms"\nunit = "ms"\n[signals]\n'
                  '"joint1.q" = { column = "angle_deg", unit = "deg" }\n'
                  '"joint1.tau_cmd" = { column = "motor_torque", unit = "N*m" }\n'
                  '[fit]\nfree = ["link1_mass", "link1_inertia_com"]\nderive = ["dq.joint1"]\n')
    from m03_plant.ident.cli import main
    assert main(["--plant", "simple_pendulum", "--data", str(log), "--columns", str(mp),
                 "--out", str(tmp_path / "out"), "--no-figures", "-q"]) == 0
    printed = json.loads(capsys.readouterr().out)
    rep = json.loads((tmp_path / "out" / "report.json").read_text())
    assert rep["unexplained"] is True and rep["unexplained_because"]
    assert printed["unexplained_because"] == rep["unexplained_because"]     # m03 ident's summary
    md = (tmp_path / "out" / "report.md").read_text()
    assert f"Unexplained: **yes** ({'; '.join(rep['unexplained_because'])})." in md
    structured = [s for s, d in rep["diagnostics"].items() if d["structured"]]
    assert any(b.startswith("structure remains") for b in rep["unexplained_because"]) == bool(structured)
    assert "Unexplained structure left" not in md
