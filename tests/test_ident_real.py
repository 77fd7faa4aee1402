"""The real DFKI logs go in unchanged through the shipped maps (`m03 ident` as a user calls it);
the report sets what it found next to the authors' published parameters and friction law."""
from __future__ import annotations

import json
from importlib.resources import files

import pytest

from m03_plant.ident.cli import main
from m03_plant.ident import run

MAPS = files("m03_plant.ident") / "maps"


def _run(real_data_dir, tmp_path, plant, log, map_name=None):
    out = tmp_path / "out"
    rc = main(["--plant", plant, "--data", str(real_data_dir / log), "--columns", str(MAPS / f"{map_name or plant}.toml"),
               "--out", str(out), "-q"])
    assert rc == 0
    rep = json.loads((out / "report.json").read_text())
    md = (out / "report.md").read_text()
    assert rep["complete"] is True
    for f in rep["figures"]:
        assert (out / f).stat().st_size > 1000
    # the loop only ever lowers the held-out error (an effect is added only when it pays)
    for s, v in rep["final"]["holdout_rms"].items():
        assert v <= rep["baseline"]["holdout_rms"][s] + 1e-12
    # published parameters and law next to ours, with a verdict per quantity
    ref = rep["reference"]
    assert ref["law"] and ref["parameters"]
    assert "## Against the published model" in md and ref["law"] in md
    for row in ref["parameters"]:
        assert "ours" in row and "agree" in row
        assert f"| {row['name']} |" in md
    assert "The published model with its published parameters on the same held-out data" in md
    assert set(ref["model_holdout_rms"]) == set(rep["final"]["holdout_rms"])
    return rep, md


def test_simple_pendulum_real_log(real_data_dir, tmp_path):
    rep, md = _run(real_data_dir, tmp_path, "simple_pendulum", "sp_sysid_pd_data_measured.csv")
    # the documented geometry's stiffness/inertia ratio (~20 1/s^2) vs the authors' table (~16):
    # the report states which one this log supports
    rows = {r["name"]: r for r in rep["reference"]["parameters"]}
    # the rig's documented hardware (shared/data/real/README.md, from the authors' repository):
    # 0.676 kg with its COM 0.45 m from the axis, AK80-6 rotor 6.07e-5 kg m^2 at gear ratio 6;
    # a body with that mass and COM has J >= m cx^2 (+ the reflected rotor), so m cx g / J is at
    # most 21.5 1/s^2. The authors' fitted table says 16.0; this log supports the geometry.
    m_cx = 0.676 * 0.45
    j_min = 0.676 * 0.45 ** 2 + 6.07e-5 * 6 ** 2
    assert abs(rows["m*cx"]["ours"] / m_cx - 1) < 0.25
    assert j_min <= rows["J"]["ours"] < 1.3 * j_min
    ratio = rows["m*cx*g/J"]["ours"]
    assert 18.0 < ratio <= 9.81 * m_cx / j_min * 1.01
    assert abs(ratio - rows["m*cx*g/J"]["published"]) > 3.0 and rows["m*cx*g/J"]["agree"] is False
    assert rep["steps"] == []                        # stiff PD, 3.9 s: no effect pays (README)
    assert rep["preprocessing"]["spikes_replaced"]["joint1.tau_cmd"] > 0   # the README's spikes


def _map_without_declared_friction(tmp_path):
    """The shipped double-pendulum map without its declared friction (effects, their free
    parameters and priors): the declared model is the multibody model with the documented
    geometry priors only, and the loop has to find the friction itself."""
    import tomllib

    import tomli_w

    doc = tomllib.loads((MAPS / "double_pendulum.toml").read_text())
    fit = doc["fit"]
    fit.pop("effects")
    fit["free"] = [n for n in fit["free"] if ".coulomb_friction." not in n]
    fit["prior"] = {n: v for n, v in fit["prior"].items() if ".coulomb_friction." not in n}
    out = tmp_path / "double_pendulum_no_friction.toml"
    out.write_text(tomli_w.dumps(doc))
    return out


@pytest.mark.parametrize("map_name", ["double_pendulum", "double_pendulum_cad"])
def test_double_pendulum_real_log(real_data_dir, tmp_path, map_name):
    """The shipped map declares what the rig's documentation states (geometry priors, the
    authors' Coulomb friction with priors): the fit agrees with their table and is as good as
    their model; the loop adds nothing but friction and no prior is contradicted — tested
    against the data, too (z_data). The same with the CAD-like map (inertias: point masses at the
    documented COMs, 0.0503 / 0.0204 kg*m2 +-40 %, not the authors' 0.0535 / 0.0239): the data,
    not the prior's centre, bring the inertias within 15 % of the authors' table."""
    rep, md = _run(real_data_dir, tmp_path, "double_pendulum", "dp_A0_20220815_sysid_trajectory_05.csv", map_name)
    assert {s["effect"] for s in rep["steps"]} <= FRICTION, rep["steps"]
    assert "## Declared priors (final model)" in md
    for n, row in rep["final"]["parameters"].items():
        if row.get("prior"):
            assert "prior_conflict" not in row["flags"] and 0.0 <= row["prior"]["share"] <= 1.0, (n, row)
            assert abs(row["prior"]["z_data"]) < 3, (n, row)
    assert "| z prior vs data |" in md
    rows = {r["name"]: r for r in rep["reference"]["parameters"]}
    if map_name == "double_pendulum_cad":
        # the CAD centre is 6 % (I1) and 15 % (I2) below the authors' table: the fit moves off it
        prior = rep["final"]["parameters"]["link2_inertia_joint"]["prior"]
        assert prior["value"] == pytest.approx(0.02041, rel=1e-3)
        assert rows["I2"]["ours"] > 1.1 * prior["value"], rows["I2"]
    for name in ("I1", "m1*r1", "I2", "m2*r2", "cf1", "cf2"):
        assert abs(rows[name]["ours"] / rows[name]["published"] - 1) < 0.15, rows[name]
    for sig, ours in rep["final"]["holdout_rms"].items():        # as good as their model
        assert ours <= 1.02 * rep["reference"]["model_holdout_rms"][sig], sig


def test_double_pendulum_real_log_finds_the_documented_friction(real_data_dir, tmp_path):
    """Without the friction declared, the loop finds it: Coulomb friction at both joints, levels
    and geometry within 15 % of the authors' table, as good as their model."""
    from m03_plant.ident import run as run_

    rep = run_("double_pendulum", real_data_dir / "dp_A0_20220815_sysid_trajectory_05.csv",
               _map_without_declared_friction(tmp_path), figures=False)
    # against the authors' own fitted parameters and model (their table, shipped with the log)
    assert {(s["effect"], s["where"]) for s in rep["steps"]} == {("coulomb_friction", "joint1"),
                                                                ("coulomb_friction", "joint2")}
    rows = {r["name"]: r for r in rep["reference"]["parameters"]}
    for name in ("I1", "m1*r1", "I2", "m2*r2"):
        assert abs(rows[name]["ours"] / rows[name]["published"] - 1) < 0.15, rows[name]
    for name in ("cf1", "cf2"):
        assert abs(rows[name]["ours"] / rows[name]["published"] - 1) < 0.15, rows[name]
    for sig, ours in rep["final"]["holdout_rms"].items():        # as good as their model
        assert ours <= 1.02 * rep["reference"]["model_holdout_rms"][sig], sig


# More recorded trajectories of the same double-pendulum rig (design A.0, 2022-08-15 system
# identification runs 00-05, 11-13 of the DFKI repository; ~1.9 MB each, BSD-3-Clause, not
# shipped). Fetch them with
#   git clone --depth 1 https://github.com/dfki-ric-underactuated-lab/double_pendulum
#   export M03_DFKI_DP_SYSID=$PWD/double_pendulum/data/experiment_records/design_A.0/20220815/sys_id
# The tests below skip when the variable is unset.
def _dfki_logs():
    import os
    from pathlib import Path

    d = os.environ.get("M03_DFKI_DP_SYSID")
    if not d or not Path(d).is_dir():
        return []
    return sorted(p for p in Path(d).glob("trajectory_*.csv") if p.stat().st_size > 100_000)


FRICTION = {"coulomb_friction", "viscous_friction", "stribeck_friction", "load_dependent_friction"}


def _with_offset(log, tmp_path, offset):
    """The log with a constant ``offset`` N*m added to joint 2's reported torque."""
    lines = log.read_text().splitlines()
    k = lines[0].split(",").index("tau_meas2")
    out = [lines[0]]
    for row in lines[1:]:
        c = row.split(",")
        c[k] = repr(float(c[k]) + offset)
        out.append(",".join(c))
    f = tmp_path / log.name
    f.write_text("\n".join(out) + "\n")
    return f


@pytest.mark.slow
@pytest.mark.parametrize("map_name", ["double_pendulum", "double_pendulum_cad"])
@pytest.mark.parametrize("log", _dfki_logs() or [None], ids=lambda p: p.stem if p else "absent")
def test_more_real_double_pendulum_logs(log, tmp_path, map_name):
    """Every log of the rig through the shipped map (the documented model declared: geometry and
    friction priors). As recorded: nothing but friction or a torque offset is added, no prior is
    contradicted, and the final held-out error is as good as the authors' own model on the same
    blocks (within 5 % averaged over the joints, 12 % at each). With a constant 0.16 N*m added
    to joint 2's reported torque (an offset the declared model lacks): torque_offset@joint2 is
    added, and its tau0 moves by -0.16 N*m from the log's own (0 where none is added;
    trajectory_02 has one of +0.063 N*m) within 0.05 N*m or three of its reported std. Both
    maps: the documented model and the CAD-like inertias (double_pendulum_cad.toml).
    README, real logs: the numbers."""
    if log is None:
        pytest.skip("M03_DFKI_DP_SYSID not set (see the comment above)")
    mp = MAPS / f"{map_name}.toml"
    rep = run("double_pendulum", log, mp, figures=False)
    added = {s["effect"] for s in rep["steps"]}
    assert added <= FRICTION | {"torque_offset"}, rep["steps"]
    assert not any("prior_conflict" in f for f in rep["final"]["parameter_flags"].values()), \
        rep["final"]["parameter_flags"]
    ratios = {sig: ours / rep["reference"]["model_holdout_rms"][sig]
              for sig, ours in rep["final"]["holdout_rms"].items()}
    assert max(ratios.values()) <= 1.12 and sum(ratios.values()) / len(ratios) <= 1.05, ratios
    own = rep["final"]["parameters"].get("joint2.torque_offset.tau0", {}).get("value", 0.0)
    off = run("double_pendulum", _with_offset(log, tmp_path, 0.16), mp, figures=False)
    steps = {(s["effect"], s["where"]) for s in off["steps"]}
    assert ("torque_offset", "joint2") in steps, off["steps"]
    found = off["final"]["parameters"]["joint2.torque_offset.tau0"]
    # within 0.05 N*m, or three of the fit's own standard deviations where it reports more
    tol = max(0.05, 3 * found.get("std", 0.0))
    assert found["value"] - own == pytest.approx(-0.16, abs=tol), (found, own)
    # a saturation standing in for the offset may be refused in round 1 (a prior-data conflict:
    # ~0.2-0.35 N*m against the declared 32 N*m), never against the final model
    assert off["refused_prior_conflict_final"] == [], off["refused_prior_conflict"]
    assert not any("prior_conflict" in f for f in off["final"]["parameter_flags"].values())


@pytest.mark.slow
@pytest.mark.parametrize("offset", [0.15, 0.18])
def test_issue_case_shipped_log_with_a_torque_offset(real_data_dir, offset):
    """The issue's own case: the real 10 s, 500 Hz double-pendulum log (the shipped
    trajectory_05) with a constant torque offset of 0.15-0.18 N*m at joint 2 that the declared
    model lacks (large against that joint's torque residual, ~0.2 N*m). Adding torque_offset
    lowers the held-out cost on most held-out sub-blocks, the test's adjusted p is far below its
    level, and the loop adds it, with tau0 near -offset (README, real logs: the numbers)."""
    import shutil
    import tempfile
    from pathlib import Path

    tmp = Path(tempfile.mkdtemp(prefix="m03_issue_offset_"))
    try:
        log = real_data_dir / "dp_A0_20220815_sysid_trajectory_05.csv"
        f = _with_offset(log, tmp, offset)
        rep = run("double_pendulum", f, MAPS / "double_pendulum.toml", figures=False)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    steps = [(s["effect"], s["where"]) for s in rep["steps"]]
    assert ("torque_offset", "joint2") in steps, rep["steps"]
    k = steps.index(("torque_offset", "joint2"))
    rec = [c for c in rep["candidates"] if c["round"] == k + 1 and c["effect"] == "torque_offset"
           and c["where"] == "joint2" and not c.get("screen", True)]
    # better on most held-out sub-blocks (measured with 0.16 N*m: 12 of 12, p_adjusted 1.4e-10)
    assert rec and sum(r < 0 for r in rec[0]["block_log_ratio"]) >= 8, rec
    assert rec[0]["p_adjusted"] <= 0.01, rec
    assert rep["final"]["parameters"]["joint2.torque_offset.tau0"]["value"] == pytest.approx(-offset, abs=0.05)
    # and the final model is as good as the authors' own on the joint the offset is not at
    ratio = rep["final"]["holdout_rms"]["joint1.tau_cmd"] / rep["reference"]["model_holdout_rms"]["joint1.tau_cmd"]
    assert ratio <= 1.05, ratio
