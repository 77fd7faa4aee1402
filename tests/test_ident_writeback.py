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
