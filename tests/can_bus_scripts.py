"""Scripted bus members run as separate processes by the bus tests.

    python tests/can_bus_scripts.py responder --channel CH --dir D --motor 3 --out log.txt
    python tests/can_bus_scripts.py controller --channel CH --dir D --cycles 20 --out log.txt
    python tests/can_bus_scripts.py listener --channel CH --dir D --out log.txt
    python tests/can_bus_scripts.py die --channel CH --dir D --frames 20 [--wait-first]

Every member logs what it receives as candump-style lines with exact nanosecond timestamps.
A frame on ID 0x7FF ends the responders and the listener.
"""
from __future__ import annotations

import argparse
import os
import signal
import time
import sys

import can

STOP_ID = 0x7FF


def line(m: can.Message) -> str:
    kind = "E" if m.is_error_frame else ("T" if m.is_extended_id else "S")
    return f"{round(m.timestamp * 1e9)} {kind} {m.arbitration_id:X} {bytes(m.data).hex()}\n"


def open_bus(a, **kw) -> can.BusABC:
    return can.Bus(interface="can_emulator", channel=a.channel, socket_dir=a.dir,
                   autostart=False, **kw)


def responder(a) -> int:
    bus = open_bus(a, name=f"motor{a.motor}", can_filters=[
        {"can_id": a.motor, "can_mask": 0x7FF, "extended": False},
        {"can_id": STOP_ID, "can_mask": 0x7FF, "extended": False}])
    with open(a.out, "w") as out:
        while True:
            m = bus.recv(None)
            out.write(line(m))
            if m.arbitration_id == STOP_ID:
                break
            bus.clock.sleep(a.latency)
            d = bytes(m.data)
            bus.send(can.Message(arbitration_id=0, is_extended_id=False,
                                 data=bytes([a.motor]) + d[:2] + bytes([0x80, 0x08, 0, 0x19, 0])))
    bus.shutdown()
    return 0


def controller(a) -> int:
    bus = open_bus(a, name="controller", receive_own_messages=True, tx_queue_len=16)
    with open(a.out, "w") as out:
        for k in range(a.cycles):
            for motor in range(1, a.motors + 1):
                p = 32768 + 37 * k + motor
                bus.send(can.Message(arbitration_id=motor, is_extended_id=False,
                                     data=bytes([p >> 8, p & 0xFF, 0x80, 0, 0, 0, 8, 0])))
            end = bus.clock.now() + a.period
            while (left := end - bus.clock.now()) > 0:
                m = bus.recv(left)
                if m is not None:
                    out.write(line(m))
        bus.send(can.Message(arbitration_id=STOP_ID, is_extended_id=False, data=b""))
        while (m := bus.recv(0.01)) is not None:
            out.write(line(m))
    bus.shutdown()
    return 0


def listener(a) -> int:
    bus = open_bus(a, name="listener")
    with open(a.out, "w") as out:
        while True:
            m = bus.recv(None)
            out.write(line(m))
            if m.arbitration_id == STOP_ID and not m.is_error_frame:
                break
    bus.shutdown()
    return 0


def die(a) -> int:
    bus = open_bus(a, name="doomed", tx_queue_len=max(a.frames, 1), batch_sends=a.batch)
    if a.wait_first:
        bus.recv(None)  # wait for any frame, then flood and die
    if a.sleep_first:
        time.sleep(a.sleep_first)  # frames sent meanwhile stay unread in its socket
    for i in range(a.frames):
        bus.send(can.Message(arbitration_id=0x400 + i, is_extended_id=False, data=b"\x55" * 8))
    os.kill(os.getpid(), signal.SIGKILL)
    return 1


def main(argv=None) -> int:
    p = argparse.ArgumentParser()
    p.add_argument("role", choices=["responder", "controller", "listener", "die"])
    p.add_argument("--channel", required=True)
    p.add_argument("--dir", required=True)
    p.add_argument("--out", default=os.devnull)
    p.add_argument("--motor", type=int, default=1)
    p.add_argument("--motors", type=int, default=2)
    p.add_argument("--cycles", type=int, default=10)
    p.add_argument("--period", type=float, default=0.002)
    p.add_argument("--latency", type=float, default=0.0)
    p.add_argument("--frames", type=int, default=20)
    p.add_argument("--wait-first", action="store_true")
    p.add_argument("--sleep-first", type=float, default=0.0)
    p.add_argument("--batch", action="store_true")   # lockstep: sends travel with the next wait
    a = p.parse_args(argv)
    return {"responder": responder, "controller": controller, "listener": listener,
            "die": die}[a.role](a)


if __name__ == "__main__":
    sys.exit(main())
