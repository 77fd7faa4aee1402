"""The MIT motors' firmware t_ff filter in the plant (m03_plant) and its FMUs.

BK's AK-series firmware (docs/ak_series_can.md) runs, every 25 us control cycle,
f <- 0.9 f + 0.1 t_ff and the MIT law uses f. The plant carries f as a discrete state per motor
(``d.<motor>.tau_ff_filtered``), updated exactly per sub-step; the law takes the mean of f over
the sub-step's cycles. Checked here against
- the firmware recursion itself, written out below as a loop over 25 us cycles (the impulse the
  law gets from the feed-forward), for sub-steps that are and are not whole cycles;
- the emulator's tiny plant (``can_emulator.tiny_plant``, the other room's definition of the
  same law), fed the same commands and the FMU's own q/dq path: the same torque to round-off,
  through both FMI versions of the joint-bench FMU.
"""
from __future__ import annotations

import math

import numpy as np
import pytest

from can_emulator.tiny_plant import TinyPlant, mit_torque as tiny_mit_torque
from m03_plant.codegen import DEFAULT_SCHEME
from m03_plant.integrators import make_step_function
from m03_plant.models import build

from fmu_harness import Slave

CYCLE = 25e-6
FILTER = "d.knee.tau_ff_filtered"


def firmware(f: float, t_ff: float, enabled: bool, cycles: int) -> tuple[float, list[float]]:
    """The firmware's recursion, cycle by cycle: (f after the cycles, f used in each cycle).
    Disabled, no torque loop runs and the filter is 0 (the assumption both rooms make)."""
    used = []
    for _ in range(cycles):
        f = 0.9 * f + 0.1 * t_ff if enabled else 0.0
        used.append(f)
    return f, used


@pytest.fixture(scope="module")
def bench():
    return build("joint_bench")


def _update(model, f, t_ff, enable, h):
    """The plant's discrete update of the knee filter: (f_next, f_held) over a span h."""
    x = np.zeros(model.nx)
    x[model.index("states", FILTER)] = f
    u = np.array([v.start for v in model.inputs], dtype=float)
    u[model.index("inputs", "knee.tau_ff")] = t_ff
    u[model.index("inputs", "knee.enable")] = 1.0 if enable else 0.0
    d_next, d_held = model.functions["discrete_update"](x, u, model.parameter_values(), h)
    return float(d_next), float(d_held)


#: a command sequence (t_ff N m, enabled), each held for one 1 ms span = 40 cycles: steps, a
#: ramp, a reversal, a disable (the filter is reset) and a re-enable from 0
COMMANDS = ([(2.0, True)] * 3 + [(2.0 + 0.5 * k, True) for k in range(6)] + [(-3.0, True)] * 2
            + [(-3.0, False)] * 2 + [(1.5, True)] * 3 + [(0.0, True)] * 2)


@pytest.mark.parametrize("cycles_per_substep", [1, 4, 20, 40])
def test_whole_cycle_substeps_give_the_firmware_impulse_sub_step_by_sub_step(bench, cycles_per_substep):
    """Sub-steps of whole cycles (25 us, 0.1 ms, the FMU's default 0.5 ms, 1 ms): the impulse
    h * f_held equals the firmware's sum of f over the same cycles, and f_next its last f."""
    h = cycles_per_substep * CYCLE
    f_model = f_fw = 0.0
    for t_ff, enabled in COMMANDS:
        for _ in range(40 // cycles_per_substep):
            f_next, f_held = _update(bench, f_model, t_ff, enabled, h)
            f_fw, used = firmware(f_fw, t_ff, enabled, cycles_per_substep)
            assert h * f_held == pytest.approx(CYCLE * sum(used), rel=1e-13, abs=1e-18)
            assert f_next == pytest.approx(f_fw, rel=1e-13, abs=1e-15)
            f_model = f_next


@pytest.mark.parametrize("substeps_per_ms", [3, 7, 57])
def test_fractional_cycle_substeps_keep_the_firmware_impulse_at_whole_cycles(bench, substeps_per_ms):
    """Sub-steps that are not whole cycles (1 ms / 3 = 13.3 cycles, / 7 = 5.7, / 57 = 0.70):
    the plant counts a fraction of a cycle as that fraction of the continuous extension 0.9^c,
    so the impulse over each held 1 ms span (40 cycles) is the firmware's to round-off, and
    within it the cumulative impulse stays within the curvature bound of one cycle of the
    firmware's piecewise-linear one: |gap| * 25 us * 0.9 ln(0.9)^2 / 0.1 / 8 < 0.0125 |gap| 25 us."""
    h = 1e-3 / substeps_per_ms
    f_model = f_fw = 0.0
    worst = 0.0
    for t_ff, enabled in COMMANDS:
        f_start = f_fw
        f_fw, used = firmware(f_fw, t_ff, enabled, 40)
        fw_cum = np.concatenate([[0.0], np.cumsum(used) * CYCLE])   # at whole cycles 0..40
        gap = abs((f_start if enabled else 0.0) - (t_ff if enabled else 0.0))
        impulse = 0.0
        for k in range(substeps_per_ms):
            f_model, f_held = _update(bench, f_model, t_ff, enabled, h)
            impulse += h * f_held
            c = (k + 1) * h / CYCLE                                 # cycles since the span began
            dev = abs(impulse - np.interp(c, np.arange(41), fw_cum))
            worst = max(worst, dev / max(gap * CYCLE, 1e-300))
            assert dev <= 0.0125 * gap * CYCLE + 1e-15
        assert impulse == pytest.approx(fw_cum[-1], rel=1e-12, abs=1e-16)
        assert f_model == pytest.approx(f_fw, rel=1e-12, abs=1e-14)
    assert worst > 1e-4     # the fractional sub-steps really sit between whole cycles


@pytest.mark.parametrize("scheme", ["semi_implicit_verlet", "semi_implicit_euler", "rk4"])
def test_the_law_runs_on_the_held_mean_within_a_sub_step(bench, scheme):
    """Every scheme's sub-step advances the mechanics with the filter's held mean: a step from
    f0 under t_ff moves q, dq exactly as a step whose filter already sits at that mean (and is
    commanded it, so it stays there) — and ends with f at the exact update."""
    step = make_step_function(bench, scheme)
    p = bench.parameter_values()
    x0 = np.array(bench.initial_state(p)).ravel()
    x0[bench.index("states", "dq.knee.motor")] = 0.3
    u = np.array([v.start for v in bench.inputs], dtype=float)
    for k, v in (("kp", 5.0), ("kd", 0.2), ("p_des", 0.1), ("tau_ff", 2.5), ("enable", 1.0)):
        u[bench.index("inputs", f"knee.{k}")] = v
    i = bench.index("states", FILTER)
    h = 5e-4
    x0[i] = -1.0
    f_next, f_held = _update(bench, -1.0, 2.5, True, h)
    got = np.array(step(x0, u, p, h)).ravel()
    xm, um = x0.copy(), u.copy()
    xm[i] = um[bench.index("inputs", "knee.tau_ff")] = f_held
    ref = np.array(step(xm, um, p, h)).ravel()
    np.testing.assert_allclose(got[:i], ref[:i], rtol=1e-13, atol=1e-15)
    assert got[i] == pytest.approx(f_next, rel=1e-14)
    assert ref[i] == pytest.approx(f_held, rel=1e-14)
    # and the filter matters: the unfiltered command would have moved the motor differently
    xu = x0.copy()
    xu[i] = 2.5
    j = bench.index("states", "dq.knee.motor")
    assert abs(np.array(step(xu, u, p, h)).ravel()[j] - got[j]) > 1e-3


def test_a_zero_span_leaves_the_filter_and_the_state_as_they_are(bench):
    """h = 0: f_next = f, the held value is the short-span limit (finite, continuous with a
    span of a nanosecond), and a step of 0 s returns the state unchanged (no 0/0)."""
    f_next, f_held = _update(bench, 1.0, 3.0, True, 0.0)
    assert f_next == 1.0
    near = _update(bench, 1.0, 3.0, True, 1e-9)[1]
    assert math.isfinite(f_held) and f_held == pytest.approx(near, abs=1e-4)
    assert f_held == pytest.approx(3.0 - 2.0 * 0.9 * -math.log(0.9) / 0.1, rel=1e-12)
    assert _update(bench, 1.0, 3.0, False, 0.0) == (0.0, 0.0)
    step = make_step_function(bench, DEFAULT_SCHEME, 1)
    x = np.zeros(bench.nx)
    x[bench.index("states", FILTER)] = 0.5
    u = np.array([v.start for v in bench.inputs], dtype=float)
    u[bench.index("inputs", "knee.enable")] = 1.0
    x_next = np.array(step(x, u, bench.parameter_values(), 0.0)).ravel()
    assert np.all(np.isfinite(x_next)) and np.array_equal(x_next, x)


def test_every_mit_motor_has_a_filter_starting_at_zero():
    m03 = build("m03")
    mit = [m for m, (kind, _) in m03.motors.items() if kind == "mit"]
    assert len(mit) == 6
    assert m03.discrete == tuple(f"d.{m}.tau_ff_filtered" for m in mit)
    assert [v.name for v in m03.states[-6:]] == list(m03.discrete)
    x0 = np.array(m03.initial_state(m03.parameter_values())).ravel()
    assert np.all(x0[-6:] == 0.0)


@pytest.mark.parametrize("version", [2, 3])
@pytest.mark.parametrize("substep", [5e-4, 4e-4])
def test_fmu_torque_equals_the_tiny_plants_law(fmu_files, version, substep):
    """The joint-bench FMU and the emulator's tiny plant, fed the same MIT command sequence (t_ff
    steps, a ramp, a reversal, disable and re-enable; kp/kd on), the tiny plant's law evaluated
    on the FMU's own q/dq path: the same filtered feed-forward and the same reported torque to
    round-off, at the default sub-step (20 cycles) and at 1 ms / 3 (13.3 cycles)."""
    tiny = TinyPlant(substep=substep, t0=0.0, tau_max=1e9)
    with Slave(fmu_files[f"joint_bench_fmi{version}"]) as s:
        s.init(params={"solver.substep": substep})
        q0 = s.get("knee.q")
        t, h = 0.0, 1e-3
        worst = 0.0
        for k, (t_ff, enabled) in enumerate(COMMANDS * 2):
            kp, kd, p_des, v_des = 4.0, 0.15, q0 + 0.02 * math.sin(k), 0.1 * math.cos(k)
            assert s.set(["knee.p_des", "knee.v_des", "knee.kp", "knee.kd", "knee.tau_ff",
                          "knee.enable"], [p_des, v_des, kp, kd, t_ff, float(enabled)]) == 0
            tiny.set_command(p_des, v_des, kp, kd, t_ff, enabled)
            assert s.do_step(t, h) == 0, s.last_error()
            t += h
            tiny.advance_to(t)
            q, dq, tau, f = s.get(["knee.q", "knee.dq", "knee.tau", f"state.{FILTER}"])
            assert f == pytest.approx(tiny.tau_ff_filtered, rel=1e-13, abs=1e-14)
            expect = tiny_mit_torque(kp, kd, p_des, v_des, q, dq, tiny.tau_ff_filtered,
                                     tiny.tau_max) if enabled else 0.0
            assert tau == pytest.approx(expect, rel=1e-13, abs=1e-13)
            worst = max(worst, abs(f - t_ff) if enabled else 0.0)
        assert worst > 0.1      # the filter lagged the command somewhere (not a no-op)


@pytest.mark.parametrize("version", [2, 3])
def test_fmu_state_carries_the_filter(fmu_files, version):
    """A state saved mid-transient (0.1 ms after a t_ff step) and restored into a fresh
    instance continues bit for bit: the filter is part of the serialized state."""
    with Slave(fmu_files[f"joint_bench_fmi{version}"]) as a:
        a.init()
        assert a.set(["knee.tau_ff", "knee.enable"], [3.0, 1.0]) == 0
        assert a.do_step(0.0, 1e-4) == 0
        f_mid = a.get(f"state.{FILTER}")
        assert 0.0 < f_mid < 3.0
        data = a.serialize(a.get_state())
        assert a.do_step(1e-4, 1e-4) == 0
        after = a.get([f"state.{FILTER}", "knee.tau", "knee.q"])
        with Slave(fmu_files[f"joint_bench_fmi{version}"]) as b:
            b.init()
            assert b.set(["knee.tau_ff", "knee.enable"], [3.0, 1.0]) == 0
            assert b.set_state(b.deserialize(data)) == 0, b.last_error()
            assert b.get(f"state.{FILTER}") == f_mid
            assert b.do_step(1e-4, 1e-4) == 0
            assert b.get([f"state.{FILTER}", "knee.tau", "knee.q"]) == after
