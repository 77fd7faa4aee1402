"""Preprocessing of logged signals, every choice stated (the report repeats them):

1. **Despiking** (Hampel filter) on each signal's own samples: a sample is a spike when it is more
   than ``spike_sigma`` (default 4) robust standard deviations (1.4826·MAD over a centred window of
   ``spike_halfwidth`` = 3 samples each side) away from the window median *and* more than 3 of the
   signal's quantisation steps away (so quantised flat stretches, where MAD = 0, are not flagged);
   a spike is replaced by the window median. The threshold is never below ``spike_sigma`` × the
   signal's robust noise (1.4826·MAD about a 21-sample cubic smooth): a 7-sample MAD is itself
   noisy. Counts go to the report.
2. **Resampling** to a uniform grid at the median sampling interval of the time base, over the span
   every signal covers, by linear interpolation (non-uniform and multi-rate logs allowed).
3. **Smoothing and derivatives** by Savitzky–Golay filtering (``scipy.signal.savgol_filter``,
   polynomial order ``polyorder`` = 3, ``mode='interp'``): zero phase, and the *same* filter on
   every signal, so states, inputs and estimated derivatives carry the same (small) filter
   distortion and no relative delay. First and second derivatives come from the same fit.
   Quantisation (e.g. the MIT protocol's 3.8e-4 rad) is noise this filter averages out.
4. **The window is chosen from the data** (``window_s = "auto"``, the default; a number in
   ``[filter] window_s`` overrides it) by :func:`choose_window`: for each signal whose derivative
   enters the residual (a position differentiated twice, a rate once) the mean squared error of
   the plain Savitzky–Golay estimate is predicted for every candidate window as ``σ²·Σc²`` (the
   filter's noise gain; ``σ`` from :func:`noise_sigma`) plus ``M_j(w)²·mean(x⁽ʲ⁾²)`` (``M_j`` the
   filter's first non-vanishing moment ``Σc_k(kΔt)ʲ/j!``: j = 4 for a second derivative, 5 for a
   first, of the cubic filter; ``mean(x⁽ʲ⁾²)`` from a pilot derivative of order j+1 at the
   narrowest window, at least ``PILOT_RATIO`` × the chosen one, whose noise share is below a
   fifth, minus that share; iterated to a fixed point). The window minimising the sum of the
   signals' relative errors is chosen — the plug-in bandwidth of local polynomial regression (Fan
   & Gijbels 1996, ch. 4; Ruppert, Sheather & Wand 1995). Without a pilot window that separates
   the high derivative from the noise the choice falls back to ``FALLBACK_WINDOW_S``. Then, with
   ``bias_correction`` (default on), the leading bias ``M_j(w)·x⁽ʲ⁾`` of every value and
   derivative is subtracted (pilot of order j+1 over 2w+1 samples). ``choose_window(...,
   corrected=True)`` predicts the corrected estimator's error instead (:func:`corrected_coeffs`:
   one linear filter, its next moment j+2) and picks wider windows: ``prepare`` takes that
   window when the correction is on and no target's derivative jumps at its rate reversals
   (:func:`reversal_jump_test`; a friction law's discontinuity is what no bias expansion
   describes), else the plain choice (:func:`_widen_if_smooth`). Every number of the choice goes
   to the report.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy.ndimage import median_filter
from scipy.signal import savgol_coeffs, savgol_filter

from .errors import DataError

DEFAULTS = {"window_s": "auto", "polyorder": 3, "spike_sigma": 4.0, "spike_halfwidth": 3,
            "despike": True, "min_samples": 200, "min_windows": 20, "bias_correction": True}


@dataclass
class Prepared:
    """Signals on one uniform grid: ``value[name]``, ``d1[name]``, ``d2[name]`` (SG 0th/1st/2nd
    derivative), ``t`` (s, starting at the log's first common time), ``dt`` (s)."""
    t: np.ndarray
    dt: float
    window: int
    polyorder: int
    value: dict[str, np.ndarray]
    d1: dict[str, np.ndarray]
    d2: dict[str, np.ndarray]
    spikes: dict[str, int] = field(default_factory=dict)
    settings: dict = field(default_factory=dict)
    window_choice: dict = field(default_factory=dict)


def quantum(v: np.ndarray) -> float:
    """The signal's quantisation step: the smallest difference between distinct values that recurs
    (5th percentile of the positive gaps between sorted unique values); 0 for a continuous signal."""
    u = np.unique(v)
    if u.size < 3:
        return 0.0
    g = np.diff(u)
    g = g[g > 1e-12 * max(1.0, np.abs(u).max())]
    if g.size == 0:
        return 0.0
    q = float(np.percentile(g, 5))
    # a continuous (unquantised) signal has gaps spread over decades; a quantised one has gaps
    # that are integer multiples of the step
    ratio = g / q
    if np.median(np.abs(ratio - np.round(ratio))) < 0.05:
        return q
    return 0.0


def _robust_noise(v: np.ndarray) -> float:
    """The despiker's noise floor: 1.4826 x the median absolute deviation of ``v`` about a cubic
    Savitzky–Golay smooth over NOISE_WINDOW samples (corrected like :func:`noise_sigma`), robust
    to spikes however many (the DFKI simple pendulum's torque has more than 1 % spiky samples)."""
    w = NOISE_WINDOW
    if v.size < 3 * w:
        return 0.0
    e = (v - savgol_filter(v, w, 3, mode="interp"))[w:-w]
    c0 = float(savgol_coeffs(w, 3, use="dot")[w // 2])
    return float(1.4826 * np.median(np.abs(e - np.median(e))) / math.sqrt(1.0 - c0))


def hampel(v: np.ndarray, halfwidth: int, n_sigma: float) -> tuple[np.ndarray, int]:
    """Despiked copy of ``v`` and the number of replaced samples (rule in the module docstring)."""
    w = 2 * halfwidth + 1
    if v.size < w:
        return v.copy(), 0
    med = median_filter(v, size=w, mode="nearest")
    mad = median_filter(np.abs(v - med), size=w, mode="nearest")
    # floors: 3 quantisation steps (a quantised flat stretch has MAD = 0) and n_sigma x the
    # signal's own robust noise (_robust_noise): the MAD of 7 samples is a noisy estimate of the
    # spread — without that floor a spike-free signal with continuous noise lost 5.5 % (500 Hz)
    # of its samples to the median, which cost more derivative accuracy than the bias correction
    # gains (test_ident_window)
    thr = np.maximum(np.maximum(n_sigma * 1.4826 * mad, 3.0 * quantum(v)), n_sigma * _robust_noise(v))
    spikes = np.abs(v - med) > np.maximum(thr, 1e-12)
    out = v.copy()
    out[spikes] = med[spikes]
    return out, int(spikes.sum())


FALLBACK_WINDOW_S = 0.05   # without signals to choose for (no derivative enters the residual)
PILOT_NOISE_SHARE = 0.2    # pilot derivative: narrowest window whose noise share is below this
PILOT_RATIO = 2            # the bias derivative's pilot window: at least this x the chosen window
PILOT_ITER = 6
MAX_WINDOW_S = 1.0         # candidate windows up to this (and to a 25th of the log)


NOISE_WINDOW = 21   # samples of the cubic smooth the noise is measured about


def noise_sigma(v: np.ndarray) -> float:
    """Noise standard deviation of a uniformly sampled signal: the RMS of its deviation from a
    cubic Savitzky–Golay smooth over ``NOISE_WINDOW`` samples (the largest 1 % left out: spikes
    that escape despiking), divided by √(1 − c₀) (the share of white noise such a smooth leaves,
    c₀ its centre coefficient). Measured about a smooth rather than from differences: an encoder's
    quantisation of a slowly moving signal is a staircase, correlated over many samples, whose
    differences are mostly zero (DFKI logs: third differences say 6e-5 rad, the spread about the
    smooth 2e-4 rad)."""
    v = np.asarray(v, float)
    w = NOISE_WINDOW
    if v.size < 3 * w:
        return 0.0
    e = (v - savgol_filter(v, w, 3, mode="interp"))[w:-w]
    a = np.abs(e)
    keep = a <= np.percentile(a, 99)
    c0 = float(savgol_coeffs(w, 3, use="dot")[w // 2])
    return float(np.sqrt(np.mean(e[keep] ** 2) / (1.0 - c0)))


def _coeffs(w: int, order: int, deriv: int, dt: float) -> np.ndarray:
    """Savitzky–Golay coefficients (``use="dot"`` order) of the ``deriv``-th derivative at the
    centre, from a least-squares fit on the abscissa scaled to [-1, 1]: ``savgol_coeffs`` fits on
    integer positions, whose Vandermonde matrix is ill-conditioned for high orders over long windows
    (order 7, 183 samples: coefficients of a 6th derivative summing to 2e8 instead of 0 at 500 Hz,
    a pilot power 1e13 × too large, and a window choice collapsed to 17 samples)."""
    h = (w - 1) // 2
    x = np.arange(-h, h + 1) / max(h, 1)
    V = np.vander(x, order + 1, increasing=True)
    c = np.linalg.pinv(V)[deriv] * math.factorial(deriv) / (max(h, 1) * dt) ** deriv
    return c


def _moment(c: np.ndarray, dt: float, order: int, deriv: int) -> tuple[int, float]:
    """The filter's first non-vanishing moment beyond its order, (j, Σ c_k (k dt)^j / j!): a
    centred window's coefficients are even or odd in k as ``deriv`` is, so the moments of the
    other parity vanish: j = order+1 when order+1-deriv is even, else order+2."""
    h = (c.size - 1) // 2
    k = np.arange(-h, h + 1) * dt
    j = order + 1 if (order + 1 - deriv) % 2 == 0 else order + 2
    return j, float(np.sum(c * k ** j)) / math.factorial(j)


def _windows(n: int, dt: float, polyorder: int) -> list[int]:
    lo = max(polyorder + 2, 5) | 1
    hi = max(lo, min(n // 25, int(round(MAX_WINDOW_S / dt))) | 1)
    ws = sorted({int(round(x)) | 1 for x in np.geomspace(lo, hi, 40)})
    return [w for w in ws if lo <= w <= hi]


def _pilot_power(v: np.ndarray, dt: float, j: int, sigma: float, windows: list[int], min_window: int = 0) -> dict:
    """mean((x^(j))²) of the noise-free signal: a Savitzky–Golay j-th derivative (order j+1) at
    the narrowest window, not below ``min_window``, whose noise share (σ²·Σc²) is below
    PILOT_NOISE_SHARE of its mean square, minus that share."""
    order = j + 1
    out = {"deriv": j, "window": None, "power": 0.0}
    for w in windows:
        if w <= order + 1 or w < min_window:
            continue
        c = _coeffs(w, order, j, dt)
        e = np.correlate(v, c, mode="valid")[w // 2 + 1:-(w // 2 + 1) or None]
        if e.size < 10:
            break
        ms = float(np.mean(e ** 2))
        noise = sigma ** 2 * float(np.sum(c ** 2))
        if ms > 0 and noise <= PILOT_NOISE_SHARE * ms:
            out.update(window=w, power=ms - noise, noise_share=noise / ms)
            return out
    return out


def corrected_coeffs(w: int, order: int, nu: int, dt: float) -> tuple[np.ndarray, int]:
    """The bias-corrected estimator as one linear filter: the Savitzky–Golay ``nu``-th
    derivative's coefficients minus M_j(w) × the pilot's j-th derivative coefficients (order j+1,
    2w+1 samples: ``_bias``), centred on the pilot's length; and the pilot's length."""
    j, m = _moment(_coeffs(w, order, nu, dt), dt, order, nu)
    pw = max(2 * w + 1, j + 3) | 1
    c = np.zeros(pw)
    h = (pw - w) // 2
    c[h:h + w] = _coeffs(w, order, nu, dt)
    return c - m * _coeffs(pw, j + 1, j, dt), pw


def _moment_of(c: np.ndarray, dt: float, j: int) -> float:
    h = (c.size - 1) // 2
    k = np.arange(-h, h + 1) * dt
    return float(np.sum(c * k ** j)) / math.factorial(j)


def _mse_curve(v: np.ndarray, dt: float, nu: int, polyorder: int, ws: list[int], min_pilot: int,
               corrected: bool = True) -> dict:
    """Predicted mean squared error of the ``nu``-th derivative for every window ``ws``: of the
    plain Savitzky–Golay estimate (bias M_j·x⁽ʲ⁾), or with ``corrected`` of the bias-corrected one
    (``corrected_coeffs``: its leading bias is the next moment of the same parity, j+2, times
    x⁽ʲ⁺²⁾, and its variance the combined filter's noise gain)."""
    sigma = noise_sigma(v)
    j, _ = _moment(_coeffs(ws[-1], polyorder, nu, dt), dt, polyorder, nu)
    jb = j + 2 if corrected else j
    pilot = _pilot_power(v, dt, jb, sigma, ws, min_pilot)
    ref = _pilot_power(v, dt, nu, sigma, ws)   # the derivative's own mean square (the scale)
    mse = []
    for w in ws:
        if corrected:
            c, _ = corrected_coeffs(w, polyorder, nu, dt)
            m = _moment_of(c, dt, jb)
        else:
            c = _coeffs(w, polyorder, nu, dt)
            _, m = _moment(c, dt, polyorder, nu)
        mse.append(m ** 2 * pilot["power"] + sigma ** 2 * float(np.sum(c ** 2)))
    mse = np.array(mse)
    scale = ref["power"] if ref["power"] > 0 else max(float(np.max(mse)), 1e-300)
    return {"sigma": sigma, "j": jb, "pilot": pilot, "ref": ref, "mse": mse, "scale": scale}


def choose_window(grid_values: dict[str, np.ndarray], dt: float, targets: dict[str, int],
                  polyorder: int = 3, corrected: bool = False) -> tuple[int, dict]:
    """The Savitzky–Golay window (samples) minimising the predicted mean squared error of the
    derivatives ``targets`` = {signal: derivative order} (rule in the module docstring), and
    every number of the choice. The pilot of the bias derivative is at least ``PILOT_RATIO`` ×
    the window chosen, iterated to a fixed point (at most ``PILOT_ITER`` rounds): a pilot
    narrower than the window it serves sees the noise's (an encoder staircase's) own high
    derivatives as the signal's and drives the choice down."""
    n = min(v.size for v in grid_values.values())
    ws = _windows(n, dt, polyorder)
    w, history = 0, []
    for _ in range(PILOT_ITER):
        curves = {name: _mse_curve(grid_values[name], dt, nu, polyorder, ws, PILOT_RATIO * w, corrected)
                  for name, nu in targets.items()}
        total = sum(c["mse"] / c["scale"] for c in curves.values())
        w_new = ws[int(np.argmin(total))]
        history.append(w_new)
        if w_new == w:
            break
        w = w_new
    unresolved = [name for name, c in curves.items() if not c["pilot"]["window"]]
    if unresolved:
        # no pilot window separates the bias derivative from the noise (motion with content in the
        # noise band, e.g. a stiff controller's chattering): the predicted error would have no
        # bias term and run to the widest window; fall back to the fixed window instead
        w = max(int(round(FALLBACK_WINDOW_S / dt)) | 1, polyorder + 2 | 1)
        history.append(w)
    per = {}
    for name, c in curves.items():
        k = int(np.argmin(c["mse"]))
        per[name] = {"derivative": targets[name], "noise_sigma": c["sigma"], "bias_derivative": c["j"],
                     "bias_derivative_ms": c["pilot"]["power"], "pilot_window": c["pilot"]["window"],
                     "derivative_ms": c["ref"]["power"], "best_window": ws[k],
                     "best_window_s": ws[k] * dt, "predicted_rel_rms": math.sqrt(c["mse"][k] / c["scale"])}
    rule = ("plug-in: minimise the predicted bias^2 + variance of the derivatives entering the residual "
            "(preprocess.choose_window)")
    if unresolved:
        rule = (f"fallback to {FALLBACK_WINDOW_S} s: no pilot window separates the high derivative of "
                f"{', '.join(unresolved)} from its noise (noise share above {PILOT_NOISE_SHARE} at every "
                "window), so the bias cannot be predicted")
    info = {"rule": rule,
            "window": w, "window_s": w * dt, "signals": per, "iterations": history,
            "candidates_s": [x * dt for x in ws],
            "predicted_rel_rms": [math.sqrt(max(t, 0.0) / max(len(targets), 1)) for t in total]}
    return w, info


def prepare(series: dict[str, tuple[np.ndarray, np.ndarray]], settings: dict | None = None,
            targets: dict[str, int] | None = None) -> Prepared:
    """Despike, resample and smooth; DataError if the common span is too short for the filter.

    ``targets`` = {signal: derivative order}: the derivatives that enter the residual, for which
    the window is chosen when ``window_s`` is "auto" (without targets: FALLBACK_WINDOW_S)."""
    s = dict(DEFAULTS)
    s.update(settings or {})
    unknown = set(s) - set(DEFAULTS)
    if unknown:
        raise DataError(f"unknown [filter] setting(s) {sorted(unknown)}; known: {sorted(DEFAULTS)}")
    auto = isinstance(s["window_s"], str)
    if auto and s["window_s"] != "auto":
        raise DataError(f"[filter] window_s = {s['window_s']!r}: give a number of seconds or \"auto\"")
    if not auto and not (isinstance(s["window_s"], (int, float)) and s["window_s"] > 0):
        raise DataError(f"[filter] window_s = {s['window_s']!r}: must be a positive number of seconds")
    spikes = {}
    clean = {}
    for name, (t, v) in series.items():
        if s["despike"]:
            v, n = hampel(np.asarray(v, float), int(s["spike_halfwidth"]), float(s["spike_sigma"]))
            spikes[name] = n
        clean[name] = (np.asarray(t, float), v)
    t0 = max(t[0] for t, _ in clean.values())
    t1 = min(t[-1] for t, _ in clean.values())
    dts = [np.median(np.diff(t)) for t, _ in clean.values() if t.size > 1]
    if not dts or t1 <= t0:
        raise DataError("log too short: the mapped signals share no common time span")
    dt = float(min(dts))
    n = int(np.floor((t1 - t0) / dt + 1e-9)) + 1
    grid = t0 + dt * np.arange(n)
    raw = {name: np.interp(grid, t, v) for name, (t, v) in clean.items()}
    choice: dict = {}
    if not auto:
        window = int(round(s["window_s"] / dt)) | 1
        choice = {"rule": "[filter] window_s (override)", "window_s": float(s["window_s"])}
    elif targets and n >= 25 * (max(int(s["polyorder"]) + 2, 5) | 1):
        bad = [k for k in targets if k not in raw]
        if bad:
            raise DataError(f"window choice: signal(s) {bad} not in the log's mapped signals")
        # each signal on the grid's step but its own phase: a resampling between its samples (a
        # held column's shifted stamps) would average its noise and put kinks into its derivatives
        own = {}
        for k in targets:
            tk, vk = clean[k]
            own[k] = np.interp(tk[0] + dt * np.arange(int(np.floor((tk[-1] - tk[0]) / dt + 1e-9)) + 1), tk, vk)
        # chosen for the plain estimator (corrected=False); with the bias correction on and no
        # derivative jump at the reversals, for the corrected one (wider: 0.09 -> 0.13 s on the
        # simple-pendulum cases); with a jump (a friction law's velocity reversal, which a wide
        # window smooths until a wrong friction law fits better than the true one) the plain one
        window, choice = choose_window(own, dt, targets, int(s["polyorder"]), corrected=False)
        if s["bias_correction"] and choice["rule"].startswith("plug-in"):
            window, choice = _widen_if_smooth(own, dt, targets, int(s["polyorder"]), window, choice)
    else:
        window = int(round(FALLBACK_WINDOW_S / dt)) | 1
        choice = {"rule": f"no derivative to choose for: fixed {FALLBACK_WINDOW_S} s", "window_s": FALLBACK_WINDOW_S}
    window = max(window, int(s["polyorder"]) + 2 | 1)
    need = max(int(s["min_samples"]), int(s["min_windows"]) * window)
    if n < need:
        raise DataError(f"log too short: {n} samples at dt = {dt:.4g} s ({(n - 1) * dt:.3g} s) on the "
                        f"common time base; need at least {need} (= max(min_samples, min_windows x "
                        f"Savitzky-Golay window of {window} samples))")
    value, d1, d2 = {}, {}, {}
    po = int(s["polyorder"])
    for name, vg in raw.items():
        value[name] = savgol_filter(vg, window, po, deriv=0, mode="interp")
        d1[name] = savgol_filter(vg, window, po, deriv=1, delta=dt, mode="interp")
        d2[name] = savgol_filter(vg, window, po, deriv=2, delta=dt, mode="interp")
        if s["bias_correction"]:
            # the leading bias M_j(w) x^(j) of each estimate subtracted, x^(j) from a pilot over
            # twice the window: the same correction on every signal
            for nu, arr in ((0, value[name]), (1, d1[name]), (2, d2[name])):
                arr -= _bias(vg, dt, window, po, nu)
    return Prepared(grid - t0, dt, window, po, value, d1, d2, spikes, s, choice)


JUMP_P = 0.01       # reversal jump test: one-sided level (per signal) of "a discontinuity"
JUMP_POLY = 4       # the local polynomial the jump is measured against
JUMP_MIN_REVERSALS = 3


def reversal_jump_test(v: np.ndarray, dt: float, w: int, nu: int = 2) -> dict:
    """Does the ``nu``-th derivative of ``v`` jump where ``v``'s rate reverses (the signature of a
    friction law discontinuous in the velocity: Coulomb, Stribeck, load-dependent friction)?

    At every reversal of the rate (sign change of a Savitzky–Golay first derivative over 2w+1
    samples; reversals closer than ``w`` samples to the previous one or to an end are skipped), a
    local least-squares fit of ``v`` over the ``2w+2`` samples around the crossing time t_r by a
    polynomial of degree ``JUMP_POLY`` plus a one-sided term ``(t − t_r)₊^nu / nu!``: its
    coefficient is the jump of the ``nu``-th derivative at t_r, signed by the direction of the
    reversal (a friction torque opposing the motion makes the acceleration jump by +2·f/J when the
    velocity goes from + to −). The signed jumps' mean against its empirical standard error
    (Student t, one-sided; the spread of the jumps, not a noise model: local misfit of the
    polynomial widens it). A smooth motion gives t ≈ N(0, 1); returns {n, mean, t, p}."""
    from scipy.stats import t as student_t

    h = int(w)
    if v.size <= 4 * h + 4:
        return {"derivative": int(nu), "n": 0, "half_width": h, "mean": 0.0, "t": 0.0, "p": 1.0, "testable": False}
    d1 = savgol_filter(v, 2 * h + 1, 3, deriv=1, delta=dt, mode="interp")
    sg = np.sign(d1)
    idx = np.nonzero(sg[:-1] * sg[1:] < 0)[0]
    est, last = [], -10 ** 9
    for r in idx:
        near = r - last < h
        last = r
        if near or r - h < 0 or r + 1 + h >= v.size:
            continue
        tr = r + d1[r] / (d1[r] - d1[r + 1])
        k = np.arange(r - h, r + h + 2)
        u = (k - tr) * dt
        B = np.column_stack([u ** i for i in range(JUMP_POLY + 1)]
                            + [np.where(u > 0, u, 0.0) ** nu / math.factorial(nu)])
        c, *_ = np.linalg.lstsq(B, v[k], rcond=None)
        est.append(float(c[-1]) * (1.0 if d1[r] > 0 else -1.0))
    e = np.array(est)
    out = {"derivative": int(nu), "n": int(e.size), "half_width": h}
    if e.size < JUMP_MIN_REVERSALS or float(np.std(e, ddof=1)) <= 0:
        out.update(mean=float(e.mean()) if e.size else 0.0, t=0.0, p=1.0, testable=False)
        return out
    tstat = float(e.mean() / (np.std(e, ddof=1) / math.sqrt(e.size)))
    out.update(mean=float(e.mean()), t=tstat, p=float(student_t.sf(tstat, e.size - 1)), testable=True)
    return out


def _widen_if_smooth(own: dict, dt: float, targets: dict, polyorder: int, w_plain: int, plain: dict
                     ) -> tuple[int, dict]:
    """The window for the estimator actually used (bias-corrected) unless a derivative jumps.

    The plain choice minimises the *uncorrected* estimate's error; with the leading bias
    subtracted the estimate's error keeps falling to wider windows (the corrected estimator's own
    plug-in, ``choose_window(corrected=True)``). That wider window is taken when no target signal
    shows a derivative jump at its rate reversals (:func:`reversal_jump_test`, tested at the plain
    window, one-sided p < ``JUMP_P`` on any signal keeps it, as does a signal with fewer than
    ``JUMP_MIN_REVERSALS`` testable reversals): a discontinuity is what no bias expansion
    describes, and smoothing a friction law's reversal over a wide window lets a wrong friction
    law fit better than the true one (README, window choice)."""
    tests = {name: reversal_jump_test(own[name], dt, w_plain, nu) for name, nu in targets.items()}
    info = dict(plain)
    info["plain_window"], info["plain_window_s"] = w_plain, w_plain * dt
    info["jump_test"] = tests
    jumps = [n for n, t in tests.items() if not t["testable"] or t["p"] < JUMP_P]
    if jumps:
        info["rule"] = (plain["rule"] + "; kept for the plain estimator: "
                        + ", ".join(f"{n} {'jumps at its reversals (p ' + format(tests[n]['p'], '.2g') + ')' if tests[n]['testable'] else 'has too few reversals to test'}"
                                    for n in jumps))
        return w_plain, info
    w_c, corr = choose_window(own, dt, targets, polyorder, corrected=True)
    if not corr["rule"].startswith("plug-in") or w_c <= w_plain:
        info["rule"] = plain["rule"] + "; no derivative jump, the corrected estimator's choice is not wider: kept"
        return w_plain, info
    corr["plain_window"], corr["plain_window_s"] = w_plain, w_plain * dt
    corr["plain_choice"] = {k: plain[k] for k in ("window_s", "signals", "iterations")}
    corr["jump_test"] = tests
    corr["rule"] = ("plug-in for the bias-corrected estimator (preprocess.choose_window(corrected=True)): no "
                    "target's derivative jumps at its rate reversals (preprocess.reversal_jump_test, p >= "
                    f"{JUMP_P}), so the window minimises the error of the estimate actually used")
    return w_c, corr


def _bias(v: np.ndarray, dt: float, w: int, order: int, nu: int) -> np.ndarray:
    j, m = _moment(_coeffs(w, order, nu, dt), dt, order, nu)
    pw = max(2 * w + 1, j + 3) | 1
    if v.size <= pw:
        return np.zeros_like(v)
    return m * savgol_filter(v, pw, j + 1, deriv=j, delta=dt, mode="interp")


def derivative_bias(prep: Prepared, name: str, nu: int) -> np.ndarray:
    """The leading Savitzky–Golay bias ``M_j(w)·x⁽ʲ⁾`` of the ``nu``-th derivative of signal
    ``name`` left after preprocessing (its pilot on the prepared, already corrected signal: the
    next-order remainder when the correction is on, the whole leading bias when it is off)."""
    return _bias(prep.value[name], prep.dt, prep.window, prep.polyorder, nu)
