"""Python-side simulation and step functions against an independent integrator (SciPy's DOP853
at tight tolerance on the same ode), plus the input forms and the errors for bad input."""
from __future__ import annotations

import casadi as ca
import numpy as np
import pytest
from scipy.integrate import solve_ivp

from m03_plant.integrators import make_step_function
from m03_plant.models import build
from m03_plant.simulate import simulate


@pytest.fixture(scope="module")
def dp():
    return build("double_pendulum")


def _reference(plant, p, x0, u_of_t, t):
    """DOP853 with the input held piecewise constant per communication step (as simulate does)."""
    xs, x = [np.array(x0, float)], np.array(x0, float)
    for k in range(len(t) - 1):
        uk = u_of_t(t[k])
        sol = solve_ivp(lambda _, z: np.array(plant.ode(z, uk, p)).ravel(), (t[k], t[k + 1]), x,
                        method="DOP853", rtol=1e-12, atol=1e-12)
        x = sol.y[:, -1]
        xs.append(x)
    return np.array(xs)


def test_rk4_matches_dop853_at_fourth_order(dp):
    p = np.array(dp.parameter_values())
    u_of_t = lambda t: [0.4 * np.sin(3 * t), 0.8 * np.cos(2 * t)]   # the rig's excitation levels # noqa: E731
    x0 = [0.5, -0.3, 0.0, 0.0]
    dt = 0.02
    t = np.arange(0, 1.0 + 1e-12, dt)
    ref = _reference(dp, p, x0, u_of_t, t)
    errs = []
    for sub in (1, 2, 4):
        res = simulate(dp, 1.0, dt, inputs=u_of_t, x0=x0, substeps=sub)
        np.testing.assert_allclose(res.time, t, atol=1e-12)
        errs.append(np.abs(res.states - ref).max())
    orders = np.log2(np.array(errs[:-1]) / np.array(errs[1:]))
    print(f"rk4 vs DOP853: max state errors {errs}, orders {orders}")
    assert errs[-1] < 2e-5 and np.all(orders > 3.7)


def test_input_forms_agree(dp):
    f = lambda t: [0.3 * t, -0.2]                                    # noqa: E731
    a = simulate(dp, 0.2, 0.01, inputs=f)
    b = simulate(dp, 0.2, 0.01, inputs={"joint1.tau_cmd": lambda t: 0.3 * t, "joint2.tau_cmd": -0.2})
    c = simulate(dp, 0.2, 0.01, inputs=np.array([f(t) for t in a.time]))
    d = simulate(dp, 0.2, 0.01, inputs=np.array([f(t) for t in a.time[:-1]]))   # one row per step
    for r in (b, c):
        np.testing.assert_array_equal(a.states, r.states)
    np.testing.assert_array_equal(a.states, d.states)
    assert a.y("joint1.tau")[5] == pytest.approx(0.3 * a.time[5])
    assert set(a.as_dict()) == {"time"} | {v.name for v in dp.outputs}


def test_step_function_is_the_simulation_step(dp):
    step = make_step_function(dp, "rk4", 3)
    p = dp.parameter_values()
    x0 = [0.1, 0.2, 0.3, 0.4]
    res = simulate(dp, 0.01, 0.01, inputs=[[0.1, 0.2]], x0=x0, step_function=step)
    np.testing.assert_array_equal(res.states[1], np.array(step(x0, [0.1, 0.2], p, 0.01)).ravel())
    assert isinstance(step, ca.Function) and step.name_in() == ["x", "u", "p", "h"]


def test_bad_input_gets_a_clear_error(dp):
    with pytest.raises(ValueError, match="dt must be a positive"):
        simulate(dp, 1.0, 0.0)
    with pytest.raises(ValueError, match="inputs must give 2 values per sample"):
        simulate(dp, 0.1, 0.01, inputs=np.zeros((11, 3)))
    with pytest.raises(ValueError, match="NaN or Inf"):
        simulate(dp, 0.1, 0.01, inputs={"joint1.tau_cmd": np.nan})
    with pytest.raises(KeyError, match="no input named 'joint3.tau_cmd'"):
        simulate(dp, 0.1, 0.01, inputs={"joint3.tau_cmd": 1.0})
    with pytest.raises(KeyError, match="no parameter named 'link3_mass'"):
        simulate(dp, 0.1, 0.01, params={"link3_mass": 1.0})
    with pytest.raises(ValueError, match="x0 must have 4 entries"):
        simulate(dp, 0.1, 0.01, x0=[0, 0])
    with pytest.raises(ValueError, match="unknown integration method 'rk45'"):
        make_step_function(dp, "rk45")
    with pytest.raises(ValueError, match="substeps must be a positive integer"):
        make_step_function(dp, "rk4", 0)


def test_jit_step_function_gives_the_same_trajectory(dp):
    from m03_plant.integrators import jit_step_function
    u = lambda t: [0.4 * np.sin(3 * t), 0.8 * np.cos(2 * t)]        # noqa: E731
    a = simulate(dp, 0.5, 0.01, inputs=u, substeps=2)
    b = simulate(dp, 0.5, 0.01, inputs=u, step_function=jit_step_function(dp, "rk4", 2))
    np.testing.assert_allclose(b.states, a.states, rtol=0, atol=1e-13)


def test_sparse_solve_matches_a_dense_solver():
    """integrators.sparse_solve (pivot-free elimination over the structural non-zeros, the
    FMU kick's solver) against numpy's LU with pivoting, on a block-arrow pattern like M03's
    kick matrix (a 3-coordinate base coupled to two 5-coordinate legs) with a positive definite
    symmetric part and a non-symmetric perturbation; a structurally zero pivot is refused."""
    from m03_plant.integrators import sparse_solve
    n, legs = 13, ((3, 8), (8, 13))
    mask = np.zeros((n, n), bool)
    mask[:3, :3] = True
    for a, b in legs:
        mask[a:b, a:b] = mask[:3, a:b] = mask[a:b, :3] = True
    rng = np.random.default_rng(7)
    rows, cols = np.nonzero(mask)
    sp = ca.Sparsity.triplet(n, n, rows.tolist(), cols.tolist())
    nz_rows, nz_cols = (np.array(a) for a in sp.get_triplet())   # CasADi's non-zero order
    A = ca.SX.sym("A", sp)
    b = ca.SX.sym("b", n)
    f = ca.Function("f", [A, b], [sparse_solve(A, b)])
    for _ in range(5):
        L = rng.standard_normal((n, n)) * mask
        K = L @ L.T * mask + n * np.eye(n) + 0.3 * rng.standard_normal((n, n)) * mask
        rhs = rng.standard_normal(n)
        x = np.array(f(ca.DM(sp, K[nz_rows, nz_cols]), rhs)).ravel()
        np.testing.assert_allclose(x, np.linalg.solve(K, rhs), rtol=1e-12, atol=1e-12)
    Z = ca.SX.sym("Z", ca.Sparsity.triplet(2, 2, [0, 1], [1, 0]))
    with pytest.raises(ValueError, match="structurally zero pivot"):
        sparse_solve(Z, ca.SX.sym("c", 2))
