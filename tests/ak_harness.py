"""A virtual-time harness for one node: the test is the bus and the clock.

Frames go in through ``handle`` at the harness time; everything the node sends is captured with
the send time as timestamp. ``advance(t)`` visits every deadline the node announces on the way,
as the node runner does, so timing is exact and runs take no wall time.
"""
from __future__ import annotations

import atexit
import shutil
import tempfile

import can

from can_emulator import ak_protocol as ak
from can_emulator.ak_node import AkNode, AkNodeConfig
from can_emulator.tiny_plant import TinyPlant


class Harness:
    def __init__(self, plant=None, node=None, **config):
        self.t = 0.0
        self.sent: list[can.Message] = []
        self.plant = plant if plant is not None else TinyPlant()
        self.node = node if node is not None else AkNode(AkNodeConfig(**config), self.plant)
        self.node.attach(self._capture)
        self.node.poll(self.t)

    def _capture(self, msg: can.Message) -> None:
        msg.timestamp = self.t
        self.sent.append(msg)

    def advance(self, t_to: float) -> None:
        while True:
            d = self.node.next_deadline()
            if d is None or d > t_to:
                break
            self.t = max(self.t, d)
            self.node.poll(self.t)
        self.t = t_to
        self.node.poll(t_to)

    def frame(self, data: bytes, arbitration_id: int | None = None, extended: bool = False,
              **kw) -> list[can.Message]:
        """Deliver one frame now; the frames the node sent in response (immediately)."""
        n = len(self.sent)
        arb = self.node.config.motor_id if arbitration_id is None else arbitration_id
        self.node.handle(can.Message(arbitration_id=arb, data=data, is_extended_id=extended, **kw), self.t)
        return self.sent[n:]

    def enter(self) -> list[can.Message]:
        return self.frame(ak.ENTER_MOTOR_MODE)

    def command(self, p=0.0, v=0.0, kp=0.0, kd=0.0, t=0.0) -> list[can.Message]:
        return self.frame(ak.pack_mit_command(p, v, kp, kd, t, self.node.ranges))

    def replies(self, since: int = 0) -> list[ak.MitReply]:
        return [ak.unpack_mit_reply(m.data, self.node.ranges, self.node.config.temperature_encoding)
                for m in self.sent[since:] if not m.is_extended_id]

    def hold(self, until: float, period: float = 0.002, **cmd) -> None:
        """Send the same command every ``period`` s until ``until`` (keeps the watchdog fed)."""
        while self.t + period <= until + 1e-12:
            self.advance(self.t + period)
            self.command(**cmd)


def private_socket_dir() -> str:
    """A fresh directory for one test's bus sockets, so parallel runs never share a channel.

    Short (under /tmp: AF_UNIX paths are limited to 107 bytes) and removed when the test process
    exits, also when a test fails half-way (a bus server still idling out then loses nothing: its
    socket is only unlinked, and it exits on its own)."""
    path = tempfile.mkdtemp(prefix="m03can-")
    atexit.register(shutil.rmtree, path, True)
    return path
