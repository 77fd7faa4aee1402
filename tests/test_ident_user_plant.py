"""A user plant through the public model-building API: the worked example of an AK80-9 on a
dynamometer (current in, shaft torque measured; m03_plant/ident/examples/), fitted by `m03 ident`
as a model file, on a log generated from the same model with a known undeclared effect
(torque-constant saturation). And a fit that makes the model's response vanish (an inertia grown
without bound, a torque constant at zero) is never reported as explained."""
from __future__ import annotations

import csv
from importlib.resources import files
from pathlib import Path

import numpy as np
import pytest

from m03_plant.ident import run
from m03_plant.ident.synth import AK_NOISE, MIT_QUANTA, Measurement, make_log, multisine

EX = files("m03_plant.ident") / "examples"
MODEL = str(EX / "ak80_9_dynamometer.py")
MAP = str(EX / "ak80_9_dynamometer_map.toml")
TAU_SAT = 8.0          # N*m: the undeclared saturation of the torque constant
SENSOR_NOISE = 0.02    # N*m, a strain-gauge torque sensor


def _load_example():
    import importlib.util

    spec = importlib.util.spec_from_file_location("ak80_9_dynamometer", MODEL)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _log(folder: Path, effects, seed: int = 3, t_end: float = 10.0) -> Path:
    """A 10 s, 500 Hz dynamometer log from the example model with ``effects``, in the rig's own
    column names (the example map's), measured: encoder with the AK noise and MIT quantum, the
    current command as sent, the sensor with 0.02 N*m of noise."""
    mod = _load_example()
    rng = np.random.default_rng(seed)
    # current excitation: peaks near the motor's 18 N*m (i ~ 17 A), down to near standstill
    cur = lambda t: {"motor.i_cmd": multisine(t, [8.0, 5.0, 3.0, 1.5], [0.3, 0.9, 2.1, 4.7],  # noqa: E731
                                               rng.uniform(0, 2 * np.pi, 4))}
    signals = {"shaft.q": Measurement(MIT_QUANTA["rad"], AK_NOISE["rad"]), "motor.i_cmd": Measurement(),
               "sensor.tau": Measurement(0.0, SENSOR_NOISE, spikes=3, spike_size=3.0)}
    raw = folder / "raw.csv"
    make_log(mod.build, effects, t_end, 0.002, raw, signals, seed=seed, inputs=cur)
    # the rig's own column names
    rename = {"time": "time", "shaft.q": "angle", "motor.i_cmd": "current", "sensor.tau": "torque"}
    rows = list(csv.reader(raw.read_text().splitlines()))
    out = folder / "dyno.csv"
    out.write_text("\n".join([",".join(rename[h] for h in rows[0])] + [",".join(r) for r in rows[1:]]) + "\n")
    return out


def test_dynamometer_example_finds_the_torque_constant_saturation(tmp_path):
    log = _log(tmp_path, [("torque_constant_saturation", "motor", {"tau_sat": TAU_SAT})])
    rep = run(MODEL, log, MAP, out=tmp_path / "out", figures=False)
    assert [(s["effect"], s["where"]) for s in rep["steps"]][:1] == [("torque_constant_saturation", "motor")]
    fin = rep["final"]["parameters"]
    assert fin["motor.torque_constant_saturation.tau_sat"]["value"] == pytest.approx(TAU_SAT, rel=0.1)
    assert fin["torque_constant"]["value"] == pytest.approx(0.115, rel=0.05)
    # the sensor's held-out error falls to its noise after the same filter (independent of any
    # fitted parameter: the sensor column against the model's prediction of it)
    s = "sensor.tau"
    assert rep["final"]["holdout_rms"][s] < 0.5 * rep["baseline"]["holdout_rms"][s]
    assert rep["final"]["holdout_rms"][s] < 2.0 * SENSOR_NOISE
    assert rep["unexplained"] is False, rep["notes"]
    # uncertainty reported for every free parameter, none flagged
    for n in ("torque_constant", "load_inertia", "motor.torque_constant_saturation.tau_sat"):
        assert 0 < fin[n]["std"] < 0.1 * abs(fin[n]["value"]), (n, fin[n])
        assert fin[n]["flags"] == []


def test_dynamometer_without_the_effect_adds_nothing(tmp_path):
    rep = run(MODEL, _log(tmp_path, []), MAP, figures=False)
    assert rep["steps"] == []
    assert rep["unexplained"] is False, rep["notes"]


def test_a_fit_whose_response_vanishes_is_never_explained(tmp_path):
    """The issue's user fit: J -> 3.3e5 kg m^2 with Kt -> 1e-43. Declared that way (only the brake
    damping free), the model predicts no acceleration: the held-out error against the model that
    predicts nothing is ~1, the report says so and does not call it explained; and the same
    values as a free fit's result are flagged (Kt at its bound)."""
    log = _log(tmp_path, [])
    text = (EX / "ak80_9_dynamometer.toml").read_text()
    gamed = tmp_path / "gamed.toml"
    gamed.write_text(text.replace("value = 0.115", "value = 1e-43").replace("value = 0.01\n", "value = 3.3e5\n"))
    mp = tmp_path / "map.toml"
    mp.write_text(Path(MAP).read_text().replace(
        'free = ["torque_constant", "rotor_inertia", "load_inertia", "load_damping"]', 'free = ["load_damping"]'))
    rep = run(MODEL, log, mp, params=gamed, figures=False, max_steps=0)
    acc = [s for s in rep["signals"] if s.startswith("der(")]
    assert acc and all(rep["holdout_to_null_rms"][s] > 0.95 for s in acc), rep["holdout_to_null_rms"]
    assert rep["unexplained"] is True
    assert any("model predicting nothing" in n for n in rep["notes"])
    # as the result of a free fit: the torque constant sits at its lower bound 0
    mp.write_text(Path(MAP).read_text().replace(
        'free = ["torque_constant", "rotor_inertia", "load_inertia", "load_damping"]',
        'free = ["torque_constant", "load_damping"]'))
    from m03_plant.ident import uncertainty
    assert uncertainty.BOUND_TOL > 0
    rep2 = run(MODEL, log, mp, params=gamed, figures=False, max_steps=0)
    fl = rep2["final"]["parameters"]["torque_constant"]
    if fl["value"] < 1e-9:      # the fit stayed at the bound: flagged
        assert "at_bound" in fl["flags"] and rep2["unexplained"] is True
    else:                       # it left it: then it must have found the drive again
        assert fl["value"] == pytest.approx(0.115 * 3.3e5 / 0.01, rel=0.5) or rep2["unexplained"] is True
