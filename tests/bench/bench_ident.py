"""Benchmark: wall time of the whole residual loop (`m03_plant.ident.run`) on 60 s of 1 kHz
joint-bench data with an undeclared effect (cable hysteresis), against a peer measured in the
same run: a plain `scipy.optimize.least_squares` fit of the declared model only (the same
equation-error residual, scipy's default 2-point finite-difference Jacobian, no effect search).

Usage: python tests/bench/bench_ident.py [--fmu-dir DIR] [--seconds 60] [--rate 1000]
(--fmu-dir is accepted and ignored: the loop needs no FMU).
"""
from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from scipy.optimize import least_squares

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from ident_cases import make_case  # noqa: E402

from m03_plant.ident import run  # noqa: E402
from m03_plant.ident.data import load_map, read_log  # noqa: E402
from m03_plant.ident.fit import EquationError  # noqa: E402
from m03_plant.ident.preprocess import prepare  # noqa: E402
from m03_plant.models import build  # noqa: E402


def peer_fit(log: Path, mp: Path) -> tuple[float, float]:
    """Read, preprocess and fit the declared model's free parameters with plain least_squares."""
    t0 = time.perf_counter()
    model = build("joint_bench")
    cmap = load_map(mp)
    known = {v.name: v.unit for v in (*model.states, *model.inputs, *model.outputs)}
    lg = read_log(log, cmap, known)
    prep = prepare(lg.series, cmap.filter)
    eq = EquationError(model, prep, cmap.constants)
    names = [p.name for p in model.parameters]
    free = [names.index(n) for n in cmap.fit["free"]]
    p0 = np.array(model.parameter_values(), float)
    r0 = eq.residuals(p0)
    scale = np.maximum(1.4826 * np.median(np.abs(r0 - np.median(r0, axis=1, keepdims=True)), axis=1), 1e-12)

    def fun(th):
        p = p0.copy()
        p[free] = th
        return (eq.residuals(p) / scale[:, None]).ravel()

    sol = least_squares(fun, p0[free], loss="soft_l1")
    return time.perf_counter() - t0, float(sol.cost)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--fmu-dir", default=None, help="ignored (the loop needs no FMU)")
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--rate", type=float, default=1000.0)
    a = ap.parse_args(argv)
    with tempfile.TemporaryDirectory() as d:
        d = Path(d)
        t0 = time.perf_counter()
        log, mp = make_case(d, "joint_bench", [("cable_hysteresis", "knee", {"f_h": 40.0, "sigma": 3e5})],
                            t_end=a.seconds, dt=1.0 / a.rate)
        t_gen = time.perf_counter() - t0
        t_peer, _ = peer_fit(log, mp)
        t0 = time.perf_counter()
        rep = run("joint_bench", log, mp, out=d / "out", figures=True)
        t_loop = time.perf_counter() - t0
    n = int(a.seconds * a.rate)
    print(f"joint bench, {a.seconds:g} s at {a.rate:g} Hz ({n} samples), truth: cable_hysteresis@knee")
    print(f"  log generation (truth simulation, 8x finer grid): {t_gen:.1f} s")
    print(f"  peer: plain scipy least_squares fit of the declared model only: {t_peer:.1f} s")
    print(f"  whole loop (fit, {len(rep['candidates'])} candidate fits, report, figures): {t_loop:.1f} s "
          f"(goal < 30 s)")
    print(f"  ratio loop / peer: {t_loop / t_peer:.1f}")
    print(f"  effects found: {[s['effect'] + '@' + s['where'] for s in rep['steps']]}")
    orc = rep["reference"]["model_holdout_rms"]
    for s, v in rep["baseline"]["holdout_rms"].items():
        print(f"  held-out RMS {s}: {v:.4g} -> {rep['final']['holdout_rms'][s]:.4g} "
              f"(oracle, the truth model: {orc[s]:.4g}) {rep['signals'][s]}")
    fin = rep["final"]["parameters"]
    print("  identified: " + ", ".join(f"{k} {v['value']:.4g} {v['unit']}" for k, v in fin.items()
                                       if ".cable_hysteresis." in k) + " (truth f_h 40 N, sigma 3e5 N/m)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
