"""The summary lines `m03 cosim` prints for a run in which no motor ever answered — the usual
newcomer's mistake of a controller commanding another CAN ID than the wiring's — say so instead
of "command->reply p50 nan us" and a silent motor list; a run given no controller at all says
that instead."""
from __future__ import annotations

import sys
from pathlib import Path

from can_emulator.cosim import CoSimulation, RunOptions, _summary_text
from can_emulator.wiring import load_wiring

ROOT = Path(__file__).resolve().parents[1]


def test_a_run_without_replies_says_so(fmu_files, tmp_path):
    fmu = fmu_files["joint_bench_fmi3"]
    bound = load_wiring(ROOT / "can_emulator" / "wirings" / "joint_bench.toml").bind(fmu_path=fmu)
    out = tmp_path / "run"
    ctrl = [sys.executable, str(ROOT / "tests" / "foreign_fmu" / "hold_angle.py"), "--channel",
            bound.bus.get("channel") or "m03", "--duration", "0.1", "--log",
            str(out / "controller.csv"), "--id", "9"]          # the wiring's motor is ID 1
    summary = CoSimulation(bound, fmu, RunOptions(out=out, duration=0.1, controller=ctrl,
                                                  progress=False, figures=False)).run()
    assert summary["latency_command_to_reply_s"]["n"] == 0
    text = _summary_text(summary, out)
    assert "nan" not in text, text
    assert "no motor replied to a command" in text, text
    assert "knee: never enabled with kp > 0" in text, text


def test_a_run_given_no_controller_says_so_not_wrong_can_ids(fmu_files, tmp_path, capsys):
    # a wiring without [controller] (the commented-out template), no --controller, no
    # --external: the run is the plant with idle motors, and the summary names that instead of
    # guessing at wrong CAN IDs
    from can_emulator.cosim import main
    text = (ROOT / "can_emulator" / "wirings" / "joint_bench.toml").read_text()
    head, rest = text.split("[controller]", 1)
    wiring = tmp_path / "no_controller.toml"
    wiring.write_text(head + rest[rest.index("\n["):])          # the [controller] table dropped
    assert main(["--wiring", str(wiring), "--fmu", str(fmu_files["joint_bench_fmi3"]),
                 "--duration", "0.05", "--out", str(tmp_path / "run"), "--no-progress",
                 "--no-figures"]) == 0
    out = capsys.readouterr().out
    assert "no controller was given (--controller CMD, the wiring's [controller] command, or " \
           "--external)" in out, out
    assert "wrong CAN IDs" not in out, out


def test_a_controller_that_fails_has_its_last_output_line_printed(fmu_files, tmp_path):
    # a controller exiting with an error: its reason is in controller.out, whose last line the
    # summary quotes (the summary said only "exited with code 2")
    fmu = fmu_files["joint_bench_fmi3"]
    bound = load_wiring(ROOT / "can_emulator" / "wirings" / "joint_bench.toml").bind(fmu_path=fmu)
    out = tmp_path / "run"
    # (python-can prints "EmulatorBus was not properly shut down" at exit after a crash that
    # skipped shutdown(): not the cause, passed over)
    ctrl = [sys.executable, "-c", "import sys, can; print('starting'); "
            "bus = can.Bus(interface='can_emulator', channel='m03'); "
            "sys.exit('my_ctrl: no such motor config: knee9')"]
    summary = CoSimulation(bound, fmu, RunOptions(out=out, duration=0.2, controller=ctrl,
                                                  progress=False, figures=False)).run()
    assert summary["participants"]["controller"]["exit"] == "exited with code 1"
    text = _summary_text(summary, out)
    assert ("controller: exited with code 1; controller.out ends: "
            "'my_ctrl: no such motor config: knee9'") in text, text
