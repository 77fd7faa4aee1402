"""`m03 cosim --recover RUN`: the run folder of a master that was SIGKILLed (or crashed inside an
FMU) made from the raw files it left (`signals.f64`, `can.frames`, COSIM.md).

Checked against an independent complete run: the lockstep co-simulation is deterministic, so
the killed run's recovered signals and CAN log must be, row for row and line for line, the start
of a complete run's with the same wiring and seed (the shipped joint bench with its m03_ctrl
hold, whose commands do not depend on the run's duration). The recovered CAN log is read with
python-can's own reader; the summary is marked recovered and ended early.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import can
import numpy as np
import pytest

from can_emulator.cosim import load_signals
from process_helpers import sigkill_when

ROOT = Path(__file__).resolve().parents[1]
WIRING = ROOT / "can_emulator" / "wirings" / "joint_bench.toml"
M03 = str(Path(sys.executable).parent / "m03")


def _cosim(fmu: Path, out: Path, duration: float, *options: str) -> list[str]:
    return [M03, "cosim", "--wiring", str(WIRING), "--fmu", str(fmu), "--duration",
            f"{duration:g}", "--out", str(out), "--no-progress", "--no-figures", *options]


def _killed_run(fmu: Path, out: Path) -> None:
    """A 600 s run SIGKILLed once both raw files hold something."""
    proc = subprocess.Popen(_cosim(fmu, out, 600), cwd=ROOT, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True)
    sigkill_when(proc, lambda: all((out / f).exists() and (out / f).stat().st_size > 0
                                    for f in ("signals.f64", "can.frames")),
                  "the run never flushed its raw files", tries=1800)   # 3 min at a heavy load
    assert not (out / "summary.json").exists() and not (out / "can.log").exists()


def test_a_sigkilled_master_is_recovered_as_the_start_of_a_complete_run(fmu_files, tmp_path):
    fmu = fmu_files["joint_bench_fmi3"]
    killed = tmp_path / "killed"
    _killed_run(fmu, killed)
    time.sleep(0.5)     # the orphaned controller sees the bus gone and exits (m03_ctrl: code 1)
    for raw, cut in (("signals.f64", 13), ("can.frames", 10)):   # as if killed mid-write: a
        with open(killed / raw, "ab") as f:                       # part of a row / a record
            f.write(b"\x7f" * cut)
    sock_dir = Path(json.loads((killed / "started.json").read_text())["socket_dir"])
    assert sock_dir.is_dir()                     # (the dead master could not remove it)
    r = subprocess.run([M03, "cosim", "--recover", str(killed)], capture_output=True, text=True,
                       timeout=300)
    assert r.returncode == 0, r.stderr
    assert r.stdout.startswith(f"m03 cosim: recovered {killed}: "), r.stdout
    assert not sock_dir.exists()                 # --recover removed it
    names = {p.name for p in killed.iterdir()}
    assert {"signals.csv", "signals.npy", "can.log", "summary.json", "controller.csv"} <= names
    assert not names & {"signals.f64", "can.frames", "started.json"}, names

    complete = tmp_path / "complete"
    r = subprocess.run(_cosim(fmu, complete, 40), cwd=ROOT, capture_output=True, text=True,
                       timeout=600)
    assert r.returncode == 0, r.stderr
    assert not (complete / "started.json").exists()    # (a complete run has summary.json)

    got, want = np.load(killed / "signals.npy"), np.load(complete / "signals.npy")
    assert 0 < len(got) < len(want), (len(got), len(want))
    assert np.array_equal(got, want[:len(got)])
    assert (killed / "signals.columns.json").read_text() == \
        (complete / "signals.columns.json").read_text()
    csv_lines = (killed / "signals.csv").read_text().splitlines()
    assert csv_lines == (complete / "signals.csv").read_text().splitlines()[:len(csv_lines)]
    assert np.allclose(load_signals(killed)["time"], np.arange(len(got)) * 1e-3, atol=1e-12)

    log = (killed / "can.log").read_text().splitlines()
    assert len(log) > 0          # (the record cut short at its end left out)
    assert log == (complete / "can.log").read_text().splitlines()[:len(log)]
    frames = list(can.LogReader(killed / "can.log"))              # python-can reads it
    assert len(frames) == len(log) and frames[0].channel == "m03"

    s = json.loads((killed / "summary.json").read_text())
    assert s["recovered"] is True and s["ended_early"] is True and s["status"] == "ended_early"
    assert "how the run ended is unknown" in s["reason"]
    assert s["clock"] == "lockstep" and s["master_step_s"] == 0.001
    assert s["planned_duration_s"] == 600.0 and s["signal_rows"] == len(got)
    assert s["simulated_time_s"] == got[-1, 0] and s["frames"] == len(log)
    assert s["last_frame_s"] == pytest.approx(frames[-1].timestamp, abs=1e-6)
    assert s["tracking"]["knee"]["samples"] > 0

    # once recovered, it is a complete run folder: nothing more to recover
    r = subprocess.run([M03, "cosim", "--recover", str(killed)], capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 2 and "nothing to recover" in r.stderr, r.stderr


def _last_row_time(raw: Path, n_columns: int) -> float | None:
    """The time of the last whole row of a run's raw signals.f64 (None: no row yet)."""
    size = raw.stat().st_size if raw.exists() else 0
    rows = size // (8 * n_columns)
    if not rows:
        return None
    with open(raw, "rb") as f:
        f.seek((rows - 1) * 8 * n_columns)
        return float(np.frombuffer(f.read(8), dtype=np.float64)[0])


def test_a_master_sigkilled_seconds_into_a_run_of_few_frames_leaves_its_frames(fmu_files,
                                                                               tmp_path):
    """The joint bench in realtime puts ~900 frames a second on the bus, far fewer than the
    20000 the master collects before it writes them: the master writes what it has at least
    every second of wall time too. Killed 1.5 s after its signals showed the plant running,
    the recovered can.log holds the frames up to that time and later (the old master wrote
    none: its first 20000 frames would have taken ~22 s)."""
    fmu = fmu_files["joint_bench_fmi3"]
    out = tmp_path / "killed"
    proc = subprocess.Popen(_cosim(fmu, out, 600, "--clock", "realtime"), cwd=ROOT,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    last = []                            # bus time of the last signals row seen on disk

    def plant_ran() -> bool:
        if (out / "signals.columns.json").exists():
            n_columns = len(json.loads((out / "signals.columns.json").read_text()))
            last.append(_last_row_time(out / "signals.f64", n_columns))
        return bool(last) and last[-1] is not None and last[-1] > 0.2
    sigkill_when(proc, plant_ran, "the plant never ran (no signals row after t = 0.2 s on disk)",
                  tries=1200, after=1.5)                                 # 2 min at a heavy load
    seen = last[-1]
    time.sleep(0.5)     # the orphaned controller sees the bus gone and exits
    r = subprocess.run([M03, "cosim", "--recover", str(out)], capture_output=True, text=True,
                       timeout=300)
    assert r.returncode == 0, r.stderr
    frames = list(can.LogReader(out / "can.log"))
    assert frames, "the recovered can.log is empty"
    s = json.loads((out / "summary.json").read_text())
    assert s["frames"] == len(frames) and s["clock"] == "realtime"
    # written at least once after the row seen: its frames are no older than that row
    assert frames[-1].timestamp > seen, (frames[-1].timestamp, seen)
    assert s["simulated_time_s"] > seen


def test_recover_refuses_what_is_not_a_run_folder(tmp_path):
    (tmp_path / "notes.txt").write_text("x")
    r = subprocess.run([M03, "cosim", "--recover", str(tmp_path)], capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 2, r.stderr
    assert r.stderr.strip() == f"m03 cosim: --recover {tmp_path}: not a run folder (no " \
                               f"signals.columns.json)"
    r = subprocess.run([M03, "cosim", "--recover", str(tmp_path), "--out", str(tmp_path)],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "no --wiring, no --out" in r.stderr, r.stderr


def test_recover_refuses_a_folder_whose_master_still_runs(tmp_path):
    """Converting the raw files under a live master would race its own writing."""
    from can_emulator.cosim import CosimError, _start_ticks, recover
    (tmp_path / "signals.columns.json").write_text('["time"]')
    (tmp_path / "signals.f64").write_bytes(np.zeros(3).tobytes())
    (tmp_path / "started.json").write_text(json.dumps(
        {"master_pid": os.getpid(), "master_start_ticks": _start_ticks(os.getpid())}))
    with pytest.raises(CosimError, match=rf"its master \(pid {os.getpid()}\) still runs"):
        recover(tmp_path)
    assert (tmp_path / "signals.f64").exists() and not (tmp_path / "summary.json").exists()
    # the same pid, another process (the master died, its pid was given again): recovered
    (tmp_path / "started.json").write_text(json.dumps(
        {"master_pid": os.getpid(), "master_start_ticks": _start_ticks(os.getpid()) - 1}))
    assert recover(tmp_path)["signal_rows"] == 3
