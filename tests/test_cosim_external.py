"""`m03 cosim --external`: the controller is started by hand.

- The "waiting for a controller" line comes once the bus socket listens, so a driver started on
  seeing it can join at once (it was printed before the FMU was even loaded: a driver started
  then got "no bus server").
- A driver that leaves before the end: the run finishes its steps and ends (it waited for the
  driver for ever: lockstep time ran on with the in-process nodes alone).
- A run nobody joined does not claim success: in realtime the plant runs from the start whether
  or not a driver came, and such a run ended "ok" with the motors never commanded.
"""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import can

ROOT = Path(__file__).resolve().parents[1]
WIRING = ROOT / "can_emulator" / "wirings" / "joint_bench.toml"
M03 = str(Path(sys.executable).parent / "m03")


def _cosim(fmu, out, sock_dir, *extra) -> subprocess.Popen:
    return subprocess.Popen([M03, "cosim", "--wiring", str(WIRING), "--fmu", str(fmu), "--out",
                             str(out), "--external", "--socket-dir", str(sock_dir),
                             "--no-progress", "--no-figures", *extra],
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def test_a_driver_started_on_the_waiting_line_joins_and_may_leave_early(fmu_files, tmp_path):
    sock_dir = tmp_path / "can"
    sock_dir.mkdir(mode=0o700)
    proc = _cosim(fmu_files["joint_bench_fmi3"], tmp_path / "run", sock_dir, "--duration", "0.05")
    try:
        line = proc.stderr.readline()
        assert "waiting for a controller" in line, line
        # no retry, no auto-start: the server must be there now
        bus = can.Bus(interface="can_emulator", channel="m03", socket_dir=str(sock_dir),
                      autostart=False)
        try:
            while bus.clock.now() < 0.03:  # a lockstep member: waits on the bus, then leaves
                bus.recv(0.005)
        finally:
            bus.shutdown()
        proc.wait(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert summary["status"] == "ok", summary["reason"]


def test_a_realtime_run_nobody_joined_says_so(fmu_files, tmp_path):
    sock_dir = tmp_path / "can"
    sock_dir.mkdir(mode=0o700)
    out = tmp_path / "run"
    proc = _cosim(fmu_files["joint_bench_fmi3"], out, sock_dir, "--duration", "0.3", "--clock",
                  "realtime")
    _stdout, stderr = proc.communicate(timeout=120)
    summary = json.loads((out / "summary.json").read_text())
    assert proc.returncode == 1, stderr
    assert summary["status"] == "ended_early", summary
    assert summary["reason"] == "no controller joined the bus (--external)", summary["reason"]
    assert (out / "signals.csv").exists()          # what the plant did is still there
