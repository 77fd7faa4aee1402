"""Benchmark of the controller m03_ctrl (ratios against a peer measured in the same run).

1. The controller's own work per 5 ms control period in process: state update from six MIT
   replies (parse), the joint PD on the squat plan, six commands packed (m03_ctrl's compute +
   ak_protocol's codec), against the peer TMotorCANControl doing the protocol part alone for six
   motors (its ``MIT_controller`` packing + ``parse_MIT_message``, the same work a client of
   the motors cannot avoid): ratio < 1 means the controller costs more than that peer.
2. ``python -m m03_ctrl`` as its own process, squat 5.5 s on the lockstep bus against six
   tiny-plant AK nodes with the stand-in sensors: simulated s per wall s ("x real time") and the
   controller's own measured compute and tick time per period (its summary JSON).

``--callgrind`` instead counts the controller process's machine instructions per control period in
the co-simulation (valgrind's callgrind, load-independent): `make demo`'s co-simulation (its
``case3_payload`` wiring, the master in this process, outside valgrind) with ``python -m m03_ctrl`` under callgrind
(``PYTHONHASHSEED=0``: the same instructions run to run), once for 3 s and once for 1 s of bus
time; the difference over the 400 periods between them is the loop's own cost per period
(start-up and exit cancel out). The controller's log writer process (forked, traced by valgrind
too) is counted apart. Lockstep: the run is the same however slow valgrind makes the controller.

Usage: python tests/bench/bench_ctrl.py [--fmu-dir DIR] [--seconds S] [--callgrind]
"""
from __future__ import annotations

import argparse
import json
import os
import re
import sys
import tempfile
import time
from pathlib import Path

import can

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))
sys.path.insert(0, str(HERE))

from can_emulator import ak_protocol as ak  # noqa: E402
from m03_ctrl.config import load_config  # noqa: E402
from m03_ctrl.control import CONTROLLERS, squat_task  # noqa: E402
from m03_ctrl.mit_client import MitClient  # noqa: E402
from m03_ctrl.runner import ControllerRun  # noqa: E402


class _NullBus:
    def send(self, msg, timeout=None):
        pass


def _law(name: str, cfg, kinds):
    """A factory for control law `name` of control.CONTROLLERS on the squat task."""
    cls = CONTROLLERS[name]
    task, gains = squat_task(cfg.squat, kinds), cfg.gains["squat"]
    if getattr(cls, "needs_config", False):
        return lambda jm: cls(jm, task, gains, cfg)
    return lambda jm: cls(jm, task, gains)


def bench_controller_period(seconds: float, law: str = "pd") -> float:
    """Control periods per second of the in-process work (parse 6, compute, pack 6)."""
    cfg = load_config("m03")
    kinds = {m.joint: m.kind for m in cfg.motors}
    run = ControllerRun(_NullBus(), cfg, _law(law, cfg, kinds), "squat", None, cfg.period, 10,
                        "safe", None)
    client: MitClient = run.client
    replies = [can.Message(arbitration_id=0, is_extended_id=False,
                           data=ak.pack_mit_reply(m.can_id, 0.1, 0.0, 1.0, m.ranges))
               for m in cfg.motors]
    for r in replies:
        client.handle(r)
    run.controller.start(0.0, run._state())
    n, k, end = 0, 0, time.perf_counter() + seconds
    while time.perf_counter() < end:
        for _ in range(100):
            for r in replies:
                client.handle(r)
            client.end_period()
            out = run.controller.compute((k % 1100) * cfg.period, run._state())
            for i, c in enumerate(out.commands):
                client.send_command(i, c)
            k += 1
        n += 100
    return n / seconds


def bench_tcc_six_motors(seconds: float) -> float | None:
    """The peer: TMotorCANControl's own pack + parse, per control period of six motors (its
    per-command rate from bench_aknode, over six)."""
    from bench_aknode import bench_tcc_client_path
    per_command = bench_tcc_client_path(seconds)
    return None if per_command is None else per_command / 6


def bench_process_squat() -> dict:
    from ctrl_harness import lockstep_bus, m03_sensor_nodes, motor_nodes, run_controller
    cfg = load_config("m03")
    nodes, plants = motor_nodes(range(1, 7), {m.can_id: m.ranges for m in cfg.motors})
    with tempfile.TemporaryDirectory() as d, lockstep_bus() as srv:
        w0 = time.perf_counter()
        run = run_controller(srv, nodes, ["--task", "squat", "--controller", "virtual_leg"],
                             Path(d) / "log.csv",
                             m03_sensor_nodes(plants))
        wall = time.perf_counter() - w0
    if run.code != 0:
        raise SystemExit(f"controller failed: {run.err}")
    s = run.summary
    s["wall_s"] = wall
    s["simulated_s"] = s["periods"] * s["period_s"]
    return s


def _callgrind_cosim(fmu: Path, seconds: float, d: Path) -> dict:
    """The demo co-simulation of ``seconds`` with the controller under callgrind: its
    instructions (the process the master started, the log writer it forked apart) and periods."""
    from bench_cosim import demo_wiring     # (make demo's run: virtual_leg, the 3 kg payload)

    from can_emulator.cosim import CoSimulation, RunOptions
    from can_emulator.wiring import load_wiring
    out = d / f"run{seconds:g}"
    bound = load_wiring(demo_wiring()).bind(fmu_path=fmu)
    values = dict(channel=bound.bus.get("channel") or "m03", interface="can_emulator",
                  duration=f"{seconds:g}", log=str(out / "controller.csv"), run=str(out), seed="0")
    cg = d / f"cg{seconds:g}"
    cg.mkdir()
    cmd = ["valgrind", "--tool=callgrind", f"--callgrind-out-file={cg}/out.%p",
           f"--log-file={cg}/log.%p", *bound.controller_command(**values)]
    sim = CoSimulation(bound, fmu, RunOptions(out=out, duration=seconds, controller=cmd,
                                              controller_env={"PYTHONHASHSEED": "0"},
                                              progress=False, figures=False,
                                              stall_timeout=600.0,
                                              controller_exit_timeout=600.0))
    sim.run()
    summary = json.loads((out / "controller.csv.summary.json").read_text())
    counts = {"controller": None, "writer": 0}
    for log in cg.glob("log.*"):
        pid = log.name.split(".")[1]
        parent = re.search(r"Parent PID: (\d+)", log.read_text())
        total = re.search(r"^summary:\s*(\d+)", (cg / f"out.{pid}").read_text(), re.M)
        if parent is None or total is None:
            raise RuntimeError(f"callgrind of the controller: no count in {cg}")
        if int(parent.group(1)) == os.getpid():        # started by the master: the controller
            counts["controller"] = int(total.group(1))
        else:                                           # forked by it: the log's writer
            counts["writer"] += int(total.group(1))
    if counts["controller"] is None:
        raise RuntimeError(f"callgrind of the controller: no dump of the controller in {cg}")
    return {**counts, "periods": summary["periods"]}


def callgrind_per_period(fmu: Path) -> dict:
    """Instructions per control period of the controller process (and of its log writer): the
    3 s run minus the 1 s run, over the periods between them."""
    with tempfile.TemporaryDirectory() as d:
        short, long = (_callgrind_cosim(fmu, s, Path(d)) for s in (1.0, 3.0))
    n = long["periods"] - short["periods"]
    return {"periods": n, "controller": (long["controller"] - short["controller"]) / n,
            "writer": (long["writer"] - short["writer"]) / n}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--fmu-dir", default="build/fmu", help="(--callgrind) the FMUs' folder")
    ap.add_argument("--seconds", type=float, default=1.0)
    ap.add_argument("--callgrind", action="store_true",
                    help="count the controller process's instructions per period in the "
                         "co-simulation instead (valgrind)")
    args = ap.parse_args(argv)
    if args.callgrind:
        with open("/proc/loadavg") as f:
            print(f"load average: {f.read().split()[0]}")
        r = callgrind_per_period(Path(args.fmu_dir) / "m03_fmi3.fmu")
        print(f"controller process under callgrind (demo co-simulation, 3 s - 1 s = "
              f"{r['periods']} periods): {r['controller'] / 1e3:.1f} k instructions per period "
              f"(its log writer process {r['writer'] / 1e3:.1f} k)")
        return 0
    with open("/proc/loadavg") as f:
        print(f"load average: {f.read().split()[0]}")
    peer = bench_tcc_six_motors(args.seconds)
    if peer:
        print(f"peer TMotorCANControl pack+parse for 6 motors: {peer:,.0f} periods/s")
    for law in CONTROLLERS:
        ours = bench_controller_period(args.seconds, law)
        print(f"m03_ctrl in process, --controller {law} (parse 6 replies, squat, pack 6 commands): "
              f"{ours:,.0f} periods/s = {1e6 / ours:.0f} us per period"
              + (f"; ratio to the peer {ours / peer:.2f}" if peer else ""))
    s = bench_process_squat()
    c, t = s["compute_us"], s["tick_us"]
    print(f"controller process (virtual_leg, the demo's law), lockstep squat: {s['simulated_s']:.2f} s simulated in "
          f"{s['wall_s']:.2f} s wall = x{s['simulated_s'] / s['wall_s']:.2f} real time; own compute "
          f"per period mean {c['mean']:.0f} us, p99 {c['p99']:.0f} us; whole tick (receive, "
          f"compute, send, log) mean {t['mean']:.0f} us, p99 {t['p99']:.0f} us")
    print("  phases (mean/p99 us): " + json.dumps({k: [round(v['mean']), round(v['p99'])]
                                                   for k, v in s["phase_us"].items()}))
    if s.get("cpu_us_per_period") is not None:
        print(f"  controller process CPU per period (the whole loop, incl. its socket calls): "
              f"{s['cpu_us_per_period']:.0f} us")
    with open("/proc/loadavg") as f:
        print(f"load average: {f.read().split()[0]}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
