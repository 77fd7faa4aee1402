"""Diagnostics of the structure left in residuals: what a missing effect would look like.

- **vs a signal** (velocity, position, input): the residual's mean in 12 equal-count bins of that
  signal; ``r2`` = the fraction of the residual's variance the binned-mean curve explains
  (friction shows against velocity, ripple/offset/gravity errors against position).
- **time lag**: normalised cross-correlation of the residual with each input's derivative and
  value over lags ±``max_lag_s``; the peak lag (a delay shows as a peak away from zero).
- **autocorrelation** on the residual decimated to one sample per Savitzky–Golay window (the
  filter itself correlates neighbours within a window), with the Ljung–Box statistic over 10 lags
  and its p-value (chi² with 10 degrees of freedom): white residual → p large. With fewer than
  ``3·LB_LAGS`` = 30 decimated samples (a short held-out set: e.g. 10 s of log with a 0.15 s
  window leaves ~20) the test has no power: it gives **no verdict** (``p`` = None, ``tested`` =
  False, a ``note`` saying why) instead of a "white" answer, and the ``structured`` verdict then
  rests on the binned curves alone (the report says so).
"""
from __future__ import annotations

import numpy as np
from scipy.stats import chi2

N_BINS = 12
LB_LAGS = 10


def binned(r: np.ndarray, s: np.ndarray, n_bins: int = N_BINS) -> dict:
    """Binned means of ``r`` against ``s`` and the variance fraction they explain."""
    ok = np.isfinite(r) & np.isfinite(s)
    r, s = r[ok], s[ok]
    if r.size < 4 * n_bins or np.ptp(s) == 0:
        return {"centres": [], "means": [], "r2": 0.0}
    edges = np.quantile(s, np.linspace(0, 1, n_bins + 1))
    idx = np.clip(np.searchsorted(edges, s, side="right") - 1, 0, n_bins - 1)
    means = np.array([r[idx == b].mean() if np.any(idx == b) else 0.0 for b in range(n_bins)])
    centres = np.array([s[idx == b].mean() if np.any(idx == b) else np.nan for b in range(n_bins)])
    fitted = means[idx]
    var = np.var(r)
    r2 = float(1.0 - np.var(r - fitted) / var) if var > 0 else 0.0
    return {"centres": centres.tolist(), "means": means.tolist(), "r2": max(0.0, r2)}


def xcorr_peak(r: np.ndarray, s: np.ndarray, dt: float, max_lag_s: float = 0.2) -> dict:
    """Lag (s) at which ``s`` shifted best correlates with ``r`` (positive: r lags s)."""
    r = r - r.mean()
    s = s - s.mean()
    n = r.size
    L = min(int(max_lag_s / dt), n // 4)
    if L < 1 or np.std(r) == 0 or np.std(s) == 0:
        return {"lag_s": 0.0, "corr": 0.0, "lags_s": [], "corrs": []}
    lags = np.arange(-L, L + 1)
    c = np.array([np.dot(r[max(0, k):n + min(0, k)], s[max(0, -k):n - max(0, k)]) for k in lags])
    c = c / (np.std(r) * np.std(s) * n)
    i = int(np.argmax(np.abs(c)))
    return {"lag_s": float(lags[i] * dt), "corr": float(c[i]), "lags_s": (lags * dt).tolist(),
            "corrs": c.tolist()}


def ljung_box(r: np.ndarray, lags: int = LB_LAGS) -> dict:
    """Ljung–Box whiteness test of ``r`` (already decimated to ~independent samples):
    {"acf", "q", "p", "n", "tested", "note"}. Fewer than ``3·lags`` samples (or a constant
    residual): ``tested`` False, ``acf`` [], ``q`` and ``p`` None and a ``note`` — no verdict."""
    r = r[np.isfinite(r)]
    n = int(r.size)
    if n < 3 * lags:
        return {"acf": [], "q": None, "p": None, "n": n, "tested": False,
                "note": f"whiteness not tested: {n} decimated held-out samples (one per filter window), "
                        f"the Ljung-Box test over {lags} lags needs at least {3 * lags}"}
    r = r - r.mean()
    v = np.dot(r, r)
    if v <= 0:
        return {"acf": [], "q": None, "p": None, "n": n, "tested": False,
                "note": "whiteness not tested: the residual is constant"}
    acf = np.array([np.dot(r[k:], r[:-k]) / v for k in range(1, lags + 1)])
    q = float(n * (n + 2) * np.sum(acf ** 2 / (n - np.arange(1, lags + 1))))
    return {"acf": acf.tolist(), "q": q, "p": float(chi2.sf(q, lags)), "n": n, "tested": True, "note": ""}


def analyse(res: np.ndarray, mask: np.ndarray, t_eval: np.ndarray, signals: list[str],
            regressors: dict[str, np.ndarray], window_samples: int, dt_eval: float) -> dict:
    """Structure left in each residual row on the masked (held-out) samples.

    ``regressors``: name -> series on the evaluated samples (states, inputs). Returns per signal
    the binned curves, cross-correlation peaks, Ljung–Box test and a ``structured`` verdict:
    structure explains ≥ 25 % of the variance (binned r2) or the decimated lag-1 autocorrelation
    is ≥ 0.3 with Ljung–Box p < 0.01 (binned r2 alone when the Ljung–Box test could not be run:
    ``whiteness["tested"]`` False)."""
    out = {}
    dec = max(1, int(round(window_samples)))
    for i, name in enumerate(signals):
        r = res[i, mask]
        vs = {k: binned(r, v[mask]) for k, v in regressors.items()}
        # lags need contiguous samples: use the longest contiguous held-out run
        runs = _runs(mask)
        a, b = max(runs, key=lambda ab: ab[1] - ab[0]) if runs else (0, 0)
        rr = res[i, a:b]
        lag = {k: xcorr_peak(rr, v[a:b], dt_eval) for k, v in regressors.items()}
        lb = ljung_box(np.concatenate([res[i, a2:b2][::dec] for a2, b2 in runs]) if runs else r)
        best_r2 = max((d["r2"] for d in vs.values()), default=0.0)
        acf1 = lb["acf"][0] if lb["acf"] else 0.0
        correlated = bool(lb["tested"] and acf1 >= 0.3 and lb["p"] < 0.01)
        structured = bool(best_r2 >= 0.25 or correlated)
        out[name] = {"vs": vs, "lag": lag, "whiteness": lb, "best_r2": best_r2,
                     "best_regressor": max(vs, key=lambda k: vs[k]["r2"]) if vs else "",
                     "structured": structured}
    return out


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    m = np.concatenate([[False], mask, [False]]).astype(int)
    d = np.diff(m)
    return list(zip(np.flatnonzero(d == 1), np.flatnonzero(d == -1)))
