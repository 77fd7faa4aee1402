"""``m03 report RUNS_DIR --out DIR``: the reproduction report of the paper's Section 5 from
co-simulation run folders (markdown + PNG + claims.json).

It reads run folders only — ``summary.json``, ``signals.npy`` + ``signals.columns.json`` (or
``signals.csv``), the controller's ``controller.csv`` and ``controller.csv.summary.json`` — found
anywhere below RUNS_DIR (``m03 sweep``'s ``OUT/runs/<name>/`` included). It imports neither the
bus nor the nodes nor the plant: numpy, matplotlib and the standard library.

Runs are recognised by what they record, not by their folder names:
- the controller and its gains from the controller's summary (``controller``: name, gain_k,
  gain_d; older logs: the ``--controller/--gain-k/--gain-d`` of the command in ``summary.json``),
  the task from its ``task``;
- the payload from the run's parameters (``start.payload_mass`` of ``m03 sweep``'s
  ``sweep_run.json`` or ``m03_ctrl.experiments.run``'s ``experiment.json``), else from the FMU's
  ``mass.total`` against the lightest squat run.
Squat cases: Case 1 = paper_pd K 2 D 2, Case 2 = paper_pd 1/1, Case 3 = virtual_leg 2/2,
Case 4 = virtual_leg 1/1 (Sec. 5). Walking runs: controller task ``walk``; their claims use the
FMU's joint angles against the controller log's ``<joint>.q_ref``, the FMU's ``com.dx`` against
the desired COM velocity at each step's end: the DCM plan's ``dx_com_ref`` at the last tick of
each ``step`` of the walking controller's own log ``controller.walk.csv`` (or, from another
controller, ``walk.vx_des`` / ``walk.step`` columns of ``controller.csv``); without them the
velocity claim is reported as not assessable.

Every claim of Section 5 gets a verdict (``agrees`` / ``partly`` / ``disagrees`` / ``not
assessed``) with the numbers behind it and the criterion used, written into the report.
"""
from __future__ import annotations

import argparse
import csv
import json
import math
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

CASES = {("paper_pd", 2.0, 2.0): 1, ("paper_pd", 1.0, 1.0): 2,
         ("virtual_leg", 2.0, 2.0): 3, ("virtual_leg", 1.0, 1.0): 4}
CASE_TEXT = {1: "Case 1: PD (eqs. 1-2), K_k = 2, D_k = 2", 2: "Case 2: PD, K_k = 1, D_k = 1",
             3: "Case 3: virtual leg (eq. 22), K_l = 2, D_l = 2",
             4: "Case 4: virtual leg, K_l = 1, D_l = 1"}
KNEES = ("knee_l", "knee_r")

# the criteria of the verdicts (stated in the report)
PAYLOAD_SMALL = 0.30        # payload changes the knee error RMS by at most 30 % in every case
CONVERGED_RAD = math.radians(1.0)   # |final knee error| below 1 degree ...
SETTLED_RAD = 0.002         # ... and its spread over the final 0.5 s below 2 mrad
FINAL_WINDOW = 0.5          # s before the end of the controller's run
BOUNDED_GROWTH = 1.5        # walking: max |error| in the last third <= 1.5 x the first third's
VEL_TOL = 0.05              # walking: |v_com - v_des| at step ends within 0.05 m/s


class ReportError(ValueError):
    """Bad input to the report (no run folders, unreadable RUNS_DIR): one line."""


# --------------------------------------------------------------------------------------------
# reading run folders
# --------------------------------------------------------------------------------------------

@dataclass
class Run:
    name: str
    path: Path
    summary: dict
    signals: dict | None = None            # name -> array (time first)
    log: dict | None = None                # controller.csv: name -> array (strings for mode/event)
    ctrl: dict = field(default_factory=dict)   # controller.csv.summary.json
    problems: list = field(default_factory=list)
    controller: str | None = None
    gain_k: float | None = None
    gain_d: float | None = None
    task: str | None = None
    mass: float | None = None
    payload: float | None = None
    case: int | None = None
    metrics: dict = field(default_factory=dict)


def find_runs(root: Path) -> list[Path]:
    root = Path(root)
    if not root.is_dir():
        raise ReportError(f"{root}: not a folder of run folders")
    # a run folder: summary.json beside what a run records (a sweep's own top-level files are not)
    found = sorted({p.parent for p in root.glob("**/summary.json")
                    if len(p.relative_to(root).parts) <= 4
                    and any((p.parent / f).exists() for f in ("signals.columns.json", "signals.csv",
                                                               "controller.csv", "sweep_run.json",
                                                               "experiment.json"))})
    if not found:
        raise ReportError(f"{root}: no run folder (a folder with summary.json) below it")
    return found


def _read_signals(path: Path) -> dict:
    cols_f, npy = path / "signals.columns.json", path / "signals.npy"
    if cols_f.exists() and npy.exists():
        cols = json.loads(cols_f.read_text())
        data = np.load(npy)
        return {c: data[:, i] for i, c in enumerate(cols)}
    csv_f = path / "signals.csv"
    if csv_f.exists():
        with open(csv_f, newline="") as f:
            r = csv.reader(f)
            cols = next(r)
            data = np.array([[float(x) for x in row] for row in r if row])
        return {c: data[:, i] for i, c in enumerate(cols)}
    raise FileNotFoundError("no signals.npy/signals.columns.json or signals.csv")


def _read_log(path: Path) -> dict:
    with open(path, newline="") as f:
        r = csv.reader(f)
        cols = next(r)
        rows = [row for row in r if len(row) == len(cols)]     # a torn last row is skipped
    out = {}
    for i, c in enumerate(cols):
        vals = [row[i] for row in rows]
        try:
            out[c] = np.array([float(v) if v != "" else np.nan for v in vals])
        except ValueError:                                      # a text column (mode, phase…)
            out[c] = np.array(vals, dtype=object)
    return out


def _arg(cmd: list, flag: str):
    """The value after the last ``flag`` in a command list."""
    idx = [i for i, c in enumerate(cmd) if c == flag]
    return cmd[idx[-1] + 1] if idx and idx[-1] + 1 < len(cmd) else None


def load_run(path: Path, root: Path) -> Run:
    path = Path(path)
    try:
        summary = json.loads((path / "summary.json").read_text())
    except (OSError, ValueError) as exc:
        run = Run(str(path.relative_to(root)) if path != root else path.name, path, {})
        run.problems.append(f"summary.json: {exc}")
        return run
    rel = str(path.relative_to(root))
    run = Run(path.name if rel == "." else rel, path, summary)
    try:
        run.signals = _read_signals(path)
    except (OSError, ValueError) as exc:
        run.problems.append(f"signals: {exc}")
    log_f = path / "controller.csv"
    if log_f.exists():
        try:
            run.log = _read_log(log_f)
        except (OSError, ValueError, StopIteration) as exc:
            run.problems.append(f"controller.csv: {exc}")
    else:
        run.problems.append("no controller.csv")
    cs = path / "controller.csv.summary.json"
    if cs.exists():
        try:
            run.ctrl = json.loads(cs.read_text())
        except (OSError, ValueError) as exc:
            run.problems.append(f"controller summary: {exc}")
    c = run.ctrl.get("controller") or {}
    cmd = ((summary.get("participants") or {}).get("controller") or {}).get("command") or []
    run.controller = c.get("name") or _arg(cmd, "--controller") or ("pd" if cmd else None)
    for attr, key, flag in (("gain_k", "gain_k", "--gain-k"), ("gain_d", "gain_d", "--gain-d")):
        v = c.get(key)
        if v is None:
            v = _arg(cmd, flag)
        setattr(run, attr, None if v is None else float(v))
    run.task = run.ctrl.get("task") or _arg(cmd, "--task")
    if run.signals is not None and "mass.total" in run.signals:
        run.mass = float(run.signals["mass.total"][0])
    for marker in (path / "sweep_run.json", path / "experiment.json"):
        if not marker.exists():
            continue
        try:
            params = json.loads(marker.read_text()).get("params", {})
            if "start.payload_mass" in params:
                v = params["start.payload_mass"]
                run.payload = float(v["value"] if isinstance(v, dict) else v)
        except (OSError, ValueError, TypeError):
            pass
    run.case = CASES.get((run.controller, run.gain_k, run.gain_d)) if run.task in (None, "squat") else None
    return run


# --------------------------------------------------------------------------------------------
# per-run metrics
# --------------------------------------------------------------------------------------------

def zoh(t_src: np.ndarray, x: np.ndarray, t: np.ndarray) -> np.ndarray:
    """``x`` sampled at ``t_src`` (a command held until the next one) read at times ``t``;
    NaN before the first sample."""
    i = np.searchsorted(t_src, t, side="right") - 1
    out = x[np.clip(i, 0, None)].astype(float)
    out[i < 0] = np.nan
    return out


def _rms(x) -> float:
    x = np.asarray(x, float)
    x = x[np.isfinite(x)]
    return float(np.sqrt(np.mean(x ** 2))) if x.size else math.nan


def _maxabs(x) -> float:
    x = np.asarray(x, float)
    x = x[np.isfinite(x)]
    return float(np.max(np.abs(x))) if x.size else math.nan


def knee_series(run: Run, knee: str) -> dict:
    """Time series of one knee on the FMU's time grid, within the controller's run:
    target j_kt (the log's q_ref, linearly between ticks), true joint angle (FMU ``q_joint``), e_k1 true (FMU
    ``cable.elastic_error``), e_k2 = j_kt - m/3 (motor angle of the FMU), and on the controller's
    ticks e_k1_est against the FMU's e_k1 when the reply was made (t - age) and against the
    encoder's (q_motor - enc)."""
    s, g = run.signals, run.log
    t_log = g["t"]
    mode = g.get("mode")
    run_rows = np.ones(len(t_log), bool) if mode is None else (mode == "run")
    t_log, q_ref = t_log[run_rows], g[f"{knee}.q_ref"][run_rows]
    ts = s["time"]
    inside = (ts >= t_log[0]) & (ts <= t_log[-1] + 1e-9)
    ts = ts[inside]
    # the target is a smooth plan sampled each tick: read it between ticks by linear
    # interpolation (a hold would add a sawtooth of velocity x period to every error)
    j_t = np.interp(ts, t_log, q_ref)
    j = s[f"{knee}.q_joint"][inside]
    ratio = 3.0
    motor = s[f"{knee}.q"][inside]
    out = {"t": ts, "j_t": j_t, "j": j, "err": j_t - j,
           "e_k1": s[f"{knee}.cable.elastic_error"][inside], "e_k2": j_t - motor / ratio,
           "t_end": float(t_log[-1])}
    est_col = f"{knee}.e_k1_est"
    if est_col in g and np.isfinite(g[est_col][run_rows]).any():
        est = g[est_col][run_rows]
        age = g[f"{knee}.age"][run_rows]
        age = np.where(np.isfinite(age), age, 0.0)
        out["t_tick"] = t_log
        out["e_k1_est"] = est
        out["e_k1_true_at_reply"] = np.interp(t_log - age, s["time"], s[f"{knee}.cable.elastic_error"])
        enc = f"enc.{knee}"
        if enc in g:
            out["e_k1_encoder"] = g[f"{knee}.q_motor"][run_rows] - g[enc][run_rows]
    return out


def squat_metrics(run: Run) -> dict:
    m = {}
    per = []
    for knee in KNEES:
        if run.signals is None or run.log is None or f"{knee}.q_joint" not in run.signals \
                or f"{knee}.q_ref" not in run.log:
            continue
        k = knee_series(run, knee)
        fin = k["t"] >= k["t_end"] - FINAL_WINDOW
        d = {"err_rms": _rms(k["err"]), "err_max": _maxabs(k["err"]),
             "e_k1_rms": _rms(k["e_k1"]), "e_k2_rms": _rms(k["e_k2"]),
             "final_err": float(np.nanmean(k["err"][fin])) if fin.any() else math.nan,
             "final_spread": float(np.nanstd(k["err"][fin])) if fin.any() else math.nan}
        if "e_k1_est" in k:
            diff = k["e_k1_est"] - k["e_k1_true_at_reply"]
            d["est_err_rms"] = _rms(diff)
            d["est_err_max"] = _maxabs(diff)
            d["est_rel"] = d["est_err_rms"] / _rms(k["e_k1_true_at_reply"])
            if "e_k1_encoder" in k:
                d["est_vs_encoder_rms"] = _rms(k["e_k1_est"] - k["e_k1_encoder"])
        per.append(d)
    if not per:
        return m
    for key in per[0]:
        vals = [d[key] for d in per if key in d]
        if key in ("err_max", "est_err_max"):
            m[key] = max(vals)
        elif key == "final_err":
            m[key] = max(vals, key=abs)
        else:
            m[key] = float(np.mean(vals))          # the two knees' mean
    s = run.signals
    if "base.pitch" in s:
        m["pitch_dev_max"] = _maxabs(s["base.pitch"] - s["base.pitch"][0])
    feet = [c for c in s if c.startswith("foot_") and c.endswith(".fn")]
    if feet:
        m["foot_fn_min"] = float(min(np.min(s[c][s["time"] > 0.05]) for c in feet))
    if "base.z" in s:
        m["base_z_min"] = float(np.min(s["base.z"]))
    cu = run.ctrl.get("compute_us") or {}
    m["compute_us_mean"], m["compute_us_p99"] = cu.get("mean"), cu.get("p99")
    return m


def walk_metrics(run: Run) -> dict:
    s, g = run.signals, run.log
    if s is None or g is None:
        return {}
    t_log = g["t"]
    ts = s["time"]
    inside = (ts >= t_log[0]) & (ts <= t_log[-1])
    m = {"duration_s": float(t_log[-1] - t_log[0])}
    errs = []
    for c in g:
        if c.endswith(".q_ref"):
            j = c[:-6]
            true = s.get(f"{j}.q_joint", s.get(f"{j}.q") if j.startswith("hip") else None)
            if true is None:
                continue
            errs.append(np.abs(zoh(t_log, g[c], ts[inside]) - true[inside]))
    if errs:
        e = np.nanmax(np.vstack(errs), axis=0)
        n = len(e)
        m["leg_err_max"] = float(np.nanmax(e))
        m["leg_err_first_third"] = float(np.nanmax(e[: n // 3]))
        m["leg_err_last_third"] = float(np.nanmax(e[2 * n // 3:]))
    if "base.z" in s:
        m["base_z_min"] = float(np.min(s["base.z"][inside]))
    walk_f = run.path / "controller.walk.csv"           # the walking controller's own log
    w = None
    if walk_f.exists():
        try:
            w = _read_log(walk_f)
        except (OSError, ValueError, StopIteration) as exc:
            run.problems.append(f"controller.walk.csv: {exc}")
    if w is not None and "step" in w and "dx_com_ref" in w and "com.dx" in s:
        # desired at a step's end = the DCM plan's COM velocity there (the LIPM's velocity is
        # not constant within a step; its mean over a step is the commanded v_des)
        step = np.asarray(w["step"], dtype=float)
        ends = np.nonzero(np.diff(step) > 0)[0]          # last tick of each step
        ends = ends[step[ends] >= 0]                      # not the settle/ready phases
        vdes = np.asarray(w["dx_com_ref"], dtype=float)[ends]
        vcom = np.interp(np.asarray(w["t"], dtype=float)[ends], ts, s["com.dx"])
        m["steps"] = int(len(ends))
        m["vel_err_at_step_end"] = [float(x) for x in (vcom - vdes)]
        m["vel_err_max"] = _maxabs(vcom - vdes)
    elif "walk.vx_des" in g and "walk.step" in g and "com.dx" in s:
        step = g["walk.step"]
        ends = np.nonzero(np.diff(step) > 0)[0]          # last tick of each step
        vdes = g["walk.vx_des"][ends]
        vcom = np.interp(t_log[ends], ts, s["com.dx"])
        m["steps"] = int(len(ends))
        m["vel_err_at_step_end"] = [float(x) for x in (vcom - vdes)]
        m["vel_err_max"] = _maxabs(vcom - vdes)
    return m


# --------------------------------------------------------------------------------------------
# claims
# --------------------------------------------------------------------------------------------

def _verdict(flags: list[bool]) -> str:
    if not flags:
        return "not assessed"
    if all(flags):
        return "agrees"
    return "partly" if any(flags) else "disagrees"


def _fmt(x, unit="rad") -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "n/a"
    return f"{x:.3g} {unit}".strip()


def squat_table(runs: list[Run]) -> dict:
    """{(case, loaded): Run} of the squat runs (the first run of each cell)."""
    cells = {}
    for r in runs:
        if r.case is not None and r.metrics:
            cells.setdefault((r.case, bool(r.payload and r.payload > 0.5)), r)
    return cells


def claims(runs: list[Run]) -> list[dict]:
    cells = squat_table(runs)
    out = []
    loads = (False, True)

    def lbl(loaded):
        return "with the payload" if loaded else "without payload"

    # 1. correction reduces knee error
    flags, lines = [], []
    for base, corr in ((1, 3), (2, 4)):
        for ld in loads:
            a, b = cells.get((base, ld)), cells.get((corr, ld))
            if a is None or b is None:
                continue
            ea, eb = a.metrics["err_rms"], b.metrics["err_rms"]
            flags.append(eb < ea)
            lines.append(f"Case {corr} vs Case {base} {lbl(ld)}: knee error RMS {_fmt(eb)} vs "
                         f"{_fmt(ea)} ({(eb / ea - 1) * 100:+.0f} %); e_k1 RMS "
                         f"{_fmt(b.metrics['e_k1_rms'])} vs {_fmt(a.metrics['e_k1_rms'])}, e_k2 "
                         f"RMS {_fmt(b.metrics['e_k2_rms'])} vs {_fmt(a.metrics['e_k2_rms'])}; "
                         f"max {_fmt(b.metrics['err_max'])} vs {_fmt(a.metrics['err_max'])}")
    d1 = [(cells[(c, ld)].metrics["e_k1_rms"] / cells[(b, ld)].metrics["e_k1_rms"] - 1,
           cells[(c, ld)].metrics["e_k2_rms"] / cells[(b, ld)].metrics["e_k2_rms"] - 1)
          for b, c in ((1, 3), (2, 4)) for ld in loads if (b, ld) in cells and (c, ld) in cells]
    note1 = ""
    if d1:
        note1 = (f"Where the change is: e_k1 (cable stretch) {np.mean([x[0] for x in d1]) * 100:+.1f} % "
                 f"on average, e_k2 (motor execution) {np.mean([x[1] for x in d1]) * 100:+.1f} %. The "
                 "stretch is set by the load the strands carry, whatever the law; the laws differ in "
                 "their stiffness, and the virtual leg's K_l W^2 grows as the knee bends (its unit is "
                 "set so both laws are equal at the ready pose: m03_ctrl/README.md).")
    out.append({"claim": "The joint-angle correction (virtual leg, eq. 22) reduces the knee errors "
                         "e_k1, e_k2 (Fig. 8).",
                "criterion": "knee error RMS (FMU joint angle against the target, both knees, over "
                             "the controller's run) lower with the correction at the same K, D and load",
                "verdict": _verdict(flags), "evidence": lines, "note": note1})
    # 2. payload has a small effect
    flags, lines = [], []
    for case in (1, 2, 3, 4):
        a, b = cells.get((case, False)), cells.get((case, True))
        if a is None or b is None:
            continue
        rel = b.metrics["err_rms"] / a.metrics["err_rms"] - 1
        flags.append(abs(rel) <= PAYLOAD_SMALL)
        lines.append(f"Case {case}: knee error RMS {_fmt(a.metrics['err_rms'])} without, "
                     f"{_fmt(b.metrics['err_rms'])} with the {b.payload:g} kg payload "
                     f"({rel * 100:+.0f} %); e_k1 RMS {_fmt(a.metrics['e_k1_rms'])} -> "
                     f"{_fmt(b.metrics['e_k1_rms'])}")
    out.append({"claim": "The extra load has a relatively small effect on the knee errors (Fig. 8).",
                "criterion": f"the payload changes the knee error RMS by at most "
                             f"{PAYLOAD_SMALL * 100:.0f} % in every case",
                "verdict": _verdict(flags), "evidence": lines})
    # 3. the estimator fits better at small gains
    flags, lines = [], []
    for big, small in ((1, 2), (3, 4)):
        for ld in loads:
            a, b = cells.get((big, ld)), cells.get((small, ld))
            if a is None or b is None or "est_err_rms" not in a.metrics or "est_err_rms" not in b.metrics:
                continue
            flags.append(b.metrics["est_err_rms"] < a.metrics["est_err_rms"])
            lines.append(f"Case {small} (gains 1) vs Case {big} (gains 2) {lbl(ld)}: e_k1 "
                         f"estimate error RMS {_fmt(b.metrics['est_err_rms'])} vs "
                         f"{_fmt(a.metrics['est_err_rms'])} (relative to e_k1's RMS "
                         f"{b.metrics['est_rel'] * 100:.1f} % vs {a.metrics['est_rel'] * 100:.1f} %); "
                         f"against the encoder's m/3 - j {_fmt(b.metrics.get('est_vs_encoder_rms'))} "
                         f"vs {_fmt(a.metrics.get('est_vs_encoder_rms'))}")
    enc = [(cells[(s_, ld)].metrics.get("est_vs_encoder_rms"), cells[(b_, ld)].metrics.get("est_vs_encoder_rms"))
           for b_, s_ in ((1, 2), (3, 4)) for ld in loads if (b_, ld) in cells and (s_, ld) in cells]
    enc = [e for e in enc if e[0] is not None and e[1] is not None]
    note3 = ""
    if enc:
        better = sum(a < b for a, b in enc)
        note3 = (f"Against the joint encoder (m/3 - encoder, the paper's measurement) the estimate is "
                 f"better at small gains in {better} of {len(enc)} pairs; that comparison is dominated by "
                 "the encoder frame's and the motor reply's different sample instants during motion "
                 "(the reply is most of a period old, the encoder frame about 1.5 ms) and by both "
                 "sensors' quantisation, not by the estimator. Hooke's law leaves "
                 "out the strands' damping and the pulley's inertia, which carry more of the torque "
                 "when larger gains make larger torque steps at each 200 Hz command.")
    out.append({"claim": "The error estimator (Sec. 3) fits the real knee error better with small "
                         "PD parameters than with large ones (Fig. 9).",
                "criterion": "RMS of e_k1 estimated (Hooke's law on the motor's reported torque) "
                             "minus the FMU's true cable stretch at the reply's time lower at "
                             "gains 1 than at gains 2",
                "verdict": _verdict(flags), "evidence": lines, "note": note3})
    # 4. knee angles converge in all cases
    flags, lines = [], []
    for (case, ld), r in sorted(cells.items()):
        fe, sp = r.metrics["final_err"], r.metrics["final_spread"]
        ok = abs(fe) < CONVERGED_RAD and sp < SETTLED_RAD
        flags.append(ok)
        lines.append(f"Case {case} {lbl(ld)}: final knee error {_fmt(fe)} "
                     f"({math.degrees(fe):.2f} deg), spread {_fmt(sp)} over the last "
                     f"{FINAL_WINDOW:g} s; max during the squat {_fmt(r.metrics['err_max'])}")
    missed = [r for (case, ld), r in cells.items()
              if not (abs(r.metrics["final_err"]) < CONVERGED_RAD and r.metrics["final_spread"] < SETTLED_RAD)]
    note4 = ""
    if missed and all(r.metrics["final_spread"] < SETTLED_RAD for r in missed):
        note4 = ("The runs that miss do settle, to a steady offset: the error that makes the knee's "
                 "stiffness carry the load, since neither eq. (2) nor eq. (22) has integral action or "
                 "a gravity feed-forward; it is larger at the small gains and with the payload.")
    out.append({"claim": "The knee angles converge to their targets in all cases (Figs. 10-11).",
                "criterion": f"|mean knee error| over the final {FINAL_WINDOW:g} s below 1 deg "
                             f"and its standard deviation below {SETTLED_RAD * 1e3:g} mrad",
                "verdict": _verdict(flags), "evidence": lines, "note": note4})
    for c in out:
        if not c["evidence"]:
            c["evidence"] = ["the runs given hold no pair of squat runs for this comparison "
                             "(the table below lists what was found)"]
    # 5., 6. walking
    walks = [r for r in runs if r.task == "walk" and r.metrics]
    if not walks:
        for text in ("The leg position errors (leg vs virtual leg) stay within a small range and "
                     "do not diverge (Fig. 12).",
                     "The COM velocity reaches the desired value at the end of each step (Fig. 13a)."):
            out.append({"claim": text, "criterion": "", "verdict": "not assessed",
                        "evidence": ["no walking run folder (controller task 'walk') in the runs "
                                     "given: the walking experiments are not part of this report"]})
    else:
        flags, lines = [], []
        for r in walks:
            m = r.metrics
            if "leg_err_max" not in m:
                continue
            ok = m["leg_err_last_third"] <= BOUNDED_GROWTH * m["leg_err_first_third"]
            flags.append(ok)
            lines.append(f"{r.name}: max joint error {_fmt(m['leg_err_max'])}, first third "
                         f"{_fmt(m['leg_err_first_third'])}, last third {_fmt(m['leg_err_last_third'])}"
                         f"; lowest base height {_fmt(m.get('base_z_min'), 'm')}")
        out.append({"claim": "The leg position errors stay within a small range and do not diverge "
                             "(Fig. 12).",
                    "criterion": f"max joint error in the last third of the run at most "
                                 f"{BOUNDED_GROWTH:g} x that of the first third",
                    "verdict": _verdict(flags), "evidence": lines})
        flags, lines = [], []
        for r in walks:
            m = r.metrics
            if "vel_err_max" not in m:
                lines.append(f"{r.name}: the controller log has no walk.vx_des / walk.step "
                             "columns: not assessable")
                continue
            flags.append(m["vel_err_max"] <= VEL_TOL)
            lines.append(f"{r.name}: {m['steps']} steps, |v_com - v_des| at step ends max "
                         f"{_fmt(m['vel_err_max'], 'm/s')}")
        out.append({"claim": "The COM velocity reaches the desired value at the end of each step "
                             "(Fig. 13a).",
                    "criterion": f"|COM velocity - desired| at every step's end within {VEL_TOL:g} m/s",
                    "verdict": _verdict(flags), "evidence": lines})
    return out


# --------------------------------------------------------------------------------------------
# figures and the report
# --------------------------------------------------------------------------------------------

def _legend(axes) -> None:
    for ax in axes.flat:
        if ax.lines:
            ax.legend(fontsize=8)
            return


def _save_panel_figure(plt, fig, axes, title: str, out: Path, name: str) -> str:
    """A 2 x 4 panel figure finished the one way all of the report's are: legend, title,
    margins, written at 80 dpi, closed; returns its file name."""
    _legend(axes)
    fig.suptitle(title)
    fig.subplots_adjust(left=0.06, right=0.98, bottom=0.1, top=0.88, wspace=0.08, hspace=0.25)
    fig.savefig(out / name, dpi=80)
    plt.close(fig)
    return name


def _figures(cells: dict, out: Path) -> list[str]:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    files = []
    if not cells:
        return files
    series = {key: knee_series(r, "knee_l") for key, r in cells.items()}
    # Fig. 8: e_k1, e_k2 per case and load
    fig, axes = plt.subplots(2, 4, figsize=(16, 6.5), sharex=True, sharey=True, squeeze=False)
    for (case, ld), k in series.items():
        ax = axes[int(ld)][case - 1]
        ax.plot(k["t"], k["e_k1"], label="e_k1 (cable, FMU)")
        ax.plot(k["t"], k["e_k2"], label="e_k2 (motor execution)")
        ax.set_title(f"Case {case} {'with' if ld else 'without'} payload", fontsize=9)
        ax.grid(alpha=0.3)
    for ax in axes[:, 0]:
        ax.set_ylabel("knee_l error (rad)")
    for ax in axes[-1]:
        ax.set_xlabel("t (s)")
    files.append(_save_panel_figure(
        plt, fig, axes, "Fig. 8: knee errors during the squat (e_k1 elastic, e_k2 motor execution)",
        out, "fig8_knee_errors.png"))
    # Fig. 9: estimate vs real
    fig, axes = plt.subplots(2, 4, figsize=(16, 6.5), sharex=True, sharey=True, squeeze=False)
    for (case, ld), k in series.items():
        ax = axes[int(ld)][case - 1]
        if "e_k1_est" in k:
            ax.plot(k["t_tick"], k["e_k1_est"], "r-", label="e_k1* estimated")
            ax.plot(k["t_tick"], k["e_k1_true_at_reply"], "b--", label="e_k1 real (FMU)")
            if "e_k1_encoder" in k:
                ax.plot(k["t_tick"], k["e_k1_encoder"], "g:", lw=0.8, label="m/3 - encoder")
        ax.set_title(f"Case {case} {'with' if ld else 'without'} payload", fontsize=9)
        ax.grid(alpha=0.3)
    for ax in axes[:, 0]:
        ax.set_ylabel("knee_l e_k1 (rad)")
    files.append(_save_panel_figure(plt, fig, axes, "Fig. 9: estimated vs real knee elastic error",
                                    out, "fig9_estimate.png"))
    # Figs. 10-11: knee tracking
    for ld, name, num in ((False, "fig10_knee_tracking.png", 10), (True, "fig11_knee_tracking_payload.png", 11)):
        keys = [key for key in series if key[1] == ld]
        if not keys:
            continue
        fig, axes = plt.subplots(1, 4, figsize=(16, 3.6), sharey=True, squeeze=False)
        for key in keys:
            k = series[key]
            ax = axes[0][key[0] - 1]
            ax.plot(k["t"], k["j_t"], "b-", label="j_kt target")
            ax.plot(k["t"], k["j"], "r--", label="j_k (FMU)")
            ax.set_title(f"Case {key[0]}", fontsize=9)
            ax.set_xlabel("t (s)")
            ax.grid(alpha=0.3)
        axes[0][0].set_ylabel("knee_l angle (rad)")
        files.append(_save_panel_figure(
            plt, fig, axes, f"Fig. {num}: knee positions {'with' if ld else 'without'} the extra load",
            out, name))
    return files


def build_report(runs_dir: Path, out: Path, figures: bool = True) -> dict:
    runs_dir, out = Path(runs_dir), Path(out)
    runs = [load_run(p, runs_dir) for p in find_runs(runs_dir)]
    squat = [r for r in runs if r.task in (None, "squat") and r.signals is not None and r.log is not None]
    masses = [r.mass for r in squat if r.mass is not None]
    base_mass = min(masses) if masses else None
    for r in runs:
        if r.payload is None and r.mass is not None and base_mass is not None:
            r.payload = round(r.mass - base_mass, 3)
        try:
            if r.task == "walk":
                r.metrics = walk_metrics(r)
            elif r in squat:
                r.metrics = squat_metrics(r)
        except (KeyError, ValueError, IndexError) as exc:
            r.problems.append(f"metrics: {type(exc).__name__}: {exc}")
    cl = claims(runs)
    out.mkdir(parents=True, exist_ok=True)
    cells = squat_table(runs)
    files = _figures(cells, out) if figures else []
    result = {"runs_dir": str(runs_dir), "claims": cl,
              "runs": [{"name": r.name, "controller": r.controller, "gain_k": r.gain_k,
                        "gain_d": r.gain_d, "task": r.task, "payload_kg": r.payload,
                        "case": r.case, "status": r.summary.get("status"),
                        "metrics": r.metrics, "problems": r.problems} for r in runs],
              "figures": files}
    (out / "claims.json").write_text(json.dumps(result, indent=1, default=float))
    (out / "report.md").write_text(_markdown(result, runs, cells))
    return result


def _markdown(result: dict, runs: list[Run], cells: dict) -> str:
    L = ["# M03 co-simulation: reproduction of the paper's Section 5", "",
         f"Run folders read from `{result['runs_dir']}` ({len(runs)} runs). Paper: Tang et al., "
         "*Mathematics* 2024, 12, 559. The co-simulation: the M03 plant FMU behind six emulated "
         "AK80-9 motors, joint encoders and the IMU on the lockstep CAN bus, the controller "
         "(`m03_ctrl`) in its own process; the knee truth is the FMU's joint angle and cable stretch.",
         "", "## Claims", ""]
    for c in result["claims"]:
        L += [f"### {c['claim']}", "", f"**Verdict: {c['verdict']}.**"
              + (f" Criterion: {c['criterion']}." if c["criterion"] else ""), ""]
        L += [f"- {e}" for e in c["evidence"]] + [""]
        if c.get("note"):
            L += [c["note"], ""]
    L += ["## Runs", "",
          "| run | case | controller | K | D | payload kg | status | knee err RMS | max | e_k1 RMS "
          "| e_k2 RMS | est. err RMS | final err | pitch dev max | min foot fn N | compute µs mean/p99 |",
          "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in runs:
        m = r.metrics

        def f(k, scale=1.0, fmt="{:.3g}"):
            v = m.get(k)
            return fmt.format(v * scale) if isinstance(v, (int, float)) and math.isfinite(v) else ""
        L.append(f"| {r.name} | {r.case or ''} | {r.controller or ''} | {r.gain_k if r.gain_k is not None else ''} "
                 f"| {r.gain_d if r.gain_d is not None else ''} | {r.payload if r.payload is not None else ''} "
                 f"| {r.summary.get('status', '?')} | {f('err_rms')} | {f('err_max')} | {f('e_k1_rms')} "
                 f"| {f('e_k2_rms')} | {f('est_err_rms')} | {f('final_err')} | {f('pitch_dev_max')} "
                 f"| {f('foot_fn_min', fmt='{:.1f}')} | {f('compute_us_mean', fmt='{:.0f}')}/{f('compute_us_p99', fmt='{:.0f}')} |")
    probs = [(r.name, p) for r in runs for p in r.problems]
    if probs:
        L += ["", "Problems reading runs:", ""] + [f"- {n}: {p}" for n, p in probs]
    missing = [f"Case {c} {'with' if ld else 'without'} payload" for c in (1, 2, 3, 4)
               for ld in (False, True) if (c, ld) not in cells]
    if missing:
        L += ["", "Squat cells without a run: " + ", ".join(missing) + "."]
    L += ["", "Errors in rad at the joint; the knee figures show knee_l, the tables the mean of "
          "both knees (maxima: the larger). e_k2 = j_kt - m/3 (the joint target minus the motor-"
          "side joint angle), so e_k1 + e_k2 = j_kt - j.", ""]
    if result["figures"]:
        L += ["## Figures", ""] + [f"![{f}]({f})" for f in result["figures"]] + [""]
    return "\n".join(L)


def main(argv: list[str] | None = None) -> int:
    """``m03 report``: the paper's Section 5 claims checked against run folders (markdown, PNG, JSON).

    Exit status 0 written, 2 bad input (no run folder, unreadable RUNS_DIR)."""
    ap = argparse.ArgumentParser(prog="m03 report", description=__doc__.split("\n\n")[0])
    ap.add_argument("runs_dir", type=Path, help="a folder of run folders (m03 cosim / m03 sweep)")
    ap.add_argument("--out", type=Path, required=True, help="report folder (report.md, PNGs, claims.json)")
    ap.add_argument("--no-figures", action="store_true")
    a = ap.parse_args(argv)
    try:
        res = build_report(a.runs_dir, a.out, figures=not a.no_figures)
    except ReportError as exc:
        print(f"m03 report: {exc}", file=sys.stderr)
        return 2
    for c in res["claims"]:
        print(f"{c['verdict']:>12}: {c['claim']}")
    print(f"report: {a.out / 'report.md'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
