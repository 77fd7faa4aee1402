"""Benchmark of `m03 sweep`: its throughput on a LocalCluster against one run alone, same run.

1. One run alone: the sweep's own run path (``execute_run``: an ``m03 cosim`` subprocess, the
   run folder, the marker) without Dask, for the base run (default: the M03 squat of the demo,
   ``m03_ctrl`` in its own process, lockstep, 2 s simulated). Its wall time gives runs per minute
   alone; its start-up (interpreter, imports, FMU, controller joining) is the part of a run
   that is not simulation.
2. The same run N times (seeds 0..N-1: identical work, distinct runs) as one sweep on a new
   LocalCluster of W workers (one thread each): runs per minute with and without the cluster's
   start, and the ratio to the run alone.
3. Where a run's CPU goes: the master's CPU and the controller's per wall second of the run
   (why one thread per worker).

Printed with the load average before and after, the dask version and the commit.
Usage: python tests/bench/bench_sweep.py [--fmu-dir DIR] [--wiring m03] [--duration 2]
                                         [--runs 4] [--workers 2]
"""
from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def _load() -> str:
    return open("/proc/loadavg").read().split()[0] if os.path.exists("/proc/loadavg") else "?"


def _commit() -> str:
    try:
        return subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"],
                              capture_output=True, text=True).stdout.strip() or "?"
    except OSError:
        return "?"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--fmu-dir", default=os.environ.get("M03_FMU_DIR", str(ROOT / "build" / "fmu")))
    ap.add_argument("--wiring", default="m03", help="shipped wiring (default m03)")
    ap.add_argument("--duration", type=float, default=2.0, help="simulated s per run")
    ap.add_argument("--runs", type=int, default=4, help="runs in the sweep")
    ap.add_argument("--workers", type=int, default=2, help="LocalCluster workers")
    args = ap.parse_args(argv)

    import dask
    from can_emulator import sweep as sw

    fmu = Path(args.fmu_dir).resolve() / f"{args.wiring}_fmi3.fmu"
    tmp = Path(tempfile.mkdtemp(prefix="bench-sweep-"))
    spec = tmp / "sweep.toml"
    seeds = ", ".join(str(i) for i in range(args.runs))
    spec.write_text(f'[sweep]\nname = "bench"\n[base]\nwiring = "{args.wiring}"\nfmu = "{fmu}"\n'
                    f'duration = {args.duration}\nfigures = false\n[grid]\nseed = [{seeds}]\n')
    s = sw.load_spec(spec)
    load0 = _load()
    print(f"bench_sweep: commit {_commit()}, {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}, "
          f"dask {dask.__version__}, {os.cpu_count()} CPUs, load average {load0} before")
    print(f"  run: wiring {args.wiring}, {args.duration:g} s simulated, lockstep, "
          f"controller {' '.join(s.runs[0].command[1:4])} ...")

    # 1. one run alone (the sweep's run path, no Dask)
    alone_out = tmp / "alone"
    t0 = time.monotonic()
    m = sw.execute_run(sw.make_task(s, s.runs[0], alone_out))
    t_alone = time.monotonic() - t0
    summ = sw._read_summary(alone_out / "runs" / s.runs[0].name)
    if m["status"] != "ok":
        print(f"  the run alone failed: {m['error']}")
        return 1
    ctrl = summ["participants"]["controller"]
    wall = summ["wall_time_s"]
    print(f"  one run alone: {t_alone:.2f} s wall = {60 / t_alone:.1f} runs/min "
          f"(simulation loop {wall:.2f} s, {summ['real_time_factor']:.2f}x real time; "
          f"the rest, {t_alone - wall:.2f} s, is start-up: interpreter, imports, FMU, controller "
          f"joining {summ['startup_wall_time_s']:.2f} s, and the run folder)")
    print(f"  its CPU: master {summ['master_cpu_time_s']:.2f} s + controller "
          f"{ctrl.get('cpu_time_s', float('nan')):.2f} s over the {wall:.2f} s loop = "
          f"{(summ['master_cpu_time_s'] + ctrl.get('cpu_time_s', 0)) / wall:.2f} cores")

    t0 = time.monotonic()
    subprocess.run([sys.executable, "-c", "import can_emulator.cosim, can_emulator.wiring, fmpy"],
                   check=True)
    t_import = time.monotonic() - t0
    print(f"  of which a fresh interpreter importing the co-simulation: {t_import:.2f} s (the "
          f"price of a subprocess per run)")

    # 2. the sweep on a LocalCluster
    from distributed import Client, LocalCluster
    t0 = time.monotonic()
    with dask.config.set({"distributed.scheduler.allowed-failures": 1}):
        cluster = LocalCluster(n_workers=args.workers, threads_per_worker=1, processes=True,
                               dashboard_address=None, silence_logs=40)
    client = Client(cluster)
    t_cluster = time.monotonic() - t0
    try:
        t1 = time.monotonic()
        res = sw.run_sweep(s, tmp / "sweep", client=client, progress=False, log=lambda _s: None)
        t_sweep = time.monotonic() - t1
    finally:
        client.close()
        cluster.close()
    n_ok = len(res.rows) - len(res.failed)
    rpm = 60 * args.runs / t_sweep
    rpm_all = 60 * args.runs / (t_sweep + t_cluster)
    rtf = [r.get("real_time_factor") for r in res.rows if r.get("real_time_factor")]
    rtf_text = f"{min(rtf):.2f}-{max(rtf):.2f}" if rtf else "-"
    print(f"  sweep: {args.runs} runs ({n_ok} ok) on {args.workers} workers in {t_sweep:.2f} s = "
          f"{rpm:.1f} runs/min ({rpm_all:.1f} counting the cluster's start, {t_cluster:.1f} s); "
          f"ratio to the run alone {rpm / (60 / t_alone):.2f} (at most {args.workers}, given a "
          f"free core per worker); real-time factor per run {rtf_text}")
    print(f"  load average {_load()} after")
    return 0 if n_ok == args.runs else 1


if __name__ == "__main__":
    sys.exit(main())
