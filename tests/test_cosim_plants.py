"""Other plants behind the emulated motors, through their shipped wirings only:

- the joint-bench FMU behind one AK80-9, the controller (m03_ctrl, hold task) moving it to a
  target and holding it — checked on the FMU's own outputs (motor angle, joint encoder = motor/3
  up to the cable's stretch);
- (a torque-driven FMU this project did not generate: tests/test_wiring_foreign_cosim.py);
- realtime: unmodified TMotorCANControl (redirected to our bus as tests/test_ak_tcc.py does)
  drives the joint bench's FMU-backed motor to a target through the master, which paces the FMU
  on the wall clock and reports how late its steps ran.
"""
from __future__ import annotations

import sys
import threading
import time
import warnings
from pathlib import Path

import pytest

from can_emulator.cosim import CoSimulation, RunOptions, load_signals
from can_emulator.wiring import load_wiring

WIRINGS = Path(__file__).resolve().parents[1] / "can_emulator" / "wirings"


def test_joint_bench_behind_one_motor_holds_a_target(fmu_files, tmp_path):
    fmu = fmu_files["joint_bench_fmi3"]
    bound = load_wiring(WIRINGS / "joint_bench.toml").bind(fmu_path=fmu)
    out = tmp_path / "jb"
    cmd = [sys.executable, "-m", "m03_ctrl", "--interface", "can_emulator", "--channel",
           bound.bus.get("channel") or "m03", "--config", "joint_bench", "--task", "hold",
           "--target", "knee=-0.4", "--duration", "2", "--log", str(out / "controller.csv")]
    s = CoSimulation(bound, fmu, RunOptions(out=out, duration=2.0, controller=cmd,
                                            progress=False)).run()
    assert s["status"] == "ok", s["reason"]
    sig = load_signals(out)
    t = sig["time"]
    late = t > 1.5
    # target -0.4 rad at the joint = -1.2 rad at the motor (3:1); the link's weight sags it by
    # a few mrad at these hold gains (m03_ctrl/configs/joint_bench.toml)
    assert abs(sig["knee.q"][late] - 3 * -0.4).max() < 0.03
    assert abs(sig["knee.q_joint"][late] - -0.4).max() < 0.02
    assert s["participants"]["nodes"]["knee"]["commands"] > 300
    assert s["participants"]["nodes"]["encoder.knee_l"]["frames_sent"] >= 999


# -- realtime, an unmodified driver -------------------------------------------------------------

mit_can = pytest.importorskip("TMotorCANControl.mit_can")


def test_realtime_unmodified_tcc_moves_the_fmu_backed_motor(fmu_files, tmp_path, monkeypatch):
    import can
    from test_ak_tcc import NoShell
    if not isinstance(mit_can.os, NoShell):
        mit_can.os = NoShell()
    monkeypatch.setattr(mit_can.CAN_Manager, "_instance", None)
    sock_dir = tmp_path / "sock"
    sock_dir.mkdir(mode=0o700)
    fmu = fmu_files["joint_bench_fmi3"]
    bound = load_wiring(WIRINGS / "joint_bench.toml").bind(fmu_path=fmu)
    channel = bound.bus.get("channel") or "m03"
    out = tmp_path / "rt"
    sim = CoSimulation(bound, fmu, RunOptions(out=out, duration=4.0, clock="realtime",
                                              external=True, socket_dir=str(sock_dir),
                                              progress=False, figures=False))
    result = {}
    master = threading.Thread(target=lambda: result.update(sim.run()), daemon=True)
    master.start()
    sock = sock_dir / f"{channel}.sock"
    deadline = time.monotonic() + 30
    while not sock.exists() and time.monotonic() < deadline:
        time.sleep(0.01)
    assert sock.exists(), "the master did not open its bus"

    def bus_factory(*args, channel=None, bustype=None, **kw):
        assert (channel, bustype) == ("can0", "socketcan")
        # TCC parses every frame it receives as an MIT reply (it asserts on the bench's 4-byte
        # encoder frames), so its socket gets a filter for the motors' reply ID, as one would
        # set on a shared real bus
        return can.Bus(interface="can_emulator", channel=bound.bus.get("channel") or "m03",
                       socket_dir=str(sock_dir), autostart=False, name="tcc",
                       can_filters=[{"can_id": 0, "can_mask": 0x7FF, "extended": False}])
    monkeypatch.setattr(mit_can.can.interface, "Bus", bus_factory)
    try:
        with mit_can.TMotorManager_mit_can(motor_type="AK80-9", motor_ID=1) as dev:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", RuntimeWarning)
                dev.update()
                start = dev.position
                dev.set_impedance_gains_real_unit(K=30.0, B=1.0)
                dev.position = start - 0.9          # the motor shaft, 0.3 rad at the joint
                for _ in range(300):                # >= 1.2 s of updates at 250 Hz
                    time.sleep(0.004)
                    dev.update()
                reached = dev.position
    finally:
        man = mit_can.CAN_Manager._instance
        if man is not None:
            man.notifier.stop()
            man.bus.shutdown()
            mit_can.CAN_Manager._instance = None
    master.join(60)
    assert not master.is_alive()
    assert reached == pytest.approx(start - 0.9, abs=0.05)
    sig = load_signals(out)
    # the FMU's own motor angle went there too (TCC reads what the FMU computed)
    assert abs(sig["knee.q"] - (start - 0.9)).min() < 0.05
    s = result
    assert s["clock"] == "realtime" and s["simulated_time_s"] == pytest.approx(4.0)
    lat = s["master_step_lateness_s"]
    assert lat["n"] >= 3900 and lat["p50"] >= 0.0        # measured, not asserted on
    assert s["participants"]["nodes"]["knee"]["commands"] > 200
