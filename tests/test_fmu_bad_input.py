"""Every bad call or value gets the FMI error status and a logged message naming the problem, and
nothing already applied is lost: tried through fmpy's low-level FMU2Slave / FMU3Slave with a
logger callback, for both FMI versions."""
from __future__ import annotations

import ctypes
import math

import pytest
from fmpy.fmi1 import FMICallException

from fmu_harness import ERROR, OK, WARNING, Slave, pendulum_fmus  # noqa: F401  (fixture)

VERSIONS = [2, 3]


@pytest.fixture(params=VERSIONS, ids=lambda v: f"fmi{v}")
def slave(request, pendulum_fmus):
    s = Slave(pendulum_fmus[request.param])
    yield s
    s.close()


def running(slave):
    slave.init()
    return slave


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_non_finite_input_rejected_and_old_value_kept(slave, bad):
    running(slave)
    assert slave.set("joint.p_des", 0.5) == OK
    assert slave.set("joint.p_des", bad) == ERROR
    assert "joint.p_des" in slave.last_error() and "not finite" in slave.last_error()
    assert slave.get("joint.p_des") == 0.5
    assert slave.do_step(0.0, 1e-3) == OK   # the instance is still usable


def _warnings(slave) -> list[str]:
    return [m for st, _c, m in slave.messages if st == WARNING]


def test_out_of_range_input_is_clamped_with_a_warning_naming_its_range(slave):
    """A real AK80-9 can receive only values inside the protocol's ranges (its encoding clamps):
    a finite input outside its range is clamped with a Warning (an Error stopped FMI 2 masters,
    fmpy at p_des = 12.5000001); NaN/Inf stay Errors (test above)."""
    running(slave)
    assert slave.set("joint.kp", 1e6) == OK          # Warning: fmpy does not raise on it
    msg = _warnings(slave)[-1]
    assert "joint.kp" in msg and "outside its range [0, 500]" in msg and "clamped to 500" in msg
    assert slave.get("joint.kp") == 500.0


def test_set_is_atomic(slave):
    """A rejected value in a vector set leaves every value of that call unapplied."""
    running(slave)
    assert slave.set(["joint.kp", "joint.kd"], [10.0, math.nan]) == ERROR
    assert slave.get("joint.kp") == 0.0


@pytest.mark.parametrize("name,value", [("mass", -1.0), ("length", 0.0), ("gravity", -9.81),
                                        ("damping", -0.1)])
def test_negative_or_zero_physical_parameter_rejected(slave, name, value):
    assert slave.set(name, value) == ERROR
    assert name in slave.last_error() and "outside its range" in slave.last_error()


def test_fixed_parameter_after_initialisation(slave):
    running(slave)
    assert slave.set("mass", 1.0) == ERROR
    assert "mass is fixed" in slave.last_error()
    assert slave.set("damping", 0.2) == OK    # tunable
    assert slave.get("damping") == 0.2


@pytest.mark.parametrize("name", ["joint.q", "state.q.joint", "time"])
def test_outputs_states_time_are_read_only(slave, name):
    running(slave)
    # time is value reference 0 in both versions (FMI 2's description leaves it implicit)
    status = slave.set_vr([0], [1.0]) if name == "time" else slave.set(name, 1.0)
    assert status == ERROR
    assert name in slave.last_error() and "cannot be set" in slave.last_error()


def test_unknown_value_reference(slave):
    running(slave)
    assert slave.set_vr([9999], [1.0]) == ERROR
    assert "unknown value reference 9999" in slave.last_error()
    assert slave.get_vr([9999]) is None
    assert "unknown value reference 9999" in slave.last_error()


@pytest.mark.parametrize("h,words", [(0.0, "not positive"), (-1e-3, "not positive"),
                                     (math.nan, "must be finite"), (math.inf, "must be finite"),
                                     (1e6, "absurd"), (1e-300, "too small to advance")])
def test_bad_step_size(slave, h, words):
    running(slave)
    assert slave.do_step(0.0, 1e-3) == OK
    state_before = slave.get("state.q.joint")
    assert slave.do_step(1e-3, h) == ERROR
    assert words in slave.last_error(), slave.last_error()
    assert slave.get("state.q.joint") == state_before
    assert slave.do_step(1e-3, 1e-3) == OK    # a bad step does not break the instance


def test_communication_point_mismatch(slave):
    running(slave)
    assert slave.do_step(0.5, 1e-3) == ERROR
    assert "does not match the FMU's time" in slave.last_error()


def test_step_past_stop_time(slave):
    slave.init(stop_time=0.01)
    assert slave.do_step(0.0, 0.02) == ERROR
    assert "stop time" in slave.last_error()


def test_calls_in_wrong_order(slave):
    assert slave.do_step(0.0, 1e-3) == ERROR                 # before initialisation
    assert "must not be called in state Instantiated" in slave.last_error()
    assert slave.call("exitInitializationMode") == ERROR     # never entered
    assert "Initialization Mode" in slave.last_error()
    assert slave.call("terminate") == ERROR
    slave.init()
    assert slave.setup() == ERROR                            # initialise twice
    assert "Step Mode" in slave.last_error()
    assert slave.call("terminate") == OK
    assert slave.do_step(0.0, 1e-3) == ERROR                 # after terminate
    assert "Terminated" in slave.last_error()
    assert slave.call("reset") == OK                         # reset is always allowed
    slave.init()
    assert slave.do_step(0.0, 1e-3) == OK


def test_diverged_state_is_rolled_back_and_recoverable(slave):
    """A sub-step far beyond the stability limit (strong damping, 1 s sub-steps of the test
    plant's explicit RK4) makes the state non-finite: Error naming the state, state rolled back,
    then only inspection and recovery."""
    running(slave)
    assert slave.set(["joint.kp", "joint.kd", "joint.p_des", "damping"],
                     [50.0, 1.0, 1.0, 10.0]) == OK
    assert slave.do_step(0.0, 1e-3) == OK
    good = slave.get_state()
    q_good = slave.get("state.q.joint")
    assert slave.set("solver.substep", 1.0) == OK
    status = OK
    t = 1e-3
    for _ in range(200):   # |1 + h*lambda + ...| ~ 1e8 per step: overflow within ~40 steps
        status = slave.do_step(t, 1.0)
        if status != OK:
            break
        t += 1.0
    assert status == ERROR
    msg = slave.last_error()
    assert "diverged" in msg and ("state.q.joint =" in msg or "state.dq.joint =" in msg)
    assert "rolled back" in msg
    assert "physically absurd: beyond 1e6" in msg      # caught while still finite
    assert all(math.isfinite(v) for v in slave.get(["state.q.joint", "state.dq.joint"]))
    assert slave.do_step(t, 1e-3) == ERROR
    assert "Step Failed" in slave.last_error()
    assert slave.set_state(good) == OK                         # recovery from a saved state
    assert slave.set("solver.substep", 5e-4) == OK
    assert slave.get("state.q.joint") == q_good
    assert slave.do_step(1e-3, 1e-3) == OK
    slave.free_state(good)


def test_corrupt_serialized_state(slave):
    running(slave)
    state = slave.get_state()
    data = slave.serialize(state)
    for bad in (data[:-1], b"x" * len(data), data[:8] + b"\0" * (len(data) - 8)):
        with pytest.raises(Exception):
            slave.deserialize(bad)
        assert "deserializeFMUState" in slave.last_error()
    slave.free_state(state)


SNAPSHOT_HEADER = 88   # magic 8, format 4, data size 4, CRC-32 4, reserved 4, token 64
SNAPSHOT_CRC_AT = 16


def test_serialized_state_carries_a_checksum_and_a_flipped_bit_is_refused(slave):
    """A flipped bit in a state variable used to be accepted (base.z of M03 off by 2^k): the
    header carries the CRC-32 of the data (checked here against zlib's), and any change of the
    bytes is refused with a message."""
    import struct
    import zlib
    running(slave)
    state = slave.get_state()
    data = bytearray(slave.serialize(state))
    assert struct.unpack_from("<I", data, SNAPSHOT_CRC_AT)[0] == zlib.crc32(data[SNAPSHOT_HEADER:])
    q = slave.get("state.q.joint")
    at = data.find(struct.pack("<d", q), SNAPSHOT_HEADER)
    assert at > 0
    data[at + 6] ^= 0x01                      # one bit of the joint angle's exponent/mantissa
    with pytest.raises(Exception):
        slave.deserialize(bytes(data))
    assert "checksum mismatch" in slave.last_error()
    slave.free_state(state)


@pytest.mark.parametrize("bad", [-1.0, math.nan])
def test_serialized_state_with_bad_parameter_refused(slave, bad):
    """A serialized state is outside data: a negative (or NaN) mass in it is refused like a set
    call would refuse it, and the instance keeps its values."""
    import struct
    assert slave.set("mass", 1.2345678901) == OK      # a value that occurs once in the bytes
    running(slave)
    state = slave.get_state()
    data = bytearray(slave.serialize(state))
    at = data.find(struct.pack("<d", 1.2345678901))
    assert at > 0 and data.count(struct.pack("<d", 1.2345678901)) == 1
    data[at:at + 8] = struct.pack("<d", bad)
    # a crafted file: the checksum made to match (zlib's CRC-32 is the one the header carries),
    # so the range check is what refuses it
    import zlib
    struct.pack_into("<I", data, SNAPSHOT_CRC_AT, zlib.crc32(data[SNAPSHOT_HEADER:]))
    with pytest.raises(Exception):
        slave.deserialize(bytes(data))
    assert "corrupt state: mass" in slave.last_error()
    assert slave.get("mass") == 1.2345678901
    slave.free_state(state)


def test_wrong_guid_refused(pendulum_fmus):
    """An importer with a stale modelDescription (wrong token) gets no instance and a reason."""
    from fmpy import extract, read_model_description
    from fmpy.fmi2 import FMU2Slave
    md = read_model_description(str(pendulum_fmus[2]))
    d = extract(str(pendulum_fmus[2]))
    fmu = FMU2Slave(guid="{00000000-0000-0000-0000-000000000000}", unzipDirectory=d,
                    modelIdentifier=md.coSimulation.modelIdentifier, instanceName="x")
    with pytest.raises(Exception, match="Failed to instantiate"):
        fmu.instantiate()


def test_unsupported_types_and_interfaces(slave):
    running(slave)
    method = "getInteger" if slave.version == 2 else "getInt32"
    assert slave.call(method, [1]) == ERROR
    assert "no " in slave.last_error()


def test_logging_categories(slave):
    assert slave.call("setDebugLogging", True, ["logEvents"]) == OK
    running(slave)
    assert any("initialised" in m for _, _, m in slave.messages)
    assert slave.call("setDebugLogging", True, ["noSuchCategory"]) == ERROR
    assert "unknown log category" in slave.last_error()


def test_project_fmu_rejects_bad_values(fmu_files):
    """The same checks hold for a generated project model (the glue is generic): M03's motor
    inputs and physical parameters."""
    key = "m03_fmi3" if "m03_fmi3" in fmu_files else "joint_bench_fmi3"
    if key not in fmu_files:
        pytest.skip("no project FMU built")
    with Slave(fmu_files[key]) as s:
        names = (["payload_mass", "cable_EA", "contact_stiffness"] if key.startswith("m03")
                 else ["link_mass", "cable_EA"])
        for pname in names:     # a negative mass or stiffness
            assert s.set(pname, -3.0) == ERROR
            assert pname in s.last_error() and "outside its range" in s.last_error()
        s.init()
        first_input = next(v.name for v in s.md.modelVariables if v.causality == "input")
        assert s.set(first_input, math.nan) == ERROR
        assert first_input in s.last_error()
        assert s.do_step(0.0, 1e-3) == OK


def test_non_finite_output_is_a_logged_warning(tmp_path):
    """An output that cannot be evaluated at a finite state (here sqrt of a negative angle) is
    delivered as computed but with fmiWarning and a message naming it."""
    import dataclasses

    import casadi as ca

    from fmu_test_models import casadi_rk4_step, mit_pendulum
    from m03_plant.framework import Variable
    from m03_plant.fmu_build import build_fmu
    model = mit_pendulum("sqrt_pendulum")
    x, u, p = (ca.SX.sym(n, k) for n, k in (("x", model.nx), ("u", model.nu), ("p", model.np)))
    out = ca.Function("out", [x, u, p], [ca.vertcat(model.output_fn(x, u, p), ca.sqrt(x[0]))])
    model = dataclasses.replace(model, output_fn=out,
                                outputs=(*model.outputs, Variable("joint.sqrt_q", "1")))
    path = build_fmu(model, 3, tmp_path, step_function=casadi_rk4_step(model))
    with Slave(path) as s:
        s.init()
        assert s.get("joint.sqrt_q") > 0          # q starts at 0.3
        assert s.set(["joint.kp", "joint.p_des"], [50.0, -1.0]) == OK
        for k in range(300):
            assert s.do_step(k * 1e-3, 1e-3) == OK
        vr = (ctypes.c_uint32 * 1)(s.vr["joint.sqrt_q"])
        value = (ctypes.c_double * 1)()
        assert s.fmu.fmi3GetFloat64(s.fmu.component, vr, 1, value, 1) == WARNING
        assert math.isnan(value[0])
        warnings = [m for st, cat, m in s.messages if st == WARNING and cat == "logStatusWarning"]
        assert warnings and "joint.sqrt_q is not finite" in warnings[-1]


FUZZ = r"""
import math, random, sys
sys.path.insert(0, sys.argv[2])
from fmu_harness import Slave, OK, WARNING, ERROR
rng = random.Random(int(sys.argv[3]))
values = [0.0, 1.0, -1.0, 1e300, -1e300, math.nan, math.inf, -math.inf, 5e-324, 0.5, 500.0]
s = Slave(sys.argv[1])
names = list(s.vr)
t, saved, statuses = 0.0, [], set()
for i in range(1500):
    op = rng.randrange(9)
    if op <= 2:
        st = s.set(rng.choice(names), rng.choice(values))
    elif op == 3:
        st = s.setup(0.0, rng.choice([None, 1.0]))
    elif op == 4:
        st = s.call("exitInitializationMode")
    elif op == 5:
        h = rng.choice([1e-3, 0.0, -1e-3, math.nan, 10.0, 1e-300, 1e-4])
        st = s.do_step(t, h)
        if st == OK:
            t += h
    elif op == 6:
        saved.append(s.get_state()); st = OK
    elif op == 7 and saved:
        st = s.set_state(rng.choice(saved))
        t = s.get_vr([0])[0] if s.get_vr([0]) is not None else t
    else:
        st = rng.choice([lambda: s.call("terminate"), lambda: s.call("reset"),
                         lambda: (s.get(rng.choice(names)), OK)[1]])()
        if st == OK:
            t = 0.0 if s.get_vr([0]) is None else s.get_vr([0])[0]
    statuses.add(st)
assert statuses <= {OK, WARNING, ERROR}, statuses
assert all(isinstance(m, str) and m for _, _, m in s.messages)
print("survived", len(s.messages), sorted(statuses))
"""


@pytest.mark.parametrize("version", VERSIONS)
def test_random_call_sequences_never_crash(pendulum_fmus, version, tmp_path):
    """1500 random calls (bad values, bad steps, wrong order, state restores, resets) in a child
    process: it must survive (no crash, no Fatal) and every status is OK, Warning or Error."""
    import subprocess
    import sys
    from pathlib import Path
    script = tmp_path / "fuzz.py"
    script.write_text(FUZZ)
    for seed in (1, 2):
        r = subprocess.run([sys.executable, str(script), str(pendulum_fmus[version]),
                            str(Path(__file__).parent), str(seed)],
                           capture_output=True, text=True, timeout=300)
        assert r.returncode == 0, r.stderr[-2000:]
        assert "survived" in r.stdout


@pytest.mark.parametrize("version", VERSIONS)
def test_no_static_equilibrium_is_a_logged_warning(fmu_files, version):
    """Parameters for which the model finds no standing equilibrium (no ground stiffness, or a
    200 kg payload) leave the start at the guessed pose: exitInitializationMode says so with
    fmiWarning instead of starting silently out of balance. The default parameters start at rest
    with OK."""
    key = f"m03_fmi{version}"
    if key not in fmu_files:
        pytest.skip(f"{key}: model not in the registry yet")
    for params, expected in (({}, OK), ({"contact_stiffness": 0.0}, WARNING),
                             ({"payload_mass": 200.0}, WARNING)):
        with Slave(fmu_files[key]) as s:
            for name, value in params.items():
                assert s.set(name, value) == OK
            assert s.setup() == OK
            exit_init = getattr(s.fmu, f"fmi{version}ExitInitializationMode")
            assert exit_init(s.fmu.component) == expected, params
            warnings = [m for st, _, m in s.messages if st == WARNING]
            if expected == OK:
                assert not warnings
            else:
                assert warnings and "no static equilibrium" in warnings[-1]
                assert s.do_step(0.0, 1e-3) == OK     # still in Step Mode and usable


@pytest.mark.parametrize("version", VERSIONS)
@pytest.mark.parametrize("name,bad,quantity", [("total_mass", 3.9, "torso_mass = -0.06 kg"),
                                               ("total_mass", 1.0, "torso_mass = -2.96 kg"),
                                               ("misc_fraction_shank", 0.6, "misc_fraction_foot = -0.1 1"),
                                               ("motor_pulley_mass", 0.45, "ak80_housing_mass = -0.05 kg")])
def test_unphysical_derived_parameter_refused_at_initialisation(fmu_files, version, name, bad,
                                                                quantity):
    """A total mass below the legs' own masses makes the torso's mass (total_mass - legs)
    negative although total_mass is inside its own range (at 3.9 kg: -0.06 kg, with the mass
    matrix still positive definite): exitInitializationMode checks the model's derived
    quantities and refuses with Error naming the quantity, its value and the parameters it comes
    from, instead of simulating a negative mass. Corrected in Initialization Mode, it proceeds."""
    from m03_plant.params import default_path, load_params
    key = f"m03_fmi{version}"
    if key not in fmu_files:
        pytest.skip(f"{key}: model not in the registry yet")
    with Slave(fmu_files[key]) as s:
        good = load_params(default_path("m03")).value(name)
        assert s.set(name, bad) == OK                      # inside its own range
        assert s.setup() == OK
        assert s.call("exitInitializationMode") == ERROR
        msg = s.last_error()
        assert f"derived parameter {quantity} must be" in msg and name in msg, msg
        assert s.do_step(0.0, 1e-3) == ERROR                # not initialised
        assert s.set(name, good) == OK                     # fixed: still settable here
        assert s.call("exitInitializationMode") == OK, s.last_error()
        assert s.do_step(0.0, 1e-3) == OK


@pytest.mark.parametrize("version", VERSIONS)
@pytest.mark.parametrize("name,bad,limit", [("knee_l.kp", 600.0, 500.0), ("ankle_r.kd", 5.5, 5.0),
                                            ("knee_r.tau_ff", -18.5, -18.0),
                                            ("ankle_l.p_des", 12.5000001, 12.5),
                                            ("knee_l.v_des", -51.0, -50.0),
                                            ("hip_l.tau_ff", 84.0, 83.0), ("hip_r.kp", 501.0, 500.0)])
def test_m03_motor_commands_outside_the_mit_protocol_are_clamped(fmu_files, version, name, bad,
                                                                  limit):
    """The M03 FMU's motor inputs carry the AK80-9 MIT protocol ranges (hip: same protocol, its
    83 N*m peak for tau_ff): a command the motor could not encode is clamped to the range, as
    the motor's encoding does, with a Warning naming the range; the master goes on stepping."""
    from fmpy.fmi1 import FMICallException
    key = f"m03_fmi{version}"
    with Slave(fmu_files[key]) as s:
        s.init()
        vr = s.vr[name]
        setter = s.fmu.setReal if version == 2 else s.fmu.setFloat64
        setter([vr], [bad])                       # fmpy raises on Error, not on Warning
        assert s.get(name) == limit
        msg = _warnings(s)[-1]
        assert name in msg and "outside its range" in msg and f"clamped to {limit:g}" in msg
        assert s.do_step(0.0, 1e-3) == OK
        with pytest.raises(FMICallException):
            setter([vr], [math.inf])             # not finite: still an Error
        assert s.get(name) == limit


@pytest.mark.parametrize("version", VERSIONS)
def test_m03_divergence_is_caught_before_it_overflows(fmu_files, version):
    """With solver.substep 0.05 s (100x the default) the M03 integration diverges; the base used
    to fly to 3e9 m with status OK. A state beyond 1e6 (no run of these plants gets there) is a
    divergence: Error naming the state, rolled back, still finite."""
    with Slave(fmu_files[f"m03_fmi{version}"]) as s:
        s.init()
        assert s.set("solver.substep", 0.05) == OK, s.last_error()
        status, t = OK, 0.0
        for _ in range(400):
            status = s.do_step(t, 0.05)
            if status != OK:
                break
            t += 0.05
            assert abs(s.get("base.z")) < 1e6
        # (whether this scheme diverges at 0.05 s depends on the integrator; what must hold is
        # that it never reports OK with an absurd state, and that a divergence is named)
        if status != OK:
            assert status == ERROR
            msg = s.last_error()
            assert "diverged" in msg and "rolled back" in msg, msg
            assert all(math.isfinite(v) for v in s.get(["base.x", "base.z", "base.pitch"]))


@pytest.mark.parametrize("version", [2, 3])
def test_m03_build_time_constants_cannot_be_set(fmu_files, version):
    """The MIT protocol ranges are read when the model is built (they are the inputs' min/max):
    the FMU declares them local constants and refuses to set them in every state, so no
    importer can pretend to change them."""
    key = f"m03_fmi{version}"
    if key not in fmu_files:
        pytest.skip(f"{key}: model not in the registry yet")
    with Slave(fmu_files[key]) as s:
        for name in ("ak80_mit_p_max", "hip_mit_t_max"):
            v = s.variables[name]
            assert (v.causality, v.variability, v.initial) == ("local", "constant", "exact")
            assert s.set(name, float(v.start)) == ERROR
            assert "is a constant of this FMU" in s.last_error() and name in s.last_error()
        s.init()
        assert s.get("ak80_mit_p_max") == 12.5
        assert s.set("ak80_mit_p_max", 10.0) == ERROR


@pytest.mark.parametrize("version", [2, 3])
def test_m03_enable_is_a_boolean(fmu_files, version):
    """``m.enable`` is an FMI Boolean: set through the Boolean functions, and a Real/Float64
    access to it is an Error naming the type (and the reverse)."""
    key = f"m03_fmi{version}"
    if key not in fmu_files:
        pytest.skip(f"{key}: model not in the registry yet")
    with Slave(fmu_files[key]) as s:
        s.init()
        assert s.get("knee_l.enable") == 1.0
        assert s.set("knee_l.enable", 0.0) == OK and s.get("knee_l.enable") == 0.0
        assert s.set_vr([s.vr["knee_l.enable"]], [1.0]) == ERROR
        assert "knee_l.enable" in s.last_error() and "is a Boolean, not a Float64" in s.last_error()
        assert s.call("setBoolean", [s.vr["knee_l.kp"]], [True]) == ERROR
        assert "is a Float64, not a Boolean" in s.last_error()
        assert s.get("knee_l.enable") == 0.0   # nothing applied
        assert s.do_step(0.0, 1e-3) == OK
        assert s.get("knee_l.tau") == 0.0      # off: no torque


def test_one_getter_call_reads_what_single_reads_do_and_fails_at_a_bad_reference(slave):
    """Every Float64 variable (time, inputs, parameters, states, outputs) read in one call, in a
    mixed order, equals each read alone — in initialisation mode (the states the start state
    x0(p), computed for the call) and after a step; a value reference that is not a Float64's
    in the middle fails the call naming it, the values before it read."""
    real = "Real" if slave.version == 2 else "Float64"
    vrs = [v.valueReference for v in slave.md.modelVariables if v.type == real]
    vrs = vrs[1::2] + vrs[::2]
    causalities = {v.causality for v in slave.md.modelVariables if v.type == real}
    assert {"input", "parameter", "output", "local"} <= causalities, causalities
    assert slave.setup() == OK, slave.last_error()
    for stage in ("initialisation", "step"):
        if stage == "step":
            assert slave.call("exitInitializationMode") == OK
            assert slave.do_step(0.0, 1e-3) == OK
        together = slave.get_vr(vrs)
        assert together is not None, slave.last_error()
        assert together == [slave.get_vr([vr])[0] for vr in vrs], stage
    bad = max(v.valueReference for v in slave.md.modelVariables) + 1
    n = len(vrs) // 2
    values = (ctypes.c_double * len(vrs))()
    refs = (ctypes.c_uint32 * (len(vrs) + 1))(*vrs[:n], bad, *vrs[n:])
    getter = slave.fmu.fmi2GetReal if slave.version == 2 else slave.fmu.fmi3GetFloat64
    args = (slave.fmu.component, refs, len(refs), values) + ((len(refs),) if slave.version == 3
                                                             else ())
    with pytest.raises(FMICallException) as failed:
        getter(*args)
    assert failed.value.status == ERROR
    assert f"unknown value reference {bad}" in slave.last_error()
    assert list(values)[:n] == together[:n]
