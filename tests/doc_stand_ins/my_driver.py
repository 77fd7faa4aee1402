#!/usr/bin/env python3
"""Stand-in for "your driver" in the docs' recipes (tests/test_docs.py): a plain SocketCAN program
(python-can's `socketcan` interface, nothing of this project) that enters motor mode on AK80-9
ID 1, waits for its reply, prints it, and exits motor mode. Exit 0 when the motor answered."""
import sys
import time

import can

ENTER, EXIT = bytes.fromhex("FFFFFFFFFFFFFFFC"), bytes.fromhex("FFFFFFFFFFFFFFFD")


def main(channel: str) -> int:
    deadline = time.monotonic() + 10.0
    while True:                      # the motors' process may still be starting the bus
        try:
            bus = can.Bus(interface="socketcan", channel=channel)
            break
        except (OSError, can.CanError) as exc:
            if time.monotonic() > deadline:
                print(f"my_driver: cannot open {channel}: {exc}", file=sys.stderr)
                return 1
            time.sleep(0.2)
    with bus:
        while time.monotonic() < deadline:
            bus.send(can.Message(arbitration_id=1, is_extended_id=False, data=ENTER))
            reply = bus.recv(timeout=0.2)
            while reply is not None and not (reply.arbitration_id == 0 and reply.data[:1] == b"\x01"):
                reply = bus.recv(timeout=0.2)
            if reply is not None:
                print(f"motor 1 answered: {reply.data.hex()}")
                bus.send(can.Message(arbitration_id=1, is_extended_id=False, data=EXIT))
                return 0
    print("my_driver: motor 1 did not answer", file=sys.stderr)
    return 1


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1] if len(sys.argv) > 1 else "can0"))
