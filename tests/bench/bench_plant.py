"""Benchmark of the Python-side plant simulation (m03_plant.simulate), for identification runs.

Steps M03 standing (motors holding) for 2 s at a 1 ms communication step and reports, measured
in the same run, the wall time per communication step of
  - simulate() on the CasADi VM (RK4, 3 sub-steps; the default path of tests and ident),
  - the same step function JIT-compiled to C by CasADi (gcc),
  - MuJoCo mj_step on the MJCF generated from the same parameters (Euler, 1 ms; its own contact),
as ratios against MuJoCo. Usage: python tests/bench/bench_plant.py [--fmu-dir DIR] (ignored).
"""
from __future__ import annotations

import argparse
import time

import casadi as ca
import mujoco
import numpy as np

from m03_plant.integrators import jit_step_function, make_step_function
from m03_plant.mjcf import generate
from m03_plant.models import build
from m03_plant.simulate import hold_inputs, simulate

T_END, DT, SUBSTEPS = 2.0, 1e-3, 3


def _best(f, repeats=3):
    best = np.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        f()
        best = min(best, time.perf_counter() - t0)
    return best


def main(argv=None) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--fmu-dir", default=None, help="ignored (make bench passes it to every bench)")
    ap.parse_args(argv)
    n_steps = int(round(T_END / DT))
    plant = build("m03")
    p = np.array(plant.parameter_values())
    x0 = np.array(plant.initial_state(p)).ravel()
    u = hold_inputs(plant, x0, p, gains={"hip_l": (200.0, 5.0), "hip_r": (200.0, 5.0)})

    step_vm = make_step_function(plant, "rk4", SUBSTEPS)
    t_vm = _best(lambda: simulate(plant, T_END, DT, inputs=u, x0=x0, params=p, step_function=step_vm))

    # MX wrapper: an SX one would inline (re-interpret) the compiled function
    x, us, ps = ca.MX.sym("x", plant.nx), ca.MX.sym("u", plant.nu), ca.MX.sym("p", plant.np)
    t0 = time.perf_counter()
    jit = jit_step_function(plant, "rk4", SUBSTEPS)
    step_jit = ca.Function("m03_step_dt", [x, us, ps], [jit(x, us, ps, DT)])
    t_compile = time.perf_counter() - t0
    roll_jit = step_jit.mapaccum(n_steps)
    U, P = np.tile(u, (n_steps, 1)).T, np.tile(p, (n_steps, 1)).T
    t_jit = _best(lambda: roll_jit(x0, U, P))
    x_vm = simulate(plant, T_END, DT, inputs=u, x0=x0, params=p, step_function=step_vm).states[-1]
    x_jit = np.array(roll_jit(x0, U, P))[:, -1]

    mm = mujoco.MjModel.from_xml_string(generate("m03", kp=40.0, kd=1.0, timestep=DT))
    md = mujoco.MjData(mm)

    def mj():
        mujoco.mj_resetData(mm, md)
        md.qpos[:] = x0[:mm.nq]
        for i in range(mm.nu):
            md.ctrl[i] = x0[mm.jnt_qposadr[mm.actuator_trnid[i, 0]]]
        for _ in range(n_steps):
            mujoco.mj_step(mm, md)
    t_mj = _best(mj)

    per = lambda t: t / n_steps * 1e6  # noqa: E731
    print(f"M03 standing, {T_END} s at {DT * 1e3:.0f} ms ({n_steps} steps), RK4 x {SUBSTEPS} sub-steps:")
    print(f"  simulate() CasADi VM : {per(t_vm):8.1f} us/step   ratio to MuJoCo {t_vm / t_mj:6.2f}")
    print(f"  CasADi JIT C (gcc)   : {per(t_jit):8.1f} us/step   ratio to MuJoCo {t_jit / t_mj:6.2f}"
          f"   (compile {t_compile:.1f} s; |x_jit - x_vm| = {np.abs(x_jit - x_vm).max():.1e})")
    print(f"  MuJoCo mj_step Euler : {per(t_mj):8.1f} us/step   (Python loop, 1 ms)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
