"""--write-params: the found effect goes into a plant parameter file from which the plant (and so
the FMU, generated from the same model) is rebuilt with it."""
from __future__ import annotations

import numpy as np
import pytest

from ident_cases import make_case
from m03_plant.ident import run
from m03_plant.ident.cli import main
from m03_plant.models import build
from m03_plant.params import ParameterError, load_params


def test_write_params_rebuilds_the_identified_plant(tmp_path):
    log, mp = make_case(tmp_path, "simple_pendulum", [("coulomb_friction", "joint1", {"fc": 0.15})],
                        t_end=6.0, dt=0.004)
    pfile = tmp_path / "identified.toml"
    rc = main(["--plant", "simple_pendulum", "--data", str(log), "--columns", str(mp), "--out",
               str(tmp_path / "out"), "--write-params", str(pfile), "--no-figures", "-q"])
    assert rc == 0
    pf = load_params(pfile)
    assert [e[:2] for e in pf.effects] == [("coulomb_friction", "joint1")]
    model = build("simple_pendulum", str(pfile))
    vals = {p.name: p.value for p in model.parameters}
    assert vals["joint1.coulomb_friction.fc"] == pytest.approx(0.15, rel=0.1)
    # the rebuilt plant is the identified one: a second run with it as the declared model finds
    # nothing more to add and starts where the first run ended
    rep = run("simple_pendulum", log, mp, params=pfile, figures=False)
    assert rep["steps"] == []
    assert all(c["effect"] != "coulomb_friction" or c["where"] != "joint1" for c in rep["candidates"])
    # and its dynamics carry the friction term
    x = np.array([0.3, 0.5])
    nominal = build("simple_pendulum")
    a0 = float(np.asarray(nominal.ode(x, [0.0], nominal.parameter_values()))[1, 0])
    a1 = float(np.asarray(model.ode(x, [0.0], model.parameter_values()))[1, 0])
    assert a1 < a0


def test_bad_effects_table_is_an_error(tmp_path):
    f = tmp_path / "p.toml"
    f.write_text('[model]\nname = "simple_pendulum"\n[parameters.gravity]\nvalue = 9.81\nunit = "m/s2"\n'
                 'source = "x"\n[[effects]]\nwhere = "joint1"\n')
    with pytest.raises(ParameterError, match=r"effects\[0\]: needs 'name' and 'where'"):
        load_params(f)


def test_fmu_rebuilt_with_the_identified_effect(tmp_path):
    """Joint bench with cable hysteresis: the loop's --write-params file goes into `m03 build-fmu
    --params`, and the FMU carries the effect's states and identified parameters."""
    from fmpy import read_model_description

    from m03_plant.fmu_build import build_all

    log, mp = make_case(tmp_path, "joint_bench", [("cable_hysteresis", "knee", {"f_h": 40.0, "sigma": 3e5})],
                        t_end=4.0, max_steps=1)
    pfile = tmp_path / "jb.toml"
    rep = run("joint_bench", log, mp, write_params=pfile, figures=False)
    assert rep["steps"][0]["effect"] == "cable_hysteresis"
    fmus = build_all(tmp_path / "fmu", ["joint_bench"], [2], params=pfile, log=lambda s: None)
    md = read_model_description(str(fmus[0]))
    names = {v.name: v for v in md.modelVariables}
    assert float(names["knee.cable_hysteresis.f_h"].start) == pytest.approx(
        rep["final"]["parameters"]["knee.cable_hysteresis.f_h"]["value"])
    assert any("cable_hysteresis" in n and n.startswith("state.") for n in names)


@pytest.mark.slow
def test_m03_effect_written_back_and_fmu_rebuilt(tmp_path):
    """M03 (the paper's squat case): the loop's --write-params file declares the identified knee
    cable hysteresis; `m03 build-fmu --model m03 --params FILE` builds the M03 FMU from it; the FMU
    carries the effect's parameters and states, and an fmpy run along the same squat setpoints
    differs from the nominal FMU's exactly as the effect implies. Reference for the last point:
    the nominal FMU's knee cables follow Hooke's law (tension difference = 2 k r_j e, e the
    elastic error), the identified FMU's depart from it by the hysteresis forces z_pos - z_neg,
    each bounded by the identified f_h."""
    import json

    from fmpy import read_model_description, simulate_fmu

    from m03_plant.fmu_build import main as build_fmu
    from m03_plant.ident.paper import GAINS, make_squat_case, squat_inputs

    # the truth from the framework simulation (the FMU-driven truth is the paper test's; here the
    # FMUs built are the nominal and the identified one)
    log, mp, _ = make_squat_case(tmp_path / "case", "large", plant="python")
    pfile = tmp_path / "m03_identified.toml"
    rc = main(["--plant", "m03", "--data", str(log), "--columns", str(mp), "--out", str(tmp_path / "out"),
               "--write-params", str(pfile), "--no-figures", "-q"])
    assert rc == 0
    rep = json.loads((tmp_path / "out" / "report.json").read_text())
    knees = [s["where"] for s in rep["steps"] if s["effect"] == "cable_hysteresis"]
    assert knees, rep["steps"]
    pf = load_params(pfile)
    assert {(e[0], e[1]) for e in pf.effects} >= {("cable_hysteresis", w) for w in knees}
    fin = {k: v["value"] for k, v in rep["final"]["parameters"].items()}

    assert build_fmu(["--model", "m03", "--params", str(pfile), "--fmi", "2", "--out", str(tmp_path / "fmu_id")]) == 0
    assert build_fmu(["--model", "m03", "--fmi", "2", "--out", str(tmp_path / "fmu_nom")]) == 0
    fmu_id, fmu_nom = tmp_path / "fmu_id" / "m03_fmi2.fmu", tmp_path / "fmu_nom" / "m03_fmi2.fmu"
    var = {v.name: v for v in read_model_description(str(fmu_id)).modelVariables}
    nominal_vars = {v.name for v in read_model_description(str(fmu_nom)).modelVariables}
    for w in knees:
        for p in ("f_h", "sigma"):
            name = f"{w}.cable_hysteresis.{p}"
            assert float(var[name].start) == pytest.approx(fin[name]) and name not in nominal_vars
        for strand in ("pos", "neg"):
            assert f"state.z.{w}.{strand}.cable_hysteresis.f" in var

    # the same squat setpoints into both FMUs (fmpy interpolates the inputs linearly)
    model = build("m03")
    P = {p.name: p.value for p in model.parameters}
    dt, T = 0.002, 3.0
    t = np.arange(int(round(T / dt)) + 1) * dt
    u = squat_inputs(model, t, GAINS["large"], period=T)
    u.update({f"{m}_{s}.tau_ff": np.zeros_like(t) for m in ("hip", "knee", "ankle") for s in "lr"})
    sig = np.zeros(t.size, dtype=[("time", float)] + [(k, float) for k in u])
    sig["time"] = t
    for k, v in u.items():
        sig[k] = v
    r_j = P["knee_cable_ratio"] * P["motor_pulley_radius"]
    k_strand = P["cable_EA"] / P["knee_cable_length"]
    for w in knees:
        outs = [f"{w}.cable.tension_pos", f"{w}.cable.tension_neg", f"{w}.cable.elastic_error"]
        zs = [f"state.z.{w}.{s}.cable_hysteresis.f" for s in ("pos", "neg")]
        nom = simulate_fmu(str(fmu_nom), stop_time=T, output_interval=dt, input=sig, output=outs)
        ide = simulate_fmu(str(fmu_id), stop_time=T, output_interval=dt, input=sig, output=outs + zs)

        def off_hooke(r):
            return r[outs[0]] - r[outs[1]] - 2 * k_strand * r_j * r[outs[2]]

        rms = lambda x: float(np.sqrt(np.mean(x ** 2)))  # noqa: E731
        f_h = fin[f"{w}.cable_hysteresis.f_h"]
        assert rms(off_hooke(nom)) < 0.01 * f_h                     # nominal: Hooke's law
        z = ide[zs[0]] - ide[zs[1]]
        assert rms(z) > 0.3 * f_h                                   # the effect acts on the squat
        assert np.all(np.abs(ide[zs[0]]) <= 1.001 * f_h) and np.all(np.abs(ide[zs[1]]) <= 1.001 * f_h)
        assert np.max(np.abs(off_hooke(ide) - z)) < 0.1 * rms(z)    # ... and is what departs from Hooke
