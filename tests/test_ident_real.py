"""The real DFKI logs go in unchanged through the shipped maps (`m03 ident` as a user calls it);
the report sets what it found next to the authors' published parameters and friction law."""
from __future__ import annotations

import json
from importlib.resources import files

import pytest

from m03_plant.ident.cli import main

MAPS = files("m03_plant.ident") / "maps"


def _run(real_data_dir, tmp_path, plant, log):
    out = tmp_path / "out"
    rc = main(["--plant", plant, "--data", str(real_data_dir / log), "--columns", str(MAPS / f"{plant}.toml"),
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
    row = {r["name"]: r for r in rep["reference"]["parameters"]}["m*cx*g/J"]
    assert row["ours"] > 0
    assert rep["preprocessing"]["spikes_replaced"]["joint1.tau_cmd"] > 0   # the README's spikes


@pytest.mark.slow
def test_double_pendulum_real_log(real_data_dir, tmp_path):
    rep, md = _run(real_data_dir, tmp_path, "double_pendulum", "dp_A0_20220815_sysid_trajectory_05.csv")
    assert len(rep["final"]["holdout_rms"]) == 2
