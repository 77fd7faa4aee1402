"""The Savitzky-Golay window chosen from the data (preprocess.choose_window) against what it
predicts: on signals whose true derivatives are known, its window's actual error is close to the
best window's in hindsight; and across a sweep of noise levels and log lengths the loop's gains
with the chosen window come close to the best fixed window's (slow)."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.signal import savgol_filter

from m03_plant.ident.preprocess import _windows, choose_window, noise_sigma, prepare


def _signal(dt, T, sigma, seed):
    rng = np.random.default_rng(seed)
    t = np.arange(int(T / dt)) * dt
    amps, freqs = [0.8, 0.4, 0.2, 0.1], [0.23, 0.7, 1.6, 3.1]
    ph = rng.uniform(0, 2 * np.pi, 4)
    x = sum(a * np.sin(2 * np.pi * f * t + p) for a, f, p in zip(amps, freqs, ph))
    x2 = sum(-a * (2 * np.pi * f) ** 2 * np.sin(2 * np.pi * f * t + p) for a, f, p in zip(amps, freqs, ph))
    return t, x + rng.normal(0, sigma, t.size), x2


@pytest.mark.parametrize("sigma,dt", [(2e-4, 0.002), (1e-3, 0.002), (5e-5, 0.001), (2e-4, 0.005)])
def test_chosen_window_is_near_the_best_in_hindsight(sigma, dt):
    """The window chosen for the bias-corrected estimator against the actual error of that
    estimator (prepare with the window as an override) at every candidate window; and the plain
    estimator's choice against the plain estimator's error."""
    t, x, x2 = _signal(dt, 20.0, sigma, 1)
    # the noise about a 21-sample smooth: exact while 21 samples are short against the motion
    # (at 200 Hz its 3.1 Hz component leaks in and the estimate is high: the window errs long)
    assert noise_sigma(x) == pytest.approx(sigma, rel=0.1) or dt > 0.002
    # the default: the plain estimator's predicted error, against its actual error
    w, info = choose_window({"q": x}, dt, {"q": 2})
    e0 = {k: float(np.sqrt(np.mean((savgol_filter(x, k, 3, deriv=2, delta=dt) - x2)[300:-300] ** 2)))
          for k in _windows(x.size, dt, 3)}
    assert e0[w] <= 1.15 * min(e0.values()), (w, min(e0, key=e0.get))
    assert info["window_s"] == pytest.approx(w * dt)
    # corrected=True: the bias-corrected estimator's predicted error, against its actual error
    w1, _ = choose_window({"q": x}, dt, {"q": 2}, corrected=True)
    err = {}
    for k in _windows(x.size, dt, 3):
        p = prepare({"q": (t, x)}, {"window_s": k * dt})
        err[k] = float(np.sqrt(np.mean((p.d2["q"] - x2)[300:-300] ** 2)))
    assert err[w1] <= 1.1 * min(err.values()), (w1, min(err, key=err.get))
    # the default's window, corrected and despiked, is better than uncorrected and undespiked, at
    # 200 Hz too (0.69 vs 0.83 rad/s^2; the despiker used to replace 6 % of this spike-free
    # signal's samples, now 1.5 %: 0.90 vs 0.83)
    assert err[w] < e0[w]


def test_window_override_and_report(tmp_path):
    t, x, _ = _signal(0.002, 10.0, 2e-4, 2)
    series = {"q": (t, x), "tau": (t, np.cos(t))}
    auto = prepare(series, {}, {"q": 2})
    assert auto.window_choice["rule"].startswith("plug-in") and auto.window == auto.window_choice["window"]
    fixed = prepare(series, {"window_s": 0.05}, {"q": 2})
    assert fixed.window == 25 and "override" in fixed.window_choice["rule"]
    from m03_plant.ident import DataError
    with pytest.raises(DataError, match="window_s"):
        prepare(series, {"window_s": "wide"}, {"q": 2})


def test_bias_correction_reduces_the_derivative_error():
    # the leading bias M_4(w) x^(4) subtracted at the chosen window: the acceleration error falls
    t, x, x2 = _signal(0.002, 20.0, 2e-4, 3)
    series = {"q": (t, x)}
    off = prepare(series, {"bias_correction": False}, {"q": 2})
    on = prepare(series, {"window_s": off.window * off.dt}, {"q": 2})
    e = lambda p: float(np.sqrt(np.mean((p.d2["q"] - x2)[300:-300] ** 2)))  # noqa: E731
    assert e(on) < 0.9 * e(off)
    # the default (correction on, smooth signal: no derivative jump at the reversals) widens the
    # window to the corrected estimator's choice, whose actual error is lower still
    auto = prepare(series, {}, {"q": 2})
    assert auto.window > off.window and auto.window_choice["jump_test"]["q"]["p"] >= 0.01
    assert auto.window_choice["plain_window"] == off.window
    assert e(auto) < e(on)


def _coulomb_log(dt, T, sigma, seed, fc=0.15):
    """A pendulum with Coulomb friction (regularised over 5 mrad/s) under a multisine torque,
    integrated by RK4 at dt/8: its acceleration jumps by 2 fc / J at every velocity reversal."""
    rng = np.random.default_rng(seed)
    ph = rng.uniform(0, 2 * np.pi, 3)
    J, mgl, h = 0.15, 3.0, dt / 8

    def f(t, q, v):
        tau = (1.2 * np.sin(2 * np.pi * 0.3 * t + ph[0]) + 0.6 * np.sin(2 * np.pi * 0.9 * t + ph[1])
               + 0.4 * np.sin(2 * np.pi * 2.1 * t + ph[2]))
        return v, (tau - mgl * np.sin(q) - fc * np.tanh(v / 5e-3)) / J

    n = int(T / dt)
    out = np.empty(n)
    q = v = 0.0
    for i in range(n * 8):
        if i % 8 == 0:
            out[i // 8] = q
        t = i * h
        k1 = f(t, q, v)
        k2 = f(t + h / 2, q + h / 2 * k1[0], v + h / 2 * k1[1])
        k3 = f(t + h / 2, q + h / 2 * k2[0], v + h / 2 * k2[1])
        k4 = f(t + h, q + h * k3[0], v + h * k3[1])
        q += h / 6 * (k1[0] + 2 * k2[0] + 2 * k3[0] + k4[0])
        v += h / 6 * (k1[1] + 2 * k2[1] + 2 * k3[1] + k4[1])
    return np.arange(n) * dt, out + rng.normal(0, sigma, n)


@pytest.mark.parametrize("fc", [0.0, 0.15])
def test_reversal_jump_test_sees_a_friction_step(fc):
    """The jump test behind the window's widening: a Coulomb step in the acceleration at the
    velocity reversals is found (and the plain window kept); without friction it is not."""
    from m03_plant.ident.preprocess import reversal_jump_test

    t, x = _coulomb_log(0.002, 20.0, 2e-4, 4, fc)
    res = reversal_jump_test(x, 0.002, 45, 2)
    assert res["testable"] and res["n"] >= 8
    if fc:
        assert res["p"] < 0.01 and res["mean"] == pytest.approx(2 * fc / 0.15, rel=0.35)
        p = prepare({"q": (t, x)}, {}, {"q": 2})
        assert p.window == p.window_choice["plain_window"] and "jumps" in p.window_choice["rule"]
    else:
        assert res["p"] > 0.01


@pytest.mark.slow
def test_sweep_auto_window_gains_near_the_best_fixed_window(tmp_path):
    """Simple pendulum, 500 Hz, one undeclared effect (Stribeck, 12 ms delay, 0.11 N*m offset),
    AK noise x 1 and x 4, 10 s and 30 s. The gain measured is the issue's: how much the *true*
    model cuts the held-out error of the fitted declared model (1 - oracle / fitted), i.e. how much
    of the effect the preprocessing leaves visible. The chosen window against the best of four
    fixed windows in hindsight: for the delay and the offset (no derivative jump: the window of the
    bias-corrected estimator) within 5 points (measured: -1 ... +5), for the friction (the jump
    test keeps the plain estimator's window) within 10 (measured: -7 ... +2; README, window sweep).
    The loop adds an effect whenever it does with the best fixed window. (The loop's own gain,
    1 - final / fitted, rewards wide windows beyond what the truth achieves: their smearing lets
    Coulomb friction fit the smoothed Stribeck data better than the true law.)"""
    from ident_cases import window_case

    for effect in ("stribeck", "delay", "offset"):
        for k in (1.0, 4.0):
            for T in (10.0, 30.0):
                g, found = {}, {}
                for w in (0.05, 0.075, 0.1, 0.15, "auto"):
                    r = window_case(tmp_path / f"{effect}{k}{T}{w}", effect, k, T, w)
                    g[w] = 1 - r["oracle"] / r["base"]
                    found[w] = bool(r["added"])
                best = max((kk for kk in g if kk != "auto"), key=g.get)
                assert g["auto"] >= g[best] - (0.05 if effect in ("delay", "offset") else 0.10), (effect, k, T, g)
                assert found["auto"] or not found[best], (effect, k, T, found)
