"""Benchmark of the SocketCAN preload library (run by `make bench`; `--fmu-dir` is ignored).

A plain C SocketCAN client (tests/socketcan_shim_client.c, `mit` mode) commands six motors at
500 Hz through the library; for every reply it reads, receipt (CLOCK_MONOTONIC right after
``recvmsg``) - the reply's modelled end of frame (its SO_TIMESTAMPNS, bus time base, + the
server's epoch). Rows: the stand-in motors of bench_can_bus.py (an echoing responder that does
almost nothing per frame) under the recommended realtime set-up of can_emulator/BUS.md (server
CPU 0, members CPU 1, SCHED_FIFO 10, busy-poll windows of 300 µs, keep-awake; the C client under
``chrt -f 10 taskset -c 1`` with ``M03_CAN_BUSY_POLL_US=300``), the same unpinned with default
scheduling, the recommended set-up with real AK80-9 nodes (``m03 motors``); peer in the same run:
bench_can_bus.py's python controller (can_emulator python-can interface) in the recommended
set-up, receipt - modelled end of frame of its replies.

    python tests/bench/bench_socketcan_shim.py [--seconds 4] [--json out.json]
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile

import can

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(os.path.dirname(HERE))
sys.path.insert(0, HERE)
import bench_can_bus as bcb  # noqa: E402  (its server/role orchestration and stand-in motors)

sys.path.insert(0, ROOT)
from can_emulator import shim  # noqa: E402


def build_client() -> str:
    out = os.path.join(tempfile.mkdtemp(prefix="m03shimbench-"), "client")
    subprocess.run([shutil.which("cc") or "gcc", "-O2", "-o", out,
                    os.path.join(ROOT, "tests", "socketcan_shim_client.c")], check=True)
    return out


def analyse(stdout: str, epoch_ns: int, period_ns: int):
    """The C client's output -> (receipt - modelled end of frame per reply [s], replies not read
    within the period holding their end of frame, {"sent", "replies"})."""
    lines = stdout.splitlines()
    starts = [int(x.split()[2]) for x in lines if x.startswith("cycle ")]
    late, missed = [], 0
    for x in lines:
        if x.startswith("reply "):
            _r, _k, _m, ts, recv = x.split()
            eof = epoch_ns + int(ts)
            late.append((int(recv) - eof) * 1e-9)
            if starts and eof >= starts[0]:
                k = min(len(starts) - 1, (eof - starts[0]) // period_ns)
                if int(recv) >= starts[k] + period_ns:
                    missed += 1
    counts = {x.split()[0]: int(x.split()[1]) for x in lines
              if x.split()[:1] in (["sent"], ["replies"])}
    return late, missed, counts


def c_client_row(client, seconds, rate, recommended: bool, real_nodes: bool) -> dict:
    rt = 10 if recommended else None
    server_kw = {"rt_priority": 10, "busy_poll_us": 300, "keep_awake": True} if recommended else {}
    srv, ch, d = bcb._server("realtime", cpu=0 if recommended else None, **server_kw)
    procs = []
    try:
        if real_nodes:
            cmd = [sys.executable, "-c", "import sys; from can_emulator.node_runner import "
                   "motors_main; sys.exit(motors_main(sys.argv[1:]))", "--channel", ch, "--ids",
                   "1,2,3,4,5,6", "--clock", "realtime"]
            if recommended:
                cmd += ["--cpu", "1", "--rt-priority", "10"]
            motors = subprocess.Popen(cmd, env={**os.environ, "M03_CAN_DIR": d},
                                      stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        else:
            motors = bcb._role("motors", ch, d, cpu=1 if recommended else None, rt=rt,
                               busy_poll_us=300 if recommended else 0, seconds=1e6)
        procs.append(motors)
        ctl = can.Bus(interface="can_emulator", channel=ch, socket_dir=d, autostart=False,
                      control_only=True)
        ctl.wait_for_members(1, timeout=60)
        env = {**os.environ, **shim.environment({"can0": ch}, timestamps="bus", socket_dir=d,
                                                busy_poll_us=300 if recommended else None)}
        cmd = [client, "mit", "can0", str(int(seconds * rate)), str(int(1e6 / rate)), "6"]
        if recommended:
            cmd = ["chrt", "-f", "10", "taskset", "-c", "1", *cmd]
        epoch = ctl.clock.epoch_ns
        out = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=600)
        if out.returncode != 0:
            raise RuntimeError(f"client failed: {out.stderr}")
        if not real_nodes:
            stop = can.Bus(interface="can_emulator", channel=ch, socket_dir=d, autostart=False)
            bcb._send_stop(stop)
            stop.shutdown()
            motors.communicate(timeout=60)
        ctl.shutdown()
        late, missed, counts = analyse(out.stdout, epoch, int(1e9 / rate))
        return {"p50": bcb.pct(late, 50) * 1e6, "p99": bcb.pct(late, 99) * 1e6,
                "max": max(late) * 1e6, "min": min(late) * 1e6, "replies": counts["replies"],
                "sent": counts["sent"], "not_back_within_period": missed}
    finally:
        bcb.stop_all(procs, srv, d)


def python_peer_row(seconds, rate) -> dict:
    m, c = bcb._run("realtime", [("motors", 1, {"seconds": seconds}),
                                 ("controller", 1, {"seconds": seconds, "rate": rate})],
                    cpu=0, rt=10, busy_poll_us=300, spin_us=200, keep_awake=True)
    late = c["late"]
    return {"p50": bcb.pct(late, 50) * 1e6, "p99": bcb.pct(late, 99) * 1e6,
            "max": max(late) * 1e6, "min": min(late) * 1e6, "replies": len(late),
            "not_back_within_period": c["missing"]}


def main(argv=None) -> int:
    p = argparse.ArgumentParser()
    p.add_argument("--fmu-dir", default=None, help="accepted for `make bench`; unused")
    p.add_argument("--seconds", type=float, default=4.0)
    p.add_argument("--rate", type=float, default=500.0)
    p.add_argument("--json", default=None)
    a = p.parse_args(argv)
    client = build_client()
    root = os.geteuid() == 0 and len(os.sched_getaffinity(0)) >= 2
    rows = [("C client via shim, unpinned, default scheduling", False, False)]
    if root:
        rows += [("C client via shim, RECOMMENDED set-up", True, False),
                 ("C client via shim, RECOMMENDED, real AK80-9 nodes", True, True)]
    results = {}
    print(f"== reply receipt - modelled end of frame, 6 motors at {a.rate:.0f} Hz, {a.seconds} s "
          f"(load {open('/proc/loadavg').read().split()[0]})")
    for label, rec, real in rows:
        r = c_client_row(client, a.seconds, a.rate, rec, real)
        results[label] = r
        print(f"  {label:52s}: p50 {r['p50']:7.1f} us  p99 {r['p99']:7.1f} us  max "
              f"{r['max']:8.1f} us  min {r['min']:5.1f} us ({r['replies']} replies, "
              f"{r['not_back_within_period']} not back within the period)")
    if root:
        r = python_peer_row(a.seconds, a.rate)
        results["python can_emulator controller, RECOMMENDED (peer)"] = r
        print(f"  {'python controller (can_emulator interface), RECOMMENDED':52s}: p50 "
              f"{r['p50']:7.1f} us  p99 {r['p99']:7.1f} us  max {r['max']:8.1f} us "
              f"({r['replies']} replies, {r['not_back_within_period']} not back within the period)")
    print(f"  (load after: {open('/proc/loadavg').read().split()[0]})")
    if a.json:
        with open(a.json, "w") as f:
            json.dump(results, f, indent=2)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
