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
  ``n_eff`` the independent held-out observations: per signal, held-out samples ÷ the current
  residual's integrated autocorrelation time (at least one Savitzky–Golay window: the filter
  makes the samples within a window dependent), summed over signals. A residual still holding a
  slow misfit is strongly correlated; counting its samples as independent would make any small
  improvement of a long log look significant.
* **Screening** — every candidate is fitted with a few iterations (``SCREEN_NFEV``); the best
  ``N_REFINE`` = 3 by score are fitted to convergence and only those can be added (every score
  is in the report, marked ``screen`` when it comes from the short fit). From the second round
  on only the previous round's best ``N_RESCREEN`` = 8 (and the generalisations of the effect
  just added) are re-screened; the others keep their previous round's score. A log longer than
  1.5 × ``SCREEN_SECONDS`` (20 s) is screened on its first 20 s only (its own held-out blocks by
  the same rule): screening only ranks, the best candidates are refitted and scored on all data.
* **Pays** — the Diebold–Mariano test of equal held-out accuracy (Diebold & Mariano 1995): per
  held-out sample the difference ``d`` of the robust loss of the scaled residuals, candidate minus
  current model, summed over signals; ``DM = mean(d) / sqrt(var(d)·τ_d / n)`` with ``τ_d`` the
  integrated autocorrelation time of ``d`` over the held-out blocks (the long-run variance:
  smoothed samples are not independent); one-sided ``p = Φ(DM)``, multiplied by the number of
  candidates the round compared (Bonferroni) and compared with ``ALPHA`` = 0.1 (family-wise);
  and the held-out RMS of at least one signal falls by ≥ ``min_gain`` (2 %). The score (above)
  ranks: among the paying candidates the lowest score is added, everything refitted, and the
  round repeats until nothing pays. Why not the score itself (the previous rule, ``score ≤ −6``
  with 75 % of the held-out sub-blocks improved): a parameter penalty on *held-out* data counts
  the parameters twice, and its ``n_eff`` comes from the current residual, which the missing
  effect itself makes correlated — a real offset scored −4.3 … −5.5. The per-sub-block
  comparisons are reported (``block_wins``, ``block_log_ratio``, ``SUB_BLOCKS`` per held-out
  block). ``max_steps`` (default ``MAX_STEPS`` = 8: the library has 12 effects and a rig rarely
  lacks more than a few; a cap only bounds the run time of pathological data) caps the effects
  added: when the cap ends the loop, the last round still had a paying effect and whether more
  would pay was not tested — ``stopped`` says ``"max_steps"`` and a note says so.
* **Declared priors** (``prior.py``) — a candidate whose fitted parameters contradict their
  declared prior is never added: by the posterior's z, and by the prior-data test (a candidate
  carrying a prior is screened a second time with the data alone for its own parameters and,
  when it would be added or that screening ranks among the refined, refitted so; when that fit
  pays and ``|z_data| > CONFLICT_Z`` it is refused). Refusals are reported (``refused``); the
  last round's make the fit unexplained. The final fit's prior parameters are each refitted
  without their own prior (``_final_prior_check``).
* **Nesting** — an effect that generalises one already added at the same place (Stribeck over
  Coulomb friction) is tried as a replacement of it, not on top.
* **Starts** — each candidate is fitted from the current parameters with the effect's parameters
  at their defaults and at each of the effect's listed starting values (``EffectDef.starts``;
  without any: ten times the defaults, clipped to bounds); the start with the lowest training
  cost is kept. Numerical settings of an effect (``EffectParam.identify = False``) stay fixed.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Callable, Sequence

import numpy as np

from ..framework import PlantModel
from .diagnostics import _autocorr_time, _holdout_blocks, analyse
from .fit import EquationError, clip_scaled, robust_rho
from .preprocess import Prepared
from .prior import CONFLICT_Z

ALPHA = 0.1       # family-wise false-add level of a round's test (Bonferroni over its candidates)
MIN_GAIN = 0.02
SCREEN_NFEV = 6   # least-squares evaluations per candidate in the screening pass
N_REFINE = 3      # candidates of a round fitted to convergence (the best of the screening)
N_RESCREEN = 8    # from round 2: candidates re-screened (the previous round's best by score)
SUB_BLOCKS = 4    # each held-out block is cut into this many for the consistency test
SCREEN_SECONDS = 20.0  # longer logs: candidates are screened on this first part
MAX_STEPS = 8     # default cap on the effects added (see the module docstring)


@dataclass
class _Data:
    """A prepared log with its held-out mask, torque weighting, internal-state cache and the
    data arrays every model fitted to it shares."""
    prep: Prepared
    mask: np.ndarray | None
    W: np.ndarray | None
    z_cache: dict
    arrays: dict = field(default_factory=dict)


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
    mask: np.ndarray | None = None   # held-out samples of the data set the stage was fitted on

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
                 max_steps: int = MAX_STEPS, log: Callable[[str], None] = lambda s: None,
                 effect_info: Callable[[str, str], tuple[set, list]] = lambda e, w: (set(), []),
                 prior=None):
        self.build = build
        self.prior = prior if prior else None   # declared knowledge (prior.py); weighted after the baseline
        self._prior_on = None                    # the prior the fits use (None: the data-only baseline)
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
        self.stopped = ""   # why the loop ended: "nothing_pays" or "max_steps"
        self.refused: list[dict] = []   # candidates that paid but contradict their declared prior

    @property
    def W(self) -> np.ndarray | None:
        """The acceleration-to-torque weighting of the whole log's evaluated samples (fixed from
        the declared model at the start values)."""
        return self.full.W

    # ------------------------------------------------------------------ helpers
    def _eq(self, model: PlantModel, data: "_Data | None" = None) -> EquationError:
        data = data or self.full
        eq = EquationError(model, data.prep, self.constants, self.derive,
                           exclude_outputs=self.exclude_outputs, z_cache=data.z_cache,
                           data_cache=data.arrays)
        if data.W is not None:
            eq.set_weights(data.W)
        return eq

    def _screen_data(self, base_model: PlantModel, p0: np.ndarray) -> "_Data":
        """The data the candidates are screened on: the whole log, or for a long log its first
        ``SCREEN_SECONDS`` (own held-out blocks by the same rule; the same residual scale and
        torque weighting formula). Only the ranking comes from it: the best candidates are
        refitted and scored on the whole log."""
        prep = self.prep
        n = int(round(SCREEN_SECONDS / prep.dt)) + 1
        if prep.t.size <= 1.5 * n:
            return self.full
        sl = slice(0, n)
        sub = replace(prep, t=prep.t[sl], value={k: v[sl] for k, v in prep.value.items()},
                      d1={k: v[sl] for k, v in prep.d1.items()}, d2={k: v[sl] for k, v in prep.d2.items()})
        arrays: dict = {}
        eq = EquationError(base_model, sub, self.constants, self.derive, exclude_outputs=self.exclude_outputs,
                           data_cache=arrays)
        W = eq.torque_weights(p0) if eq.W is not None else None
        self.notes.append(f"candidates screened on the log's first {SCREEN_SECONDS:g} s (of "
                          f"{prep.t[-1] - prep.t[0]:.4g} s; held-out blocks by the same rule), the best "
                          f"{N_REFINE} of each round refitted and scored on the whole log")
        return _Data(sub, holdout_mask(eq.t_eval.size), W, {}, arrays)

    def _p_from(self, model: PlantModel, values: dict[str, float]) -> np.ndarray:
        return np.array([values.get(pp.name, pp.value) for pp in model.parameters], float)

    def _fit_stage(self, effects: list, values: dict, free_names: list[str], new_names: list[str],
                   extra_starts: Sequence[dict] = (), max_nfev: int = 60, data: "_Data | None" = None,
                   prior="current") -> Stage:
        data = data or self.full
        prior = self._prior_on if isinstance(prior, str) else prior   # "current": the loop's
        mask = data.mask
        model = self.build(effects)
        eq = self._eq(model, data)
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
            p, info = eq.fit(p0, free, self.scale, ~mask,
                             max_nfev=min(4, max_nfev) if len(starts) > 1 else max_nfev, prior=prior)
            if best is None or info["cost"] < best[1]["cost"]:
                best = (p, info)
        p, info = best
        if len(starts) > 1:
            p, info = eq.fit(p, free, self.scale, ~mask, max_nfev=max_nfev, prior=prior)
        res = eq.residuals(p)
        return Stage(list(effects), model, eq, p, free, info["cost"], eq.cost(p, self.scale, mask),
                     rms_by_signal(res, mask, eq.signals), rms_by_signal(res, ~mask, eq.signals),
                     info, mask)

    def _restage(self, st: Stage, data: "_Data") -> Stage:
        """``st``'s model and parameters evaluated (not refitted) on other data."""
        eq = self._eq(st.model, data)
        res = eq.residuals(st.p)
        return Stage(list(st.effects), st.model, eq, st.p, list(st.free),
                     eq.cost(st.p, self.scale, ~data.mask), eq.cost(st.p, self.scale, data.mask),
                     rms_by_signal(res, data.mask, eq.signals), rms_by_signal(res, ~data.mask, eq.signals),
                     {}, data.mask)

    def _n_eff(self, cur: Stage) -> float:
        """Independent held-out observations: per signal, held-out samples ÷ the residual's
        integrated autocorrelation time (never less than one filter window), summed."""
        if "n_eff" not in cur.info:
            per_window = self.prep.window / cur.eq.stride
            r = cur.eq.residuals(cur.p)
            mask = self.mask if cur.mask is None else cur.mask
            taus = [max(per_window, _autocorr_time(r[i], mask)) for i in range(r.shape[0])]
            cur.info["tau"] = taus
            cur.info["n_eff"] = max(1.0, float(sum(mask.sum() / t for t in taus)))
        return cur.info["n_eff"]

    def _block_wins(self, new: Stage, cur: Stage) -> float:
        """Fraction of the held-out sub-blocks (each held-out block cut into
        ``SUB_BLOCKS``) on which the candidate lowers the robust cost: an effect the data need
        pays throughout the log, not on one stretch."""
        rn = new.eq.residuals(new.p) / self.scale[:, None]
        rc = cur.eq.residuals(cur.p) / self.scale[:, None]
        cn = np.sum(robust_rho(clip_scaled(rn) ** 2, "soft_l1"), axis=0)
        cc = np.sum(robust_rho(clip_scaled(rc) ** 2, "soft_l1"), axis=0)
        blocks = _holdout_blocks(self.mask, SUB_BLOCKS)
        wins = [np.sum(cn[b]) < np.sum(cc[b]) for b in blocks]
        return float(np.mean(wins)) if wins else 0.0

    def _block_test(self, new: Stage, cur: Stage, k_tested: int) -> dict:
        """The decision test (module docstring, "Pays"): the Diebold-Mariano test of equal
        held-out accuracy — per held-out sample the difference ``d`` of the robust loss of the
        scaled residuals (candidate minus current model, summed over signals); its mean against
        its long-run standard error ``sqrt(var(d)·τ_d / n)`` (τ_d the integrated autocorrelation
        time of ``d`` over the held-out blocks: neighbouring samples are not independent); one-
        sided p = Φ(DM), Bonferroni-corrected for the ``k_tested`` candidates the round compared.
        Also the per-sub-block log cost ratios (reported; ``block_wins`` counts them)."""
        from scipy.stats import norm

        rn = new.eq.residuals(new.p) / self.scale[:, None]
        rc = cur.eq.residuals(cur.p) / self.scale[:, None]
        cn = np.sum(robust_rho(clip_scaled(rn) ** 2, "soft_l1"), axis=0)
        cc = np.sum(robust_rho(clip_scaled(rc) ** 2, "soft_l1"), axis=0)
        blocks = _holdout_blocks(self.mask, SUB_BLOCKS)
        ratios = [math.log(max(np.sum(cn[b]), 1e-300) / max(np.sum(cc[b]), 1e-300)) for b in blocks]
        out = {"block_log_ratio": [float(x) for x in ratios], "k_tested": int(k_tested)}
        d = cn - cc
        dm = d[self.mask]
        n = dm.size
        var = float(np.var(dm))
        if n < 10 or var <= 0:
            out.update(dm_stat=0.0, p_value=1.0, p_adjusted=1.0)
            return out
        tau = _autocorr_time(d, self.mask)
        stat = float(np.mean(dm) / math.sqrt(var * tau / n))
        pval = float(norm.cdf(stat))
        out.update(dm_stat=stat, dm_tau=float(tau), p_value=pval, p_adjusted=min(1.0, pval * max(1, k_tested)))
        return out

    def _score(self, new: Stage, cur: Stage, dk: int | None = None) -> float:
        n = self._n_eff(cur)
        dk = len(new.free) - len(cur.free) if dk is None else dk
        if new.hold_cost <= 0 or cur.hold_cost <= 0:
            return 0.0
        return float(n * math.log(new.hold_cost / cur.hold_cost) + dk * math.log(n))

    def _parsimonious(self, paying: list) -> tuple:
        """The paying candidate to add: the lowest score, unless it generalises another paying
        candidate at the same place (Stribeck over Coulomb friction) and does not beat it by the
        same test (Diebold-Mariano against the nested model, one comparison, p <= ALPHA, and >= 2 %
        lower held-out RMS on some signal): then the nested, simpler one. A smoothed velocity
        reversal lets a generalisation fit the filter's distortion of a discontinuous law; the
        decision between the two is the data's, not the score's margin."""
        paying = sorted(paying, key=lambda r: r[0])
        best = paying[0]
        by_key = {(c.effect, c.where): c for c in self.candidates}
        cand = by_key.get((best[3]["effect"], best[3]["where"]))
        nested = [r for r in paying[1:] if cand is not None
                  and (r[3]["effect"], r[3]["where"]) in set(map(tuple, cand.replaces))]
        for r in nested:
            test = self._block_test(best[4], r[4], 1)
            gain = max((1.0 - best[4].holdout_rms[s] / r[4].holdout_rms[s]) if r[4].holdout_rms[s] > 0 else 0.0
                       for s in r[4].holdout_rms)
            best[3]["vs_nested"] = {"effect": r[3]["effect"], "p_value": test["p_value"], "max_gain": gain}
            if not (test["p_value"] <= ALPHA and gain >= MIN_GAIN):
                self.notes.append(f"round {len(self.steps) + 1}: {best[3]['effect']}@{best[3]['where']} scored best "
                                  f"but does not beat the simpler {r[3]['effect']} it generalises (p "
                                  f"{test['p_value']:.3g}, held-out gain {gain:.1%}): {r[3]['effect']} added")
                return r
        return best

    def _prior_data_check(self, rec: dict, pn: list, st_d: Stage, effects: list, free: list,
                          new_names: list, cur: Stage, n_compared: int) -> None:
        """The prior-data conflict check of a candidate (prior.py, "Conflict"): its fit with the
        data alone speaking for its own parameters ``pn`` (the other declarations kept), refined
        from the data-only screening ``st_d``; its held-out test against the current model (the
        round's Bonferroni count), and per parameter the data-only value and std against the prior.
        Sets ``rec["data_only"]`` and, when it pays on held-out data and some
        ``|z_data| > CONFLICT_Z``, adds those to ``rec["prior_conflict"]``."""
        from .uncertainty import parameter_uncertainty

        dprior = self._prior_on.without(pn) or None
        try:
            st = self._fit_stage(effects, st_d.params(), free, new_names, (), max_nfev=60, prior=dprior)
        except Exception as e:  # noqa: BLE001 - reported, the candidate stays as fitted
            rec["data_only"] = {"error": f"refinement failed: {type(e).__name__}: {e}"}
            return
        gain = max((1.0 - st.holdout_rms[s] / cur.holdout_rms[s]) if cur.holdout_rms[s] > 0 else 0.0
                   for s in cur.holdout_rms)
        test = self._block_test(st, cur, n_compared)
        self._n_eff(cur)
        unc = parameter_uncertainty(st, self.scale, ~self.mask, float(np.mean(cur.info["tau"])), prior=dprior)
        names = [pp.name for pp in st.model.parameters]
        vals = {n: float(st.p[names.index(n)]) for n in pn}
        z = {n: self._prior_on.data_z(n, vals[n], unc["std"][n]) for n in pn}
        d = {"parameters": vals, "std": {n: unc["std"][n] for n in pn}, "z": z, "max_gain": gain,
             "p_value": test.get("p_value", 1.0), "p_adjusted": test.get("p_adjusted", 1.0)}
        d["pays"] = self.pays_on_data(d)
        bad = {n: v for n, v in z.items() if abs(v) > CONFLICT_Z}
        d["conflict"] = bool(bad) and d["pays"]
        rec["data_only"] = d
        if d["conflict"]:
            rec["prior_conflict"] = {**rec.get("prior_conflict", {}), **bad}
        self.log(f"  round {rec['round']}: {rec['effect']}@{rec['where']} without its prior: "
                 + ", ".join(f"{n} {vals[n]:.4g} (z {z[n]:+.1f})" for n in pn)
                 + f", p adjusted {d['p_adjusted']:.3g}, gain {gain:.1%}")

    def _conflict_note(self, round_: int, rec: dict) -> str:
        d = rec["data_only"]
        return (f"round {round_}: {rec['effect']}@{rec['where']} pays on held-out data with the data alone "
                f"fixing its parameters (p adjusted {d['p_adjusted']:.3g}, gain {d['max_gain']:.1%}), at "
                + ", ".join(f"{n} = {v:.4g} ± {d['std'][n]:.2g}, z {d['z'][n]:+.1f} against its declared "
                            f"{self._prior_on.mean[n]:.4g}" for n, v in d["parameters"].items()
                            if abs(d["z"][n]) > CONFLICT_Z)
                + ": not added (prior-data conflict); check the declared prior or the data")

    def _final_prior_check(self, st: Stage) -> dict:
        """The prior-data conflict check of the final fit (prior.py, "Conflict"): each of its
        parameters that carries a prior refitted with the data alone speaking for it (its own
        prior dropped, the other declarations kept; from the final fit and from the start values),
        and per parameter {data_only, data_only_std, z_data}. Empty without priors."""
        from .uncertainty import parameter_uncertainty

        if self._prior_on is None:
            return {}
        names = [st.model.parameters[i].name for i in st.free]
        pn = [n for n in names if n in self._prior_on.mean]
        self._n_eff(st)
        tau = float(np.mean(st.info["tau"]))
        out = {}
        for n in pn:
            dprior = self._prior_on.without([n]) or None
            try:
                st_d = self._fit_stage(st.effects, st.params(), names, [], [self.start_values], prior=dprior)
            except Exception as e:  # noqa: BLE001 - reported, the fit stands as it is
                out[n] = {"data_only_error": f"{type(e).__name__}: {e}"}
                continue
            unc = parameter_uncertainty(st_d, self.scale, ~self.mask, tau, prior=dprior)
            v = float(st_d.p[[pp.name for pp in st_d.model.parameters].index(n)])
            sd = unc["std"][n]
            out[n] = {"data_only": v, "data_only_std": float(sd), "z_data": float(self._prior_on.data_z(n, v, sd)),
                      "data_only_flags": list(unc["flags"][n])}
            self.log(f"final fit, {n} without its prior: {v:.4g} ± {sd:.2g} (z {out[n]['z_data']:+.1f})")
        return out

    @staticmethod
    def pays_on_data(rec: dict) -> bool:
        """The held-out test of a refined candidate's record (module docstring, "Pays")."""
        return rec.get("p_adjusted", 1.0) <= ALPHA and rec.get("max_gain", 0.0) >= MIN_GAIN

    @staticmethod
    def pays(rec: dict) -> bool:
        """The decision rule: it pays on the data and contradicts no declared prior."""
        return Loop.pays_on_data(rec) and not rec.get("prior_conflict")

    # ------------------------------------------------------------------ the loop
    def run(self) -> dict:
        self.exclude_outputs = ()
        # internal-state trajectories shared between candidate models
        self.full = _Data(self.prep, None, None, {})
        base_model = self.build(self.declared)
        eq0 = EquationError(base_model, self.prep, self.constants, self.derive, data_cache=self.full.arrays)
        if eq0.parameter_free_outputs:
            self.exclude_outputs = tuple(eq0.parameter_free_outputs)
            self.notes.append("measured outputs left out of the residual because no parameter of the "
                              f"declared model changes them: {', '.join(self.exclude_outputs)}")
            eq0 = self._eq(base_model)
        self.mask = holdout_mask(eq0.t_eval.size)
        self.full.mask = self.mask
        p0 = self._p_from(base_model, self.start_values)
        # the acceleration-to-torque weighting and the residual scale, fixed from here on
        self.full.W = eq0.torque_weights(p0) if eq0.W is not None else None
        eq0.set_weights(self.full.W)
        r0 = eq0.residuals(p0)
        self.scale = _robust_scale(r0[:, ~self.mask])
        if self.free_names is None:
            free_names, dropped = identifiable(eq0, p0, self.scale, ~self.mask)
            if self.prior:
                # a parameter with a declared prior is determined (by the prior where the data
                # leave it free): fitted
                names = [pp.name for pp in base_model.parameters]
                fitted = set(free_names) | set(self.prior.mean)
                free_names = [n for n in names if n in fitted]
                dropped = [n for n in dropped if n not in free_names]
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
                           rms_by_signal(r0, ~self.mask, eq0.signals), {}, self.mask)
        self.scr = self._screen_data(base_model, p0)
        if self.prior:
            # a declared model's parameter with a prior starts at the prior's value (the MAP's
            # natural start; a start value given explicitly wins); the torque map and the residual scale
            # above stay those of the declared values, whatever is declared
            pnames = {pp.name for pp in base_model.parameters}
            self.start_values = {**{n: v for n, v in self.prior.mean.items() if n in pnames}, **self.start_values}
        base = self._fit_stage(self.declared, self.start_values, free_names, [])
        # rescale on the fitted baseline's training residuals and refit once, so that the scale is
        # the model's, not the start values'
        self.scale = _robust_scale(base.eq.residuals(base.p)[:, ~self.mask])
        if self.prior:
            # the prior's weight: the data-only baseline residual's autocorrelation time (prior.py),
            # fixed from here on; the refit starts from the start values and from the data-only fit
            from .uncertainty import parameter_uncertainty

            self._n_eff(base)
            tau0 = float(np.mean(base.info["tau"]))
            unc0 = parameter_uncertainty(base, self.scale, ~self.mask, tau0)
            self.prior.weight = tau0
            self._prior_on = self.prior
            self.data_only_baseline = {"parameters": base.free_params(), "std": unc0["std"],
                                       "flags": unc0["flags"], "holdout_rms": base.holdout_rms}
            used = [n for n in self.prior.mean if n in free_names]   # (free: the model's names)
            self.notes.append(
                "declared priors (map [fit.prior]) on " + (", ".join(used) or "no free parameter")
                + f": Gaussian, in the fits only (MAP), weighted by kappa = {self.prior.weight:.3g}, the "
                "data-only baseline residual's integrated autocorrelation time in evaluated samples (the "
                "data's cost counts each independent observation kappa times); "
                "the held-out error never contains them. Data-only baseline: "
                + ", ".join(f"{n} {v:.4g}" for n, v in base.free_params().items()))
            base = self._fit_stage(self.declared, self.start_values, free_names, [], [base.params()])
        else:
            base = self._fit_stage(self.declared, base.params(), free_names, [])
        self.baseline = base
        cur = base
        cur_free_names = list(free_names)
        prev_rank: list[tuple[str, str]] | None = None   # the previous round's screening order
        for step in range(self.max_steps):
            have = set(map(tuple, cur.effects))
            results = []
            checks: dict = {}   # id(rec) -> (prior names, data-only screen score, its stage)
            cur_s = cur if self.scr is self.full else self._restage(cur, self.scr)
            todo = [c for c in self.candidates if (c.effect, c.where) not in have]
            n_compared = len(todo)   # the round's test corrects for every candidate it compares
            if prev_rank is not None:
                # an added effect changes the scores of the others little except for the ones that
                # competed with it: re-screen only the previous round's best few (and the effects
                # that would replace the one just added); the rest keep their previous score
                keep = set(prev_rank[:N_RESCREEN])
                skipped = [c for c in todo if (c.effect, c.where) not in keep
                           and (self.steps[-1]["effect"], self.steps[-1]["where"]) not in c.replaces]
                todo = [c for c in todo if c not in skipped]
                if skipped:
                    self.notes.append(f"round {step + 1}: re-screened the previous round's best {len(todo)} "
                                      f"candidates; {len(skipped)} others scored no better than those in "
                                      f"round {step} and were not re-fitted")
            for c in todo:
                effects = [e for e in cur.effects if tuple(e) not in set(c.replaces)] + [(c.effect, c.where)]
                try:
                    model_names = {pp.name for pp in self.build(cur.effects).parameters}
                    cand_model = self.build(effects)
                except Exception as e:  # noqa: BLE001 - a candidate that cannot be built is reported
                    self.tested.append({"round": step + 1, "effect": c.effect, "where": c.where,
                                        "error": f"{type(e).__name__}: {e}"})
                    continue
                fixed, starts = self.effect_info(c.effect, c.where)
                replaced = [r for r in c.replaces if tuple(r) in have]
                if replaced:
                    # a generalisation starts from the effect it replaces: its parameters of the
                    # same name take their fitted values (Stribeck's fc from Coulomb's fc)
                    curp = cur.params()
                    copied = {f"{c.where}.{c.effect}.{n.rsplit('.', 1)[1]}": v
                              for (re_, rw) in replaced for n, v in curp.items()
                              if n.startswith(f"{rw}.{re_}.")}
                    copied = {k: v for k, v in copied.items()
                              if k in {pp.name for pp in cand_model.parameters} and k.rsplit(".", 1)[1] not in fixed
                              and k not in fixed}
                    if copied:
                        # and its other parameters of the same unit equal to a copied one (the
                        # nested case: Stribeck with fs = fc is Coulomb friction)
                        units_ = {pp.name: pp.unit for pp in cand_model.parameters}
                        nested = dict(copied)
                        for pp in cand_model.parameters:
                            if (pp.name.startswith(f"{c.where}.{c.effect}.") and pp.name not in copied
                                    and pp.name not in fixed):
                                same = [v for k, v in copied.items() if units_[k] == pp.unit]
                                if same:
                                    nested[pp.name] = same[0]
                        starts = [nested] + [{**s_, **copied} for s_ in starts] + [copied]
                new_names = [pp.name for pp in cand_model.parameters
                             if pp.name not in model_names and pp.name not in fixed]
                removed = model_names - {pp.name for pp in cand_model.parameters}
                free = [n for n in cur_free_names if n not in removed] + new_names
                # screening keeps the effects added earlier at their fitted values (only the
                # declared model's free parameters and the candidate's move); refinement frees all
                screen_free = [n for n in free_names if n not in removed] + new_names
                try:
                    st = self._fit_stage(effects, cur.params(), screen_free, new_names, starts,
                                         max_nfev=SCREEN_NFEV, data=self.scr)
                except Exception as e:  # noqa: BLE001
                    self.tested.append({"round": step + 1, "effect": c.effect, "where": c.where,
                                        "error": f"{type(e).__name__}: {e}"})
                    continue
                sc = self._score(st, cur_s, len(free) - len(cur.free))
                gain = max((1.0 - st.holdout_rms[s] / cur_s.holdout_rms[s]) if cur_s.holdout_rms[s] > 0 else 0.0
                           for s in cur_s.holdout_rms)
                rec = {"round": step + 1, "effect": c.effect, "where": c.where, "screen": True,
                       "replaces": [list(r) for r in c.replaces if tuple(r) in have],
                       "score": sc, "holdout_rms": st.holdout_rms, "max_gain": gain,
                       "parameters": {n: float(st.p[[pp.name for pp in st.model.parameters].index(n)])
                                      for n in new_names},
                       "n_params": len(new_names)}
                self.tested.append(rec)
                self.log(f"  round {step + 1}: {c.effect}@{c.where}: score {sc:.1f}, gain {gain:.1%}")
                results.append((sc, gain, rec, st, free, effects, new_names, starts))
                pn = [n for n in new_names if self._prior_on is not None and n in self._prior_on.mean]
                if pn:
                    # the same candidate with the data alone speaking for its own parameters (the
                    # prior-data conflict check below): a prior that outweighs the data would hide
                    # what the data say about them
                    try:
                        st_d = self._fit_stage(effects, cur.params(), screen_free, new_names, starts,
                                               max_nfev=SCREEN_NFEV, data=self.scr,
                                               prior=self._prior_on.without(pn) or None)
                        checks[id(rec)] = (pn, self._score(st_d, cur_s, len(free) - len(cur.free)), st_d)
                    except Exception as e:  # noqa: BLE001 - reported, the candidate stays as fitted
                        rec["data_only"] = {"error": f"{type(e).__name__}: {e}"}
            # the best few of the screening are fitted to convergence; only those can be added
            results.sort(key=lambda r: r[0])
            thr = results[min(N_REFINE, len(results)) - 1][0] if results else -math.inf
            prev_rank = [(r[2]["effect"], r[2]["where"]) for r in results]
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
                wins = self._block_wins(st, cur)
                test = self._block_test(st, cur, n_compared)
                rec.update({"screen": False, "score": sc, "holdout_rms": st.holdout_rms, "max_gain": gain,
                            "block_wins": wins, "n_eff": self._n_eff(cur), **test,
                            "parameters": {n: float(st.p[[pp.name for pp in st.model.parameters].index(n)])
                                           for n in new_names}})
                if self._prior_on is not None:
                    # the candidate's own parameters against their declared priors: an effect whose
                    # fitted values contradict what was declared is reported, never added
                    zs = {n: self._prior_on.z(n, v) for n, v in rec["parameters"].items()
                          if n in self._prior_on.mean}
                    if zs:
                        rec["prior_z"] = zs
                    bad = {n: z for n, z in zs.items() if abs(z) > CONFLICT_Z}
                    if bad:
                        rec["prior_conflict"] = bad
                self.log(f"  round {step + 1}: refined {rec['effect']}@{rec['where']}: score {sc:.1f}, "
                         f"gain {gain:.1%}, held-out sub-blocks improved {wins:.0%}")
                final.append((sc, gain, wins, rec, st, free))
            refined = {id(r[3]) for r in final}
            for sc, gain, rec, st, free, effects, new_names, starts in results:
                if id(rec) not in checks:
                    continue
                pn, sc_d, st_d = checks[id(rec)]
                if (id(rec) in refined and self.pays_on_data(rec)) or sc_d <= thr:
                    # it would be added, or would be refined without its prior: check it
                    self._prior_data_check(rec, pn, st_d, effects, free, new_names, cur, n_compared)
                    d = rec.get("data_only", {})
                    if d.get("conflict") and d.get("pays") and id(rec) not in refined:
                        # never refined with its prior (held at the declaration, it scored low):
                        # refused all the same — the data alone want it, far from what was declared
                        self.refused.append(rec)
                        self.notes.append(self._conflict_note(step + 1, rec))
            for r in final:
                if r[3].get("prior_conflict") and (self.pays_on_data(r[3]) or
                                                   r[3].get("data_only", {}).get("pays")):
                    if r[3].get("data_only", {}).get("conflict"):
                        self.refused.append(r[3])
                        self.notes.append(self._conflict_note(step + 1, r[3]))
                        continue
                    # it would pay: the data and the declared knowledge disagree (reported; the fit
                    # is never called explained)
                    self.refused.append(r[3])
                    self.notes.append(
                        f"round {step + 1}: {r[3]['effect']}@{r[3]['where']} pays on held-out data (p adjusted "
                        f"{r[3]['p_adjusted']:.3g}, gain {r[3]['max_gain']:.1%}) but its fitted "
                        + ", ".join(f"{n} is {z:+.1f} prior std from its declared prior" for n, z in
                                    r[3]["prior_conflict"].items())
                        + ": not added (prior-data conflict); check the declared prior or the data")
            paying = [r for r in final if self.pays(r[3])]
            if not paying:
                self.stopped = "nothing_pays"
                break
            sc, gain, wins, rec, st, free = self._parsimonious(paying)
            self.steps.append({"effect": rec["effect"], "where": rec["where"], "replaces": rec["replaces"],
                               "parameters": rec["parameters"], "holdout_rms": st.holdout_rms,
                               "score": sc, "max_gain": gain, "block_wins": wins,
                               "p_value": rec["p_value"], "p_adjusted": rec["p_adjusted"]})
            cur, cur_free_names = st, free
        else:
            self.stopped = "max_steps"
            self.notes.append("max_steps = 0: no candidate effect was tried" if self.max_steps <= 0 else
                              f"the loop stopped at its cap of max_steps = {self.max_steps} effect(s) added, not "
                              f"because nothing paid: round {self.max_steps}'s best candidate paid, and whether "
                              "more effects would pay was not tested (raise [fit] max_steps or --max-steps)")
        self.final = cur
        self.final_check = self._final_prior_check(cur)
        return self.summary()

    def summary(self) -> dict:
        base, fin = self.baseline, self.final
        res = fin.eq.residuals(fin.p)
        regs = self._regressors(fin.eq)
        diag = analyse(res, self.mask, fin.eq.t_eval, fin.eq.signals, regs, self.prep.window / fin.eq.stride,
                       self.prep.dt * fin.eq.stride, filter_bias=self._filter_bias(fin.eq))
        from .uncertainty import null_holdout_rms, parameter_uncertainty

        self._n_eff(fin)
        tau = float(np.mean(fin.info["tau"])) if fin.info.get("tau") else 1.0
        unc = {k: parameter_uncertainty(st, self.scale, ~self.mask, tau if st is fin else
                                        float(np.mean(self._n_eff(st) and st.info["tau"])),
                                        prior=self._prior_on)
               for k, st in (("baseline", base), ("final", fin))}
        for n, q in getattr(self, "final_check", {}).items():
            # the prior-data conflict check (prior.py): the data-only value against the prior
            row = unc["final"].get("prior", {}).get(n)
            if row is None or "z_data" not in q:
                continue
            row.update(q)
            if abs(q["z_data"]) > CONFLICT_Z and "prior_conflict" not in unc["final"]["flags"][n]:
                unc["final"]["flags"][n].append("prior_conflict")
        null = null_holdout_rms(fin.eq, self.mask)
        return {"start": self.start, "baseline": base, "final": fin, "steps": self.steps,
                "prior": None if self._prior_on is None else {
                    "declared": self._prior_on.table(), "weight": self._prior_on.weight,
                    "data_only_baseline": self.data_only_baseline},
                "uncertainty": unc, "null_holdout_rms": null,
                "tested": self.tested, "diagnostics": diag, "mask": self.mask, "scale": self.scale,
                "notes": self.notes, "stopped": self.stopped, "refused": self.refused}

    def _filter_bias(self, eq: EquationError) -> np.ndarray | None:
        """The predicted Savitzky-Golay bias of the derivatives in the acceleration rows, in
        residual units (preprocess.derivative_bias, through the fixed torque map)."""
        from .preprocess import derivative_bias

        B = np.zeros((eq.nr, eq.t_eval.size))
        any_ = False
        for k, s in enumerate(eq.dyn_states):
            src = eq.sources[s]
            sig, nu = None, 0
            if src.kind == "kinematic":
                pos = eq.sources.get(src.source)
                if pos is not None and pos.kind in ("column", "output"):
                    sig, nu = pos.source, 2
            elif src.kind in ("column", "output"):
                sig, nu = src.source, 1
            if sig is None or sig not in self.prep.value:
                continue
            # residual = model - measured derivative: the measured one's bias enters with a minus
            B[k] = -derivative_bias(self.prep, sig, nu)[eq.eval_idx]
            any_ = True
        return eq._apply_w(B) if any_ else None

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
