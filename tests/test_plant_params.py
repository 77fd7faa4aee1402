"""Parameter files and the loader: every packaged value has provenance; bad files and overrides
get a ParameterError naming the file and the key; nothing is silently ignored."""
from __future__ import annotations

from pathlib import Path

import pytest

from m03_plant.models import MODELS, build
from m03_plant.params import ParameterError, default_path, load_params, resolve_params

GOOD = '''
[model]
name = "simple_pendulum"
[parameters.gravity]
value = 9.81
unit = "m/s2"
why = "standard"
'''


def _write(tmp_path: Path, text: str) -> Path:
    f = tmp_path / "p.toml"
    f.write_text(text)
    return f


@pytest.mark.parametrize("name", MODELS)
def test_every_packaged_value_has_unit_and_provenance(name):
    pf = load_params(default_path(name))
    assert pf.model == name
    for p in pf.parameters.values():
        assert p.source.startswith(("Paper: ", "Assumed: ")) and len(p.source) > 20, p.name
        assert p.unit != "" or p.name.endswith("ratio"), p.name
        assert p.description, p.name


def test_m03_values_cite_the_paper():
    pf = load_params(default_path("m03"))
    assert pf.value("thigh_length") == pf.value("shank_length") == 0.25
    assert "250 mm" in pf["thigh_length"].source
    assert pf.value("total_mass") == 15.6 and "15.6 kg" in pf["total_mass"].source
    assert pf.value("motor_to_knee") == 0.17
    # the ankle-ratio inconsistency is stated and the choice is a parameter
    assert "2:1" in pf["ankle_cable_ratio"].source
    assert pf.value("payload_mass") == 0.0 and "3.0 kg" in pf["payload_mass"].source
    leg = sum(pf.value(k) for k in ("leg_motors_mass", "thigh_structure_mass",
                                    "shank_structure_mass", "foot_mass", "leg_misc_mass"))
    assert leg == pytest.approx(1.980, abs=1e-12)           # Sec. 2.2's per-leg total
    assert any("LOCKED" in n for n in pf.notes)


def test_missing_field_names_file_and_key(tmp_path):
    f = _write(tmp_path, GOOD.replace('unit = "m/s2"\n', ""))
    with pytest.raises(ParameterError, match=r"p\.toml.*'gravity'.*missing key 'unit'"):
        load_params(f)


def test_unknown_field_is_an_error(tmp_path):
    f = _write(tmp_path, GOOD.replace("value = 9.81", "vlaue = 9.81\nvalue = 9.81"))
    with pytest.raises(ParameterError, match=r"'gravity'.*unknown key\(s\) \['vlaue'\]"):
        load_params(f)


def test_non_numeric_value_is_an_error(tmp_path):
    for bad in ('"9.81"', "true", "nan"):
        f = _write(tmp_path, GOOD.replace("value = 9.81", f"value = {bad}"))
        with pytest.raises(ParameterError, match=r"'gravity'.*key 'value'.*must be"):
            load_params(f)


def test_provenance_required(tmp_path):
    f = _write(tmp_path, GOOD.replace('why = "standard"\n', ""))
    with pytest.raises(ParameterError, match="exactly one of 'source'"):
        load_params(f)


def test_bounds_checked(tmp_path):
    f = _write(tmp_path, GOOD.replace("value = 9.81", "value = -1.0\nmin = 0.0"))
    with pytest.raises(ParameterError, match="below its minimum"):
        load_params(f)


def test_missing_parameter_needed_by_model_names_file(tmp_path):
    f = _write(tmp_path, GOOD)
    with pytest.raises(ParameterError, match=r"p\.toml: missing parameter 'link1_\w+' \(needed by model 'simple_pendulum'\)"):
        build("simple_pendulum", f)


def test_unused_parameter_in_file_is_an_error(tmp_path):
    text = default_path("simple_pendulum").read_text() + '\n[parameters.link1_mas]\nvalue = 1.0\nunit = "kg"\nwhy = "typo"\n'
    f = _write(tmp_path, text)
    with pytest.raises(ParameterError, match=r"unknown parameter\(s\) \['link1_mas'\]"):
        build("simple_pendulum", f)


def test_override_unknown_or_non_numeric(tmp_path):
    with pytest.raises(ParameterError, match=r"unknown parameter 'payload_mas'.*known: .*payload_mass"):
        build("m03", {"payload_mas": 3.0})
    with pytest.raises(ParameterError, match=r"'payload_mass'.*must be a number"):
        build("m03", {"payload_mass": "3"})
    with pytest.raises(ParameterError, match="below its minimum"):
        build("m03", {"payload_mass": -1.0})


def test_file_for_another_model_and_missing_file(tmp_path):
    with pytest.raises(ParameterError, match="is for model 'simple_pendulum', not 'm03'"):
        resolve_params("m03", _write(tmp_path, GOOD))
    with pytest.raises(ParameterError, match="not found"):
        load_params(tmp_path / "nope.toml")


def test_override_changes_the_model():
    plant = build("m03", {"payload_mass": 3.0})
    assert plant.parameters[plant.index("parameters", "payload_mass")].value == 3.0


def test_unknown_model():
    with pytest.raises(KeyError, match="known models: m03, joint_bench"):
        build("m04")
