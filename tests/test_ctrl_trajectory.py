"""The quintic joint trajectories of m03_ctrl (paper eqs. 8-10) against their boundary conditions
and against independent formulations of the same boundary-value problem: the 6x6 linear system
solved by numpy, and scipy's Bernstein-basis interpolant from derivatives."""
from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.interpolate import BPoly

from m03_ctrl.trajectory import PiecewiseQuintic, Quintic, quintic_coefficients

CASES = [  # q0, v0, a0, q1, v1, a1, T
    (0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 1.5),          # the paper's rest-to-rest move
    (-0.5, 0.0, 0.0, -1.0, 0.3, 0.0, 0.7),        # arrival at a desired velocity (Sec. 4.2)
    (0.2, -1.0, 3.0, 0.1, 2.0, -4.0, 0.25),       # general boundary conditions
]


@pytest.mark.parametrize("case", CASES)
def test_quintic_meets_its_six_boundary_conditions(case):
    q0, v0, a0, q1, v1, a1, T = case
    seg = Quintic(quintic_coefficients(q0, v0, a0, q1, v1, a1, T), T)
    assert seg.eval(0.0) == pytest.approx((q0, v0, a0), abs=1e-12)
    assert seg.eval(T) == pytest.approx((q1, v1, a1), abs=1e-9)


@pytest.mark.parametrize("case", CASES)
def test_quintic_equals_numpy_solution_of_the_linear_system(case):
    q0, v0, a0, q1, v1, a1, T = case
    rows = []
    for t in (0.0, T):
        rows.append([t ** k for k in range(6)])                                   # eq. (8)
        rows.append([k * t ** (k - 1) if k >= 1 else 0.0 for k in range(6)])       # eq. (9)
        rows.append([k * (k - 1) * t ** (k - 2) if k >= 2 else 0.0 for k in range(6)])  # eq. (10)
    rhs = [q0, v0, a0, q1, v1, a1]
    c_ref = np.linalg.solve(np.array(rows), np.array(rhs))
    assert np.allclose(quintic_coefficients(*case), c_ref, rtol=1e-9, atol=1e-9)


@pytest.mark.parametrize("case", CASES)
def test_quintic_matches_scipy_bpoly_from_derivatives(case):
    q0, v0, a0, q1, v1, a1, T = case
    ref = BPoly.from_derivatives([0.0, T], [[q0, v0, a0], [q1, v1, a1]])
    seg = Quintic.between(q0, q1, T, v0=v0, a0=a0, v1=v1, a1=a1)
    for t in np.linspace(0.0, T, 37):
        q, v, a = seg.eval(float(t))
        assert q == pytest.approx(float(ref(t)), abs=1e-10)
        assert v == pytest.approx(float(ref(t, 1)), abs=1e-9)
        assert a == pytest.approx(float(ref(t, 2)), abs=1e-8)


def test_rest_to_rest_peaks_are_the_known_closed_form():
    """For a rest-to-rest quintic of height h in time T the peak speed is 15/8 h/T at T/2 and
    the peak acceleration 10/sqrt(3) h/T^2 at (1/2 -+ sqrt(3)/6) T (minimum-jerk profile)."""
    h, T = 1.5, 1.5
    seg = Quintic.between(0.0, h, T)
    assert seg.eval(T / 2)[1] == pytest.approx(15 / 8 * h / T, rel=1e-12)
    ta = (0.5 - math.sqrt(3) / 6) * T
    assert seg.eval(ta)[2] == pytest.approx(10 / math.sqrt(3) * h / T ** 2, rel=1e-9)
    ts = np.linspace(0, T, 2001)
    assert max(abs(seg.eval(float(t))[1]) for t in ts) <= 15 / 8 * h / T + 1e-12


def test_piecewise_plan_is_continuous_and_holds_outside():
    start = {"a": 0.1, "b": -0.2}
    plan = PiecewiseQuintic(start, [(1.0, {}), (1.5, {"a": 0.4, "b": -0.8}), (0.5, {}),
                                    (1.5, {"a": 0.1, "b": -0.2})])
    assert plan.duration == pytest.approx(4.5)
    assert plan.eval(-1.0) == {"a": (0.1, 0.0, 0.0), "b": (-0.2, 0.0, 0.0)}   # before: start
    assert plan.eval(0.0)["a"] == pytest.approx((0.1, 0.0, 0.0))
    assert plan.eval(2.5)["b"] == pytest.approx((-0.8, 0.0, 0.0), abs=1e-12)
    assert plan.eval(10.0) == {"a": (0.1, 0.0, 0.0), "b": (-0.2, 0.0, 0.0)}
    eps = 1e-9
    for tb in plan.times[1:-1]:                       # position, velocity, acceleration continuous
        lo, hi = plan.eval(tb - eps), plan.eval(tb + eps)
        for j in start:
            assert lo[j] == pytest.approx(hi[j], abs=1e-6)


def test_bad_boundary_values_are_refused():
    with pytest.raises(ValueError, match="duration"):
        quintic_coefficients(0, 0, 0, 1, 0, 0, 0.0)
    with pytest.raises(ValueError, match="q1"):
        quintic_coefficients(0, 0, 0, math.nan, 0, 0, 1.0)
    with pytest.raises(ValueError, match="unknown joints"):
        PiecewiseQuintic({"a": 0.0}, [(1.0, {"z": 1.0})])
