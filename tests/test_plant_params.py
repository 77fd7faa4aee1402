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


@pytest.mark.parametrize("name", MODELS)
def test_every_parameter_states_both_bounds_and_its_default_lies_inside(name):
    """Every packaged parameter has an explicit ``min`` and ``max`` (``-inf``/``inf`` = stated
    unbounded on that side), each with its reason as a comment on the line, and the default value
    lies inside; the loaded Parameter carries the finite ones (the FMU's min/max)."""
    import math
    import tomllib
    path = default_path(name)
    raw = tomllib.loads(path.read_text(encoding="utf-8"))["parameters"]
    lines = path.read_text(encoding="utf-8").splitlines()
    pf = load_params(path)
    for key, entry in raw.items():
        assert "min" in entry and "max" in entry, f"{path.name}: {key} lacks min or max"
        lo, hi = float(entry["min"]), float(entry["max"])
        assert lo <= entry["value"] <= hi, (key, lo, entry["value"], hi)
        assert lo < math.inf and hi > -math.inf, key
        p = pf.parameters[key]
        assert p.min == (None if lo == -math.inf else lo) and p.max == (None if hi == math.inf else hi)
    reasons = [ln for ln in lines if ln.startswith(("min =", "max ="))]
    assert len(reasons) == 2 * len(raw)
    assert all("#" in ln and len(ln.split("#", 1)[1].strip()) > 5 for ln in reasons), \
        [ln for ln in reasons if "#" not in ln]


@pytest.mark.parametrize("model,key,bad", [("m03", "gravity", -9.81), ("m03", "thigh_length", 0.0),
                                           ("m03", "ak80_gear_ratio", 0.0),
                                           ("m03", "ak80_gear_ratio", -9.0),
                                           ("m03", "contact_friction", 5.0),
                                           ("m03", "cable_pretension", 3000.0),
                                           ("m03", "ankle_knee_coupling", 10.0),
                                           ("joint_bench", "ak80_gear_ratio", 0.5),
                                           ("simple_pendulum", "gear_ratio", -6.0),
                                           ("double_pendulum", "link1_inertia_joint", -0.1)])
def test_unphysical_parameter_values_refused(model, key, bad):
    with pytest.raises(ParameterError, match=f"{key}.*(below its minimum|above its maximum)"):
        resolve_params(model, {key: bad})


def test_min_above_max_and_wrong_sided_infinity_refused(tmp_path):
    with pytest.raises(ParameterError, match="min 2.0 > max 1.0"):
        load_params(_write(tmp_path, GOOD.replace("value = 9.81", "value = 1.5\nmin = 2.0\nmax = 1.0")))
    with pytest.raises(ParameterError, match="'max': must be finite"):
        load_params(_write(tmp_path, GOOD + "max = -inf\n"))


@pytest.mark.parametrize("model,over,quantity,value", [
    ("m03", {"total_mass": 3.9}, "torso_mass", "-0.06"),              # 2 legs weigh 3.96 kg
    ("m03", {"misc_fraction_thigh": 0.7, "misc_fraction_shank": 0.5}, "misc_fraction_foot", "-0.2"),
    ("m03", {"motor_to_knee": 0.3}, "thigh_motor_offset", "-0.05"),
    ("m03", {"motor_pulley_mass": 0.5}, "ak80_housing_mass", "-0.1"),
    ("m03", {"toe_x": 0.0, "heel_x": 0.0}, "foot_length", "0"),
    ("m03", {"ak80_full_torque_speed": 30.0}, "ak80_envelope_span", "-3.3"),
    ("m03", {"hip_full_torque_speed": 8.0}, "hip_envelope_span", "-0.984"),
    ("joint_bench", {"ak80_full_torque_speed": 27.0}, "ak80_envelope_span", "-0.3"),
    ("double_pendulum", {"link1_inertia_joint": 0.04}, "link1_inertia_com", "-0.010346"),  # 0.04 - 0.5594*0.3^2
    ("double_pendulum", {"link2_com": 0.3}, "link2_inertia_com", "-0.030467"),  # 0.02392 - 0.6043*0.3^2
])
def test_unphysical_derived_quantity_refused_naming_it(model, over, quantity, value):
    """Every parameter inside its own range, yet a quantity the model derives from several of
    them is unphysical (e.g. the torso's mass total_mass - legs < 0 at total_mass 3.9 kg): the
    build refuses with a ParameterError naming the derived quantity and its value."""
    for k, v in over.items():                   # each override alone is inside its own bounds
        p = load_params(default_path(model)).parameters[k]
        assert (p.min is None or v >= p.min) and (p.max is None or v <= p.max), k
    with pytest.raises(ParameterError, match=rf"derived parameter {quantity} = {value}\b"):
        build(model, over)


def test_derived_torso_mass_is_the_one_the_model_uses():
    """The checked torso mass is the model's own: torso + both legs' links and pulleys = the
    model's total mass output = total_mass (one definition, not a copy)."""
    import casadi as ca
    plant = build("m03", {"total_mass": 14.0, "payload_mass": 0.0})
    p = plant.parameter_values()
    d = dict(zip([q.name for q in plant.derived],
                 ca.DM(plant.functions["derived"](p)).full().ravel()))
    pf = load_params(default_path("m03"))
    pulleys = 4 * pf.value("motor_pulley_mass")
    legs = 2 * (d["thigh_link_mass"] + d["shank_link_mass"] + d["foot_link_mass"]) + pulleys
    x0 = plant.initial_state(p)
    y = ca.DM(plant.output_fn(x0, [0.0] * plant.nu, p)).full().ravel()
    assert d["torso_mass"] + legs == pytest.approx(14.0, abs=1e-12)
    assert y[plant.index("outputs", "mass.total")] == pytest.approx(14.0, abs=1e-12)
