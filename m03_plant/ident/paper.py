"""The paper's case (Tang et al. 2024, Sec. 3 and Fig. 9): the Hooke's-law estimate of the knee's
elastic error, e_k1* = tau_mk / (K r_mk), disagrees with the knee encoder at large gains.

Here: squat–stand logs from a *truth* M03 whose knee cables have hysteresis (friction of the
strands over the pulleys, ``cable_hysteresis``) that the nominal model does not declare: the
M03 plant FMU built with that effect (``m03 build-fmu --model m03 --params truth.toml``), driven
by fmpy along a squat trajectory through the motors' MIT setpoint inputs, as the issue asks
(``truth="python"``: the framework's simulation of the same generated equations instead, no
compiler needed). The residual loop runs on the M03 model, finds the
effect, and the estimator is rebuilt with it. Its error against the knee encoder's
e_k1 = m_kc/3 − j_kc is reported before and after.

Estimators (both use only motor-side signals, like the paper's):

* **Hooke** (paper, Sec. 3): both strands taut, static: tau_m = r_m (T_pos − T_neg) = 2 k r_m s,
  joint-side error e = s / r_j, so e* = tau_m / (2 k r_m r_j), k = EA / L per strand.
* **Hooke + identified hysteresis** (Dahl, as the library's ``cable_hysteresis``): tau_m / r_m =
  2 k s + 2 z, z' = sigma s' (1 − sgn(s') z / f_h). Eliminating s' with s' = (tau_m'/r_m − 2 z')/(2k)
  gives z' = g tau_m' / (2 r_m (k + g)), g = sigma (1 − sgn(tau_m') z / f_h): integrated along the
  motor torque (its Savitzky–Golay derivative), then e* = (tau_m / r_m − 2 z) / (2 k r_j).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import tomli_w
from scipy.signal import savgol_filter

from ..models import build
from .synth import AK_NOISE, Measurement, ak_signal, make_log

SIDES = ("l", "r")
ENCODER = 2 * np.pi / 2 ** 14
GAINS = {"small": {"hip": (150.0, 3.0), "cable": (30.0, 0.8)},
         "large": {"hip": (150.0, 3.0), "cable": (120.0, 2.5)}}
TRUTH = {"f_h": 30.0, "sigma": 3e5}


def squat_inputs(model, t: np.ndarray, gains: dict, depth: float = 0.35, period: float = 3.0) -> dict:
    """MIT setpoints of a squat–stand: hip +d, knee −2d, ankle −(hip+knee) (torso upright, feet flat),
    d = depth·(1 − cos(2πt/period))/2; motor setpoints through the cable ratios and the ankle cable's
    route over the knee (motor zero conventions of params/m03.toml)."""
    P = {pp.name: pp.value for pp in model.parameters}
    x0 = np.asarray(model.initial_state(model.parameter_values())).ravel()
    S = {v.name: i for i, v in enumerate(model.states)}
    d = depth * 0.5 * (1 - np.cos(2 * np.pi * t / period))
    u = {}
    kr, ar, c = P["knee_cable_ratio"], P["ankle_cable_ratio"], P["ankle_knee_coupling"]
    for s in SIDES:
        hip = x0[S[f"q.hip_{s}"]] + d
        knee = x0[S[f"q.knee_{s}"]] - 2 * d
        ank = -(hip + knee)
        tgt = {f"hip_{s}": (hip, gains["hip"]), f"knee_{s}": (kr * knee, gains["cable"]),
               f"ankle_{s}": (ar * ank + ar * c * knee, gains["cable"])}
        for mot, (q, (kp, kd)) in tgt.items():
            u[f"{mot}.p_des"] = q
            u[f"{mot}.v_des"] = np.gradient(q, t)
            u[f"{mot}.kp"] = np.full_like(t, kp)
            u[f"{mot}.kd"] = np.full_like(t, kd)
            u[f"{mot}.enable"] = np.ones_like(t)
    return u


def signals() -> dict[str, Measurement]:
    """What the rig logs: base pose (motion capture: 0.1 mm / 0.1 mrad resolution and noise),
    joint encoders (14 bit, the AK position noise), motor angles and torques (an AK drive's noise,
    ``AK_NOISE``, then the MIT quantisation), the setpoints (exact: the controller's own)."""
    sig = {f"base.{c}": Measurement(1e-4, 1e-4) for c in ("x", "z", "pitch")}
    for s in SIDES:
        sig[f"hip_{s}.q"] = ak_signal("rad")
        for j in ("knee", "ankle"):
            sig[f"{j}_{s}.q"] = ak_signal("rad")
            sig[f"{j}_{s}.q_joint"] = Measurement(ENCODER, AK_NOISE["rad"])
            sig[f"{j}_{s}.tau"] = ak_signal("N*m")
        for m in ("hip", "knee", "ankle"):
            sig[f"{m}_{s}.p_des"] = Measurement()
            sig[f"{m}_{s}.v_des"] = Measurement()
    return sig


def truth_fmu(folder: Path, effects: list) -> Path:
    """The M03 FMU (FMI 2) with ``effects`` [(effect, where, params)] declared: a parameter file
    (the packaged M03 parameters plus one [[effects]] table each) built by the project's FMU
    builder, as ``m03 build-fmu --model m03 --params FILE --fmi 2 --out folder`` does."""
    import tomllib

    from ..fmu_build import build_all
    from ..params import default_path

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    doc = tomllib.loads(default_path("m03").read_text())
    doc["effects"] = [{"name": e, "where": w, "params": dict(p), "why": "truth of the synthetic squat case"}
                      for e, w, p in effects]
    pfile = folder / "m03_truth.toml"
    pfile.write_text(tomli_w.dumps(doc))
    return build_all(folder, ["m03"], [2], params=pfile, log=lambda s: None)[0]


def make_squat_case(folder: Path, gains: str = "large", t_end: float = 5.0, dt: float = 0.002,
                    truth: dict | None = None, seed: int = 3, cycles: int = 2,
                    plant: str = "fmu") -> tuple[Path, Path, dict]:
    """Write the truth squat–stand log and its column map; returns (log, map, make_log info).
    ``plant``: "fmu" (the truth M03 FMU through fmpy, built in ``folder/truth_fmu``) or "python"
    (``m03_plant.simulate`` of the same model)."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    truth = dict(TRUTH if truth is None else truth)
    effects = [("cable_hysteresis", f"knee_{s}", truth) for s in SIDES]
    if plant not in ("fmu", "python"):
        raise ValueError(f"plant must be 'fmu' or 'python', not {plant!r}")
    fmu = truth_fmu(folder / "truth_fmu", effects) if plant == "fmu" else None
    nominal = build("m03")
    n = int(round(t_end / dt)) * 8
    t_fine = np.arange(n + 1) * (dt / 8)
    u = squat_inputs(nominal, t_fine, GAINS[gains], period=t_end / cycles)
    info = make_log("m03", effects, t_end, dt, folder / "log.csv", signals(), seed=seed, inputs=u, truth_fmu=fmu)
    units = {v.name: v.unit for v in (*info["model"].inputs, *info["model"].outputs)}
    consts = {}
    for s in SIDES:
        for m, g in (("hip", GAINS[gains]["hip"]), ("knee", GAINS[gains]["cable"]), ("ankle", GAINS[gains]["cable"])):
            consts.update({f"{m}_{s}.kp": g[0], f"{m}_{s}.kd": g[1], f"{m}_{s}.tau_ff": 0.0, f"{m}_{s}.enable": 1.0})
    doc = {"description": f"M03 squat-stand, {gains} knee/ankle gains, truth: cable hysteresis at both knees "
                          f"({'the M03 FMU through fmpy' if fmu else 'm03_plant.simulate'})",
           "time": {"column": "time", "unit": "s"},
           "signals": {c: {"column": c, "unit": units[c] or "1"} for c in info["columns"] if c != "time"},
           "constants": consts,
           # a squat is slow (2.5 s period): a 0.15 s Savitzky-Golay window keeps its content and
           # averages the encoder quantisation out of the cable stretch rate, which drives the
           # hysteresis state (a 0.05 s window leaves the rate's noise above its signal)
           "filter": {"window_s": 0.15},
           # the declared model's parameters are taken as known (CAD and the paper); the loop
           # looks for what the cable drives lack
           "fit": {"free": [], "candidates": ["cable_hysteresis", "cable_stiffness_nonlinearity", "backlash"],
                   "max_steps": 3},
           "reference": {"source": "truth plant of the synthetic squat case", "law": "",
                         "model": {"effects": [[e, w] for e, w, _ in effects],
                                   "parameters": {f"{w}.{e}.{k}": float(v) for e, w, p in effects
                                                  for k, v in p.items()}}}}
    mp = folder / "map.toml"
    mp.write_text(tomli_w.dumps(doc))
    return folder / "log.csv", mp, info


def knee_error_estimates(log: Path, params: dict, side: str = "l", hysteresis: dict | None = None,
                         window_s: float = 0.05) -> dict[str, np.ndarray]:
    """The knee's elastic error from the log: encoder truth e_k1 = m_kc/ratio − j_kc, Hooke's
    estimate, and (with ``hysteresis`` = {"f_h", "sigma"}) the estimate with the identified Dahl law.
    ``params``: plant parameter values by name."""
    data = np.genfromtxt(log, delimiter=",", names=True, deletechars="")
    t = data["time"]
    dt = float(np.median(np.diff(t)))
    ratio = params["knee_cable_ratio"]
    r_m = params["motor_pulley_radius"]
    r_j = ratio * r_m
    k = params["cable_EA"] / params["knee_cable_length"]
    w = int(round(window_s / dt)) | 1
    tau = savgol_filter(data[f"knee_{side}.tau"], w, 3)
    dtau = savgol_filter(data[f"knee_{side}.tau"], w, 3, deriv=1, delta=dt)
    e_true = data[f"knee_{side}.q"] / ratio - data[f"knee_{side}.q_joint"]
    out = {"t": t, "encoder": e_true, "hooke": tau / (2 * k * r_m * r_j)}
    if hysteresis:
        f_h, sigma = hysteresis["f_h"], hysteresis["sigma"]
        z = np.zeros_like(t)
        for i in range(1, t.size):
            zi = z[i - 1]
            for _ in range(4):   # substeps
                g = sigma * (1 - np.tanh(dtau[i - 1] / 1e-2) * zi / f_h)
                zi = zi + (dt / 4) * g * dtau[i - 1] / (2 * r_m * (k + g))
            z[i] = zi
        out["hooke_hysteresis"] = (tau / r_m - 2 * z) / (2 * k * r_j)
    return out


def run_case(folder: Path, gains: str = "large", t_end: float = 5.0, log=lambda s: None) -> dict:
    """Generate, identify, rebuild the estimator; returns the numbers (also written to
    ``folder/paper_case.json``)."""
    import json

    from .run import run

    folder = Path(folder)
    lg, mp, info = make_squat_case(folder, gains, t_end)
    rep = run("m03", lg, mp, out=folder / "ident", figures=False, log=log)
    params = {pp.name: pp.value for pp in info["model"].parameters}
    fin = {k: v["value"] for k, v in rep["final"]["parameters"].items()}
    res = {"gains": gains, "found": [[s["effect"], s["where"]] for s in rep["steps"]], "stopped": rep["stopped"],
           "holdout_rms_before": rep["baseline"]["holdout_rms"], "holdout_rms_after": rep["final"]["holdout_rms"],
           "estimator_rms": {}}
    for s in SIDES:
        hyst = None
        if f"knee_{s}.cable_hysteresis.f_h" in fin:
            hyst = {"f_h": fin[f"knee_{s}.cable_hysteresis.f_h"], "sigma": fin[f"knee_{s}.cable_hysteresis.sigma"]}
        est = knee_error_estimates(lg, params, s, hyst)
        e = est["encoder"]
        row = {"hooke": float(np.sqrt(np.mean((est["hooke"] - e) ** 2))),
               "encoder_rms": float(np.sqrt(np.mean(e ** 2)))}
        if hyst:
            row["hooke_hysteresis"] = float(np.sqrt(np.mean((est["hooke_hysteresis"] - e) ** 2)))
            row["identified"] = hyst
        res["estimator_rms"][f"knee_{s}"] = row
    (folder / "paper_case.json").write_text(json.dumps(res, indent=2))
    return res
