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
import os
import tempfile
import importlib.metadata
import time
import uuid
import warnings

import can
import pytest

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
              socket_dir=tempfile.mkdtemp(prefix="m03can-"), idle_exit=1.0)
    node_bus = can.Bus(name="ak-nodes", **kw)
    return node_bus, lambda: can.Bus(name="tcc", **kw), node_bus


BUSES = {"virtual": _virtual_pair, "emulator-realtime": _emulator_realtime_pair}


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


@pytest.mark.parametrize("bus_kind", list(BUSES))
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
            t_end = time.time() + 1.0
            # (TCC warns when no reply came for 0.1 s; on this shared 2-core machine a stall of
            # the test process can cause that, so it is not asserted: no wall-clock assertions)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", RuntimeWarning)
                while time.time() < t_end:
                    time.sleep(0.004)
                    dev.update()
            # the emulated rotor moved to the impedance setpoint, and TCC sees it there
            assert plant.q == pytest.approx(0.6, abs=0.01)
            assert dev.position == pytest.approx(plant.q, abs=0.01)
            assert dev.temperature == 25 and dev.error == 0
        # __exit__ powered the motor off (FD): the node left motor mode and the rotor is free
        deadline = time.time() + 1.0
        while node.state != FirmwareState.REST and time.time() < deadline:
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
    afterwards TCC reads the new zero."""
    patch, _ = tcc_patched
    node_bus, make_client_bus, _ = _virtual_pair()
    patch(make_client_bus)
    plant = TinyPlant(q0=1.3)
    node = AkNode(AkNodeConfig(motor_id=2, zero_pause=0.6), plant)
    runner = NodeRunner(node_bus, [node]).start()
    try:
        with mit_can.TMotorManager_mit_can(motor_type="AK80-9", motor_ID=2) as dev:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", RuntimeWarning)
                dev.update()
            assert dev.position == pytest.approx(1.3, abs=1e-3)
            dev.set_zero_position()
            with warnings.catch_warnings(record=True) as during:
                warnings.simplefilter("always")
                time.sleep(0.15)                   # TCC warns if a command went out < 0.25 s
                dev.update()                       # ago and no reply came for 0.1 s
                time.sleep(0.15)
                dev.update()
            assert any("no data from motor" in str(w.message) for w in during)
            time.sleep(0.4)                        # pause over (0.6 s): one reply with the new zero
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", RuntimeWarning)
                for _ in range(5):
                    dev.update()
                    time.sleep(0.01)
            assert abs(dev.position) < 5e-3
            assert node.stats.dropped_while_zeroing >= 1
    finally:
        mit_can.CAN_Manager._instance.notifier.stop()
        runner.stop()
        node_bus.shutdown()
