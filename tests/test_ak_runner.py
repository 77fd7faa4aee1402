"""Several nodes on one python-can bus in one thread, and the `m03 motors` command."""
from __future__ import annotations

import importlib.metadata
import json
import math
import os
import signal
import subprocess
import sys
import threading
import time
import uuid

import can
import pytest
from ak_harness import private_socket_dir

from can_emulator import ak_protocol as ak
from can_emulator.ak_node import AkNode, AkNodeConfig, FirmwareState
from can_emulator.node_runner import NodeRunner, motors_main
from can_emulator.tiny_plant import TinyPlant


def _recv_all(bus, n, timeout=10.0):
    """Up to n frames, waiting at most ``timeout`` wall s (generous: returns as soon as n came)."""
    out, end = [], time.monotonic() + timeout
    while len(out) < n and time.monotonic() < end:
        m = bus.recv(0.05)
        if m is not None:
            out.append(m)
    return out


def test_six_motors_one_thread_each_answers_for_itself():
    ch = f"run-{uuid.uuid4().hex[:8]}"
    node_bus, client = can.Bus(interface="virtual", channel=ch), can.Bus(interface="virtual", channel=ch)
    plants = {i: TinyPlant() for i in range(1, 7)}
    nodes = [AkNode(AkNodeConfig(motor_id=i, watchdog_timeout=None), plants[i]) for i in plants]
    with NodeRunner(node_bus, nodes):
        for i in plants:
            client.send(can.Message(arbitration_id=i, data=ak.ENTER_MOTOR_MODE, is_extended_id=False))
        replies = _recv_all(client, 6)
        assert sorted(m.data[0] for m in replies) == [1, 2, 3, 4, 5, 6]
        assert {m.arbitration_id for m in replies} == {0}
        for i in plants:                                   # each motor to its own target
            client.send(can.Message(arbitration_id=i, is_extended_id=False,
                                    data=ak.pack_mit_command(0.1 * i, 0, 30, 1, 0)))
        _recv_all(client, 6)
        time.sleep(0.6)
        # garbage on the bus does not disturb anybody
        client.send(can.Message(arbitration_id=3, data=b"\x01\x02", is_extended_id=False))
        client.send(can.Message(arbitration_id=0x7FF, data=b"\xff" * 8, is_extended_id=False))
        for i in plants:
            client.send(can.Message(arbitration_id=i, is_extended_id=False,
                                    data=ak.pack_mit_command(0.1 * i, 0, 30, 1, 0)))
        replies = {m.data[0]: ak.unpack_mit_reply(m.data) for m in _recv_all(client, 6)}
    for i, p in plants.items():
        assert p.q == pytest.approx(0.1 * i, abs=2e-3)
        assert replies[i].position == pytest.approx(p.q, abs=2e-3)
    assert nodes[2].stats.malformed == 1
    assert all(n.state == FirmwareState.MOTOR for n in nodes)
    node_bus.shutdown()
    client.shutdown()


def test_runner_reports_a_crash_in_its_thread():
    class Broken:
        def attach(self, send): pass
        def handle(self, msg, now): pass
        def next_deadline(self): return None
        def poll(self, now): raise ZeroDivisionError("plant exploded")

    ch = f"run-{uuid.uuid4().hex[:8]}"
    bus = can.Bus(interface="virtual", channel=ch)
    runner = NodeRunner(bus, [Broken()]).start()
    end = time.monotonic() + 30.0          # (a fixed sleep races the thread's first poll)
    while runner.error is None and time.monotonic() < end:
        time.sleep(0.01)
    with pytest.raises(RuntimeError, match="node runner failed"):
        runner.stop()
    bus.shutdown()


def test_runner_that_does_not_stop_is_reported():
    class Stuck:                                   # a node whose poll never returns in time
        def __init__(self):
            self.entered, self.release = threading.Event(), threading.Event()
        def attach(self, send): pass
        def handle(self, msg, now): pass
        def next_deadline(self): return None
        def poll(self, now):
            self.entered.set()
            self.release.wait(30)

    bus = can.Bus(interface="virtual", channel=f"run-{uuid.uuid4().hex[:8]}")
    stuck = Stuck()
    runner = NodeRunner(bus, [stuck]).start()
    assert stuck.entered.wait(30)
    with pytest.raises(RuntimeError, match="did not stop"):
        runner.stop(timeout=0.2)
    stuck.release.set()
    runner.stop()                                  # now it ends
    bus.shutdown()


def test_motors_cli_runs_and_reports(capsys):
    rc = motors_main(["--interface", "virtual", "--channel", f"cli-{uuid.uuid4().hex[:6]}",
                      "--ids", "1,2,3", "--duration", "0.2"])
    assert rc == 0
    stats = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert sorted(stats["motors"]) == ["1", "2", "3"]


def test_motors_cli_with_sensors_on_virtual(capsys):
    ch = f"cli-{uuid.uuid4().hex[:6]}"
    listener = can.Bus(interface="virtual", channel=ch)
    rc = motors_main(["--interface", "virtual", "--channel", ch, "--ids", "1,2,3,4,5,6",
                      "--sensors", "--duration", "0.1"])
    assert rc == 0
    frames = []
    while (m := listener.recv(0)) is not None:
        frames.append(m.arbitration_id)
    listener.shutdown()
    assert {0x110, 0x111, 0x112, 0x113, 0x120, 0x121} <= set(frames)
    assert motors_main(["--interface", "virtual", "--channel", ch, "--ids", "1,2", "--sensors",
                        "--duration", "0.1"]) == 2          # motor 3 is not among the IDs
    assert "--sensor-map entry 'ankle_l=3': motor must be one of the --ids" in capsys.readouterr().err


def test_stand_in_encoder_reads_the_plant_at_its_own_sample_time():
    """The encoder follows its motor's plant through the 3:1 cable at the sample time, not at
    the last time the motor node happened to advance the plant."""
    from can_emulator import sensor_nodes as sn
    from can_emulator.node_runner import CABLE_RATIO, build_sensor_nodes
    plant = TinyPlant(dq0=1.0)                      # coasting: q(t) = (1 - exp(-4 t)) / 4
    sent = []
    enc = build_sensor_nodes({2: plant}, "knee_l=2", period=0.002)[0]
    enc.attach(sent.append)
    enc.poll(0.0)
    enc.poll(0.5)
    angle = sn.unpack_sensor(sent[-1].arbitration_id, sent[-1].data).values["angle"]
    q_expected = (1 - math.exp(-4.0 * 0.5)) / 4.0
    assert plant.time == 0.5
    assert angle == pytest.approx(q_expected / CABLE_RATIO, abs=2e-3)


def test_motors_cli_bad_input_is_named():
    res = subprocess.run([sys.executable, "-m", "m03_plant.cli", "motors", "--channel", "x",
                          "--ids", "1,1"], capture_output=True, text=True)
    assert res.returncode == 2 and "distinct" in res.stderr
    res = subprocess.run([sys.executable, "-m", "m03_plant.cli", "motors", "--channel", "x",
                          "--ids", "1", "--interface", "no_such_interface"],
                         capture_output=True, text=True)
    assert res.returncode == 1 and "cannot open no_such_interface" in res.stderr


@pytest.mark.parametrize("stop_signal", [signal.SIGINT, signal.SIGTERM])
def test_motors_cli_process_serves_a_client_on_the_emulated_bus(stop_signal):
    """`m03 motors` as its own process on the project's bus (realtime); a client in this process
    enters motor mode on both motors and gets their replies; Ctrl-C (SIGINT) or SIGTERM stops it
    and it prints the counters. SIGINT must work even when this test runs in a background job,
    whose children inherit SIGINT ignored."""
    if not any(ep.name == "can_emulator" for ep in importlib.metadata.entry_points(group="can.interface")):
        pytest.skip("can_emulator interface not installed")
    sock_dir = private_socket_dir()
    channel = f"cli-{uuid.uuid4().hex[:6]}"
    client = can.Bus(interface="can_emulator", channel=channel, clock="realtime",
                     socket_dir=sock_dir, idle_exit=1.0)
    env = dict(os.environ, M03_CAN_DIR=sock_dir)
    proc = subprocess.Popen([sys.executable, "-m", "m03_plant.cli", "motors", "--channel", channel,
                             "--ids", "1,2"], env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)
    try:
        try:
            client.wait_for_members(2, timeout=60)
            # frames sent now wait in the member's socket until its runner reads them
            for i in (1, 2):
                client.send(can.Message(arbitration_id=i, data=ak.ENTER_MOTOR_MODE, is_extended_id=False))
            replies = _recv_all(client, 2, timeout=30.0)
            assert sorted(m.data[0] for m in replies) == [1, 2]
        finally:
            proc.send_signal(stop_signal)
            try:
                out, err = proc.communicate(timeout=30)
            except subprocess.TimeoutExpired:
                proc.kill()                  # never leave the process (and its bus server) behind
                out, err = proc.communicate()
                pytest.fail(f"m03 motors ignored {stop_signal.name}: {err}")
    finally:
        client.shutdown_server()
        client.shutdown()
    assert proc.returncode == 0, err
    stats = json.loads(out.strip().splitlines()[-1])
    assert stats["motors"]["1"]["replies"] == 1 and stats["motors"]["2"]["replies"] == 1


def test_node_acts_at_the_frames_bus_time_not_when_the_runner_got_to_it():
    """On the project's bus (a bus with a ``clock``) the node times a command — and so its
    watchdog — from the frame's end-of-frame timestamp: a runner that got to the frame 3 ms
    late (realtime, a busy process) still goes limp 25 ms after the command ended."""
    import can as _can
    from can_emulator import ak_protocol as _ak
    from can_emulator.ak_node import AkNode as _AkNode, AkNodeConfig as _Cfg
    from can_emulator.node_runner import NodeRunner as _Runner
    from can_emulator.tiny_plant import TinyPlant as _Tiny

    class LateClock:
        t = 0.0

        def now(self):
            return self.t

        def sleep(self, s):
            self.t += s

    class FakeBus:
        def __init__(self):
            self.clock = LateClock()
            self.queue = [_can.Message(timestamp=1.000, arbitration_id=1, is_extended_id=False,
                                       data=_ak.ENTER_MOTOR_MODE),
                          _can.Message(timestamp=1.010, arbitration_id=1, is_extended_id=False,
                                       data=_ak.pack_mit_command(0.1, 0, 10, 1, 0))]

        def recv(self, timeout=None):
            if self.queue:
                msg = self.queue.pop(0)
                self.clock.t = msg.timestamp + 0.003      # handled 3 ms after its end of frame
                return msg
            self.clock.t += timeout or 0
            return None

        def send(self, msg):
            pass

    bus = FakeBus()
    node = _AkNode(_Cfg(motor_id=1), _Tiny())
    runner = _Runner(bus, [node])
    runner.step()
    runner.step()
    assert node._last_command_time == pytest.approx(1.010)    # the frame's time, not 1.013
