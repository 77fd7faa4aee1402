"""`m03 demo` runs the M03 FMU open loop through its motor setpoints and writes what it promises:
a CSV of every output, a summary JSON and the figures; the squat really happens and the paper's
knee error decomposition is consistent with the outputs it is computed from."""
from __future__ import annotations

import csv
import json

import numpy as np
import pytest


def test_demo_m03_squat(fmu_files, tmp_path):
    from m03_plant import demo
    if "m03_fmi3" not in fmu_files:
        pytest.skip("M03 FMU not built")
    fmu_dir = fmu_files["m03_fmi3"].parent
    assert demo.main(["--fmu-dir", str(fmu_dir), "--out", str(tmp_path), "--t-end", "2.6"]) == 0
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["finite"] and summary["samples"] == 2601
    for f in ("joint_angles.png", "knee_errors.png", "cable_tensions.png", "contact_forces.png"):
        assert f in summary["figures"] and (tmp_path / f).stat().st_size > 10_000
    with open(tmp_path / "signals.csv") as fh:
        rows = list(csv.reader(fh))
    header, data = rows[0], np.array(rows[1:], dtype=float)
    col = {n: data[:, i] for i, n in enumerate(header)}
    t = col["time"]
    # squatting: the knees bend by about 2 * 0.25 rad and the base goes down, feet stay loaded
    assert col["knee_l.q_joint"][t > 2.5].mean() < col["knee_l.q_joint"][t < 0.9].mean() - 0.4
    assert col["base.z"][t > 2.5].mean() < col["base.z"][t < 0.9].mean() - 0.02
    assert col["foot_l.heel.fn"].min() > 0 and col["foot_r.toe.fn"].min() > 0
    # e_k1 = m_kc/3 - j_kc and e_k2 = (m_kt - m_kc)/3 from the very columns written
    np.testing.assert_allclose(col["knee_l.e_k1"], col["knee_l.q"] / 3 - col["knee_l.q_joint"],
                               atol=1e-9)
    np.testing.assert_allclose(col["knee_l.e_k2"], (col["knee_l.p_des"] - col["knee_l.q"]) / 3,
                               atol=1e-9)
    # ... and e_k1 is the cable's elastic error by Hooke's law, from the tension outputs alone:
    # (T_pos - T_neg) / (2 k r_j) with k = EA / length while both strands are taut (the residue
    # is the strands' damping force, ~0.5 % during the squat)
    from fmpy import read_model_description
    start = {v.name: float(v.start) for v in
             read_model_description(str(fmu_files["m03_fmi3"])).modelVariables
             if v.causality == "parameter"}
    k = start["cable_EA"] / start["knee_cable_length"]
    r_j = start["knee_cable_ratio"] * start["motor_pulley_radius"]
    for leg in ("knee_l", "knee_r"):
        t_pos, t_neg = col[f"{leg}.cable.tension_pos"], col[f"{leg}.cable.tension_neg"]
        taut = (t_pos > 1.0) & (t_neg > 1.0)
        assert taut.mean() > 0.9
        hooke = (t_pos - t_neg) / (2 * k * r_j)
        assert np.abs(col[f"{leg}.e_k1"]).max() > 1e-3        # a real, loaded error
        np.testing.assert_allclose(col[f"{leg}.e_k1"][taut], hooke[taut], rtol=0, atol=1e-4)


def test_demo_without_fmus_explains(tmp_path, capsys):
    from m03_plant import demo
    assert demo.main(["--fmu-dir", str(tmp_path / "none"), "--out", str(tmp_path / "o")]) == 1
    assert "m03 build-fmu" in capsys.readouterr().err
