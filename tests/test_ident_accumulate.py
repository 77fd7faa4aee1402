"""The compiled accumulation of internal (effect) states against independent references: CasADi's
own virtual machine on the same sub-steps (``mapaccum`` of the symbolically composed step), and
central finite differences of the trajectory for the forward sensitivities."""
from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

from ident_cases import make_case
from m03_plant.ident import accumulate
from m03_plant.ident.accumulate import Accumulator
from m03_plant.ident.data import load_map, read_log
from m03_plant.ident.fit import EquationError
from m03_plant.ident.plants import PlantSource
from m03_plant.ident.preprocess import prepare


@pytest.fixture(scope="module")
def bench_eq(tmp_path_factory):
    """The joint bench with both internal-state effects (Dahl hysteresis states, Padé delay
    states) on a 3 s log with hysteresis in it."""
    d = tmp_path_factory.mktemp("acc")
    log, mp = make_case(d, "joint_bench", [("cable_hysteresis", "knee", {"f_h": 40.0, "sigma": 3e5})],
                        t_end=3.0)
    src = PlantSource("joint_bench")
    cmap = load_map(mp)
    model = src.build([("cable_hysteresis", "knee"), ("time_delay", "knee")])
    known = {v.name: v.unit for v in (*model.states, *model.inputs, *model.outputs)}
    prep = prepare(read_log(log, cmap, known).series, cmap.filter)
    eq = EquationError(model, prep, cmap.constants)
    p = np.array(model.parameter_values(), float)
    names = [pp.name for pp in model.parameters]
    p[names.index("knee.cable_hysteresis.f_h")] = 35.0
    p[names.index("knee.time_delay.T")] = 0.004
    return eq, p, names


def _pair(eq, sub, width_states):
    """The same accumulation compiled and in CasADi's virtual machine."""
    A, B, C = eq.Dz[:, :-1], eq.Dz[:, 1:], eq._zsub_table
    comp = Accumulator(sub, A, B, C, compile=True)
    vm = Accumulator(sub, A, B, C, compile=False)
    return comp, vm


def test_compiled_trajectory_matches_the_virtual_machine(bench_eq):
    eq, p, _ = bench_eq
    # internal: Dahl hysteresis (2), Padé delay (2) and the motor's firmware t_ff filter
    assert eq.nz == 5 and eq._m_sub > 1
    assert "d.knee.tau_ff_filtered" in eq.internal
    comp, vm = _pair(eq, eq._zsub, eq.nz)
    if not comp.compiled:
        pytest.skip("no working C compiler here")
    z0 = np.asarray(eq._z0(p)[0]).ravel()
    Zc, Zv = comp(z0, eq._pz(p)), vm(z0, eq._pz(p))
    assert Zc.shape == (eq.nz, eq._zidx.size - 1)
    assert np.all(np.isfinite(Zc))
    # the hysteresis states move (the log excites them), and both evaluations agree to rounding
    assert np.ptp(Zc, axis=1).max() > 1.0
    np.testing.assert_allclose(Zc, Zv, rtol=1e-12, atol=1e-12 * np.abs(Zv).max())


def test_compiled_sensitivities_match_the_vm_and_finite_differences(bench_eq):
    eq, p, names = bench_eq
    zfree = tuple(names.index(n) for n in ("knee.cable_hysteresis.f_h", "knee.cable_hysteresis.sigma",
                                           "knee.time_delay.T"))
    acc = eq._zs_acc(zfree)
    if not acc.compiled:
        pytest.skip("no working C compiler here")
    vm = Accumulator(acc.sub, eq.Dz[:, :-1], eq.Dz[:, 1:], eq._zsub_table, compile=False)
    z0, dz0 = eq._z0(p)
    dz0 = np.asarray(dz0).reshape(eq.nz, -1)[:, list(zfree)]
    x0 = np.concatenate([np.asarray(z0).ravel(), dz0.ravel(order="F")])
    Xc, Xv = acc(x0, eq._pz(p)), vm(x0, eq._pz(p))
    np.testing.assert_allclose(Xc, Xv, rtol=1e-11, atol=1e-11 * np.abs(Xv).max())
    # forward sensitivities against central differences of the (compiled) trajectory
    S = Xc[eq.nz:].reshape(eq.nz, len(zfree), -1, order="F")
    for c, i in enumerate(zfree):
        h = 1e-5 * abs(p[i])
        pp, pm = p.copy(), p.copy()
        pp[i] += h
        pm[i] -= h
        fd = (eq.internal_states(pp)[:, 1:] - eq.internal_states(pm)[:, 1:]) / (2 * h)
        scale = np.abs(fd).max()
        assert scale > 0, names[i]
        assert np.abs(S[:, c] - fd).max() <= 1e-4 * scale, names[i]


def test_equal_sub_steps_share_one_library(bench_eq):
    eq, p, _ = bench_eq
    n0 = len(accumulate._LIBS)
    a1 = Accumulator(eq._zsub, eq.Dz[:, :-1], eq.Dz[:, 1:], eq._zsub_table, compile=True)
    # the same sub-step on other data (another stretch, another step length) reuses the code
    a2 = Accumulator(eq._zsub, eq.Dz[:, 1:-1], eq.Dz[:, 2:], eq._zsub_table[:, :2], compile=True)
    if not a1.compiled:
        pytest.skip("no working C compiler here")
    assert len(accumulate._LIBS) <= n0 + 1
    assert a2._lib is a1._lib


def test_without_a_compiler_the_virtual_machine_gives_the_same_numbers(bench_eq, monkeypatch):
    eq, p, _ = bench_eq
    monkeypatch.setenv("CC", "/nonexistent/cc")
    acc = Accumulator(eq._zsub, eq.Dz[:, :-1], eq.Dz[:, 1:], eq._zsub_table, compile=True)
    assert not acc.compiled
    z0 = np.asarray(eq._z0(p)[0]).ravel()
    monkeypatch.delenv("CC")
    ref = Accumulator(eq._zsub, eq.Dz[:, :-1], eq.Dz[:, 1:], eq._zsub_table, compile=False)
    np.testing.assert_array_equal(acc(z0, eq._pz(p)), ref(z0, eq._pz(p)))


def test_mismatched_data_is_an_error():
    x, a, b, c, p = (ca.SX.sym(n, k) for n, k in (("x", 1), ("a", 2), ("b", 2), ("c", 1), ("p", 1)))
    sub = ca.Function("s", [x, a, b, c, p], [x + c * (a[0] - b[1]) * p])
    with pytest.raises(ValueError, match="shape"):
        Accumulator(sub, np.zeros((2, 10)), np.zeros((2, 9)), np.ones(3))
    with pytest.raises(ValueError, match="data values"):
        Accumulator(sub, np.zeros((3, 10)), np.zeros((3, 10)), np.ones(3))
    # a tiny accumulation by hand: x_{k+1} = x_k + sum_s c_s (a_k0 - b_k1) p
    A, B = np.arange(20.0).reshape(2, 10), np.ones((2, 10))
    acc = Accumulator(sub, A, B, [0.5, 0.25, 0.25], compile=True)
    want = np.cumsum((A[0] - B[1]) * 2.0) + 1.0
    np.testing.assert_allclose(acc([1.0], [2.0]).ravel(), want, rtol=1e-15)
