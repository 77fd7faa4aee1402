"""The same nodes on a real kernel SocketCAN channel (vcan0): skipped where the kernel has none.

Set up on Linux: ``modprobe vcan; ip link add dev vcan0 type vcan; ip link set up vcan0``.
"""
from __future__ import annotations

import os
import socket

import can
import pytest

pytestmark = pytest.mark.socketcan

CHANNEL = os.environ.get("M03_VCAN", "vcan0")


def _vcan_available() -> bool:
    if not hasattr(socket, "AF_CAN"):
        return False
    try:
        s = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
    except OSError:
        return False
    try:
        s.bind((CHANNEL,))
    except OSError:
        return False
    finally:
        s.close()
    return True


if not _vcan_available():
    pytest.skip(f"no kernel SocketCAN channel {CHANNEL} here (AF_CAN/vcan unavailable)",
                allow_module_level=True)


def test_ak_node_serves_a_driver_on_vcan():
    from can_emulator.ak_node import AkNode, AkNodeConfig
    from can_emulator.node_runner import NodeRunner
    from can_emulator.tiny_plant import TinyPlant

    node_bus = can.Bus(interface="socketcan", channel=CHANNEL)
    driver = can.Bus(interface="socketcan", channel=CHANNEL,
                     can_filters=[{"can_id": 0, "can_mask": 0x7FF, "extended": False}])
    runner = NodeRunner(node_bus, [AkNode(AkNodeConfig(motor_id=1), TinyPlant())]).start()
    try:
        driver.send(can.Message(arbitration_id=1, is_extended_id=False,
                                data=bytes.fromhex("FFFFFFFFFFFFFFFC")))
        reply = driver.recv(1.0)
        assert reply is not None and reply.arbitration_id == 0 and reply.data[0] == 1
        driver.send(can.Message(arbitration_id=1, is_extended_id=False,
                                data=bytes.fromhex("8000800000000800")))
        reply = driver.recv(1.0)
        assert reply is not None and reply.data[0] == 1 and reply.dlc == 8
    finally:
        runner.stop()
        driver.shutdown()
        node_bus.shutdown()
