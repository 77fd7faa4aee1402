"""Wiring files without a real FMU: the schema, every validation error (one line naming file,
key and problem), unit conversions against independent numbers, FMU-declared units with factor
and offset (a model description written here), and the affine round trip."""
from __future__ import annotations

import math
import textwrap
from pathlib import Path

import numpy as np
import pytest

from can_emulator import ak_protocol as ak
from can_emulator.ak_node import AkNodeConfig
from can_emulator.wiring import (WIRINGS_DIR, WiringError, affine_vectors, describe,
                                 load_wiring, parse_unit, shipped_wiring)

# An FMI 2.0 model description of a setpoint motor with units of its own: an angle type measured
# from the top (SI = pi/180 * v - pi: offset), kilo-rpm, mA, "Nm", a Boolean enable.
SYNTH_XML = """<?xml version="1.0" encoding="UTF-8"?>
<fmiModelDescription fmiVersion="2.0" modelName="synth" guid="{8c4e810f-3df3-4a00-8276-176fa3c9f000}"
  variableNamingConvention="structured">
  <CoSimulation modelIdentifier="synth"/>
  <UnitDefinitions>
    <Unit name="deg_from_top"><BaseUnit rad="1" factor="0.017453292519943295" offset="-3.141592653589793"/></Unit>
    <Unit name="krpm"><BaseUnit s="-1" rad="1" factor="104.71975511965977"/></Unit>
    <Unit name="mA"><BaseUnit A="1" factor="0.001"/></Unit>
    <Unit name="Nm"><BaseUnit kg="1" m="2" s="-2"/></Unit>
    <Unit name="m"><BaseUnit m="1"/></Unit>
  </UnitDefinitions>
  <TypeDefinitions>
    <SimpleType name="AngleFromTop"><Real unit="deg_from_top"/></SimpleType>
  </TypeDefinitions>
  <ModelVariables>
    <ScalarVariable name="p_des" valueReference="1" causality="input" variability="continuous"><Real declaredType="AngleFromTop" start="180"/></ScalarVariable>
    <ScalarVariable name="v_des" valueReference="2" causality="input" variability="continuous"><Real unit="krpm" start="0"/></ScalarVariable>
    <ScalarVariable name="kp" valueReference="3" causality="input" variability="continuous"><Real start="0" min="0" max="500"/></ScalarVariable>
    <ScalarVariable name="kd" valueReference="4" causality="input" variability="continuous"><Real start="0" min="0" max="5"/></ScalarVariable>
    <ScalarVariable name="tau_ff" valueReference="5" causality="input" variability="continuous"><Real unit="Nm" start="0" min="-18" max="18"/></ScalarVariable>
    <ScalarVariable name="enable" valueReference="6" causality="input" variability="discrete"><Boolean start="false"/></ScalarVariable>
    <ScalarVariable name="q" valueReference="7" causality="output" variability="continuous" initial="calculated"><Real declaredType="AngleFromTop"/></ScalarVariable>
    <ScalarVariable name="dq" valueReference="8" causality="output" variability="continuous" initial="calculated"><Real unit="krpm"/></ScalarVariable>
    <ScalarVariable name="tau" valueReference="9" causality="output" variability="continuous" initial="calculated"><Real unit="Nm"/></ScalarVariable>
    <ScalarVariable name="current" valueReference="10" causality="input" variability="continuous"><Real unit="mA" start="0" min="-30000" max="30000"/></ScalarVariable>
    <ScalarVariable name="mode" valueReference="11" causality="input" variability="discrete"><Integer start="0" min="0" max="3"/></ScalarVariable>
    <ScalarVariable name="label" valueReference="12" causality="parameter" variability="fixed"><String start="x"/></ScalarVariable>
    <ScalarVariable name="arm" valueReference="13" causality="parameter" variability="fixed"><Real unit="m" start="0.3" min="0.01"/></ScalarVariable>
    <ScalarVariable name="gain_tunable" valueReference="14" causality="parameter" variability="tunable"><Real start="1"/></ScalarVariable>
    <ScalarVariable name="len_out" valueReference="15" causality="output" variability="continuous" initial="calculated"><Real unit="m"/></ScalarVariable>
  </ModelVariables>
  <ModelStructure>
    <Outputs><Unknown index="7"/><Unknown index="8"/><Unknown index="9"/><Unknown index="15"/></Outputs>
    <InitialUnknowns><Unknown index="7"/><Unknown index="8"/><Unknown index="9"/><Unknown index="15"/></InitialUnknowns>
  </ModelStructure>
</fmiModelDescription>
"""

SETPOINT_MOTOR = """
[[motor]]
name = "m"
can_id = 1
[motor.command]
p_des = "p_des"
v_des = "v_des"
kp = "kp"
kd = "kd"
tau_ff = "tau_ff"
enable = "enable"
[motor.state]
q = "q"
dq = "dq"
tau = "tau"
"""


@pytest.fixture(scope="module")
def synth_md(tmp_path_factory):
    from fmpy import read_model_description
    p = tmp_path_factory.mktemp("synth") / "modelDescription.xml"
    p.write_text(SYNTH_XML)
    return read_model_description(str(p))


def write(tmp_path, text, name="w.toml"):
    p = tmp_path / name
    p.write_text(textwrap.dedent(text))
    return p


def fmu_head(extra=""):
    return f'[fmu]\npath = "plant.fmu"\nstep = 0.001\n{extra}\n'


def load_error(tmp_path, text) -> str:
    p = write(tmp_path, text)
    with pytest.raises(WiringError) as e:
        load_wiring(p)
    msg = str(e.value)
    assert "\n" not in msg and msg.startswith(str(p)), msg
    return msg


def bind_error(tmp_path, text, md) -> str:
    p = write(tmp_path, text)
    w = load_wiring(p)
    with pytest.raises(WiringError) as e:
        w.bind(md)
    msg = str(e.value)
    assert "\n" not in msg and msg.startswith(str(p)), msg
    return msg


# ---------------------------------------------------------------------------------------------
# units against independent numbers
# ---------------------------------------------------------------------------------------------

def test_parse_unit_against_independent_numbers():
    assert parse_unit("deg").factor == pytest.approx(math.radians(1.0), rel=1e-15)
    assert parse_unit("deg").dims == parse_unit("rad").dims
    assert parse_unit("rpm").factor == pytest.approx(2 * math.pi / 60, rel=1e-15)
    assert parse_unit("deg/s").factor == pytest.approx(math.pi / 180, rel=1e-15)
    assert parse_unit("mA").factor == pytest.approx(1e-3, rel=1e-15)
    assert parse_unit("kN*m").factor == pytest.approx(1e3, rel=1e-15)
    assert parse_unit("N.m").dims == parse_unit("kg*m**2/s**2").dims       # FMI syntax
    assert parse_unit("m/s2").dims == parse_unit("m/s**2").dims
    c = parse_unit("degC")
    assert (c.factor, c.offset) == (pytest.approx(1.0), pytest.approx(273.15))
    with pytest.raises(ValueError, match="not understood"):
        parse_unit("furlongs_per_blorp")


def _torque_wiring(tmp_path, tau, q='"q"', dq='"dq"'):
    return write(tmp_path, fmu_head() + f"""
[[motor]]
name = "m"
can_id = 1
interface = "torque"
[motor.command]
tau = {tau}
[motor.state]
q = {q}
dq = {dq}
""")


def test_fmu_declared_units_factor_offset_and_declared_type(tmp_path, synth_md):
    w = load_wiring(write(tmp_path, fmu_head() + SETPOINT_MOTOR))
    m = w.bind(synth_md).motors[0]
    # p_des declares (through its type) deg from the top: si = pi/180 v - pi -> v = 180/pi si + 180
    p = m.command["p_des"]
    assert p.unit == "deg_from_top"
    assert p.to_fmu(0.0) == pytest.approx(180.0, abs=1e-12)               # hanging = 180 from top
    assert p.to_fmu(math.pi / 2) == pytest.approx(270.0, abs=1e-12)
    assert p.from_fmu(0.0) == pytest.approx(-math.pi, abs=1e-15)
    # krpm: 1 krpm = 1000 rev/min = 104.72 rad/s
    assert m.command["v_des"].to_fmu(1000 * 2 * math.pi / 60) == pytest.approx(1.0, rel=1e-14)
    assert m.state["dq"].from_fmu(0.03) == pytest.approx(30 * 2 * math.pi / 60, rel=1e-14)
    # kd declares no unit: SI as it is
    assert (m.command["kd"].gain, m.command["kd"].bias) == (1.0, 0.0)
    assert m.command["enable"].type == "Boolean"


def test_current_with_torque_constant_and_fmu_declared_milliamps(tmp_path, synth_md):
    p = _torque_wiring(tmp_path, '{ var = "current", torque_constant = 0.8 }')
    tau = load_wiring(p).bind(synth_md).motors[0].command["tau"]
    # 2 N m at 0.8 N m/A is 2.5 A = 2500 mA (the FMU declares mA)
    assert tau.to_fmu(2.0) == pytest.approx(2500.0, rel=1e-14)
    assert tau.from_fmu(-1000.0) == pytest.approx(-0.8, rel=1e-14)


def test_var_spec_fields_parsed(tmp_path):
    spec = load_wiring(_torque_wiring(tmp_path, '{ var = "current", torque_constant = 0.8 }',
                                      q='{ var = "q", scale = 9.0, sign = -1, offset = 90.0 }'))
    sv = spec.motors[0].state["q"]
    assert (sv.var, sv.scale, sv.sign, sv.offset, sv.unit) == ("q", 9.0, -1, 90.0, None)
    assert spec.motors[0].command["tau"].torque_constant == 0.8


def test_scale_sign_offset_bound(tmp_path, synth_md):
    p = _torque_wiring(tmp_path, '{ var = "current", torque_constant = 0.8, scale = 0.5, sign = -1 }',
                       q='{ var = "q", scale = 9.0, sign = -1, offset = 10.0 }')
    m = load_wiring(p).bind(synth_md).motors[0]
    q = m.state["q"]
    # fmu = (-9 * si - (-pi)) / (pi/180) + 10   for deg_from_top
    si = 0.1
    expected = (-9 * si + math.pi) * 180 / math.pi + 10.0
    assert q.to_fmu(si) == pytest.approx(expected, rel=1e-14)
    assert q.from_fmu(expected) == pytest.approx(si, rel=1e-12)
    tau = m.command["tau"]
    assert tau.to_fmu(1.6) == pytest.approx(-0.5 * 1.6 / 0.8 * 1000, rel=1e-14)


def test_round_trip_vectors(tmp_path, synth_md):
    p = _torque_wiring(tmp_path, '{ var = "current", torque_constant = 0.8, scale = 0.5 }',
                       q='{ var = "q", scale = 9.0, sign = -1, offset = 10.0 }')
    m = load_wiring(p).bind(synth_md).motors[0]
    bindings = [m.command["tau"], m.state["q"], m.state["dq"]]
    vrs, gains, biases = affine_vectors(bindings)
    assert list(vrs) == [10, 7, 8]
    rng = np.random.default_rng(1)
    si = rng.uniform(-10, 10, size=(100, 3))
    fmu = gains * si + biases
    for j, b in enumerate(bindings):
        np.testing.assert_allclose(b.to_fmu(si[:, j]), fmu[:, j], rtol=1e-15)
        np.testing.assert_allclose(b.from_fmu(fmu[:, j]), si[:, j], rtol=1e-12, atol=1e-12)


# ---------------------------------------------------------------------------------------------
# schema errors (no FMU)
# ---------------------------------------------------------------------------------------------

def test_missing_file_and_bad_toml(tmp_path):
    with pytest.raises(WiringError, match="wiring file not found"):
        load_wiring(tmp_path / "nope.toml")
    assert "not valid TOML" in load_error(tmp_path, "[fmu\nstep = 1")


def test_unknown_section_and_key_suggest(tmp_path):
    msg = load_error(tmp_path, fmu_head() + "[[motors]]\nname = 'x'\n")
    assert "motors: unknown key; did you mean 'motor'?" in msg
    msg = load_error(tmp_path, '[fmu]\npath = "a.fmu"\nstpe = 0.001\n')
    assert "fmu.stpe: unknown key; did you mean 'step' or 'stop_time'?" in msg


def test_fmu_section_rules(tmp_path):
    assert "missing section [fmu]" in load_error(tmp_path, "[bus]\nseed = 1\n")
    assert "exactly one of path" in load_error(tmp_path, '[fmu]\nstep = 0.001\n')
    assert "exactly one of path" in load_error(tmp_path, '[fmu]\npath = "a.fmu"\nmodel = "m03"\nstep = 0.001\n')
    assert "fmu.step: missing" in load_error(tmp_path, '[fmu]\npath = "a.fmu"\n')
    assert "fmu.step: must be > 0" in load_error(tmp_path, '[fmu]\npath = "a.fmu"\nstep = -1\n')
    assert "fmu.fmi: must be 2 or 3" in load_error(tmp_path, '[fmu]\npath = "a.fmu"\nfmi = 4\nstep = 1e-3\n')


def test_unknown_node_option_lists_valid_ones(tmp_path):
    msg = load_error(tmp_path, fmu_head() + SETPOINT_MOTOR.replace('can_id = 1', 'can_id = 1\nwatchdog = 0.1'))
    assert "motor[m].watchdog: unknown key; did you mean 'watchdog_timeout'?" in msg
    assert "reply_length" in msg and "processing_latency" in msg and "law_substep" in msg


def test_node_options_validated_by_aknodeconfig(tmp_path):
    msg = load_error(tmp_path, fmu_head() + SETPOINT_MOTOR.replace('can_id = 1', 'can_id = 1\nreply_length = 7'))
    assert "motor[m]: AkNodeConfig: reply_length 7 is not 6 or 8" in msg
    msg = load_error(tmp_path, fmu_head() + SETPOINT_MOTOR.replace('can_id = 1', 'can_id = 1\nranges = "AK99"'))
    assert "motor[m].ranges: unknown MIT range set 'AK99'" in msg


def test_node_options_reach_aknodeconfig(tmp_path):
    text = SETPOINT_MOTOR.replace('can_id = 1', 'can_id = 5\nreply_length = 6\nwatchdog_timeout = 0.05\n'
                                  'ranges = { base = "AK80-9", t_min = -83.0, t_max = 83.0 }\n'
                                  'thermal = { ambient_c = 30.0 }')
    m = load_wiring(write(tmp_path, fmu_head() + text)).motors[0]
    cfg = AkNodeConfig(**m.node_options)
    assert (cfg.motor_id, cfg.reply_length, cfg.watchdog_timeout) == (5, 6, 0.05)
    r = ak.mit_ranges(cfg.ranges)
    assert (r.t_min, r.t_max, r.p_max, r.v_max) == (-83.0, 83.0, 12.5, 50.0)
    assert cfg.thermal.ambient_c == 30.0


@pytest.mark.parametrize("ids, problem", [
    ((1, 1), "duplicate CAN ID 0x1"),
    ((1, 0x110), "CAN ID 0x110 is the encoder knee_l sensor frame's ID"),
    ((1, 0x121), "CAN ID 0x121 is the imu accel sensor frame's ID"),
    ((1, 0), "motor[m1].can_id: 0 (0x0) not in 1..255"),
    ((1, 300), "motor[m1].can_id: 300 (0x12C) not in 1..255: the AK80-9's CAN ID is one byte"),
    ((1, 0x800), "motor[m1].can_id: 2048 (0x800) not in 1..255"),
])
def test_can_id_rules(tmp_path, ids, problem):
    text = fmu_head() + "".join(SETPOINT_MOTOR.replace('name = "m"', f'name = "m{i}"')
                                .replace("can_id = 1", f"can_id = {cid}") for i, cid in enumerate(ids))
    assert problem in load_error(tmp_path, text)


def test_duplicate_motor_name(tmp_path):
    text = fmu_head() + SETPOINT_MOTOR + SETPOINT_MOTOR.replace("can_id = 1", "can_id = 2")
    assert "motor[m].name: duplicate motor name 'm'" in load_error(tmp_path, text)


def test_interface_rules(tmp_path):
    msg = load_error(tmp_path, fmu_head() + SETPOINT_MOTOR.replace('p_des = "p_des"\n', ''))
    assert "motor[m].command.p_des: missing: the setpoint interface needs p_des, v_des, kp, kd, tau_ff" in msg
    torque_no_tau = fmu_head() + '[[motor]]\nname = "m"\ncan_id = 1\ninterface = "torque"\n' \
        '[motor.command]\n[motor.state]\nq = "q"\ndq = "dq"\n'
    assert "motor[m].command.tau: missing: the torque interface needs tau" in load_error(tmp_path, torque_no_tau)
    msg = load_error(tmp_path, torque_no_tau.replace("[motor.command]", '[motor.command]\ntau = "t"\nkp = "kp"'))
    assert "motor[m].command.kp: not a quantity of the torque interface (valid: tau)" in msg
    msg = load_error(tmp_path, fmu_head() + SETPOINT_MOTOR.replace('can_id = 1', 'can_id = 1\ninterface = "current"'))
    assert "motor[m].interface: 'current': one of setpoint, torque" in msg


def test_law_substep_rules(tmp_path):
    base = fmu_head() + '[[motor]]\nname = "m"\ncan_id = 1\ninterface = "torque"\nLAW\n' \
        '[motor.command]\ntau = "t"\n[motor.state]\nq = "q"\ndq = "dq"\n'
    msg = load_error(tmp_path, base.replace("LAW", "law_substep = 0.0003"))
    assert "motor[m].law_substep: 0.0003 s does not divide the master step 0.001 s" in msg
    msg = load_error(tmp_path, base.replace("LAW", "law_substep = 0.002"))
    assert "does not divide the master step" in msg
    w = load_wiring(write(tmp_path, base.replace("LAW", "law_substep = 0.00025")))
    assert w.motors[0].law_substep == 0.00025
    w = load_wiring(write(tmp_path, base.replace("LAW", "")))
    assert w.motors[0].law_substep == 0.001                   # default: the master step
    msg = load_error(tmp_path, fmu_head() + SETPOINT_MOTOR.replace('can_id = 1', 'can_id = 1\nlaw_substep = 0.0005'))
    assert "only a torque-interface motor evaluates the MIT law" in msg


def test_var_spec_rules(tmp_path):
    msg = load_error(tmp_path, fmu_head() + SETPOINT_MOTOR.replace('kp = "kp"', 'kp = { var = "kp", sign = 2 }'))
    assert "motor[m].command.kp.sign: must be 1 or -1" in msg
    msg = load_error(tmp_path, fmu_head() + SETPOINT_MOTOR.replace('kp = "kp"', 'kp = { var = "kp", scale = 0 }'))
    assert "motor[m].command.kp.scale: must not be 0" in msg
    msg = load_error(tmp_path, fmu_head() + SETPOINT_MOTOR.replace('kp = "kp"', 'kp = { var = "kp", gain = 2 }'))
    assert "motor[m].command.kp.gain: unknown key" in msg
    msg = load_error(tmp_path, fmu_head() + SETPOINT_MOTOR.replace('kp = "kp"',
                                                                   'kp = { var = "kp", torque_constant = 1 }'))
    assert "motor[m].command.kp.torque_constant: only a torque can be carried as a current" in msg


def test_sensor_rules(tmp_path):
    msg = load_error(tmp_path, fmu_head() + '[[encoder]]\njoint = "hip_l"\nvar = "q"\n')
    assert "encoder[hip_l].joint: unknown joint 'hip_l'" in msg and "knee_l" in msg
    msg = load_error(tmp_path, fmu_head() + '[[encoder]]\njoint = "knee_l"\nvar = "q"\n' * 2)
    assert "joint 'knee_l' has more than one encoder" in msg
    msg = load_error(tmp_path, fmu_head() + '[[encoder]]\njoint = "knee_l"\nvar = "q"\nperiod = 0\n')
    assert "encoder[knee_l].period: must be > 0" in msg
    msg = load_error(tmp_path, fmu_head() + '[imu]\npitch = "a"\nrate = "b"\nax = "c"\n')
    assert "imu.az: missing: the IMU sends pitch, rate, ax, az" in msg
    msg = load_error(tmp_path, fmu_head() + '[encoder]\njoint = "knee_l"\nvar = "q"\n')
    assert "write [[encoder]], not [encoder]" in msg


def test_bus_validated_as_busconfig(tmp_path):
    msg = load_error(tmp_path, fmu_head() + "[bus]\nbitrate = 5000000\n")
    assert "bus: bitrate 5000000: classical CAN runs 1 kbit/s .. 1 Mbit/s" in msg
    msg = load_error(tmp_path, fmu_head() + '[bus]\nclock = "wallclock"\n')
    assert "bus: clock 'wallclock'" in msg
    msg = load_error(tmp_path, fmu_head() + '[bus]\nchannel = "a b"\n')
    assert "bad channel name" in msg
    msg = load_error(tmp_path, fmu_head() + '[bus]\nfaults = { no_such_fault = 1 }\n')
    assert msg.startswith(str(tmp_path / "w.toml") + ": bus.faults.no_such_fault: unknown key")
    msg = load_error(tmp_path, fmu_head() + '[bus]\nfaults = { los = 0.1 }\n')
    assert "bus.faults.los: unknown key; did you mean 'loss'?" in msg
    msg = load_error(tmp_path, fmu_head() + '[[fault]]\nat = 1.0\nmotor_falt = 3\n')
    assert "fault[0].motor_falt: unknown key; did you mean 'motor_fault' or 'motor'?" in msg
    msg = load_error(tmp_path, fmu_head() + '[bus]\nfaults = { loss = 2.0 }\n')
    assert "bus: fault loss=2.0: a probability in [0, 1]" in msg
    msg = load_error(tmp_path, fmu_head() + '[bus]\nfaults = [1]\n')
    assert "bus.faults: must be a table of faults" in msg
    w = load_wiring(write(tmp_path, fmu_head() + '[bus]\nfaults = { loss = 0.01, ids = [1, 2] }\n'))
    assert w.bus["faults"] == {"loss": 0.01, "ids": [1, 2]}
    msg = load_error(tmp_path, fmu_head() + '[bus]\nsped = 1\n')
    assert "bus.sped: unknown key; did you mean 'seed'?" in msg
    w = load_wiring(write(tmp_path, fmu_head() + '[bus]\nseed = 7\n'))
    assert w.bus["clock"] == "lockstep" and w.bus["seed"] == 7 and w.bus["channel"] is None


def test_controller_placeholders(tmp_path):
    msg = load_error(tmp_path, fmu_head() + '[controller]\ncommand = ["x", "--chan", "{chanel}"]\n')
    assert "controller.command: unknown placeholder {chanel} in '{chanel}'; did you mean 'channel'?" in msg
    assert "must be a non-empty list" in load_error(tmp_path, fmu_head() + '[controller]\ncommand = []\n')
    w = load_wiring(write(tmp_path, fmu_head() + '[controller]\ncommand = "ctl --ch {channel} --run {run}"\n'
                          'cwd = "sub"\nenv = { A = "1" }\n'))
    assert w.controller["command"] == ["ctl", "--ch", "{channel}", "--run", "{run}"]
    assert w.controller["cwd"] == str(tmp_path / "sub") and w.controller["env"] == {"A": "1"}


def test_start_schema(tmp_path):
    msg = load_error(tmp_path, fmu_head() + '[fmu.start]\narm = { value = 1, units = "m" }\n')
    assert "fmu.start.arm.units: unknown key; did you mean 'unit'?" in msg
    msg = load_error(tmp_path, fmu_head() + '[fmu.start]\narm = [1, 2]\n')
    assert "fmu.start.arm: must be a number, boolean or string" in msg
    for text in ("nan", "inf", "{ value = -inf, unit = \"m\" }"):   # a number, not finite
        msg = load_error(tmp_path, fmu_head() + f'[fmu.start]\narm = {text}\n')
        assert "fmu.start.arm: must be a finite number, got" in msg, msg


def test_fmu_path_missing_file(tmp_path):
    w = load_wiring(write(tmp_path, fmu_head()))
    with pytest.raises(WiringError, match=r"fmu\.path: FMU file not found: .*plant\.fmu"):
        w.fmu_path()


def test_not_an_fmu(tmp_path):
    (tmp_path / "plant.fmu").write_bytes(b"not a zip")
    w = load_wiring(write(tmp_path, fmu_head()))
    with pytest.raises(WiringError, match=r"fmu: cannot read the model description of .*plant\.fmu"):
        w.bind()
    with pytest.raises(WiringError, match=r"fmu: cannot read the model description"):
        w.bind(tmp_path / "plant.fmu")


def test_fmu_model_build_failure_is_one_line(tmp_path):
    w = load_wiring(write(tmp_path, '[fmu]\nmodel = "no_such_model"\nstep = 0.001\n'))
    with pytest.raises(WiringError) as e:
        w.fmu_path(build_dir=tmp_path / "fmu")
    assert "fmu.model: building model 'no_such_model' failed" in str(e.value)
    assert "\n" not in str(e.value)


# ---------------------------------------------------------------------------------------------
# binding errors (against the written model description)
# ---------------------------------------------------------------------------------------------

def test_unknown_variable_suggests(tmp_path, synth_md):
    msg = bind_error(tmp_path, fmu_head() + SETPOINT_MOTOR.replace('kd = "kd"', 'kd = "kdd"'), synth_md)
    assert "motor[m].command.kd: unknown FMU variable 'kdd'; did you mean 'kd'?" in msg


def test_causality_rules(tmp_path, synth_md):
    msg = bind_error(tmp_path, fmu_head() + SETPOINT_MOTOR.replace('kd = "kd"', 'kd = "q"'), synth_md)
    assert "'q' has causality 'output'" in msg and "must be an input or a tunable parameter" in msg
    msg = bind_error(tmp_path, fmu_head() + SETPOINT_MOTOR.replace('kd = "kd"', 'kd = "arm"'), synth_md)
    assert "'arm' has causality 'parameter' (variability 'fixed')" in msg
    w = load_wiring(write(tmp_path, fmu_head() + SETPOINT_MOTOR.replace('kd = "kd"', 'kd = "gain_tunable"')))
    assert w.bind(synth_md).motors[0].command["kd"].causality == "parameter"   # tunable: accepted
    msg = bind_error(tmp_path, fmu_head() + SETPOINT_MOTOR.replace('q = "q"', 'q = "p_des"'), synth_md)
    assert "motor[m].state.q: 'p_des' has causality 'input': a state or sensor reading must be an output or a local" in msg


def test_unit_errors(tmp_path, synth_md):
    msg = bind_error(tmp_path, fmu_head() + SETPOINT_MOTOR.replace('q = "q"', 'q = "len_out"'), synth_md)
    assert "motor[m].state.q: cannot convert rad to 'len_out''s unit 'm' (m)" in msg
    msg = bind_error(tmp_path, fmu_head() + SETPOINT_MOTOR.replace('kd = "kd"', 'kd = { var = "kd", unit = "N*m/rad" }'),
                     synth_md)
    assert "cannot convert N*m*s/rad to 'kd''s unit 'N*m/rad'" in msg
    msg = bind_error(tmp_path, fmu_head() + SETPOINT_MOTOR.replace('q = "q"', 'q = { var = "q", unit = "deg" }'),
                     synth_md)
    assert "motor[m].state.q.unit: the wiring says 'q' is in 'deg' but the FMU declares 'deg_from_top'" in msg
    msg = bind_error(tmp_path, fmu_head() + SETPOINT_MOTOR.replace('tau_ff = "tau_ff"', 'tau_ff = "current"'),
                     synth_md)
    assert "cannot convert N*m to 'current''s unit 'mA' (A) (give torque_constant = N*m per A)" in msg
    msg = bind_error(tmp_path, fmu_head() + SETPOINT_MOTOR.replace(
        'tau_ff = "tau_ff"', 'tau_ff = { var = "tau_ff", torque_constant = 1.0 }'), synth_md)
    assert "tau_ff.torque_constant: 'tau_ff' is in Nm (N*m), not a current" in msg
    msg = bind_error(tmp_path, fmu_head() + SETPOINT_MOTOR.replace('kd = "kd"', 'kd = { var = "kd", unit = "blorp" }'),
                     synth_md)
    assert "motor[m].command.kd: unit 'blorp' is not understood" in msg


def test_boolean_rules(tmp_path, synth_md):
    msg = bind_error(tmp_path, fmu_head() + SETPOINT_MOTOR.replace('enable = "enable"', 'enable = { var = "enable", scale = 2 }'),
                     synth_md)
    assert "motor[m].command.enable: Boolean 'enable' bound with gain 2, bias 0: a Boolean takes only 0/1" in msg
    msg = bind_error(tmp_path, fmu_head() + SETPOINT_MOTOR.replace('enable = "enable"', 'enable = { var = "enable", offset = 1 }'),
                     synth_md)
    assert "a Boolean takes only 0/1" in msg
    msg = bind_error(tmp_path, fmu_head() + SETPOINT_MOTOR.replace('enable = "enable"\n', '')
                     .replace('kd = "kd"', 'kd = "enable"'), synth_md)
    assert "'enable' is a Boolean; only enable can be one" in msg
    msg = bind_error(tmp_path, fmu_head() + SETPOINT_MOTOR.replace('kd = "kd"', 'kd = "label"'), synth_md)
    assert "'label' is a String: a bound variable must be one of Boolean, Enumeration, Integer, Real" in msg


def test_one_variable_written_twice(tmp_path, synth_md):
    text = fmu_head() + SETPOINT_MOTOR + SETPOINT_MOTOR.replace('name = "m"', 'name = "n"').replace("can_id = 1", "can_id = 2")
    msg = bind_error(tmp_path, text, synth_md)
    assert "motor[n].command.p_des: 'p_des' is already written by motor[m].command.p_des" in msg


def test_node_ranges_against_fmu_bounds(tmp_path, synth_md):
    wide = SETPOINT_MOTOR.replace('can_id = 1', 'can_id = 1\nranges = { base = "AK80-9", t_min = -30.0, t_max = 30.0 }')
    msg = bind_error(tmp_path, fmu_head() + wide, synth_md)
    assert "motor[m].ranges: the node's tau_ff range [-30, 30]" in msg and "exceeds 'tau_ff''s bounds [-18, 18]" in msg
    narrow = SETPOINT_MOTOR.replace('can_id = 1', 'can_id = 1\nranges = { base = "AK80-9", t_min = -10.0, t_max = 10.0 }')
    b = load_wiring(write(tmp_path, fmu_head() + narrow)).bind(synth_md)
    assert any("tau_ff range [-10, 10]" in x and "narrower" in x for x in b.warnings)


def test_torque_motor_law_range_against_fmu_bounds(tmp_path, synth_md):
    # +-18 N m at 0.5 N m/A is +-36 A: past the FMU's +-30000 mA
    msg = bind_error(tmp_path, str(_torque_wiring(tmp_path, '{ var = "current", torque_constant = 0.5 }')
                                   .read_text()), synth_md)
    assert "motor[m].ranges: the node's tau range [-18, 18] (AK80-9) exceeds 'current''s bounds [-15, 15] (SI)" in msg
    b = load_wiring(_torque_wiring(tmp_path, '{ var = "current", torque_constant = 0.6 }')).bind(synth_md)
    assert b.motors[0].command["tau"].si_bounds() == (pytest.approx(-18.0), pytest.approx(18.0))


def test_fmi_version_and_start_values(tmp_path, synth_md):
    msg = bind_error(tmp_path, fmu_head("fmi = 3"), synth_md)
    assert "fmu.fmi: the wiring asks for FMI 3 but FMU 'synth' is FMI 2.0" in msg
    b = load_wiring(write(tmp_path, fmu_head() + '[fmu.start]\narm = { value = 25, unit = "cm" }\n'
                          'mode = 2\nlabel = "abc"\ngain_tunable = 3\n')).bind(synth_md)
    assert b.start == [(13, "Real", pytest.approx(0.25)), (11, "Integer", 2), (12, "String", "abc"),
                       (14, "Real", 3.0)]
    for text, problem in [
        ('q = 1.0', "'q' has causality 'output', variability 'continuous': it takes no start value"),
        ('arm = 0.001', "0.001 outside 'arm''s range [0.01, None]"),
        ('mode = 1.5', "'mode' is an Integer, 1.5 is not a whole number"),
        ('arm = "x"', "'arm' is a Real, got the string 'x'"),
        ('arm = { value = 1, unit = "s" }', "cannot convert 's' (s) to 'arm''s unit 'm' (m)"),
        ('kd = { value = 1, unit = "N*m*s/rad" }', "'kd' declares no unit to convert"),
        ('armm = 1.0', "unknown FMU variable 'armm'; did you mean 'arm'?"),
    ]:
        msg = bind_error(tmp_path, fmu_head() + "[fmu.start]\n" + text + "\n", synth_md)
        assert problem in msg, (text, msg)


def test_record_rules(tmp_path, synth_md):
    b = load_wiring(write(tmp_path, fmu_head())).bind(synth_md)
    assert b.record == ["q", "dq", "tau", "len_out"]                # default: every output
    assert b.record_vars[0] == ("q", 7, "Real")
    msg = bind_error(tmp_path, fmu_head() + '[record]\noutputs = ["q", "taw"]\n', synth_md)
    assert "record.outputs: unknown FMU variable 'taw'; did you mean 'tau'?" in msg
    msg = bind_error(tmp_path, fmu_head() + '[record]\noutputs = ["p_des"]\n', synth_md)
    assert "'p_des' has causality 'input': record outputs, calculated parameters or locals" in msg


def test_no_cosimulation_interface(tmp_path):
    from fmpy import read_model_description
    x = tmp_path / "me.xml"
    x.write_text(SYNTH_XML.replace('<CoSimulation modelIdentifier="synth"/>',
                                   '<ModelExchange modelIdentifier="synth"/>'))
    md = read_model_description(str(x))
    msg = bind_error(tmp_path, fmu_head(), md)
    assert "has no Co-Simulation interface" in msg


def test_shipped_wirings_parse():
    names = sorted(p.stem for p in WIRINGS_DIR.glob("*.toml"))
    assert names == ["example_user_fmu", "joint_bench", "m03"]
    for n in names:
        load_wiring(shipped_wiring(n))
    with pytest.raises(WiringError, match="no shipped wiring 'm3'; shipped: example_user_fmu, joint_bench, m03"):
        shipped_wiring("m3")


def test_find_wiring_takes_a_path_relative_to_its_base_or_a_shipped_name(tmp_path, monkeypatch):
    """A wiring reference: a file relative to the folder given (a sweep spec's) or to the working
    directory, else a plain name of a shipped wiring; a missing file names itself and the
    shipped ones, and a path with a folder or a .toml suffix is never taken for a shipped name."""
    from can_emulator.wiring import find_wiring
    (tmp_path / "spec").mkdir()
    mine = tmp_path / "spec" / "mine.toml"
    mine.write_text("")
    assert find_wiring("mine.toml", base=tmp_path / "spec") == mine.resolve()
    monkeypatch.chdir(tmp_path)
    assert find_wiring("spec/mine.toml") == Path("spec/mine.toml")
    assert find_wiring("m03", base=tmp_path / "spec") == shipped_wiring("m03")
    (tmp_path / "spec" / "m03.toml").write_text("")          # a file of that name comes first
    assert find_wiring("m03.toml", base=tmp_path / "spec") == (tmp_path / "spec" / "m03.toml")
    for ref in ("nowhere.toml", "sub/m03", "m3"):
        with pytest.raises(WiringError, match=r"wiring file not found \(shipped wirings, by "
                                              r"name: example_user_fmu, joint_bench, m03\)"):
            find_wiring(ref, base=tmp_path / "spec")


def test_shipped_motor_nodes_deliver_their_range_without_tripping():
    """A node's over-current trip sits above the current of its MIT range's peak torque, so the
    law's clamp, not a latched fault, bounds the torque (the AK80-9 default: 25 A against
    17.4 A for 18 N*m; the M03 hip: 83 N*m needs 80 A)."""
    from can_emulator import ak_protocol as ak
    from can_emulator.ak_node import AkNodeConfig
    seen = 0
    for n in ("example_user_fmu", "joint_bench", "m03"):
        for m in load_wiring(shipped_wiring(n)).motors:
            cfg = AkNodeConfig(**m.node_options)
            if cfg.overcurrent_a is None:
                continue
            peak = max(abs(ak.mit_ranges(cfg.ranges).t_min), abs(ak.mit_ranges(cfg.ranges).t_max))
            assert cfg.overcurrent_a * cfg.torque_per_amp > peak, (n, m.name, cfg.overcurrent_a, peak)
            seen += 1
    assert seen >= 8


FMI3_XML = """<?xml version="1.0" encoding="UTF-8"?>
<fmiModelDescription fmiVersion="3.0" modelName="arr" instantiationToken="{abc}">
  <CoSimulation modelIdentifier="arr"/>
  <ModelVariables>
    <Float64 name="time" valueReference="0" causality="independent" variability="continuous"/>
    <Float64 name="u" valueReference="1" causality="input" start="0 0"><Dimension start="2"/></Float64>
    <Float32 name="f32" valueReference="2" causality="input" start="0"/>
    <Int8 name="i8" valueReference="3" causality="input" start="0"/>
    <Float64 name="y" valueReference="4" causality="output"/>
    <Float64 name="dy" valueReference="5" causality="output"/>
    <Float64 name="t" valueReference="6" causality="input" start="0"/>
  </ModelVariables>
  <ModelStructure><Output valueReference="4"/><Output valueReference="5"/></ModelStructure>
</fmiModelDescription>
"""


def test_fmi3_types_and_arrays(tmp_path):
    from fmpy import read_model_description
    x = tmp_path / "md3.xml"
    x.write_text(FMI3_XML)
    md = read_model_description(str(x))
    base = fmu_head() + '[[motor]]\nname = "m"\ncan_id = 1\ninterface = "torque"\n' \
        '[motor.command]\ntau = "TAU"\n[motor.state]\nq = "y"\ndq = "dy"\n'
    assert load_wiring(write(tmp_path, base.replace("TAU", "t"))).bind(md).motors[0].command["tau"].type == "Float64"
    msg = bind_error(tmp_path, base.replace("TAU", "u"), md)
    assert "motor[m].command.tau: 'u' is an array (shape (2,)): bind a scalar" in msg
    msg = bind_error(tmp_path, base.replace("TAU", "f32"), md)
    assert "'f32' is a Float32: a bound variable must be one of Boolean, Float64, Int32" in msg
    msg = bind_error(tmp_path, base.replace("TAU", "i8"), md)
    assert "'i8' is a Int8" in msg
    msg = bind_error(tmp_path, fmu_head() + "[fmu.start]\nu = 1.0\n", md)
    assert "fmu.start.u: 'u' is an array (shape (2,)): start values are for scalars" in msg
    msg = bind_error(tmp_path, fmu_head() + "[fmu.start]\nf32 = 1.0\n", md)
    assert "fmu.start.f32: 'f32' is a Float32: a start value can be set on Boolean, Float64, Int32, String" in msg


def test_figure_schema(tmp_path):
    ok = fmu_head() + '[[figure]]\nfile = "a.png"\nsignals = ["q*"]\n' \
        'derived.err = { a = "p_des", b = "q", scale = 0.5 }\n'
    (f,) = load_wiring(write(tmp_path, ok)).figures
    assert f == {"file": "a.png", "title": "a.png", "ylabel": "", "signals": ["q*"],
                 "derived": {"err": {"a": "p_des", "b": "q", "scale": 0.5}}}
    for text, problem in [
        ('file = "../x.png"\nsignals = ["q"]', "figure[0].file: '../x.png': a plain file name ending .png"),
        ('file = "x.svg"\nsignals = ["q"]', "figure[0].file: 'x.svg': a plain file name ending .png"),
        ('signals = ["q"]', "figure[0].file: missing (required)"),
        ('file = "x.png"', "figure[0]: needs signals = [...] or derived"),
        ('file = "x.png"\nsignal = ["q"]', "figure[0].signal: unknown key; did you mean 'signals'?"),
        ('file = "x.png"\nderived.e = { a = "q" }', "figure[0].derived.e.b: missing (required)"),
        ('file = "x.png"\nsignals = "q"', "figure[0].signals: must be a list"),
    ]:
        assert problem in load_error(tmp_path, fmu_head() + "[[figure]]\n" + text + "\n"), text
    twice = fmu_head() + '[[figure]]\nfile = "a.png"\nsignals = ["q"]\n' * 2
    assert "figure[1].file: 'a.png' is written by figure[0] too" in load_error(tmp_path, twice)


def test_figure_signals_against_the_recorded_ones(tmp_path, synth_md):
    def text(fig):
        return fmu_head() + SETPOINT_MOTOR + "[[figure]]\nfile = \"f.png\"\n" + fig + "\n"
    b = load_wiring(write(tmp_path, text('signals = ["q", "d*", "zz*"]\nderived.e = { a = "p_des", b = "q" }'))).bind(synth_md)
    assert b.figures[0]["derived"]["e"] == {"a": "p_des", "b": "q", "scale": 1.0}
    assert b.warnings == ["figure[0].signals: 'zz*' matches no recorded signal"]
    msg = bind_error(tmp_path, text('signals = ["taw"]'), synth_md)
    assert "figure[0].signals: 'taw' is not a recorded signal; did you mean 'tau'" in msg
    msg = bind_error(tmp_path, text('derived.e = { a = "p_dez", b = "q" }'), synth_md)
    assert "figure[0].derived.e.a: 'p_dez' is not a recorded signal; did you mean 'p_des'" in msg


# ---------------------------------------------------------------------------------------------
# [fmu] log: the FMU's debug logging
# ---------------------------------------------------------------------------------------------

def test_fmu_log_schema(tmp_path):
    assert load_wiring(write(tmp_path, fmu_head())).fmu_log is False        # default: off
    assert load_wiring(write(tmp_path, fmu_head("log = true"))).fmu_log is True
    assert load_wiring(write(tmp_path, fmu_head('log = ["a", "b"]'))).fmu_log == ["a", "b"]
    for bad in ('"logEvents"', "[]", '["a", ""]', "[1]", "1"):
        msg = load_error(tmp_path, fmu_head(f"log = {bad}"))
        assert "fmu.log: true, false or a non-empty list of log category names, got" in msg, msg
    msg = load_error(tmp_path, fmu_head('log = ["a", "b", "a"]'))
    assert msg.endswith("fmu.log: log category 'a' is named twice"), msg


@pytest.fixture(scope="module")
def synth_md_with_categories(tmp_path_factory):
    """synth with <LogCategories> logEvents and logSolver (synth_md declares none)."""
    from fmpy import read_model_description
    xml = SYNTH_XML.replace("</TypeDefinitions>", '</TypeDefinitions>\n  <LogCategories>'
                            '<Category name="logEvents"/><Category name="logSolver"/>'
                            '</LogCategories>', 1)
    assert xml != SYNTH_XML
    p = tmp_path_factory.mktemp("synth_log") / "modelDescription.xml"
    p.write_text(xml)
    return read_model_description(str(p))


def test_fmu_log_categories_against_the_fmus(tmp_path, synth_md, synth_md_with_categories):
    def bound(log, md):
        return load_wiring(write(tmp_path, fmu_head(log) + SETPOINT_MOTOR)).bind(md)
    md = synth_md_with_categories
    assert bound("", md).fmu_log is None and bound("log = false", md).fmu_log is None
    assert bound("log = true", md).fmu_log == []                # every category
    assert bound('log = ["logSolver"]', md).fmu_log == ["logSolver"]
    assert bound("", md).log_categories == ["logEvents", "logSolver"]
    msg = bind_error(tmp_path, fmu_head('log = ["logEvents", "logSolvr"]') + SETPOINT_MOTOR, md)
    assert msg.endswith("fmu.log: FMU 'synth' declares no log category 'logSolvr'; did you mean "
                        "'logSolver'? (it declares: logEvents, logSolver)"), msg
    # an FMU that declares none: true is loggingOn with no list (FMI: all); a list is an error
    assert bound("log = true", synth_md).fmu_log == []
    assert "fmu log: logSolver (the FMU declares: logEvents, logSolver)" in \
        describe(bound('log = ["logSolver"]', md)).splitlines()    # (m03 wiring check)
    assert "fmu log: every category (the FMU declares: no categories)" in \
        describe(bound("log = true", synth_md)).splitlines()
    msg = bind_error(tmp_path, fmu_head('log = ["logEvents"]') + SETPOINT_MOTOR, synth_md)
    assert msg.endswith("fmu.log: FMU 'synth' declares no log categories (no <LogCategories>), "
                        "so none can be named: give log = true (all its messages) or false"), msg
