"""The effect hook mechanism and the two effects implemented with it (coulomb, viscous).

Checks: unknown names fail with the known ones listed; effects are off by default; each hook
(generalized_force, actuator with a state, transmission, inertia) does what its contract says;
coulomb/viscous change the dynamics exactly by M^-1 Q_effect, and a pendulum's free decay under
them matches the textbook results (exponential envelope exp(-b t / 2J); linear amplitude loss
4 fc / K per cycle)."""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from m03_plant import effects as fx
from m03_plant.effects import EffectDef, EffectParam, EffectSpec, EffectState
from m03_plant.models import build
from m03_plant.simulate import simulate


# --- test-only effects exercising the other hooks (registered once per session) --------------
def _ensure_test_effects():
    if "_test_lag" in fx.known_effects():
        return
    fx.register(EffectDef(
        "_test_lag", "actuator",
        lambda ctx, p, z: (z[0], (ctx.tau_cmd - z[0]) / p["T"]),
        params=(EffectParam("T", 0.05, "s"),), states=(EffectState("tau", 0.0, "N*m"),)))
    fx.register(EffectDef(
        "_test_tension_shift", "transmission",
        lambda ctx, p, z: (ctx.tension - p["shift"], None),
        params=(EffectParam("shift", 0.0, "N"),)))
    fx.register(EffectDef(
        "_test_mass_scale", "inertia",
        lambda ctx, p, z: dataclasses.replace(ctx, mass=ctx.mass * p["scale"]),
        params=(EffectParam("scale", 1.0, "1"),)))


@pytest.fixture(scope="module")
def dp():
    return build("double_pendulum")


def test_unknown_effect_lists_known():
    with pytest.raises(KeyError, match="unknown effect 'cogging'.*coulomb_friction.*viscous_friction"):
        build("double_pendulum", effects=[EffectSpec("cogging", "joint1")])


def test_unknown_place_lists_valid_places():
    with pytest.raises(KeyError, match="cannot apply at 'joint3'; valid places: joint1, joint2"):
        build("double_pendulum", effects=[EffectSpec("viscous_friction", "joint3")])
    with pytest.raises(KeyError, match="valid places: .*knee_l.motor"):
        build("m03", effects=[EffectSpec("coulomb_friction", "knee_l.rotor")])


def test_unknown_effect_parameter():
    with pytest.raises(KeyError, match="unknown parameter 'mu'; known: fc, v_eps"):
        build("double_pendulum", effects=[EffectSpec("coulomb_friction", "joint1", {"mu": 1})])


def test_effects_are_off_by_default(dp):
    plant = build("double_pendulum", effects=[EffectSpec("coulomb_friction", ("joint1", "joint2"))])
    assert plant.np == dp.np + 4 and plant.nx == dp.nx
    rng = np.random.default_rng(0)
    for _ in range(5):
        x, u = rng.normal(size=4), rng.normal(size=2)
        np.testing.assert_array_equal(np.array(plant.ode(x, u, plant.parameter_values())),
                                      np.array(dp.ode(x, u, dp.parameter_values())))


@pytest.mark.parametrize("name,params,law", [
    ("coulomb_friction", {"fc": 0.3, "v_eps": 0.05}, lambda dq: -0.3 * 2 / math.pi * math.atan(dq / 0.05)),
    ("viscous_friction", {"b": 0.02}, lambda dq: -0.02 * dq),
])
def test_friction_changes_accelerations_by_inverse_mass_times_its_law(dp, name, params, law):
    plant = build("double_pendulum", effects=[EffectSpec(name, "joint2", params)])
    p0, p = dp.parameter_values(), plant.parameter_values()
    assert plant.parameters[-1].name.startswith(f"joint2.{name}.")
    rng = np.random.default_rng(1)
    for _ in range(10):
        x, u = rng.uniform(-2, 2, 4), rng.uniform(-1, 1, 2)
        dxd = np.array(plant.ode(x, u, p) - dp.ode(x, u, p0)).ravel()
        M = np.array(dp.functions["mass_matrix"](x[:2], p0))
        expected = np.linalg.solve(M, [0.0, law(x[3])])
        np.testing.assert_allclose(dxd[2:], expected, rtol=1e-10, atol=1e-13)
        np.testing.assert_array_equal(dxd[:2], 0.0)


def _peaks(t, q):
    i = np.where((q[1:-1] > q[:-2]) & (q[1:-1] >= q[2:]))[0] + 1
    return t[i], q[i]


def test_viscous_free_decay_is_exponential_with_rate_b_over_2J():
    b = 0.01
    plant = build("simple_pendulum", effects=[EffectSpec("viscous_friction", "joint1", {"b": b})])
    pv = {k.name: k.value for k in plant.parameters}
    J = pv["link1_mass"] * pv["link1_com"] ** 2 + pv["link1_inertia_com"] + pv["rotor_inertia"] * pv["gear_ratio"] ** 2
    res = simulate(plant, 8.0, 0.002, x0=[0.01, 0.0])
    tp, qp = _peaks(res.time, res.y("joint1.q"))
    rate = -np.polyfit(tp, np.log(qp), 1)[0]
    assert rate == pytest.approx(b / (2 * J), rel=1e-3)


def test_coulomb_free_decay_loses_4fc_over_K_per_cycle():
    fc = 0.01
    plant = build("simple_pendulum", effects=[EffectSpec("coulomb_friction", "joint1", {"fc": fc, "v_eps": 1e-4})])
    pv = {k.name: k.value for k in plant.parameters}
    K = pv["link1_mass"] * pv["gravity"] * pv["link1_com"]          # small-angle stiffness
    res = simulate(plant, 8.0, 0.001, x0=[0.2, 0.0], substeps=2)
    tp, qp = _peaks(res.time, res.y("joint1.q"))
    loss = -np.diff(qp)
    assert len(loss) >= 3
    # sin(q) ~ q at 0.2 rad: about 0.7 % stiffer, so allow 2 %
    np.testing.assert_allclose(loss, 4 * fc / K, rtol=0.02)


def test_actuator_hook_with_a_state_integrates_a_first_order_lag():
    _ensure_test_effects()
    plant = build("simple_pendulum", effects=[EffectSpec("_test_lag", "joint1", {"T": 0.05})])
    assert plant.nx == 3 and plant.states[2].name == "z.joint1._test_lag.tau"
    p = plant.parameter_values()
    x = [0.0, 0.0, 0.4]
    xd = np.array(plant.ode(x, [1.0], p)).ravel()
    assert xd[2] == pytest.approx((1.0 - 0.4) / 0.05)
    J = np.array(plant.functions["mass_matrix"]([0.0], p))[0, 0]
    assert xd[1] == pytest.approx(0.4 / J)                 # delivered = lagged torque
    y = np.array(plant.output_fn(x, [1.0], p)).ravel()
    assert y[plant.index("outputs", "joint1.tau")] == 1.0  # reported = commanded


def test_transmission_hook_changes_tension_and_the_strand_still_cannot_push():
    _ensure_test_effects()
    base = build("joint_bench")
    plant = build("joint_bench", effects=[EffectSpec("_test_tension_shift", "knee", {"shift": 100.0})])
    p0, p = base.parameter_values(), plant.parameter_values()
    u = np.zeros(plant.nu)
    for stretch_rad, shift in ((0.0, 100.0), (0.5, 1e4)):
        pi = np.array(p); pi[-1] = shift
        x = [0.0, stretch_rad, 0.0, 0.0, 0.0]          # the t_ff filter at 0 (motor off)
        y0 = np.array(base.output_fn(x, u, p0)).ravel()
        y = np.array(plant.output_fn(x, u, pi)).ravel()
        for s in ("pos", "neg"):
            i = plant.index("outputs", f"knee.cable.tension_{s}")
            assert y[i] == pytest.approx(max(0.0, y0[i] - shift))
    with pytest.raises(KeyError, match="valid places: knee"):
        build("joint_bench", effects=[EffectSpec("_test_tension_shift", "ankle")])


def test_inertia_hook_scales_a_link_mass_like_the_parameter_does():
    _ensure_test_effects()
    plant = build("double_pendulum", effects=[EffectSpec("_test_mass_scale", "link2", {"scale": 1.5})])
    ref = build("double_pendulum", {"link2_mass": 0.6043 * 1.5,
                                     "link2_inertia_joint": 0.02392 + 0.5 * 0.6043 * 0.1838 ** 2})
    q = [0.3, -0.7]
    np.testing.assert_allclose(np.array(plant.functions["mass_matrix"](q, plant.parameter_values())),
                               np.array(ref.functions["mass_matrix"](q, ref.parameter_values())), atol=1e-14)


def test_hook_points_are_published(dp):
    m03 = build("m03")
    assert "knee_l.motor" in m03.hook_points["generalized_force"]
    assert set(m03.hook_points["actuator"]) == {"hip_l", "knee_l", "ankle_l", "hip_r", "knee_r", "ankle_r"}
    assert set(m03.hook_points["transmission"]) == {"knee_l", "ankle_l", "knee_r", "ankle_r"}
    assert "thigh_l" in m03.hook_points["inertia"]
    assert dp.hook_points["generalized_force"] == ("joint1", "joint2")
