"""Declared priors ([fit.prior], m03_plant/ident/prior.py): a Gaussian prior fixes what the data
leave free, is reported with the data's own std and its share, never enters the held-out error,
and a prior the data contradict is flagged (prior_conflict), never hidden."""
from __future__ import annotations

import tomllib

import numpy as np
import pytest
import tomli_w

from m03_plant.ident import run
from m03_plant.ident.errors import MapError
from m03_plant.ident.synth import make_log, measure, write_map
from m03_plant.models import build
from m03_plant.simulate import simulate

from ident_cases import SP_SIGNALS

FREE = ["link1_mass", "link1_inertia_com"]
TRUTH = {"link1_mass": 0.8, "link1_inertia_com": 0.004}   # the plant's declared values: 0.676, 0.002


def _with_fit(mp, **fit):
    doc = tomllib.loads(mp.read_text())
    doc.setdefault("fit", {}).update(fit)
    mp.write_text(tomli_w.dumps(doc))
    return mp


def _free_swing_log(folder):
    """A simple pendulum swinging freely from 1.2 rad (no torque: the reported torque is the
    drive's noise about zero), 10 s at 500 Hz, AK noise. Its motion fixes only
    m·g·c / (I_com + m·c² + J_rotor·GR²): a one-parameter family of (mass, I_com) fits it equally."""
    model = build("simple_pendulum", TRUTH)
    x0 = np.array(model.initial_state(model.parameter_values())).ravel()
    x0[[v.name for v in model.states].index("q.joint1")] = 1.2
    dt = 0.002
    sim = simulate(model, 10.0, dt / 8, x0=x0, substeps=1)
    keep = slice(0, None, 8)
    rng = np.random.default_rng(5)
    outs = [v.name for v in model.outputs]
    cols = {"time": sim.time[keep]}
    for name, m in SP_SIGNALS.items():
        raw = (sim.outputs[keep][:, outs.index(name)] if name in outs
               else sim.inputs[keep][:, [v.name for v in model.inputs].index(name)])
        cols[name] = measure(np.asarray(raw, float), m, rng)
    folder.mkdir(parents=True, exist_ok=True)
    log = folder / "log.csv"
    np.savetxt(log, np.column_stack(list(cols.values())), delimiter=",", header=",".join(cols), comments="")
    mp = write_map(folder / "map.toml", model, list(cols), fit={"free": FREE, "derive": ["dq.joint1"]})
    return log, mp


def test_prior_fixes_a_scale_the_data_leave_free(tmp_path):
    log, mp = _free_swing_log(tmp_path / "swing")
    omega2 = 9.81 * TRUTH["link1_mass"] * 0.45 / (TRUTH["link1_inertia_com"] + TRUTH["link1_mass"] * 0.45 ** 2
                                                  + 6.07e-5 * 36)
    # the data alone: the scale is not determined -> flagged, never explained
    rep0 = run("simple_pendulum", log, mp, figures=False)
    P0 = rep0["baseline"]["parameters"]
    assert any("unidentifiable" in P0[n]["flags"] for n in FREE), {n: P0[n] for n in FREE}
    assert rep0["unexplained"] is True
    # the mass declared (known by weighing: 0.8 kg +- 3 %): it fixes the scale, the data the ratio
    _with_fit(mp, prior={"link1_mass": {"value": 0.8, "std": 0.024, "source": "weighed"}})
    rep = run("simple_pendulum", log, mp, figures=False)
    P = rep["baseline"]["parameters"]
    m, ic = P["link1_mass"]["value"], P["link1_inertia_com"]["value"]
    assert m == pytest.approx(0.8, rel=0.03)
    assert 9.81 * m * 0.45 / (ic + m * 0.45 ** 2 + 6.07e-5 * 36) == pytest.approx(omega2, rel=0.01)
    assert ic == pytest.approx(TRUTH["link1_inertia_com"], abs=0.003)
    q = P["link1_mass"]["prior"]
    assert q["share"] > 0.95                  # the prior, not the data, fixes the mass
    assert q["posterior_std"] <= 1.01 * 0.024 and abs(q["z"]) < 1
    assert not any(f in ("unidentifiable", "prior_conflict") for n in FREE for f in P[n]["flags"])
    assert rep["prior"]["declared"]["link1_mass"]["source"] == "weighed"
    # the held-out error is in measured-signal units and has no prior in it: the same residual
    # function of the parameters as without the prior (the null model is untouched)
    assert rep["null_holdout_rms"] == rep0["null_holdout_rms"]


def _driven_case(tmp_path, prior):
    tmp_path.mkdir(parents=True, exist_ok=True)
    info = make_log("simple_pendulum", [], 10.0, 0.002, tmp_path / "log.csv", SP_SIGNALS, seed=3, params=TRUTH)
    mp = write_map(tmp_path / "map.toml", info["model"], info["columns"],
                   fit={"free": FREE, "derive": ["dq.joint1"], "prior": prior})
    return run("simple_pendulum", tmp_path / "log.csv", mp, figures=False)


def test_a_prior_the_data_contradict_is_flagged(tmp_path):
    """A driven log fixes the mass well; a declared 0.6 ± 0.03 kg (truth 0.8) is pulled hard
    against: flagged prior_conflict, the fit not called explained; the right declaration is not
    flagged. Nothing is added for the priors' sake (no effect in the truth)."""
    wrong = _driven_case(tmp_path / "wrong", {"link1_mass": {"value": 0.6, "std": 0.03}})
    P = wrong["final"]["parameters"]["link1_mass"]
    assert "prior_conflict" in P["flags"] and abs(P["prior"]["z"]) > 3, P
    assert P["prior"]["share"] < 0.5                       # the data dominate
    assert "link1_mass" in wrong["final"]["parameter_flags"] and wrong["unexplained"] is True
    assert "**conflict**" in _md(wrong)
    right = _driven_case(tmp_path / "right", {"link1_mass": {"value": 0.8, "std": 0.03}})
    P = right["final"]["parameters"]["link1_mass"]
    assert "prior_conflict" not in P["flags"] and abs(P["prior"]["z"]) < 3
    assert P["value"] == pytest.approx(0.8, rel=0.05)
    assert wrong["steps"] == [] and right["steps"] == []


def _md(rep):
    from m03_plant.ident.report import markdown
    return markdown(rep)


@pytest.mark.parametrize("entry, msg", [
    ({"link1_mass": {"value": 0.8}}, "exactly one of std, rel_std"),
    ({"link1_mass": {"std": 0.1, "rel_std": 0.1}}, "exactly one of std, rel_std"),
    ({"link1_mass": {"std": -0.1}}, "positive finite"),
    ({"link1_mass": {"std": 0.1, "value": "heavy"}}, "finite number"),
    ({"link1_mass": {"std": 0.1, "mean": 0.8}}, "unknown key"),
    ({"no_such": {"std": 0.1}}, "not a parameter"),
    ({"link1_com": {"std": 0.1}}, "not in [fit] free"),
    ({"link1_mass": 0.8}, "expected"),
    ({"link1_mass": {"value": -0.8, "log_std": 0.5}}, "positive value"),
    ({"link1_mass": {"std": 0.1, "log_std": 0.5}}, "exactly one of"),
    ({"joint1.time_delay.T": {"std": 0.01}}, "needs an explicit value"),
])
def test_bad_prior_is_refused_naming_it(tmp_path, entry, msg):
    info = make_log("simple_pendulum", [], 1.0, 0.002, tmp_path / "log.csv", SP_SIGNALS, seed=3)
    mp = write_map(tmp_path / "map.toml", info["model"], info["columns"],
                   fit={"free": FREE, "derive": ["dq.joint1"], "prior": entry})
    with pytest.raises(MapError, match=msg.replace("[", r"\[").replace("]", r"\]")):
        run("simple_pendulum", tmp_path / "log.csv", mp, out=tmp_path / "out", figures=False)
    assert not (tmp_path / "out").exists()


def test_synthetic_cases_get_priors_only_where_declared(tmp_path):
    """The cases' maps carry no prior unless the case declares one (tests/ident_cases.py
    CASE_PRIORS): without, the report has no prior; with the careful user's priors (+-10 % masses
    and COM distances, +-20 % inertias, around the truth's values) an effect-free log still adds
    nothing and flags nothing, and a one-effect log still finds its effect."""
    from ident_cases import CASE_PRIORS, make_case, run_case

    _, mp = make_case(tmp_path / "plain", "simple_pendulum", [], seed=2)
    assert "prior" not in tomllib.loads(mp.read_text())["fit"]
    free = run_case(tmp_path / "free", "simple_pendulum", [], seed=2, prior=CASE_PRIORS["simple_pendulum"])
    assert free["steps"] == [] and free["unexplained"] is False, (free["steps"], free["final"]["parameter_flags"])
    rows = free["final"]["parameters"]
    assert {n for n in rows if rows[n].get("prior")} == set(CASE_PRIORS["simple_pendulum"])
    assert all(abs(rows[n]["prior"]["z"]) < 3 for n in CASE_PRIORS["simple_pendulum"])
    one = run_case(tmp_path / "one", "simple_pendulum", [("coulomb_friction", "joint1", {"fc": 0.15})],
                   prior=CASE_PRIORS["simple_pendulum"])
    assert [(s["effect"], s["where"]) for s in one["steps"]] == [("coulomb_friction", "joint1")]
    assert one["final"]["parameters"]["joint1.coulomb_friction.fc"]["value"] == pytest.approx(0.15, rel=0.2)


def test_a_candidate_contradicting_its_prior_is_never_added(tmp_path):
    """A log with a torque-constant saturation at 1.2 N*m; the map declares the drive's
    saturation level near 30 N*m (log-normal, a factor 2.2): the candidate's fitted level (1.3)
    conflicts with it (|z| > 3); it would pay, so it is reported — prior_conflict in its record,
    a note, refused_prior_conflict — never added, and the fit is not called explained. Declared
    loosely enough to allow it (a factor 55), it is found as without a prior."""
    from ident_cases import run_case

    eff = [("torque_constant_saturation", "joint1", {"tau_sat": 1.2})]
    name = "joint1.torque_constant_saturation.tau_sat"
    tight = run_case(tmp_path / "tight", "simple_pendulum", eff, prior={name: {"value": 30.0, "log_std": 0.8}})
    assert ("torque_constant_saturation", "joint1") not in {(s["effect"], s["where"]) for s in tight["steps"]}
    rec = [c for c in tight["candidates"] if c["effect"] == "torque_constant_saturation" and not c.get("screen", True)]
    assert rec and all(c.get("prior_conflict", {}).get(name, 0) < -3 for c in rec), rec
    assert "torque_constant_saturation@joint1" in tight["refused_prior_conflict"]
    assert tight["unexplained"] is True
    assert any("prior-data conflict" in n for n in tight["notes"])
    loose = run_case(tmp_path / "loose", "simple_pendulum", eff, prior={name: {"value": 30.0, "log_std": 4.0}})
    assert loose["steps"][0]["effect"] == "torque_constant_saturation", loose["steps"]
    assert loose["final"]["parameters"][name]["value"] == pytest.approx(1.2, rel=0.2)
    assert loose["refused_prior_conflict"] == []


def test_a_prior_that_outweighs_the_data_still_shows_its_conflict(tmp_path):
    """The blind spot of a posterior check: a 1.2 N*m saturation declared 30 N*m within a factor
    1.35 (log_std 0.3) holds the MAP at the declaration (tau_sat ~ 29.7, z ~ 0: no conflict
    visible there). The prior-data check fits the candidate with the data alone for its level:
    1.2 N*m, far from the declaration against both stds (z_data < -3), and that fit pays on
    held-out data — so it is refused as a prior-data conflict, a note says so, and the fit is not
    called explained."""
    from ident_cases import run_case

    eff = [("torque_constant_saturation", "joint1", {"tau_sat": 1.2})]
    name = "joint1.torque_constant_saturation.tau_sat"
    rep = run_case(tmp_path, "simple_pendulum", eff, prior={name: {"value": 30.0, "log_std": 0.3}})
    assert ("torque_constant_saturation", "joint1") not in {(s["effect"], s["where"]) for s in rep["steps"]}
    recs = [c for c in rep["candidates"] if c["effect"] == "torque_constant_saturation" and c.get("data_only")]
    assert recs, rep["candidates"]
    for c in recs:
        d = c["data_only"]
        assert d["parameters"][name] == pytest.approx(1.2, rel=0.1), d
        assert d["z"][name] < -3 and d["pays"] and d["conflict"], d
    # the MAP itself stays near the declaration: the posterior alone shows nothing
    held = [c for c in recs if not c.get("screen", True)]
    assert held and all(abs(c["prior_z"][name]) < 1 for c in held), held
    assert "torque_constant_saturation@joint1" in rep["refused_prior_conflict"]
    assert rep["unexplained"] is True
    assert any("prior-data conflict" in n and "data alone" in n for n in rep["notes"]), rep["notes"]


def test_a_wrong_inertia_declaration_the_data_see_is_flagged_on_it(real_data_dir, tmp_path):
    """The shipped DFKI log (trajectory 05) with link 1's inertia declared half the authors' value
    and tight (0.0267 +- 5 %). The data fix it within ~0.0033 kg*m2 (the shipped map gives 0.0531),
    but the tight prior holds the posterior near the declaration (0.030, z ~ +2.5: the posterior
    check does not flag the inertia). Refitted without its own prior (the other declarations
    kept) it is near the authors' 0.0535, z_data > 3: flagged prior_conflict, not explained. The
    right declaration (the shipped map) flags nothing. No search (max_steps 0): the declared fit only."""
    import tomllib

    import tomli_w

    from test_ident_real import MAPS

    doc = tomllib.loads((MAPS / "double_pendulum.toml").read_text())
    log = real_data_dir / "dp_A0_20220815_sysid_trajectory_05.csv"
    right = run("double_pendulum", log, MAPS / "double_pendulum.toml", figures=False, max_steps=0)
    for n, row in right["final"]["parameters"].items():
        if row.get("prior"):
            assert abs(row["prior"]["z_data"]) < 3 and "prior_conflict" not in row["flags"], (n, row)
    doc["fit"]["prior"]["link1_inertia_joint"] = {"value": 0.05347 / 2, "rel_std": 0.05}
    mp = tmp_path / "half.toml"
    mp.write_text(tomli_w.dumps(doc))
    rep = run("double_pendulum", log, mp, figures=False, max_steps=0)
    row = rep["final"]["parameters"]["link1_inertia_joint"]
    q = row["prior"]
    assert abs(q["z"]) < 3, q                           # the posterior check alone is blind here
    assert q["data_only"] == pytest.approx(0.05347, rel=0.1), q
    assert q["z_data"] > 3 and "prior_conflict" in row["flags"], q
    assert rep["unexplained"] is True
    assert "**conflict**" in _md(rep)
