"""`m03 build-fmu`: builds any registry model for both FMI versions, skips up-to-date FMUs by
content hash, and fails with a clear message on bad requests; unit strings become SI base units."""
from __future__ import annotations

import math

import pytest
from fmpy.validation import validate_fmu

from m03_plant import fmu_build
from m03_plant.fmu_build import BuildError, unit_to_base


def test_build_other_registry_model_and_skip_when_unchanged(tmp_path, capsys):
    """A model the FMU code never mentions (the real-data double pendulum) builds and validates;
    the second run rebuilds nothing."""
    argv = ["--out", str(tmp_path), "--model", "double_pendulum"]
    assert fmu_build.main(argv) == 0
    built = sorted(tmp_path.glob("*.fmu"))
    assert [p.name for p in built] == ["double_pendulum_fmi2.fmu", "double_pendulum_fmi3.fmu"]
    for p in built:
        assert validate_fmu(str(p)) == []
    mtimes = [p.stat().st_mtime_ns for p in built]
    capsys.readouterr()
    assert fmu_build.main(argv) == 0
    assert capsys.readouterr().out.count("up to date") == 2
    assert [p.stat().st_mtime_ns for p in built] == mtimes


def test_unknown_model_is_a_clear_error(tmp_path, capsys):
    assert fmu_build.main(["--out", str(tmp_path), "--model", "no_such_robot"]) == 1
    err = capsys.readouterr().err
    assert "no_such_robot" in err and "known models" in err


def test_unit_parser():
    assert unit_to_base("N.m.s/rad") == (1.0, {"kg": 1, "m": 2, "s": -1, "rad": -1})
    assert unit_to_base("N*m") == (1.0, {"kg": 1, "m": 2, "s": -2})
    assert unit_to_base("m/s2") == (1.0, {"m": 1, "s": -2})
    assert unit_to_base("kg*m2") == (1.0, {"kg": 1, "m": 2})
    f, e = unit_to_base("rpm")
    assert math.isclose(f, 2 * math.pi / 60) and e == {"rad": 1, "s": -1}
    assert unit_to_base("1") == (1.0, {})
    with pytest.raises(ValueError, match="unknown unit 'furlong'"):
        unit_to_base("furlong/s")


def test_bad_unit_names_the_variable():
    from m03_plant.codegen import fmu_variables
    from fmu_test_models import mit_pendulum
    import dataclasses
    model = mit_pendulum()
    bad = dataclasses.replace(model, outputs=(dataclasses.replace(model.outputs[0],
                                                                  unit="parsec"),
                                              *model.outputs[1:]))
    with pytest.raises(BuildError, match="joint.q"):
        fmu_build._unit_definitions(fmu_variables(bad))


def test_params_file_with_effect_builds_an_fmu_that_carries_it(tmp_path):
    """The residual loop's write-back path: a parameter file with an ``[[effects]]`` table (as
    `m03 ident --write-params` writes) builds an FMU whose variables and dynamics include the
    effect; the packaged FMU has neither."""
    from fmpy import read_model_description, simulate_fmu

    from m03_plant.params import default_path
    pfile = tmp_path / "bench_with_friction.toml"
    pfile.write_text(default_path("joint_bench").read_text()
                     + '\n[[effects]]\nname = "coulomb_friction"\nwhere = "knee"\n'
                       'params = { fc = 0.8 }\nwhy = "test: the write-back path"\n')
    plain, rubbed = tmp_path / "plain", tmp_path / "rubbed"
    assert fmu_build.main(["--out", str(plain), "--model", "joint_bench", "--fmi", "3"]) == 0
    assert fmu_build.main(["--out", str(rubbed), "--model", "joint_bench", "--fmi", "3",
                           "--params", str(pfile)]) == 0
    fmu_plain, fmu_rubbed = plain / "joint_bench_fmi3.fmu", rubbed / "joint_bench_fmi3.fmu"
    names = {v.name: v for v in read_model_description(str(fmu_rubbed)).modelVariables}
    assert names["knee.coulomb_friction.fc"].start == "0.8"
    assert "knee.coulomb_friction.fc" not in {
        v.name for v in read_model_description(str(fmu_plain)).modelVariables}
    # a free swing of the link (motor disabled: its start value is the hold command): Coulomb friction at the joint slows it
    runs = [simulate_fmu(str(f), stop_time=1.0, output_interval=1e-3, output=["knee.q_joint"],
                         start_values={"initial_joint_angle": -1.0, "knee.enable": False})
            for f in (fmu_plain, fmu_rubbed)]
    swing = [float(abs(r["knee.q_joint"] - r["knee.q_joint"][0]).max()) for r in runs]
    assert swing[1] < 0.9 * swing[0], swing


def test_params_file_errors_are_clear(tmp_path, capsys):
    missing = tmp_path / "nope.toml"
    assert fmu_build.main(["--out", str(tmp_path), "--model", "joint_bench",
                           "--params", str(missing)]) == 1
    assert "nope.toml not found" in capsys.readouterr().err
    assert fmu_build.main(["--out", str(tmp_path), "--params", str(missing)]) == 1
    assert "exactly one model" in capsys.readouterr().err
    bad = tmp_path / "bad.toml"
    bad.write_text('[model]\nname = "joint_bench"\n[parameters.gravity]\nvalue = "heavy"\n')
    assert fmu_build.main(["--out", str(tmp_path), "--model", "joint_bench",
                           "--params", str(bad)]) == 1
    err = capsys.readouterr().err
    assert "bad.toml" in err and "gravity" in err
