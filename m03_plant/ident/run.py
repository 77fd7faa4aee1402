"""``m03_plant.ident.run``: the whole loop from files to a report folder (also `m03 ident`)."""
from __future__ import annotations

import math
import shutil
import tempfile
import time
from pathlib import Path
from typing import Callable

import numpy as np

from . import data as data_mod
from .errors import IdentError, MapError, PlantError
from .fit import EquationError
from .loop import MAX_STEPS, Loop, holdout_mask, rms_by_signal
from .plants import PlantSource
from .preprocess import FALLBACK_WINDOW_S, prepare
from .prior import parse_prior
from .report import build_report, write_outputs


def run(plant: str, data: str | Path, columns: str | Path, params: str | Path | None = None,
        out: str | Path | None = None, write_params: str | Path | None = None, max_steps: int | None = None,
        figures: bool = True, log: Callable[[str], None] = lambda s: None) -> dict:
    """Fit ``plant`` to the log ``data`` read through the column map ``columns``, trace the
    residual to the effects that pay for themselves on held-out data, and report.

    Returns the report dict (the content of ``report.json``). With ``out``, writes
    ``report.json``, ``report.md`` and figures there — atomically: everything goes to a temporary
    folder that is renamed into place only when complete, so a failed run never leaves a partial
    report looking like a result. Raises an :class:`IdentError` subclass naming the problem
    for bad input (MapError, DataError, PlantError).
    """
    t_start = time.perf_counter()
    cmap = data_mod.load_map(columns)
    src = PlantSource(str(plant), None if params is None else str(params))
    declared = [tuple(e) if not isinstance(e, dict) else (e["effect"], e["where"])
                for e in cmap.fit.get("effects", [])]
    try:
        base_model = src.build(declared)
    except (KeyError, ValueError) as e:
        if isinstance(e, IdentError):
            raise
        raise PlantError(f"plant {plant!r}: cannot be built: {e}") from e
    known = {v.name: v.unit for v in (*base_model.states, *base_model.inputs, *base_model.outputs)}
    data_mod.check_signals(cmap, known)
    log_ = data_mod.read_log(data, cmap, known)
    fit_opts = dict(cmap.fit)
    unknown = set(fit_opts) - {"free", "derive", "effects", "max_steps", "candidates", "prior"}
    if unknown:
        raise MapError(f"column map {cmap.path}: unknown [fit] key(s) {sorted(unknown)}; known: "
                       f"free, derive, effects, max_steps, candidates, prior")
    derive = tuple(fit_opts.get("derive", ()))
    # which derivatives of which signals enter the residual decides the filter window (chosen from
    # the data unless the map's [filter] window_s overrides it): a probe on a fixed window
    probe_settings = {**cmap.filter, "window_s": cmap.filter.get("window_s", FALLBACK_WINDOW_S)}
    if probe_settings["window_s"] == "auto":
        probe_settings["window_s"] = FALLBACK_WINDOW_S
    eq_probe = EquationError(base_model, prepare(log_.series, probe_settings), cmap.constants, derive)
    prep = prepare(log_.series, cmap.filter, derivative_targets(eq_probe))
    measured_coords = None
    if getattr(base_model, "coordinates", ()):
        measured_coords = {c for c in base_model.coordinates if f"dq.{c}" in eq_probe.dyn_states}
    cands = src.candidates(base_model, measured_coords)
    if "candidates" in fit_opts:
        allow = set(fit_opts["candidates"])
        cands = [c for c in cands if c.effect in allow]
    prior = parse_prior(fit_opts.get("prior"), {pp.name: (pp.value, pp.unit) for pp in base_model.parameters},
                        cmap.path, tuple(f"{c.where}.{c.effect}." for c in cands))
    if prior and fit_opts.get("free") is not None:
        loose = [n for n in prior.mean if n in {pp.name for pp in base_model.parameters}
                 and n not in fit_opts["free"]]
        if loose:
            raise MapError(f"column map {cmap.path}: [fit.prior] names {loose}, not in [fit] free "
                           f"{list(fit_opts['free'])}: a prior applies to a fitted parameter")
    loop = Loop(src.build, prep, cands, cmap.constants, derive=derive, start_values={}, prior=prior,
                free_names=fit_opts.get("free"), declared=declared,
                max_steps=int(max_steps if max_steps is not None else fit_opts.get("max_steps", MAX_STEPS)), log=log,
                effect_info=src.effect_info)
    loop.notes.extend(src.notes + log_.notes)
    summary = loop.run()
    rep = build_report(plant=str(plant), data=str(data), cmap=cmap, prep=prep, loop=loop,
                       summary=summary, source=src, params=None if params is None else str(params))
    rep["reference"] = _reference(cmap, src, loop, prep) if cmap.reference else None
    rep["timing_s"] = time.perf_counter() - t_start
    if write_params is not None:
        from .writeback import write_params_file

        rep["written_params"] = write_params_file(src, summary["final"], write_params)
    if out is not None:
        out = Path(out)
        out.parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.incomplete-", dir=out.parent))
        try:
            write_outputs(tmp, rep, summary, loop, prep, figures=figures)
            if out.exists():
                shutil.rmtree(out)
            tmp.rename(out)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
    return rep


def derivative_targets(eq: EquationError) -> dict[str, int]:
    """{measured signal: derivative order} of the derivatives the residual's acceleration rows use:
    a state derived from its position (kinematic) needs the position's second derivative, a state
    read from a column or an output its first."""
    out: dict[str, int] = {}
    for s in eq.dyn_states:
        src = eq.sources[s]
        if src.kind == "kinematic":
            pos = eq.sources.get(src.source)
            if pos is not None and pos.kind in ("column", "output"):
                out[pos.source] = max(out.get(pos.source, 0), 2)
        elif src.kind in ("column", "output"):
            out[src.source] = max(out.get(src.source, 0), 1)
    return out


def _reference(cmap, src: PlantSource, loop: Loop, prep) -> dict:
    """The published model (map [reference]) evaluated on the same held-out data, and the
    published parameters next to ours (``ours`` expressions over our fitted parameters)."""
    ref = cmap.reference
    out = {"source": ref.get("source", ""), "law": ref.get("law", ""), "parameters": [],
           "notes": list(ref.get("notes", []))}
    fin = loop.final.params()
    ns = {"p": _Missing(fin), "pi": math.pi, "sqrt": math.sqrt, "atan": math.atan}
    for name, entry in ref.get("parameters", {}).items():
        row = {"name": name, "published": entry.get("value"), "unit": entry.get("unit", ""),
               "ours_expr": entry.get("ours", "")}
        if row["ours_expr"]:
            try:
                row["ours"] = float(eval(row["ours_expr"], {"__builtins__": {}}, ns))  # noqa: S307 - map's own formula
            except Exception as e:  # noqa: BLE001
                raise MapError(f"column map {cmap.path}: [reference] {name}: cannot evaluate "
                               f"{row['ours_expr']!r}: {e}") from None
            pub = row["published"]
            if pub is not None:
                d = abs(row["ours"] - pub) / max(abs(pub), 1e-12)
                row["rel_diff"] = d
                row["agree"] = bool(d <= float(ref.get("agree_within", 0.2)))
        out["parameters"].append(row)
    model = ref.get("model")
    if model:
        effects = [tuple(e) if not isinstance(e, dict) else (e["effect"], e["where"])
                   for e in model.get("effects", [])]
        # effects the parameter file already switches on are not added twice
        have = {pp.name for pp in src.build([]).parameters}
        effects = [(e, w) for e, w in effects if not any(n.startswith(f"{w}.{e}.") for n in have)]
        m = src.build(effects)
        eq = EquationError(m, prep, cmap.constants, loop.derive, exclude_outputs=loop.exclude_outputs,
                           data_cache=loop.full.arrays)
        eq.set_weights(loop.W)
        names = [pp.name for pp in m.parameters]
        vals = dict(model.get("parameters", {}))
        bad = [k for k in vals if k not in names]
        if bad:
            raise MapError(f"column map {cmap.path}: [reference.model] names unknown parameter(s) {bad}")
        p = np.array([vals.get(n, pp.value) for n, pp in zip(names, m.parameters)], float)
        res = eq.residuals(p)
        mask = holdout_mask(eq.t_eval.size)
        out["model_holdout_rms"] = rms_by_signal(res, mask, eq.signals)
        out["model_rms"] = rms_by_signal(res, ~mask, eq.signals)
        out["model_effects"] = [list(e) for e in effects]
    return out


class _Missing(dict):
    """Parameter values by name; an absent effect's parameter reads 0 (the effect is off)."""

    def __missing__(self, key):
        return 0.0
