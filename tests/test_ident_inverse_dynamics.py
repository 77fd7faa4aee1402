"""The inverse-dynamics residual (``EquationError.use_inverse_dynamics``): the acceleration error
mapped to torque by ``−B(p)⁻¹`` at the parameters evaluated. Checked against a second formulation
(the torque it names, added to the applied torque, makes the plant's own ``ode`` reproduce the
measured acceleration) and its Jacobian against central finite differences, with and without
internal (effect) states."""
from __future__ import annotations

import numpy as np
import pytest

from ident_cases import make_case
from m03_plant.ident.data import load_map, read_log
from m03_plant.ident.fit import EquationError
from m03_plant.ident.plants import PlantSource
from m03_plant.ident.preprocess import prepare


def _eq(tmp_path, plant, truth, effects, t_end=2.0):
    log, mp = make_case(tmp_path, plant, truth, t_end=t_end)
    src = PlantSource(plant)
    cmap = load_map(mp)
    model = src.build(effects)
    known = {v.name: v.unit for v in (*model.states, *model.inputs, *model.outputs)}
    prep = prepare(read_log(log, cmap, known).series, cmap.filter)
    eq = EquationError(model, prep, cmap.constants, tuple(cmap.fit.get("derive", ())))
    p0 = np.array(model.parameter_values(), float)
    eq.set_weights(eq.torque_weights(p0))
    eq.use_inverse_dynamics()
    assert eq.inverse_dynamics      # the plant has torque inputs: the option is in force
    return eq, model, p0


def test_inverse_dynamics_residual_is_the_torque_that_reproduces_the_acceleration(tmp_path):
    """Double pendulum at parameters away from the start (both inertias ×1.5): the residual's
    torque, added to the applied one, makes ode(x, τ + r) equal the measured acceleration; the
    fixed start map gives a different residual there (the quantity the fit used to see)."""
    import casadi as ca

    eq, model, p0 = _eq(tmp_path, "double_pendulum", [("torque_offset", "joint2", {"tau0": 0.1})], [])
    names = [pp.name for pp in model.parameters]
    p = p0.copy()
    for n in ("link1_inertia_joint", "link2_inertia_joint"):
        if n in names:
            p[names.index(n)] *= 1.5
    r = eq.residuals(p)
    X = eq.known_states(p)
    k = eq.eval_idx
    pr = eq.prep
    snames = [v.name for v in model.states]
    inames = [v.name for v in model.inputs]
    x = np.array([X[s] for s in snames])
    u = np.array([pr.value[n][k] for n in inames])
    tau_rows = [inames.index(s) for s in eq.signals[: eq.n_dyn]]
    u2 = u.copy()
    u2[tau_rows] += r[: eq.n_dyn]
    xs, us, ps = ca.SX.sym("x", model.nx), ca.SX.sym("u", model.nu), ca.SX.sym("p", model.np)
    f = ca.Function("f", [xs, us, ps], [model.ode(xs, us, ps)]).map(k.size)
    acc = np.asarray(f(x, u2, p))
    dyn = [snames.index(s) for s in eq.dyn_states]
    # the measured acceleration of each dynamic state: the derivative of its rate
    meas = np.array([X[s] for s in eq.dyn_states])   # placeholder replaced below
    for i, s in enumerate(eq.dyn_states):
        src = eq.sources[s]
        assert src.kind == "kinematic"
        meas[i] = pr.d2[eq.sources[src.source].source][k]
    np.testing.assert_allclose(acc[dyn], meas, rtol=1e-9, atol=1e-9 * np.abs(meas).max())
    # the fixed start map: a different number at these parameters
    eq.use_inverse_dynamics(False)
    assert np.abs(eq.residuals(p)[: eq.n_dyn] - r[: eq.n_dyn]).max() > 0.1 * np.abs(r[: eq.n_dyn]).max()


@pytest.mark.parametrize("plant,truth,effects,vary", [
    ("double_pendulum", [("torque_offset", "joint2", {"tau0": 0.1})], [("torque_offset", "joint2")],
     ["link1_inertia_joint", "link2_inertia_joint", "link1_com", "link2_com", "joint2.torque_offset.tau0"]),
    # internal states (the delay's Padé states, integrated along the data, with sensitivities)
    ("double_pendulum", [("time_delay", "joint1", {"T": 0.01})], [("time_delay", "joint1")],
     ["link1_inertia_joint", "link2_inertia_joint", "link2_com", "joint1.time_delay.T"]),
])
@pytest.mark.parametrize("eiv", [False, True], ids=["inverse_dynamics", "errors_in_variables"])
def test_inverse_dynamics_jacobian_matches_finite_differences(tmp_path, plant, truth, effects, vary, eiv):
    eq, model, p0 = _eq(tmp_path, plant, truth, effects)
    if eiv:
        # acceleration noise variances (rad/s²)², torque-type variances (N·m)², reference spreads
        eq.use_errors_in_variables(np.array([4.0, 9.0]), np.array([0.01, 0.004]), np.array([0.3, 0.1]))
        assert eq.eiv is not None
    names = [pp.name for pp in model.parameters]
    free = [names.index(n) for n in vary] if vary else \
        [i for i, pp in enumerate(model.parameters) if pp.min is None or pp.max is None or pp.max > pp.min][:8]
    p = p0.copy()
    p[free] *= 1.1
    p[free] += 1e-3
    r, J = eq.residuals_and_jacobian(p, free)
    np.testing.assert_allclose(r, eq.residuals(p), rtol=1e-10, atol=1e-12)
    if eiv:
        # a second evaluation: the plain inverse-dynamics residual times ref_j / √(tv_j + Σ_i W_ji² av_i)
        av, tv, ref = eq.eiv
        W = eq.torque_weights(p)
        eq.use_inverse_dynamics(False)
        eq.use_inverse_dynamics(True)
        plain = eq.residuals(p)[: eq.n_dyn]
        sd = np.sqrt(tv[:, None] + np.einsum("kji,i->jk", W ** 2, av))
        np.testing.assert_allclose(r[: eq.n_dyn], plain * ref[:, None] / sd, rtol=1e-10, atol=1e-12)
        assert np.abs(r[: eq.n_dyn] - plain).max() > 1e-3 * np.abs(plain).max()
        eq.use_errors_in_variables(av, tv, ref)
    for c, i in enumerate(free):
        h = 1e-6 * max(1.0, abs(p[i]))
        pp_, pm_ = p.copy(), p.copy()
        pp_[i] += h
        pm_[i] -= h
        fd = (eq.residuals(pp_) - eq.residuals(pm_)).ravel(order="F") / (2 * h)
        scale = np.abs(fd).max() + 1e-12
        assert np.abs(J[:, c] - fd).max() <= 1e-4 * scale, names[i]


def test_unknown_residual_option_is_refused_by_name(tmp_path):
    import tomllib

    import tomli_w

    from m03_plant.ident import run
    from m03_plant.ident.errors import MapError

    log, mp = make_case(tmp_path, "simple_pendulum", [], t_end=2.0)
    doc = tomllib.loads(mp.read_text())
    doc["fit"]["residual"] = "torque"
    mp.write_text(tomli_w.dumps(doc))
    with pytest.raises(MapError, match=r"\[fit\] residual = 'torque'.*inverse_dynamics"):
        run("simple_pendulum", log, mp, figures=False)
