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
# a residual correlated from one filter window to the next counts as structure from this lag-1
# autocorrelation on (with Ljung-Box p < 0.01): the MSE-optimal window (preprocess) leaves the
# derivative's bias as large as its noise, a smooth error that follows the motion; with its
# leading term fitted out, the truth model's residual keeps lag-1 correlations of 0.2-0.35 on the
# synthetic logs (dynamometer example: 0.33), an effect the model lacks gives 0.5 and more
ACF_STRUCTURED = 0.5
R2_STRUCTURED = 0.25   # adjusted binned r2 from which a residual is structured ...
P_STRUCTURED = 0.01    # ... when its F-test (with the effective sample count) is this significant


def _adjusted(r2: float, n_eff: float, n_bins: int = N_BINS) -> dict:
    """The binned r2 corrected for chance with ``n_eff`` independent samples — adjusted r2
    ``1 - (1 - r2)(n - 1)/(n - B)`` — and the F-test p-value of the B-1 bin means."""
    from scipy.stats import f as f_dist

    k = n_bins - 1
    if n_eff <= n_bins + 1:
        return {"r2_adjusted": 0.0, "p": 1.0}
    adj = 1.0 - (1.0 - r2) * (n_eff - 1.0) / (n_eff - n_bins)
    F = (r2 / k) / max((1.0 - r2) / (n_eff - n_bins), 1e-300)
    return {"r2_adjusted": float(max(adj, 0.0)), "p": float(f_dist.sf(F, k, n_eff - n_bins))}


def binned(r: np.ndarray, s: np.ndarray, n_bins: int = N_BINS) -> dict:
    """Binned means of ``r`` against ``s`` and the variance fraction they explain."""
    ok = np.isfinite(r) & np.isfinite(s)
    r, s = r[ok], s[ok]
    if r.size < 4 * n_bins or np.ptp(s) == 0 or not ok.all():
        return {"centres": [], "means": [], "r2": 0.0, "fitted": np.zeros(ok.size)}
    edges = np.quantile(s, np.linspace(0, 1, n_bins + 1))
    idx = np.clip(np.searchsorted(edges, s, side="right") - 1, 0, n_bins - 1)
    means = np.array([r[idx == b].mean() if np.any(idx == b) else 0.0 for b in range(n_bins)])
    centres = np.array([s[idx == b].mean() if np.any(idx == b) else np.nan for b in range(n_bins)])
    fitted = means[idx]
    var = np.var(r)
    r2 = float(1.0 - np.var(r - fitted) / var) if var > 0 else 0.0
    return {"centres": centres.tolist(), "means": means.tolist(), "r2": max(0.0, r2), "fitted": fitted}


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
            regressors: dict[str, np.ndarray], window_samples: int, dt_eval: float,
            filter_bias: np.ndarray | None = None) -> dict:
    """Structure left in each residual row on the masked (held-out) samples.

    ``regressors``: name -> series on the evaluated samples (states, inputs). Returns per signal
    the binned curves, cross-correlation peaks, Ljung–Box test and a ``structured`` verdict:
    structure explains ≥ 25 % of the variance (binned r2 adjusted for the residual's effective
    sample count, and significant by an F-test at 1 %) or the decimated lag-1 autocorrelation
    (after fitting out the filter's predicted bias) is ≥ ``ACF_STRUCTURED`` with Ljung–Box p < 0.01 (binned r2 alone when the Ljung–Box test could not be run:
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
        # the Savitzky-Golay derivative's own bias (preprocess: M_j(w) x^(j), the price of the
        # window's noise reduction) is smooth and follows the motion: its share is fitted out
        # before the whiteness test, so a residual correlated only by it is not "structured"
        ri = res[i]
        bias_share = 0.0
        if filter_bias is not None and np.any(filter_bias[i]):
            bvec = filter_bias[i]
            den = float(np.dot(bvec[mask], bvec[mask]))
            if den > 0:
                beta = float(np.dot(ri[mask], bvec[mask]) / den)
                var = float(np.var(ri[mask]))
                ri = ri - beta * bvec
                bias_share = max(0.0, 1.0 - float(np.var(ri[mask])) / var) if var > 0 else 0.0
        lb = ljung_box(np.concatenate([ri[a2:b2][::dec] for a2, b2 in runs]) if runs else ri[mask])
        best_r2 = max((d["r2"] for d in vs.values()), default=0.0)
        # the binned curve of a residual with few independent samples explains a share of its
        # variance by chance alone: (bins - 1) / n_eff for a residual without structure, n_eff =
        # held-out samples / its integrated autocorrelation time (at least one filter window)
        # (the correlation time of what the curve leaves: a residual that holds the curve is
        # correlated because of it)
        n_eff = float(mask.sum())
        for k, d in vs.items():
            e = np.zeros_like(res[i])
            e[mask] = r - d.pop("fitted", 0.0)
            tau = max(float(window_samples), _autocorr_time(e, mask))
            d["n_eff"] = max(float(mask.sum()) / tau, 1.0)
            d.update(_adjusted(d["r2"], d["n_eff"]))
            n_eff = min(n_eff, d["n_eff"])
        best = max(vs, key=lambda k: vs[k]["r2_adjusted"]) if vs else ""
        best_adj = vs[best]["r2_adjusted"] if vs else 0.0
        best_p = vs[best]["p"] if vs else 1.0
        acf1 = lb["acf"][0] if lb["acf"] else 0.0
        correlated = bool(lb["tested"] and acf1 >= ACF_STRUCTURED and lb["p"] < 0.01)
        structured = bool((best_adj >= R2_STRUCTURED and best_p < P_STRUCTURED) or correlated)
        out[name] = {"vs": vs, "lag": lag, "whiteness": lb, "best_r2": best_r2,
                     "best_r2_adjusted": best_adj, "best_r2_p": best_p, "n_eff": n_eff,
                     "filter_bias_share": bias_share,
                     "best_regressor": best, "structured": structured}
    return out


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    m = np.concatenate([[False], mask, [False]]).astype(int)
    d = np.diff(m)
    return list(zip(np.flatnonzero(d == 1), np.flatnonzero(d == -1)))


def _holdout_blocks(mask: np.ndarray, sub: int) -> list[np.ndarray]:
    """Indices of the held-out samples, by contiguous held-out block, each cut into ``sub``."""
    idx = np.flatnonzero(mask)
    if idx.size == 0:
        return []
    runs = np.split(idx, np.flatnonzero(np.diff(idx) > 1) + 1)
    return [b for run in runs for b in np.array_split(run, sub) if b.size]


def _autocorr_time(r: np.ndarray, mask: np.ndarray) -> float:
    """Integrated autocorrelation time (in samples) of ``r`` on the held-out blocks:
    1 + 2·Σρ_k, the autocorrelation averaged over the blocks and summed up to its first
    non-positive lag (Geyer's initial positive sequence, simplified). A residual that still
    holds a slow structure (a misfit) has a long correlation time: it carries fewer independent
    observations than samples, and a small relative improvement of a long log counts less."""
    acc, cnt = None, None
    for b in _holdout_blocks(mask, 1):
        x = r[b]
        x = x[np.isfinite(x)]
        if x.size < 8:
            continue
        x = x - x.mean()
        n = x.size
        F = np.fft.rfft(x, 2 * n)
        a = np.fft.irfft(F * np.conj(F))[:n]
        if acc is None or a.size < acc.size:
            acc = a if acc is None else acc[: a.size] + a
            cnt = 1 if cnt is None else cnt + 1
        else:
            acc = acc + a[: acc.size]
            cnt += 1
    if acc is None or acc[0] <= 0:
        return 1.0
    rho = acc / acc[0]
    neg = np.flatnonzero(rho[1:] <= 0)
    k = int(neg[0]) + 1 if neg.size else rho.size
    return float(max(1.0, 1.0 + 2.0 * np.sum(rho[1:k])))
