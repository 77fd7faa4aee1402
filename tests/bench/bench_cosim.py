"""Benchmark of the co-simulation (`make demo`'s run): lockstep speed against the plant alone.

1. The demo co-simulation: the M03 FMU behind six emulated AK80-9s, four joint encoders and the
   IMU (500 Hz) on the lockstep bus, ``python -m m03_ctrl`` (squat, 200 Hz) in its own process,
   1 ms master step, bit-exact frame timing. Its real-time factor (simulated s per wall s, from
   the controller joining to the end), with the master's and the controller's CPU time.
2. The peer, in the same run: the plant-only fmpy loop — the same FMU, the same 1 ms step, the
   same inputs written and every output read per step through fmpy's low-level API, no bus.
3. Where the master's time goes: a cProfile of a shorter co-simulation, summed by part (bus model,
   nodes, FMU calls, recording, the socket to the controller), per simulated second.

Usage: python tests/bench/bench_cosim.py [--fmu-dir DIR] [--seconds S]
"""
from __future__ import annotations

import argparse
import cProfile
import json
import os
import pstats
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from can_emulator.cosim import CoSimulation, RunOptions
from can_emulator.fmu_port import FmuPort
from can_emulator.wiring import load_wiring

WIRING = Path(__file__).resolve().parents[2] / "can_emulator" / "wirings" / "m03.toml"


def _cosim(fmu: Path, out: Path, seconds: float, profile: bool = False):
    bound = load_wiring(WIRING).bind(fmu_path=fmu)
    values = dict(channel=bound.bus.get("channel") or "m03", interface="can_emulator",
                  duration=f"{seconds:g}", log=str(out / "controller.csv"), run=str(out), seed="0")
    opts = RunOptions(out=out, duration=seconds, controller=bound.controller_command(**values),
                      progress=False, figures=False)
    sim = CoSimulation(bound, fmu, opts)
    if not profile:
        return sim.run(), None
    prof = cProfile.Profile()
    prof.enable()
    s = sim.run()
    prof.disable()
    return s, prof


def _plant_only(fmu: Path, seconds: float) -> float:
    """Steps per wall second of the plain fmpy loop over the same FMU and variables."""
    bound = load_wiring(WIRING).bind(fmu_path=fmu)
    inputs = [(vb.name, vb.vr, vb.type) for mb in bound.motors for vb in mb.command.values()]
    port = FmuPort(fmu, inputs, bound.record_vars, step=1e-3, stop_time=seconds + 1)
    y = np.zeros(len(bound.record_vars))
    u = np.zeros(len(inputs))
    port.read(y)
    n = int(round(seconds / 1e-3))
    t0 = time.perf_counter()
    for _ in range(n):
        port.set_inputs(u)
        port.step(1e-3)
        port.read(y)
    dt = time.perf_counter() - t0
    port.close()
    return n / dt


PARTS = (("waiting for the controller", ("select.select", "select.poll", "poll' of")),
         ("bus model", ("bus_model.py",)), ("socket transport", ("bus_server.py", "socket")),
         ("AK80-9 nodes", ("ak_node.py", "ak_protocol.py")), ("sensor nodes", ("sensor_",)),
         ("FMU calls", ("fmu_port.py",)), ("master glue", ("cosim.py",)),
         ("python-can Message / log", ("message.py", "canutils.py")),
         ("numpy", ("numpy",)), ("figures / CSV at the end", ("matplotlib", "_npyio")))


def _breakdown(prof: cProfile.Profile, sim_s: float) -> list[tuple[str, float]]:
    st = pstats.Stats(prof)
    totals = {name: 0.0 for name, _ in PARTS}
    other = 0.0
    for (fname, _line, func), (_cc, _nc, tt, _ct, _callers) in st.stats.items():
        for name, keys in PARTS:
            if any(k in fname or k in func for k in keys):
                totals[name] += tt
                break
        else:
            other += tt
    rows = [(k, v / sim_s) for k, v in totals.items()]
    rows.append(("other", other / sim_s))
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--fmu-dir", default="build/fmu")
    ap.add_argument("--seconds", type=float, default=5.0)
    a = ap.parse_args(argv)
    fmu = Path(a.fmu_dir) / "m03_fmi3.fmu"
    load = os.getloadavg()
    with tempfile.TemporaryDirectory() as d:
        s, _ = _cosim(fmu, Path(d) / "run", a.seconds)
        tick_file = Path(d) / "run" / "controller.csv.summary.json"
        tick = json.loads(tick_file.read_text()) if tick_file.is_file() else None
        plant_sps = _plant_only(fmu, a.seconds)
        s2, prof = _cosim(fmu, Path(d) / "prof", min(2.0, a.seconds), profile=True)
    rtf = s["real_time_factor"]
    ctrl = s["participants"]["controller"]
    print(f"load average {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}")
    print(f"co-simulation (lockstep, 6 motors + 5 sensor nodes, controller process at 200 Hz): "
          f"{a.seconds:g} s simulated in {s['wall_time_s']:.2f} s = {rtf:.2f}x real time "
          f"({s['frames']} frames; master CPU {s['master_cpu_time_s']:.2f} s, controller CPU "
          f"{ctrl.get('cpu_time_s', float('nan')):.2f} s incl. its start-up)")
    print(f"plant-only fmpy loop, same FMU and step: {plant_sps:.0f} steps/s = "
          f"{plant_sps * 1e-3:.1f}x real time")
    print(f"ratio co-simulation / plant alone: {rtf / (plant_sps * 1e-3):.3f}")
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
    print(f"where the master's time goes (cProfile of {s2['simulated_time_s']:g} s, own time per "
          f"simulated second, inflated by the profiler):")
    for name, sec in _breakdown(prof, s2["simulated_time_s"]):
        print(f"  {name:28s} {1e3 * sec:8.1f} ms")
    return 0


if __name__ == "__main__":
    sys.exit(main())
