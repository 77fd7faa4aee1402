"""The residual loop: fit the declared model, score every candidate effect on held-out data, add
the ones that pay, refit, repeat.

Choices (all repeated in the report):

* **Held-out split** — time blocks: the grid is cut into ``n_blocks`` = 10 contiguous blocks and
  every third one (blocks 2, 5, 8 counting from 1) is held out (30 %); the others fit. Interleaved
  blocks see the same kind of excitation as the fitting blocks, unlike a single tail block.
  Internal (effect) states are integrated along the whole log: they depend only on measured signals.
* **Score** — a Bayesian information criterion on the held-out residuals:
  ``score = n_eff·ln(C_new / C_cur) + Δk·ln(n_eff)`` with ``C`` the held-out robust cost (sum of the
  soft-L1 loss of the scaled residuals), ``Δk`` the number of added free parameters, and
  ``n_eff`` = held-out samples × signals / Savitzky–Golay window (the filter makes the samples
  within a window dependent; one window is one independent observation).
* **Screening** — every candidate is fitted with a few iterations (``SCREEN_NFEV``); the best
  ``N_REFINE`` = 3 by score are fitted to convergence and only those can be added (every score
  is in the report, marked ``screen`` when it comes from the short fit).
* **Pays** — ``score ≤ −6`` (Kass & Raftery's "strong" evidence, ΔBIC > 6) *and* the
  held-out RMS of at least one signal falls by ≥ ``min_gain`` (2 %). The best paying candidate is
  added, everything refitted, and the round repeats until nothing pays (or ``max_steps``).
* **Nesting** — an effect that generalises one already added at the same place (Stribeck over
  Coulomb friction) is tried as a replacement of it, not on top.
* **Starts** — each candidate is fitted from the current parameters with the effect's parameters
  at their defaults and at each of the effect's listed starting values (``EffectDef.starts``;
  without any: ten times the defaults, clipped to bounds); the start with the lowest training
  cost is kept. Numerical settings of an effect (``EffectParam.identify = False``) stay fixed.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable, Sequence

import numpy as np

from ..framework import PlantModel
from .diagnostics import analyse
from .fit import EquationError
from .preprocess import Prepared

BIC_PAYS = -6.0
MIN_GAIN = 0.02
SCREEN_NFEV = 6   # least-squares evaluations per candidate in the screening pass
N_REFINE = 3      # candidates of a round fitted to convergence (the best of the screening)


@dataclass(frozen=True)
class Candidate:
    effect: str
    where: str
    replaces: tuple[tuple[str, str], ...] = ()


@dataclass
class Stage:
    """One fitted model of the loop."""
    effects: list            # list of (effect, where)
    model: PlantModel
    eq: EquationError
    p: np.ndarray
    free: list[int]
    train_cost: float
    hold_cost: float
    holdout_rms: dict
    rms: dict
    info: dict = field(default_factory=dict)

    def params(self) -> dict[str, float]:
        return {pp.name: float(v) for pp, v in zip(self.model.parameters, self.p)}

    def free_params(self) -> dict[str, float]:
        return {self.model.parameters[i].name: float(self.p[i]) for i in self.free}


def holdout_mask(n: int, n_blocks: int = 10) -> np.ndarray:
    """True on held-out samples: blocks 2, 5, 8 (1-based) of ``n_blocks`` contiguous blocks."""
    b = np.minimum((np.arange(n) * n_blocks) // max(n, 1), n_blocks - 1)
    return (b % 3) == 1


def rms_by_signal(res: np.ndarray, mask: np.ndarray, signals: Sequence[str]) -> dict[str, float]:
    return {s: float(np.sqrt(np.mean(res[i, mask] ** 2))) for i, s in enumerate(signals)}


class Loop:
    """Runs the loop for one plant on one prepared log.

    ``build(effects) -> PlantModel`` builds the plant with a list of ``(effect, where)``;
    ``candidates`` lists every ``Candidate`` to score; ``start_values`` are known/starting
    parameter values by name; ``free_names`` the declared model's parameters to fit (None: the
    identifiable ones); ``effect_defaults(effect, where) -> {param: value}`` typical values.
    """

    def __init__(self, build: Callable[[list], PlantModel], prep: Prepared, candidates: list[Candidate],
                 constants: dict, derive: tuple = (), start_values: dict | None = None,
                 free_names: list[str] | None = None, declared: list | None = None,
                 max_steps: int = 4, log: Callable[[str], None] = lambda s: None,
                 effect_info: Callable[[str, str], tuple[set, list]] = lambda e, w: (set(), [])):
        self.build = build
        self.prep = prep
        self.candidates = candidates
        self.constants = constants
        self.derive = tuple(derive)
        self.start_values = dict(start_values or {})
        self.free_names = free_names
        self.declared = list(declared or [])
        self.max_steps = max_steps
        self.log = log
        self.effect_info = effect_info
        self.notes: list[str] = []
        self.steps: list[dict] = []
        self.tested: list[dict] = []

    # ------------------------------------------------------------------ helpers
    def _eq(self, model: PlantModel) -> EquationError:
        eq = EquationError(model, self.prep, self.constants, self.derive,
                           exclude_outputs=self.exclude_outputs, z_cache=self.z_cache)
        if self.W is not None:
            eq.set_weights(self.W)
        return eq

    def _p_from(self, model: PlantModel, values: dict[str, float]) -> np.ndarray:
        return np.array([values.get(pp.name, pp.value) for pp in model.parameters], float)

    def _fit_stage(self, effects: list, values: dict, free_names: list[str], new_names: list[str],
                   extra_starts: Sequence[dict] = (), max_nfev: int = 60) -> Stage:
        model = self.build(effects)
        eq = self._eq(model)
        names = [pp.name for pp in model.parameters]
        free = [names.index(n) for n in free_names if n in names]
        starts = [self._p_from(model, values)]
        for extra in extra_starts:
            starts.append(self._p_from(model, {**values, **extra}))
        if new_names and not extra_starts:
            alt = starts[0].copy()
            for n in new_names:
                i = names.index(n)
                pp = model.parameters[i]
                v = alt[i] * 10.0 if alt[i] != 0 else 1.0
                lo = pp.min if pp.min is not None else -np.inf
                hi = pp.max if pp.max is not None else np.inf
                alt[i] = float(np.clip(v, lo, hi))
            starts.append(alt)
        best = None
        # several starts: a few iterations each, then the best one to convergence
        for p0 in starts:
            p, info = eq.fit(p0, free, self.scale, ~self.mask,
                             max_nfev=min(4, max_nfev) if len(starts) > 1 else max_nfev)
            if best is None or info["cost"] < best[1]["cost"]:
                best = (p, info)
        p, info = best
        if len(starts) > 1:
            p, info = eq.fit(p, free, self.scale, ~self.mask, max_nfev=max_nfev)
        res = eq.residuals(p)
        return Stage(list(effects), model, eq, p, free, info["cost"], eq.cost(p, self.scale, self.mask),
                     rms_by_signal(res, self.mask, eq.signals), rms_by_signal(res, ~self.mask, eq.signals),
                     info)

    def _n_eff(self, eq: EquationError) -> float:
        per_window = self.prep.window / eq.stride
        return max(1.0, self.mask.sum() * len(eq.signals) / per_window)

    def _score(self, new: Stage, cur: Stage, dk: int | None = None) -> float:
        n = self._n_eff(cur.eq)
        dk = len(new.free) - len(cur.free) if dk is None else dk
        if new.hold_cost <= 0 or cur.hold_cost <= 0:
            return 0.0
        return float(n * math.log(new.hold_cost / cur.hold_cost) + dk * math.log(n))

    # ------------------------------------------------------------------ the loop
    def run(self) -> dict:
        self.W = None
        self.exclude_outputs = ()
        self.z_cache: dict = {}   # internal-state trajectories shared between candidate models
        base_model = self.build(self.declared)
        eq0 = EquationError(base_model, self.prep, self.constants, self.derive)
        if eq0.parameter_free_outputs:
            self.exclude_outputs = tuple(eq0.parameter_free_outputs)
            self.notes.append("measured outputs left out of the residual because no parameter of the "
                              f"declared model changes them: {', '.join(self.exclude_outputs)}")
            eq0 = self._eq(base_model)
        self.mask = holdout_mask(eq0.t_eval.size)
        p0 = self._p_from(base_model, self.start_values)
        # the acceleration-to-torque weighting and the residual scale, fixed from here on
        self.W = eq0.torque_weights(p0) if eq0.W is not None else None
        eq0.set_weights(self.W)
        r0 = eq0.residuals(p0)
        self.scale = _robust_scale(r0[:, ~self.mask])
        if self.free_names is None:
            free_names, dropped = identifiable(eq0, p0, self.scale, ~self.mask)
            self.notes.append("free parameters chosen by rank-revealing QR of the scaled residual "
                              f"Jacobian (identifiable from this log): {', '.join(free_names) or 'none'}"
                              + (f"; kept at their start values (not identifiable or constants): "
                                 f"{', '.join(dropped)}" if dropped else ""))
        else:
            names = [pp.name for pp in base_model.parameters]
            unknown = [n for n in self.free_names if n not in names]
            if unknown:
                from .errors import MapError
                raise MapError(f"[fit] free names unknown parameter(s) {unknown} of {base_model.name}; "
                               f"parameters: {', '.join(names)}")
            free_names = list(self.free_names)
        self.log(f"baseline fit of {base_model.name}: free {free_names}")
        self.start = Stage(list(self.declared), base_model, eq0, p0, [], eq0.cost(p0, self.scale, ~self.mask),
                           eq0.cost(p0, self.scale, self.mask), rms_by_signal(r0, self.mask, eq0.signals),
                           rms_by_signal(r0, ~self.mask, eq0.signals))
        base = self._fit_stage(self.declared, self.start_values, free_names, [])
        # rescale on the fitted baseline's training residuals and refit once, so that the scale is
        # the model's, not the start values'
        self.scale = _robust_scale(base.eq.residuals(base.p)[:, ~self.mask])
        base = self._fit_stage(self.declared, base.params(), free_names, [])
        self.baseline = base
        cur = base
        cur_free_names = list(free_names)
        for step in range(self.max_steps):
            have = set(map(tuple, cur.effects))
            results = []
            for c in self.candidates:
                if (c.effect, c.where) in have:
                    continue
                effects = [e for e in cur.effects if tuple(e) not in set(c.replaces)] + [(c.effect, c.where)]
                try:
                    model_names = {pp.name for pp in self.build(cur.effects).parameters}
                    cand_model = self.build(effects)
                except Exception as e:  # noqa: BLE001 - a candidate that cannot be built is reported
                    self.tested.append({"round": step + 1, "effect": c.effect, "where": c.where,
                                        "error": f"{type(e).__name__}: {e}"})
                    continue
                fixed, starts = self.effect_info(c.effect, c.where)
                new_names = [pp.name for pp in cand_model.parameters
                             if pp.name not in model_names and pp.name not in fixed]
                removed = model_names - {pp.name for pp in cand_model.parameters}
                free = [n for n in cur_free_names if n not in removed] + new_names
                # screening keeps the effects added earlier at their fitted values (only the
                # declared model's free parameters and the candidate's move); refinement frees all
                screen_free = [n for n in free_names if n not in removed] + new_names
                try:
                    st = self._fit_stage(effects, cur.params(), screen_free, new_names, starts,
                                         max_nfev=SCREEN_NFEV)
                except Exception as e:  # noqa: BLE001
                    self.tested.append({"round": step + 1, "effect": c.effect, "where": c.where,
                                        "error": f"{type(e).__name__}: {e}"})
                    continue
                sc = self._score(st, cur, len(free) - len(cur.free))
                gain = max((1.0 - st.holdout_rms[s] / cur.holdout_rms[s]) if cur.holdout_rms[s] > 0 else 0.0
                           for s in cur.holdout_rms)
                rec = {"round": step + 1, "effect": c.effect, "where": c.where, "screen": True,
                       "replaces": [list(r) for r in c.replaces if tuple(r) in have],
                       "score": sc, "holdout_rms": st.holdout_rms, "max_gain": gain,
                       "parameters": {n: float(st.p[[pp.name for pp in st.model.parameters].index(n)])
                                      for n in new_names},
                       "n_params": len(new_names)}
                self.tested.append(rec)
                self.log(f"  round {step + 1}: {c.effect}@{c.where}: score {sc:.1f}, gain {gain:.1%}")
                results.append((sc, gain, rec, st, free, effects, new_names, starts))
            # the best few of the screening are fitted to convergence; only those can be added
            results.sort(key=lambda r: r[0])
            final = []
            for sc, gain, rec, st, free, effects, new_names, starts in results[:N_REFINE]:
                try:
                    st = self._fit_stage(effects, st.params(), free, new_names, (), max_nfev=60)
                except Exception as e:  # noqa: BLE001 - a failed refinement is reported, not fatal
                    rec.update({"screen": False, "error": f"refinement failed: {type(e).__name__}: {e}"})
                    continue
                sc = self._score(st, cur)
                gain = max((1.0 - st.holdout_rms[s] / cur.holdout_rms[s]) if cur.holdout_rms[s] > 0 else 0.0
                           for s in cur.holdout_rms)
                rec.update({"screen": False, "score": sc, "holdout_rms": st.holdout_rms, "max_gain": gain,
                            "parameters": {n: float(st.p[[pp.name for pp in st.model.parameters].index(n)])
                                           for n in new_names}})
                self.log(f"  round {step + 1}: refined {rec['effect']}@{rec['where']}: score {sc:.1f}, "
                         f"gain {gain:.1%}")
                final.append((sc, gain, rec, st, free))
            paying = [r for r in final if r[0] <= BIC_PAYS and r[1] >= MIN_GAIN]
            if not paying:
                break
            sc, gain, rec, st, free = min(paying, key=lambda r: r[0])
            self.steps.append({"effect": rec["effect"], "where": rec["where"], "replaces": rec["replaces"],
                               "parameters": rec["parameters"], "holdout_rms": st.holdout_rms,
                               "score": sc, "max_gain": gain})
            cur, cur_free_names = st, free
        self.final = cur
        return self.summary()

    def summary(self) -> dict:
        base, fin = self.baseline, self.final
        res = fin.eq.residuals(fin.p)
        regs = self._regressors(fin.eq)
        diag = analyse(res, self.mask, fin.eq.t_eval, fin.eq.signals, regs, self.prep.window / fin.eq.stride,
                       self.prep.dt * fin.eq.stride)
        return {"start": self.start, "baseline": base, "final": fin, "steps": self.steps,
                "tested": self.tested, "diagnostics": diag, "mask": self.mask, "scale": self.scale,
                "notes": self.notes}

    def _regressors(self, eq: EquationError) -> dict[str, np.ndarray]:
        """Measured states and inputs on the evaluated samples (for the diagnostics)."""
        out = {}
        for name, v in eq.known_states(self.final.p if hasattr(self, "final") else eq.model.parameter_values()).items():
            out[name] = v
        for name in self.prep.value:
            if not any(name == s.source and s.kind in ("column", "output") for s in eq.sources.values()):
                out[name] = self.prep.value[name][eq.eval_idx]
        return out


def _robust_scale(r: np.ndarray) -> np.ndarray:
    """1.4826·MAD per row (the standard deviation for Gaussian noise), floored to avoid zero."""
    med = np.median(r, axis=1, keepdims=True)
    s = 1.4826 * np.median(np.abs(r - med), axis=1)
    rms = np.sqrt(np.mean(r ** 2, axis=1))
    return np.maximum(s, 1e-6 * np.maximum(rms, 1e-12) + 1e-15)


CONSTANT_NAMES = ("g", "gravity")


def identifiable(eq: EquationError, p: np.ndarray, scale: np.ndarray, mask: np.ndarray,
                 rel_tol: float = 1e-3) -> tuple[list[str], list[str]]:
    """The parameters identifiable from this log: columns of the scaled residual Jacobian (each
    column × its parameter's magnitude) kept by a rank-revealing QR with column pivoting while
    |R_kk| ≥ rel_tol·|R_00|. Gravity is a constant, never free. Returns (free, dropped)."""
    from scipy.linalg import qr

    names = [pp.name for pp in eq.model.parameters]
    cand = [i for i, n in enumerate(names) if n not in CONSTANT_NAMES]
    J = eq.jacobian(p, cand)
    n = eq.t_eval.size
    J = J.reshape(n, eq.nr, -1)[mask] / scale[None, :, None]
    J = J.reshape(-1, len(cand))
    mag = np.array([max(abs(p[i]), 1e-3) for i in cand])
    J = J * mag[None, :]
    norms = np.linalg.norm(J, axis=0)
    active = [k for k in range(len(cand)) if norms[k] > 0]
    if not active:
        return [], [names[i] for i in cand]
    _, R, piv = qr(J[:, active], mode="economic", pivoting=True)
    d = np.abs(np.diag(R))
    keep = [active[piv[k]] for k in range(len(d)) if d[k] >= rel_tol * d[0]]
    free = [names[cand[k]] for k in sorted(keep)]
    dropped = [nm for nm in names if nm not in free]
    return free, dropped
