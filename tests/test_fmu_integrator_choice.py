"""Why the FMU integrates with semi-implicit Verlet at 0.5 ms sub-steps (codegen.DEFAULT_SCHEME /
DEFAULT_SUBSTEP): the facts behind the choice, each checked on the M03 model standing with its
motors holding (Python-side, with m03_plant.simulate and the same step functions the FMU runs).

1. The plant is stiff through velocity-proportional forces: its stiffest eigenvalues are real
   (damping-like, not oscillatory) and live in the velocity block, at a few thousand per second.
2. Those eigenvalues scale with tunable parameters (contact damping here): an explicit scheme
   sized for the defaults goes unstable when a user raises them, the linearly implicit kick does
   not (backward Euler on the contacts' velocity Jacobian is stable for such forces at any step).
3. Its standing error is first order (the contacts' backward Euler) but, at the default
   sub-step, several times below the semi-implicit Euler step it replaced and below MuJoCo's own
   1 ms error on the same phase (8e-4 rad in tests/bench/bench_fmu.py); where no contact acts
   (the joint bench) it is second order.
4. Cost: it is cheaper per millisecond than RK4 run with a factor-2 stability margin, and about
   half a semi-implicit Euler step.
The reference is RK4 at 20 us (50 sub-steps per ms), whose own error is below 1e-10 here.
"""
from __future__ import annotations

import math

import casadi as ca
import numpy as np
import pytest

from m03_plant.codegen import DEFAULT_SCHEME, DEFAULT_SUBSTEP
from m03_plant.integrators import make_step_function

H = 1e-3
T = 0.2
RK4_REAL_AXIS_LIMIT = 2.785   # |h lambda| at which classical RK4 loses stability on the real axis


@pytest.fixture(scope="module")
def m03():
    from m03_plant import models
    from m03_plant.demo import HOLD_GAINS, motors_of
    model = models.build("m03")
    p = np.array(model.parameter_values())
    x0 = np.array(model.initial_state(p)).ravel()
    u0 = np.array([v.start for v in model.inputs])
    y0 = np.array(model.output_fn(x0, u0, p)).ravel()
    inputs = {}
    for m in motors_of([v.name for v in model.inputs]):
        kp, kd = HOLD_GAINS[next(k for k in HOLD_GAINS if m.startswith(k))]
        inputs.update({f"{m}.p_des": float(y0[model.index("outputs", f"{m}.q")]),
                       f"{m}.kp": kp, f"{m}.kd": kd, f"{m}.enable": 1.0})
    u = u0.copy()
    for k, v in inputs.items():
        u[model.index("inputs", k)] = v
    return model, inputs, p, x0, u


@pytest.fixture(scope="module")
def reference(m03):
    from m03_plant.simulate import simulate
    model, inputs, *_ = m03
    return simulate(model, T, H, inputs=inputs, method="rk4", substeps=50)


def stiffest(model, x0, u, p):
    x = ca.SX.sym("x", model.nx)
    jac = ca.Function("J", [x], [ca.jacobian(model.ode(x, u, p), x)])
    ev, vec = np.linalg.eig(np.array(jac(x0)))
    i = int(np.argmax(np.abs(ev)))
    return ev[i], vec[:, i]


def test_stiffness_is_velocity_proportional(m03):
    model, _, p, x0, u = m03
    lam, vec = stiffest(model, x0, u, p)
    assert abs(lam.imag) < 1e-6 * abs(lam) and lam.real < -2000
    nq = len(model.coordinates)
    assert np.linalg.norm(vec[nq:]) > 0.99 * np.linalg.norm(vec)   # a velocity mode
    # RK4 must stay below 2.785/|lambda| (~0.4 ms here) and sits near that edge at 0.25 ms
    assert RK4_REAL_AXIS_LIMIT / abs(lam.real) < 2 * 2.5e-4


def test_default_scheme_stays_stable_where_explicit_fails(m03):
    from m03_plant.simulate import simulate
    model, inputs, p, x0, u = m03
    cd = model.parameters[model.index("parameters", "contact_damping")]
    assert cd.variability == "tunable"
    stiffer = {"contact_damping": 4 * cd.value}
    nq = len(model.coordinates)
    euler = simulate(model, T, H, inputs=inputs, params=stiffer, method="euler", substeps=4)
    sie = simulate(model, T, H, inputs=inputs, params=stiffer, method=DEFAULT_SCHEME,
                   substeps=math.ceil(H / DEFAULT_SUBSTEP))
    worst = lambda r: np.nanmax(np.abs(r.states[:, nq:2 * nq]))  # noqa: E731
    assert not np.all(np.isfinite(euler.states)) or worst(euler) > 10.0
    assert np.all(np.isfinite(sie.states)) and worst(sie) < 2.0


def test_default_scheme_is_first_order_and_accurate(m03, reference):
    from m03_plant.simulate import simulate
    model, inputs, *_ = m03
    nq = len(model.coordinates)
    errs, old = [], []
    for substeps in (1, 2, 4):
        r = simulate(model, T, H, inputs=inputs, method=DEFAULT_SCHEME, substeps=substeps)
        errs.append(np.abs(r.states[:, :nq] - reference.states[:, :nq]).max())
        r = simulate(model, T, H, inputs=inputs, method="semi_implicit_euler", substeps=substeps)
        old.append(np.abs(r.states[:, :nq] - reference.states[:, :nq]).max())
    ratios = [errs[0] / errs[1], errs[1] / errs[2]]
    assert all(1.6 < r < 2.4 for r in ratios), (errs, ratios)
    k = [1, 2, 4].index(math.ceil(H / DEFAULT_SUBSTEP))
    assert errs[k] < 5e-5, errs
    assert errs[k] < old[k] / 3, (errs, old)      # measured: 5.7x below semi-implicit Euler


def test_default_scheme_is_second_order_without_contact():
    """The joint bench (fixed base, motor + cable, no ground contact): the kick's trapezoidal
    damping and the Verlet drifts make the scheme second order (error / 4 per halving), where
    semi-implicit Euler stays first order."""
    from m03_plant import models
    from m03_plant.simulate import hold_inputs, simulate
    bench = models.build("joint_bench")
    p = np.array(bench.parameter_values())
    x0 = np.array(bench.initial_state(p)).ravel()
    u = hold_inputs(bench, x0, p, kp=30.0, kd=0.5)
    u[bench.index("inputs", "knee.p_des")] += 0.3          # a step: the cable rings, then settles
    ref = simulate(bench, 0.1, H, inputs=u, method="rk4", substeps=100)
    nq = len(bench.coordinates)

    def err(method, substeps):
        r = simulate(bench, 0.1, H, inputs=u, method=method, substeps=substeps)
        return np.abs(r.states[:, :nq] - ref.states[:, :nq]).max()
    e = [err(DEFAULT_SCHEME, n) for n in (2, 4, 8)]
    assert all(3.3 < a / b < 4.7 for a, b in zip(e, e[1:])), e
    old = [err("semi_implicit_euler", n) for n in (2, 4)]
    assert 1.6 < old[0] / old[1] < 2.4 and e[0] < old[0] / 5, (e, old)


def test_default_scheme_is_cheaper_than_rk4_with_margin(m03):
    model, _, p, x0, u = m03
    lam, _ = stiffest(model, x0, u, p)
    h_rk4 = RK4_REAL_AXIS_LIMIT / abs(lam.real) / 2          # factor-2 stability margin
    rk4_cost = math.ceil(H / h_rk4) * make_step_function(model, "rk4").n_instructions()
    step_cost = make_step_function(model, DEFAULT_SCHEME).n_instructions()
    sie_cost = make_step_function(model, "semi_implicit_euler").n_instructions()
    assert math.ceil(H / DEFAULT_SUBSTEP) * step_cost < rk4_cost, (step_cost, rk4_cost)
    assert step_cost < 0.8 * sie_cost, (step_cost, sie_cost)


def test_default_step_is_its_definition(m03):
    """One step of the generated scheme against the formula in m03_plant.integrators evaluated
    independently with numpy: M, Q, the contacts' Q_c and h from the model's functions at the
    drift point, the velocity Jacobians by central finite differences (not CasADi's AD), the
    kick by numpy's pivoting LU — at a standing state given random velocities (feet in
    contact and sliding, so that every term of the kick acts)."""
    model, _, p, x0, u = m03
    nq = len(model.coordinates)
    rng = np.random.default_rng(3)
    x = x0.copy()
    x[nq:2 * nq] = 0.05 * rng.standard_normal(nq)
    h = DEFAULT_SUBSTEP
    q, v, d = x[:nq], x[nq:2 * nq], x[2 * nq:]
    qm = q + 0.5 * h * v
    f = model.functions
    num = lambda F, *a: np.array(F(*a)).ravel()                       # noqa: E731
    # the rest of x is the motors' t_ff filters; the mechanics see their held values over the
    # sub-step, here (t_ff = 0 from 0) the filters themselves, which stay put
    d_next, d_held = (np.array(g).ravel() for g in f["discrete_update"](x, u, p, h))
    assert len(d) == len(model.discrete) == 6
    np.testing.assert_array_equal(d_held, d)
    np.testing.assert_array_equal(d_next, d)
    Q = lambda vv: num(f["generalized_force"], np.concatenate([qm, vv, d]), u, p)   # noqa: E731
    Qc = lambda vv: num(f["contact_force"], np.concatenate([qm, vv, d]), u, p)      # noqa: E731
    eps = 1e-6
    D_c, D_o = np.zeros((nq, nq)), np.zeros((nq, nq))
    for j in range(nq):
        e = np.zeros(nq)
        e[j] = eps
        dc = (Qc(v + e) - Qc(v - e)) / (2 * eps)
        D_c[:, j], D_o[:, j] = dc, (Q(v + e) - Q(v - e)) / (2 * eps) - dc
    assert np.abs(D_c).max() > 1e3                                  # the contacts really act
    M = np.array(f["mass_matrix"](qm, p))
    r = Q(v) - num(f["bias"], qm, v, p)
    v_next = v + np.linalg.solve(M - h * (D_c + 0.5 * D_o), h * r)
    expected = np.concatenate([qm + 0.5 * h * v_next, v_next, d])
    got = np.array(make_step_function(model, DEFAULT_SCHEME)(x, u, p, h)).ravel()
    np.testing.assert_allclose(got, expected, rtol=0, atol=1e-9 * (1 + np.abs(expected).max()))
    assert np.abs(got[nq:2 * nq] - v).max() > 1e-4                # a step that moved
