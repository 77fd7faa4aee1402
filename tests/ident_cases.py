"""Synthetic identification cases shared by the ident tests and the benchmark: a truth plant with
one effect switched on that the fitted model does not declare, measured like a real rig."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import tomli_w

from m03_plant.ident import run
from m03_plant.ident.synth import MIT_QUANTA, Measurement, make_log, write_map

ENCODER_14BIT = 2 * np.pi / 2 ** 14  # a joint absolute encoder's quantum

# what a rig measures: MIT-protocol quantisation on the motor signals (AK80-9 ranges), single-sample
# spikes on the reported torque (as in the DFKI logs), a 14-bit joint encoder
SP_SIGNALS = {"joint1.q": Measurement(MIT_QUANTA["rad"]), "joint1.dq": Measurement(MIT_QUANTA["rad/s"]),
              "joint1.tau_cmd": Measurement(MIT_QUANTA["N*m"], spikes=10, spike_size=10.0)}
DP_SIGNALS = {f"joint{j}.{s}": Measurement(MIT_QUANTA[u]) for j in (1, 2)
              for s, u in (("q", "rad"), ("dq", "rad/s"))}
DP_SIGNALS.update({f"joint{j}.tau_cmd": Measurement(MIT_QUANTA["N*m"], spikes=5, spike_size=5.0)
                   for j in (1, 2)})
JB_SIGNALS = {"knee.q": Measurement(MIT_QUANTA["rad"]), "knee.dq": Measurement(MIT_QUANTA["rad/s"]),
              "knee.tau": Measurement(MIT_QUANTA["N*m"], spikes=5, spike_size=5.0),
              "knee.q_joint": Measurement(ENCODER_14BIT), "knee.p_des": Measurement(),
              "knee.v_des": Measurement()}
JB_CONSTANTS = {"knee.kp": 40.0, "knee.kd": 1.0, "knee.tau_ff": 0.0, "knee.enable": 1.0}

PLANTS = {
    # plant: (signals, constants, free parameters of the declared model, log length s, log dt s)
    "simple_pendulum": (SP_SIGNALS, None, ["link1_mass", "link1_inertia_com"], 10.0, 0.002),
    "double_pendulum": (DP_SIGNALS, None, ["link1_com", "link2_com"], 10.0, 0.002),
    "joint_bench": (JB_SIGNALS, JB_CONSTANTS, ["link_mass"], 6.0, 0.002),
}


def make_case(folder: Path, plant: str, effects: list, seed: int = 1, t_end: float | None = None,
              dt: float | None = None, free: list | None = None, max_steps: int | None = None
              ) -> tuple[Path, Path]:
    """Write ``log.csv`` and ``map.toml`` for ``plant`` with the undeclared ``effects``
    [(effect, where, params)]. The map's [reference.model] is the truth (effects and their
    parameters), so the report also gives the oracle residual: what the true model leaves
    (noise, quantisation, filter distortion) on the same held-out data."""
    signals, constants, free0, T, dt0 = PLANTS[plant]
    folder.mkdir(parents=True, exist_ok=True)
    info = make_log(plant, effects, t_end or T, dt or dt0, folder / "log.csv", signals, seed=seed)
    mp = write_map(folder / "map.toml", info["model"], info["columns"], constants=constants,
                   fit={"free": free if free is not None else free0,
                        **({"max_steps": max_steps} if max_steps else {})})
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
