"""LIPM / DCM (m03_ctrl/dcm.py, paper Sec. 4.1): eqs. (3)-(6) against a numerical integration,
the N-step capture recursion against a hand computation and its closed-form limit, and the
footstep rule closing the loop on an ideal LIPM."""
from __future__ import annotations

import math

import pytest
from scipy.integrate import solve_ivp

from m03_ctrl import dcm

W = dcm.omega(0.58)


def test_omega_and_bad_input():
    assert W == pytest.approx(math.sqrt(9.81 / 0.58))
    with pytest.raises(ValueError):
        dcm.omega(0.0)
    with pytest.raises(ValueError):
        dcm.capture_recursion([0.0], W, 0.5)
    with pytest.raises(ValueError):
        dcm.capture_recursion([0.0, 0.1], W, 0.0)


def test_lipm_closed_form_and_eq6_against_scipy():
    x0, v0, u, T = 0.02, 0.15, -0.01, 0.5
    sol = solve_ivp(lambda t, y: [y[1], W * W * (y[0] - u)], (0, T), [x0, v0], rtol=1e-11,
                    atol=1e-13)
    x, v, a = dcm.lipm_state(x0, v0, u, W, T)
    assert (x, v) == pytest.approx((sol.y[0, -1], sol.y[1, -1]), abs=1e-8)
    assert a == pytest.approx(W * W * (x - u))
    # eq. (6) is the DCM of that same state
    assert dcm.dcm_after(dcm.dcm(x0, v0, W), u, W, T) == pytest.approx(dcm.dcm(x, v, W), abs=1e-8)
    # eq. (4): the COM converges to a constant DCM
    xi = dcm.dcm(x, v, W)
    assert v == pytest.approx(W * (xi - x))


def test_capture_recursion_by_hand_and_its_limit():
    L, T = 0.075, 0.5
    e = math.exp(-W * T)
    # two steps: the DCM must end on the last foot 2L; one step earlier L + (2L - L) e^{-wT}
    assert dcm.capture_recursion([0.0, L, 2 * L], W, T) == pytest.approx([L + L * e, 2 * L])
    three = dcm.capture_recursion([0.0, L, 2 * L, 3 * L], W, T)
    assert three[0] == pytest.approx(L + (L + L * e) * e)
    # the offset grows with N to the periodic value L / (e^{wT} - 1)
    offs = [dcm.dcm_offset([i * L for i in range(n + 1)], W, T) for n in (1, 2, 4, 8, 30)]
    assert offs == sorted(offs) and offs[0] == 0.0
    assert offs[-1] == pytest.approx(dcm.steady_offset(L, W, T), rel=1e-12)
    # standing still: the DCM rests on the foot
    assert dcm.dcm_offset([0.3, 0.3, 0.3], W, T) == 0.0


def test_footstep_rule_walks_an_ideal_lipm_at_the_commanded_speed_and_captures_it():
    """Closed loop on an ideal LIPM: each step the next footstep is the predicted end-of-step
    DCM minus the recursion's offset (N = 3); the COP sits on the stance foot. From rest with a
    disturbed DCM the steps converge to L = v T, then the last steps (v = 0) capture it."""
    T, v, N = 0.5, 0.15, 3
    profile = [v] * 12 + [0.0] * 4
    u, x, dx = 0.0, 0.01, 0.0               # a 1 cm lean forward of the foot, at rest
    feet = [u]
    for k in range(len(profile)):
        plan = [u]
        for j in range(k, k + N):
            plan.append(plan[-1] + (profile[j] if j < len(profile) else 0.0) * T)
        b = dcm.dcm_offset(plan, W, T)
        u_next = dcm.next_footstep(dcm.dcm(x, dx, W), u, W, T, b)
        x, dx, _ = dcm.lipm_state(x, dx, u, W, T)
        u = u_next
        feet.append(u)
    steps = [b - a for a, b in zip(feet, feet[1:])]
    assert steps[6:12] == pytest.approx([v * T] * 6, abs=2e-3)
    assert abs(steps[-1]) < 1e-3
    xi = dcm.dcm(x, dx, W)
    assert xi == pytest.approx(u, abs=2e-3)      # captured: the DCM on the last foot
