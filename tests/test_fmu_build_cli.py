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
