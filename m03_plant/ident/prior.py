"""Declared knowledge of parameters: a Gaussian prior per parameter (value ± std), from the map's
``[fit.prior]`` table::

    [fit.prior]
    link1_inertia_joint = { value = 0.05347, std = 0.0107, source = "..." }
    link1_com = { rel_std = 0.1 }      # value: the plant's declared value; std = 10 % of it

* ``value`` — the prior mean (default: the parameter's value in the plant / parameter file);
  ``std`` or ``rel_std`` (× |value|), or ``log_std`` (a log-normal prior: ln(θ/value) has that
  std; for a positive scale known to a factor, such as a saturation level), one of them, > 0; ``unit`` (default: the parameter's own unit; one
  of the unit table's, converted through it); ``source`` — where the knowledge comes from (reported).
* **Use (MAP)** — the fit minimises the data's robust cost plus ``κ·Σ((θ−μ)/σ)²`` over the
  free parameters that carry a prior (prior residuals appended to the least-squares problem,
  with a quadratic loss: a Gaussian prior). ``κ`` is the data's redundancy: the scaled residuals
  of neighbouring (smoothed) samples are not independent, so their cost counts each independent
  observation ``κ`` times; ``κ`` = the integrated autocorrelation time of the data-only baseline
  fit's residual in evaluated samples (mean over the signals, at least one filter window: the
  ``n_eff`` of the loop), fixed for every later fit. It is taken from the residual, not from the
  fitted parameters' sandwich, because it must be defined where the data leave a direction free
  (a fit running off along it has no meaningful sandwich). With it the MAP's curvature
  approximates the data's precision plus the prior's, the combination the reported posterior
  covariance uses (there the data's precision is the Newey–West sandwich's). Measured ``κ``: 5.0–5.8 on
  the nine DFKI double-pendulum logs.
* **The held-out metric never contains the prior** (measured-signal units only): a prior cannot
  buy held-out error. It enters only the fits and the reported uncertainty.
* **Reported** per prior parameter: prior value and std, posterior value and std, the data's own
  std (the sandwich without the prior; inf where the data alone leave it free), the prior's
  *share* ``1 − var_post/var_data`` (0: the data alone fix it, 1: the prior alone does), and
  ``z = (posterior − prior)/prior std`` (``ln(posterior/prior)/log_std`` for a log prior). ``|z| > CONFLICT_Z`` flags ``prior_conflict``: the data
  pull the parameter hard against what was declared — a wrong declared value is shown, not
  hidden; a flagged fit is never called explained.
* **Conflict: prior against data, not prior against posterior.** A prior tight enough to
  outweigh the data holds the posterior at the declaration, so ``z`` alone cannot see a conflict
  there (in a linear-Gaussian model ``z = z_data·σ/√(σ² + σ_d²)`` ≤ ``z_data``). The check is the
  standard prior-data conflict test for a Gaussian model (the prior predictive of the data-only
  estimate, Box 1980; Evans & Moshonov 2006): the parameter is refitted with **its own prior
  dropped and every other declaration kept**, and ``z_data = (θ_data − μ)/√(σ_data² + σ²)``
  (``ln(θ_data/μ)/√((σ_data/θ_data)² + σ²)`` for a log prior) — N(0, 1) when prior and data
  agree; 0 where the data leave the parameter free (σ_data inf). Leave-one-out rather than all
  priors dropped at once: a log that fixes only a ratio (a pendulum swinging freely fixes
  m·g·c/J) leaves every parameter free when all are dropped, so no declaration could ever
  conflict, while the mass declared makes the inertia's declaration testable. ``|z_data| >
  CONFLICT_Z`` flags ``prior_conflict``. Where: each parameter with a prior of the **final fit**
  (one refit per parameter, from the final fit and from the start values), and each **candidate**
  carrying a prior — screened a second time with the data alone for its own parameters, and
  refined so when it would be added or its data-only screening ranks among the round's refined
  candidates; when that fit pays on held-out data (the loop's test) and ``|z_data| > CONFLICT_Z``
  it is refused (``refused_prior_conflict``, a note) and the fit is not called explained. Not on
  every fit of the search: the loop's time stays that of the MAP search plus these few fits.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from . import units
from .errors import MapError

CONFLICT_Z = 3.0


@dataclass
class Prior:
    """Gaussian priors by parameter name: ``mean``, ``std`` (model units), ``source`` texts."""
    mean: dict[str, float] = field(default_factory=dict)
    std: dict[str, float] = field(default_factory=dict)
    source: dict[str, str] = field(default_factory=dict)
    log: set = field(default_factory=set)   # names whose prior is on ln(value) (log_std)
    weight: float = 1.0     # κ (module docstring), set by the loop from the data-only baseline

    def __bool__(self) -> bool:
        return bool(self.mean)

    def arrays(self, names: list[str], free: list[int]) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(positions k in ``free`` whose parameter has a prior, their means, their stds, whether
        the prior is on the logarithm)."""
        ks = [k for k, i in enumerate(free) if names[i] in self.mean]
        mu = np.array([self.mean[names[free[k]]] for k in ks], float)
        sd = np.array([self.std[names[free[k]]] for k in ks], float)
        lg = np.array([names[free[k]] in self.log for k in ks], bool)
        return np.array(ks, int), mu, sd, lg

    def z(self, name: str, v: float) -> float:
        """(value − prior)/std, or ln(value/prior)/log_std for a log prior."""
        if name in self.log:
            return math.log(max(v, 1e-300) / self.mean[name]) / self.std[name]
        return (v - self.mean[name]) / self.std[name]

    def without(self, names) -> "Prior":
        """The same declarations less ``names`` (same κ): the fit that lets the data alone speak
        for those parameters (the prior-data conflict check, module docstring)."""
        drop = set(names)
        keep = [n for n in self.mean if n not in drop]
        return Prior({n: self.mean[n] for n in keep}, {n: self.std[n] for n in keep},
                     {n: self.source[n] for n in keep if n in self.source}, {n for n in self.log if n not in drop},
                     self.weight)

    def data_z(self, name: str, v: float, std: float) -> float:
        """The prior-data conflict statistic of ``name``: the data-only estimate ``v`` (std
        ``std``, inf where the data leave it free) against the prior, in units of the difference's
        std: ``(v − μ)/√(std² + σ²)``; for a log prior ``ln(v/μ)/√((std/v)² + σ²)`` (the data's std
        carried to the logarithm by the delta method). 0 where the data leave it free."""
        if not (math.isfinite(v) and math.isfinite(std)):
            return 0.0
        if name in self.log:
            if v <= 0:
                return -math.inf
            return math.log(v / self.mean[name]) / math.hypot(std / v, self.std[name])
        return (v - self.mean[name]) / math.hypot(std, self.std[name])

    def table(self) -> dict:
        return {n: {"value": self.mean[n], ("log_std" if n in self.log else "std"): self.std[n],
                    "source": self.source.get(n, "")} for n in self.mean}


def prior_rows(th: np.ndarray, mu: np.ndarray, sd: np.ndarray, lg: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The prior's standardised residuals and their derivatives d/dθ (diagonal) at ``th``."""
    th = np.asarray(th, float)
    pos = np.maximum(th, 1e-300)
    r = np.where(lg, np.log(pos / np.where(lg, mu, 1.0)) / sd, (th - mu) / sd)
    d = np.where(lg, 1.0 / (sd * pos), 1.0 / sd)
    return r, d


def parse_prior(raw, params: dict[str, tuple[float, str]], path: str,
                effect_prefixes: tuple[str, ...] = ()) -> Prior:
    """The map's ``[fit.prior]`` table. ``params``: {name: (declared value, unit)} of the declared
    model; ``effect_prefixes``: ``"where.effect."`` of the candidate effects (a prior may name a
    candidate's parameter; it applies when that effect is in the model). MapError for bad input."""
    out = Prior()
    if raw is None:
        return out
    if not isinstance(raw, dict):
        raise MapError(f"column map {path}: [fit] prior must be a table of parameter = {{ value, std }}")
    for name, entry in raw.items():
        where = f"column map {path}: [fit.prior] {name!r}"
        if not isinstance(entry, dict):
            raise MapError(f"{where}: expected {{ value = ..., std = ... }} (or rel_std), got {entry!r}")
        bad = set(entry) - {"value", "std", "rel_std", "log_std", "unit", "source"}
        if bad:
            raise MapError(f"{where}: unknown key(s) {sorted(bad)}; known: value, std, rel_std, log_std, "
                           f"unit, source")
        if name in params:
            declared, unit = params[name]
        elif any(name.startswith(p) for p in effect_prefixes):
            declared, unit = None, entry.get("unit", "")
        else:
            raise MapError(f"{where}: not a parameter of the declared model nor of a candidate effect; "
                           f"parameters: {', '.join(sorted(params))}")
        f = 1.0
        if "unit" in entry:
            if not isinstance(entry["unit"], str):
                raise MapError(f"{where}: unit must be a text")
            f = float(units.to_model(entry["unit"], unit, what=f"prior {name!r}"))
        if "value" in entry:
            v = entry["value"]
            if not isinstance(v, (int, float)) or isinstance(v, bool) or not math.isfinite(v):
                raise MapError(f"{where}: value must be a finite number, got {v!r}")
            mean = f * float(v)
        elif declared is not None:
            mean = float(declared)
        else:
            raise MapError(f"{where}: a candidate effect's parameter needs an explicit value")
        kinds = [k for k in ("std", "rel_std", "log_std") if k in entry]
        if len(kinds) != 1:
            raise MapError(f"{where}: give exactly one of std, rel_std, log_std")
        s = entry[kinds[0]]
        if not isinstance(s, (int, float)) or isinstance(s, bool) or not math.isfinite(s) or s <= 0:
            raise MapError(f"{where}: {kinds[0]} must be a positive finite number, got {s!r}")
        if kinds[0] == "log_std":
            if mean <= 0:
                raise MapError(f"{where}: a log_std prior needs a positive value, got {mean!r}")
            sd = float(s)
            out.log.add(name)
        elif "std" in entry:
            sd = f * float(s)
        else:
            sd = float(s) * abs(mean)
            if sd <= 0:
                raise MapError(f"{where}: rel_std of a zero value gives no std; give std")
        out.mean[name], out.std[name] = mean, sd
        src = entry.get("source", "")
        if not isinstance(src, str):
            raise MapError(f"{where}: source must be a text")
        out.source[name] = src
    return out
