"""The bus server: one process per channel that members join over a Unix socket.

It is the shared medium. Each member has a bounded FIFO transmit queue; whenever the bus is free,
the heads of all queues arbitrate and the lowest arbitration field wins (standard vs extended
compared bit by bit as on the wire; equal IDs by member name, then join order). The winner occupies the bus
for its exact bit length (:mod:`can_emulator.frame_timing`); receivers get it stamped with its
end-of-frame time (end of the 7-bit EOF field; the 3-bit intermission follows before the next
SOF). Every frame goes to every other member whose acceptance filters pass it, to the sender only
if it asked (``receive_own_messages``), as SocketCAN's raw sockets do.

Clocks:

- ``lockstep``: virtual time. Members tell the server when they wait (``recv`` with a timeout,
  ``clock.sleep``); time stands still while any member runs, and when all wait the server jumps
  to the next event (a delivery, an end of frame, the earliest wait deadline). Arbitration at an
  instant happens only once every member waits, so what they queued at that instant competes.
  Nothing depends on OS scheduling: same traffic, same log.
- ``realtime``: wall time (``time.monotonic_ns() - epoch``). Arbitration runs when the wall clock
  reaches the bus-free instant (the server busy-polls the last ``spin_us``); the winner is sent to
  receivers at once with its end-of-frame timestamp and each member releases it at that time
  (see :mod:`can_emulator.interface`), so process wake-up latency does not add to delivery.

The server never blocks on a member: a member that does not read loses frames (counted per member
as ``rx_overflow``), as a SocketCAN socket with a full receive buffer does.
"""
from __future__ import annotations

import argparse
import gc
import heapq
import json
import logging
import os
import random
import select
import signal
import socket
import struct
import sys
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path

from . import bus_protocol as bp
from . import keep_awake
from .bus_faults import Faults
from .bus_stats import BusStats
from .can_frame import (
    CAN_ERR_BUSERROR, CAN_ERR_BUSOFF, CAN_ERR_CRTL, CAN_ERR_CRTL_RX_PASSIVE, CAN_ERR_CRTL_TX_PASSIVE,
    CAN_EFF_FLAG, CAN_EFF_MASK, CAN_ERR_PROT, CAN_ERR_PROT_BIT, CAN_ERR_RESTARTED, CAN_MTU,
    CAN_RTR_FLAG, CAN_SFF_MASK, Acceptance, Frame, FrameError,
    error_frame, make_frame, unpack_frame,
)
from .frame_timing import ERROR_FRAME_BITS, arbitration_key, bits_to_ns, exact_frame_bits

log = logging.getLogger("can_emulator.bus")

DEFAULT_BITRATE = 1_000_000
DEFAULT_TX_QUEUE_LEN = 10     # like a Linux CAN netdev's txqueuelen
MAX_TX_QUEUE_LEN = 65536
RX_BACKLOG_LIMIT = 8192       # frames waiting for a member that does not read, before drops
EOF_TO_BUS_FREE_BITS = 3      # intermission after the end-of-frame field
DECIDE_MARGIN_NS = 100_000    # realtime: time allowed for a sent frame to reach the server
FRAME_CACHE_SIZE = 65536      # distinct frames whose FrameInfo is kept
# Bus-off recovery (ISO 11898-1): a restarted controller is error-active again once it has seen
# 128 occurrences of 11 consecutive recessive bits; every frame ends with 11 of them (ACK
# delimiter, EOF, intermission), an idle bus gives one per 11 bit times.
RECOVERY_OCCURRENCES = 128
RECESSIVE_RUN_BITS = 11
MAX_RESTART_MS = 60_000
_TIME_AT = struct.Struct("=q").unpack_from   # the header's time_ns field, at offset 8


@dataclass
class BusConfig:
    """Server configuration (also what an auto-started server is given by the first member)."""

    channel: str
    bitrate: int = DEFAULT_BITRATE
    clock: str = "realtime"
    tx_queue_len: int = DEFAULT_TX_QUEUE_LEN
    start_members: int = 0        # lockstep: virtual time stays at 0 until this many have joined
    seed: int = 0
    faults: dict = field(default_factory=dict)
    idle_exit: float | None = None  # exit after this many wall seconds without members
    stats_json: str | None = None   # write statistics here when the server stops
    spin_us: int = 200
    cpu: int | None = None          # pin the server process to this CPU
    rt_priority: int | None = None  # realtime: run the server under SCHED_FIFO at this priority
    tx_latency: float = 0.0         # s from send() until the frame can compete for the bus (the
                                    # host-to-controller path of a real adapter); both clocks
    socket_dir: str | None = None
    lookahead: int = 2048           # lockstep: at most this many speculative frames (0 = off)
    busy_poll_us: int = 0           # realtime: after a datagram, poll without sleeping this long
    keep_awake: bool | tuple = False  # keep CPUs from halting while the server runs (see
                                    # can_emulator.keep_awake; burns idle CPU time): True = the
                                    # server's own CPU if pinned, else every CPU; or CPU numbers

    def __post_init__(self):
        bp.check_channel(self.channel)
        if self.clock not in bp.CLOCKS:
            raise ValueError(f"clock {self.clock!r}: one of {bp.CLOCKS}")
        if not isinstance(self.bitrate, int) or not 1_000 <= self.bitrate <= 1_000_000:
            raise ValueError(f"bitrate {self.bitrate!r}: classical CAN runs 1 kbit/s .. 1 Mbit/s")
        if not 1 <= int(self.tx_queue_len) <= MAX_TX_QUEUE_LEN:
            raise ValueError(f"tx_queue_len {self.tx_queue_len!r}: 1..{MAX_TX_QUEUE_LEN}")
        Faults.from_dict(self.faults)  # validate early, with a clear message
        if not isinstance(self.busy_poll_us, int) or not 0 <= self.busy_poll_us <= 1_000_000:
            raise ValueError(f"busy_poll_us {self.busy_poll_us!r}: integer µs in [0, 1e6]")
        if not isinstance(self.tx_latency, (int, float)) or not 0 <= self.tx_latency <= 1:
            raise ValueError(f"tx_latency {self.tx_latency!r}: seconds in [0, 1]")
        if not isinstance(self.keep_awake, bool):
            cpus = tuple(self.keep_awake)
            usable = os.sched_getaffinity(0)
            if not cpus or any(not isinstance(c, int) or c not in usable for c in cpus):
                raise ValueError(f"keep_awake {self.keep_awake!r}: True, False or CPU numbers "
                                 f"among {sorted(usable)}")
            self.keep_awake = cpus

    def keep_awake_cpus(self) -> set[int]:
        """The CPUs kept from halting (see ``keep_awake``)."""
        if self.keep_awake is True:
            return {self.cpu} if self.cpu is not None else set(os.sched_getaffinity(0))
        return set(self.keep_awake or ())

    def public(self) -> dict:
        return {"channel": self.channel, "bitrate": self.bitrate, "clock": self.clock,
                "tx_queue_len": self.tx_queue_len, "start_members": self.start_members,
                "seed": self.seed, "tx_latency": self.tx_latency}


class FrameInfo:
    """What the bus needs of a frame, computed once (frames repeat: the server caches these by
    their 16 wire bytes): its bit length, durations at the bus's bitrate, arbitration field."""

    __slots__ = ("frame", "packed", "bits", "arb", "eof_ns", "dur_ns", "extended", "ident")

    def __init__(self, frame: Frame, bitrate: int):
        # (the per-frame path of every distinct frame: no detours through Frame's properties;
        # the frame was validated when it was made)
        self.frame = frame
        can_id = frame.can_id
        self.packed = frame.pack()
        self.extended = extended = bool(can_id & CAN_EFF_FLAG)
        remote = bool(can_id & CAN_RTR_FLAG)
        self.ident = ident = can_id & (CAN_EFF_MASK if extended else CAN_SFF_MASK)
        self.bits = bits = exact_frame_bits(ident, extended, remote, frame.dlc, frame.data)
        self.arb = arbitration_key(ident, extended, remote)
        half = bitrate // 2
        self.eof_ns = ((bits - EOF_TO_BUS_FREE_BITS) * 1_000_000_000 + half) // bitrate  # SOF
        self.dur_ns = (bits * 1_000_000_000 + half) // bitrate   # to end of EOF; to bus free


class Pending:
    """A frame in a transmit queue."""

    __slots__ = ("frame", "info", "owner", "seq", "queued_ns", "bits", "key", "attempts")

    def __init__(self, info: FrameInfo, owner, seq: int, queued_ns: int):
        self.info = info
        self.frame = info.frame
        self.owner = owner
        self.seq = seq
        self.queued_ns = queued_ns
        self.bits = info.bits
        # equal arbitration fields (two nodes, same ID): member name, then join order, so that
        # the outcome never depends on which process the OS ran first
        self.key = (info.arb, owner.name, owner.id)
        self.attempts = 0


class Member:
    """One joined connection (a python-can bus object, a node, a tool)."""

    def __init__(self, mid: int, sock: socket.socket):
        self.id = mid
        self.sock = sock
        self.fd = sock.fileno()
        self.name = f"#{mid}"
        self.pid = 0
        self.joined = False
        self.control_only = False
        self.leaving = False        # said BYE: its queue drains, then it is gone
        self.recv_own = False
        self.acceptance = Acceptance()
        self.queue: deque[Pending] = deque()
        self.tx_queue_len = DEFAULT_TX_QUEUE_LEN
        self.on_wire = 0            # 1 while one of its frames is being transmitted
        self.tx_done = 0            # frames of this member completed on the wire
        self.tx_frames = 0
        self.rx_frames = 0
        self.rx_overflow = 0
        self.dropped = 0
        self.frames_sent = 0        # FRAME datagrams sent to it (lockstep wait bookkeeping)
        self.waiting: tuple[int, bool] | None = None  # (deadline_ns, ends on a frame)
        self.last_delivery_ns = 0
        self.state = "active"       # active | passive | bus_off
        self.tec = 0
        self.rec = 0
        self.backlog: deque[bytes] = deque()
        self.backlog_frames = 0
        self.spec: list[int] = []    # timestamps of the speculative frames last sent to it
        self.spec_plan: list = []    # the bus events that lead to them (see _maybe_speculate)
        self.deferred: list[bytes] | None = None  # lockstep: its waking FRAME and what follows
        self.restart_ms = 0.0       # automatic restart this long after bus-off (0: stays off)
        self.recovery: list[int] | None = None  # restarted, recovering: [occurrences, run start ns]
        self.restart_gen = 0        # invalidates scheduled restart/recovery events

    def occupancy(self) -> int:
        return len(self.queue) + self.on_wire

    def info(self) -> dict:
        return {"id": self.id, "name": self.name, "pid": self.pid, "state": self.state,
                "tec": self.tec, "rec": self.rec, "tx_frames": self.tx_frames,
                "tx_done": self.tx_done, "rx_frames": self.rx_frames,
                "rx_overflow": self.rx_overflow, "dropped": self.dropped,
                "queued": self.occupancy(), "tx_queue_len": self.tx_queue_len,
                "receive_own_messages": self.recv_own,
                # lockstep: blocked in recv()/clock.sleep() with every frame sent to it taken
                "waiting": self.waiting is not None}


class Babbler:
    """The babbling-node fault: an always-ready transmitter outside any member."""

    id = -1
    name = "babbler"

    def __init__(self, spec, bitrate: int):
        self.frame = make_frame(spec.id, bytes.fromhex(spec.data), is_extended_id=spec.extended)
        self.info = FrameInfo(self.frame, bitrate)
        self.period_ns = int(round(spec.period * 1e9))
        self.next_ns = int(round(spec.start * 1e9))
        self.seq = 0
        self.tx_done = 0
        self.recv_own = False
        self.state = "active"
        self.tec = 0

    def head(self) -> Pending:
        p = Pending(self.info, self, self.seq, self.next_ns)
        return p


class BusServer:
    """The bus of one channel. ``serve_forever()`` runs it; ``stop()`` ends it from any thread."""

    def __init__(self, config: BusConfig):
        self.config = config
        self.lockstep = config.clock == "lockstep"
        self.bitrate = config.bitrate
        self.path = bp.socket_path(config.channel, config.socket_dir)
        self.stats = BusStats(self.bitrate)
        self.rng = random.Random(config.seed)
        self.faults = Faults.from_dict(config.faults)
        self.babbler = Babbler(self.faults.babble, self.bitrate) if self.faults.babble else None
        self.epoch_ns = time.monotonic_ns()
        self.tx_latency_ns = int(round(config.tx_latency * 1e9))
        # realtime: a frame eligible at T was sent by T - tx_latency, so arbitration at T can be
        # decided that much earlier (minus a margin for the datagram to arrive), which gives the
        # receivers more lead before the end of frame; exact, not an approximation
        self.decide_ahead_ns = 0 if self.lockstep else max(0, self.tx_latency_ns - DECIDE_MARGIN_NS)
        self.vnow = 0                          # lockstep virtual time (ns)
        self.busy_until = 0                    # bus free from this instant (ns)
        self.members: dict[int, Member] = {}   # by fd
        self.by_id: dict[int, Member] = {}
        self.next_member_id = 0
        self.joined_ever = 0
        self.events: list = []                 # heap of (time_ns, seq, kind, data)
        self.event_seq = 0
        self._woken_pass: list[Member] = []   # lockstep: woken by a FRAME held for its lookahead
        self._running = False
        self._wakeup_r, self._wakeup_w = os.pipe()
        self._last_member_wall = time.monotonic()
        self._poll_until = 0   # realtime: busy-poll until then (ns, see BusConfig.busy_poll_us)
        self._frame_cache: dict[bytes, FrameInfo] = {}   # by the 16 wire bytes (see FrameInfo)
        self._rbuf = bytearray(65536)                     # every datagram is read into this
        self._reads_per_round = 256 if self.lockstep else 1
        self._keepers: list = []   # keep_awake processes
        self.listener = self._listen()

    # -- socket set-up ----------------------------------------------------------------------------
    def _listen(self) -> socket.socket:
        path = str(self.path)
        if self.path.exists():
            probe = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
            try:
                probe.connect(path)
            except OSError:
                self.path.unlink()  # stale socket of a server that is gone
            else:
                probe.close()
                raise RuntimeError(f"a bus server already runs on channel {self.config.channel!r} "
                                   f"({path})")
        # Bound and listening under a temporary name first, then published under the real one:
        # a member connecting between bind() and listen() would be refused. link() (not
        # rename) so that a server that raced us to the name is never clobbered.
        tmp = str(self.path.with_name(f".{self.path.name}.{os.getpid()}.tmp"))
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        sock = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
        try:
            old_umask = os.umask(0o177)
            try:
                sock.bind(tmp)
            finally:
                os.umask(old_umask)
            os.chmod(tmp, 0o600)
            sock.listen(64)
            sock.setblocking(False)
            try:
                os.link(tmp, path)
            except FileExistsError:
                raise RuntimeError(f"a bus server already runs on channel "
                                   f"{self.config.channel!r} ({path})") from None
        except BaseException:
            sock.close()
            raise
        finally:
            try:
                os.unlink(tmp)
            except FileNotFoundError:
                pass
        return sock

    # -- time ---------------------------------------------------------------------------------------
    def now(self) -> int:
        return self.vnow if self.lockstep else time.monotonic_ns() - self.epoch_ns

    # -- main loop ----------------------------------------------------------------------------------
    def serve_forever(self) -> None:
        if self.config.keep_awake:
            self._keepers = keep_awake.start(self.config.keep_awake_cpus())
        if self.config.cpu is not None:
            try:
                os.sched_setaffinity(0, {self.config.cpu})
            except (OSError, AttributeError) as exc:
                log.warning("cannot pin bus server to CPU %s: %s", self.config.cpu, exc)
        self._running = True
        if not self.lockstep:
            # what exists now (modules, config) is never garbage: keep it out of the cyclic
            # collector's full passes, which otherwise stall the loop for milliseconds
            gc.freeze()
            bp.reduce_timer_slack()
            problem = bp.set_realtime_priority(self.config.rt_priority)
            if problem:
                log.warning("bus %s: %s", self.config.channel, problem)
        spin_ns = self.config.spin_us * 1000
        try:
            while self._running:
                timeout = self._timeout(spin_ns)
                self._poll_sockets(timeout)
                if timeout == 0.0 and not self.lockstep:
                    os.sched_yield()  # busy-polling: let members of equal SCHED_FIFO priority run
                self._run_due()
                if self._idle_expired():
                    log.info("bus %s: no members for %.1f s, exiting", self.config.channel,
                             self.config.idle_exit)
                    break
        finally:
            self._close()

    def stop(self) -> None:
        self._running = False
        try:
            os.write(self._wakeup_w, b"x")
        except OSError:
            pass

    def _idle_expired(self) -> bool:
        if self.config.idle_exit is None or self.members:
            return False
        return time.monotonic() - self._last_member_wall > self.config.idle_exit

    def _timeout(self, spin_ns: int) -> float | None:
        """Seconds select() may block before the next thing the server must do."""
        if self.lockstep:
            if self._woken_pass or self._due_now() or (self._may_advance()
                                                        and self._next_event() is not None):
                return 0.0
            return self._idle_timeout()
        now = self.now()
        if now < self._poll_until:
            return 0.0  # busy-poll window: a frame sent now is seen without a wake-up delay
        t = self._next_event()
        if t is None:
            return self._idle_timeout()
        left = t - self.decide_ahead_ns - now - spin_ns
        return max(0.0, left * 1e-9)

    def _idle_timeout(self) -> float | None:
        if self.config.idle_exit is None:
            return None
        return max(0.05, min(1.0, self.config.idle_exit / 4))

    def _poll_sockets(self, timeout: float | None) -> None:
        fds = [self.listener.fileno(), self._wakeup_r, *self.members]
        wfds = [fd for fd, m in self.members.items() if m.backlog]
        try:
            readable, writable, _ = select.select(fds, wfds, [], timeout)
        except InterruptedError:
            return
        for fd in writable:
            m = self.members.get(fd)
            if m is not None:
                self._flush_backlog(m)
        for fd in readable:
            if fd == self.listener.fileno():
                self._accept()
            elif fd == self._wakeup_r:
                os.read(self._wakeup_r, 64)
            else:
                m = self.members.get(fd)
                if m is not None:
                    self._read_member(m)
        if readable and self.config.busy_poll_us and not self.lockstep:
            self._poll_until = self.now() + self.config.busy_poll_us * 1000

    def _accept(self) -> None:
        while True:
            try:
                conn, _ = self.listener.accept()
            except (BlockingIOError, InterruptedError):
                return
            conn.setblocking(False)
            for opt in (socket.SO_SNDBUF, socket.SO_RCVBUF):
                try:
                    conn.setsockopt(socket.SOL_SOCKET, opt, 4 << 20)
                except OSError:
                    pass
            m = Member(self.next_member_id, conn)
            self.next_member_id += 1
            self.members[m.fd] = m

    def _read_member(self, m: Member) -> None:
        buf = self._rbuf
        view = memoryview(buf)
        recv_into = m.sock.recv_into
        members = self.members
        send_size = bp.HEADER_SIZE + CAN_MTU
        # bounded, so one flooding member cannot starve the loop; in realtime one datagram per
        # round: a frame sent onto an idle bus is decided before the sender's next frames (which
        # queue behind it and cannot compete) are read, not after them
        for _ in range(self._reads_per_round):
            try:
                n = recv_into(buf)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                n = 0
            if not n:
                self._remove(m, "closed the connection")
                return
            if n == send_size and buf[0] == bp.SEND and m.joined and not m.control_only:
                # the hot path: one frame (same checks as _handle, without its general dispatch)
                if m.spec:
                    m.spec = []
                self._on_send(m, bytes(view[bp.HEADER_SIZE:n]), _TIME_AT(buf, 8)[0])
                if m.fd not in members:  # its rejection could not be delivered: gone
                    return
                continue
            self._handle(m, bytes(view[:n]))
            if m.fd not in members:
                return

    # -- messages from members ----------------------------------------------------------------------
    def _reject(self, m: Member, reason: str, what: str) -> None:
        self.stats.dropped[reason] += 1
        m.dropped += 1
        log.info("bus %s: member %s: %s", self.config.channel, m.name, what)
        self._send_ctrl(m, bp.NOTICE, {"error": what, "reason": reason})

    def _handle(self, m: Member, data: bytes) -> None:
        if len(data) < bp.HEADER_SIZE:
            self._reject(m, "malformed", f"datagram of {len(data)} bytes is shorter than the "
                                         f"{bp.HEADER_SIZE}-byte header")
            return
        kind, flags, _res, aux, t_ns = bp.HEADER.unpack_from(data)
        payload = data[bp.HEADER_SIZE:]
        if not m.joined:
            if kind != bp.HELLO:
                self._reject(m, "malformed", f"message type {kind} before HELLO")
                return
            self._hello(m, payload)
            return
        if kind == bp.COMMIT:
            self._commit(m, aux)
            return
        if m.spec:
            m.spec = []  # it did something else than consume: the speculation is void
        if m.control_only and kind != bp.CTRL:
            self._reject(m, "malformed", f"message type {kind} on a control-only connection")
        elif kind == bp.SEND:
            self._on_send(m, payload, t_ns)
        elif kind == bp.WAIT:
            self._on_wait(m, flags, aux, t_ns)
        elif kind == bp.CTRL:
            self._on_ctrl(m, aux, payload)
        elif kind == bp.BYE:
            m.leaving = True
        else:
            self._reject(m, "malformed", f"unknown message type {kind}")

    def _hello(self, m: Member, payload: bytes) -> None:
        try:
            hello = json.loads(payload)
            if not isinstance(hello, dict):
                raise ValueError("HELLO payload is not a JSON object")
            m.name = str(hello.get("name") or m.name)
            m.pid = int(hello.get("pid") or 0)
            m.recv_own = bool(hello.get("receive_own_messages", False))
            m.acceptance.set([tuple(p) for p in hello.get("filters", [[0, 0]])],
                             int(hello.get("err_mask", 0x1FFFFFFF)))
            qlen = int(hello.get("tx_queue_len") or self.config.tx_queue_len)
            if not 1 <= qlen <= MAX_TX_QUEUE_LEN:
                raise ValueError(f"tx_queue_len {qlen}: 1..{MAX_TX_QUEUE_LEN}")
            m.tx_queue_len = qlen
            restart_ms = float(hello.get("restart_ms") or 0.0)
            if not 0.0 <= restart_ms <= MAX_RESTART_MS:
                raise ValueError(f"restart_ms {restart_ms!r}: 0 (no automatic restart) .. "
                                 f"{MAX_RESTART_MS} ms")
            m.restart_ms = restart_ms
            if hello.get("version") != bp.PROTOCOL_VERSION:
                raise ValueError(f"protocol version {hello.get('version')!r}, server speaks "
                                 f"{bp.PROTOCOL_VERSION}")
        except (ValueError, TypeError) as exc:
            self._reject(m, "malformed", f"bad HELLO: {exc}")
            self._remove(m, "bad HELLO")
            return
        m.joined = True
        if hello.get("control_only"):
            # statistics / faults / shutdown only: not a member of the bus, never waited for
            self._send_ctrl(m, bp.WELCOME, {"member_id": None, "config": self.config.public(),
                                            "epoch_ns": self.epoch_ns, "now_ns": self.now(),
                                            "tx_queue_len": 0, "state": "active"})
            m.control_only = True
            return
        self.by_id[m.id] = m
        self.joined_ever += 1
        forced_off = self._forced_off(m)
        self._send_ctrl(m, bp.WELCOME, {"member_id": m.id, "config": self.config.public(),
                                        "epoch_ns": self.epoch_ns, "now_ns": self.now(),
                                        "tx_queue_len": m.tx_queue_len, "state": m.state})
        if forced_off:
            self._go_bus_off(m)
        log.info("bus %s: %s (pid %s) joined as member %d", self.config.channel, m.name, m.pid, m.id)

    def _on_send(self, m: Member, payload: bytes, t_ns: int) -> None:
        info = self._frame_cache.get(payload)
        if info is None:
            try:
                info = FrameInfo(unpack_frame(payload), self.bitrate)
            except FrameError as exc:
                self._reject(m, "invalid_frame", f"frame rejected: {exc}")
                return
            if len(self._frame_cache) >= FRAME_CACHE_SIZE:
                self._frame_cache.clear()
            self._frame_cache[payload] = info
        if m.state == "bus_off":
            self._reject(m, "bus_off", "frame rejected: controller is bus-off")
            return
        if m.occupancy() >= m.tx_queue_len and not self.lockstep:
            # realtime: a frame sent after the end of one of this member's frames finds that slot
            # free, even when this datagram is read before the loop has run the completion
            self._complete_until(min(max(t_ns, 0), self.now()))
        if m.occupancy() >= m.tx_queue_len:
            self._reject(m, "queue_full", f"frame rejected: transmit queue full "
                                          f"({m.tx_queue_len} frames, ENOBUFS)")
            return
        now = self.now()
        queued = (now if self.lockstep else min(max(t_ns, 0), now)) + self.tx_latency_ns
        m.queue.append(Pending(info, m, m.tx_frames, queued))
        m.tx_frames += 1

    def _complete_until(self, t: int) -> None:
        """Run the frame completions due by ``t`` that head the event queue (realtime)."""
        events = self.events
        while events and events[0][0] <= t and events[0][2] == "complete":
            _t, _seq, _kind, data = heapq.heappop(events)
            self._complete(*data)

    def _on_wait(self, m: Member, flags: int, seen: int, deadline: int) -> None:
        if not self.lockstep:
            self._send(m, bp.pack(bp.WAKE, time_ns=self.now()), control=True)
            return
        on_frame = bool(flags & bp.WAIT_ON_FRAME)
        if on_frame and seen != (m.frames_sent & 0xFFFFFFFF):
            return  # a frame is already on its way to it: it will not block
        m.waiting = (deadline, on_frame)

    def _on_ctrl(self, m: Member, req_id: int, payload: bytes) -> None:
        try:
            req = json.loads(payload)
            op = req["op"]
            result = self._control(m, op, req)
            answer = {"ok": True, "result": result}
        except Exception as exc:  # a bad request must not take the bus down
            answer = {"ok": False, "error": f"{type(exc).__name__}: {exc}"}
        self._send(m, bp.pack_json(bp.REPLY, answer, aux=req_id, time_ns=self.now()), control=True)

    def _control(self, m: Member, op: str, req: dict):
        if op == "stats":
            return self.snapshot()
        if op == "write_stats":
            return self.write_stats(req["path"])
        if op == "tx_status":
            return {"queued": m.occupancy(), "tx_done": m.tx_done, "state": m.state,
                    "tec": m.tec, "rec": m.rec}
        if op == "set_filters":
            m.acceptance.set([tuple(p) for p in req["filters"]], req.get("err_mask"))
            return None
        if op == "set_receive_own":
            m.recv_own = bool(req["value"])
            return None
        if op == "members":
            return [x.info() for x in self.by_id.values()]
        if op == "set_faults":
            return self.set_faults(req.get("faults", {}), req.get("seed"))
        if op == "get_faults":
            return self.faults.to_dict()
        if op == "restart":
            # as `ip link set canX type can restart`: only a bus-off controller can restart
            if m.state != "bus_off":
                return {"restarted": False, "reason": f"controller is {m.state}, not bus-off"}
            if self._forced_off(m):
                return {"restarted": False, "reason": "held bus-off by the fault set (remove it "
                                                      "from faults' bus_off)"}
            if m.recovery is None:
                self._begin_recovery(m)
            return {"restarted": True}
        if op == "flush_tx":
            n = len(m.queue)
            m.queue.clear()
            return n
        if op == "shutdown":
            self.stop()
            return None
        raise ValueError(f"unknown control op {op!r}")

    # -- faults -------------------------------------------------------------------------------------
    def set_faults(self, faults: dict, seed: int | None = None) -> dict:
        """Replace the active faults (validated first); ``seed`` re-seeds the fault RNG."""
        new = Faults.from_dict(faults)
        old_off = set(self.faults.bus_off)
        self.faults = new
        if seed is not None:
            self.rng = random.Random(seed)
        if new.babble is None:
            self.babbler = None
        else:
            self.babbler = Babbler(new.babble, self.bitrate)
            self.babbler.next_ns = max(self.babbler.next_ns, self.now())
        for mem in tuple(self.by_id.values()):   # going bus-off can remove a dead member
            forced = mem.name in new.bus_off or f"#{mem.id}" in new.bus_off
            was = mem.name in old_off or f"#{mem.id}" in old_off
            if forced and mem.state != "bus_off":
                self._go_bus_off(mem)
            elif was and not forced and mem.state == "bus_off":
                self._restart(mem)
        return new.to_dict()

    @property
    def _recovering(self) -> bool:
        """Whether any controller is counting its bus-off recovery sequence."""
        return any(m.recovery is not None for m in self.by_id.values())

    def _forced_off(self, m: Member) -> bool:
        return m.name in self.faults.bus_off or f"#{m.id}" in self.faults.bus_off

    def _go_bus_off(self, m: Member, t: int | None = None) -> None:
        """Bus-off at ``t`` (default now; an error counter crosses 255 when the error is
        signalled). The state notice goes out before the error frame, so a member that read
        the error frame sees the new ``bus.state``."""
        t = self.now() if t is None else t
        m.state = "bus_off"
        m.recovery = None
        m.restart_gen += 1
        if m.restart_ms and not self._forced_off(m):
            # SocketCAN's restart-ms: the driver restarts the controller, which then recovers
            self._push_event(t + int(round(m.restart_ms * 1e6)), "restart", (m, m.restart_gen))
        n = len(m.queue)
        if n:
            self.stats.dropped["bus_off"] += n
            m.dropped += n
            m.queue.clear()
        self._send_ctrl(m, bp.NOTICE, {"state": "bus_off", "tec": m.tec, "rec": m.rec,
                                       "flushed": n})
        self._deliver_error(m, error_frame(CAN_ERR_BUSOFF), t)
        if m.leaving and self.members.get(m.fd) is not m:
            self._remove(m, "bus-off after it left")

    def _begin_recovery(self, m: Member) -> None:
        """The controller restarts: it counts runs of 11 recessive bits from now on (the tail of
        a frame on the wire counts from its ACK delimiter)."""
        eleven = bits_to_ns(RECESSIVE_RUN_BITS, self.bitrate)
        m.recovery = [0, max(self.now(), self.busy_until - eleven)]
        self._schedule_recovered(m)

    def _schedule_recovered(self, m: Member) -> None:
        occurrences, run_start = m.recovery
        m.restart_gen += 1
        t = run_start + (RECOVERY_OCCURRENCES - occurrences) * bits_to_ns(RECESSIVE_RUN_BITS,
                                                                          self.bitrate)
        self._push_event(t, "recovered", (m, m.restart_gen))

    def _bus_activity(self, sof: int, end: int) -> None:
        """A frame or error frame occupies the bus from ``sof`` to ``end`` (bus free): recovering
        controllers count the recessive run it ends and start a new one at its last 11 bits."""
        eleven = bits_to_ns(RECESSIVE_RUN_BITS, self.bitrate)
        for m in self.by_id.values():
            if m.recovery is not None:
                occurrences, run_start = m.recovery
                if sof > run_start:
                    occurrences += (sof - run_start) // eleven
                m.recovery = [occurrences, max(run_start, end - eleven)]
                self._schedule_recovered(m)

    def _on_recovery_event(self, kind: str, m: Member, gen: int) -> None:
        if (gen != m.restart_gen or m.state != "bus_off" or self.by_id.get(m.id) is not m
                or self._forced_off(m)):
            return  # superseded: bus activity moved it, the member left, or a fault holds it
        if kind == "restart":
            self._begin_recovery(m)
        else:
            m.recovery = None
            self._restart(m)

    def _restart(self, m: Member) -> None:
        m.state, m.tec, m.rec = "active", 0, 0
        m.recovery = None
        m.restart_gen += 1
        self._send_ctrl(m, bp.NOTICE, {"state": "active", "tec": 0, "rec": 0})
        self._deliver_error(m, error_frame(CAN_ERR_RESTARTED), self.now())

    def _update_error_state(self, m: Member, t: int | None = None) -> None:
        """Apply fault confinement after the counters changed at ``t`` (default now)."""
        if m.state == "bus_off":
            return
        if m.tec > 255:
            self._go_bus_off(m, t)
            return
        new = "passive" if (m.tec >= 128 or m.rec >= 128) else "active"
        if new != m.state:
            m.state = new
            self._send_ctrl(m, bp.NOTICE, {"state": new, "tec": m.tec, "rec": m.rec})
            if new == "passive":
                detail = bytes([0, (CAN_ERR_CRTL_TX_PASSIVE if m.tec >= 128 else 0) |
                                (CAN_ERR_CRTL_RX_PASSIVE if m.rec >= 128 else 0), 0, 0, 0, 0,
                                m.tec & 0xFF, m.rec & 0xFF])
                self._deliver_error(m, error_frame(CAN_ERR_CRTL, detail),
                                    self.now() if t is None else t)

    # -- the medium ---------------------------------------------------------------------------------
    def _heads(self, upto_ns: int) -> list[Pending]:
        heads = [m.queue[0] for m in self.by_id.values()
                 if m.queue and m.queue[0].queued_ns <= upto_ns and not m.on_wire]
        if self.babbler is not None and self.babbler.next_ns <= upto_ns:
            heads.append(self.babbler.head())
        return heads

    def _earliest_ready(self) -> int | None:
        t = None
        for m in self.by_id.values():
            if m.queue and not m.on_wire:
                q = m.queue[0].queued_ns
                t = q if t is None or q < t else t
        if self.babbler is not None:
            b = self.babbler.next_ns
            t = b if t is None or b < t else t
        return t

    def _arbitrate(self, now: int) -> bool:
        """Start the next frame if the bus is free at ``now`` (realtime: up to
        ``decide_ahead_ns`` later, see __init__); True if one started."""
        horizon = now + self.decide_ahead_ns
        if self.busy_until > horizon:
            return False
        ready = self._earliest_ready()
        if ready is None:
            return False
        sof = max(self.busy_until, ready)
        if sof > horizon:
            return False
        heads = self._heads(sof)
        winner = min(heads, key=lambda p: p.key)
        self._transmit(winner, sof)
        return True

    def _transmit(self, p: Pending, sof: int) -> None:
        frame, owner = p.frame, p.owner
        faults = self.faults
        hit = faults.applies_to(frame.arbitration_id)
        br = self.bitrate
        if hit and faults.corrupt and self.rng.random() < faults.corrupt:
            # A bit error at a random bit of the frame (before the EOF); the error flag follows.
            err_bit = self.rng.randrange(1, p.bits - 10)
            t_err = sof + bits_to_ns(err_bit + 6, br)
            self.busy_until = sof + bits_to_ns(err_bit + ERROR_FRAME_BITS, br)
            if self._recovering:
                self._bus_activity(sof, self.busy_until)
            self.stats.busy_ns += self.busy_until - sof
            self.stats.corrupted += 1
            self.stats.error_frames += 1
            self.stats.retransmissions += 1
            p.attempts += 1
            err = error_frame(CAN_ERR_PROT | CAN_ERR_BUSERROR, bytes([0, 0, CAN_ERR_PROT_BIT, 0, 0, 0,
                                                                       0, 0]))
            for m in list(self.by_id.values()):  # a failed delivery removes a member
                if m.state == "bus_off":
                    continue
                if m is owner:
                    m.tec += 8
                else:
                    m.rec = min(m.rec + 1, 255)
                self._deliver_error(m, err, t_err)
            if isinstance(owner, Member):
                self._update_error_state(owner, t_err)
            for m in list(self.by_id.values()):
                if m is not owner:
                    self._update_error_state(m, t_err)
            if isinstance(owner, Babbler):
                owner.next_ns = self.busy_until  # it retries like any controller
            return
        info = p.info
        eof = sof + info.eof_ns
        self.busy_until = sof + info.dur_ns
        if self._recovering:
            self._bus_activity(sof, self.busy_until)
        lost = hit and faults.loss and self.rng.random() < faults.loss
        extra = int(round(faults.latency * 1e9)) if hit else 0
        jitter_ns = faults.jitter * 1e9 if hit else 0.0
        if isinstance(owner, Babbler):
            owner.seq += 1
            owner.next_ns = (sof + owner.period_ns) if owner.period_ns else self.busy_until
        else:
            owner.queue.popleft()
            owner.on_wire = 1
        packed = info.packed
        can_id = frame.can_id
        if not self.lockstep:
            # how long before its end of frame the server hands a frame out (realtime)
            self.stats.send_lead.add(eof - self.now())
        for m in list(self.by_id.values()):  # a delivery that fails removes its member
            own = m is owner
            if m.state == "bus_off" or (own and not m.recv_own) or (lost and not own):
                continue
            if not m.acceptance.accepts(can_id):
                continue
            t = eof + extra + (int(self.rng.random() * jitter_ns) if jitter_ns else 0)
            if t < m.last_delivery_ns:
                t = m.last_delivery_ns
            m.last_delivery_ns = t
            self._schedule_delivery(m, packed, t, bp.FRAME_OWN if own else 0)
        if lost:
            self.stats.lost += 1
        self._push_event(eof, "complete", (p, sof, eof))

    def _complete(self, p: Pending, sof: int, eof: int) -> None:
        owner = p.owner
        owner.tx_done += 1
        if isinstance(owner, Member):
            owner.on_wire = 0
            if owner.leaving and not owner.queue and self.members.get(owner.fd) is not owner:
                self._remove(owner, "left after its queue drained")
            if owner.tec > 0:
                owner.tec -= 1
                self._update_error_state(owner)
        for m in self.by_id.values():
            if m is not owner and m.rec > 0:
                m.rec -= 1
        info = p.info
        self.stats.frame_done(info.extended, info.ident, info.bits, info.dur_ns, eof - p.queued_ns)

    def _deliver_error(self, m: Member, frame: Frame, t: int) -> None:
        if not m.acceptance.accepts(frame.can_id):
            return
        t = max(t, m.last_delivery_ns)
        m.last_delivery_ns = t
        self._schedule_delivery(m, frame.pack(), t, 0)

    def _schedule_delivery(self, m: Member, packed: bytes, t: int, flags: int) -> None:
        if self.lockstep and t > self.vnow:
            self._push_event(t, "deliver", (m, packed, flags))
        else:
            self._deliver(m, packed, t, flags)

    def _deliver(self, m: Member, packed: bytes, t: int, flags: int) -> None:
        if self.members.get(m.fd) is not m:
            return  # it left (its fd may already belong to a newer member)
        if m.backlog_frames >= RX_BACKLOG_LIMIT:
            m.rx_overflow += 1
            self.stats.dropped["rx_overflow"] += 1
            return
        m.frames_sent += 1
        m.rx_frames += 1
        self.stats.deliveries += 1
        wakes = m.waiting is not None and m.waiting[1]
        if wakes:
            m.waiting = None
            if self.lockstep and m.deferred is None:
                # held until the end of this pass, when its lookahead is known (_maybe_speculate)
                m.deferred = [bp.HEADER.pack(bp.FRAME, flags | bp.FRAME_WOKE, 0,
                                             m.tx_done & 0xFFFFFFFF, t) + packed]
                self._woken_pass.append(m)
                return
        self._send(m, bp.HEADER.pack(bp.FRAME, flags, 0, m.tx_done & 0xFFFFFFFF, t) + packed)

    def _push_event(self, t: int, kind: str, data) -> None:
        self.event_seq += 1
        heapq.heappush(self.events, (t, self.event_seq, kind, data))

    # -- sending to members -------------------------------------------------------------------------
    def _send_ctrl(self, m: Member, kind: int, obj: dict) -> None:
        self._send(m, bp.pack_json(kind, obj, time_ns=self.now()), control=True)

    def _send(self, m: Member, data: bytes, control: bool = False) -> None:
        if self.members.get(m.fd) is not m:
            return
        if m.deferred is not None:
            m.deferred.append(data)  # keeps the order behind its held waking FRAME
            return
        if m.backlog:
            m.backlog.append(data)
            if not control:
                m.backlog_frames += 1
            return
        try:
            m.sock.send(data)
        except (BlockingIOError, InterruptedError):
            m.backlog.append(data)
            if not control:
                m.backlog_frames += 1
        except OSError:
            self._remove(m, "connection lost")

    def _flush_backlog(self, m: Member) -> None:
        while m.backlog:
            data = m.backlog[0]
            try:
                m.sock.send(data)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                self._remove(m, "connection lost")
                return
            m.backlog.popleft()
            if data[0] == bp.FRAME:
                m.backlog_frames -= 1

    def _remove(self, m: Member, why: str) -> None:
        """The connection is gone. A member that said BYE keeps its queued frames on the bus
        until they are sent; one that just vanished (crashed, killed) loses them, counted."""
        if self.members.get(m.fd) is m:
            del self.members[m.fd]
            try:
                m.sock.close()
            except OSError:
                pass
            if not self.members:
                self._last_member_wall = time.monotonic()
        if m.leaving and (m.queue or m.on_wire) and m.state != "bus_off":
            m.waiting = (bp.NO_DEADLINE, False)  # can add nothing more: never waited for
            return
        if self.by_id.pop(m.id, None) is None:
            return
        n = len(m.queue)
        if n:
            self.stats.dropped["member_gone"] += n
            m.dropped += n
            m.queue.clear()
        if m.joined:
            log.info("bus %s: member %s left (%s), %d queued frames dropped",
                     self.config.channel, m.name, why, n)

    # -- scheduling ---------------------------------------------------------------------------------
    def _may_advance(self) -> bool:
        """Lockstep: may virtual time move? Only when every member waits."""
        if len(self.by_id) == 0 or self.joined_ever < self.config.start_members:
            return False
        connected = False
        for m in self.by_id.values():
            if m.waiting is None:
                return False
            connected = connected or not m.leaving
        return connected  # members that left cannot make time move on their own

    def _due_now(self) -> bool:
        now = self.now()
        if self.events and self.events[0][0] <= now:
            return True
        if self.lockstep:
            if any(m.waiting is not None and m.waiting[0] <= now for m in self.by_id.values()):
                return True
            if self._may_advance() and self.busy_until <= now:
                ready = self._earliest_ready()
                return ready is not None and ready <= now
            return False
        ready = self._earliest_ready()
        return ready is not None and max(ready, self.busy_until) <= now + self.decide_ahead_ns

    def _next_event(self) -> int | None:
        """The next instant something happens by itself (ns), or None."""
        t = self.events[0][0] if self.events else None
        ready = self._earliest_ready()
        if ready is not None:
            a = max(ready, self.busy_until)
            t = a if t is None or a < t else t
        if self.lockstep:
            for m in self.by_id.values():
                if m.waiting is not None and m.waiting[0] != bp.NO_DEADLINE:
                    d = m.waiting[0]
                    t = d if t is None or d < t else t
        return t

    def _run_due(self, max_steps: int = 2000) -> None:
        # bounded, so that the server keeps reading its sockets (and can be stopped) however
        # busy the bus is
        for _ in range(max_steps):
            now = self.now()
            progressed = False
            while self.events and self.events[0][0] <= now:
                _t, _seq, kind, data = heapq.heappop(self.events)
                if kind == "deliver":
                    m, packed, flags = data
                    self._deliver(m, packed, _t, flags)
                elif kind in ("restart", "recovered"):
                    self._on_recovery_event(kind, *data)
                else:
                    self._complete(*data)
                progressed = True
            if self.lockstep:
                for m in list(self.by_id.values()):
                    if m.waiting is not None and m.waiting[0] <= now:
                        m.waiting = None
                        self._send(m, bp.pack(bp.WAKE, time_ns=now), control=True)
                        progressed = True
                if self._may_advance() and self._arbitrate(now):
                    continue
                if progressed:
                    continue
                if self._may_advance():
                    t = self._next_event()
                    if t is not None and t > now:
                        self.vnow = t
                        continue
                self._maybe_speculate()
                return
            if self._arbitrate(now):
                continue
            if not progressed:
                return

    # -- lockstep lookahead --------------------------------------------------------------------------
    def _maybe_speculate(self) -> None:
        """Release the FRAMEs that woke members in this pass. The woken member gets appended to
        it the frames it will receive next provided it only calls recv() (computed without
        changing state), when it is the only one running and no fault draws random numbers."""
        woken, self._woken_pass = self._woken_pass, []
        if not woken:
            return
        runner = woken[0] if len(woken) == 1 else None
        f = self.faults
        if (not self.config.lookahead or self.babbler is not None or f.loss or f.corrupt
                or f.latency or f.jitter or self._recovering
                or any(kind != "complete" for _t, _s, kind, _d in self.events)):
            runner = None
        other_deadline = bp.NO_DEADLINE
        if runner is not None:
            for m in self.by_id.values():
                if m is runner:
                    continue
                if m.waiting is None or self.members.get(runner.fd) is not runner:
                    runner = None
                    break
                if m.waiting[0] < other_deadline:
                    other_deadline = m.waiting[0]
        for m in woken:
            if m is not runner:
                self._release(m, b"")
        if runner is None:
            return
        members = list(self.by_id.values())
        # members with frames still to plan, each with the index of its next one; nothing
        # changes queues or member states while planning, so per (sender, ID) where a frame
        # goes is the same every time: worked out once (routes)
        active = [[m, 0] for m in members if m.queue]
        routes = {}
        bus_free = max(self.busy_until, self.vnow)
        entries, times, plan = [], [], []
        spec_pack = bp.SPEC_ENTRY.pack
        limit = min(self.config.lookahead, bp.MAX_LOOKAHEAD)  # one datagram must carry them
        while active and len(entries) < limit:
            if len(active) == 1:
                head = active[0]
                best = head[0].queue[head[1]]
                sof = bus_free if bus_free > best.queued_ns else best.queued_ns
            else:
                heads = [(h[0].queue[h[1]], h) for h in active]
                ready = min(p.queued_ns for p, _h in heads)
                sof = bus_free if bus_free > ready else ready
                best, head = min(((p, h) for p, h in heads if p.queued_ns <= sof),
                                 key=lambda ph: ph[0].key)
            if sof >= other_deadline:
                break
            info = best.info
            eof = sof + info.eof_ns
            if eof >= other_deadline:
                break
            owner, can_id = best.owner, best.frame.can_id
            route = routes.get((owner.id, can_id))
            if route is None:
                route = routes[(owner.id, can_id)] = self._spec_route(owner, can_id, runner)
            to_runner, wakes_other, others = route
            if wakes_other:
                break
            if to_runner:
                entries.append(spec_pack(eof, bp.FRAME_OWN if owner is runner else 0, info.packed))
                times.append(eof)
            plan.append((best, sof, eof, to_runner, others))
            head[1] += 1
            if head[1] == len(owner.queue):
                active.remove(head)
            bus_free = sof + info.dur_ns
        runner.spec = times
        runner.spec_plan = plan
        self._release(runner, b"".join(entries))

    def _spec_route(self, owner, can_id: int, runner: Member) -> tuple[bool, bool, list]:
        """Where a frame of ``owner`` with ``can_id`` goes while planning a lookahead:
        (to the runner, wakes another member, the members that get it without waking)."""
        to_runner, wakes_other, others = False, False, []
        for m in self.by_id.values():
            if m.state == "bus_off" or (m is owner and not m.recv_own):
                continue
            if not m.acceptance.accepts(can_id):
                continue
            if m is runner:
                to_runner = True
            elif m.waiting is not None and m.waiting[1] and not m.leaving:
                wakes_other = True
            else:
                others.append(m)  # sleeping or gone: gets it without waking
        return to_runner, wakes_other, others

    def _release(self, m: Member, lookahead: bytes) -> None:
        """Send a member its held waking FRAME, with ``lookahead`` entries appended, and what
        was queued behind it."""
        held, m.deferred = m.deferred or [], None
        if not held:
            return
        self._send(m, held[0] + lookahead, control=True)
        for data in held[1:]:
            self._send(m, data, control=data[0] != bp.FRAME)

    def _commit(self, m: Member, used: int) -> None:
        """The member consumed ``used`` speculative frames: apply the planned bus events up to
        the last of them, exactly as the event loop would have (nobody else could act meanwhile)."""
        plan, m.spec_plan = m.spec_plan, []
        offered, m.spec = len(m.spec), []
        if used == 0:
            return
        if used > offered or m.waiting is not None:
            self._reject(m, "malformed", f"COMMIT of {used} frames, {offered} offered")
            return
        br = self.bitrate
        for p, sof, eof, to_runner, others in plan:
            owner = p.owner
            if not owner.queue or owner.queue[0] is not p:
                log.error("bus %s: lookahead plan of %s no longer matches the queues",
                          self.config.channel, m.name)
                return
            owner.queue.popleft()
            owner.on_wire = 1
            self.busy_until = sof + p.info.dur_ns
            self.vnow = eof
            if others:
                packed = p.info.packed
                for o in others:
                    self._deliver(o, packed, eof, bp.FRAME_OWN if o is owner else 0)
            self._complete(p, sof, eof)
            if to_runner:
                m.rx_frames += 1
                self.stats.deliveries += 1
                used -= 1
                if not used:
                    return

    # -- statistics ---------------------------------------------------------------------------------
    def snapshot(self) -> dict:
        snap = self.stats.snapshot(self.now(), [m.info() for m in self.by_id.values()])
        snap["channel"] = self.config.channel
        snap["clock"] = self.config.clock
        snap["faults"] = self.faults.to_dict()
        return snap

    def write_stats(self, path) -> str:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(path.suffix + ".tmp")
        tmp.write_text(json.dumps(self.snapshot(), indent=2, allow_nan=True))
        tmp.replace(path)
        return str(path)

    def _close(self) -> None:
        keep_awake.stop(self._keepers)
        self._keepers = []
        if self.config.stats_json:
            try:
                self.write_stats(self.config.stats_json)
            except OSError as exc:
                log.error("cannot write bus statistics to %s: %s", self.config.stats_json, exc)
        for m in list(self.members.values()):
            self._remove(m, "server stopped")
        try:
            self.listener.close()
        finally:
            try:
                self.path.unlink()
            except FileNotFoundError:
                pass
        for fd in (self._wakeup_r, self._wakeup_w):
            try:
                os.close(fd)
            except OSError:
                pass


# -- command line -----------------------------------------------------------------------------------
def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="m03 can-bus", description="Run the virtual CAN bus server of "
                                "one channel (members join with can.Bus(interface='can_emulator', "
                                "channel=NAME)).")
    p.add_argument("--channel", required=True, help="channel name (socket <dir>/<channel>.sock)")
    p.add_argument("--bitrate", type=int, default=DEFAULT_BITRATE, help="bit/s (default 1000000)")
    p.add_argument("--clock", choices=bp.CLOCKS, default="realtime")
    p.add_argument("--tx-queue-len", type=int, default=DEFAULT_TX_QUEUE_LEN,
                   help="default transmit queue length per member (frames)")
    p.add_argument("--start-members", type=int, default=0,
                   help="lockstep: hold virtual time at 0 until this many members have joined")
    p.add_argument("--seed", type=int, default=0, help="seed of the fault random generator")
    p.add_argument("--faults", default=None,
                   help="faults as JSON text or @file.json, e.g. '{\"loss\": 0.01}'")
    p.add_argument("--stats-json", default=None, help="write statistics here on exit")
    p.add_argument("--idle-exit", type=float, default=None,
                   help="exit after this many seconds without members (default: run until killed)")
    p.add_argument("--cpu", type=int, default=None, help="pin the server to this CPU")
    p.add_argument("--tx-latency", type=float, default=0.0,
                   help="seconds from send() until a frame competes for the bus (adapter path)")
    p.add_argument("--rt-priority", type=int, default=None,
                   help="realtime: SCHED_FIFO priority of the server (needs root/CAP_SYS_NICE)")
    p.add_argument("--spin-us", type=int, default=200,
                   help="realtime: busy-poll this long before each bus event (µs)")
    p.add_argument("--busy-poll-us", type=int, default=0,
                   help="realtime: after each datagram keep polling this long without sleeping "
                        "(µs; no wake-up delay for frames sent meanwhile; burns a CPU)")
    p.add_argument("--keep-awake", nargs="?", const="server", default=None, metavar="CPUS",
                   help="keep CPUs from halting while the server runs (a SCHED_IDLE spinner "
                        "per CPU: faster wake-ups on a VM; burns idle CPU time): without a "
                        "value the server's --cpu (every CPU if unpinned), 'all', or e.g. 0,1")
    p.add_argument("--socket-dir", default=None, help="directory of the sockets (default: see docs)")
    p.add_argument("--lookahead", type=int, default=2048,
                   help="lockstep: max speculative frames per round trip (0 = off; same results)")
    p.add_argument("-v", "--verbose", action="store_true")
    return p


def _keep_awake_arg(text: str | None):
    if text is None:
        return False
    if text == "server":
        return True
    if text == "all":
        return tuple(sorted(os.sched_getaffinity(0)))
    try:
        return tuple(int(c) for c in text.split(","))
    except ValueError:
        raise ValueError(f"--keep-awake {text!r}: no value, 'all' or CPU numbers like 0,1") from None


def _load_faults(text: str | None) -> dict:
    if not text:
        return {}
    if text.startswith("@"):
        text = Path(text[1:]).read_text()
    obj = json.loads(text)
    if not isinstance(obj, dict):
        raise ValueError("--faults must be a JSON object")
    return obj


def main(argv: list[str] | None = None) -> int:
    """``m03 can-bus``: run one channel's bus server until SIGINT/SIGTERM (or --idle-exit)."""
    args = _parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING,
                        format="%(asctime)s %(name)s %(message)s")
    try:
        config = BusConfig(channel=args.channel, bitrate=args.bitrate, clock=args.clock,
                           tx_queue_len=args.tx_queue_len, start_members=args.start_members,
                           seed=args.seed, faults=_load_faults(args.faults),
                           idle_exit=args.idle_exit, stats_json=args.stats_json,
                           spin_us=args.spin_us, cpu=args.cpu, socket_dir=args.socket_dir,
                           lookahead=args.lookahead, rt_priority=args.rt_priority,
                           tx_latency=args.tx_latency, busy_poll_us=args.busy_poll_us,
                           keep_awake=_keep_awake_arg(args.keep_awake))
        server = BusServer(config)
    except (ValueError, RuntimeError, OSError) as exc:
        print(f"m03 can-bus: {exc}", file=sys.stderr)
        return 2
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: server.stop())
    print(f"m03 can-bus: channel {config.channel} on {server.path} ({config.clock}, "
          f"{config.bitrate} bit/s)", file=sys.stderr, flush=True)
    server.serve_forever()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
