"""Synthetic identification cases shared by the ident tests and the benchmark: a truth plant with
one effect switched on that the fitted model does not declare, measured like a real rig."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import tomli_w

from m03_plant.ident import run
from m03_plant.ident.synth import AK_NOISE, Measurement, ak_signal, make_log, write_map

ENCODER_14BIT = 2 * np.pi / 2 ** 14  # a joint absolute encoder's quantum

# what a rig measures: an AK drive's Gaussian noise (synth.AK_NOISE, the levels measured on the
# project's real AK80-6 log: 2e-4 rad, 0.07 rad/s, 0.025 N*m), then the MIT-protocol quantisation
# (AK80-9 ranges), single-sample spikes on the reported torque (as in the DFKI logs); a 14-bit
# joint encoder with one quantum (3.8e-4 rad) of noise
SP_SIGNALS = {"joint1.q": ak_signal("rad"), "joint1.dq": ak_signal("rad/s"),
              "joint1.tau_cmd": ak_signal("N*m", spikes=10, spike_size=10.0)}
DP_SIGNALS = {f"joint{j}.{s}": ak_signal(u) for j in (1, 2) for s, u in (("q", "rad"), ("dq", "rad/s"))}
DP_SIGNALS.update({f"joint{j}.tau_cmd": ak_signal("N*m", spikes=5, spike_size=5.0) for j in (1, 2)})
JB_SIGNALS = {"knee.q": ak_signal("rad"), "knee.dq": ak_signal("rad/s"),
              "knee.tau": ak_signal("N*m", spikes=5, spike_size=5.0),
              "knee.q_joint": Measurement(ENCODER_14BIT, AK_NOISE["rad"]), "knee.p_des": Measurement(),
              "knee.v_des": Measurement()}
JB_CONSTANTS = {"knee.kp": 40.0, "knee.kd": 1.0, "knee.tau_ff": 0.0, "knee.enable": 1.0}

# Rates are taken as the Savitzky-Golay derivative of the logged positions ([fit] derive), as the
# shipped map of the real DFKI rig does: the drive's velocity estimate carries 0.07 rad/s of noise,
# whose SG derivative (the acceleration) would dominate the torque residual (README: the sweep
# with the velocity column as the state). The logged velocities stay in the log and the residual
# (a consistency check no parameter changes, reported in notes).
PLANTS = {
    # plant: (signals, constants, free parameters of the declared model, log length s, log dt s,
    #         states derived from their positions, Savitzky-Golay window s or None: the default)
    "simple_pendulum": (SP_SIGNALS, None, ["link1_mass", "link1_inertia_com"], 10.0, 0.002, ["dq.joint1"], None),
    "double_pendulum": (DP_SIGNALS, None, ["link1_com", "link2_com"], 10.0, 0.002, ["dq.joint1", "dq.joint2"],
                        None),
    # joint bench: a [filter] window_s override of 0.08 s. The automatic choice (0.098 s for the
    # bias-corrected estimator, 0.058 s where the jump test finds friction) finds the truth on five
    # of the six bench cases (the 4 ms delay too, which the override misses), but names torque_constant_saturation for the cable-stiffness
    # nonlinearity, fitting the smoothed data better than the truth (README, residual loop: the
    # comparison); 0.08 s still keeps the 2.7 Hz excitation
    "joint_bench": (JB_SIGNALS, JB_CONSTANTS, ["link_mass"], 6.0, 0.002, ["dq.knee", "dq.knee.motor"], 0.08),
}


def make_case(folder: Path, plant: str, effects: list, seed: int = 1, t_end: float | None = None,
              dt: float | None = None, free: list | None = None, max_steps: int | None = None,
              derive: list | None = None, window_s: float | None = None,
              prior: dict | None = None) -> tuple[Path, Path]:
    """Write ``log.csv`` and ``map.toml`` for ``plant`` with the undeclared ``effects``
    [(effect, where, params)]. The map's [reference.model] is the truth (effects and their
    parameters), so the report also gives the oracle residual: what the true model leaves
    (noise, quantisation, filter distortion) on the same held-out data. ``prior``: the map's
    ``[fit.prior]`` (only when the case declares it; the cases' default maps have none)."""
    signals, constants, free0, T, dt0, derive0, window0 = PLANTS[plant]
    folder.mkdir(parents=True, exist_ok=True)
    info = make_log(plant, effects, t_end or T, dt or dt0, folder / "log.csv", signals, seed=seed)
    mp = write_map(folder / "map.toml", info["model"], info["columns"], constants=constants,
                   fit={"free": free if free is not None else free0,
                        "derive": derive if derive is not None else derive0,
                        **({"max_steps": max_steps} if max_steps else {}),
                        **({"prior": prior} if prior else {})},
                   filter={"window_s": window_s or window0} if (window_s or window0) else None)
    doc = __import__("tomllib").loads(mp.read_text())
    doc["reference"] = {"source": "truth plant of the synthetic case", "law": "",
                        "model": {"effects": [[e, w] for e, w, _ in effects],
                                  "parameters": {f"{w}.{e}.{k}": float(v) for e, w, p in effects
                                                 for k, v in p.items()}}}
    mp.write_text(tomli_w.dumps(doc))
    return folder / "log.csv", mp


def run_case(folder: Path, plant: str, effects: list, **kw) -> dict:
    log, mp = make_case(folder, plant, effects, **kw)
    return run(plant, log, mp, out=folder / "out", figures=False)


def excess_explained(rep: dict) -> tuple[str, float]:
    """The signal the effect disturbs most and the fraction of its excess held-out error (baseline
    minus oracle) that the final model removes."""
    base = rep["baseline"]["holdout_rms"]
    fin = rep["final"]["holdout_rms"]
    orc = rep["reference"]["model_holdout_rms"]
    s = max(base, key=lambda k: base[k] / max(orc[k], 1e-12))
    ex = base[s] - orc[s]
    return s, (base[s] - fin[s]) / ex if ex > 0 else 1.0


def sp_signals(noise_scale: float = 1.0) -> dict:
    """The simple pendulum's measured signals with the AK noise scaled by ``noise_scale``."""
    return {"joint1.q": ak_signal("rad", noise_scale=noise_scale),
            "joint1.dq": ak_signal("rad/s", noise_scale=noise_scale),
            "joint1.tau_cmd": ak_signal("N*m", spikes=10, spike_size=10.0, noise_scale=noise_scale)}


# what a careful user of each synthetic rig would declare about its free parameters (the plant's
# declared values are the truth's): +-10 % on a COM distance or a mass, +-20 % on an inertia
CASE_PRIORS = {
    "simple_pendulum": {"link1_mass": {"rel_std": 0.1}, "link1_inertia_com": {"rel_std": 0.2}},
    "double_pendulum": {"link1_com": {"rel_std": 0.1}, "link2_com": {"rel_std": 0.1}},
    "joint_bench": {"link_mass": {"rel_std": 0.1}},
}


# the window cases: 500 Hz simple-pendulum logs, one undeclared effect each
WINDOW_EFFECTS = {
    "stribeck": ("stribeck_friction", "joint1", {"fc": 0.05, "fs": 0.4, "vs": 0.6}),
    "delay": ("time_delay", "joint1", {"T": 0.012}),
    "offset": ("torque_offset", "joint1", {"tau0": 0.11}),
}


def window_case(folder: Path, effect: str, noise_scale: float, t_end: float, window_s, seed: int = 1) -> dict:
    """One run of the window sweep: the simple pendulum with the undeclared ``WINDOW_EFFECTS``
    entry, AK noise × ``noise_scale``, ``t_end`` s at 500 Hz, filter window ``window_s`` (s, or
    "auto"). Returns the held-out torque RMS of the fitted declared model, the final model and
    the oracle (truth model through the same preprocessing), the effects added, the window."""
    import tomllib

    e, w, p = WINDOW_EFFECTS[effect]
    folder.mkdir(parents=True, exist_ok=True)
    sig = sp_signals(noise_scale)
    orig = PLANTS["simple_pendulum"]
    PLANTS["simple_pendulum"] = (sig, *orig[1:])
    try:
        log, mp = make_case(folder, "simple_pendulum", [(e, w, p)], seed=seed, t_end=t_end,
                            window_s=None if window_s == "auto" else float(window_s))
    finally:
        PLANTS["simple_pendulum"] = orig
    doc = tomllib.loads(mp.read_text())
    assert window_s != "auto" or "window_s" not in doc.get("filter", {})
    rep = run("simple_pendulum", log, mp, out=None, figures=False)
    s = "joint1.tau_cmd"
    return {"base": rep["baseline"]["holdout_rms"][s], "final": rep["final"]["holdout_rms"][s],
            "oracle": rep["reference"]["model_holdout_rms"][s],
            "added": [(st["effect"], st["where"]) for st in rep["steps"]],
            "window_s": rep["preprocessing"]["savgol_window"] * rep["preprocessing"]["dt"]}
