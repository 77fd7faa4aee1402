"""Unmodified TMotorCANControl 1.2.6 (PyPI) drives an emulated AK80-9.

TCC hard-codes ``can.interface.Bus(channel='can0', bustype='socketcan')`` and runs
``sudo ip link`` through ``os.system``; the test redirects both by monkeypatching (its code is not
edited): the bus factory returns a bus of ours, ``os.system`` records the commands instead of
running them. TCC's singleton ``CAN_Manager`` is reset before and destroyed (its ``__del__`` runs
``ip link set can0 down``) while the patch is still in place.
"""
from __future__ import annotations

import gc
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
    if not _emulator_registered():
        pytest.skip("the project's can_emulator python-can interface is not installed yet")
    from can_emulator.bus_server import BusServer      # the canbus engineer's bus
    server = BusServer(clock="realtime").start()
    channel = server.channel
    return (can.Bus(interface="can_emulator", channel=channel),
            lambda: can.Bus(interface="can_emulator", channel=channel), server)


BUSES = {"virtual": _virtual_pair, "emulator-realtime": _emulator_realtime_pair}


@pytest.fixture
def tcc_patched(monkeypatch):
    """Patch TCC's bus and os.system; yields (patch, system_calls); cleans the singleton up."""
    system_calls: list[str] = []
    monkeypatch.setattr(mit_can.os, "system", lambda cmd: system_calls.append(cmd) or 0)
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
            with warnings.catch_warnings(record=True) as caught:
                warnings.simplefilter("always")
                while time.time() < t_end:
                    time.sleep(0.004)
                    dev.update()
            no_data = [w for w in caught if "no data from motor" in str(w.message)]
            assert no_data == [], "TCC saw a reply gap of more than 0.1 s in its control loop"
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
        runner.stop()
        node_bus.shutdown()
        if server is not None:
            server.stop()
    assert any("ip link set can0 up" in c for c in system_calls)   # redirected, never run
