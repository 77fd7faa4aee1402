"""Parameter uncertainty, correlation and flags of a fitted stage, and the held-out comparison with
the parameter-free null model — what decides whether a fit may be called *explained*.

* **Covariance** — the sandwich (heteroscedasticity- and autocorrelation-consistent, Newey &
  West 1987) at the fitted parameters on the training samples: ``cov = (JᵀJ)⁻¹·S·(JᵀJ)⁻¹`` with
  ``J`` the Jacobian of the residuals divided by their robust scale and ``S`` the long-run
  covariance of the per-sample scores ``g_t = J_tᵀ r_t`` (Bartlett weights up to lag 3τ, τ the
  residual's integrated autocorrelation time in evaluated samples, at least one filter window:
  neighbouring samples are not independent). Standard deviations and the correlation matrix of
  the free parameters are reported; checked against the spread of the estimates over noise seeds
  (``test_parameter_std_matches_the_spread_over_seeds``).
* **Flags** (per free parameter): ``at_bound`` — within ``BOUND_TOL`` of the span (relative) of a
  bound of the model, where the covariance above means nothing; ``unidentifiable`` — a standard
  deviation larger than ``REL_STD_MAX`` × |value| (the data do not fix even its order of
  magnitude) or a singular direction of JᵀJ (a singular value below ``RANK_TOL`` of the largest);
  ``correlated`` — |correlation| above ``CORR_MAX`` with another free parameter (then only a
  combination of the two is determined: reported, not an error).
* **Null model** — the held-out RMS a model that predicts nothing leaves: for an acceleration row,
  the measured acceleration itself (through the same fixed acceleration-to-torque map), for an
  output row the measured output. Neither depends on any fitted parameter, so the ratio
  ``holdout_rms / null_rms`` cannot be lowered by a fit that makes the model's response vanish
  (an inertia growing without bound, a torque constant falling to zero); a residual that is not
  clearly below the null's (``NULL_RATIO_MAX``) is not explained.
"""
from __future__ import annotations

import numpy as np

BOUND_TOL = 1e-6
REL_STD_MAX = 1.0
RANK_TOL = 1e-8
CORR_MAX = 0.99
NULL_RATIO_MAX = 0.9


def parameter_uncertainty(st, scale: np.ndarray, train: np.ndarray, tau: float, prior=None) -> dict:
    """{"std": {name: σ}, "correlation": {"names": [...], "matrix": [[...]]}, "flags": {name: [...]},
    "tau_samples": τ} of the free parameters of stage ``st``. With ``prior`` (a
    :class:`m03_plant.ident.prior.Prior`): the posterior's std and correlation (precision = the
    sandwich's data precision + the prior's) and per prior parameter ``prior`` = {value, std,
    posterior, posterior_std, data_std (the data's own), share, z}; ``|z|`` >
    ``prior.CONFLICT_Z`` flags ``prior_conflict``."""
    from .prior import CONFLICT_Z

    eq, p = st.eq, st.p
    free = list(st.free)
    names = [st.model.parameters[i].name for i in free]
    out = {"names": names, "std": {}, "rel_std": {}, "flags": {n: [] for n in names},
           "correlation": {"names": names, "matrix": []}, "tau_samples": float(tau)}
    for i, n in zip(free, names):
        pp = st.model.parameters[i]
        lo = -np.inf if pp.min is None else pp.min
        hi = np.inf if pp.max is None else pp.max
        span = (hi - lo) if np.isfinite(hi - lo) else max(abs(p[i]), 1.0)
        tol = BOUND_TOL * span + 1e-300
        if (np.isfinite(lo) and p[i] - lo <= tol) or (np.isfinite(hi) and hi - p[i] <= tol):
            out["flags"][n].append("at_bound")
    if not free:
        return out
    r, J = eq.residuals_and_jacobian(p, free)
    n_eval = eq.t_eval.size
    J3 = np.nan_to_num(J.reshape(n_eval, eq.nr, -1)[train] / scale[None, :, None])   # (n, nr, k)
    R = np.nan_to_num((r[:, train] / scale[:, None]).T)                              # (n, nr)
    # column scaling so that the singular values compare parameters of any unit
    mag = np.array([max(abs(p[i]), 1e-12) for i in free])
    Js = J3.reshape(-1, len(free)) * mag[None, :]
    U, sv, Vt = np.linalg.svd(Js, full_matrices=False)
    sing = sv < RANK_TOL * max(sv.max(), 1e-300) if sv.size else np.zeros(0, bool)
    svi = np.where(sing, 0.0, 1.0 / np.where(sv > 0, sv, 1.0) ** 2)
    H_inv = (Vt.T * svi) @ Vt                          # (J^T J)^-1 in the scaled parameters
    # Newey-West sandwich: the scores g_t = J_t^T r_t per evaluated sample, their long-run
    # covariance with Bartlett weights up to lag L = 3 tau (the residual's correlation time)
    G = np.einsum("tsk,ts->tk", J3 * mag[None, None, :], R)
    L = int(min(max(1, round(3 * max(tau, 1.0))), G.shape[0] // 4))
    S = G.T @ G
    for k in range(1, L + 1):
        Gk = G[k:].T @ G[:-k]
        S += (1.0 - k / (L + 1.0)) * (Gk + Gk.T)
    cov_s = H_inv @ S @ H_inv
    cov = cov_s * mag[:, None] * mag[None, :]
    std = np.sqrt(np.maximum(np.diag(cov), 0.0))
    ks, mu, sd, lg = (prior.arrays([pp.name for pp in st.model.parameters], free) if prior
                      else ([], [], [], []))
    if len(ks):
        # a log prior's local std in the parameter itself (delta method at the fitted value)
        sd_lin = np.where(lg, sd * np.abs(p[np.array(free)[ks]]), sd)
        # the posterior: data precision (the sandwich's, nothing on its singular directions) plus
        # the prior's, in the scaled parameters
        std_data = std.copy()     # (infinite along the data's singular directions)
        for k in np.flatnonzero(sing):
            std_data[np.abs(Vt[k]) > 0.3] = np.inf
        lam = np.linalg.pinv(cov_s, rcond=1e-12, hermitian=True)
        lam[ks, ks] += (mag[ks] / sd_lin) ** 2
        w, V = np.linalg.eigh(0.5 * (lam + lam.T))
        sing_post = w <= 1e-12 * max(w.max(), 1e-300)
        wi = np.where(sing_post, 0.0, 1.0 / np.where(w > 0, w, 1.0))
        cov_s = (V * wi) @ V.T
        cov = cov_s * mag[:, None] * mag[None, :]
        std = np.sqrt(np.maximum(np.diag(cov), 0.0))
        sing_dirs = [V[:, k] for k in np.flatnonzero(sing_post)]
        out["prior"] = {}
        for k, m_, s_, l_ in zip(ks, mu, sd, lg):
            n = names[k]
            v = float(p[free[k]])
            share = 1.0 - (std[k] ** 2 / std_data[k] ** 2) if np.isfinite(std_data[k]) and std_data[k] > 0 else 1.0
            z = prior.z(n, v)
            out["prior"][n] = {"value": float(m_), ("log_std" if l_ else "std"): float(s_), "posterior": v,
                               "posterior_std": float(std[k]), "data_std": float(std_data[k]),
                               "share": float(min(max(share, 0.0), 1.0)), "z": float(z),
                               "source": prior.source.get(n, "")}
            if abs(z) > CONFLICT_Z:
                out["flags"][n].append("prior_conflict")
    else:
        sing_dirs = [Vt[k] for k in np.flatnonzero(sing)]
    for vec in sing_dirs:
        # parameters carrying the singular direction
        for j in np.flatnonzero(np.abs(vec) > 0.3):
            if "unidentifiable" not in out["flags"][names[j]]:
                out["flags"][names[j]].append("unidentifiable")
            std[j] = np.inf
    with np.errstate(invalid="ignore", divide="ignore"):
        corr = cov / np.outer(std, std)
    corr = np.where(np.isfinite(corr), corr, np.nan)
    for j, n in enumerate(names):
        v = float(p[free[j]])
        out["std"][n] = float(std[j])
        out["rel_std"][n] = float(std[j] / abs(v)) if v != 0 else float("inf")
        if "unidentifiable" not in out["flags"][n] and std[j] > REL_STD_MAX * abs(v):
            out["flags"][n].append("unidentifiable")
        others = [names[k] for k in range(len(names)) if k != j and abs(corr[j, k]) > CORR_MAX]
        if others:
            out["flags"][n].append("correlated with " + ", ".join(others))
    out["correlation"]["matrix"] = [[None if not np.isfinite(x) else float(x) for x in row] for row in corr]
    return out


def null_holdout_rms(eq, mask: np.ndarray) -> dict[str, float]:
    """Held-out RMS per signal of the model that predicts nothing (module docstring): no fitted
    parameter enters it."""
    R = np.asarray(eq.null_residuals())
    return {s: float(np.sqrt(np.mean(R[i, mask] ** 2))) for i, s in enumerate(eq.signals)}
