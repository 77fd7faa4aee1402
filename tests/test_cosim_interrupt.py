"""`m03 cosim` stopped from outside: Ctrl-C, `timeout` / a cancelled CI job (SIGTERM), a closed
terminal (SIGHUP). The run ends early and its folder is still written — signals, CAN log,
summary naming the signal — and a second signal while it is being written does not cut it short.
The controller, which cannot finish on a bus nobody serves any more, is not left to the master's
SIGTERM/SIGKILL: its connection is closed and it exits on its own (m03_ctrl: code 1, "bus gone").

Each run is the shipped joint-bench wiring (its m03_ctrl hold) for 600 s of bus time; the signal
is sent once the master has flushed 1000 rows of signals to disk (the controller runs).
"""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
WIRING = ROOT / "can_emulator" / "wirings" / "joint_bench.toml"


def _start(fmu: Path, out: Path, hup=signal.SIG_DFL) -> subprocess.Popen:
    cmd = [str(Path(sys.executable).parent / "m03"), "cosim", "--wiring", str(WIRING), "--fmu",
           str(fmu), "--duration", "600", "--out", str(out), "--no-progress", "--no-figures"]
    # default dispositions: a background job of a shell would otherwise ignore SIGINT (and a
    # test session whose earlier test ignored SIGTERM would pass that on)
    return subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, preexec_fn=lambda: (
                                signal.signal(signal.SIGINT, signal.SIG_DFL),
                                signal.signal(signal.SIGTERM, signal.SIG_DFL),
                                signal.signal(signal.SIGHUP, hup)))


def _wait_running(proc: subprocess.Popen, out: Path) -> None:
    raw, columns = out / "signals.f64", out / "signals.columns.json"
    for _ in range(1200):                     # up to 2 min at a heavy load
        # (the master also writes what it has every second: row 0 alone, while the controller
        # may still be starting)
        if columns.exists() and raw.exists() and \
                raw.stat().st_size >= 1000 * 8 * len(json.loads(columns.read_text())):
            return
        assert proc.poll() is None, proc.communicate()
        time.sleep(0.1)
    proc.kill()
    pytest.fail("the run never recorded a signals row")


def _interrupted(fmu: Path, out: Path, signals: list[signal.Signals],
                 hup=signal.SIG_DFL, gap: float = 0.05) -> tuple[int, str, dict]:
    proc = _start(fmu, out, hup)
    try:
        _wait_running(proc, out)
        for sig in signals:                    # (further ones while the folder is written)
            proc.send_signal(sig)
            time.sleep(gap)
        _stdout, stderr = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert (out / "summary.json").exists(), (f"no summary.json; folder: "
                                             f"{sorted(p.name for p in out.iterdir())}\n{stderr}")
    return proc.returncode, stderr, json.loads((out / "summary.json").read_text())


def _folder_complete(out: Path, summary: dict, reason: str) -> None:
    assert summary["status"] == "ended_early" and summary["reason"] == reason, summary["reason"]
    names = {p.name for p in out.iterdir()}
    assert {"signals.csv", "signals.npy", "can.log", "bus_stats.json", "controller.csv"} <= names
    assert not names & {"signals.f64", "can.frames"}, names       # the raw files converted
    assert summary["simulated_time_s"] > 0 and summary["frames"] > 0
    rows = (out / "signals.csv").read_text().count("\n") - 1
    assert rows >= 1000                        # what was on disk when the signal came, at least
    ctrl = summary["participants"]["controller"]
    # it left by itself once the bus closed, not by the master's SIGTERM/SIGKILL
    assert "stopped_by_master" not in ctrl, ctrl
    assert ctrl["returncode"] == 1, ctrl


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGHUP], ids=["SIGTERM", "SIGHUP"])
def test_sigterm_and_sighup_write_the_run_folder(fmu_files, tmp_path, sig):
    out = tmp_path / "run"
    code, stderr, summary = _interrupted(fmu_files["joint_bench_fmi3"], out, [sig])
    assert code == 1, stderr
    _folder_complete(out, summary, f"interrupted ({sig.name})")


def test_a_second_ctrl_c_does_not_cut_the_run_folder_short(fmu_files, tmp_path):
    """Ctrl-C held down: one every 10 ms for 0.3 s, so that some come while the folder is
    written (tens of ms here) and some after it is (the master then only prints its summary:
    they change nothing, its exit code is still the run's)."""
    out = tmp_path / "run"
    code, stderr, summary = _interrupted(fmu_files["joint_bench_fmi3"], out,
                                         [signal.SIGINT] * 30, gap=0.01)
    assert code == 1, stderr
    assert "Traceback" not in stderr, stderr
    _folder_complete(out, summary, "interrupted (SIGINT)")


def test_the_python_api_leaves_the_callers_handlers_as_they_were(fmu_files, tmp_path):
    from can_emulator.cosim import CoSimulation, RunOptions
    from can_emulator.wiring import load_wiring
    before = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)}
    bound = load_wiring(WIRING).bind(fmu_path=fmu_files["joint_bench_fmi3"])
    summary = CoSimulation(bound, fmu_files["joint_bench_fmi3"],
                           RunOptions(out=tmp_path / "run", duration=0.05, progress=False,
                                      figures=False)).run()
    assert summary["status"] == "ok", summary["reason"]
    assert {s: signal.getsignal(s) for s in before} == before


def test_an_ignored_sighup_stays_ignored(fmu_files, tmp_path):
    """`nohup m03 cosim ...`: SIGHUP ignored by the caller is not turned into an interrupt."""
    out = tmp_path / "run"
    code, stderr, summary = _interrupted(fmu_files["joint_bench_fmi3"], out,
                                         [signal.SIGHUP, signal.SIGTERM], hup=signal.SIG_IGN)
    assert code == 1, stderr
    _folder_complete(out, summary, "interrupted (SIGTERM)")
