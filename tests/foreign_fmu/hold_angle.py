"""A minimal controller for the foreign FMU's motor: python-can's Bus API and the stdlib MIT
codec only. Enters motor mode, then every ``--period`` s sends an MIT command holding
``--target`` rad (PD with gravity feed-forward ``--tau-ff``), reads the replies, and writes
``t,p,v,tau`` of each reply to ``--log`` (CSV). On the emulator's lockstep bus it sleeps on the
bus's virtual clock (``bus.clock``); elsewhere on the wall clock.

    python hold_angle.py --channel CH [--interface can_emulator] --duration 2 --log out.csv
"""
from __future__ import annotations

import argparse
import time

import can

from can_emulator import ak_protocol as ak


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--channel", required=True)
    ap.add_argument("--interface", default="can_emulator")
    ap.add_argument("--duration", type=float, required=True)
    ap.add_argument("--log", required=True)
    ap.add_argument("--id", type=int, default=1)
    ap.add_argument("--target", type=float, default=1.0, help="rad at the motor output shaft")
    ap.add_argument("--kp", type=float, default=20.0)
    ap.add_argument("--kd", type=float, default=0.5)
    ap.add_argument("--tau-ff", type=float, default=0.0)
    ap.add_argument("--period", type=float, default=0.005)
    args = ap.parse_args(argv)
    bus = can.Bus(interface=args.interface, channel=args.channel)
    clock = getattr(bus, "clock", None)
    now = clock.now if clock is not None else time.monotonic
    sleep = clock.sleep if clock is not None else time.sleep
    rows = []
    try:
        t0 = now()
        bus.send(can.Message(arbitration_id=args.id, data=ak.ENTER_MOTOR_MODE, is_extended_id=False))
        k = 0
        while True:
            t = now() - t0
            if t >= args.duration:
                break
            data = ak.pack_mit_command(args.target, 0.0, args.kp, args.kd, args.tau_ff)
            bus.send(can.Message(arbitration_id=args.id, data=data, is_extended_id=False))
            deadline = t0 + (k + 1) * args.period
            while True:
                left = deadline - now()
                if left <= 0:
                    break
                msg = bus.recv(timeout=left)
                if msg is None:
                    break
                if msg.arbitration_id == ak.MASTER_ID and len(msg.data) >= 6 and msg.data[0] == args.id:
                    r = ak.unpack_mit_reply(bytes(msg.data))
                    rows.append((msg.timestamp, r.position, r.velocity, r.torque))
            k += 1
            left = t0 + k * args.period - now()
            if left > 0:
                sleep(left)
    finally:
        bus.shutdown()
        with open(args.log, "w") as f:
            f.write("t,p,v,tau\n")
            f.writelines(f"{t!r},{p!r},{v!r},{tau!r}\n" for t, p, v, tau in rows)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
