"""``m03 demo``: open-loop simulation of the plant FMU with fmpy — the M03 biped standing, then
a squat and back up, driven only through the motors' MIT setpoint inputs (smooth ``p_des``
trajectories with fixed gains); the joint bench when the M03 FMU is absent.

Writes to ``--out``: ``signals.csv`` (every output, every 1 ms), ``summary.json`` and PNG figures
(joint angles, the paper's knee error decomposition e_k1/e_k2, cable tensions, contact forces).

The squat is specified in joint space (hip +d, knee -2d, ankle +d keeps the torso upright and
the feet flat) and mapped to motor angles through the cable transmission parameters the FMU
itself reports (``knee_cable_ratio``, ``ankle_cable_ratio``, ``ankle_knee_coupling``): motor =
ratio * joint for the knee, ratio * (ankle + coupling * knee) for the ankle — the routing the
plant model documents (m03_plant/models/m03.py).
"""
from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np

from .hold import HOLD_GAINS  # the hold gains (also in the FMUs' start values)

DT = 1e-3


def motors_of(input_names) -> list[str]:
    """Motor prefixes that have the full MIT input set, in the FMU's order."""
    keys = ("p_des", "v_des", "kp", "kd", "tau_ff", "enable")
    names = set(input_names)
    out = []
    for n in input_names:
        m = n.rsplit(".", 1)[0]
        if m not in out and all(f"{m}.{k}" in names for k in keys):
            out.append(m)
    return out


def _joint_kind(motor: str) -> str:
    return next((k for k in HOLD_GAINS if motor.startswith(k)), "knee")


def smooth_step(t, t0, t1):
    """0 before t0, 1 after t1, a C1 cosine blend in between."""
    s = np.clip((np.asarray(t, float) - t0) / (t1 - t0), 0.0, 1.0)
    return 0.5 - 0.5 * np.cos(math.pi * s)


def squat_profile(t, depth=0.25, t_stand=1.0, t_down=1.5, t_hold=0.5, t_up=1.5):
    """Squat depth d(t) (rad of hip flexion): 0 while standing, down, hold, up, 0 again."""
    t1 = t_stand + t_down
    t2 = t1 + t_hold
    return depth * (smooth_step(t, t_stand, t1) - smooth_step(t, t2, t2 + t_up))


def setpoint_inputs(slave_get, input_names, params: dict, t: np.ndarray, squat=True) -> dict:
    """Input time series {name: array over t}: every motor enabled with HOLD_GAINS and p_des
    = its initial angle (``slave_get(name)`` reads the FMU after initialisation) plus, for M03,
    the squat mapped to motor angles."""
    series = {}
    depth = squat_profile(t) if squat else np.zeros_like(t)
    for m in motors_of(input_names):
        kind = _joint_kind(m)
        kp, kd = HOLD_GAINS[kind]
        q0 = slave_get(f"{m}.q")
        side = m.rsplit("_", 1)[-1] if "_" in m else ""
        if kind == "hip":
            delta = depth
        elif kind == "knee":
            delta = params.get("knee_cable_ratio", 3.0) * (-2 * depth)
        else:
            delta = params.get("ankle_cable_ratio", 3.0) * (
                depth + params.get("ankle_knee_coupling", 0.0) * (-2 * depth))
        if not side:   # the joint bench: a slow swing of its one joint instead of a squat
            delta = params.get("knee_cable_ratio", 3.0) * (-2 * depth)
        series[f"{m}.p_des"] = q0 + delta
        series[f"{m}.v_des"] = np.gradient(q0 + delta, t)
        series[f"{m}.kp"] = np.full_like(t, kp)
        series[f"{m}.kd"] = np.full_like(t, kd)
        series[f"{m}.tau_ff"] = np.zeros_like(t)
        series[f"{m}.enable"] = np.ones_like(t)
    return series


def run(fmu: Path, t_end: float = 5.0) -> tuple[dict[str, np.ndarray], dict]:
    """Simulates ``fmu`` with fmpy's low-level API at DT; returns (signals by name incl. the
    inputs applied and "time", parameter values by name)."""
    from fmpy import extract, read_model_description
    from fmpy.fmi2 import FMU2Slave
    from fmpy.fmi3 import FMU3Slave

    md = read_model_description(str(fmu))
    vr = {v.name: v.valueReference for v in md.modelVariables}
    inputs = [v.name for v in md.modelVariables if v.causality == "input"]
    outputs = [v.name for v in md.modelVariables if v.causality == "output"]
    params = [v.name for v in md.modelVariables if v.causality == "parameter"]
    unzip = extract(str(fmu))
    v3 = md.fmiVersion.startswith("3")
    cls = FMU3Slave if v3 else FMU2Slave
    s = cls(guid=md.guid, unzipDirectory=unzip, modelIdentifier=md.coSimulation.modelIdentifier,
            instanceName="m03_demo")
    s.instantiate()
    get = s.getFloat64 if v3 else s.getReal
    put = s.setFloat64 if v3 else s.setReal
    if v3:
        s.enterInitializationMode(startTime=0.0, stopTime=t_end)
    else:
        s.setupExperiment(startTime=0.0, stopTime=t_end)
        s.enterInitializationMode()
    s.exitInitializationMode()
    pvals = dict(zip(params, get([vr[p] for p in params])))
    t = np.arange(int(round(t_end / DT)) + 1) * DT
    u = setpoint_inputs(lambda n: get([vr[n]])[0], inputs, pvals, t)
    in_names = list(u)
    boolean = {v.name for v in md.modelVariables if v.type == "Boolean"}   # the motors' enable
    real_idx = [i for i, n in enumerate(in_names) if n not in boolean]
    bool_idx = [i for i, n in enumerate(in_names) if n in boolean]
    real_vrs = [vr[in_names[i]] for i in real_idx]
    bool_vrs = [vr[in_names[i]] for i in bool_idx]
    U = np.array([u[n] for n in in_names]).T
    out_vrs = [vr[n] for n in outputs]
    Y = np.empty((len(t), len(outputs)))
    for k, tk in enumerate(t):
        put(real_vrs, list(U[k, real_idx]))
        if bool_vrs:
            s.setBoolean(bool_vrs, [bool(x > 0.5) for x in U[k, bool_idx]])
        Y[k] = get(out_vrs)
        if k + 1 < len(t):
            s.doStep(currentCommunicationPoint=tk, communicationStepSize=DT)
    s.terminate()
    s.freeInstance()
    signals = {"time": t}
    signals.update({n: Y[:, i] for i, n in enumerate(outputs)})
    signals.update({n: U[:, i] for i, n in enumerate(in_names)})
    return signals, pvals


def knee_error_decomposition(signals: dict, pvals: dict) -> dict[str, np.ndarray]:
    """The paper's knee errors for each leg: e_k1 = m_kc/r - j_kc (cable elasticity),
    e_k2 = (m_kt - m_kc)/r (motor execution), r the knee cable ratio (3 in the paper)."""
    r = pvals.get("knee_cable_ratio", 3.0)
    out = {}
    for m in [k[:-len(".q_joint")] for k in signals if k.endswith(".q_joint")]:
        if not m.startswith("knee"):
            continue
        out[f"{m}.e_k1"] = signals[f"{m}.q"] / r - signals[f"{m}.q_joint"]
        out[f"{m}.e_k2"] = (signals[f"{m}.p_des"] - signals[f"{m}.q"]) / r
    return out


def write_results(signals: dict, pvals: dict, out: Path, fmu: Path) -> dict:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out.mkdir(parents=True, exist_ok=True)
    errors = knee_error_decomposition(signals, pvals)
    allsig = {**signals, **errors}
    names = list(allsig)
    data = np.column_stack([allsig[n] for n in names])
    np.savetxt(out / "signals.csv", data, delimiter=",", header=",".join(names), comments="",
               fmt="%.10g")
    t = signals["time"]

    def plot(fname, title, keys, ylabel):
        keys = [k for k in keys if k in allsig]
        if not keys:
            return None
        fig, ax = plt.subplots(figsize=(9, 4.5))
        for k in keys:
            ax.plot(t, allsig[k], label=k)
        ax.set_xlabel("time [s]")
        ax.set_ylabel(ylabel)
        ax.set_title(title)
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=7, ncol=2)
        fig.tight_layout()
        fig.savefig(out / fname, dpi=110)
        plt.close(fig)
        return fname

    figs = [
        plot("joint_angles.png", "Joint angles (absolute encoders) and hip motor angles",
             [k for k in allsig if k.endswith(".q_joint")] +
             [k for k in allsig if k.startswith("hip") and k.endswith(".q")], "rad"),
        plot("knee_errors.png", "Knee error decomposition: e_k1 elastic, e_k2 motor execution",
             list(errors), "rad"),
        plot("cable_tensions.png", "Cable strand tensions",
             [k for k in allsig if ".cable.tension" in k], "N"),
        plot("contact_forces.png", "Ground contact forces (normal fn, tangential ft)",
             [k for k in allsig if k.startswith("foot") and (k.endswith(".fn") or k.endswith(".ft"))],
             "N"),
        plot("base.png", "Base (torso+hip) height and pitch",
             ["base.z", "base.pitch", "com.z"], "m / rad"),
    ]
    summary = {
        "fmu": str(fmu),
        "duration_s": float(t[-1]),
        "communication_step_s": DT,
        "samples": int(len(t)),
        "finite": bool(np.all(np.isfinite(data))),
        "figures": [f for f in figs if f],
        "signals": {n: {"min": float(np.min(v)), "max": float(np.max(v)), "final": float(v[-1])}
                    for n, v in allsig.items() if n != "time" and not n.endswith(
                        (".v_des", ".kp", ".kd", ".tau_ff", ".enable"))},
    }
    if "base.z" in signals:
        summary["standing_at_end"] = bool(signals["base.z"][-1] > 0.8 * signals["base.z"][0])
    (out / "summary.json").write_text(json.dumps(summary, indent=1))
    return summary


def main(argv: list[str]) -> int:
    """``m03 demo``: the plant FMU alone, open loop (setpoint trajectories straight into the FMU, no bus)."""
    ap = argparse.ArgumentParser(prog="m03 demo", description=__doc__.split("\n\n")[0])
    ap.add_argument("--fmu-dir", type=Path, required=True, help="folder with the built FMUs")
    ap.add_argument("--out", type=Path, required=True, help="results folder")
    ap.add_argument("--fmi", type=int, choices=(2, 3), default=3)
    ap.add_argument("--t-end", type=float, default=5.0)
    a = ap.parse_args(argv)
    candidates = [a.fmu_dir / f"{m}_fmi{a.fmi}.fmu" for m in ("m03", "joint_bench")]
    fmu = next((c for c in candidates if c.is_file()), None)
    if fmu is None:
        print(f"m03 demo: none of {', '.join(map(str, candidates))} exists; run "
              f"`m03 build-fmu --out {a.fmu_dir}` (or `make fmu`) first", file=sys.stderr)
        return 1
    signals, pvals = run(fmu, a.t_end)
    summary = write_results(signals, pvals, a.out, fmu)
    print(f"m03 demo: simulated {fmu.name} for {a.t_end:g} s; wrote {a.out}/signals.csv, "
          f"summary.json, {', '.join(summary['figures'])}")
    if not summary["finite"]:
        print("m03 demo: the simulation produced non-finite values", file=sys.stderr)
        return 1
    return 0
