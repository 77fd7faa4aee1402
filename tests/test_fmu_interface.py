"""M03's FMU interface is what issue 2 specifies, read from the built FMUs' modelDescription.xml
(through fmpy's parser, not our generator's data): the variable names listed in the issue, SI
units with unit definitions, causality/variability/initial combinations legal per the FMI 2.0 and
3.0 standards (the tables are written here from the standards' text), physical parameters
settable before initialisation, and stiff motor gains stable with the default solver."""
from __future__ import annotations

import math

import pytest
from fmpy import read_model_description

from fmu_harness import OK, Slave

MOTORS = ("hip_l", "knee_l", "ankle_l", "hip_r", "knee_r", "ankle_r")
CABLE_JOINTS = ("knee_l", "ankle_l", "knee_r", "ankle_r")

# issue 2, "Variable naming": name -> (causality, SI unit)
EXPECTED = {}
for m in MOTORS:
    EXPECTED.update({f"{m}.p_des": ("input", "rad"), f"{m}.v_des": ("input", "rad/s"),
                     f"{m}.kp": ("input", "N*m/rad"), f"{m}.kd": ("input", "N*m*s/rad"),
                     f"{m}.tau_ff": ("input", "N*m"), f"{m}.enable": ("input", None),
                     f"{m}.q": ("output", "rad"), f"{m}.dq": ("output", "rad/s"),
                     f"{m}.tau": ("output", "N*m")})
for j in CABLE_JOINTS:
    EXPECTED.update({f"{j}.q_joint": ("output", "rad"),
                     f"{j}.cable.tension_pos": ("output", "N"),
                     f"{j}.cable.tension_neg": ("output", "N")})
EXPECTED.update({"base.x": ("output", "m"), "base.z": ("output", "m"),
                 "base.pitch": ("output", "rad"), "base.dx": ("output", "m/s"),
                 "base.dz": ("output", "m/s"), "base.dpitch": ("output", "rad/s"),
                 "imu.pitch": ("output", "rad"), "imu.pitch_rate": ("output", "rad/s"),
                 "imu.ax": ("output", "m/s2"), "imu.az": ("output", "m/s2"),
                 "com.x": ("output", "m"), "com.z": ("output", "m"),
                 "payload_mass": ("parameter", "kg"), "cable_EA": ("parameter", "N")})
for foot in ("foot_l", "foot_r"):
    for point in ("heel", "toe"):
        EXPECTED.update({f"{foot}.{point}.fn": ("output", "N"),
                         f"{foot}.{point}.ft": ("output", "N")})

# Legal (causality, variability) -> allowed values of `initial` (None: must be absent), from the
# FMI 2.0 standard, section 2.2.7 (table of combinations), and FMI 3.0, section 2.4.7.4.
LEGAL = {
    ("parameter", "fixed"): {"exact"}, ("parameter", "tunable"): {"exact"},
    ("calculatedParameter", "fixed"): {"calculated", "approx"},
    ("calculatedParameter", "tunable"): {"calculated", "approx"},
    ("input", "continuous"): {None}, ("input", "discrete"): {None},
    ("output", "continuous"): {"calculated", "exact", "approx"},
    ("output", "discrete"): {"calculated", "exact", "approx"},
    ("local", "continuous"): {"calculated", "exact", "approx"},
    ("local", "discrete"): {"calculated", "exact", "approx"},
    ("local", "constant"): {"exact"}, ("output", "constant"): {"exact"},
    ("independent", "continuous"): {None},
}
SI_UNITS = {"1", "s", "m", "m/s", "m/s2", "rad", "rad/s", "N", "N*m", "N*m/rad", "N*m*s/rad",
            "N/m", "N*s/m", "kg", "kg*m2"}


@pytest.fixture(params=[2, 3], ids=lambda v: f"fmi{v}")
def m03_fmu(request, fmu_files):
    key = f"m03_fmi{request.param}"
    if key not in fmu_files:
        pytest.skip(f"{key}: model not in the registry yet")
    return fmu_files[key]


def test_issue_variable_names_causality_and_units(m03_fmu):
    md = read_model_description(str(m03_fmu))
    by_name = {v.name: v for v in md.modelVariables}
    missing = sorted(set(EXPECTED) - set(by_name))
    assert not missing, f"variables the issue lists are missing: {missing}"
    for name, (causality, unit) in EXPECTED.items():
        v = by_name[name]
        assert v.causality == causality, (name, v.causality)
        assert v.unit == unit, (name, v.unit)
        if name.endswith(".enable"):     # an FMI Boolean, as the standard allows for a switch
            assert v.type == "Boolean" and v.variability == "discrete", (name, v.type)
        else:
            assert v.type in ("Real", "Float64"), (name, v.type)
    assert md.variableNamingConvention == "structured"


def test_units_are_si_and_defined(m03_fmu):
    """Every input, parameter and output has an SI unit with a factor-1 definition. (The
    states, ``state.*``, carry no unit: the plant builder declares them without one.)"""
    md = read_model_description(str(m03_fmu))
    defined = {u.name: u for u in md.unitDefinitions}
    for v in md.modelVariables:
        if v.causality not in ("input", "parameter", "output") or v.type == "Boolean":
            continue
        assert v.unit in SI_UNITS, f"{v.name}: unit {v.unit!r} is not one of the SI units"
        assert v.unit in defined, f"{v.name}: unit {v.unit!r} has no <Unit> definition"
        base = defined[v.unit].baseUnit
        assert base is not None and float(base.factor) == 1.0 and float(base.offset) == 0.0


def raw_variables(fmu) -> list[dict]:
    """The attributes of every variable as written in modelDescription.xml (fmpy's parser fills
    in defaults for absent attributes, which would hide an illegal explicit one)."""
    import xml.etree.ElementTree as ET
    import zipfile
    root = ET.fromstring(zipfile.ZipFile(fmu).read("modelDescription.xml"))
    out = []
    for sv in root.find("ModelVariables"):
        attrs = dict(sv.attrib)
        for child in sv:            # FMI 2: <ScalarVariable ...><Real start=.../>
            attrs.update({k: v for k, v in child.attrib.items() if k not in attrs})
        out.append(attrs)
    return out


def test_causality_variability_initial_are_legal(m03_fmu):
    for v in raw_variables(m03_fmu):
        causality = v.get("causality", "local")
        key = (causality, v.get("variability", "continuous"))
        assert key in LEGAL, f"{v['name']}: combination {key} is not allowed"
        assert v.get("initial") in LEGAL[key], \
            f"{v['name']}: initial={v.get('initial')!r} is illegal for {key}"
        if causality in ("input", "parameter"):
            assert "start" in v, f"{v['name']}: an {causality} needs a start value"
        if v.get("initial") == "calculated" or causality == "independent":
            assert "start" not in v, f"{v['name']}: start given for a calculated variable"
    md = read_model_description(str(m03_fmu))
    outputs = {v.name for v in md.modelVariables if v.causality == "output"}
    assert {u.variable.name for u in md.outputs} == outputs


def test_physical_parameters_settable_before_initialisation(m03_fmu):
    with Slave(m03_fmu) as s:
        assert s.set(["payload_mass", "cable_EA"], [3.0, 9.0e4]) == OK, s.last_error()
        s.init()
        assert s.get(["payload_mass", "cable_EA"]) == [3.0, 9.0e4]
        assert s.get("mass.total") == pytest.approx(15.6 + 3.0)
        assert s.set("payload_mass", 0.0) != OK          # fixed: the mass matrix is built
        assert "fixed" in s.last_error()
        tunable = [v.name for v in s.md.modelVariables
                   if v.causality == "parameter" and v.variability == "tunable"]
        assert "solver.substep" in tunable and len(tunable) > 1


def test_stiffest_mit_gains_stable_with_default_solver(m03_fmu):
    """kp = 500 N*m/rad, kd = 5 N*m*s/rad (the top of the AK80-9 MIT ranges) on every motor,
    default solver.substep, 1 ms steps: the robot stands still and every output stays finite."""
    with Slave(m03_fmu, logging_on=False) as s:
        s.init()
        q0 = s.get([f"{m}.q" for m in MOTORS])
        names, values = [], []
        for m, q in zip(MOTORS, q0):
            names += [f"{m}.p_des", f"{m}.kp", f"{m}.kd", f"{m}.enable"]
            values += [q, 500.0, 5.0, 1.0]
        assert s.set(names, values) == OK, s.last_error()
        z0 = s.get("base.z")
        for k in range(300):
            assert s.do_step(k * 1e-3, 1e-3) == OK, s.last_error()
        outs = [v.name for v in s.md.modelVariables if v.causality == "output"]
        assert all(math.isfinite(x) for x in s.get(outs))
        assert abs(s.get("base.z") - z0) < 0.02
        assert max(abs(x) for x in s.get([f"{m}.dq" for m in MOTORS])) < 1.0
