"""Preprocessing of logged signals, every choice stated (the report repeats them):

1. **Despiking** (Hampel filter) on each signal's own samples: a sample is a spike when it is more
   than ``spike_sigma`` (default 4) robust standard deviations (1.4826·MAD over a centred window of
   ``spike_halfwidth`` = 3 samples each side) away from the window median *and* more than 3 of the
   signal's quantisation steps away (so quantised flat stretches, where MAD = 0, are not flagged);
   a spike is replaced by the window median. Counts go to the report.
2. **Resampling** to a uniform grid at the median sampling interval of the time base, over the span
   every signal covers, by linear interpolation (non-uniform and multi-rate logs allowed).
3. **Smoothing and derivatives** by Savitzky–Golay filtering (``scipy.signal.savgol_filter``,
   polynomial order ``polyorder`` = 3, window ``window_s`` = 0.05 s, ``mode='interp'``): zero
   phase, and the *same* filter on every signal, so states, inputs and estimated derivatives carry
   the same (small) filter distortion and no relative delay. First and second derivatives come from
   the same fit. Quantisation (e.g. the MIT protocol's 3.8e-4 rad) is noise this filter averages out.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.ndimage import median_filter
from scipy.signal import savgol_filter

from .errors import DataError

DEFAULTS = {"window_s": 0.05, "polyorder": 3, "spike_sigma": 4.0, "spike_halfwidth": 3,
            "despike": True, "min_samples": 200, "min_windows": 20}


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


def hampel(v: np.ndarray, halfwidth: int, n_sigma: float) -> tuple[np.ndarray, int]:
    """Despiked copy of ``v`` and the number of replaced samples (rule in the module docstring)."""
    w = 2 * halfwidth + 1
    if v.size < w:
        return v.copy(), 0
    med = median_filter(v, size=w, mode="nearest")
    mad = median_filter(np.abs(v - med), size=w, mode="nearest")
    thr = np.maximum(n_sigma * 1.4826 * mad, 3.0 * quantum(v))
    spikes = np.abs(v - med) > np.maximum(thr, 1e-12)
    out = v.copy()
    out[spikes] = med[spikes]
    return out, int(spikes.sum())


def prepare(series: dict[str, tuple[np.ndarray, np.ndarray]], settings: dict | None = None) -> Prepared:
    """Despike, resample and smooth; DataError if the common span is too short for the filter."""
    s = dict(DEFAULTS)
    s.update(settings or {})
    unknown = set(s) - set(DEFAULTS)
    if unknown:
        raise DataError(f"unknown [filter] setting(s) {sorted(unknown)}; known: {sorted(DEFAULTS)}")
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
    window = int(round(s["window_s"] / dt)) | 1
    window = max(window, int(s["polyorder"]) + 2 | 1)
    need = max(int(s["min_samples"]), int(s["min_windows"]) * window)
    if n < need:
        raise DataError(f"log too short: {n} samples at dt = {dt:.4g} s ({(n - 1) * dt:.3g} s) on the "
                        f"common time base; need at least {need} (= max(min_samples, min_windows x "
                        f"Savitzky-Golay window of {window} samples))")
    grid = t0 + dt * np.arange(n)
    value, d1, d2 = {}, {}, {}
    for name, (t, v) in clean.items():
        vg = np.interp(grid, t, v)
        value[name] = savgol_filter(vg, window, int(s["polyorder"]), deriv=0, mode="interp")
        d1[name] = savgol_filter(vg, window, int(s["polyorder"]), deriv=1, delta=dt, mode="interp")
        d2[name] = savgol_filter(vg, window, int(s["polyorder"]), deriv=2, delta=dt, mode="interp")
    return Prepared(grid - t0, dt, window, int(s["polyorder"]), value, d1, d2, spikes, s)
