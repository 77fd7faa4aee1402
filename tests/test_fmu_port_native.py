"""The master's compiled FMI path (FmuPort.set_inputs / step_read through native/m03_frame.c)
against the same port's Python path (one fmpy ctypes call per FMI function, values converted in
Python): the same FMU driven by the same inputs gives bit-identical outputs, FMI 2 and FMI 3,
with Float64 and Boolean inputs (FMI 2 Booleans are integers: their inputs take the Python path,
the step and the outputs the compiled one); a failing call is reported by name either way."""
from __future__ import annotations

import random

import numpy as np
import pytest

from can_emulator.fmu_port import FmuError, FmuPort
from can_emulator.wiring import WIRINGS_DIR, load_wiring


def _ports(fmu):
    bound = load_wiring(WIRINGS_DIR / "m03.toml").bind(fmu_path=fmu)
    inputs = [(vb.name, vb.vr, vb.type) for mb in bound.motors for vb in mb.command.values()]
    outputs = list(bound.record_vars)
    return [FmuPort(fmu, inputs, outputs, step=1e-3, stop_time=1.0, instance_name=f"p{i}")
            for i in range(2)], inputs, outputs


@pytest.mark.parametrize("version", [2, 3])
def test_compiled_path_equals_python_path(fmu_files, version):
    fmu = fmu_files.get(f"m03_fmi{version}")
    if fmu is None:
        pytest.fail(f"m03_fmi{version}.fmu was not built")
    (compiled, python), inputs, outputs = _ports(fmu)
    python._native.inputs_ok = False           # the Python path for every call
    kinds = {t for _n, _vr, t in inputs}
    assert "Boolean" in kinds and kinds & {"Float64", "Real"}   # both input kinds exercised
    rng = random.Random(version)
    u = np.zeros(len(inputs))
    y_c, y_p = np.zeros(len(outputs)), np.zeros(len(outputs))
    for k in range(300):
        if k % 25 == 0:       # new setpoints now and then, enable included (0, 1, 0.7, 0.3)
            for j, (name, _vr, typ) in enumerate(inputs):
                if typ == "Boolean":
                    u[j] = rng.choice([0.0, 1.0, 0.7, 0.3])
                elif name.endswith(".kp"):
                    u[j] = rng.uniform(0, 300)
                elif name.endswith(".kd"):
                    u[j] = rng.uniform(0, 4)
                else:
                    u[j] = rng.uniform(-0.3, 0.3)
        compiled.set_inputs(u)
        python.set_inputs(u)
        compiled.step_read(1e-3, y_c)
        python.step(1e-3)
        python.read(y_p)
        assert y_c.tobytes() == y_p.tobytes(), f"step {k}: outputs differ"
    assert compiled.time == python.time
    assert np.any(y_c != 0)
    # an output vector the compiled path cannot take as it is (not float64) goes the Python way
    y32 = np.zeros(len(outputs), dtype=np.float32)
    compiled.step_read(1e-3, y32)
    python.step(1e-3)
    python.read(y_p)
    assert np.array_equal(y32, y_p.astype(np.float32))
    for p in (compiled, python):
        p.close()


def test_failing_call_is_named(fmu_files):
    fmu = fmu_files.get("m03_fmi3")
    if fmu is None:
        pytest.fail("m03_fmi3.fmu was not built")
    (compiled, python), inputs, outputs = _ports(fmu)
    python._native.inputs_ok = False
    bad = np.full(len(inputs), np.nan)     # the FMU refuses non-finite setpoints
    messages = []
    for p in (compiled, python):
        with pytest.raises(FmuError) as exc:
            p.set_inputs(bad)
        messages.append(str(exc.value))
        assert "fmi3SetFloat64" in messages[-1]
        p.close()
    assert messages[0] == messages[1]


@pytest.mark.parametrize("version", [2, 3])
def test_booleans_true_above_one_half_in_both_versions(fmu_files, version):
    """An FMI 2 Boolean is an int32 (the Python path), an FMI 3 one a bool (the compiled path):
    both are true for a value above 0.5, so 0.7 enables the motor in either version."""
    fmu = fmu_files.get(f"m03_fmi{version}")
    if fmu is None:
        pytest.fail(f"m03_fmi{version}.fmu was not built")
    (port, _other), inputs, _outputs = _ports(fmu)
    bools = [j for j, (_n, _vr, t) in enumerate(inputs) if t == "Boolean"]
    u = np.zeros(len(inputs))
    for value, expected in ((0.7, 1), (0.3, 0), (1.0, 1), (0.5, 0)):
        u[bools] = value
        port.set_inputs(u)
        (group,) = [g for _sel, g in port.inputs if g.bool_var]
        assert [int(b) for b in group.buf] == [expected] * len(bools), (version, value)


def test_integer_inputs_rounded_and_checked(fmu_files):
    """Integer inputs get the nearest whole number (a scaled 0.7 / 0.1 is 7, not 6); NaN, an
    infinity or a value outside Int32 is an FmuError naming the variable, never a wrapped
    number. (The M03 FMU has no integer input: the conversion is called as the input loop
    calls it, for the first input's name.)"""
    (port, _other), inputs, _outputs = _ports(fmu_files["m03_fmi2"])
    assert port._int32(0.7 / 0.1, 0) == 7 and port._int32(-2.6, 0) == -3
    assert port._int32(2147483647.0, 0) == 2147483647
    for bad in (float("nan"), float("inf"), -float("inf"), 2.0 ** 40, 1e10, -2147483649.0):
        with pytest.raises(FmuError, match=rf"input {inputs[0][0]} = .* is not an Int32 value"):
            port._int32(bad, 0)


def test_read_only_output_vector_is_refused_not_written(fmu_files):
    """The compiled step writes into the output vector: one that is read-only goes the Python
    way, which refuses it as numpy does, and its bytes stay as they were."""
    (port, _other), _inputs, outputs = _ports(fmu_files["m03_fmi3"])
    y = np.frombuffer(bytes(8 * len(outputs)), dtype=np.float64)
    assert not y.flags.writeable
    with pytest.raises(ValueError, match="read-only"):
        port.step_read(1e-3, y)
    assert not y.any()
