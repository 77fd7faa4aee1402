"""Lockstep determinism: the same scripted multi-process traffic twice gives identical logs.

Four member processes (two motor responders with different processing latencies, a controller
polling faster than the bus can carry, a listener) join a lockstep bus server process. The OS
schedules them differently each run; every received frame and timestamp must still be the same.
"""
from __future__ import annotations

import json
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

SCRIPTS = str(Path(__file__).with_name("can_bus_scripts.py"))


def run_once(tmp: Path, tag: str, lookahead: int = 2048) -> dict[str, str]:
    d = tempfile.mkdtemp(prefix="m03det-")  # short (AF_UNIX path limit), removed afterwards
    try:
        return _run_in(d, tmp, tag, lookahead)
    finally:
        shutil.rmtree(d, ignore_errors=True)


def _run_in(d: str, tmp: Path, tag: str, lookahead: int) -> dict[str, str]:
    stats = tmp / f"stats-{tag}.json"
    server = subprocess.Popen([sys.executable, "-m", "can_emulator.bus_server", "--channel", "det",
                               "--clock", "lockstep", "--start-members", "4", "--socket-dir", d,
                               "--stats-json", str(stats), "--lookahead", str(lookahead)])
    sock = Path(d) / "det.sock"
    deadline = time.monotonic() + 60  # generous: a loaded CI machine starts Python slowly
    while not sock.exists():
        if server.poll() is not None:
            raise AssertionError(f"bus server exited with {server.returncode} before listening")
        if time.monotonic() > deadline:
            server.kill()
            server.wait()
            raise AssertionError(f"bus server did not listen on {sock} within 60 s")
        time.sleep(0.01)
    common = ["--channel", "det", "--dir", d]
    roles = {
        "motor1": ["responder", "--motor", "1", "--latency", "30e-6"],
        "motor2": ["responder", "--motor", "2", "--latency", "55e-6"],
        "controller": ["controller", "--motors", "2", "--cycles", "30", "--period", "0.0004"],
        "listener": ["listener"],
    }
    procs = {name: subprocess.Popen([sys.executable, SCRIPTS, *args, *common,
                                     "--out", str(tmp / f"{name}-{tag}.log")])
             for name, args in roles.items()}
    try:
        for name, p in procs.items():
            assert p.wait(60) == 0, f"{name} failed"
    finally:
        for p in procs.values():
            if p.poll() is None:
                p.kill()
        server.terminate()
        server.wait(10)
    logs = {name: (tmp / f"{name}-{tag}.log").read_text() for name in roles}
    s = json.loads(stats.read_text())
    logs["stats"] = json.dumps({k: s[k] for k in ("per_id", "frames", "busy_s", "dropped")},
                               sort_keys=True)
    return logs


def test_same_traffic_twice_gives_identical_logs(tmp_path):
    first = run_once(tmp_path, "a")
    second = run_once(tmp_path, "b")
    assert first["listener"].count("\n") == 30 * 4 + 1  # 2 commands + 2 replies per cycle + stop
    for name in first:
        assert first[name] == second[name], f"{name} log differs between runs"


def test_lookahead_changes_nothing_but_speed(tmp_path):
    """The lockstep lookahead (speculative delivery, see bus_protocol) must be invisible."""
    with_lookahead = run_once(tmp_path, "la")
    without = run_once(tmp_path, "nola", lookahead=0)
    for name in with_lookahead:
        assert with_lookahead[name] == without[name], f"{name} log differs with lookahead off"
