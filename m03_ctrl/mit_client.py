"""An MIT-mode client for N AK-series motors on one python-can bus (standard library + python-can
+ the codec :mod:`can_emulator.ak_protocol`; nothing of the emulator).

- Commands: 8-byte MIT frames to arbitration ID = motor ID, packed with each motor's own
  :class:`~can_emulator.ak_protocol.MitRanges` (TCC's clamping encoder); a value outside the
  range is clamped by the encoder and counted (``clamped``). One ``can.Message`` per motor
  carries its commands, its data replaced in place before each ``send`` (a bus takes the
  frame's bytes at ``send``, as python-can's interfaces do).
- Replies: accepted on ``reply_id`` (0, BK's master ID) and matched on ``data[0]`` = motor ID, as
  TMotorCANControl does; 8-byte (with temperature and error) and 6-byte (legacy) replies. The
  position field wraps past the range (the firmware keeps the low 16 bits): the client unwraps
  it by counting crossings, as TCC does.
- Per motor the latest (q, dq, tau, temperature, error, stamp) and counters: replies, missed
  periods (a period whose command got no reply by the next tick), the longest run of missed
  periods, faults (error byte != 0), clamped commands, malformed replies.
- Motor mode: :meth:`MitClient.enter` sends, to each motor that has not answered yet, a limp
  command (zero gains, so a firmware that applies its last command on entering motor mode —
  DFKI's "kick" — applies nothing) and FC, and repeats every retry interval; :meth:`exit_all`
  sends FD to every motor.
Time comes from the caller (the bus clock); frames are stamped with ``msg.timestamp`` converted
to that clock by ``stamp_of``.
"""
from __future__ import annotations

import errno
import math
from dataclasses import dataclass

import can

from can_emulator import ak_protocol as ak

LIMP = ak.MitCommand(0.0, 0.0, 0.0, 0.0, 0.0)
PACE_WAITS = 50     # waits for room in a full transmit queue per frame (start-up, FD), see _send


@dataclass
class MotorState:
    """Latest reply and counters of one motor (angles rad, speed rad/s, torque N m, degC)."""
    name: str
    can_id: int
    q: float = math.nan
    dq: float = math.nan
    tau: float = math.nan
    temperature: int | None = None
    error: int | None = None
    stamp: float | None = None          # bus time of the latest reply
    replies: int = 0
    missed: int = 0                     # periods without a reply to the period's command
    missed_run: int = 0                 # current run of consecutive missed periods
    max_missed_run: int = 0
    faults: int = 0                     # replies that turned the error byte from 0 to != 0
    fault_code: int = 0                 # latest non-zero error code
    faulted: bool = False
    clamped: int = 0
    malformed: int = 0
    answered_since_tick: bool = False
    commanded: bool = False             # a command was sent in the period that just ended
    _raw_p: float | None = None
    _turns: int = 0

    def as_dict(self) -> dict:
        return {"id": self.can_id, "replies": self.replies, "missed": self.missed,
                "max_missed_run": self.max_missed_run, "faults": self.faults,
                "fault_code": self.fault_code, "clamped": self.clamped,
                "malformed_replies": self.malformed, "temperature": self.temperature,
                "error": self.error}


class MitClient:
    """MIT-mode client for ``motors`` (:class:`m03_ctrl.config.MotorSpec`, in order)."""

    def __init__(self, bus: can.BusABC, motors, reply_id: int = ak.MASTER_ID,
                 temperature_encoding: str = "raw", stamp_of=None, stamp_offset: float = 0.0):
        """A reply's stamp is ``stamp_of(msg)`` if given, else ``msg.timestamp - stamp_offset``
        (the same number without a call per frame)."""
        self.bus = bus
        self.motors = list(motors)
        self.reply_id = reply_id
        self.temperature_encoding = temperature_encoding
        self.stamp_of = stamp_of
        self._stamp_offset = stamp_offset
        self.state = [MotorState(m.name, m.can_id) for m in self.motors]
        self._by_id = {m.can_id: i for i, m in enumerate(self.motors)}
        self.send_errors = 0
        # per motor one Message for its commands, its data replaced in place before each send
        # (the bus copies a frame's bytes when it is sent; python-can's interfaces do)
        self._cmd_msgs = [can.Message(0.0, m.can_id, False, False, False, None, None,
                                      bytearray(8)) for m in self.motors]
        # per motor: the codec with its scales computed once (the per-frame paths)
        self._pack = [ak.mit_command_packer(m.ranges) for m in self.motors]
        self._decode = [ak.mit_reply_decoder(m.ranges, temperature_encoding) for m in self.motors]
        self._limits = [(r.p_min, r.p_max, r.v_min, r.v_max, r.kp_min, r.kp_max, r.kd_min,
                         r.kd_max, r.t_min, r.t_max) for r in (m.ranges for m in self.motors)]
        # the unwrap period of the 16-bit position field
        self._p_period = [(m.ranges.p_max - m.ranges.p_min) * 65536 / 65535 for m in self.motors]
        # per motor what handle() needs of a reply, in one tuple: its state, decoder, and the
        # unwrap period and half period
        self._reply_path = [(s, d, p, p / 2) for s, d, p in zip(self.state, self._decode,
                                                               self._p_period)]
        self.new_faults: list[int] = []     # motor indices that faulted since last taken

    # --- frames out -------------------------------------------------------------------------
    def _send(self, can_id: int, data: bytes, pace=None) -> bool:
        """Send one frame; False (counted in ``send_errors``) when the bus refuses it. With
        ``pace`` (a callable that waits a little on the bus clock and reads what came), a full
        transmit queue (ENOBUFS) is waited out, up to ``PACE_WAITS`` times, instead of losing
        the frame: start-up and FD send a burst of frames to all motors at once, more than a
        CAN interface's default queue of 10 holds."""
        # (python-can's own positional order: timestamp, arbitration_id, is_extended_id,
        # is_remote_frame, is_error_frame, channel, dlc, data; dlc from the data)
        return self._send_msg(can.Message(0.0, can_id, False, False, False, None, None, data), pace)

    def _send_msg(self, msg: can.Message, pace=None) -> bool:
        try:
            self.bus.send(msg)
            return True
        except can.CanOperationError as exc:
            return self._send_refused(msg, pace, exc)

    def _send_refused(self, msg: can.Message, pace, exc: can.CanOperationError) -> bool:
        """:meth:`_send_msg` after the bus refused ``msg`` with ``exc``."""
        waits = 0
        while pace is not None and exc.error_code == errno.ENOBUFS and waits < PACE_WAITS:
            waits += 1
            pace()
            try:
                self.bus.send(msg)
                return True
            except can.CanOperationError as again:
                exc = again
        self.send_errors += 1
        return False

    def send_command(self, i: int, cmd: ak.MitCommand, pace=None) -> bool:
        """Pack and send ``cmd`` to motor i; counts a clamped (out-of-range) command."""
        p, v, kp, kd, t = cmd.p_des, cmd.v_des, cmd.kp, cmd.kd, cmd.t_ff
        p0, p1, v0, v1, kp0, kp1, kd0, kd1, t0, t1 = self._limits[i]
        s = self.state[i]
        if not (p0 <= p <= p1 and v0 <= v <= v1 and kp0 <= kp <= kp1 and kd0 <= kd <= kd1
                and t0 <= t <= t1):
            s.clamped += 1
        data = self._pack[i](p, v, kp, kd, t)
        s.commanded = True
        if len(data) != 8:                      # (a codec giving another length: a new frame)
            return self._send(self.motors[i].can_id, data, pace)
        msg = self._cmd_msgs[i]
        msg.data[:] = data
        return self._send_msg(msg, pace)

    def send_special(self, i: int, kind: ak.Special, pace=None) -> bool:
        return self._send(self.motors[i].can_id, ak.special_frame(kind), pace)

    # --- frames in --------------------------------------------------------------------------
    def handle(self, msg: can.Message) -> bool:
        """Take ``msg`` if it is a reply of one of our motors (True), else leave it (False)."""
        data = msg.data
        if (msg.arbitration_id != self.reply_id or msg.is_extended_id or msg.is_remote_frame
                or msg.is_error_frame or not data):
            return False
        i = self._by_id.get(data[0])
        if i is None:
            return False
        s, decode, period, half = self._reply_path[i]
        n = len(data)
        if n != 8 and n != 6:
            s.malformed += 1
            return True
        _id, position, s.dq, s.tau, s.temperature, error = decode(data)
        s.error = error
        raw = s._raw_p
        if raw is not None:                       # unwrap the 16-bit position field
            if position - raw > half:
                s._turns -= 1
            elif raw - position > half:
                s._turns += 1
            s.q = position + s._turns * period
        else:
            s.q = position
        s._raw_p = position
        s.stamp = (msg.timestamp - self._stamp_offset if self.stamp_of is None
                   else self.stamp_of(msg))
        s.replies += 1
        s.answered_since_tick = True
        if error:
            s.fault_code = error
            if not s.faulted:
                s.faulted = True
                s.faults += 1
                self.new_faults.append(i)
        return True

    def end_period(self) -> list[int]:
        """At a tick: count a missed period for each motor commanded in the period that just
        ended without a reply since. Returns the indices of motors that missed this one."""
        missed = []
        for i, s in enumerate(self.state):
            if s.commanded and not s.answered_since_tick:
                s.missed += 1
                s.missed_run += 1
                s.max_missed_run = max(s.max_missed_run, s.missed_run)
                missed.append(i)
            elif s.answered_since_tick:
                s.missed_run = 0
            s.answered_since_tick = False
            s.commanded = False
        return missed

    def take_new_faults(self) -> list[int]:
        out, self.new_faults = self.new_faults, []
        return out

    # --- motor mode ---------------------------------------------------------------------------
    def enter(self, clock, drain, retries: int, interval: float, hold=None,
              poll: float = 0.001) -> list[int]:
        """Enter motor mode on every motor; returns the indices that never answered.

        Per attempt, to each motor that has not answered yet: a limp command (zero gains: a
        firmware that applies its last command on entering motor mode — DFKI's "kick" — then
        applies nothing stale); once it has answered (its reply gives the position) and if
        ``hold`` gives its (kp, kd), a hold command at that position; then FC. Replies are
        awaited up to ``interval`` s, looking every ``poll`` s on ``clock`` (``drain()`` hands
        received frames to :meth:`handle`), ``retries`` times. With ``hold``, a firmware that
        applies its last command on FC holds the motor from that instant (no limp gap before
        the first control period: a standing robot does not sag)."""
        def await_replies(idx, before):
            t_end = clock.now() + interval
            while True:
                step = min(poll, t_end - clock.now())
                if step <= 0:
                    break
                clock.sleep(step)
                drain()
                if all(self.state[i].replies > before[i] for i in idx):
                    break
            return [i for i in idx if self.state[i].replies == before[i]]

        def pace():                  # a full transmit queue: let the bus carry some frames
            clock.sleep(poll)
            drain()

        waiting = list(range(len(self.motors)))
        for _ in range(retries):
            before = [s.replies for s in self.state]
            for i in waiting:
                self.send_command(i, LIMP, pace)
            await_replies(waiting, before)
            before = [s.replies for s in self.state]
            for i in waiting:
                s = self.state[i]
                if hold is not None and s.replies and math.isfinite(s.q):
                    self.send_command(i, ak.MitCommand(s.q, 0.0, hold[i][0], hold[i][1], 0.0),
                                      pace)
                self.send_special(i, ak.Special.ENTER_MOTOR_MODE, pace)
            waiting = await_replies(waiting, before)
            if not waiting:
                break
        for s in self.state:               # the start-up frames are no control period's
            s.commanded = s.answered_since_tick = False
        return waiting

    def exit_all(self, pace=None) -> None:
        """FD (exit motor mode) to every motor (``pace``: see :meth:`_send`)."""
        for i in range(len(self.motors)):
            self.send_special(i, ak.Special.EXIT_MOTOR_MODE, pace)
