"""The report of one ident run: ``report.json`` (the dict), ``report.md`` (for people), figures."""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from . import fit as fit_mod
from . import diagnostics as diag_mod
from . import loop as loop_mod
from . import preprocess as pre_mod
from . import uncertainty as unc_mod
from . import prior as prior_mod

UNEXPLAINED_RATIO = 0.25
#: A held-out error this many times the measured quantity's own RMS is no missing effect: a model
#: of the right plant never leaves more than the signal itself plus its noise. What does it is a
#: column whose declared unit, scale or sign is not the log's (degrees declared as rad, mA as A).
IMPLAUSIBLE_RATIO = 10.0
SCORE_DOC = ("held-out BIC difference n_eff*ln(C_new/C_cur) + dk*ln(n_eff) (dimensionless; n_eff: "
             "held-out samples / the residual's integrated autocorrelation time, at least one filter "
             "window, summed over signals): ranks the candidates. An effect pays when the Diebold-Mariano "
             "test of held-out accuracy (per-sample robust-loss difference, long-run variance from its "
             f"autocorrelation time; one-sided, Bonferroni over the round's candidates) gives p <= "
             f"{loop_mod.ALPHA} and it lowers some signal's held-out RMS by >= {loop_mod.MIN_GAIN:.0%}; "
             "among the paying ones the lowest score is added")


def implausible_note(implausible: dict) -> str:
    """The report's (and the CLI's) warning for held-out errors of ``IMPLAUSIBLE_RATIO`` times the
    measured quantity or more ({signal: ratio})."""
    return ("Held-out error " + ", ".join(f"{s} {r:.3g}x" for s, r in implausible.items())
            + " the measured quantity's own RMS: no missing effect does that. Check the map's "
              "[signals] units, scales and signs against the log (degrees declared as rad, a "
              "current declared as a torque, a reversed axis) before reading anything else here.")

def _param_table(stage, unc: dict | None = None) -> dict:
    out = {pp.name: {"value": float(v), "unit": pp.unit, "free": i in stage.free}
           for i, (pp, v) in enumerate(zip(stage.model.parameters, stage.p))}
    for n in (unc or {}).get("names", []):
        out[n].update(std=unc["std"][n], rel_std=unc["rel_std"][n], flags=list(unc["flags"][n]))
        if n in unc.get("prior", {}):
            out[n]["prior"] = dict(unc["prior"][n])
    return out


def build_report(plant, data, cmap, prep, loop, summary, source, params=None) -> dict:
    start, base, fin = summary["start"], summary["baseline"], summary["final"]
    eq = fin.eq
    sig_units = dict(zip(eq.signals, eq.signal_units))
    diag = summary["diagnostics"]
    # unexplained: structure the diagnostics see, or a residual that is not small against the
    # measured quantity (the model leaves more than ~6 % of its variance: RMS ratio > 0.25)
    meas = eq.measured_rms(fin.p, summary["mask"])
    ratio = {s: (fin.holdout_rms[s] / meas[s]) if meas[s] > 0 else 0.0 for s in eq.signals}
    large = [s for s in eq.signals if ratio[s] > UNEXPLAINED_RATIO]
    implausible = {s: ratio[s] for s in eq.signals if ratio[s] > IMPLAUSIBLE_RATIO}
    # against the model that predicts nothing (no fitted parameter in it: uncertainty.py)
    null = summary["null_holdout_rms"]
    null_ratio = {s: (fin.holdout_rms[s] / null[s]) if null[s] > 0 else 0.0 for s in eq.signals}
    no_skill = [s for s in eq.signals if null_ratio[s] > unc_mod.NULL_RATIO_MAX]
    unc = summary["uncertainty"]["final"]
    flagged = {n: [f for f in fl if f in ("at_bound", "unidentifiable", "prior_conflict")]
               for n, fl in unc["flags"].items()}
    flagged = {n: f for n, f in flagged.items() if f}
    # a residual large against the measured quantity is reported (``large``) but does not by
    # itself make a fit unexplained: at a noise floor (a small torque measured with the drive's
    # noise) the true model leaves a large ratio too; what is missing shows as structure
    refused = [f"{r['effect']}@{r['where']}" for r in summary.get("refused", [])]
    # a refusal makes the fit unexplained when it is against the final model: in the loop's last
    # round (the one that found nothing more to add); an earlier round's refusal was against a model
    # that still lacked an effect added since, and the last round tested its best candidates again
    last = len(summary["steps"]) + 1
    refused_final = [f"{r['effect']}@{r['where']}" for r in summary.get("refused", []) if r.get("round") == last]
    unexplained = (any(d["structured"] for d in diag.values()) or bool(no_skill) or bool(flagged)
                   or bool(refused_final))
    effects_tested = sorted({c.effect for c in loop.candidates})
    notes = list(summary["notes"])
    notes += [
        f"Preprocessing: Hampel despiking (|x - median| > {prep.settings['spike_sigma']} x 1.4826 MAD "
        f"over {2 * prep.settings['spike_halfwidth'] + 1} samples and > 3 quantisation steps; replaced by "
        f"the median); spikes replaced per signal: {prep.spikes}.",
        "Sample timing: " + (
            "every signal is taken as sampled at its time stamps (a column the rig holds between "
            "samples, such as a command applied until the next one, would lag the states by half a "
            "sample: the map marks such a column hold = \"zoh\")" if not any(s.hold == "zoh" for s in cmap.signals)
            else "held (zero-order hold) columns moved to the middle of their hold intervals: "
            + ", ".join(s.signal for s in cmap.signals if s.hold == "zoh")
            + "; the others taken at their time stamps") + ".",
        f"Resampled to a uniform grid, dt = {prep.dt:.6g} s, by linear interpolation; Savitzky-Golay "
        f"smoothing and derivatives (order {prep.polyorder}, window {prep.window} samples = "
        f"{prep.window * prep.dt:.4g} s) applied identically to every signal.",
        "Filter window: " + _window_note(prep.window_choice, prep.dt),
        f"Formulation: equation error on the plant's own ode (see m03_plant.ident.fit); states from "
        f"data: " + ", ".join(f"{k} <- {v.kind}{' ' + v.source if v.source else ''}"
                              for k, v in eq.sources.items()) + ".",
        f"Residuals evaluated every {eq.stride} grid samples ({eq.t_eval.size} samples; internal states "
        f"integrated every {eq.zstride}), "
        f"{eq.edge} samples dropped at each end (filter edges).",
        "Held-out data: 10 contiguous time blocks, blocks 2, 5, 8 held out (30 %), the rest fitted.",
        "Fit: scipy.optimize.least_squares (trf, soft_l1 loss, f_scale 1) on residuals divided by "
        "their robust scale (1.4826 MAD, fixed after the baseline fit): "
        + ", ".join(f"{s} {v:.4g} {sig_units[s]}" for s, v in zip(eq.signals, summary["scale"])) + ".",
        "Score: " + SCORE_DOC + ".",
    ]
    if eq.torque_map_skipped:
        notes.append(f"The torque input(s) {', '.join(eq.torque_map_skipped)} reach the acceleration "
                     "rows only through the model's states (B = d(acceleration)/d(torque input) is "
                     "structurally singular, e.g. through the MIT law's t_ff filter): the residuals "
                     "stay in the acceleration rows' units.")
    if eq.W is not None:
        notes.append("Acceleration residuals are mapped to the torque inputs' units by -B^-1, "
                     "B = d(acceleration)/d(torque input) of the baseline model at its start "
                     "parameters (the same map for every candidate): residual = torque the model "
                     "needs minus torque applied.")
    untested = {s: d["whiteness"]["note"] for s, d in diag.items() if not d["whiteness"]["tested"]}
    if untested:
        notes.append("Residual whiteness (Ljung-Box) gives no verdict for "
                     + "; ".join(f"{s}: {n}" for s, n in untested.items())
                     + ". Their 'structured' verdict rests on the binned curves alone; a longer log "
                       "(or a shorter [filter] window_s) gives the test enough samples.")
    if large:
        notes.append(f"Held-out residual large against the measured quantity for {', '.join(large)} "
                     f"(RMS ratio > {UNEXPLAINED_RATIO}): the model leaves a large share of it, structure "
                     "or noise (the diagnostics tell which).")
    if implausible:    # first: it makes the rest of the report moot
        notes.insert(0, implausible_note(implausible))
    notes.append("Parameter uncertainty: Newey-West sandwich covariance on the training samples (scores "
                 f"correlated up to 3 x the residual's autocorrelation time, {unc['tau_samples']:.3g} evaluated "
                 "samples); a free "
                 f"parameter is flagged at_bound within {unc_mod.BOUND_TOL:g} of its span from a bound, "
                 f"unidentifiable when its standard deviation exceeds {unc_mod.REL_STD_MAX:g} x its value "
                 "or it lies on a singular direction; a flagged fit is never called explained.")
    if summary.get("prior"):
        notes.append("Priors (map [fit.prior]): Gaussian (log-normal for log_std) on the named parameters, "
                     "used by the fits (MAP: the prior's residuals sqrt(kappa)*(value - prior)/std appended, "
                     f"kappa = {summary['prior']['weight']:.3g}, the data-only baseline residual's "
                     "autocorrelation time in evaluated samples); never in the held-out error. Reported per "
                     "parameter: prior, posterior and their std, the data's own std, the prior's share "
                     "1 - var_post/var_data and z = (posterior - prior)/prior std; and the prior-data "
                     "conflict test: the final fit refitted with that parameter's own prior dropped (the other "
                     "declarations kept), z_data = (data-only value - prior)/sqrt(its std^2 + prior std^2) "
                     "(on the logarithm for log_std; 0 where the data leave it free). "
                     f"|z| or |z_data| > {prior_mod.CONFLICT_Z:g} flags prior_conflict (the data contradict what "
                     "was declared); a candidate carrying a prior is also fitted with the data alone for its "
                     "parameters, and when that fit pays on held-out data and conflicts it is never added.")
    # why the fit is not called explained, each reason once: the notes and report.md's headline
    # give the same list (a flagged parameter is no structure in the residual)
    because = []
    if unexplained:
        if no_skill:
            because.append(f"held-out residual not below {unc_mod.NULL_RATIO_MAX:g} x that of the "
                           f"model predicting nothing for {', '.join(no_skill)}")
        if flagged:
            because.append("parameters " + ", ".join(f"{n} ({', '.join(f)})" for n, f in flagged.items()))
        if refused_final:
            because.append("candidates that pay against the final model but contradict their declared "
                           "priors: " + ", ".join(refused_final))
        if any(d["structured"] for d in diag.values()):
            because.append("structure remains in " + ", ".join(s for s, d in diag.items() if d["structured"])
                           + " (see diagnostics)")
        notes.append("Not explained by the model and the library's effects: " + "; ".join(because))
    tested = []
    for t in summary["tested"]:
        tested.append({k: v for k, v in t.items()})
    rep = {
        "plant": plant,
        "data": data,
        "columns": cmap.path,
        "params": params,
        "complete": True,
        "signals": sig_units,
        "units": {"rms": sig_units, "holdout_rms": sig_units,
                  "parameters": {pp.name: pp.unit for pp in fin.model.parameters},
                  "score": SCORE_DOC, "time": "s"},
        "preprocessing": {"dt": prep.dt, "n_samples": int(prep.t.size), "duration": float(prep.t[-1]),
                          "savgol_window": prep.window, "savgol_polyorder": prep.polyorder,
                          "spikes_replaced": prep.spikes, "settings": prep.settings,
                          "window_choice": prep.window_choice,
                          "residual_stride": eq.stride},
        "holdout": {"scheme": "10 time blocks, blocks 2,5,8 held out",
                    "n_eval_fit": int((~summary["mask"]).sum()), "n_eval_holdout": int(summary["mask"].sum())},
        "state_sources": {k: {"kind": v.kind, "source": v.source} for k, v in eq.sources.items()},
        "start": {"rms": start.rms, "holdout_rms": start.holdout_rms},
        "baseline": {"rms": base.rms, "holdout_rms": base.holdout_rms,
                     "parameters": _param_table(base, summary["uncertainty"]["baseline"]),
                     "correlation": summary["uncertainty"]["baseline"]["correlation"],
                     "effects": [list(e) for e in base.effects], "fit": _jsonable(base.info)},
        "steps": summary["steps"],
        "prior": summary.get("prior"),
        "final": {"rms": fin.rms, "holdout_rms": fin.holdout_rms, "parameters": _param_table(fin, unc),
                  "correlation": unc["correlation"], "parameter_flags": flagged,
                  "effects": [list(e) for e in fin.effects], "fit": _jsonable(fin.info),
                  "holdout_rms_change": {s: (fin.holdout_rms[s] / base.holdout_rms[s] - 1.0)
                                         if base.holdout_rms[s] > 0 else 0.0 for s in fin.holdout_rms}},
        "effects_tested": effects_tested,
        "candidates": tested,
        "diagnostics": {s: {"best_regressor": d["best_regressor"], "best_r2": d["best_r2"],
                            "best_r2_adjusted": d["best_r2_adjusted"], "best_r2_p": d["best_r2_p"],
                            "n_eff": d["n_eff"], "filter_bias_share": d["filter_bias_share"],
                            "structured": d["structured"], "ljung_box_p": d["whiteness"]["p"],
                            "ljung_box_tested": d["whiteness"]["tested"],
                            "ljung_box_n": d["whiteness"]["n"],
                            "acf": d["whiteness"]["acf"],
                            "r2_vs": {k: v["r2"] for k, v in d["vs"].items()},
                            "lag_peak_s": {k: v["lag_s"] for k, v in d["lag"].items()},
                            "lag_peak_corr": {k: v["corr"] for k, v in d["lag"].items()}}
                        for s, d in diag.items()},
        "unexplained": bool(unexplained),
        "unexplained_because": because,
        "refused_prior_conflict": refused,
        "refused_prior_conflict_final": refused_final,
        "residual_to_measured_rms": ratio,
        "null_holdout_rms": null,
        "holdout_to_null_rms": null_ratio,
        "notes": notes,
        "implausible_error": implausible,
        # why the loop ended: "nothing_pays" (the rule) or "max_steps" (the cap; more
        # effects might still pay)
        "stopped": summary.get("stopped", ""),
        "max_steps": loop.max_steps,
    }
    return _jsonable(rep)


def _window_note(ch: dict, dt: float) -> str:
    """Why the Savitzky-Golay window is what it is (preprocess.choose_window), in one sentence."""
    if "signals" not in ch:
        return ch.get("rule", "") + "."
    parts = [f"{k}: derivative {v['derivative']}, noise sigma {v['noise_sigma']:.3g}, mean square of its "
             f"{v['bias_derivative']}th derivative {v['bias_derivative_ms']:.3g} (pilot window "
             f"{v['pilot_window']} samples), alone best at {v['best_window_s']:.4g} s "
             f"(predicted relative RMS error {v['predicted_rel_rms']:.3g})" for k, v in ch["signals"].items()]
    return (f"{ch['window_s']:.4g} s chosen from the data ({ch['rule']}; candidates "
            f"{ch['candidates_s'][0]:.3g}..{ch['candidates_s'][-1]:.3g} s; [filter] window_s overrides): "
            + "; ".join(parts) + ".")


def _jsonable(o):
    if isinstance(o, dict):
        return {str(k): _jsonable(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_jsonable(v) for v in o]
    if isinstance(o, (np.floating, float)):
        v = float(o)
        return v if math.isfinite(v) else None
    if isinstance(o, (np.integer,)):
        return int(o)
    if isinstance(o, np.bool_):
        return bool(o)
    return o


def write_outputs(folder: Path, rep: dict, summary, loop, prep, figures: bool = True) -> None:
    folder = Path(folder)
    figs = _figures(folder, summary, loop, prep) if figures else []
    rep["figures"] = figs
    (folder / "report.json").write_text(json.dumps(rep, indent=2))
    (folder / "report.md").write_text(markdown(rep))


def _fmt(v, unit=""):
    if v is None:
        return "–"
    return f"{v:.4g}{(' ' + unit) if unit else ''}"


def markdown(rep: dict) -> str:
    su = rep["signals"]
    L = [f"# Residual loop: {rep['plant']} on `{Path(rep['data']).name}`", ""]
    L += [f"Log `{rep['data']}`, map `{rep['columns']}`" + (f", parameters `{rep['params']}`" if rep['params'] else "")
          + f". {rep['preprocessing']['n_samples']} samples at dt = {rep['preprocessing']['dt']:.4g} s "
          f"({rep['preprocessing']['duration']:.3g} s).", ""]
    L += ["## Held-out error before and after", "",
          "| signal | unit | nominal model | declared model fitted | final | change |", "|---|---|---|---|---|---|"]
    for s in su:
        b = rep["baseline"]["holdout_rms"][s]
        f = rep["final"]["holdout_rms"][s]
        L.append(f"| {s} | {su[s]} | {_fmt(rep['start']['holdout_rms'][s])} | {_fmt(b)} | {_fmt(f)} | "
                 f"{(f / b - 1) * 100:+.1f} % |" if b else f"| {s} | {su[s]} | – | – | – | – |")
    L.append("")
    L += ["## Effects added", ""]
    if not rep["steps"]:
        L.append("None paid for itself: no effect of the library lowers the held-out error enough for "
                 "its parameters (score rule below).")
    for k, st in enumerate(rep["steps"], 1):
        rp = f" (replacing {', '.join('@'.join(r) for r in st['replaces'])})" if st.get("replaces") else ""
        L.append(f"{k}. **{st['effect']}** at `{st['where']}`{rp}: score {st['score']:.1f}, test p "
                 f"{st.get('p_adjusted', float('nan')):.3g} (Bonferroni-adjusted); held-out RMS "
                 + ", ".join(f"{s} {_fmt(v, su[s])}" for s, v in st["holdout_rms"].items())
                 + "; parameters " + ", ".join(f"`{n}` = {_fmt(v, rep['units']['parameters'].get(n, ''))}"
                                               for n, v in st["parameters"].items()))
    L.append("")
    if rep.get("stopped") == "max_steps":
        L.append(f"**The loop stopped at its cap** (max_steps = {rep['max_steps']}), not because nothing paid: "
                 f"the last round's best effect still paid, and whether more would pay was not tested. "
                 f"Rerun with a higher `[fit] max_steps` / `--max-steps`.")
    else:
        L.append("The loop stopped because no remaining candidate paid for itself.")
    L.append("")
    L.append(f"Unexplained: **yes** ({'; '.join(rep['unexplained_because'])})." if rep["unexplained"]
             else "Unexplained: **no**.")
    L.append("")
    L += ["## Fitted parameters (final model, free ones)", "",
          "| parameter | value | std | unit | flags |", "|---|---|---|---|---|"]
    for n, row in rep["final"]["parameters"].items():
        if row.get("free"):
            std = row.get("std")
            std = "-" if std is None else (f"{std:.3g}" if math.isfinite(std) else "inf")
            L.append(f"| {n} | {row['value']:.6g} | {std} | {row['unit']} | "
                     f"{', '.join(row.get('flags', [])) or '-'} |")
    L.append("")
    pri = [(n, row["prior"], "prior_conflict" in row.get("flags", []))
           for n, row in rep["final"]["parameters"].items() if row.get("prior")]
    if pri:
        L += ["## Declared priors (final model)", "",
              "| parameter | prior | prior std | posterior | posterior std | data's own std | prior's share | z "
              "| without its prior (± std) | z prior vs data | source |",
              "|---|---|---|---|---|---|---|---|---|---|---|"]
        for n, q, conflict in pri:
            ds = f"{q['data_std']:.3g}" if math.isfinite(q["data_std"]) else "inf"
            psd = f"{q['std']:.3g}" if "std" in q else f"×/÷ e^{q['log_std']:.3g}"
            if "data_only" in q:
                dsd = q["data_only_std"]
                wo = f"{q['data_only']:.6g} ± {dsd:.3g}" if math.isfinite(dsd) else f"{q['data_only']:.6g} ± inf"
                zd = f"{q['z_data']:+.2f}"
            else:
                wo, zd = "-", "-"
            L.append(f"| {n} | {q['value']:.6g} | {psd} | {q['posterior']:.6g} | {q['posterior_std']:.3g} | "
                     f"{ds} | {q['share']:.2f} | {q['z']:+.2f} | {wo} | {zd}{' **conflict**' if conflict else ''} | "
                     f"{q.get('source') or '-'} |")
        L.append("")
    L.append("Held-out RMS against the model that predicts nothing (no fitted parameter in it): "
             + ", ".join(f"{s} {rep['final']['holdout_rms'][s]:.4g} / {rep['null_holdout_rms'][s]:.4g}"
                         for s in su) + ".")
    L.append("")
    ref = rep.get("reference")
    if ref:
        L += ["## Against the published model", "", f"Source: {ref['source']}", "",
              f"Published law: `{ref['law']}`", ""]
        if ref["parameters"]:
            L += ["| quantity | unit | published | this fit | relative difference | verdict |",
                  "|---|---|---|---|---|---|"]
            for r in ref["parameters"]:
                verdict = "–" if "agree" not in r else ("agrees" if r["agree"] else "**disagrees**")
                L.append(f"| {r['name']} | {r['unit']} | {_fmt(r['published'])} | {_fmt(r.get('ours'))} | "
                         f"{_fmt(100 * r['rel_diff']) + ' %' if 'rel_diff' in r else '–'} | {verdict} |")
            L.append("")
            L.append(f"`this fit` is computed from our fitted parameters by: "
                     + "; ".join(f"{r['name']} = `{r['ours_expr']}`" for r in ref["parameters"] if r["ours_expr"]))
            L.append("")
        if "model_holdout_rms" in ref:
            L.append("The published model with its published parameters on the same held-out data: "
                     + ", ".join(f"{s} {_fmt(v, su.get(s, ''))}" for s, v in ref["model_holdout_rms"].items())
                     + " (ours, final: " + ", ".join(f"{s} {_fmt(v, su[s])}" for s, v in rep["final"]["holdout_rms"].items())
                     + ").")
            L.append("")
        for n in ref.get("notes", []):
            L.append(f"- {n}")
        L.append("")
    L += ["## Final parameters", "", "| parameter | value | unit | fitted |", "|---|---|---|---|"]
    for n, e in rep["final"]["parameters"].items():
        L.append(f"| `{n}` | {_fmt(e['value'])} | {e['unit']} | {'yes' if e['free'] else ''} |")
    L.append("")
    L += ["## Candidates scored", "", "| round | effect | where | score | best held-out gain |", "|---|---|---|---|---|"]
    for c in rep["candidates"]:
        if "error" in c:
            L.append(f"| {c['round']} | {c['effect']} | {c['where']} | failed: {c['error']} | |")
        else:
            L.append(f"| {c['round']} | {c['effect']} | {c['where']} | {c['score']:.1f} | {100 * c['max_gain']:.1f} % |")
    L.append("")
    L += ["## Diagnostics of the final held-out residual", ""]
    for s, d in rep["diagnostics"].items():
        r2 = ", ".join(f"{k} {v:.2f}" for k, v in d["r2_vs"].items())
        lag = ", ".join(f"{k} {1000 * v:.0f} ms (r = {d['lag_peak_corr'][k]:.2f})" for k, v in d["lag_peak_s"].items())
        L.append(f"- `{s}`: variance explained by binned means vs {r2}; cross-correlation peaks: {lag}; "
                 + (f"Ljung-Box p = {d['ljung_box_p']:.3g} (decimated to one sample per filter window, "
                    f"{d['ljung_box_n']} samples); " if d["ljung_box_tested"] else
                    f"Ljung-Box: no verdict ({d['ljung_box_n']} decimated samples, fewer than "
                    f"{3 * diag_mod.LB_LAGS}); ")
                 + 
                 f"{'structured' if d['structured'] else 'no clear structure'}.")
    L.append("")
    L += ["## Method", ""] + [f"- {n}" for n in rep["notes"]] + [""]
    if rep.get("figures"):
        L += ["## Figures", ""] + [f"![{f}]({f})" for f in rep["figures"]] + [""]
    return "\n".join(L)


def _figures(folder: Path, summary, loop, prep) -> list[str]:
    # the object-oriented API without pyplot: no GUI backend machinery (pyplot's import alone
    # took ~0.9 s of the benchmark), figures rendered by Agg on savefig
    from matplotlib.figure import Figure

    def subplots(nrows, ncols, figsize):
        fig = Figure(figsize=figsize)
        return fig, fig.subplots(nrows, ncols, squeeze=False)

    base, fin = summary["baseline"], summary["final"]
    mask = summary["mask"]
    eq = fin.eq
    rb = base.eq.residuals(base.p)
    rf = eq.residuals(fin.p)
    t = eq.t_eval
    names = []
    ns = len(eq.signals)
    fig, axs = subplots(ns, 1, (10, 2.6 * ns))
    for i, s in enumerate(eq.signals):
        ax = axs[i, 0]
        ax.plot(t, rb[i], lw=0.6, label="declared model (fitted)")
        ax.plot(t, rf[i], lw=0.6, label="final model")
        ax.fill_between(t, 0, 1, where=mask, color="0.85", alpha=0.5, transform=ax.get_xaxis_transform(),
                        label="held out")
        ax.set_ylabel(f"{s} [{eq.signal_units[i]}]")
        ax.legend(loc="upper right", fontsize=7)
    axs[-1, 0].set_xlabel("time [s]")
    fig.suptitle("residuals")
    fig.subplots_adjust(hspace=0.45, wspace=0.3)
    fig.savefig(folder / "residuals_time.png", dpi=90)
    names.append("residuals_time.png")

    regs = loop._regressors(eq)
    # figure columns: the states reconstructed from data (positions, rates); all regressors are in
    # the json diagnostics
    keys = [k for k in regs if k in eq.known_states(fin.p)][:6] or list(regs)[:6]
    fig, axs = subplots(ns, len(keys), (3.2 * len(keys), 2.6 * ns))
    from .diagnostics import binned

    for i, s in enumerate(eq.signals):
        for j, k in enumerate(keys):
            ax = axs[i, j]
            x = regs[k][mask]
            ax.plot(x, rb[i, mask], ",", alpha=0.3, color="C0")
            ax.plot(x, rf[i, mask], ",", alpha=0.3, color="C1")
            for r, c, lab in ((rb, "C0", "declared"), (rf, "C1", "final")):
                bb = binned(r[i, mask], x)
                ax.plot(bb["centres"], bb["means"], "-o", ms=3, color=c, label=f"{lab} (r2 {bb['r2']:.2f})")
            ax.set_xlabel(k, fontsize=8)
            if j == 0:
                ax.set_ylabel(s, fontsize=8)
            ax.legend(fontsize=6)
    fig.suptitle("held-out residual vs measured signals (binned means)")
    fig.subplots_adjust(hspace=0.45, wspace=0.3)
    fig.savefig(folder / "residuals_vs_signals.png", dpi=80)
    names.append("residuals_vs_signals.png")

    from .diagnostics import ljung_box, xcorr_peak

    fig, axs = subplots(ns, 2, (10, 2.6 * ns))
    dte = prep.dt * eq.stride
    runs = _runs(mask)
    a, b = max(runs, key=lambda ab: ab[1] - ab[0])
    for i, s in enumerate(eq.signals):
        for k in keys:
            xc = xcorr_peak(rf[i, a:b], regs[k][a:b], dte)
            axs[i, 0].plot(np.array(xc["lags_s"]) * 1000, xc["corrs"], label=k)
        axs[i, 0].set_xlabel("lag [ms]")
        axs[i, 0].set_ylabel(f"xcorr {s}", fontsize=8)
        axs[i, 0].legend(fontsize=6)
        dec = max(1, int(round(prep.window / eq.stride)))
        for r, lab in ((rb, "declared"), (rf, "final")):
            lb = ljung_box(np.concatenate([r[i, a2:b2][::dec] for a2, b2 in runs]))
            if not lb["acf"]:
                continue
            axs[i, 1].stem(np.arange(1, len(lb["acf"]) + 1) + (0.15 if lab == "final" else 0), lb["acf"],
                           linefmt="C1-" if lab == "final" else "C0-", label=f"{lab} (LB p={lb['p']:.2g})")
        axs[i, 1].set_xlabel("lag [filter windows]")
        axs[i, 1].set_ylabel("autocorrelation", fontsize=8)
        if axs[i, 1].get_legend_handles_labels()[0]:
            axs[i, 1].legend(fontsize=6)
    fig.subplots_adjust(hspace=0.45, wspace=0.3)
    fig.savefig(folder / "residual_lags.png", dpi=80)
    names.append("residual_lags.png")

    rounds = sorted({c["round"] for c in summary["tested"] if "score" in c})
    if rounds:
        fig, axs = subplots(len(rounds), 1, (10, 2.8 * len(rounds)))
        for k, r in enumerate(rounds):
            cs = [c for c in summary["tested"] if c["round"] == r and "score" in c]
            lab = [f"{c['effect']}@{c['where']}" for c in cs]
            sc = [max(c["score"], -1e4) for c in cs]
            ax = axs[k, 0]
            ax.barh(lab, sc, color=["C2" if loop_mod.Loop.pays(c) else "C7" for c in cs])
            ax.set_title(f"round {r}: held-out BIC score (ranks; green: the decision test pays, "
                         f"p <= {loop_mod.ALPHA} after Bonferroni)", fontsize=9)
            ax.tick_params(labelsize=7)
        fig.subplots_adjust(hspace=0.45, wspace=0.3)
        fig.savefig(folder / "candidate_scores.png", dpi=80)
        names.append("candidate_scores.png")
    return names


def _runs(mask):
    m = np.concatenate([[False], mask, [False]]).astype(int)
    d = np.diff(m)
    return list(zip(np.flatnonzero(d == 1), np.flatnonzero(d == -1)))
