"""Benchmark of the controller m03_ctrl (ratios against a peer measured in the same run).

1. The controller's own work per 5 ms control period in process: state update from six MIT
   replies (parse), the joint PD on the squat plan, six commands packed (m03_ctrl's compute +
   ak_protocol's codec), against the peer TMotorCANControl doing the protocol part alone for six
   motors (its ``MIT_controller`` packing + ``parse_MIT_message``, the same work a client of
   the motors cannot avoid): ratio < 1 means the controller costs more than that peer.
2. ``python -m m03_ctrl`` as its own process, squat 5.5 s on the lockstep bus against six
   tiny-plant AK nodes with the stand-in sensors: simulated s per wall s ("x real time") and the
   controller's own measured compute and tick time per period (its summary JSON).

Usage: python tests/bench/bench_ctrl.py [--fmu-dir DIR (ignored)] [--seconds S]
"""
from __future__ import annotations

import argparse
import json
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


def main(argv=None) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--fmu-dir", default=None, help="ignored (common bench interface)")
    ap.add_argument("--seconds", type=float, default=1.0)
    args = ap.parse_args(argv)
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
