"""Synthetic logs from a "truth" plant: the plant with effects switched on that the fitted model
does not declare, driven by a rich excitation, measured like a real rig (MIT-protocol
quantisation, noise, single-sample spikes), written as a CSV with its column map.

Used by the tests, the benchmark and the paper case (squat–stand on M03). The simulation is the
framework's own (``m03_plant.simulate``: the same equations the FMU is generated from).
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Mapping

import numpy as np

from ..effects import EffectSpec
from ..models import build
from ..simulate import simulate

# MIT protocol quanta for the AK80-9 (docs/ak_series_can.md): p 16 bit over ±12.5 rad, v 12 bit
# over ±50 rad/s, t 12 bit over ±18 N·m
MIT_QUANTA = {"rad": 25.0 / 65535, "rad/s": 100.0 / 4095, "N*m": 36.0 / 4095}

# Gaussian measurement noise (standard deviation, before quantisation) of an AK-class drive's
# reported signals, as measured on the project's real AK80-6 log (../shared/data/real/
# dp_A0_20220815_sysid_trajectory_05.csv, 500 Hz, MIT mode): the spread of each signal about a
# 21-sample cubic Savitzky–Golay smooth, both joints, robust (1.4826·MAD) / plain std —
# position 1.9–2.2e-4 / 2.3–3.3e-4 rad (MIT quantisation alone gives 1.1e-4: the encoder is
# noisier than the protocol's step), velocity 0.068–0.077 / 0.078–0.085 rad/s (the drive's speed
# estimate from encoder differences: ~3 MIT velocity quanta), torque 0.020–0.027 / 0.037–0.039
# N·m (the current sense, ~3 MIT torque quanta). Rounded: the levels every synthetic case uses.
AK_NOISE = {"rad": 2e-4, "rad/s": 0.07, "N*m": 0.025}


@dataclass
class Measurement:
    """How a signal is measured: quantum (0: none), noise standard deviation, spike count/size."""
    quantum: float = 0.0
    noise: float = 0.0
    spikes: int = 0
    spike_size: float = 0.0


def ak_signal(unit: str, spikes: int = 0, spike_size: float = 0.0, noise_scale: float = 1.0) -> Measurement:
    """A signal reported by an AK drive over MIT: ``AK_NOISE`` (× ``noise_scale``), then the MIT
    quantisation of ``unit`` ("rad", "rad/s", "N*m"), then ``spikes`` single-sample spikes."""
    return Measurement(MIT_QUANTA[unit], noise_scale * AK_NOISE[unit], spikes, spike_size)


def multisine(t: np.ndarray, amps, freqs, phases=None) -> np.ndarray:
    """Sum of sines, the standard rich excitation for identification."""
    phases = np.zeros(len(amps)) if phases is None else phases
    return sum(a * np.sin(2 * np.pi * f * t + ph) for a, f, ph in zip(amps, freqs, phases))


def excitation(kind: str, t: np.ndarray, seed: int = 0, scale: float = 1.0) -> dict[str, np.ndarray]:
    """Input signals by name for a framework plant ``kind`` (documented multisines)."""
    rng = np.random.default_rng(seed)
    ph = lambda n: rng.uniform(0, 2 * np.pi, n)  # noqa: E731
    if kind == "simple_pendulum":
        return {"joint1.tau_cmd": scale * multisine(t, [0.9, 0.6, 0.4, 0.3], [0.23, 0.61, 1.3, 2.9], ph(4))}
    if kind == "double_pendulum":
        return {"joint1.tau_cmd": scale * multisine(t, [0.5, 0.3, 0.2], [0.3, 0.8, 1.9], ph(3)),
                "joint2.tau_cmd": scale * multisine(t, [0.35, 0.2, 0.12], [0.41, 1.1, 2.3], ph(3))}
    if kind == "joint_bench":
        # joint-space MIT position tracking of a swing, through the 3:1 cable (motor angle = 3 q)
        q = scale * multisine(t, [0.5, 0.25, 0.12, 0.05], [0.17, 0.43, 1.1, 2.7], ph(4))
        dq = np.gradient(q, t)
        return {"knee.p_des": 3.0 * q, "knee.v_des": 3.0 * dq, "knee.kp": np.full_like(t, 40.0),
                "knee.kd": np.full_like(t, 1.0), "knee.tau_ff": np.zeros_like(t),
                "knee.enable": np.ones_like(t)}
    raise KeyError(f"no excitation for {kind!r}")


def measure(values: np.ndarray, m: Measurement, rng) -> np.ndarray:
    v = values.copy()
    if m.noise:
        v = v + rng.normal(0.0, m.noise, v.size)
    if m.quantum:
        v = np.round(v / m.quantum) * m.quantum
    if m.spikes:
        idx = rng.choice(v.size, m.spikes, replace=False)
        v[idx] += rng.choice([-1.0, 1.0], m.spikes) * m.spike_size * rng.uniform(0.5, 1.0, m.spikes)
    return v


def fmu_outputs(fmu: str | Path, model, t: np.ndarray, U: np.ndarray) -> np.ndarray:
    """Outputs [len(t), n_outputs] of the plant FMU ``fmu`` (built from ``model``: same variable
    names) simulated by fmpy with communication step ``t[1] - t[0]``, the input row ``U[k]``
    applied over the step from ``t[k]`` (fmpy sets each input at the communication point; the
    given samples are the points, so its interpolation returns them exactly)."""
    from fmpy import simulate_fmu

    names = [v.name for v in model.inputs]
    sig = np.zeros(t.size, dtype=[("time", float)] + [(n, float) for n in names])
    sig["time"] = t
    for j, n in enumerate(names):
        sig[n] = U[:, j]
    outs = [v.name for v in model.outputs]
    res = simulate_fmu(str(fmu), start_time=float(t[0]), stop_time=float(t[-1]), step_size=float(t[1] - t[0]),
                       output_interval=float(t[1] - t[0]), input=sig, output=outs)
    if res.size != t.size or np.max(np.abs(res["time"] - t)) > 1e-9 * max(1.0, t[-1]):
        raise RuntimeError(f"FMU {fmu}: {res.size} output rows for {t.size} communication points")
    return np.column_stack([res[n] for n in outs])


def make_log(kind: str, effects: list[tuple[str, str, Mapping[str, float]]], t_end: float, dt: float,
             out_csv: str | Path, signals: Mapping[str, Measurement], seed: int = 0,
             params: Mapping[str, float] | None = None, inputs: Mapping[str, np.ndarray] | None = None,
             substeps: int = 4, exc_scale: float = 1.0, truth_fmu: str | Path | None = None) -> dict:
    """Simulate the truth plant ``kind`` (a framework plant's name, or a user model's
    ``build(params, effects)``) with ``effects`` = [(effect, where, params)] (``inputs``: arrays
    on the fine grid of ``t_end / (dt/8)`` steps, or a function of that grid returning them;
    default ``excitation``) and write the
    measured ``signals`` (model outputs or inputs by name) to ``out_csv`` with a ``time`` column
    (columns named like the signals). ``truth_fmu``: the plant FMU built with those effects
    (``m03 build-fmu --params``); its outputs, simulated by fmpy through its setpoint inputs, are
    what is measured instead of the framework's simulation (the same generated equations).
    Returns {"model", "sim", "columns"} (``sim``: the framework simulation, None with an FMU)."""
    specs = [EffectSpec(e, w, dict(p)) for e, w, p in effects]
    # a framework plant by name, or a user's build(params, effects) (then ``inputs`` is needed)
    model = build(kind, params, specs) if isinstance(kind, str) else kind(params, specs)
    # the truth runs on a grid `oversample` times finer than the log, so that its inputs are close
    # to continuous signals (a zero-order hold at the log rate would put a half-sample lag between
    # the logged and the applied inputs), and the log keeps every `oversample`-th sample
    oversample = 8
    dts = dt / oversample
    n = int(round(t_end / dt)) * oversample
    t = np.arange(n + 1) * dts
    if callable(inputs):
        inputs = inputs(t)
    u = inputs if inputs is not None else excitation(kind, t, seed, exc_scale)
    U = np.tile([v.start for v in model.inputs], (t.size, 1)).astype(float)
    for k, v in u.items():
        U[:, model.index("inputs", k)] = v
    # the simulation holds each input over a step: hold its value at the step's midpoint, so the
    # applied input has no half-step lag against the logged one (a centred zero-order hold)
    Uc = np.column_stack([np.interp(t + dts / 2, t, U[:, j]) for j in range(U.shape[1])]) if U.size else U
    keep = slice(0, None, oversample)
    if truth_fmu is None:
        fine = simulate(model, t[-1], dts, inputs=Uc, substeps=max(1, substeps // 4))
        sim = type(fine)(model, fine.time[keep], fine.states[keep], fine.outputs[keep], fine.inputs[keep],
                         fine.parameters)
        t_log, Y = sim.time, sim.outputs
    else:
        sim = None
        t_log, Y = t[keep], fmu_outputs(truth_fmu, model, t, Uc)[keep]
    out_names = [v.name for v in model.outputs]
    rng = np.random.default_rng(seed + 1)
    cols = {"time": t_log}
    for name, m in signals.items():
        if name in out_names:
            raw = np.asarray(Y)[:, out_names.index(name)]
        else:
            raw = U[keep, model.index("inputs", name)]     # the input at the logged instant
        cols[name] = measure(raw, m, rng)
    out_csv = Path(out_csv)
    header = ",".join(cols)
    np.savetxt(out_csv, np.column_stack(list(cols.values())), delimiter=",", header=header, comments="")
    return {"model": model, "sim": sim, "columns": list(cols)}


def write_map(path: str | Path, model, columns: list[str], constants: Mapping[str, float] | None = None,
              fit: Mapping | None = None, filter: Mapping | None = None) -> Path:
    """A column map for a log written by ``make_log`` (columns named like the model signals)."""
    import tomli_w

    units = {v.name: v.unit for v in (*model.inputs, *model.outputs)}
    doc = {"time": {"column": "time", "unit": "s"},
           "signals": {c: {"column": c, "unit": units[c] or "1"} for c in columns if c != "time"}}
    if constants:
        doc["constants"] = dict(constants)
    if fit:
        doc["fit"] = dict(fit)
    if filter:
        doc["filter"] = dict(filter)
    path = Path(path)
    path.write_text(tomli_w.dumps(doc))
    return path
