"""TinyPlant's t_ff low-pass filter against the firmware's own recurrence (docs/ak_series_can.md:
BK's law uses t_ff 'low-pass filtered (0.9/0.1 each 25 us cycle)'), simulated here cycle by
cycle at 40 kHz as an independent formulation of what the plant does per 100 us sub-step."""
from __future__ import annotations

import pytest

from can_emulator.tiny_plant import TinyPlant

CYCLE = 25e-6


def firmware_cycles(t_ff: float, n: int, inertia: float, f0: float = 0.0):
    """The BK loop on a free rotor (no damping, kp = kd = 0): per cycle f <- 0.9 f + 0.1 t_ff,
    then the rotor speeds up by f / J over the cycle. Returns (speed, f) after n cycles."""
    f, dq = f0, 0.0
    for _ in range(n):
        f = 0.9 * f + 0.1 * t_ff
        dq += f / inertia * CYCLE
    return dq, f


def free_rotor(**kw):
    p = TinyPlant(damping=0.0, **kw)
    p.advance_to(0.0)
    return p


def test_torque_after_a_step_follows_the_recurrence():
    p = free_rotor()
    p.set_command(0.0, 0.0, 0.0, 0.0, 5.0, True)
    assert p.state()[2] == 0.0                     # the filter has not moved yet
    for n in (1, 2, 4, 10, 40, 400):
        p.advance_to(n * CYCLE)
        assert p.state()[2] == pytest.approx(5.0 * (1 - 0.9 ** n), rel=1e-9), n


def test_speed_equals_the_firmware_impulse_cycle_by_cycle():
    for ms in (0.1, 0.3, 1.0, 5.0):
        n = round(ms * 1e-3 / CYCLE)
        p = free_rotor()
        p.set_command(0.0, 0.0, 0.0, 0.0, 5.0, True)
        p.advance_to(n * CYCLE)
        dq_ref, f_ref = firmware_cycles(5.0, n, p.inertia)
        assert p.dq == pytest.approx(dq_ref, rel=1e-9)
        assert p.tau_ff_filtered == pytest.approx(f_ref, rel=1e-9)


def test_a_step_loses_nine_cycles_of_impulse_and_the_filter_can_be_off():
    p = free_rotor()
    p.set_command(0.0, 0.0, 0.0, 0.0, 5.0, True)
    p.advance_to(0.1)
    assert p.dq == pytest.approx(5.0 / p.inertia * (0.1 - 9 * CYCLE), rel=1e-9)
    ideal = free_rotor(tff_filter_cycle=None)
    ideal.set_command(0.0, 0.0, 0.0, 0.0, 5.0, True)
    assert ideal.state()[2] == 5.0
    ideal.advance_to(0.1)
    assert ideal.dq == pytest.approx(5.0 / ideal.inertia * 0.1, rel=1e-9)


def test_filter_restarts_from_zero_after_disable_and_handles_a_step_down():
    p = free_rotor()
    p.set_command(0.0, 0.0, 0.0, 0.0, 5.0, True)
    p.advance_to(0.01)
    p.set_command(0.0, 0.0, 0.0, 0.0, -2.0, True)       # step down from (almost) 5
    f0 = p.tau_ff_filtered
    dq0 = p.dq
    p.advance_to(0.01 + 8 * CYCLE)
    dq_ref, f_ref = firmware_cycles(-2.0, 8, p.inertia, f0=f0)
    assert p.dq - dq0 == pytest.approx(dq_ref, rel=1e-9)
    assert p.tau_ff_filtered == pytest.approx(f_ref, rel=1e-9)
    p.set_command(0.0, 0.0, 0.0, 0.0, 3.0, False)
    assert p.tau_ff_filtered == 0.0 and p.state()[2] == 0.0
    with pytest.raises(ValueError, match="tff_filter_cycle"):
        TinyPlant(tff_filter_cycle=0.0)
