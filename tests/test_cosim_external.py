"""`m03 cosim --external`: the controller is started by hand.

- The "waiting for a controller" line comes once the bus socket listens, so a driver started on
  seeing it can join at once (it was printed before the FMU was even loaded: a driver started
  then got "no bus server").
- A driver that leaves before the end: the run finishes its steps and ends (it waited for the
  driver for ever: lockstep time ran on with the in-process nodes alone).
- Realtime: the bus clock and the plant start when the driver joins (they ran from the server's
  start, so a driver always missed the start, and one that came later than the run's duration
  found no server); `--start-now` keeps them running from the start.
- A run nobody joined does not claim success: it ends at `--join-timeout` (lockstep waited for
  ever), and a realtime `--start-now` run whose plant ran without a driver says so.
- Who drove the run is in summary.json (`participants.drivers`: name, pid, bus times of the join
  and the leave, frame counters); a driver still on the bus 0.1 s after the end is disconnected
  (in lockstep it kept the master running, and recording, for as long as it ran).
- A channel another server already serves in that socket folder (`m03 motors` left running) is
  refused before anything starts: exit 2, one line, no run folder (it was a run folder "ended
  early: could not start", exit 1, that blamed wrong CAN IDs).
"""
from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import can
import pytest

from can_emulator import ak_protocol as ak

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


def _wait_line(proc: subprocess.Popen) -> str:
    line = proc.stderr.readline()
    assert "waiting for a controller" in line, line
    return line


def _finish(proc: subprocess.Popen, timeout: float = 120) -> str:
    try:
        _stdout, stderr = proc.communicate(timeout=timeout)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    return stderr


def test_a_realtime_driver_that_joins_late_still_sees_the_plant_start(fmu_files, tmp_path):
    """The driver joins 1.5 wall s after the waiting line, in a 0.5 s run: bus time is ~0 when
    it joins, its commands from then on move the motor, and the run is complete."""
    sock_dir = tmp_path / "can"
    sock_dir.mkdir(mode=0o700)
    out = tmp_path / "run"
    proc = _cosim(fmu_files["joint_bench_fmi3"], out, sock_dir, "--duration", "0.5", "--clock",
                  "realtime")
    try:
        assert "the bus clock and the plant start when it joins" in _wait_line(proc)
        time.sleep(1.5)
        bus = can.Bus(interface="can_emulator", channel="m03", socket_dir=str(sock_dir),
                      autostart=False)
        replies = 0
        try:
            t_join = bus.clock.now()
            bus.send(can.Message(arbitration_id=1, data=ak.ENTER_MOTOR_MODE,
                                 is_extended_id=False))
            next_t = t_join
            while bus.clock.now() < 0.45:    # a wall-clock driver, 200 Hz
                if bus.clock.now() >= next_t:
                    bus.send(can.Message(arbitration_id=1, is_extended_id=False,
                                         data=ak.pack_mit_command(0.2, 0.0, 20.0, 0.5, 0.0)))
                    next_t += 0.005
                m = bus.recv(0.001)
                if m is not None and m.arbitration_id == 0 and m.data[:1] == b"\x01":
                    replies += 1
        finally:
            bus.shutdown()
        stderr = _finish(proc)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0, stderr
    assert "joined: the run starts" in stderr, stderr
    assert 0.0 <= t_join < 0.2, t_join            # (was >= 1.5 s: the plant ran meanwhile)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "ok", summary["reason"]
    assert summary["startup_wall_time_s"] >= 1.5
    assert replies >= 50 and summary["latency_command_to_reply_s"]["n"] >= 50
    frames = list(can.LogReader(out / "can.log"))
    first_cmd = next(m.timestamp for m in frames if m.arbitration_id == 1)
    assert 0.0 <= frames[0].timestamp <= first_cmd < 0.2, (frames[0].timestamp, first_cmd)
    assert summary["tracking"]["knee"]["samples"] > 0


@pytest.mark.parametrize("clock", ["lockstep", "realtime"])
def test_a_run_nobody_joined_ends_at_the_join_timeout(fmu_files, tmp_path, clock):
    sock_dir = tmp_path / "can"
    sock_dir.mkdir(mode=0o700)
    out = tmp_path / "run"
    proc = _cosim(fmu_files["joint_bench_fmi3"], out, sock_dir, "--duration", "0.3", "--clock",
                  clock, "--join-timeout", "1")
    assert "at most 1 s" in _wait_line(proc)
    stderr = _finish(proc)
    assert proc.returncode == 1, stderr
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "ended_early", summary
    assert summary["reason"] == "no controller joined the bus within 1 s (--external)"
    assert summary["simulated_time_s"] == 0.0 and summary["frames"] == 0   # nothing ran
    assert (out / "signals.csv").exists() and (out / "can.log").exists()


def test_a_realtime_start_now_run_nobody_joined_says_so(fmu_files, tmp_path):
    """--start-now: the plant runs from the start whether or not a driver came; such a run does
    not end "ok" with the motors never commanded."""
    sock_dir = tmp_path / "can"
    sock_dir.mkdir(mode=0o700)
    out = tmp_path / "run"
    proc = _cosim(fmu_files["joint_bench_fmi3"], out, sock_dir, "--duration", "0.3", "--clock",
                  "realtime", "--start-now")
    assert "the bus clock and the plant run from now on" in _wait_line(proc)
    stderr = _finish(proc)
    summary = json.loads((out / "summary.json").read_text())
    assert proc.returncode == 1, stderr
    assert summary["status"] == "ended_early", summary
    assert summary["reason"] == "no controller joined the bus (--external)", summary["reason"]
    assert abs(summary["simulated_time_s"] - 0.3) < 1e-9   # what the plant did is still there
    assert (out / "signals.csv").exists()


def test_start_now_is_only_for_a_realtime_run_with_a_controller(fmu_files, tmp_path):
    sock_dir = tmp_path / "can"
    sock_dir.mkdir(mode=0o700)
    proc = _cosim(fmu_files["joint_bench_fmi3"], tmp_path / "run", sock_dir, "--duration",
                  "0.3", "--start-now")
    stderr = _finish(proc)
    assert proc.returncode == 2, stderr
    assert stderr.strip().splitlines() == [
        "m03 cosim: --start-now: only for a realtime run with a controller (lockstep time "
        "begins when it joins; without a controller nothing waits)"], stderr
    assert not (tmp_path / "run").exists()


def test_a_realtime_controller_started_by_the_master_sees_the_plant_from_its_start(
        fmu_files, tmp_path):
    """Not only a driver started by hand: the wiring's own controller (m03_ctrl, a Python
    process whose start-up takes a few hundred ms) joins at bus time 0 too, so its first
    command is on the bus long before a start-up's worth of bus time has passed; with
    --start-now the plant runs while it starts, so its first command comes about a start-up
    later. (Both against the run's own start-up time, as the machine gives it: realtime bus
    time is wall time.)"""
    first, startup = {}, {}
    for mode in ("wait", "start-now"):
        out = tmp_path / mode
        r = subprocess.run([M03, "cosim", "--wiring", str(WIRING), "--fmu",
                            str(fmu_files["joint_bench_fmi3"]), "--out", str(out), "--clock",
                            "realtime", "--duration", "0.5", "--no-progress", "--no-figures",
                            *(["--start-now"] if mode == "start-now" else [])],
                           cwd=ROOT, capture_output=True, text=True, timeout=120)
        assert r.returncode == 0, r.stdout + r.stderr
        first[mode] = next(m.timestamp for m in can.LogReader(str(out / "can.log"))
                           if m.arbitration_id == 1)     # the controller's first command
        startup[mode] = json.loads((out / "summary.json").read_text())["startup_wall_time_s"]
    assert startup["wait"] > 0.05 and startup["start-now"] > 0.05, startup
    assert first["wait"] < 0.5 * startup["wait"], (first, startup)
    assert first["start-now"] > 0.5 * startup["start-now"], (first, startup)


def test_a_bus_babbler_with_the_realtime_wait_is_refused(fmu_files, tmp_path):
    """A [bus] babbler would babble while the realtime bus waits for the driver (before bus
    time 0): refused before anything starts, pointing at a [[fault]] window or --start-now."""
    wiring = tmp_path / "babble.toml"
    wiring.write_text(WIRING.read_text().replace(
        "seed = 0", 'seed = 0\nfaults = { babble = { id = 5, data = "00", period = 0.01 } }', 1))
    sock_dir = tmp_path / "can"
    sock_dir.mkdir(mode=0o700)
    r = subprocess.run([M03, "cosim", "--wiring", str(wiring), "--fmu",
                        str(fmu_files["joint_bench_fmi3"]), "--out", str(tmp_path / "run"),
                        "--external", "--socket-dir", str(sock_dir), "--clock", "realtime",
                        "--duration", "0.3", "--no-progress"], capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 2, r.stderr
    assert "a babbler in [bus] faults" in r.stderr and "--start-now" in r.stderr, r.stderr
    assert not (tmp_path / "run").exists()


def test_a_channel_already_served_is_refused_before_anything_starts(fmu_files, tmp_path, capsys):
    import socket

    from can_emulator.cosim import main
    sock_dir = tmp_path / "can"
    sock_dir.mkdir(mode=0o700)
    other = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)   # another server's socket
    other.bind(str(sock_dir / "m03.sock"))
    other.listen(4)
    try:
        code = main(["--wiring", str(WIRING), "--fmu", str(fmu_files["joint_bench_fmi3"]),
                     "--out", str(tmp_path / "run"), "--external", "--socket-dir", str(sock_dir),
                     "--join-timeout", "1", "--no-progress", "--no-figures"])
    finally:
        other.close()
    err = capsys.readouterr().err
    assert code == 2, err
    assert f"m03 cosim: a bus server already runs on channel 'm03' ({sock_dir / 'm03.sock'})" in err
    assert not (tmp_path / "run").exists()


def test_a_driver_is_recorded_and_one_that_outstays_the_run_is_disconnected(fmu_files, tmp_path):
    sock_dir = tmp_path / "can"
    sock_dir.mkdir(mode=0o700)
    out = tmp_path / "run"
    proc = _cosim(fmu_files["joint_bench_fmi3"], out, sock_dir, "--duration", "0.05")
    t = None
    try:
        _wait_line(proc)
        bus = can.Bus(interface="can_emulator", channel="m03", socket_dir=str(sock_dir),
                      autostart=False)
        try:
            bus.send(can.Message(arbitration_id=1, data=ak.ENTER_MOTOR_MODE, is_extended_id=False))
            while (t := bus.clock.now()) < 5.0:     # a lockstep driver meant for a longer run
                bus.recv(0.005)
        except can.CanOperationError:              # the server stopped under it
            pass
        finally:
            bus.shutdown()
        stdout, stderr = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0, stderr
    assert t is not None and t < 0.2, t             # (it ran on to 5 s of bus time)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "ok", summary["reason"]
    [name] = summary["disconnected_after_end"]
    assert f"{name}: still on the bus 0.1 s after the end: disconnected" in stdout, stdout
    [driver] = summary["participants"]["drivers"]
    assert driver["name"] == name and driver["joined_s"] == 0.0
    assert driver["left_s"] == pytest.approx(0.15) and driver["tx_frames"] == 1
    assert list(can.LogReader(out / "can.log"))[-1].timestamp <= 0.15
