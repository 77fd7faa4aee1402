"""The paper's Section 3 / Fig. 9 case: the Hooke's-law estimate of the knee's elastic error
misses an effect the nominal model does not declare (here: hysteresis of the knee cables over
their pulleys). From squat–stand logs of a truth M03 the loop must find the effect, and the
estimator rebuilt with the identified effect must track the knee encoder better than Hooke's law.
The truth log comes from the M03 FMU built with the undeclared effect, driven by fmpy through
the motors' MIT setpoint inputs (paper.truth_fmu, synth.fmu_outputs).
Slow (the full M03 model: 13 acceleration rows, ~1–2 min)."""
from __future__ import annotations

import pytest

from m03_plant.ident.paper import run_case


@pytest.mark.slow
def test_squat_knee_error_estimator_before_after(tmp_path):
    res = run_case(tmp_path, "large")
    found = {tuple(f) for f in res["found"]}
    knees = [w for e, w in found if e == "cable_hysteresis"]
    # the truth has it at both knees, and the loop finds both (as the README says)
    assert sorted(knees) == ["knee_l", "knee_r"], f"cable hysteresis found at {res['found']}"
    assert res["stopped"] == "nothing_pays"   # not the map's cap (3)
    for w in knees:
        est = res["estimator_rms"][w]
        # Hooke's law is off by a sizeable fraction of the error it estimates ...
        assert est["hooke"] > 0.1 * est["encoder_rms"]
        # ... and the estimator with the identified hysteresis is clearly better
        assert est["hooke_hysteresis"] < 0.75 * est["hooke"], est
        assert est["identified"]["f_h"] == pytest.approx(30.0, rel=0.35)
    # the loop cut the held-out error of the knee motor's acceleration row
    for w in knees:
        s = f"der(dq.{w}.motor)"
        assert res["holdout_rms_after"][s] < 0.5 * res["holdout_rms_before"][s]
