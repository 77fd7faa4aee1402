"""Benchmark: the M03 plant FMU's doStep rate at a 1 ms communication step against MuJoCo
simulating the same walker (MJCF from m03_plant.mjcf) at the same step, in the same run, with
each one's trajectory error against its own fine-step reference over 2 s of standing (motors
holding the start pose) and falling (motors disabled at t = 1 s).

Numbers measured on the project machine are in README.md ("FMU benchmark").

Fairness: no Python in either per-step path. The FMU is driven by a small C program compiled
here (tests/bench/fmu_step_driver.c) that dlopens the FMI 2 binary and loops fmi2DoStep, reading
all its states (the FMU's state.* variables) with fmi2GetReal after each step — what a master reading its outputs
does. MuJoCo is driven by ``mujoco.rollout`` (its C loop over mj_step), which also records the
full state each step. Both run single-threaded; the best of several repetitions is reported
(the machine is shared), as the CPU time of the benchmarking process (less disturbed by other
processes on a loaded machine than the wall clock, which is printed in brackets). The two models differ in their contact and cable formulations
(MuJoCo's soft constraints vs our penalty contact and slack-capable strands), so each
trajectory error is against a fine-step run of the same simulator (FMU: solver.substep = 10 us;
MuJoCo: timestep = 10 us), not against each other.

The bare generated dynamics evaluation xdot = ode(x, u, p) (CasADi C with the FMU core's options,
same -O2, timed by tests/bench/ode_eval_driver.c at the standing state) is measured too, so that
the FMU step can be stated as a multiple of it (how close the step is to that limit).

``--callgrind`` adds a load-independent cross-check: valgrind (callgrind) machine-instruction
counts per 1 ms step on the standing phase, the FMU's doStep + its state reads (driver above) and
MuJoCo's step (``mujoco.rollout`` in a child Python), each as the difference of a 1500- and a
500-step run (so start-up cancels); takes a few minutes.

Usage: python tests/bench/bench_fmu.py --fmu-dir build/fmu [--callgrind]
"""
from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
ROOT = HERE.parents[1]
sys.path.insert(0, str(ROOT))

T_FALL = 1.0
T_END = 2.0
H = 1e-3
REPEATS = 15


def compile_driver(tmp: Path) -> Path:
    from m03_plant.fmu_build import CC, fmi_header_dir
    exe = tmp / "fmu_step_driver"
    subprocess.run([CC, "-O2", "-std=c99", "-I", str(fmi_header_dir()),
                    str(HERE / "fmu_step_driver.c"), "-o", str(exe), "-ldl"], check=True)
    return exe


def run_ode(model, tmp: Path, x0, u, repeats: int = REPEATS, n: int = 200000) -> float:
    """Seconds per bare generated ode evaluation, [wall, CPU] (each the best of ``repeats``)."""
    import casadi as ca
    from m03_plant.fmu_build import CC
    x, uu, p = (ca.SX.sym(k, m) for k, m in (("x", model.nx), ("u", model.nu), ("p", model.np)))
    f = ca.Function("ode", [x, uu, p], [model.ode(x, uu, p)], {"cse": True})
    d = tmp / "ode"
    d.mkdir(exist_ok=True)
    cg = ca.CodeGenerator("ode_core.c", {"with_header": True, "with_export": False,
                                         "casadi_real": "double", "casadi_int": "long long int"})
    cg.add(f)
    cg.generate(str(d) + "/")
    exe = d / "ode_eval_driver"
    subprocess.run([CC, "-O2", "-std=c99", f"-DNX={model.nx}", f"-DNU={model.nu}",
                    f"-DNP={model.np}", "-I", str(d), str(HERE / "ode_eval_driver.c"),
                    str(d / "ode_core.c"), "-o", str(exe), "-lm"], check=True)
    inp = d / "in.bin"
    inp.write_bytes(np.concatenate([x0, u, model.parameter_values()]).astype(float).tobytes())
    best = np.array([np.inf, np.inf])
    for _ in range(repeats):
        r = subprocess.run([str(exe), str(inp), str(n)], capture_output=True, text=True, check=True)
        w = r.stdout.split()
        best = np.minimum(best, [float(w[1]), float(w[3])])
    return best * 1e-9


def hold_vector(model, motors, q0, gains):
    """The input vector of the benchmark's standing phase (p_des, kp, kd, enable per motor)."""
    u = np.array([v.start for v in model.inputs], dtype=float)
    for m, q, (kp, kd) in zip(motors, q0, gains):
        for k, v in (("p_des", q), ("kp", kp), ("kd", kd), ("enable", 1.0)):
            u[model.index("inputs", f"{m}.{k}")] = v
    return u


def stand_setpoints(model):
    """(motor names, p_des = start angles, kp, kd) from the Python-side model."""
    from m03_plant.demo import HOLD_GAINS, motors_of
    p = np.array(model.parameter_values())
    x0 = np.array(model.initial_state(p)).ravel()
    u0 = np.array([v.start for v in model.inputs])
    y0 = np.array(model.output_fn(x0, u0, p)).ravel()
    motors = motors_of([v.name for v in model.inputs])
    q0 = [float(y0[model.index("outputs", f"{m}.q")]) for m in motors]
    gains = [HOLD_GAINS[next(k for k in HOLD_GAINS if m.startswith(k))] for m in motors]
    return motors, q0, gains, x0


def run_fmu(driver: Path, fmu: Path, substep: float, motors, q0, gains, unzip: Path,
            repeats: int = 1):
    from fmpy import extract, read_model_description
    md = read_model_description(str(fmu))
    if not (unzip / "modelDescription.xml").exists():
        extract(str(fmu), unzipdir=str(unzip))
    vr = {v.name: v.valueReference for v in md.modelVariables}
    states = [v for v in md.modelVariables if v.name.startswith("state.")]
    n = int(round(T_END / H))
    k_fall = int(round(T_FALL / H))
    sets = [f"0:{vr['solver.substep']}={substep!r}"]
    for m, q, (kp, kd) in zip(motors, q0, gains):
        sets += [f"0:{vr[m + '.p_des']}={q!r}", f"0:{vr[m + '.kp']}={kp!r}",
                 f"0:{vr[m + '.kd']}={kd!r}", f"0:b{vr[m + '.enable']}=1",
                 f"0:{vr[m + '.tau_ff']}=0",   # the reference's feed-forward (not the FMU's start)
                 f"{k_fall}:b{vr[m + '.enable']}=0"]
    lib = unzip / "binaries" / "linux64" / f"{md.coSimulation.modelIdentifier}.so"
    out = unzip / f"traj_{substep:g}.bin"
    best = np.array([np.inf, np.inf])
    for _ in range(repeats):
        r = subprocess.run([str(driver), str(lib), md.guid, repr(H), str(n),
                            ",".join(str(v.valueReference) for v in states), str(out), *sets],
                           capture_output=True, text=True)
        if r.returncode != 0:
            raise RuntimeError(f"FMU driver failed: {r.stderr.strip()}")
        w = r.stdout.split()
        best = np.minimum(best, [float(w[1]), float(w[3])])
    X = np.fromfile(out).reshape(n + 1, len(states))
    return best * 1e-9, X


def fmu_scheme(fmu: Path) -> str:
    """The scheme named in the FMU's description ("... Fixed-step <scheme> solver ...")."""
    from fmpy import read_model_description
    desc = read_model_description(str(fmu)).description or ""
    words = desc.split("Fixed-step ", 1)
    return words[1].split()[0] if len(words) > 1 else "?"


def run_mujoco(model_name: str, timestep: float, motors, q0, gains, x0, repeats: int = 1):
    import mujoco
    from mujoco import rollout
    from m03_plant import mjcf
    m = mujoco.MjModel.from_xml_string(mjcf.generate(model_name, timestep=timestep))
    d = mujoco.MjData(m)
    nq = m.nq
    d.qpos[:] = x0[:nq]
    d.qvel[:] = 0.0
    mujoco.mj_forward(m, d)
    act = [m.actuator(mname).id for mname in motors]
    ctrl = np.zeros(m.nu)
    for a, q, (kp, kd) in zip(act, q0, gains):
        ctrl[a] = q
        m.actuator_gainprm[a, 0] = kp
        m.actuator_biasprm[a, 1] = -kp
        m.actuator_biasprm[a, 2] = -kd
    spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
    state0 = np.empty(mujoco.mj_stateSize(m, spec))
    mujoco.mj_getState(m, d, state0, spec)
    n_stand = int(round(T_FALL / timestep))
    n_fall = int(round((T_END - T_FALL) / timestep))

    m_fall = mujoco.MjModel.from_xml_string(mjcf.generate(model_name, timestep=timestep))
    for a in act:   # motors disabled: zero gains, zero torque
        m_fall.actuator_gainprm[a, 0] = 0.0
        m_fall.actuator_biasprm[a, 1] = 0.0
        m_fall.actuator_biasprm[a, 2] = 0.0
    u_stand = np.tile(ctrl, (n_stand, 1))
    u_fall = np.tile(ctrl, (n_fall, 1))

    def both_phases():
        s1, _ = rollout.rollout(m, d, state0, u_stand)
        s2, _ = rollout.rollout(m_fall, d, s1[0, -1], u_fall)
        return np.vstack([state0[None], s1[0], s2[0]])

    best = np.array([np.inf, np.inf])          # [wall, CPU] seconds per step
    states = None
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        states = both_phases()
        best = np.minimum(best, [(time.perf_counter() - t0) / (n_stand + n_fall),
                                 (time.process_time() - c0) / (n_stand + n_fall)])
    if timestep >= 1e-4:
        # rollout's per-call overhead can exceed a plain mj_step loop's: keep MuJoCo's best.
        for _ in range(repeats):
            mujoco.mj_setState(m, d, state0, spec)
            t0, c0 = time.perf_counter(), time.process_time()
            for _ in range(n_stand):
                mujoco.mj_step(m, d)
            best = np.minimum(best, [(time.perf_counter() - t0) / n_stand,
                                     (time.process_time() - c0) / n_stand])
    # FULLPHYSICS state: [time, qpos, qvel, act, ...]
    return best, states[:, 1:1 + nq], states[:, 1 + nq:1 + nq + m.nv]


def _callgrind_refs(cmd: list[str]) -> int:
    """Instructions executed by ``cmd`` under valgrind's callgrind (its "I refs" total)."""
    r = subprocess.run(["valgrind", "--tool=callgrind", "--callgrind-out-file=/dev/null", *cmd],
                       capture_output=True, text=True)
    if r.returncode != 0:
        raise RuntimeError(f"callgrind of {cmd[0]} failed: {r.stderr.strip()[-400:]}")
    for line in r.stderr.splitlines():
        if "refs:" in line:
            return int(line.split()[-1].replace(",", ""))
    raise RuntimeError(f"no instruction count in callgrind's output for {cmd[0]}")


def callgrind_per_step(driver: Path, fmu: Path, motors, q0, gains, unzip: Path,
                       counts=(500, 1500)) -> tuple[float, float]:
    """(FMU, MuJoCo) machine instructions per 1 ms step, standing with the motors holding."""
    from fmpy import read_model_description
    md = read_model_description(str(fmu))
    vr = {v.name: v.valueReference for v in md.modelVariables}
    states = ",".join(str(v.valueReference) for v in md.modelVariables if v.name.startswith("state."))
    sets = [f"0:{vr['solver.substep']}={read_start(md, 'solver.substep')!r}"]
    for m, q, (kp, kd) in zip(motors, q0, gains):
        sets += [f"0:{vr[m + '.p_des']}={q!r}", f"0:{vr[m + '.kp']}={kp!r}",
                 f"0:{vr[m + '.kd']}={kd!r}", f"0:b{vr[m + '.enable']}=1",
                 f"0:{vr[m + '.tau_ff']}=0"]
    lib = unzip / "binaries" / "linux64" / f"{md.coSimulation.modelIdentifier}.so"
    fmu_refs = [_callgrind_refs([str(driver), str(lib), md.guid, repr(H), str(n), states,
                                 str(unzip / "cg.bin"), *sets]) for n in counts]
    mj_refs = [_callgrind_refs([sys.executable, str(Path(__file__).resolve()), "--mujoco-rollout",
                                str(n)]) for n in counts]
    dn = counts[1] - counts[0]
    return (fmu_refs[1] - fmu_refs[0]) / dn, (mj_refs[1] - mj_refs[0]) / dn


def read_start(md, name: str) -> float:
    return float(next(v.start for v in md.modelVariables if v.name == name))


def mujoco_rollout_only(n: int) -> None:
    """``n`` MuJoCo steps of the benchmark's standing phase in one ``rollout`` call (the child
    process that ``--callgrind`` counts)."""
    import mujoco
    from mujoco import rollout
    from m03_plant import mjcf, models
    motors, q0, gains, x0 = stand_setpoints(models.build("m03"))
    m = mujoco.MjModel.from_xml_string(mjcf.generate("m03", timestep=H))
    d = mujoco.MjData(m)
    d.qpos[:] = x0[:m.nq]
    mujoco.mj_forward(m, d)
    for a, q, (kp, kd) in zip([m.actuator(name).id for name in motors], q0, gains):
        d.ctrl[a] = q
        m.actuator_gainprm[a, 0] = kp
        m.actuator_biasprm[a, 1] = -kp
        m.actuator_biasprm[a, 2] = -kd
    spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
    s0 = np.empty(mujoco.mj_stateSize(m, spec))
    mujoco.mj_getState(m, d, s0, spec)
    rollout.rollout(m, d, s0, np.tile(d.ctrl.copy(), (n, 1)))


def errors(q, q_ref, k_fall):
    """Max |q error| over the standing phase, the first 0.5 s of the fall (before the chaotic
    tumbling after the first impacts, where any two simulations part ways), and the whole run."""
    e = np.abs(q - q_ref).max(axis=1)
    k_early = k_fall + int(round(0.5 / H))
    return {"stand": float(e[:k_fall + 1].max()), "fall": float(e[:k_early + 1].max()),
            "all": float(e.max()), "rms": float(np.sqrt(np.mean((q - q_ref) ** 2)))}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--fmu-dir", type=Path, default=ROOT / "build" / "fmu")
    ap.add_argument("--callgrind", action="store_true",
                    help="also count machine instructions per step with valgrind (minutes)")
    ap.add_argument("--mujoco-rollout", type=int, default=None, help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.mujoco_rollout is not None:
        mujoco_rollout_only(a.mujoco_rollout)
        return 0
    fmu = a.fmu_dir / "m03_fmi2.fmu"
    if not fmu.is_file():
        print(f"bench_fmu: {fmu} missing; run `make fmu`", file=sys.stderr)
        return 1
    from m03_plant import models
    model = models.build("m03")
    motors, q0, gains, x0 = stand_setpoints(model)
    nq = 13
    k_fall = int(round(T_FALL / H))
    with tempfile.TemporaryDirectory(prefix="m03_bench_") as tmp:
        tmp = Path(tmp)
        driver = compile_driver(tmp)
        unzip = tmp / "fmu"
        sec_ref, X_ref = run_fmu(driver, fmu, 1e-5, motors, q0, gains, unzip)
        _, mj_q_fine, _ = run_mujoco("m03", 1e-5, motors, q0, gains, x0)
        mj_ref = mj_q_fine[::100]
        # Interleaved repetitions, best of each: the machine is shared and its load drifts.
        subs = (1e-3, 5e-4)
        best = {s: np.array([np.inf, np.inf]) for s in subs}
        mj_sec = np.array([np.inf, np.inf])
        traj = {}
        for _ in range(REPEATS):
            sec, mj_q, _ = run_mujoco("m03", H, motors, q0, gains, x0)
            mj_sec = np.minimum(mj_sec, sec)
            for sub in subs:
                sec, traj[sub] = run_fmu(driver, fmu, sub, motors, q0, gains, unzip)
                best[sub] = np.minimum(best[sub], sec)
        fmu_rows = [(sub, best[sub], errors(traj[sub][:, :nq], X_ref[:, :nq], k_fall))
                    for sub in subs]
        ode_sec = run_ode(model, tmp, x0, hold_vector(model, motors, q0, gains))
        cg = callgrind_per_step(driver, fmu, motors, q0, gains, unzip) if a.callgrind else None
    scheme = fmu_scheme(fmu)
    mj_err = errors(mj_q, mj_ref, k_fall)

    print(f"M03, 1 ms communication step, {T_END:g} s (stand, motors off at {T_FALL:g} s); "
          f"best of {REPEATS}; times as CPU time of the benchmarking process (wall clock in "
          f"brackets); max |q error| over 13 coordinates vs own 10-us reference")
    print(f"  MuJoCo {mujoco_version()} Euler (best of rollout / mj_step loop): "
          f"{1 / mj_sec[1]:8.0f} steps/s ({mj_sec[1] * 1e6:6.2f} us/step [{mj_sec[0] * 1e6:6.2f}])  "
          f"err stand {mj_err['stand']:.2e}  fall(1-1.5 s) {mj_err['fall']:.2e}  "
          f"all {mj_err['all']:.2e}  min base.z {mj_q[:, 1].min():.3f} m")
    for sub, sec, err in fmu_rows:
        n_sub = int(np.ceil(H / sub - 1e-12))
        print(f"  FMU doStep, {scheme}, sub-step {sub * 1e3:g} ms: {1 / sec[1]:8.0f} steps/s "
              f"({sec[1] * 1e6:6.2f} us/step [{sec[0] * 1e6:6.2f}])  err stand {err['stand']:.2e}  "
              f"fall(1-1.5 s) {err['fall']:.2e}  all {err['all']:.2e}  min base.z "
              f"{traj[sub][:, 1].min():.3f} m  ratio FMU/MuJoCo {mj_sec[1] / sec[1]:.2f}x "
              f"[{mj_sec[0] / sec[0]:.2f}x]  doStep = {sec[1] / ode_sec[1]:.1f} ode evaluations "
              f"({sec[1] / n_sub / ode_sec[1]:.1f} per sub-step)")
    print(f"  bare generated ode evaluation (CasADi C, -O2): {ode_sec[1] * 1e6:.3f} us "
          f"[{ode_sec[0] * 1e6:.3f}]")
    if cg is not None:
        print(f"  callgrind, standing, default solver.substep: FMU doStep + state reads {cg[0]:.0f} "
              f"instructions, MuJoCo step {cg[1]:.0f}: ratio {cg[1] / cg[0]:.2f}x")
    return 0


def mujoco_version() -> str:
    import mujoco
    return mujoco.__version__


if __name__ == "__main__":
    raise SystemExit(main())
