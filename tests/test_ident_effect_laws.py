"""The effect library's laws, each checked against what it models (an independent statement of
the physics), through a built plant where the hook allows it."""
from __future__ import annotations

import math

import casadi as ca
import numpy as np
import pytest

from m03_plant.effects import (ActuatorContext, EffectSpec, TransmissionContext, get_effect,
                               known_effects)
from m03_plant.models import build

CANONICAL = {"coulomb_friction", "viscous_friction", "stribeck_friction", "load_dependent_friction",
             "torque_offset", "backlash", "time_delay", "torque_constant_saturation",
             "cable_stiffness_nonlinearity", "cable_hysteresis", "inertia_error", "position_ripple"}


def test_every_canonical_effect_is_registered_with_units_bounds_and_a_reference():
    assert CANONICAL <= set(known_effects())
    for name in CANONICAL:
        e = get_effect(name)
        assert e.description and ("(" in e.description), name       # law + reference
        for p in e.params:
            assert p.unit, (name, p.name)
            assert p.min is not None or p.max is not None, (name, p.name)


def _force(effect, params, q, dq, tau=0.0):
    """The generalised force an effect adds on the simple pendulum at (q, dq) with drive torque tau."""
    m = build("simple_pendulum", effects=[EffectSpec(effect, "joint1", params)])
    Q = m.functions["generalized_force"]
    return float(Q([q, dq], [tau], m.parameter_values())) - tau


def test_stribeck_curve_levels():
    p = {"fc": 0.1, "fs": 0.3, "vs": 0.2}
    sign = (2 / math.pi) * math.atan(0.05 / 0.01)                         # the regularised sign
    assert -_force("stribeck_friction", p, 0.0, 0.05) == pytest.approx(
        (0.1 + 0.2 * math.exp(-(0.05 / 0.2) ** 2)) * sign, rel=1e-6)        # near breakaway
    assert -_force("stribeck_friction", p, 0.0, 3.0) == pytest.approx(0.1, rel=0.01)   # sliding
    assert _force("stribeck_friction", p, 0.0, -3.0) == pytest.approx(0.1, rel=0.01)   # opposes motion


def test_load_dependent_friction_scales_with_the_drive_torque():
    p = {"mu": 0.1}
    f1 = _force("load_dependent_friction", p, 0.0, 1.0, tau=1.0)
    f2 = _force("load_dependent_friction", p, 0.0, 1.0, tau=-2.0)
    assert f1 == pytest.approx(-0.1 * 1.0 * (2 / math.pi) * math.atan(100), rel=1e-3)
    assert f2 == pytest.approx(2 * f1, rel=1e-3)


def test_offset_and_ripple():
    assert _force("torque_offset", {"tau0": -0.07}, 1.0, 2.0) == pytest.approx(-0.07)
    p = {"n": 3.0, "a_sin": 0.05, "a_cos": -0.02}
    for q in (0.0, 0.4, 2.0):
        assert _force("position_ripple", p, q, 0.0) == pytest.approx(0.05 * math.sin(3 * q) - 0.02 * math.cos(3 * q))


def test_inertia_error_scales_the_link_inertia():
    base = build("simple_pendulum")
    m = build("simple_pendulum", effects=[EffectSpec("inertia_error", "link1", {"rel": 0.5})])
    P = {p.name: p.value for p in base.parameters}
    M0 = float(base.functions["mass_matrix"]([0.3], base.parameter_values()))
    M1 = float(m.functions["mass_matrix"]([0.3], m.parameter_values()))
    assert M1 - M0 == pytest.approx(0.5 * P["link1_inertia_com"], rel=1e-9)


def _actuator(effect, params, states=0):
    e = get_effect(effect)
    tau = ca.SX.sym("tau")
    z = ca.SX.sym("z", states)
    p = {ep.name: float(params.get(ep.name, ep.default)) for ep in e.params}
    out, zdot = e.apply(ActuatorContext("m", tau, ca.SX(0), ca.SX(0)), p, z)
    return tau, z, out, zdot


def test_time_delay_is_a_delay():
    """The 2nd-order Pade realisation against exp(-j w T): unit gain, phase -w T."""
    T = 0.01
    tau, z, out, zdot = _actuator("time_delay", {"T": T}, states=2)
    A = np.array(ca.evalf(ca.jacobian(zdot, z)))
    B = np.array(ca.evalf(ca.jacobian(zdot, tau)))
    C = np.array(ca.evalf(ca.jacobian(out, z)))
    D = float(ca.evalf(ca.jacobian(out, tau)))
    for w in (5.0, 20.0, 50.0):                       # w*T up to 0.5 rad
        H = (C @ np.linalg.solve(1j * w * np.eye(2) - A, B)).item() + D
        assert abs(H) == pytest.approx(1.0, abs=1e-9)
        assert np.angle(H) == pytest.approx(-w * T, abs=1e-3 * max(1.0, w * T))


def test_torque_saturation():
    tau, z, out, _ = _actuator("torque_constant_saturation", {"tau_sat": 2.0})
    f = ca.Function("f", [tau], [out])
    assert float(f(0.01)) == pytest.approx(0.01, rel=1e-4)          # gain 1 at small torque
    assert float(f(2.0)) == pytest.approx(2.0 * math.tanh(1.0))
    assert float(f(100.0)) == pytest.approx(2.0, rel=1e-6)


def _strand(effect, params, states=0):
    e = get_effect(effect)
    s, ds = ca.SX.sym("s"), ca.SX.sym("ds")
    z = ca.SX.sym("z", states)
    T0, k, c = 300.0, 6e5, 100.0
    p = {ep.name: float(params.get(ep.name, ep.default)) for ep in e.params}
    ctx = TransmissionContext("knee", "pos", s, ds, ca.SX(T0), ca.SX(k), ca.SX(c), T0 + k * s + c * ds)
    out, zdot = e.apply(ctx, p, z)
    return ca.Function("T", [s, ds, z], [out, zdot if zdot is not None else ca.SX(0)]), (T0, k, c)


def test_backlash_dead_zone():
    f, (T0, k, c) = _strand("backlash", {"gap": 1e-3})
    assert float(f(0.0004, 0, [])[0]) == pytest.approx(T0, abs=1e-2)                 # inside the play
    assert float(f(-0.0004, 0, [])[0]) == pytest.approx(T0, abs=1e-2)
    assert float(f(0.002, 0, [])[0]) == pytest.approx(T0 + k * 0.0015, rel=1e-6)      # beyond it
    assert float(f(-0.002, 0, [])[0]) == pytest.approx(T0 - k * 0.0015, rel=1e-6)


def test_cable_stiffening():
    f, (T0, k, c) = _strand("cable_stiffness_nonlinearity", {"c": 500.0})
    for s in (1e-3, -2e-3):
        assert float(f(s, 0, [])[0]) == pytest.approx(T0 + k * s * (1 + 500 * abs(s)), rel=1e-6)


def test_cable_hysteresis_dahl_loop():
    """Cycling the stretch: the hysteretic force saturates at +-f_h and lags the motion (a loop)."""
    f, _ = _strand("cable_hysteresis", {"f_h": 10.0, "sigma": 1e5}, states=1)
    dt, w, amp = 1e-4, 2 * np.pi, 2e-3
    zv, zs = 0.0, []
    t = np.arange(0, 2.0, dt)
    for ti in t:
        s, ds = amp * np.sin(w * ti), amp * w * np.cos(w * ti)
        zv += dt * float(f(s, ds, [zv])[1])
        zs.append(zv)
    zs = np.array(zs[len(t) // 2:])
    assert zs.max() == pytest.approx(10.0, rel=0.02) and zs.min() == pytest.approx(-10.0, rel=0.02)
    # the same stretch s = amp/2 gives opposite forces on the way up and on the way down
    th = np.mod(t[len(t) // 2:] * w, 2 * np.pi)
    up = np.abs(th - np.pi / 6) < w * dt          # sin = 1/2, rising
    down = np.abs(th - 5 * np.pi / 6) < w * dt    # sin = 1/2, falling
    assert up.any() and down.any()
    assert np.all(zs[up] > 9.0) and np.all(zs[down] < -9.0)
