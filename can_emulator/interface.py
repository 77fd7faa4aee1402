"""python-can interface ``can_emulator``: ``can.Bus(interface="can_emulator", channel="m03")``.

Registered through python-can's ``can.interface`` entry point, so it works in any process and in
python-can's own tools (``python -m can.logger -i can_emulator -c m03``, ``can.player``,
``can.viewer``). Each bus object is one member of the channel's bus server
(:mod:`can_emulator.bus_server`); if no server runs on the channel, the first member starts one
(``autostart=True``): a detached process that exits ``idle_exit`` seconds after its last member
left. Its socket is ``<dir>/<channel>.sock`` (see :mod:`can_emulator.bus_protocol`), its log
``<dir>/<channel>.log``.

Keyword arguments (all optional): ``receive_own_messages`` (like ``CAN_RAW_RECV_OWN_MSGS``),
``can_filters`` (applied by the server as the kernel does), ``tx_queue_len`` (this member's
transmit queue; a full queue makes ``send`` raise ``CanOperationError`` with ENOBUFS),
``name`` (shown in statistics; fault targets), ``bitrate``/``clock`` (checked against the running
server; used to start one), and for an auto-started server ``start_members``, ``seed``, ``faults``,
``idle_exit``, ``stats_json``, ``socket_dir``, ``autostart``, ``cpu`` (pin this process).
``rx_queue_len`` (default 8192): frames this member may leave unread (it sleeps, or only sends);
further frames are dropped and counted in ``bus.rx_overflow`` (with a warning), as a SocketCAN
socket with a full receive buffer drops them.
``restart_ms`` (default 0, as SocketCAN's ``restart-ms``): after a bus-off caused by error
counters, restart this member's controller automatically that many ms later (0: it stays bus-off
until :meth:`EmulatorBus.restart_controller`); a restarted controller is error-active again after
the ISO 11898-1 recovery sequence of 128 × 11 recessive bits on the bus.
``batch_sends`` (lockstep, default False): the frames a member sends go to the server together
with its next wait (``recv`` that blocks, ``bus.clock.sleep``, a control request, ``shutdown``) in
one datagram; virtual time cannot move while the member runs, so the bus sees exactly what one
datagram per frame gives (same timestamps, same log), without a server wake-up per frame. The
price: a member killed before it waits again takes those frames with it (the server never had
them, so they are not counted ``member_gone``); by default each frame reaches the server in
``send``. The co-simulation master turns it on for the controller it starts (python-can's
``CAN_CONFIG`` environment variable, which ``can.Bus`` merges into its arguments).
``rt_priority`` (realtime: put this process under SCHED_FIFO; measured to cut delivery lateness
on a loaded machine by an order of magnitude, see the benchmark). ``busy_poll_us`` (realtime,
default 0): each ``recv`` polls the socket without sleeping for this long before it blocks, so a
frame handed out shortly before its end of frame is not delayed by a process wake-up (costs CPU);
the recommended realtime set-up (``cpu``, ``rt_priority``, ``busy_poll_us`` and the server's
options) is in ``can_emulator/BUS.md``. ``control_only=True`` joins without being a member (statistics, faults, shutdown; no traffic; never
waited for in lockstep).

``bus.clock`` is the bus's clock (``now()``, ``sleep()``; :mod:`can_emulator.clock`); message
timestamps are in its time base (seconds since the server started). In lockstep mode this member
counts as waiting only inside ``recv()`` and ``bus.clock.sleep()``; use one bus object per thread
of control.
"""
from __future__ import annotations

import errno
import fcntl
import itertools
import json
import logging
import os
import select
import socket
import struct
import subprocess
import sys
import threading
import time
from collections import deque

from can import BusABC, BusState, CanInitializationError, CanOperationError, Message

from . import bus_protocol as bp
from .bus_stats import write_json
from .can_frame import (
    CAN_EFF_FLAG, CAN_EFF_MASK, CAN_ERR_FLAG, CAN_ERR_MASK, CAN_FRAME, CAN_RTR_FLAG,
    CAN_SFF_MASK, FrameError, filters_from_python_can, make_frame,
)

log = logging.getLogger("can_emulator.interface")

SPIN_NS = int(os.environ.get("M03_CAN_SPIN_US", "200")) * 1000  # realtime: busy-poll before due
# Busy-polling yields the CPU on every turn: under SCHED_FIFO a spinning process would otherwise
# keep every other process of its priority off its CPU until it blocks (measured: members on
# one CPU then delayed each other by a whole burst of frames, 0.3-0.7 ms at p99).
_yield_cpu = getattr(os, "sched_yield", lambda: None)
# a received frame as held in the receive queue: (timestamp ns, FRAME flags, can_id with its
# flags, len, the 8 data bytes) - a SPEC_ENTRY (timestamp, flags, can_frame) unpacked in one call
_ENTRY = struct.Struct("=qB7xIB3x8s")
_FRAME_FIELDS = struct.Struct("=IB3x8s")    # a struct can_frame's can_id, len and data
assert _ENTRY.size == bp.SPEC_ENTRY.size and _FRAME_FIELDS.size == CAN_FRAME.size
_ID_FLAGS = CAN_EFF_FLAG | CAN_RTR_FLAG | CAN_ERR_FLAG
# (the receive path's two bit tests as a comparison and a table lookup, the interpreter's
# specialised paths where & on ints is its generic one: can_id is 32 bits unsigned with the
# flags its top three, so "no flag" is "below the lowest flag"; flags is one byte)
assert _ID_FLAGS == 0xE0000000 and CAN_ERR_FLAG == 0x20000000
_IS_RX = tuple(not f & bp.FRAME_OWN for f in range(256))   # flags -> Message.is_rx
DEFAULT_RX_QUEUE_LEN = 8192   # frames a member may leave unread (cf. a SocketCAN socket's rcvbuf)
_STATES = {"active": BusState.ACTIVE, "passive": BusState.PASSIVE, "bus_off": BusState.ERROR}
_new_message = object.__new__
# (bytearray + bytes is a new bytearray of the bytes, at half the cost of bytearray(bytes): no
# argument parsing. This one is never handed out, so never changed.)
_NO_BYTES = bytearray()
_MESSAGE_SLOTS = frozenset({"timestamp", "arbitration_id", "is_extended_id", "is_remote_frame",
                            "is_error_frame", "channel", "dlc", "data", "is_fd", "is_rx",
                            "bitrate_switch", "error_state_indicator"})


def _fast_message_ok() -> bool:
    """Whether the installed python-can's Message is what the receive path's direct slot stores
    assume (python-can 4.x): a slotted class whose data attributes are exactly _MESSAGE_SLOTS,
    so that storing each of them gives the object its constructor would build (checked here on
    a sample, attribute by attribute). Otherwise the receive path calls the constructor."""
    slots = set(getattr(Message, "__slots__", ())) - {"__weakref__"}
    if slots != _MESSAGE_SLOTS or hasattr(Message(), "__dict__"):
        return False
    ref = Message(1.5, 0x123, False, False, False, "ch", 3, bytearray(b"abc"), False, True)
    msg = _new_message(Message)
    for name, value in (("timestamp", 1.5), ("arbitration_id", 0x123), ("is_extended_id", False),
                        ("is_remote_frame", False), ("is_error_frame", False), ("channel", "ch"),
                        ("is_fd", False), ("bitrate_switch", False),
                        ("error_state_indicator", False), ("is_rx", True),
                        ("data", bytearray(b"abc")), ("dlc", 3)):
        setattr(msg, name, value)
    return all(getattr(msg, a) == getattr(ref, a) and type(getattr(msg, a)) is
               type(getattr(ref, a)) for a in _MESSAGE_SLOTS) and msg.equals(ref)


_FAST_MESSAGE = _fast_message_ok()


class ServerGone(CanOperationError):
    """The bus server closed this member's connection (it stopped or died)."""


class LockstepClock:
    """Virtual time of a lockstep bus, as seen by one member (see :mod:`can_emulator.clock`)."""

    def __init__(self, bus: "EmulatorBus"):
        self._bus = bus

    def now(self) -> float:
        return self._bus._now_ns * 1e-9

    def sleep(self, seconds: float) -> None:
        self._bus._lockstep_sleep(seconds)


class RealtimeClock:
    """Wall time of a realtime bus: seconds since its server started (monotonic clock)."""

    def __init__(self, epoch_ns: int):
        self.epoch_ns = epoch_ns

    def now(self) -> float:
        return (time.monotonic_ns() - self.epoch_ns) * 1e-9

    def sleep(self, seconds: float) -> None:
        """Sleep precisely: OS sleep for the bulk, busy-wait the last 200 µs."""
        if seconds <= 0:
            return
        end = time.monotonic_ns() + int(seconds * 1e9)
        bulk = end - SPIN_NS - time.monotonic_ns()
        if bulk > 0:
            time.sleep(bulk * 1e-9)
        while time.monotonic_ns() < end:
            _yield_cpu()


class EmulatorBus(BusABC):
    """One member of the emulated CAN bus of ``channel`` (see the module docstring)."""

    def __init__(self, channel: str = "m03", can_filters=None, receive_own_messages: bool = False,
                 bitrate: int | None = None, clock: str | None = None,
                 tx_queue_len: int | None = None, name: str | None = None,
                 autostart: bool = True, socket_dir: str | None = None,
                 start_members: int = 0, seed: int = 0, faults: dict | str | None = None,
                 idle_exit: float = 2.0, stats_json: str | None = None,
                 connect_timeout: float = 10.0, cpu: int | None = None, fd: bool = False,
                 control_only: bool = False, rt_priority: int | None = None,
                 tx_latency: float | None = None, busy_poll_us: float = 0,
                 restart_ms: float = 0, rx_queue_len: int = DEFAULT_RX_QUEUE_LEN,
                 batch_sends: bool = False, **kwargs):
        if fd:
            raise CanInitializationError("can_emulator emulates classical CAN only (fd=True given)")
        if clock is not None and clock not in bp.CLOCKS:
            raise ValueError(f"clock {clock!r}: one of {bp.CLOCKS}")
        bitrate = bp.whole_number("bitrate", bitrate, 1_000, 1_000_000,
                                  "classical CAN runs 1 kbit/s .. 1 Mbit/s")
        tx_queue_len = bp.whole_number("tx_queue_len", tx_queue_len, 1, bp.MAX_TX_QUEUE_LEN,
                                       "frames")
        self.channel = bp.check_channel(str(channel))
        try:
            self._path = bp.socket_path(self.channel, socket_dir)
        except PermissionError as exc:
            raise CanInitializationError(str(exc)) from exc
        self._lock = threading.RLock()
        self._reply_cv = threading.Condition()
        self._replies: dict[int, dict] = {}
        self._reply_parts: dict[int, list[bytes]] = {}
        self._req_ids = itertools.count(1)
        if not 1 <= int(rx_queue_len) <= 1 << 24:
            raise ValueError(f"rx_queue_len {rx_queue_len!r}: 1 .. {1 << 24} frames")
        self._rx: deque = deque()
        self.rx_queue_len = int(rx_queue_len)
        self.rx_overflow = 0             # frames dropped here: this member's receive queue was full
        self._overflow_unreported = False  # (reported with the next datagram: REPORT)
        self._frames_received = 0
        self._woken = False
        self._now_ns = 0
        self._errors: deque[str] = deque(maxlen=32)
        self._state = "active"
        self._tx_sent_since_sync = 0
        self._queued_at_sync = 0
        self._done_at_sync = 0
        self._done_hint = 0
        self._spec: deque = deque()      # lockstep lookahead frames (see bus_protocol)
        self._spec_used = 0
        self._spec_ok = False            # the last waking FRAME's lookahead may be used
        self._txbuf: list[bytes] = []    # lockstep: can_frames sent since the last wait (they
                                         # go to the server with the next WAIT: WAIT_SENDS)
        self._batch = bool(batch_sends)
        self._log_recv = log.isEnabledFor(self.RECV_LOGGING_LEVEL)
        self._recv_own = bool(receive_own_messages)
        if not 0 <= busy_poll_us <= 1e6:
            raise ValueError(f"busy_poll_us {busy_poll_us!r}: 0 .. 1e6 microseconds")
        self._busy_poll_ns = int(busy_poll_us * 1000)
        self.control_only = bool(control_only)
        self._sock = None
        self._ready = None               # fileno(): the ReadyFd (realtime), made on first use
        if cpu is not None:
            os.sched_setaffinity(0, {int(cpu)})

        server_args = {"bitrate": bitrate, "clock": clock, "start_members": start_members,
                       "seed": seed, "faults": faults, "idle_exit": idle_exit,
                       "stats_json": stats_json, "socket_dir": socket_dir,
                       "tx_latency": tx_latency}
        self._sock = self._connect(autostart, server_args, connect_timeout)
        self._rbuf = bytearray(bp.MAX_DATAGRAM)   # every datagram is read into this (no per-read
        self._rview = memoryview(self._rbuf)      # allocation; lookahead datagrams are large)
        self._readable = select.poll()   # cheap "anything to read?" before a drain (no exception)
        self._readable.register(self._sock, select.POLLIN | select.POLLHUP | select.POLLERR)
        hello = {"version": bp.PROTOCOL_VERSION, "name": name or _default_name(),
                 "pid": os.getpid(), "receive_own_messages": self._recv_own,
                 "filters": filters_from_python_can(can_filters), "err_mask": CAN_ERR_MASK,
                 "tx_queue_len": tx_queue_len, "control_only": bool(control_only),
                 "restart_ms": restart_ms}
        self._sock.send(bp.pack_json(bp.HELLO, hello))
        welcome = self._await_welcome(connect_timeout)
        cfg = welcome["config"]
        self.server_config = cfg
        self.member_id = welcome["member_id"]
        self.tx_queue_len = welcome["tx_queue_len"]
        self._state = welcome.get("state", "active")
        self._now_ns = welcome["now_ns"]
        if bitrate is not None and int(bitrate) != cfg["bitrate"]:
            self._sock.close()
            raise CanInitializationError(f"bus {self.channel!r} runs at {cfg['bitrate']} bit/s, "
                                         f"not the {bitrate} bit/s asked for")
        if clock is not None and clock != cfg["clock"]:
            self._sock.close()
            raise CanInitializationError(f"bus {self.channel!r} runs a {cfg['clock']} clock, not "
                                         f"{clock}")
        self.lockstep = cfg["clock"] == "lockstep"
        self.bitrate = cfg["bitrate"]
        self._epoch_ns = welcome["epoch_ns"]
        self.clock = LockstepClock(self) if self.lockstep else RealtimeClock(self._epoch_ns)
        if not self.lockstep:
            bp.reduce_timer_slack()
            problem = bp.set_realtime_priority(rt_priority)
            if problem:
                log.warning("%s: %s", self.channel_info, problem)
        self.channel_info = (f"can_emulator channel {self.channel!r} ({cfg['clock']}, "
                             f"{self.bitrate} bit/s, member {self.member_id})")
        self._can_filters_applied = False
        super().__init__(channel=self.channel, can_filters=can_filters, **kwargs)
        self._can_filters_applied = True

    # -- connection ---------------------------------------------------------------------------------
    def _try_connect(self):
        sock = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
        try:
            sock.connect(str(self._path))
        except OSError:
            sock.close()
            return None
        return sock

    def _connect(self, autostart: bool, server_args: dict, timeout: float) -> socket.socket:
        sock = self._try_connect()
        if sock is not None:
            return sock
        if not autostart:
            raise CanInitializationError(f"no bus server on channel {self.channel!r} "
                                         f"({self._path}); start one with `m03 can-bus --channel "
                                         f"{self.channel}` or pass autostart=True")
        lock_path = self._path.with_suffix(".lock")
        with open(lock_path, "w") as lock_file:
            fcntl.flock(lock_file, fcntl.LOCK_EX)  # one starter at a time
            try:
                sock = self._try_connect()
                if sock is not None:
                    return sock
                proc = _spawn_server(self.channel, self._path, server_args)
                deadline = time.monotonic() + timeout
                while time.monotonic() < deadline:
                    sock = self._try_connect()
                    if sock is not None:
                        return sock
                    if proc.poll() is not None:
                        break
                    time.sleep(0.01)
                log_path = self._path.with_suffix(".log")
                raise CanInitializationError(f"could not start the bus server of channel "
                                             f"{self.channel!r}; see {log_path}")
            finally:
                fcntl.flock(lock_file, fcntl.LOCK_UN)

    def _await_welcome(self, timeout: float) -> dict:
        self._sock.settimeout(timeout)
        try:
            while True:
                data = self._sock.recv(65536)
                if not data:
                    raise CanInitializationError(f"bus server of {self.channel!r} closed the "
                                                 f"connection during join")
                kind = data[0]
                if kind == bp.WELCOME:
                    return json.loads(data[bp.HEADER_SIZE:])
                if kind == bp.NOTICE and b'"error"' in data:
                    body = json.loads(data[bp.HEADER_SIZE:])
                    raise CanInitializationError(f"bus refused join: {body['error']}")
        except socket.timeout as exc:
            raise CanInitializationError(f"no answer from the bus server of {self.channel!r}") from exc
        finally:
            self._sock.settimeout(None)
            self._sock.setblocking(True)

    # -- reading the socket -------------------------------------------------------------------------
    def _dispatch(self, data: bytes) -> None:
        if not data:
            raise ServerGone(f"bus server of channel {self.channel!r} went away")
        kind, flags, _res, aux, t_ns = bp.HEADER.unpack_from(data)
        if kind == bp.FRAME:
            self._frames_received += 1
            end = bp.HEADER_SIZE + CAN_FRAME.size
            if flags & bp.FRAME_WOKE:
                # lookahead entries follow the frame (see bus_protocol)
                self._spec_ok = True
                self._spec.clear()
                step = bp.SPEC_ENTRY.size
                self._spec.extend(_ENTRY.unpack_from(data, i)
                                  for i in range(end, len(data) - step + 1, step))
            if self.lockstep and t_ns > self._now_ns:
                self._now_ns = t_ns
            if aux > self._done_hint:
                self._done_hint = aux
            if len(self._rx) >= self.rx_queue_len:
                self._overflow()
                return
            self._rx.append((t_ns, flags, *_FRAME_FIELDS.unpack_from(data, bp.HEADER_SIZE)))
            return
        if self.lockstep and t_ns > self._now_ns and kind != bp.REPLY:
            self._now_ns = t_ns
        if kind == bp.WAKE:
            # (lockstep, version 2) the frames delivered while this member slept come with it;
            # whether recv logs each frame (python-can's level-9 "Received" line) is looked up
            # here, once per wake-up, not per frame
            self._log_recv = log.isEnabledFor(self.RECV_LOGGING_LEVEL)
            step = bp.SPEC_ENTRY.size
            n = (len(data) - bp.HEADER_SIZE) // step
            if n:
                entries = _ENTRY.iter_unpack(data[bp.HEADER_SIZE:bp.HEADER_SIZE + n * step])
                self._frames_received += n
                rx = self._rx
                if len(rx) + n <= self.rx_queue_len:
                    rx.extend(entries)          # (the usual case: one C call for the period)
                else:
                    for entry in entries:
                        if len(rx) >= self.rx_queue_len:
                            self._overflow()
                        else:
                            rx.append(entry)
            if aux > self._done_hint:
                self._done_hint = aux
            self._woken = True
        elif kind == bp.REPLY:
            piece = data[bp.HEADER_SIZE:]
            if flags & bp.REPLY_MORE:          # a large answer comes in pieces
                self._reply_parts.setdefault(aux, []).append(piece)
                return
            parts = self._reply_parts.pop(aux, None)
            if parts:
                piece = b"".join(parts) + piece
            with self._reply_cv:
                self._replies[aux] = json.loads(piece)
                self._reply_cv.notify_all()
        elif kind == bp.NOTICE:
            body = json.loads(data[bp.HEADER_SIZE:])
            if "state" in body:
                self._state = body["state"]
                log.info("%s: controller state %s (tec %s rec %s)", self.channel_info,
                         body["state"], body.get("tec"), body.get("rec"))
            if "error" in body:
                self._errors.append(body["error"])
                log.warning("%s: bus rejected a datagram: %s", self.channel_info, body["error"])

    def _overflow(self) -> None:
        # a member that sleeps or only sends does not read: like a SocketCAN socket whose
        # receive buffer is full, newer frames are dropped (counted), memory stays bounded
        self.rx_overflow += 1
        self._overflow_unreported = True
        if self.rx_overflow == 1 or self.rx_overflow % 100_000 == 0:
            log.warning("%s: receive queue full (%d frames not read): %d frames dropped",
                        self.channel_info, self.rx_queue_len, self.rx_overflow)

    def _out(self, data: bytes) -> None:
        """Send a datagram to the server, first reporting consumed lookahead frames (COMMIT)
        and frames its full receive queue dropped since the last report (REPORT). A server that
        closed the connection (stopped, died) is ServerGone, python-can's CanOperationError."""
        try:
            if self._overflow_unreported:
                self._overflow_unreported = False
                self._sock.send(bp.pack(bp.REPORT, aux=self.rx_overflow))
            if self._spec_ok or self._spec:
                if self._spec_used:
                    self._sock.send(bp.pack(bp.COMMIT, aux=self._spec_used))
                self._spec_used = 0
                self._spec.clear()
                self._spec_ok = False
            if self._txbuf:
                frames, self._txbuf = self._txbuf, []
                if data[0] == bp.WAIT:
                    # virtual time stood still since these were sent: queueing them with the wait
                    # is what one SEND each would have done, in one datagram
                    data = (bytes((bp.WAIT, data[1] | bp.WAIT_SENDS)) + data[2:bp.HEADER_SIZE]
                            + b"".join(frames))
                else:
                    for f in frames:
                        self._sock.send(_SEND_HEADER + f)
            self._sock.send(data)
        except (BrokenPipeError, ConnectionResetError) as exc:
            raise ServerGone(f"bus server of channel {self.channel!r} went away ({exc})") from exc

    def _drain(self) -> None:
        """Read everything already in the socket, without blocking (caller holds the lock)."""
        if not self._readable.poll(0):
            return
        sock = self._sock
        while True:
            try:
                n = sock.recv_into(self._rbuf, bp.MAX_DATAGRAM, socket.MSG_DONTWAIT)
            except (BlockingIOError, InterruptedError):
                return
            except OSError as exc:
                raise _read_error(self.channel_info, exc) from exc
            self._dispatch(bytes(self._rview[:n]))

    def _read_blocking(self, timeout: float | None = None) -> bool:
        """Wait for one datagram (at most ``timeout`` s) and dispatch it; False on timeout."""
        if timeout is not None:
            r, _, _ = select.select([self._sock], [], [], max(0.0, timeout))
            if not r:
                return False
        try:
            n = self._sock.recv_into(self._rbuf, bp.MAX_DATAGRAM)
        except OSError as exc:
            raise _read_error(self.channel_info, exc) from exc
        self._dispatch(bytes(self._rview[:n]))
        return True

    def _message(self, item) -> Message:
        """The python-can Message of an rx entry (t_ns, flags, can_id with flags, len, data)."""
        t_ns, flags, can_id, dlc, data = item
        if dlc > 8:
            dlc = 8
        if can_id < CAN_ERR_FLAG:                # (= not can_id & _ID_FLAGS)
            # the common case (a data frame, standard ID), per frame
            if _FAST_MESSAGE:
                # what Message(timestamp, can_id, False, False, False, channel, dlc, data,
                # False, is_rx) gives, its slots stored directly (see _fast_message_ok)
                msg = _new_message(Message)
                msg.timestamp = t_ns * 1e-9
                msg.arbitration_id = can_id
                msg.is_extended_id = msg.is_remote_frame = msg.is_error_frame = False
                msg.channel = self.channel
                msg.is_fd = msg.bitrate_switch = msg.error_state_indicator = False
                msg.is_rx = _IS_RX[flags]
                msg.data = _NO_BYTES + (data if dlc == 8 else data[:dlc])
                msg.dlc = dlc
                return msg
            return Message(t_ns * 1e-9, can_id, False, False, False, self.channel, dlc,
                           bytearray(data[:dlc]), False, not flags & bp.FRAME_OWN)
        is_error = bool(can_id & CAN_ERR_FLAG)
        ext = bool(can_id & CAN_EFF_FLAG)
        rtr = bool(can_id & CAN_RTR_FLAG)
        return Message(timestamp=t_ns * 1e-9,
                       arbitration_id=can_id & (CAN_ERR_MASK if is_error else
                                                (CAN_EFF_MASK if ext else CAN_SFF_MASK)),
                       is_extended_id=ext, is_remote_frame=rtr, is_error_frame=is_error,
                       dlc=dlc, data=None if rtr else data[:dlc], channel=self.channel,
                       is_rx=not (flags & bp.FRAME_OWN), check=False)

    # -- python-can API -----------------------------------------------------------------------------
    def recv(self, timeout: float | None = None) -> Message | None:
        """Next frame for this member, or None after ``timeout`` seconds of *bus* time.

        Lockstep: virtual time (waiting lets the bus advance). Realtime: a frame is returned at
        its end-of-frame time, not earlier. Filters are applied by the server.
        """
        rx = self._rx
        if rx and self.lockstep and not self._is_shutdown:
            # the lockstep hot path (a controller draining what its wake-up brought): as
            # _recv_lockstep, which hands out held frames without reading the socket. Without
            # the lock: it guards the socket and the poll object, which this path does not
            # touch, and a held frame is taken by one atomic popleft (a thread that finds the
            # queue emptied by another meanwhile goes the way below, as when it was empty)
            try:
                entry = rx.popleft()
            except IndexError:
                entry = None
            if entry is not None:
                msg = self._message(entry)
                if self._log_recv:          # (python-can's "Received" debug line; see _dispatch)
                    log.log(self.RECV_LOGGING_LEVEL, "Received: %s", msg)
                return msg
        msg, _ = self._recv_internal(timeout)
        if self._ready is not None:
            self._arm_ready()
        if msg is not None:
            log.log(self.RECV_LOGGING_LEVEL, "Received: %s", msg)
        return msg

    def fileno(self) -> int:
        """A descriptor readable exactly when :meth:`recv` has a frame (or the socket has data
        to read), for ``select``/``asyncio`` (python-can's ``Notifier(bus, ..., loop=loop)`` then
        needs no thread). Realtime only: in lockstep a member that waits in an event loop
        does not wait on the bus clock, so time would stand still; there this raises
        ``NotImplementedError`` and python-can's ``Notifier`` falls back to its reader thread,
        whose ``recv(timeout)`` is a lockstep wait."""
        if self.lockstep:
            raise NotImplementedError(
                f"{self.channel_info}: fileno() is for the realtime clock; in lockstep a member "
                f"must wait in recv() or bus.clock.sleep() (python-can's Notifier then uses its "
                f"reader thread)")
        if self._is_shutdown:
            raise CanOperationError(f"{self.channel_info} is shut down")
        if self._ready is None:
            from .ready_fd import ReadyFd
            self._ready = ReadyFd(self._sock.fileno())
            self._arm_ready()
        return self._ready.fileno()

    def _arm_ready(self) -> None:
        """fileno(): readable when the first queued frame falls due (or now, if it is)."""
        rx = self._rx
        self._ready.arm(rx[0][0] + self._epoch_ns if rx else None)

    def _recv_internal(self, timeout: float | None):
        if self._is_shutdown:
            raise CanOperationError(f"{self.channel_info} is shut down")
        if self.control_only:
            raise CanOperationError(f"{self.channel_info} is a control-only connection")
        with self._lock:
            if self.lockstep:
                return self._recv_lockstep(timeout), True
            return self._recv_realtime(timeout), True

    def _held(self) -> Message | None:
        """The first frame of the receive queue as a Message, or None when it holds none (or
        another thread's recv took the last one meanwhile: recv's lock-free path)."""
        rx = self._rx
        if rx:
            try:
                entry = rx.popleft()
            except IndexError:
                return None
            return self._message(entry)
        return None

    def _recv_lockstep(self, timeout: float | None) -> Message | None:
        # while this member runs, virtual time stands still: nothing newer than what it
        # already holds can reach it, so no socket read is needed to keep the order
        msg = self._held()
        if msg is not None:
            return msg
        if timeout is not None and timeout <= 0 and self._batch and not (self._spec_ok
                                                                         or self._spec):
            # a batching member polling (recv(0)) with nothing held: nothing can be in its
            # socket either (as in send: since its wake-up it has sent nothing to the server,
            # and virtual time stands still while it runs), so no poll() system call
            return None
        if not self._spec:
            self._drain()  # (while it consumes lookahead frames nothing else can be sent to it)
        msg = self._held()
        if msg is not None:
            return msg
        if timeout is not None and timeout <= 0:
            return None
        deadline = bp.NO_DEADLINE if timeout is None else self._now_ns + max(1, round(timeout * 1e9))
        if self._spec and self._spec[0][0] <= deadline:
            # what the server would deliver next, since this member did nothing but wait
            entry = self._spec.popleft()
            self._spec_used += 1
            self._now_ns = entry[0]
            return self._message(entry)
        self._woken = False
        self._out(bp.pack(bp.WAIT, flags=bp.WAIT_ON_FRAME,
                          aux=self._frames_received & 0xFFFFFFFF, time_ns=deadline))
        while True:
            self._read_blocking()
            msg = self._held()
            if msg is not None:
                return msg
            if self._woken:
                return None

    def _recv_realtime(self, timeout: float | None) -> Message | None:
        epoch = self._epoch_ns
        start = time.monotonic_ns()
        deadline = None if timeout is None else start + max(0, int(timeout * 1e9))
        poll_until = start + self._busy_poll_ns  # spin, not sleep, this long for a datagram
        rx = self._rx
        while True:
            self._drain()
            now = time.monotonic_ns()
            if rx and rx[0][0] + epoch <= now:
                return self._message(rx.popleft())
            target = deadline
            if rx:
                due = rx[0][0] + epoch
                target = due if target is None or due < target else target
            if deadline is not None and now >= deadline:
                return None
            left = None if target is None else target - now
            if now < poll_until and (left is None or left > SPIN_NS):
                _yield_cpu()  # busy-poll window: no wake-up latency if a frame arrives now
            elif left is None or left > SPIN_NS:
                r, _, _ = select.select([self._sock], [], [],
                                        None if left is None else (left - SPIN_NS) * 1e-9)
            else:
                _yield_cpu()  # spin (the loop re-drains without blocking), letting others run

    def _lockstep_sleep(self, seconds: float) -> None:
        if seconds <= 0:
            return
        with self._lock:
            deadline = self._now_ns + max(1, round(seconds * 1e9))
            self._woken = False
            self._out(bp.pack(bp.WAIT, time_ns=deadline))
            while not self._woken:
                self._read_blocking()

    def send(self, msg: Message, timeout: float | None = None) -> None:
        """Queue ``msg`` in this member's transmit queue.

        Raises ValueError for a frame classical CAN cannot carry (ID/DLC out of range, CAN FD,
        error frame), ``CanOperationError`` when the controller is bus-off or the transmit queue
        is full (ENOBUFS, as python-can's socketcan raises), or when the bus rejected an earlier
        datagram of this member.
        """
        if self._is_shutdown:
            raise CanOperationError(f"{self.channel_info} is shut down")
        if self.control_only:
            raise CanOperationError(f"{self.channel_info} is a control-only connection")
        batched = self._batch and self.lockstep and not (self._spec_ok or self._spec)
        if (batched and not self._errors and self._state != "bus_off" and
                self._queued_at_sync + self._tx_sent_since_sync - self._done_hint
                + self._done_at_sync < self.tx_queue_len and self._lock.acquire(False)):
            # the hot path of a batching lockstep member (as below: the frame's bytes packed
            # now, held until its next wait), a standard-ID data frame checked as _wire_frame
            try:
                ident, data, dlc = msg.arbitration_id, msg.data, msg.dlc
                if (not (msg.is_fd or msg.is_error_frame or msg.is_remote_frame
                         or msg.is_extended_id) and type(ident) is int and type(dlc) is int
                        and 0 <= dlc <= 8 and len(data) == dlc and 0 <= ident <= CAN_SFF_MASK):
                    self._txbuf.append(_CAN_FRAME_PACK(ident, dlc, 0, 0, 0, data))
                    self._tx_sent_since_sync += 1
                    return
            finally:
                self._lock.release()
        wire = _wire_frame(msg)
        # the lock first: the poll object may not be used by two threads at once (a thread
        # blocked in recv() holds the lock and reads the socket itself). A batching lockstep
        # member has nothing to read here: virtual time stands still while it runs and its
        # frames so far are still with it, so the server has had nothing to answer since the
        # wake-up (a notice comes with the next wait's answer, as it would on SocketCAN)
        if not batched and self._lock.acquire(blocking=False):
            try:
                self._drain()
            finally:
                self._lock.release()
            if self._ready is not None:   # (frames it read: re-arm fileno())
                self._arm_ready()
        if self._errors:
            raise CanOperationError(f"{self.channel_info}: bus rejected an earlier frame: "
                                    f"{self._errors.popleft()}")
        if self._state == "bus_off":
            raise CanOperationError(f"{self.channel_info}: controller is bus-off; frame not sent")
        if (self._queued_at_sync + self._tx_sent_since_sync - self._done_hint + self._done_at_sync
                >= self.tx_queue_len):   # = self._inflight(), inlined: the per-frame hot path
            self._sync_tx_status()
            if self._inflight() >= self.tx_queue_len:
                hint = ("; lockstep: virtual time stands still while this member runs, so its "
                        "queue drains only while it waits (recv with a timeout, bus.clock.sleep) "
                        "- a program that sleeps on the wall clock needs the realtime clock"
                        if self.lockstep else "")
                raise CanOperationError(
                    f"Failed to transmit: [Errno {errno.ENOBUFS}] No buffer space available: "
                    f"transmit queue of {self.channel_info} is full ({self.tx_queue_len} "
                    f"frames){hint}", error_code=errno.ENOBUFS)
        if batched and self._lock.acquire(False):
            # (the hot path of a lockstep member: held until its next wait, see _out; a frame
            # sent by another thread while this one waits in recv() goes out at once below)
            try:
                self._txbuf.append(_CAN_FRAME_PACK(*wire))
            finally:
                self._lock.release()
            self._tx_sent_since_sync += 1
            return
        stamp = 0 if self.lockstep else time.monotonic_ns() - self._epoch_ns
        try:
            datagram = _SEND_DATAGRAM.pack(bp.SEND, 0, 0, 0, stamp, *wire)
            if self._spec_ok or self._spec:
                self._out(datagram)          # reports consumed lookahead first
            else:
                self._sock.send(datagram)
        except OSError as exc:
            raise CanOperationError(f"{self.channel_info}: send failed: {exc}",
                                    error_code=exc.errno) from exc
        self._tx_sent_since_sync += 1

    @staticmethod
    def _to_frame(msg: Message):
        if msg.is_fd:
            raise FrameError("CAN FD frames are not emulated (classical CAN only)")
        if msg.is_error_frame:
            raise FrameError("members may not transmit error frames")
        return make_frame(msg.arbitration_id, bytes(msg.data), is_extended_id=msg.is_extended_id,
                          is_remote_frame=msg.is_remote_frame, dlc=msg.dlc)

    def _inflight(self) -> int:
        return self._queued_at_sync + self._tx_sent_since_sync - (self._done_hint - self._done_at_sync)

    def _sync_tx_status(self) -> None:
        st = self._request("tx_status")
        self._queued_at_sync = st["queued"]
        self._done_at_sync = self._done_hint = st["tx_done"]
        self._tx_sent_since_sync = 0
        self._state = st["state"]

    def _request(self, op: str, timeout: float = 10.0, **args):
        """Send a control request and return its result (raises CanOperationError on error)."""
        try:
            return self._request_inner(op, timeout, args)
        finally:
            if self._ready is not None:   # (it may have read frames: re-arm fileno())
                self._arm_ready()

    def _request_inner(self, op: str, timeout: float, args: dict):
        req_id = next(self._req_ids)
        self._out(bp.pack_json(bp.CTRL, {"op": op, **args}, aux=req_id))
        end = time.monotonic() + timeout
        while True:
            with self._reply_cv:
                if req_id in self._replies:
                    answer = self._replies.pop(req_id)
                    break
            if time.monotonic() > end:
                raise CanOperationError(f"{self.channel_info}: no answer to {op!r}")
            if self._lock.acquire(timeout=0.001):
                try:
                    if req_id not in self._replies:
                        self._read_blocking(0.05)
                finally:
                    self._lock.release()
            else:
                with self._reply_cv:
                    if req_id not in self._replies:
                        self._reply_cv.wait(0.01)
        if not answer["ok"]:
            raise CanOperationError(f"{self.channel_info}: {op} failed: {answer['error']}")
        return answer["result"]

    def _apply_filters(self, filters) -> None:
        if self._sock is None or self.control_only or not getattr(self, "_can_filters_applied", False):
            return  # given in HELLO already
        self._request("set_filters", filters=filters_from_python_can(filters),
                      err_mask=CAN_ERR_MASK)

    @property
    def state(self) -> BusState:
        """ACTIVE, PASSIVE (error-passive) or ERROR (bus-off), as the server reports it."""
        if self._lock.acquire(blocking=False):
            try:
                self._drain()
            finally:
                self._lock.release()
        return _STATES[self._state]

    @state.setter
    def state(self, new_state: BusState) -> None:
        raise NotImplementedError("can_emulator has no listen-only mode")

    @property
    def receive_own_messages(self) -> bool:
        return self._recv_own

    @receive_own_messages.setter
    def receive_own_messages(self, value: bool) -> None:
        self._request("set_receive_own", value=bool(value))
        self._recv_own = bool(value)

    def restart_controller(self) -> None:
        """Restart this member's bus-off CAN controller, as ``ip link set canX type can restart``
        does: it becomes error-active (a ``CAN_ERR_RESTARTED`` error frame tells it) once it has
        seen 128 runs of 11 recessive bits on the bus. Raises ``CanOperationError`` with EBUSY
        when the controller is not bus-off, or a fault holds it there."""
        result = self._request("restart")
        if not result["restarted"]:
            raise CanOperationError(f"{self.channel_info}: cannot restart: {result['reason']}",
                                    error_code=errno.EBUSY)

    def flush_tx_buffer(self) -> None:
        """Drop this member's frames still waiting in its transmit queue."""
        self._request("flush_tx")
        self._sync_tx_status()

    def shutdown(self) -> None:
        if self._is_shutdown:
            return
        super().shutdown()
        if self._ready is not None:
            self._ready.close()
        if self._sock is not None:
            try:
                self._out(bp.pack(bp.BYE))  # frames still queued go out, as on SocketCAN
            except (OSError, ServerGone):
                pass
            try:
                self._sock.close()
            except OSError:
                pass

    # -- emulator extras ----------------------------------------------------------------------------
    def bus_stats(self) -> dict:
        """The server's statistics: bus load, per-ID counts and queue-to-EOF latency, drops."""
        return self._request("stats")

    def write_bus_stats(self, path) -> str:
        """Write the server's statistics (:meth:`bus_stats`) as JSON to ``path``, from this
        process (the server writes files only into its own socket folder); returns the path."""
        return write_json(path, self.bus_stats())

    def set_faults(self, seed: int | None = None, **faults) -> dict:
        """Replace the bus's active faults (see :class:`can_emulator.bus_faults.Faults`)."""
        return self._request("set_faults", faults=faults, seed=seed)

    def members(self) -> list[dict]:
        """Who is on the bus (id, name, pid, state, counters)."""
        return self._request("members")

    def wait_for_members(self, n: int, timeout: float = 10.0) -> None:
        """Block (wall clock) until at least ``n`` members have joined; TimeoutError otherwise."""
        end = time.monotonic() + timeout
        while len(self.members()) < n:
            if time.monotonic() > end:
                raise TimeoutError(f"{self.channel_info}: fewer than {n} members after {timeout} s")
            time.sleep(0.01)

    def shutdown_server(self) -> None:
        """Stop the bus server of this channel (every member is disconnected). A server that
        is already gone, or that closes the connection before its answer arrives, is what was
        asked for; anything else (no answer, a refusal, this bus shut down) raises
        ``CanOperationError``."""
        if self._is_shutdown:
            raise CanOperationError(f"{self.channel_info} is shut down: cannot reach its server")
        try:
            self._request("shutdown", timeout=10.0)
        except ServerGone:
            pass
        except (BrokenPipeError, ConnectionResetError):
            pass  # it had stopped before the request went out

    @staticmethod
    def _detect_available_configs():
        try:
            d = bp.socket_dir()
        except OSError:
            return []
        return [{"interface": "can_emulator", "channel": p.stem} for p in sorted(d.glob("*.sock"))
                if _server_listens(p)]


_SEND_DATAGRAM = struct.Struct("=BBHIq" + CAN_FRAME.format.lstrip("="))  # header + can_frame
_SEND_HEADER = bp.pack(bp.SEND)
_CAN_FRAME_PACK = CAN_FRAME.pack


def _wire_frame(msg: Message) -> tuple:
    """The ``struct can_frame`` fields of ``msg`` (can_id with flags, len, pad, res0, len8_dlc,
    data), validated: the common case directly, anything unusual through
    :meth:`EmulatorBus._to_frame`, which raises the precise error."""
    if not (msg.is_fd or msg.is_error_frame or msg.is_remote_frame):
        ident, data, dlc = msg.arbitration_id, msg.data, msg.dlc
        if type(ident) is int and type(dlc) is int and 0 <= dlc <= 8 and len(data) == dlc:
            if msg.is_extended_id:
                if 0 <= ident <= CAN_EFF_MASK:
                    return ident | CAN_EFF_FLAG, dlc, 0, 0, 0, bytes(data)
            elif 0 <= ident <= CAN_SFF_MASK:
                return ident, dlc, 0, 0, 0, bytes(data)
    frame = EmulatorBus._to_frame(msg)
    return frame.can_id, frame.dlc, 0, 0, 0, frame.data


def _server_listens(path) -> bool:
    """Whether a bus server accepts connections on the socket ``path`` (a server that was killed
    leaves its socket file behind; connecting to it is refused)."""
    probe = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
    try:
        probe.settimeout(1.0)
        probe.connect(str(path))
        return True
    except OSError:
        return False
    finally:
        probe.close()


def _read_error(where: str, exc: OSError) -> CanOperationError:
    cls = ServerGone if isinstance(exc, ConnectionResetError) else CanOperationError
    return cls(f"{where}: {exc}", error_code=exc.errno)


def _default_name() -> str:
    prog = os.path.basename(sys.argv[0]) if sys.argv and sys.argv[0] else "python"
    return f"{prog}:{os.getpid()}"


def _spawn_server(channel: str, path, args: dict) -> subprocess.Popen:
    cmd = [sys.executable, "-m", "can_emulator.bus_server", "--channel", channel,
           "--idle-exit", str(args.get("idle_exit") if args.get("idle_exit") is not None else 2.0)]
    if args.get("bitrate"):
        cmd += ["--bitrate", str(int(args["bitrate"]))]
    if args.get("clock"):
        cmd += ["--clock", args["clock"]]
    if args.get("start_members"):
        cmd += ["--start-members", str(int(args["start_members"]))]
    if args.get("seed"):
        cmd += ["--seed", str(int(args["seed"]))]
    if args.get("faults"):
        faults = args["faults"]
        cmd += ["--faults", faults if isinstance(faults, str) else json.dumps(faults)]
    if args.get("stats_json"):
        cmd += ["--stats-json", str(args["stats_json"])]
    if args.get("socket_dir"):
        cmd += ["--socket-dir", str(args["socket_dir"])]
    if args.get("tx_latency"):
        cmd += ["--tx-latency", repr(float(args["tx_latency"]))]
    log_file = open(path.with_suffix(".log"), "ab")
    try:
        return subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=log_file, stderr=log_file,
                                start_new_session=True, close_fds=True)
    finally:
        log_file.close()
