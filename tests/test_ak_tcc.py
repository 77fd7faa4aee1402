"""Unmodified TMotorCANControl 1.2.6 (PyPI) drives an emulated AK80-9.

TCC hard-codes ``can.interface.Bus(channel='can0', bustype='socketcan')`` and runs
``sudo ip link`` through ``os.system``; the test redirects both (its code is not edited): the bus
factory is monkeypatched to return a bus of ours, and the ``os`` TCC's module sees is replaced by
a proxy whose ``system`` records commands instead of running them. That replacement is left in
place for the session (it touches only TCC's module namespace): TCC's singleton runs
``ip link set can0 down`` in ``__del__``, which may come late (e.g. when a failure's traceback
that held it is dropped). TCC's singleton ``CAN_Manager`` is reset before each test.
"""
from __future__ import annotations

import gc
import importlib.metadata
import os
import time
import uuid
import warnings

import can
import pytest
from ak_harness import private_socket_dir

from can_emulator.ak_node import AkNode, AkNodeConfig, FirmwareState
from can_emulator.node_runner import NodeRunner
from can_emulator.tiny_plant import TinyPlant

mit_can = pytest.importorskip("TMotorCANControl.mit_can")


def _emulator_registered() -> bool:
    return any(ep.name == "can_emulator" for ep in importlib.metadata.entry_points(group="can.interface"))


def _virtual_pair():
    channel = f"tcc-{uuid.uuid4().hex[:8]}"
    return (can.Bus(interface="virtual", channel=channel),
            lambda: can.Bus(interface="virtual", channel=channel), None)


def _emulator_realtime_pair():
    """Two members of the project's bus (can_emulator interface) in realtime mode; the first
    member auto-starts the channel's bus server, in a private socket directory."""
    if not _emulator_registered():
        pytest.skip("the project's can_emulator python-can interface is not installed")
    kw = dict(interface="can_emulator", channel=f"tcc-{uuid.uuid4().hex[:8]}", clock="realtime",
              socket_dir=private_socket_dir(), idle_exit=1.0)
    node_bus = can.Bus(name="ak-nodes", **kw)
    return node_bus, lambda: can.Bus(name="tcc", **kw), node_bus


def _socketcan_pair():
    """Two sockets on a kernel vcan channel (``$M03_VCAN``, default vcan0): the nodes serve the
    unmodified driver on real SocketCAN. Skipped where the kernel has no CAN (as here)."""
    import socket
    channel = os.environ.get("M03_VCAN", "vcan0")
    if not hasattr(socket, "AF_CAN"):
        pytest.skip("this Python has no AF_CAN (SocketCAN)")
    if not os.path.exists(f"/sys/class/net/{channel}"):
        pytest.skip(f"no SocketCAN interface {channel} (sudo ip link add dev {channel} type vcan)")
    return (can.Bus(interface="socketcan", channel=channel),
            lambda: can.Bus(interface="socketcan", channel=channel), None)


BUSES = {"virtual": _virtual_pair, "emulator-realtime": _emulator_realtime_pair,
         "socketcan-vcan": _socketcan_pair}


class NoShell:
    """``os`` as TCC sees it: everything from ``os`` except ``system``, which only records."""

    def __init__(self):
        self.calls: list[str] = []

    def system(self, cmd: str) -> int:
        self.calls.append(cmd)
        return 0

    def __getattr__(self, name):
        return getattr(os, name)


if not isinstance(mit_can.os, NoShell):
    mit_can.os = NoShell()


@pytest.fixture
def tcc_patched(monkeypatch):
    """Patch TCC's bus; yields (patch, system_calls); cleans the singleton up."""
    system_calls = mit_can.os.calls
    system_calls.clear()
    monkeypatch.setattr(mit_can.CAN_Manager, "_instance", None)

    def patch(make_bus):
        def bus_factory(*args, channel=None, bustype=None, **kw):
            assert (channel, bustype) == ("can0", "socketcan"), (channel, bustype)
            return make_bus()
        monkeypatch.setattr(mit_can.can.interface, "Bus", bus_factory)

    yield patch, system_calls
    man = mit_can.CAN_Manager._instance
    if man is not None:
        man.notifier.stop()
        man.bus.shutdown()
        mit_can.CAN_Manager._instance = None
        del man
    gc.collect()                           # CAN_Manager.__del__ runs now, under the patch


@pytest.mark.parametrize("bus_kind", [
    pytest.param(kind, marks=[pytest.mark.socketcan] if kind.startswith("socketcan") else [])
    for kind in BUSES])
def test_unmodified_tcc_drives_emulated_ak80_9(bus_kind, tcc_patched):
    patch, system_calls = tcc_patched
    node_bus, make_client_bus, server = BUSES[bus_kind]()
    patch(make_client_bus)
    plant = TinyPlant()
    node = AkNode(AkNodeConfig(motor_id=1), plant)
    runner = NodeRunner(node_bus, [node]).start()
    try:
        with mit_can.TMotorManager_mit_can(motor_type="AK80-9", motor_ID=1) as dev:
            # __enter__ passed TCC's connection check: 10 FC frames, 10 replies
            assert node.state == FirmwareState.MOTOR
            with warnings.catch_warnings():
                # TCC's own check sleeps 0.1 s without commands, so its first update() after
                # __enter__ warns about stale data on real motors too
                warnings.simplefilter("ignore", RuntimeWarning)
                dev.update()
            assert dev.position == pytest.approx(0.0, abs=1e-3)     # reads position
            dev.set_impedance_gains_real_unit(K=20.0, B=0.5)
            dev.position = 0.6
            # a fixed number of updates (>= 1 s, the rotor settles in ~0.1 s), not a wall-clock
            # window: on a loaded machine a window may hold too few updates. (TCC warns when no
            # reply came for 0.1 s; a stall of the test process can cause that: not asserted.)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", RuntimeWarning)
                for _ in range(250):
                    time.sleep(0.004)
                    dev.update()
            # the emulated rotor moved to the impedance setpoint, and TCC sees it there
            assert plant.q == pytest.approx(0.6, abs=0.01)
            assert dev.position == pytest.approx(plant.q, abs=0.01)
            assert dev.temperature == 25 and dev.error == 0
        # __exit__ powered the motor off (FD): the node left motor mode and the rotor is free
        deadline = time.monotonic() + 30.0           # generous: returns as soon as it is done
        while node.state != FirmwareState.REST and time.monotonic() < deadline:
            time.sleep(0.01)
        assert node.state == FirmwareState.REST and not plant.enabled
        assert node.stats.malformed == 0 and node.stats.commands > 100
    finally:
        if mit_can.CAN_Manager._instance is not None:   # TCC's reader thread first, then the bus
            mit_can.CAN_Manager._instance.notifier.stop()
        runner.stop()
        if server is not None:
            server.shutdown_server()
        node_bus.shutdown()
    assert any("ip link set can0 up" in c for c in system_calls)   # redirected, never run


def test_unmodified_tcc_zeroing_sees_the_pause(tcc_patched):
    """TCC's set_zero_position: 'This code will shut off communication with the motor for about
    a second' (TCC docstring). During the emulated pause TCC's own stale-data warning fires;
    afterwards TCC reads the new zero.

    TCC warns in update() when its last command went out < 0.25 s ago and no reply came for
    0.1 s. Each update() sends a command, so updating every 10 ms through the pause makes the
    warning fire on the first update after 0.1 s of silence whose predecessor is < 0.25 s old:
    a stall of this process only delays it (no single wall-clock window has to be hit)."""
    patch, _ = tcc_patched
    node_bus, make_client_bus, _ = _virtual_pair()
    patch(make_client_bus)
    plant = TinyPlant(q0=1.3)
    node = AkNode(AkNodeConfig(motor_id=2, zero_pause=1.0), plant)
    runner = NodeRunner(node_bus, [node]).start()
    try:
        with mit_can.TMotorManager_mit_can(motor_type="AK80-9", motor_ID=2) as dev:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", RuntimeWarning)
                dev.update()
            assert dev.position == pytest.approx(1.3, abs=1e-3)
            dev.set_zero_position()
            stale = False
            with warnings.catch_warnings(record=True) as during:
                warnings.simplefilter("always")
                while not stale and node.state != FirmwareState.REST:
                    time.sleep(0.01)
                    dev.update()
                    stale = any("no data from motor" in str(w.message) for w in during)
                    if node.state != FirmwareState.ZEROING:
                        break
            zeroing_when_warned = node.state == FirmwareState.ZEROING
            assert stale and zeroing_when_warned      # TCC saw the silence, during the pause
            # after the pause: one reply with the new zero, then replies to TCC's commands again
            deadline = time.monotonic() + 30.0
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", RuntimeWarning)
                while time.monotonic() < deadline:
                    dev.update()
                    if node.state == FirmwareState.MOTOR and abs(dev.position) < 0.05:
                        break
                    time.sleep(0.01)
            # TCC's idle command is not exactly zero torque (2048 of 4095 decodes to +4.4 mN m),
            # so the free rotor creeps a few mrad: the reading is small, not exactly zero
            assert abs(dev.position) < 0.05                  # was 1.3 rad: the new zero
            assert node.zero_offset == pytest.approx(1.3, abs=0.05)
            assert node.stats.dropped_while_zeroing >= 1
    finally:
        mit_can.CAN_Manager._instance.notifier.stop()
        runner.stop()
        node_bus.shutdown()
