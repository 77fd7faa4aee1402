"""Walking analysis of a co-simulation run folder (read only): the paper's Figures 12-13 and the
numbers behind the walking claims of Sec. 5.

    from m03_ctrl.walk_report import walking_claims
    claims = walking_claims("results/walk_fwd")          # dict; figures written into the folder
    python -m m03_ctrl.walk_report RUN [RUN ...]          # the same, JSON on stdout

Reads ``signals.npy`` + ``signals.columns.json`` (the FMU's truth: contacts, COM, base),
``controller.csv`` (the controller's per-tick log: joint references, encoders) and
``controller.walk.csv`` (the walking controller's log: phase, steps, LIPM reference, estimates).
Never imported by the controller process (it uses numpy and matplotlib).

What is measured:
- steps from the FMU's foot contacts: a touchdown is a foot's normal force (heel + toe) rising
  above ``TOUCH_N`` after at least ``AIR_S`` below ``AIR_N``; a fall is any fall contact point
  (knees, pelvis, torso corners) loaded, or the base below ``FALL_Z`` or pitched past ``FALL_PITCH``;
- the COM velocity (FMU ``com.dx``) at each step's end (the controller's touchdown ticks) against
  the LIPM reference's velocity there (the desired velocity at the end of the step) and the
  step's mean velocity (COM displacement / step time) against the commanded v_des;
- Figure 12: the leg vs virtual-leg error per leg, l_v - l'_v = 2 l (cos(j_kt/2) - cos(j_kc/2))
  (eqs. 11-12; target knee from the controller's reference, current knee from the joint encoder);
- Figure 13b: target and actual ankle positions relative to the hip (target: forward kinematics
  of the reference joint angles; actual: the FMU's heel/toe contact points and base).
The paper's lateral walking (v_y = 0.05 m/s) is outside this sagittal model: reported as such.
"""
from __future__ import annotations

import csv
import json
import math
import sys
from pathlib import Path

TOUCH_N, AIR_N, AIR_S = 20.0, 1.0, 0.05
FALL_Z, FALL_PITCH = 0.40, 0.5
FALL_POINTS = ("shank_l.knee.fn", "shank_r.knee.fn", "torso.pelvis_front.fn",
               "torso.pelvis_back.fn", "torso.top_front.fn", "torso.top_back.fn")


def _signals(run: Path):
    import numpy as np
    cols = json.loads((run / "signals.columns.json").read_text())
    data = np.load(run / "signals.npy")
    return {c: data[:, i] for i, c in enumerate(cols)}


def _csv(path: Path):
    import numpy as np
    with open(path, newline="") as f:
        rows = list(csv.reader(f))
    head, body = rows[0], rows[1:]
    out = {}
    for i, h in enumerate(head):
        col = [r[i] if i < len(r) else "" for r in body]
        try:
            out[h] = np.array([float(x) if x != "" else math.nan for x in col])
        except ValueError:
            out[h] = col
    return out


def touchdowns(sig: dict, side: str):
    """Times the FMU's foot ``side`` lands (normal force rising above TOUCH_N after AIR_S in the air)."""
    import numpy as np
    t = sig["time"]
    fn = sig[f"foot_{side}.heel.fn"] + sig[f"foot_{side}.toe.fn"]
    out, air_since = [], None
    for i in range(len(t)):
        if fn[i] < AIR_N:
            if air_since is None:
                air_since = t[i]
        elif fn[i] > TOUCH_N:
            if air_since is not None and t[i] - air_since >= AIR_S:
                out.append(float(t[i]))
            air_since = None
    return np.array(out)


def walking_claims(run_dir, figures: bool = True) -> dict:
    """The walking numbers of one run folder (and its PNGs, written into it)."""
    import numpy as np
    from .kinematics import fk_leg
    from .walking import load_walk_config
    run = Path(run_dir)
    sig = _signals(run)
    ctl = _csv(run / "controller.csv")
    wlk = _csv(run / "controller.walk.csv")
    n = min(len(ctl["t"]), len(wlk["t"]))
    t_bus = ctl["t"][:n]                              # the walking log's rows are the same ticks
    wcfg = load_walk_config()
    geo, T = wcfg.geo, wcfg.gait["t_ds"] + wcfg.gait["t_ss"]
    ts = sig["time"]

    def at(name, times):
        return np.interp(times, ts, sig[name])

    # steps and falls from the FMU's contacts
    td = {s: touchdowns(sig, s) for s in "lr"}
    fall_f = max(float(np.max(sig[p])) for p in FALL_POINTS)
    z, pitch = sig["base.z"], sig["base.pitch"]
    fell_idx = np.flatnonzero((z < FALL_Z) | (np.abs(pitch) > FALL_PITCH))
    fell = bool(fall_f > 1.0 or len(fell_idx))
    # step ends = the controller's touchdown ticks
    done = np.asarray(wlk["steps_done"][:n])
    ends = np.flatnonzero(np.diff(done) > 0) + 1
    t_end = t_bus[ends]
    v_des = np.asarray(wlk["v_des"][:n])[ends - 1]
    v_ref_end = np.asarray(wlk["dx_com_ref"][:n])[ends - 1]
    v_real_end = at("com.dx", t_end)
    x_end = at("com.x", t_end)
    x_start = at("com.x", t_end - T)
    v_mean = (x_end - x_start) / T
    # Figure 12: virtual-leg error per leg
    legerr = {}
    for s in "lr":
        jkt, jkc = ctl[f"knee_{s}.q_ref"][:n], ctl[f"enc.knee_{s}"][:n]
        legerr[s] = 2 * geo.thigh * (np.cos(jkt / 2) - np.cos(jkc / 2))
    walking = np.isin(np.asarray(wlk["phase"][:n]), ["double", "single", "final"])
    err_bound = max(float(np.nanmax(np.abs(legerr[s][walking]))) if walking.any() else math.nan
                    for s in "lr")
    # Figure 13b: ankle x relative to the hip, target (FK of the references) and actual (FMU)
    pos = {}
    for s in "lr":
        qr = [ctl[f"{j}_{s}.q_ref"][:n] for j in ("hip", "knee", "ankle")]
        target = np.array([fk_leg(geo, 0.0, a, b, c)[2] for a, b, c in zip(*qr)])
        hx, tx = at(f"foot_{s}.heel.x", t_bus), at(f"foot_{s}.toe.x", t_bus)
        ankle = (hx * geo.toe_x - tx * geo.heel_x) / (geo.toe_x - geo.heel_x)
        actual = ankle - at("base.x", t_bus)
        pos[s] = (target, actual)
    pos_err = max(float(np.nanmax(np.abs(pos[s][0][walking] - pos[s][1][walking])))
                  if walking.any() else math.nan for s in "lr")
    # the controller's estimate against the FMU's truth while walking; the FMU's contact
    # before each of the controller's touchdowns (same foot)
    est = {}
    if walking.any():
        ex = np.asarray(wlk["x_com_est"][:n])[walking] - at("com.x", t_bus[walking])
        ev = np.asarray(wlk["dx_com_est"][:n])[walking] - at("com.dx", t_bus[walking])
        ez = np.asarray(wlk["hip_z_est"][:n])[walking] - at("base.z", t_bus[walking])
        est = {"com_x_error_mean_m": float(np.mean(ex)), "com_x_error_std_m": float(np.std(ex)),
               "com_dx_error_mean_m_s": float(np.mean(ev)),
               "com_dx_error_std_m_s": float(np.std(ev)),
               "hip_z_error_mean_m": float(np.mean(ez)), "hip_z_error_std_m": float(np.std(ez))}
    stance_after = np.asarray(wlk["stance"][:n])[ends] if len(ends) else []
    lead = []
    for te, s in zip(t_end, stance_after):
        prior = td[s][td[s] <= te + 1e-9]
        if len(prior):
            lead.append(float(te - prior[-1]))
    csum = {}
    sp = run / "controller.csv.summary.json"
    if sp.exists():
        csum = json.loads(sp.read_text()).get("compute_us", {})
    msum = json.loads((run / "summary.json").read_text()) if (run / "summary.json").exists() else {}
    claims = {
        "run": str(run),
        "status": msum.get("status"),
        "steps_controller": int(done[-1]) if n else 0,
        "touchdowns_fmu": {s: len(td[s]) for s in "lr"},
        "steps_fmu": int(sum(len(td[s]) for s in "lr")),
        "fell": fell,
        "fall_contact_max_N": fall_f,
        "base_z_min_m": float(np.min(z)), "base_z_max_m": float(np.max(z)),
        "pitch_max_abs_rad": float(np.max(np.abs(pitch))),
        "distance_m": float(sig["com.x"][-1] - sig["com.x"][0]),
        "step_end": {
            "t": t_end.tolist(), "v_des": v_des.tolist(), "v_ref_end": v_ref_end.tolist(),
            "v_real_end": v_real_end.tolist(), "v_mean_step": v_mean.tolist()},
        "com_velocity_end_error_vs_ref": {
            "mean_abs": float(np.mean(np.abs(v_real_end - v_ref_end))) if len(ends) else None,
            "max_abs": float(np.max(np.abs(v_real_end - v_ref_end))) if len(ends) else None},
        "step_mean_velocity_error_vs_v_des": {
            "mean_abs": float(np.mean(np.abs(v_mean - v_des))) if len(ends) else None,
            "max_abs": float(np.max(np.abs(v_mean - v_des))) if len(ends) else None},
        "virtual_leg_error_bound_m": err_bound,
        "ankle_position_error_bound_m": pos_err,
        "estimate_vs_fmu": est,
        "fmu_contact_before_touchdown_s": {
            "min": min(lead) if lead else None, "max": max(lead) if lead else None,
            "mean": sum(lead) / len(lead) if lead else None},
        "controller_compute_us": csum,
        "lateral": "v_y = 0.05 m/s of the paper is outside the sagittal model (no lateral "
                   "dynamics: hip roll/yaw locked); not reproduced",
    }
    if figures:
        claims["figures"] = _figures(run, sig, t_bus, wlk, n, legerr, pos, t_end, v_des,
                                     v_ref_end, v_real_end, td)
    return claims


def _figures(run, sig, t_bus, wlk, n, legerr, pos, t_end, v_des, v_ref_end, v_real_end, td):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    out = []
    fig, ax = plt.subplots(figsize=(9, 3.5))
    for s, c in (("l", "C0"), ("r", "C3")):
        ax.plot(t_bus, legerr[s] * 1000, c, lw=0.8, label=f"leg {s}")
    ax.set(xlabel="t (s)", ylabel="l_v - l'_v (mm)",
           title="Fig. 12: virtual-leg length error (target knee vs joint encoder, eqs. 11-12)")
    ax.legend()
    fig.tight_layout()
    p = run / "walk_fig12_leg_error.png"
    fig.savefig(p, dpi=110)
    plt.close(fig)
    out.append(p.name)
    fig, ax = plt.subplots(figsize=(9, 3.5))
    ax.plot(sig["time"], sig["com.dx"], "r", lw=0.8, label="COM velocity (FMU)")
    ax.plot(t_bus, wlk["dx_com_ref"][:n], "k:", lw=0.8, label="LIPM reference")
    ax.step(t_end, v_ref_end, "b", where="pre", lw=1.2, label="desired at step end (reference)")
    ax.plot(t_end, v_real_end, "ro", ms=3, label="real at step end")
    ax.step(t_end, v_des, "g--", where="pre", lw=0.8, label="commanded v_des")
    ax.set(xlabel="t (s)", ylabel="m/s", title="Fig. 13a: COM velocity")
    ax.legend(fontsize=7, ncol=3)
    fig.tight_layout()
    p = run / "walk_fig13a_com_velocity.png"
    fig.savefig(p, dpi=110)
    plt.close(fig)
    out.append(p.name)
    fig, ax = plt.subplots(figsize=(9, 3.5))
    for s, c in (("l", "C0"), ("r", "C3")):
        ax.plot(t_bus, pos[s][0], c + "--", lw=0.8, label=f"ankle {s} target")
        ax.plot(t_bus, pos[s][1], c, lw=0.8, label=f"ankle {s} actual (FMU)")
    ax.set(xlabel="t (s)", ylabel="ankle x - hip x (m)",
           title="Fig. 13b: swing and stance leg positions")
    ax.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    p = run / "walk_fig13b_leg_positions.png"
    fig.savefig(p, dpi=110)
    plt.close(fig)
    out.append(p.name)
    fig, axs = plt.subplots(3, 1, figsize=(9, 6), sharex=True)
    axs[0].plot(sig["time"], sig["base.z"], lw=0.8)
    axs[0].set_ylabel("base z (m)")
    axs[1].plot(sig["time"], sig["base.pitch"], lw=0.8)
    axs[1].set_ylabel("pitch (rad)")
    for s, c in (("l", "C0"), ("r", "C3")):
        axs[2].plot(sig["time"], sig[f"foot_{s}.heel.fn"] + sig[f"foot_{s}.toe.fn"], c, lw=0.6,
                    label=f"foot {s}: {len(td[s])} touchdowns")
    axs[2].set(ylabel="contact fn (N)", xlabel="t (s)")
    axs[2].legend(fontsize=7)
    axs[0].set_title("Walking: base height, pitch, foot contacts (FMU)")
    fig.tight_layout()
    p = run / "walk_base_contacts.png"
    fig.savefig(p, dpi=110)
    plt.close(fig)
    out.append(p.name)
    return out


def main(argv=None) -> int:
    args = sys.argv[1:] if argv is None else argv
    if not args:
        print("usage: python -m m03_ctrl.walk_report RUN [RUN ...]", file=sys.stderr)
        return 2
    res = {}
    for a in args:
        try:
            res[a] = walking_claims(a)
        except (OSError, KeyError, ValueError) as exc:
            print(f"walk_report: {a}: {type(exc).__name__}: {exc}", file=sys.stderr)
            return 1
    print(json.dumps(res, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
