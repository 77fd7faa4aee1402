"""Benchmark of the emulated AK80-9 nodes (ratios against peers measured in the same run).

1. Firmware path per command (decode, plant, reply encode) of ``AkNode`` in process, against the
   peer TMotorCANControl's own client-side work per command (``MIT_controller`` packing plus
   ``parse_MIT_message``): ratio > 1 means the emulated motor is cheaper than the client driving it.
2. Six motors polled back to back on the lockstep bus: control cycles per wall second, against the
   cycles per second a physical 1 Mbit/s bus allows (1 / sum of frame times): "x real time".

Usage: python tests/bench/bench_aknode.py [--fmu-dir DIR (ignored)] [--seconds S]
"""
from __future__ import annotations

import argparse
import importlib.metadata
import shutil
import sys
import tempfile
import time
import uuid

import can

from can_emulator import ak_protocol as ak
from can_emulator.ak_node import AkNode, AkNodeConfig
from can_emulator.node_runner import NodeRunner
from can_emulator.tiny_plant import TinyPlant


def bench_firmware_path(seconds: float) -> float:
    node = AkNode(AkNodeConfig(motor_id=1, watchdog_timeout=None), TinyPlant())
    node.attach(lambda msg: None)
    enter = can.Message(arbitration_id=1, data=ak.ENTER_MOTOR_MODE, is_extended_id=False)
    node.handle(enter, 0.0)
    cmd = can.Message(arbitration_id=1, data=ak.pack_mit_command(0.5, 0, 20, 1, 0), is_extended_id=False)
    n, t, end = 0, 0.0, time.perf_counter() + seconds
    while time.perf_counter() < end:
        for _ in range(200):
            t += 0.002          # 500 Hz in virtual time: 20 plant sub-steps per command
            node.handle(cmd, t)
        n += 200
    return n / seconds


def bench_tcc_client_path(seconds: float) -> float | None:
    try:
        from TMotorCANControl import mit_can
    except ImportError:
        return None

    class Codec:
        debug = False

        def send_MIT_message(self, motor_id, data):
            self.last = data

    c = Codec()
    reply = ak.pack_mit_reply(1, 0.5, 0.0, 0.0)
    n, end = 0, time.perf_counter() + seconds
    while time.perf_counter() < end:
        for _ in range(200):
            mit_can.CAN_Manager.MIT_controller(c, 1, "AK80-9", 0.5, 0.0, 20.0, 1.0, 0.0)
            mit_can.CAN_Manager.parse_MIT_message(c, reply, "AK80-9")
        n += 200
    return n / seconds


def bench_lockstep_six_motors(cycles: int) -> tuple[float, float] | None:
    if not any(ep.name == "can_emulator" for ep in importlib.metadata.entry_points(group="can.interface")):
        return None
    sock_dir = tempfile.mkdtemp(prefix="m03can-")
    kw = dict(interface="can_emulator", channel=f"bench-{uuid.uuid4().hex[:6]}", clock="lockstep",
              start_members=2, socket_dir=sock_dir, idle_exit=1.0)
    node_bus, client = can.Bus(name="nodes", **kw), can.Bus(name="client", **kw)
    nodes = [AkNode(AkNodeConfig(motor_id=i, watchdog_timeout=None), TinyPlant()) for i in range(1, 7)]
    runner = NodeRunner(node_bus, nodes).start()
    try:
        for i in range(1, 7):
            client.send(can.Message(arbitration_id=i, data=ak.ENTER_MOTOR_MODE, is_extended_id=False))
        for _ in range(6):
            client.recv(1.0)
        cmds = [can.Message(arbitration_id=i, data=ak.pack_mit_command(0.1 * i, 0, 20, 1, 0),
                            is_extended_id=False) for i in range(1, 7)]
        v0, w0 = client.clock.now(), time.perf_counter()
        for _ in range(cycles):
            for m in cmds:
                client.send(m)
            got = 0
            while got < 6:
                if client.recv(0.1) is not None:
                    got += 1
        virtual, wall = client.clock.now() - v0, time.perf_counter() - w0
    finally:
        client.shutdown()
        runner.stop()
        node_bus.shutdown_server()
        node_bus.shutdown()
        shutil.rmtree(sock_dir, ignore_errors=True)
    return cycles / wall, cycles / virtual


def main(argv=None) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--fmu-dir", default=None, help="ignored (common bench interface)")
    ap.add_argument("--seconds", type=float, default=1.0)
    args = ap.parse_args(argv)
    ours = bench_firmware_path(args.seconds)
    peer = bench_tcc_client_path(args.seconds)
    print(f"AkNode firmware path: {ours:,.0f} commands/s (each with a reply and 2 ms of plant)")
    if peer:
        print(f"peer TMotorCANControl client pack+parse: {peer:,.0f} commands/s; ratio {ours / peer:.2f}")
    res = bench_lockstep_six_motors(300)
    if res:
        wall_rate, bus_rate = res
        print(f"6 motors, lockstep bus: {wall_rate:,.0f} cycles per wall s; the physical bus allows "
              f"{bus_rate:,.0f} cycles/s; x{wall_rate / bus_rate:.2f} real time")
    return 0


if __name__ == "__main__":
    sys.exit(main())
