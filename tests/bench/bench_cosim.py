"""Benchmark of the co-simulation (`make demo`'s run): lockstep speed against the plant alone.

1. The demo co-simulation: the M03 FMU behind six emulated AK80-9s, four joint encoders and the
   IMU (500 Hz) on the lockstep bus, ``python -m m03_ctrl`` (squat, 200 Hz) in its own process,
   1 ms master step, bit-exact frame timing: `make demo`'s run (the Case 3 squat, ``virtual_leg``
   with the 3 kg payload; :func:`demo_wiring`). Its real-time factor (simulated s per wall s, from
   the controller joining to the end), with the master's and the controller's CPU time; placed
   as `make demo` places it (master and controller on one CPU, ``--cpu auto``), ``--runs`` times
   (5; the median, its range, each run), and once more where the OS puts them.
2. The peer, after each of those runs: the plant-only fmpy loop — the same FMU, the same 1 ms step, the
   same inputs written and every output read per step through the master's own FmuPort calls
   (fmpy's FMI functions by value reference, called from the compiled per-step path), no bus.
3. The controller process reports its own tick phases (its summary JSON).
4. Where valgrind is installed (``--no-callgrind`` skips it), what ``--callgrind`` prints.

``--callgrind`` alone counts the master's machine instructions per control period (valgrind's
callgrind, load-independent: this machine's wall and CPU times move by tens of % with the other
jobs on it): the demo co-simulation with the master under callgrind, its counters zeroed when the
loop starts and dumped when it ends (``callgrind_control``), the controller outside valgrind
(lockstep: the run is the same however slow the master is). It also says where they go: the
dump's inclusive count of each part's compiled entry point (the per-frame path is compiled by
Cython, ``can_emulator.compiled``, so a Python-level profile sees none of it), per period —
the FMU's steps, the sensor nodes' polls, the AK80-9 nodes' commands and timer polls, the bus
model's arbitration and its frames' completion, the socket transport both ways — and the rest
(the lockstep loop itself, the master's Python: FMU step glue and recording, event dispatch).

Usage: python tests/bench/bench_cosim.py [--fmu-dir DIR] [--seconds S] [--runs N] [--callgrind | --no-callgrind]
"""
from __future__ import annotations

import argparse
import atexit
import functools
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from can_emulator.cosim import CoSimulation, RunOptions
from can_emulator.fmu_port import FmuPort
from can_emulator.wiring import load_wiring

ROOT = Path(__file__).resolve().parents[2]
DEMO_SPEC = ROOT / "m03_ctrl" / "experiments" / "squat.toml"
DEMO_RUN = "case3_payload"        # the run `make demo` makes (Makefile: --only case3_payload)


@functools.lru_cache(maxsize=None)
def demo_wiring() -> Path:
    """The wiring of `make demo`'s run: the experiment spec's base wiring with the run's start
    values (the 3 kg payload) and controller arguments (virtual_leg, its gains), as
    m03_ctrl.experiments.run derives it, in a file that lasts as long as this process."""
    from m03_ctrl.experiments.run import run_wiring
    text = run_wiring(DEMO_SPEC, DEMO_RUN)
    folder = Path(tempfile.mkdtemp(prefix="m03-bench-"))
    atexit.register(shutil.rmtree, folder, ignore_errors=True)
    path = folder / f"{DEMO_RUN}.toml"
    path.write_text(text)
    return path


def _cosim(fmu: Path, out: Path, seconds: float, cpu: int | None = None) -> dict:
    bound = load_wiring(demo_wiring()).bind(fmu_path=fmu)
    values = dict(channel=bound.bus.get("channel") or "m03", interface="can_emulator",
                  duration=f"{seconds:g}", log=str(out / "controller.csv"), run=str(out), seed="0")
    opts = RunOptions(out=out, duration=seconds, controller=bound.controller_command(**values),
                      progress=False, figures=False, cpu=cpu)
    return CoSimulation(bound, fmu, opts).run()


def _plant_only(fmu: Path, seconds: float) -> float:
    """Steps per wall second of the plain fmpy loop over the same FMU and variables."""
    bound = load_wiring(demo_wiring()).bind(fmu_path=fmu)
    inputs = [(vb.name, vb.vr, vb.type) for mb in bound.motors for vb in mb.command.values()]
    port = FmuPort(fmu, inputs, bound.record_vars, step=1e-3, stop_time=seconds + 1)
    y = np.zeros(len(bound.record_vars))
    u = np.zeros(len(inputs))
    port.read(y)
    n = int(round(seconds / 1e-3))
    t0 = time.perf_counter()
    for _ in range(n):
        port.set_inputs(u)
        port.step_read(1e-3, y)     # (the master's calls: compiled, one ctypes call each)
    dt = time.perf_counter() - t0
    port.close()
    return n / dt


# where the master's instructions go: each part by its compiled entry points (a class's method
# as Cython names its C function and its Python wrapper; the largest inclusive count of those
# is the part's), or by FMI functions (summed); the parts do not nest in one another
CG_PARTS = (
    ("FMU steps (doStep, getters and setters)",
     ("fmi3DoStep", "fmi3GetFloat64", "fmi3SetFloat64", "fmi3SetBoolean",
      "fmi2DoStep", "fmi2GetReal", "fmi2SetReal", "fmi2SetBoolean"), ()),
    ("sensor nodes' polls (SensorGroup.poll_at, with their frames' local sends)", (),
     (("SensorGroup", "poll_at"),)),
    ("AK80-9 nodes' commands, delivery to reply queued (AkNodeHost.receive)", (),
     (("AkNodeHost", "receive"),)),
    ("AK80-9 nodes' timer polls (AkNodeHost.due)", (), (("AkNodeHost", "due"),)),
    ("bus model: arbitration and transmission (BusModel._arbitrate)", (),
     (("BusModel", "_arbitrate"),)),
    ("bus model: frames completed: statistics, frame record (BusModel._complete)", (),
     (("BusModel", "_complete"),)),
    ("socket transport in: the controller's datagrams (BusServer._poll_sockets)", (),
     (("BusServer", "_poll_sockets"),)),
    ("socket transport out: frames and wake-ups (BusServer._hand_frame, ._wake)", (),
     (("BusServer", "_hand_frame"), ("BusServer", "_wake"))),
)
# (in the parts above, not apart: a local node's frame queued, BusModel.local_send_frame)
CG_NESTED = (("(within the sensor and AK80-9 parts) nodes' frames queued (local_send_frame)",
              (("BusModel", "local_send_frame"),)),
             ("(the FMU part and its glue in the rest) the master's steps (FmuStepper.step)",
              (("FmuStepper", "step"),)))


def _inclusive(dump: Path) -> dict[str, int]:
    """Function name -> inclusive instructions, from callgrind_annotate."""
    out = subprocess.run(["callgrind_annotate", "--inclusive=yes", "--threshold=100", str(dump)],
                         capture_output=True, text=True, check=True).stdout
    incl = {}
    for m in re.finditer(r"^\s*([\d,]+) \([ \d.]+%\)\s+\S*?:(\S+)", out, re.M):
        name, n = m.group(2), int(m.group(1).replace(",", ""))
        incl[name] = max(n, incl.get(name, 0))
    return incl


def _method_count(incl: dict[str, int], cls: str, method: str) -> int:
    """The largest inclusive count among the C functions Cython made of ``cls.method`` (its C
    method, its Python wrapper: ``...<cls>_<n><method>``)."""
    pat = re.compile(r"\d" + re.escape(cls) + r"_\d*" + re.escape(method) + "$")
    return max((n for name, n in incl.items() if pat.search(name)), default=0)


def _breakdown(dump: Path, total: int) -> list[tuple[str, int]]:
    """(part, inclusive instructions) per CG_PARTS, the rest, and CG_NESTED."""
    incl = _inclusive(dump)
    rows = []
    for name, fmi, methods in CG_PARTS:
        n = sum(incl.get(f, 0) for f in fmi) + sum(_method_count(incl, c, m) for c, m in methods)
        rows.append((name, n))
    rows.append(("the rest: lockstep loop, event dispatch, the FMU step's glue, the master's "
                 "Python", total - sum(n for _name, n in rows)))
    for name, methods in CG_NESTED:
        rows.append((name, sum(_method_count(incl, c, m) for c, m in methods)))
    return rows


def _callgrind_inner(fmu: Path, seconds: float) -> None:
    """(Run under callgrind by :func:`_callgrind`.) The co-simulation, its loop alone counted."""
    with tempfile.TemporaryDirectory() as d:
        out = Path(d) / "run"
        bound = load_wiring(demo_wiring()).bind(fmu_path=fmu)
        values = dict(channel=bound.bus.get("channel") or "m03", interface="can_emulator",
                      duration=f"{seconds:g}", log=str(out / "controller.csv"), run=str(out),
                      seed="0")
        sim = CoSimulation(bound, fmu, RunOptions(
            out=out, duration=seconds, controller=bound.controller_command(**values),
            progress=False, figures=False))
        loop = sim._loop

        def counted_loop(*args):
            me = str(os.getpid())
            subprocess.run(["callgrind_control", "-z", me], capture_output=True, check=True)
            try:
                return loop(*args)
            finally:
                subprocess.run(["callgrind_control", "-d", "loop", me], capture_output=True,
                               check=True)
        sim._loop = counted_loop
        s = sim.run()
        print(json.dumps({"frames": s["frames"], "simulated_time_s": s["simulated_time_s"],
                          "compiled": {k: Path(v).name for k, v in s.get("compiled", {}).items()}}))


def _callgrind(fmu: Path, seconds: float) -> tuple[int, dict, list]:
    """Machine instructions of the master's loop (callgrind), the run's frames and time, and
    where the instructions went (:func:`_breakdown`)."""
    with tempfile.TemporaryDirectory() as d:
        base = Path(d) / "cg"
        r = subprocess.run(["valgrind", "--tool=callgrind", f"--callgrind-out-file={base}.%p",
                            sys.executable, str(Path(__file__).resolve()), "--fmu-dir",
                            str(fmu.parent), "--seconds", str(seconds), "--_callgrind-inner"],
                           capture_output=True, text=True)
        if r.returncode != 0:
            raise RuntimeError(f"callgrind run failed: {r.stderr.strip()[-600:]}")
        run = json.loads(r.stdout.strip().splitlines()[-1])
        for dump in Path(d).glob("cg.*.*"):      # the dump at the loop's end: "<base>.<pid>.1"
            text = dump.read_text(errors="replace")
            if "Trigger: dump loop" in text:
                m = re.search(r"^summary:\s*(\d+)", text, re.M)
                if m:
                    total = int(m.group(1))
                    return total, run, _breakdown(dump, total)
        raise RuntimeError("no callgrind dump of the loop (is callgrind_control installed?)")




def _print_callgrind(refs: int, run: dict, parts: list) -> None:
    periods = run["simulated_time_s"] / 0.005
    print(f"master loop under callgrind ({run['simulated_time_s']:g} s simulated, "
          f"{run['frames']} frames): {refs / periods / 1e6:.3f} M instructions per 5 ms "
          f"period ({refs / run['frames'] / 1e3:.1f} k per frame, all parts; compiled "
          f"modules: {run['compiled']})")
    print("where they go (inclusive instructions per 5 ms period):")
    for name, n in parts:
        print(f"  {name:92s} {n / periods / 1e3:7.1f} k  {100 * n / refs:5.1f} %")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--fmu-dir", default="build/fmu")
    ap.add_argument("--seconds", type=float, default=5.0)
    ap.add_argument("--runs", type=int, default=5,
                    help="timed co-simulation runs (each followed by a peer run): this VM's "
                         "speed moves by ~15 %% from run to run; the median and range are given")
    ap.add_argument("--callgrind", action="store_true",
                    help="count the master's instructions per control period instead (valgrind)")
    ap.add_argument("--no-callgrind", action="store_true",
                    help="without the instruction count and breakdown after the timed runs")
    ap.add_argument("--_callgrind-inner", action="store_true", help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    fmu = Path(a.fmu_dir) / "m03_fmi3.fmu"
    if a._callgrind_inner:
        _callgrind_inner(fmu, a.seconds)
        return 0
    if a.callgrind:
        seconds = min(a.seconds, 0.4)     # (under valgrind the master runs ~50x slower)
        _print_callgrind(*_callgrind(fmu, seconds))
        return 0
    if a.runs < 1:
        ap.error("--runs: at least 1")
    load = os.getloadavg()
    runs = []                        # (co-simulation summary, its tick summary, peer steps/s)
    with tempfile.TemporaryDirectory() as d:
        for i in range(a.runs):      # (alternated with the peer: both see the same minute)
            out = Path(d) / f"run{i}"
            s = _cosim(fmu, out, a.seconds, cpu=min(os.sched_getaffinity(0)))
            tick_file = out / "controller.csv.summary.json"
            runs.append((s, json.loads(tick_file.read_text()) if tick_file.is_file() else None,
                         _plant_only(fmu, a.seconds)))
        s_free = _cosim(fmu, Path(d) / "free", a.seconds)
    # the run of the median real-time factor stands for all in the per-run figures below
    by_rtf = sorted(runs, key=lambda r: r[0]["real_time_factor"])
    s, tick, plant_sps = by_rtf[len(by_rtf) // 2]
    rtfs = [r[0]["real_time_factor"] for r in by_rtf]
    ratios = sorted(r[0]["real_time_factor"] / (r[2] * 1e-3) for r in runs)
    rtf = s["real_time_factor"]
    ctrl = s["participants"]["controller"]
    print(f"load average {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}")
    print(f"co-simulation (lockstep, 6 motors + 5 sensor nodes, controller process at 200 Hz): "
          f"{a.seconds:g} s simulated in {s['wall_time_s']:.2f} s = {rtf:.2f}x real time "
          f"(the median of {a.runs} runs; {s['frames']} frames; master CPU "
          f"{s['master_cpu_time_s']:.2f} s, controller CPU "
          f"{ctrl.get('cpu_time_s', float('nan')):.2f} s incl. its start-up; master and "
          f"controller on CPU {s['cpu']}, as make demo runs them)")
    print(f"its {a.runs} runs: {' '.join(f'{x:.2f}' for x in rtfs)}x real time "
          f"({sum(x >= 20 for x in rtfs)} of {a.runs} >= 20x)")
    print(f"the same where the OS puts them (no --cpu): {s_free['wall_time_s']:.2f} s = "
          f"{s_free['real_time_factor']:.2f}x real time")
    print(f"plant-only fmpy loop, same FMU and step: {plant_sps:.0f} steps/s = "
          f"{plant_sps * 1e-3:.1f}x real time (after the median run)")
    print(f"ratio co-simulation / plant alone: {ratios[len(ratios) // 2]:.3f} (median; "
          f"{ratios[0]:.3f}-{ratios[-1]:.3f})")
    periods = a.seconds / 0.005
    print(f"per 5 ms control period: {1e6 * s['wall_time_s'] / periods:.0f} us wall, master "
          f"{1e6 * s['master_cpu_time_s'] / periods:.0f} us CPU")
    print(f"CPU per simulated second (less sensitive to load than wall time): master "
          f"{s['master_cpu_time_s'] / a.seconds:.3f} s, controller "
          f"{ctrl.get('cpu_time_s', float('nan')) / a.seconds:.3f} s (incl. its start-up)")
    if tick:
        ph = tick["phase_us"]
        print(f"controller tick (its own summary, mean wall us per tick): "
              f"{tick['tick_us']['mean']:.0f} = receive {ph['receive']['mean']:.0f} + compute "
              f"{tick['compute_us']['mean']:.0f} + pack/send {ph['pack_send']['mean']:.0f} + log "
              f"{ph['log']['mean']:.0f}; busy {tick['tick_us']['mean'] * 200e-6:.3f} s per "
              f"simulated second")
        if tick.get("cpu_us_per_period") is not None:
            print(f"controller CPU per period (its process, the whole loop incl. its socket "
                  f"calls; less sensitive to load than wall time): {tick['cpu_us_per_period']:.0f} us")
    # where the master's time goes: by instructions (compiled code has no Python frames for a
    # sampling profile to see)
    if a.no_callgrind or not (shutil.which("valgrind") and shutil.which("callgrind_control")):
        print("where the master's instructions go: --callgrind (needs valgrind)")
    else:
        _print_callgrind(*_callgrind(fmu, min(a.seconds, 0.4)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
