"""The bus model: one CAN medium in virtual or wall time, without any transport.

It is the shared medium. Each member has a bounded FIFO transmit queue; whenever the bus is free,
the heads of all queues arbitrate and the lowest arbitration field wins (standard vs extended
compared bit by bit as on the wire; equal IDs by member name, then join order). The winner occupies the bus
for its exact bit length (:mod:`can_emulator.frame_timing`); receivers get it stamped with its
end-of-frame time (end of the 7-bit EOF field; the 3-bit intermission follows before the next
SOF). Every frame goes to every other member whose acceptance filters pass it, to the sender only
if it asked (``receive_own_messages``), as SocketCAN's raw sockets do.

Clocks:

- ``lockstep``: virtual time. Members tell the bus when they wait (``recv`` with a timeout,
  ``clock.sleep``); time stands still while any member runs, and when all wait the bus jumps
  to the next event (a delivery, an end of frame, the earliest wait deadline, a scheduled call).
  Arbitration at an instant happens only once every member waits, so what they queued at that
  instant competes. Nothing depends on OS scheduling: same traffic, same log.
- ``realtime``: wall time (``time.monotonic_ns() - epoch``). Arbitration runs when the wall clock
  reaches the bus-free instant; the winner is handed to receivers at once with its end-of-frame
  timestamp and each member releases it at that time, so wake-up latency does not add to delivery.

Members come in two kinds, both :class:`Member`: a socket member of the server
(:mod:`can_emulator.bus_server`, a python-can bus object in another process) and an in-process
:class:`LocalMember` (emulated nodes hosted by the co-simulation master): the model calls its
``on_frame`` for every frame it receives (a :class:`FrameReceiver`'s ``receive``, compiled a C
call) and takes its frames through :meth:`BusModel.local_send`
(16 wire bytes) or :meth:`BusModel.local_send_frame` (ID and data, the nodes' path),
so a frame between two in-process members never crosses a process boundary. In-process
participants that are not CAN members (the FMU stepper) schedule themselves with
:meth:`BusModel.call_at`. Transport hooks the server overrides: ``_hand_frame`` (deliver a
frame to a socket member), ``_notify`` (asynchronous news), ``_wake`` (a lockstep wait ended),
``_release`` (end of a lockstep pass), ``_disconnect`` (a member is removed).

This module is plain Python that Cython compiles (pure Python mode, :mod:`can_emulator.compiled`):
``bus_model.pxd`` makes the classes on the per-frame path extension types with typed attributes,
the hot methods declare their locals' types (``cython.locals``), so that compiled their
attribute reads and integer arithmetic are C. Interpreted (no compiled build, or
``M03_INTERPRETED=1``) it runs the same code and gives the same results (tested), only slower.
Typed integers are 64-bit: bus times are ns below ``bus_protocol.NO_DEADLINE`` (2^63 - 1).
"""

from __future__ import annotations

from heapq import heappop, heappush
import logging
import os
import random
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path

import cython

from . import bus_protocol as bp
from .bus_faults import Faults
from .bus_stats import BusStats, FrameRecord, write_json
from .can_frame import (
    CAN_ERR_BUSERROR, CAN_ERR_BUSOFF, CAN_ERR_CRTL, CAN_ERR_CRTL_RX_PASSIVE, CAN_ERR_CRTL_TX_PASSIVE,
    CAN_EFF_FLAG, CAN_EFF_MASK, CAN_ERR_PROT, CAN_ERR_PROT_BIT, CAN_ERR_RESTARTED,
    CAN_FRAME, CAN_MTU, CAN_RTR_FLAG, CAN_SFF_MASK, Acceptance, Frame, FrameError,
    error_frame, make_frame, unpack_frame,
)
from .frame_timing import (
    ERROR_FRAME_BITS, arbitration_key, bits_to_ns, can_frame_bits,
)

log = logging.getLogger("can_emulator.bus")
_CAN_FRAME_UNPACK = CAN_FRAME.unpack
_CAN_FRAME_PACK = CAN_FRAME.pack
# a transmit queue's two per-frame operations as the type's own methods (compiled, a call of
# the method descriptor skips the method lookup that q.popleft() makes on the deque each time)
_QUEUE_APPEND, _QUEUE_POPLEFT = deque.append, deque.popleft

DEFAULT_BITRATE = 1_000_000
DEFAULT_TX_QUEUE_LEN = 10     # like a Linux CAN netdev's txqueuelen
MAX_TX_QUEUE_LEN = bp.MAX_TX_QUEUE_LEN
RX_BACKLOG_LIMIT = bp.RX_BACKLOG_LIMIT   # frames waiting for a member that does not read, before drops
EOF_TO_BUS_FREE_BITS = 3      # intermission after the end-of-frame field
DECIDE_MARGIN_NS = 100_000    # realtime: time allowed for a sent frame to reach the server
FRAME_CACHE_SIZE = 65536      # distinct frames whose FrameInfo is kept
_TIME_MIN, _TIME_END = -bp.NO_DEADLINE, bp.NO_DEADLINE   # the times call_at takes: [min, end)
# Bus-off recovery (ISO 11898-1): a restarted controller is error-active again once it has seen
# 128 occurrences of 11 consecutive recessive bits; every frame ends with 11 of them (ACK
# delimiter, EOF, intermission), an idle bus gives one per 11 bit times.
RECOVERY_OCCURRENCES = 128
RECESSIVE_RUN_BITS = 11
MAX_RESTART_MS = 60_000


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


# (compiled, each of the per-frame classes -- FrameInfo, Event, Pending -- keeps up to 64 freed
# instances for reuse: a frame makes and drops one of each without a call to the allocator)
@cython.freelist(64)
@cython.cclass
class FrameInfo:
    """What the bus needs of a valid frame, computed once (frames repeat: the server caches these
    by their 16 wire bytes): its bit length, durations at the bus's bitrate, arbitration field.
    Made from the frame's struct can_frame ID (with its flags), its ``length`` data bytes
    (b"" for a remote frame), its exact length in ``bits`` and its canonical 16 bytes
    ``packed`` (:meth:`of_frame` from a :class:`Frame`). ``frame`` is made when asked for."""


    def __init__(self, can_id: int, length: int, data: bytes, bits: int, bitrate: int,
                 packed: bytes):
        self._init(can_id, length, data, bits, bitrate, packed)

    @cython.locals(id_fields=dict,    # (the cache: a C lookup)
                   b=cython.longlong, rate=cython.longlong, tail=cython.longlong,
                   half=cython.longlong)
    def _init(self, can_id: int, length: int, data: bytes, bits: int, bitrate: int,
              packed: bytes) -> None:
        """__init__'s body (:func:`_local_frame_info` makes a FrameInfo without a Python call)."""
        self._frame = None
        self.can_id = can_id
        self.dlc = length
        self.data = data
        self.packed = packed
        self.bits = bits
        id_fields = _ID_FIELDS
        f = id_fields.get(can_id)
        self.extended, self.ident, self.arb = f if f is not None else _id_fields(can_id)
        # SOF to end of EOF and SOF to bus free (EOF_TO_BUS_FREE_BITS later), in ns, rounded
        # (64-bit compiled: a frame's bits times 10^9 stays far below 2^63)
        b, rate, tail = bits, bitrate, EOF_TO_BUS_FREE_BITS
        half = rate // 2
        self.eof_ns = ((b - tail) * 1_000_000_000 + half) // rate
        self.dur_ns = (b * 1_000_000_000 + half) // rate

    @classmethod
    def of_frame(cls, frame: Frame, bitrate: int) -> FrameInfo:
        packed = frame.pack()
        info = cls(frame.can_id, frame.dlc, frame.data, _can_frame_bits(packed), bitrate, packed)
        info._frame = frame
        return info

    @property
    def frame(self) -> Frame:
        if self._frame is None:
            self._frame = Frame(self.can_id, self.dlc, self.data)
        return self._frame


_ID_FIELDS: dict[int, tuple[bool, int, int]] = {}   # can_id -> (extended, ident, arbitration key)


def _id_fields(can_id: int) -> tuple[bool, int, int]:
    """(extended, identifier, arbitration key) of a CAN ID with its flags; cached (bounded)."""
    extended = bool(can_id & CAN_EFF_FLAG)
    ident = can_id & (CAN_EFF_MASK if extended else CAN_SFF_MASK)
    if len(_ID_FIELDS) >= FRAME_CACHE_SIZE:
        _ID_FIELDS.clear()
    f = _ID_FIELDS[can_id] = (extended, ident,
                              arbitration_key(ident, extended, bool(can_id & CAN_RTR_FLAG)))
    return f


@cython.cfunc
@cython.inline
@cython.returns(cython.int)
@cython.locals(packed=bytes)
def _can_frame_bits(packed: bytes) -> int:
    """frame_timing.can_frame_bits; compiled, the same C function called directly (a ctypes call
    costs more than the function)."""
    if cython.compiled:
        return m03_can_frame_bits(packed)  # noqa: F821 (declared in bus_model.pxd)
    return can_frame_bits(packed)


@cython.cfunc
@cython.locals(can_id=cython.longlong, n=cython.int, data=bytes, packed=bytes, bits=cython.int,
               bitrate=cython.longlong, info=FrameInfo)
def _local_frame_info(can_id: int, n: int, data: bytes, bitrate: int) -> FrameInfo:
    """The FrameInfo of a data frame of ``n`` <= 8 bytes ``data`` with struct can_frame ID
    ``can_id`` (valid: :meth:`BusModel.local_send_frame` checked it); compiled, its 16 bytes and
    length by one C call and the object made without a Python call (a node's every frame is new:
    its counters, CRCs and readings change)."""
    if cython.compiled:
        packed = PyBytes_FromStringAndSize(cython.NULL, 16)  # noqa: F821 (bus_model.pxd)
        bits = m03_pack_can_frame(PyBytes_AS_STRING(packed), can_id, data, n)  # noqa: F821
    else:
        packed = _CAN_FRAME_PACK(can_id, n, 0, 0, 0, data)
        bits = _can_frame_bits(packed)
    info = FrameInfo.__new__(FrameInfo)
    info._init(can_id, n, data, bits, bitrate, packed)
    return info


@cython.ccall
@cython.locals(packed=bytes, bits=cython.int, can_id=cython.uint, n=cython.int, info=FrameInfo)
def _frame_info(payload: bytes, bitrate: int) -> FrameInfo:
    """The FrameInfo of a member's 16-byte ``struct can_frame``; FrameError naming what is wrong
    with a frame the bus cannot carry. Compiled, a valid frame's validation, canonical bytes and
    length are one C call (this runs for every frame whose bytes the cache has not seen: a
    controller's commands, whose setpoints change)."""
    if cython.compiled and type(payload) is bytes and len(payload) == CAN_MTU:
        packed = PyBytes_FromStringAndSize(cython.NULL, 16)  # noqa: F821 (bus_model.pxd)
        bits = m03_canonical_frame(payload, PyBytes_AS_STRING(packed),  # noqa: F821
                                   cython.address(can_id), cython.address(n))
        if bits >= 0:
            info = FrameInfo.__new__(FrameInfo)
            info._init(can_id, n, b"" if can_id & CAN_RTR_FLAG else packed[8:8 + n], bits,
                       bitrate, packed)
            return info
    bits = _can_frame_bits(payload) if len(payload) == CAN_MTU else -1
    if bits < 0:
        unpack_frame(payload)   # raises the precise FrameError
        raise FrameError(f"invalid struct can_frame {payload.hex()}")
    can_id, length, _pad, _res0, _len8, data = _CAN_FRAME_UNPACK(payload)
    data = b"" if can_id & CAN_RTR_FLAG else data[:length]
    # the canonical 16 bytes (pad bytes and data past the length zeroed), as Frame.pack gives
    return FrameInfo(can_id, length, data, bits, bitrate,
                     _CAN_FRAME_PACK(can_id, length, 0, 0, 0, data))


def _frame_faults(faults: Faults) -> bool:
    """Whether a fault acts on the frames themselves (a random draw per frame it applies to)."""
    return bool(faults.corrupt or faults.loss or faults.latency or faults.jitter)


@cython.freelist(64)
@cython.cclass
class Event:
    """An entry of the bus's event queue (a heap): at ``t`` (ns) ``kind`` — "call"
    (``data(t)``), "deliver" (``data`` = (member, packed, flags)), "restart" or "recovered" —
    ordered by time, then by ``seq``, the order they were pushed in (a frame's end of frame is
    not an Event but its Pending in :attr:`BusModel.ending`, in the same order by its own
    ``eof`` and ``seq``). Compiled, the heap's comparisons are C (no tuple compared field by
    field as Python objects)."""

    def __init__(self, t: int, seq: int, kind: str, data):
        self._init(t, seq, kind, data)

    def _init(self, t: int, seq: int, kind: str, data) -> None:
        """__init__'s body (:func:`_new_event` makes an Event without a Python call)."""
        self.t = t
        self.seq = seq
        self.kind = kind
        self.data = data

    def __lt__(self, other: "Event") -> bool:
        return _earlier(self, other)

    def __repr__(self) -> str:
        return f"Event(t={self.t}, seq={self.seq}, kind={self.kind!r})"


# The event queue is a binary heap of Events in a list, heapq's algorithm and layout. Compiled,
# the push and pop below are that algorithm in C with the Events' (t, seq) compared as C integers
# (heapq compares through Event.__lt__, a Python call per comparison, and is itself a Python
# call); interpreted, they are heapq's own. Either keeps a valid heap, so the two can be mixed.
@cython.cfunc
@cython.inline
@cython.returns(cython.bint)
@cython.locals(a=Event, b=Event)
def _earlier(a: Event, b: Event) -> bool:
    """Whether ``a`` comes out of the queue before ``b``: by time, then by push order."""
    return a.t < b.t or (a.t == b.t and a.seq < b.seq)


@cython.cfunc
@cython.boundscheck(False)   # (the sifts' indices are within the list by construction)
@cython.wraparound(False)
@cython.locals(events=list, e=Event, parent=Event, pos=cython.Py_ssize_t, up=cython.Py_ssize_t)
def _place(events: list, pos: int, e: Event) -> None:
    """heapq's _siftdown: ``e`` into the heap from ``pos`` towards the root, past every parent
    that comes after it."""
    while pos > 0:
        up = (pos - 1) >> 1
        parent = events[up]
        if not _earlier(e, parent):
            break
        events[pos] = parent
        pos = up
    events[pos] = e


@cython.cfunc
@cython.locals(events=list, e=Event)
def _heap_push(events: list, e: Event) -> None:
    if not cython.compiled:
        heappush(events, e)
        return
    events.append(e)
    _place(events, len(events) - 1, e)


@cython.cfunc
@cython.boundscheck(False)
@cython.wraparound(False)
@cython.locals(events=list, last=Event, top=Event, pos=cython.Py_ssize_t,
               end=cython.Py_ssize_t, c=cython.Py_ssize_t)
def _heap_pop(events: list) -> Event:
    if not cython.compiled:
        return heappop(events)
    last = events.pop()                 # (IndexError on an empty queue, as heappop)
    if not events:
        return last
    top = events[0]
    # heapq's _siftup: the earlier child moves up until a leaf, then last goes in from there
    end = len(events)
    pos = 0
    c = 1
    while c < end:
        if c + 1 < end and not _earlier(events[c], events[c + 1]):
            c += 1
        events[pos] = events[c]
        pos = c
        c = 2 * pos + 1
    _place(events, pos, last)
    return top


@cython.cfunc
@cython.inline
@cython.returns(cython.bint)
@cython.locals(p="Pending", e=Event)
def _ends_first(p: "Pending", e: Event) -> bool:
    """Whether the end of frame of ``p`` (on the wire) comes before the event ``e``: by time,
    then by the order they were scheduled in, as two events are ordered."""
    return p.eof < e.t or (p.eof == e.t and p.seq < e.seq)


@cython.cfunc
@cython.locals(e=Event, t=cython.longlong, seq=cython.longlong)
def _new_event(t: int, seq: int, kind: str, data) -> Event:
    e = Event.__new__(Event)
    e._init(t, seq, kind, data)
    return e


@cython.cfunc
@cython.locals(p="Pending", queued_ns=cython.longlong)
def _new_pending(info: FrameInfo, owner, queued_ns: int) -> "Pending":
    p = Pending.__new__(Pending)
    p._init(info, owner, queued_ns)
    return p


@cython.freelist(64)
@cython.cclass
class Pending:
    """A frame in a transmit queue: from ``queued_ns`` on it may compete for the bus. On the
    wire (:meth:`BusModel._transmit`) it also carries its ``sof``, ``eof``, the ``receivers``
    its end of frame serves and ``seq``, its place among the events scheduled for one
    instant (the end of frame is one of them, see :attr:`BusModel.ending`)."""


    def __init__(self, info: FrameInfo, owner, queued_ns: int):
        self._init(info, owner, queued_ns)

    def _init(self, info: FrameInfo, owner, queued_ns: int) -> None:
        """__init__'s body (:func:`_new_pending` makes a Pending without a Python call)."""
        self.info = info
        self.owner = owner
        self.queued_ns = queued_ns

    @property
    def key(self) -> tuple:
        """Its arbitration order, smaller wins: the arbitration field, then (equal fields: two
        nodes, same ID) member name, then join order, so that the outcome never depends on
        which process the OS ran first. (Made when asked for: only a tie needs more than
        the field, see :func:`_wins`.)"""
        return (self.info.arb, self.owner.name, self.owner.id)

    @property
    def frame(self) -> Frame:
        return self.info.frame


@cython.cfunc
@cython.inline
@cython.returns(cython.bint)
@cython.locals(p=Pending, q=Pending, a=cython.longlong, b=cython.longlong)
def _wins(p: Pending, q: Pending) -> bool:
    """Whether ``p`` wins arbitration against ``q``: ``p.key < q.key``, its first field (the
    arbitration field) compared alone unless it ties (compiled, in C: ties are rare)."""
    a = p.info.arb
    b = q.info.arb
    if a != b:
        return a < b
    return p.key < q.key


class Member:
    """One participant of the bus: a transmit queue, acceptance filters, error state, counters.

    What carries its frames (a socket, a Python callback) is the transport's business; the model
    only asks ``connected`` (False once the transport is gone, while a leaving member's queue
    still drains)."""


    def __init__(self, mid: int):
        self.local = False
        self.in_queued = False       # (listed in its model's _queued, see BusModel)
        self.id = mid
        self.name = f"#{mid}"
        self.pid = 0
        self.joined = False
        self.connected = True
        self.control_only = False
        self.leaving = False        # said BYE: its queue drains, then it is gone
        self.recv_own = False
        self.acceptance = Acceptance()
        self.routes: dict[int, list] = {}   # its frames' receivers by can_id (BusModel._route)
        self.queue: deque[Pending] = deque()
        self.tx_queue_len = DEFAULT_TX_QUEUE_LEN
        self.on_wire = 0            # 1 while one of its frames is being transmitted
        self.tx_done = 0            # frames of this member completed on the wire
        self.tx_frames = 0
        self.rx_frames = 0
        self.rx_overflow = 0
        self.rx_bus_off = 0         # frames it did not receive because it was bus-off
        self.dropped = 0
        self.frames_sent = 0        # frames handed to its transport (lockstep wait bookkeeping)
        self.waiting: tuple[int, bool] | None = None  # (deadline_ns, ends on a frame)
        self.last_delivery_ns = 0
        self.state = "active"       # active | passive | bus_off
        self.tec = 0
        self.rec = 0
        self.spec: list[int] = []    # timestamps of the speculative frames last sent to it
        self.spec_plan: list = []    # the bus events that lead to them (see _maybe_speculate)
        self.restart_ms = 0.0       # automatic restart this long after bus-off (0: stays off)
        self.recovery: list[int] | None = None  # restarted, recovering: [occurrences, run start ns]
        self.restart_gen = 0        # invalidates scheduled restart/recovery events
        self.never_waited_warned = False

    def occupancy(self) -> int:
        return len(self.queue) + self.on_wire

    def info(self) -> dict:
        return {"id": self.id, "name": self.name, "pid": self.pid, "state": self.state,
                "tec": self.tec, "rec": self.rec, "tx_frames": self.tx_frames,
                "tx_done": self.tx_done, "rx_frames": self.rx_frames,
                "rx_overflow": self.rx_overflow, "rx_bus_off": self.rx_bus_off,
                "dropped": self.dropped,
                "queued": self.occupancy(), "tx_queue_len": self.tx_queue_len,
                "receive_own_messages": self.recv_own, "local": self.local,
                # lockstep: blocked in recv()/clock.sleep() with every frame sent to it taken
                "waiting": self.waiting is not None}


class FrameReceiver:
    """What an in-process member may give instead of an ``on_frame`` callable: an object whose
    ``receive(t_ns, packed, flags)`` takes each frame the member receives. A compiled subclass
    (one whose module cimports this class from bus_model.pxd) is called by the compiled model
    with a C call, without the boxing of a Python call per frame (the master's motor nodes,
    :class:`~can_emulator.ak_node.AkNodeHost`)."""

    def receive(self, t_ns: int, packed: bytes, flags: int) -> None:
        raise NotImplementedError(f"{type(self).__name__}.receive")


class LocalMember(Member):
    """An in-process member (an emulated node hosted by the co-simulation master).

    ``on_frame(t_ns, packed, flags)`` is called for every frame it receives (``packed`` = the
    16-byte Linux ``struct can_frame``), ``on_notice(obj)`` for news about its controller (state
    changes, a rejected frame); ``on_frame`` may be a :class:`FrameReceiver` (``receiver``;
    ``on_frame`` is then its ``receive``). It sends with :meth:`BusModel.local_send`. It never
    blocks the bus: in lockstep it counts as waiting on frames at every instant (its reactions
    happen inside ``on_frame`` or inside a :meth:`BusModel.call_at` callback)."""


    def __init__(self, mid: int, name: str, on_frame, on_notice=None, filters=None,
                 err_mask: int = 0, tx_queue_len: int = DEFAULT_TX_QUEUE_LEN,
                 recv_own: bool = False):
        super().__init__(mid)
        self.local = True
        self.name = name
        self.pid = os.getpid()
        self.joined = True
        self.receiver = on_frame if isinstance(on_frame, FrameReceiver) else None
        self.on_frame = on_frame.receive if self.receiver is not None else on_frame
        self.on_notice = on_notice
        self.recv_own = bool(recv_own)   # (compiled, a C truth value: the same either way)
        self.acceptance = Acceptance(filters if filters is not None else [(0, 0)], err_mask)
        if not 1 <= int(tx_queue_len) <= MAX_TX_QUEUE_LEN:
            raise ValueError(f"tx_queue_len {tx_queue_len!r}: 1..{MAX_TX_QUEUE_LEN}")
        self.tx_queue_len = int(tx_queue_len)
        self.waiting = (bp.NO_DEADLINE, True)
        self.rejected: str | None = None   # why the last local_send was refused


class Babbler:
    """The babbling-node fault: an always-ready transmitter outside any member."""

    id = -1
    name = "babbler"

    def __init__(self, spec, bitrate: int):
        self.frame = make_frame(spec.id, bytes.fromhex(spec.data), is_extended_id=spec.extended)
        self.info = FrameInfo.of_frame(self.frame, bitrate)
        self.period_ns = int(round(spec.period * 1e9))
        self.next_ns = int(round(spec.start * 1e9))
        self.seq = 0
        self.tx_done = 0
        self.recv_own = False
        self.routes: dict[int, list] = {}
        self.state = "active"
        self.tec = 0

    def head(self) -> Pending:
        return Pending(self.info, self, self.next_ns)



@cython.cfunc
@cython.locals(queued=list, m=Member, out=list)
def _prune_queued(queued: list) -> list:
    """The model's list of members that may have frames queued without those that have none."""
    out = []
    for m in queued:
        if m.queue:
            out.append(m)
        else:
            m.in_queued = False
    return out


@cython.cfunc
@cython.locals(queued=list, m=Member, i=cython.Py_ssize_t)
def _unlist(queued: list, m: Member) -> None:
    """Take ``m`` (listed) off the model's list of members that may have frames queued."""
    m.in_queued = False
    for i in range(len(queued)):
        if queued[i] is m:
            del queued[i]
            return


class BusModel:
    """The medium of one channel, without transport: members, queues, arbitration, timing,
    faults, error states, the lockstep event queue, statistics. :class:`BusServer
    <can_emulator.bus_server.BusServer>` puts a socket transport around it; the co-simulation
    master runs it with in-process members and no other process but the controller."""


    def __init__(self, config: BusConfig):
        self.config = config
        self.lockstep = config.clock == "lockstep"
        self.bitrate = config.bitrate
        self.stats = BusStats(self.bitrate)
        self.rng = random.Random(config.seed)
        self.faults = Faults.from_dict(config.faults)
        self._frame_faults = _frame_faults(self.faults)   # (checked per frame)
        self._corrupt = bool(self.faults.corrupt)          # (checked per lockstep pass)
        self.babbler = Babbler(self.faults.babble, self.bitrate) if self.faults.babble else None
        self.epoch_ns = time.monotonic_ns()
        self.tx_latency_ns = int(round(config.tx_latency * 1e9))
        # realtime: a frame eligible at T was sent by T - tx_latency, so arbitration at T can be
        # decided that much earlier (minus a margin for the datagram to arrive), which gives the
        # receivers more lead before the end of frame; exact, not an approximation
        self.decide_ahead_ns = 0 if self.lockstep else max(0, self.tx_latency_ns - DECIDE_MARGIN_NS)
        self.vnow = 0                          # lockstep virtual time (ns)
        self.busy_until = 0                    # bus free from this instant (ns)
        self.by_id: dict[int, Member] = {}
        self.remote: dict[int, Member] = {}    # the members joined over a transport, by id
        self._n_local = 0
        # the members that may have frames queued, in the order they queued their first: kept
        # lazily (a member whose queue was emptied otherwise -- bus-off, flush, removal -- is
        # pruned by the next arbitration); a member's ``in_queued`` says whether it is listed
        self._queued: list[Member] = []
        self._rec_nonzero = False              # some member's receive error counter is > 0
        self._maybe_recovering = False         # some member may be counting bus-off recovery
        self.next_member_id = 0
        self.joined_ever = 0                   # members that joined over a transport
        self.events: list = []                 # heap of Event (time_ns, seq, kind, data); kinds:
        #   "deliver", "call", "restart"/"recovered" (bus-off recovery)
        # the frames whose end of frame is still to come: ``ending`` (a Pending, or None) the
        # next, ``ending_after`` those after it, in that order (frames end in the order they
        # started, one at a time on the bus; lockstep has one at most, realtime can have
        # decided the next before the last one ended). Their ends are scheduled with the
        # events (seq from the same count) but kept apart from the heap: one per frame, and a
        # slot costs a fraction of a heap's push and pop
        self.ending = None
        self.ending_after: list = []
        self.event_seq = 0
        self._woken_pass: list[Member] = []   # lockstep: woken by a FRAME held for its lookahead
        self._frame_cache: dict[bytes, FrameInfo] = {}   # by the 16 wire bytes (see FrameInfo)
        self.frame_hooks: list = []            # called (info, sof_ns, eof_ns, owner) per frame done
        self.leave_hooks: list = []            # called (member, why, now_ns) when a member is gone
        self.join_hooks: list = []             # called (member) when a transport member joins

    def now(self) -> int:
        return self.vnow if self.lockstep else time.monotonic_ns() - self.epoch_ns

    # -- in-process participants ----------------------------------------------------------------------
    def add_local_member(self, name: str, on_frame, **kwargs) -> LocalMember:
        """Join an in-process member (see :class:`LocalMember`); returns it."""
        m = LocalMember(self.next_member_id, name, on_frame, **kwargs)
        self.next_member_id += 1
        self._join(m)
        if self._forced_off(m):
            self._go_bus_off(m)
        return m

    def local_send(self, m: LocalMember, packed: bytes) -> bool:
        """Queue a frame (16-byte ``struct can_frame``) of an in-process member now. False if it
        was refused (full queue, bus-off, invalid frame): the reason is in ``m.rejected``."""
        m.rejected = None
        # (realtime: sent now; lockstep ignores the send time)
        self._on_send(m, packed, 0 if self.lockstep else self.now())
        return m.rejected is None

    def _join(self, m: Member) -> None:
        self.by_id[m.id] = m
        if m.local:
            self._n_local += 1
        else:
            self.remote[m.id] = m
        self._routes_changed()
        if not m.local:
            for hook in self.join_hooks:
                hook(m)

    def _routes_changed(self) -> None:
        """Membership, filters or receive-own changed: every sender's routes are worked out
        again (on their next frames)."""
        for m in self.by_id.values():
            m.routes.clear()
        if self.babbler is not None:
            self.babbler.routes.clear()

    def call_at(self, t_ns: int, fn) -> None:
        """Call ``fn(t_ns)`` when the bus reaches ``t_ns`` (lockstep: virtual time waits for it;
        realtime: when the wall clock gets there). For in-process participants such as the
        FMU stepper; calls at one instant run in the order they were scheduled. ``t_ns`` past
        the bus's time range (int64 ns) is a ValueError."""
        t = int(t_ns)
        if not _TIME_MIN <= t < _TIME_END:
            raise ValueError(f"call_at({t_ns!r}): bus times are integer ns of magnitude below "
                             f"2^63 - 1")
        self._push_event(t, "call", fn)

    @cython.locals(n=cython.Py_ssize_t, info=FrameInfo)
    def local_send_frame(self, m: LocalMember, ident: int, data: bytes,
                         extended: bool = False) -> bool:
        """:meth:`local_send` of a data frame given as its identifier and data bytes, for an
        in-process producer (the nodes: their frames change every time, sensor counters and
        CRCs, replies, so the wire-bytes cache of :meth:`_on_send` would miss): its FrameInfo is
        made from them directly, the exact length by the same compiled code. A frame the bus
        cannot carry (ID not an int or out of range, more than 8 bytes) is refused as
        :meth:`local_send` refuses it; ``data`` may be any bytes-like object (as for
        :func:`~can_emulator.can_frame.make_frame`)."""
        if m is None:   # (compiled, ``m`` is typed: an attribute of None would be read as C)
            raise TypeError("local_send_frame: the member is None, not a LocalMember")
        m.rejected = None
        n = len(data)
        can_id = ident | CAN_EFF_FLAG if extended else ident
        if (n <= 8 and type(data) is bytes and type(ident) is int
                and 0 <= ident <= (CAN_EFF_MASK if extended else CAN_SFF_MASK)):
            self._enqueue(m, _local_frame_info(can_id, n, data, self.bitrate),
                          0 if self.lockstep else self.now())
        else:
            try:   # (the precise reason, as make_frame gives it)
                packed = make_frame(ident, data, is_extended_id=extended).pack()
            except (FrameError, TypeError) as exc:
                self._reject(m, "invalid_frame", f"frame rejected: {exc}")
            else:
                self._on_send(m, packed, 0 if self.lockstep else self.now())
        return m.rejected is None

    def _on_send(self, m: Member, payload: bytes, t_ns: int) -> None:
        info = self._frame_cache.get(payload)
        if info is None:
            try:
                info = _frame_info(payload, self.bitrate)
            except FrameError as exc:
                self._reject(m, "invalid_frame", f"frame rejected: {exc}")
                return
            if len(self._frame_cache) >= FRAME_CACHE_SIZE:
                self._frame_cache.clear()
            self._frame_cache[payload] = info
        self._enqueue(m, info, t_ns)

    @cython.locals(m=Member, info=FrameInfo, t_ns=cython.longlong, queued=cython.longlong)
    def _enqueue(self, m: Member, info: FrameInfo, t_ns: int) -> None:
        """Queue a valid frame of ``m`` sent at ``t_ns`` (realtime), or refuse it (bus-off, full
        queue)."""
        if m.state == "bus_off":
            self._reject(m, "bus_off", "frame rejected: controller is bus-off")
            return
        queue = m.queue
        if len(queue) + m.on_wire >= m.tx_queue_len:   # (= m.occupancy(), inlined)
            if not self.lockstep:
                # realtime: a frame sent after the end of one of this member's frames finds that
                # slot free, even when this datagram is read before the loop has run the completion
                self._complete_until(min(max(t_ns, 0), self.now()))
            if len(queue) + m.on_wire >= m.tx_queue_len:
                hint = ""
                if self.lockstep and m.waiting is None and not m.local:
                    # time cannot move while it runs, so its queue cannot drain: a program that
                    # never waits (it sleeps on the wall clock, e.g. python -m can.player)
                    hint = (" — lockstep: virtual time stands still while this member runs; it must "
                            "wait (recv with a timeout, bus.clock.sleep) for its frames to go out; a "
                            "program that sleeps on the wall clock needs the realtime clock")
                    if not m.never_waited_warned:
                        m.never_waited_warned = True
                        log.warning("bus %s: member %s (pid %s) fills its transmit queue without "
                                    "ever waiting: lockstep time cannot move (use --clock realtime "
                                    "for programs that sleep on the wall clock)",
                                    self.config.channel, m.name, m.pid)
                self._reject(m, "queue_full", f"frame rejected: transmit queue full "
                                              f"({m.tx_queue_len} frames, ENOBUFS){hint}")
                return
        if self.lockstep:
            queued = self.vnow + self.tx_latency_ns
        else:
            queued = min(max(t_ns, 0), self.now()) + self.tx_latency_ns
        _QUEUE_APPEND(queue, _new_pending(info, m, queued))
        m.tx_frames += 1
        if not m.in_queued:
            m.in_queued = True
            self._queued.append(m)

    def _complete_until(self, t: int) -> None:
        """Run the ends of frame due by ``t`` that come before every other event (realtime)."""
        events: list = self.events
        while (self.ending is not None and self.ending.eof <= t
               and (not events or _ends_first(self.ending, events[0]))):
            self._end_of_frame(self._pop_ending())

    @cython.locals(m=Member)
    def _on_wait(self, m: Member, flags: int, seen: int, deadline: int) -> None:
        if not self.lockstep:
            self._wake(m, self.now())
            return
        on_frame = bool(flags & bp.WAIT_ON_FRAME)
        if on_frame and seen != (m.frames_sent & 0xFFFFFFFF):
            return  # a frame is already on its way to it: it will not block
        m.waiting = (deadline, on_frame)

    def _control(self, m: Member, op: str, req: dict):
        if op == "stats":
            return self.snapshot()
        if op == "write_stats":
            return self.write_stats(self._stats_path(req["path"]))
        if op == "tx_status":
            return {"queued": m.occupancy(), "tx_done": m.tx_done, "state": m.state,
                    "tec": m.tec, "rec": m.rec}
        if op == "set_filters":
            m.acceptance.set([tuple(p) for p in req["filters"]], req.get("err_mask"))
            self._routes_changed()
            return None
        if op == "set_receive_own":
            m.recv_own = bool(req["value"])
            self._routes_changed()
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
        self._frame_faults = _frame_faults(new)
        self._corrupt = bool(new.corrupt)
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
        if not self._maybe_recovering:   # (checked per frame: no member scan on the usual path)
            return False
        self._maybe_recovering = any(m.recovery is not None for m in self.by_id.values())
        return self._maybe_recovering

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
        self._notify(m, {"state": "bus_off", "tec": m.tec, "rec": m.rec, "flushed": n})
        self._deliver_error(m, error_frame(CAN_ERR_BUSOFF), t)
        if m.leaving and not m.connected:
            self._remove(m, "bus-off after it left")

    def _begin_recovery(self, m: Member) -> None:
        """The controller restarts: it counts runs of 11 recessive bits from now on (the tail of
        a frame on the wire counts from its ACK delimiter)."""
        eleven = bits_to_ns(RECESSIVE_RUN_BITS, self.bitrate)
        m.recovery = [0, max(self.now(), self.busy_until - eleven)]
        self._maybe_recovering = True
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
        self._notify(m, {"state": "active", "tec": 0, "rec": 0})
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
            self._notify(m, {"state": new, "tec": m.tec, "rec": m.rec})
            if new == "passive":
                detail = bytes([0, (CAN_ERR_CRTL_TX_PASSIVE if m.tec >= 128 else 0) |
                                (CAN_ERR_CRTL_RX_PASSIVE if m.rec >= 128 else 0), 0, 0, 0, 0,
                                m.tec & 0xFF, m.rec & 0xFF])
                self._deliver_error(m, error_frame(CAN_ERR_CRTL, detail),
                                    self.now() if t is None else t)

    # -- the medium ---------------------------------------------------------------------------------
    @cython.locals(m=Member)
    def _earliest_ready(self) -> int | None:
        t = None
        for m in self._queued:    # (no pruning here: _arbitrate does it)
            if m.queue and not m.on_wire:
                q = m.queue[0].queued_ns
                t = q if t is None or q < t else t
        if self.babbler is not None:
            b = self.babbler.next_ns
            t = b if t is None or b < t else t
        return t

    @cython.locals(now=cython.longlong, horizon=cython.longlong, busy_until=cython.longlong,
                   first_t=cython.longlong, t=cython.longlong, sof=cython.longlong,
                   b=cython.longlong, m=Member, p=Pending, winner=Pending, first=Pending,
                   stale=cython.bint, queued=list)
    def _arbitrate(self, now: int) -> bool:
        """Start the next frame if the bus is free at ``now`` (realtime: up to
        ``decide_ahead_ns`` later, see __init__); True if one started."""
        horizon = now + self.decide_ahead_ns
        busy_until = self.busy_until
        if busy_until > horizon:
            return False
        # one pass over the senders. Usually some head was ready by the instant the bus is free
        # (queued while the last frame was on the wire): those compete there. Otherwise the
        # earliest ready heads compete at their instant. Members whose queue emptied otherwise
        # are pruned from _queued (kept lazily)
        queued = self._queued
        winner = None        # the best head ready by busy_until
        first = None         # (none is) the best of the earliest ready heads, ready at first_t
        first_t = 0
        stale = False
        for m in queued:
            q = m.queue
            if not q:
                stale = True
            elif not m.on_wire:
                p = q[0]
                t = p.queued_ns
                if t <= busy_until:
                    if winner is None or _wins(p, winner):
                        winner = p
                elif winner is None and (first is None or t < first_t
                                         or (t == first_t and _wins(p, first))):
                    first, first_t = p, t
        if stale:
            self._queued = _prune_queued(queued)
        if winner is None:
            winner, sof = first, first_t
        else:
            sof = busy_until
        babbler = self.babbler
        if babbler is not None:     # ready at next_ns, it starts once the bus is free
            b = babbler.next_ns if babbler.next_ns > busy_until else busy_until
            if winner is None or b < sof:
                winner, sof = babbler.head(), b
            elif b == sof:
                p = babbler.head()
                if _wins(p, winner):
                    winner = p
        if winner is None or sof > horizon:
            return False
        self._transmit(winner, sof)
        return True

    @cython.locals(p=Pending, sof=cython.longlong, info=FrameInfo, eof=cython.longlong,
                   t=cython.longlong, m=Member, sender=Member, routes=dict,
                   lockstep=cython.bint, hit=cython.bint, lost=cython.bint, br=cython.longlong)
    def _transmit(self, p: Pending, sof: int) -> None:
        info, owner = p.info, p.owner
        faults = self.faults
        # (no frame fault active, the usual case: nothing below draws a random number then)
        hit = self._frame_faults and faults.applies_to(info.ident)
        br = self.bitrate
        if hit and faults.corrupt and self.rng.random() < faults.corrupt:
            # A bit error at a random bit of the frame (before the EOF); the error flag follows.
            err_bit = self.rng.randrange(1, info.bits - 10)
            t_err = sof + bits_to_ns(err_bit + 6, br)
            self.busy_until = sof + bits_to_ns(err_bit + ERROR_FRAME_BITS, br)
            if self._recovering:
                self._bus_activity(sof, self.busy_until)
            self.stats.busy_ns += self.busy_until - sof
            self.stats.corrupted += 1
            self.stats.error_frames += 1
            self.stats.retransmissions += 1
            err = error_frame(CAN_ERR_PROT | CAN_ERR_BUSERROR, bytes([0, 0, CAN_ERR_PROT_BIT, 0, 0, 0,
                                                                       0, 0]))
            for m in list(self.by_id.values()):  # a failed delivery removes a member
                if m.state == "bus_off":
                    continue
                if m is owner:
                    m.tec += 8
                else:
                    m.rec = min(m.rec + 1, 255)
                    self._rec_nonzero = True
                self._deliver_error(m, err, t_err)
            if isinstance(owner, Member):
                self._update_error_state(owner, t_err)
            for m in list(self.by_id.values()):
                if m is not owner:
                    self._update_error_state(m, t_err)
            if isinstance(owner, Babbler):
                owner.next_ns = self.busy_until  # it retries like any controller
            return
        eof = sof + info.eof_ns
        self.busy_until = sof + info.dur_ns
        if self._maybe_recovering and self._recovering:
            self._bus_activity(sof, self.busy_until)
        if hit:
            lost = faults.loss and self.rng.random() < faults.loss
            extra = int(round(faults.latency * 1e9))
            jitter_ns = faults.jitter * 1e9
        else:
            lost = False
        if not isinstance(owner, Member):     # the babbler (compiled: a C type test)
            owner.seq += 1
            owner.next_ns = (sof + owner.period_ns) if owner.period_ns else self.busy_until
            routes = owner.routes
        else:
            sender = owner                      # (a Member: compiled, its C attributes)
            q = sender.queue
            _QUEUE_POPLEFT(q)
            sender.on_wire = 1
            if not q:
                _unlist(self._queued, sender)   # (listed again by its next send)
            routes = sender.routes
        packed = info.packed
        can_id = info.can_id
        if not self.lockstep:
            # how long before its end of frame the server hands a frame out (realtime)
            self.stats.send_lead.add(eof - self.now())
        route = routes.get(can_id)
        if route is None:
            route = self._route(owner, can_id)
        at_eof = []      # receivers served by the frame's own end of frame (BusModel.ending)
        lockstep = self.lockstep
        for entry in route:   # (a delivery that fails removes its member: route is a copy)
            m = entry[0]
            if m.state == "bus_off":
                m.rx_bus_off += 1            # a bus-off controller receives nothing: counted
                self.stats.dropped["rx_bus_off"] += 1
                continue
            t = eof
            if hit:
                if lost and m is not owner:
                    continue
                t += extra + (int(self.rng.random() * jitter_ns) if jitter_ns else 0)
            if t < m.last_delivery_ns:
                t = m.last_delivery_ns       # (after a delivery of its own still to come)
            m.last_delivery_ns = t
            if t == eof and (lockstep or m.local):
                at_eof.append(entry)
            else:
                self._schedule_delivery(m, packed, t, entry[1])
        if lost:
            self.stats.frame_lost(info.extended, info.ident)
        # its end of frame delivers to them, then completes the frame (deliveries first, as
        # separate events pushed before the completion would)
        p.sof, p.eof, p.receivers = sof, eof, at_eof
        self.event_seq += 1
        p.seq = self.event_seq
        if self.ending is None:
            self.ending = p
        else:
            self.ending_after.append(p)

    def _route(self, owner, can_id: int) -> list:
        """Who receives a frame of ``owner`` with ``can_id``: [(member, FRAME flags)], by
        acceptance filters and ``receive_own_messages`` (cached until membership or filters
        change; bus-off and loss are checked per frame)."""
        route = []
        for m in self.by_id.values():
            own = m is owner
            if own and not m.recv_own:
                continue
            if not m.acceptance.accepts(can_id):
                continue
            route.append((m, bp.FRAME_OWN if own else 0))
        owner.routes[can_id] = route
        return route

    @cython.locals(p=Pending, m=Member, eof=cython.longlong, receiver=FrameReceiver)
    def _end_of_frame(self, p: Pending) -> None:
        """A frame's end of frame (see :attr:`ending`): its receivers served by it get it, then
        it completes."""
        packed = p.info.packed
        eof = p.eof
        for m, flags in p.receivers:
            if not m.connected:             # (_deliver, inlined)
                continue                    # it left
            if m.local:
                m.rx_frames += 1
                self.stats.deliveries += 1
                receiver = cython.cast(LocalMember, m).receiver
                if receiver is not None:
                    receiver.receive(eof, packed, flags)
                else:
                    m.on_frame(eof, packed, flags)
            else:
                self._hand_frame(m, packed, eof, flags)
        self._complete(p, p.sof, eof)

    @cython.locals(p=Pending, sof=cython.longlong, eof=cython.longlong, m=Member, sender=Member)
    def _complete(self, p: Pending, sof: int, eof: int) -> None:
        owner = p.owner
        if isinstance(owner, Member):
            sender = owner                      # (compiled, its C attributes)
            sender.tx_done += 1
            sender.on_wire = 0
            if sender.leaving and not sender.queue and not sender.connected:
                self._remove(sender, "left after its queue drained")
            if sender.tec > 0:
                sender.tec -= 1
                self._update_error_state(sender)
        else:
            owner.tx_done += 1
        if self._rec_nonzero:      # only after receive errors (corruption) is any REC above 0
            self._rec_nonzero = False
            for m in self.by_id.values():
                if m is not owner and m.rec > 0:
                    m.rec -= 1
                if m.rec > 0:
                    self._rec_nonzero = True
        info = p.info
        self.stats.frame_done(info.can_id, info.extended, info.ident, info.bits, info.dur_ns,
                              eof - p.queued_ns)
        for hook in self.frame_hooks:
            if type(hook) is FrameRecord:    # (the same as its call; compiled, a C call)
                cython.cast(FrameRecord, hook).frame_done(info.can_id, info.data, info.packed, eof)
            else:
                hook(info, sof, eof, owner)

    def _deliver_error(self, m: Member, frame: Frame, t: int) -> None:
        if not m.acceptance.accepts(frame.can_id):
            return
        t = max(t, m.last_delivery_ns)
        m.last_delivery_ns = t
        self._schedule_delivery(m, frame.pack(), t, 0)

    @cython.locals(m=Member)
    def _schedule_delivery(self, m: Member, packed: bytes, t: int, flags: int) -> None:
        if (self.lockstep or m.local) and t > (self.vnow if self.lockstep else self.now()):
            # (realtime socket members get a frame at once and release it at its timestamp;
            # an in-process member acts on it, so it must not have it before its end of frame)
            self._push_event(t, "deliver", (m, packed, flags))
        else:
            self._deliver(m, packed, t, flags)

    @cython.locals(m=Member, receiver=FrameReceiver)
    def _deliver(self, m: Member, packed: bytes, t: int, flags: int) -> None:
        if not m.connected:
            return  # it left
        if m.local:
            m.rx_frames += 1
            self.stats.deliveries += 1
            receiver = cython.cast(LocalMember, m).receiver
            if receiver is not None:
                receiver.receive(t, packed, flags)
            else:
                m.on_frame(t, packed, flags)
            return
        self._hand_frame(m, packed, t, flags)

    def _push_event(self, t: int, kind: str, data) -> None:
        self.event_seq += 1
        _heap_push(self.events, _new_event(t, self.event_seq, kind, data))

    @cython.locals(p=Pending)
    def _pop_ending(self) -> Pending:
        """Take the next end of frame off its queue (:attr:`ending`)."""
        p = self.ending
        self.ending = self.ending_after.pop(0) if self.ending_after else None
        return p

    @cython.locals(now=cython.longlong, p=Pending, e=Event)
    def _due(self, now: int) -> bool:
        """Whether an event or an end of frame is due by ``now``."""
        p = self.ending
        if p is not None and p.eof <= now:
            return True
        if self.events:
            e = self.events[0]
            return e.t <= now
        return False

    @cython.locals(now=cython.longlong, p=Pending, e=Event)
    def _take_due(self, now: int):
        """The next event or end of frame due by ``now`` (an Event, or the Pending whose frame
        ends), taken off its queue; None when nothing is due."""
        events: list = self.events
        p = self.ending
        if p is not None and p.eof <= now and (not events or _ends_first(p, events[0])):
            return self._pop_ending()
        if events:
            e = events[0]
            if e.t <= now:
                return _heap_pop(events)
        return None

    @cython.locals(e=Event)
    def _run_item(self, item) -> None:
        """Run what :meth:`_take_due` took: an end of frame (its Pending) or an event."""
        if type(item) is Pending:
            self._end_of_frame(item)
            return
        e = item
        if e.kind == "call":
            e.data(e.t)
        elif e.kind == "deliver":
            m, packed, flags = e.data
            self._deliver(m, packed, e.t, flags)
        else:                       # "restart", "recovered"
            self._on_recovery_event(e.kind, *e.data)

    def next_scheduled_ns(self):
        """The instant (ns) of the next event or end of frame scheduled, None if there is none
        (what runs at that instant: :meth:`_run_due`)."""
        return self._next_scheduled()

    @cython.locals(p=Pending)
    def _next_scheduled(self):
        """:meth:`next_scheduled_ns` (compiled, a C method for the model's own loops)."""
        t = self.events[0].t if self.events else None
        p = self.ending
        if p is not None and (t is None or p.eof < t):
            t = p.eof
        return t

    # -- transport hooks (the socket server overrides them) ------------------------------------------
    def _hand_frame(self, m: Member, packed: bytes, t: int, flags: int) -> None:
        """Give a frame to a member of a transport (the model delivers local members itself)."""
        raise NotImplementedError(f"member {m.name} has no transport")

    def _notify(self, m: Member, obj: dict) -> None:
        """Asynchronous news for a member (a state change, a rejected frame)."""
        if m.local and m.on_notice is not None:
            m.on_notice(obj)

    def _wake(self, m: Member, now: int) -> None:
        """A lockstep wait of a transport member ended at ``now`` (realtime: a WAIT answered)."""

    def _release(self, m: Member, lookahead: bytes) -> None:
        """End of a lockstep pass: a transport member woken by a frame gets it (with lookahead)."""

    def _disconnect(self, m: Member) -> None:
        """Close the member's transport (it is being removed)."""
        m.connected = False

    def _reject(self, m: Member, reason: str, what: str) -> None:
        self.stats.dropped[reason] += 1
        m.dropped += 1
        log.info("bus %s: member %s: %s", self.config.channel, m.name, what)
        if m.local:
            m.rejected = what
        self._notify(m, {"error": what, "reason": reason})

    def _remove(self, m: Member, why: str) -> None:
        """The member is gone. One that said BYE keeps its queued frames on the bus until they
        are sent; one that just vanished (crashed, killed) loses them, counted."""
        if m.connected:
            self._disconnect(m)
        if m.leaving and (m.queue or m.on_wire) and m.state != "bus_off":
            m.waiting = (bp.NO_DEADLINE, False)  # can add nothing more: never waited for
            return
        if self.by_id.pop(m.id, None) is None:
            return
        if m.local:
            self._n_local -= 1
        self.remote.pop(m.id, None)
        self._routes_changed()
        n = len(m.queue)
        if n:
            self.stats.dropped["member_gone"] += n
            m.dropped += n
            m.queue.clear()
        if m.joined:
            log.info("bus %s: member %s left (%s), %d queued frames dropped",
                     self.config.channel, m.name, why, n)
        for hook in self.leave_hooks:
            hook(m, why, self.now())

    # -- scheduling ---------------------------------------------------------------------------------
    def _may_advance(self) -> bool:
        """Lockstep: may virtual time move? Only when every member waits."""
        if len(self.by_id) == 0 or self.joined_ever < self.config.start_members:
            return False
        connected = self._n_local > 0     # in-process members always wait
        for m in self.remote.values():
            if m.waiting is None:
                return False
            connected = connected or not m.leaving
        return connected  # members that left cannot make time move on their own

    def _due_now(self) -> bool:
        now = self.now()
        if self._due(now):
            return True
        if self.lockstep:
            if any(m.waiting is not None and m.waiting[0] <= now for m in self.remote.values()):
                return True
            if self._may_advance() and self.busy_until <= now:
                ready = self._earliest_ready()
                return ready is not None and ready <= now
            return False
        ready = self._earliest_ready()
        return ready is not None and max(ready, self.busy_until) <= now + self.decide_ahead_ns

    def _next_event(self) -> int | None:
        """The next instant something happens by itself (ns), or None."""
        t = self._next_scheduled()
        ready = self._earliest_ready() if (self._queued or self.babbler is not None) else None
        if ready is not None:
            a = max(ready, self.busy_until)
            t = a if t is None or a < t else t
        if self.lockstep:
            for m in self.remote.values():
                if m.waiting is not None and m.waiting[0] != bp.NO_DEADLINE:
                    d = m.waiting[0]
                    t = d if t is None or d < t else t
        return t

    def _run_due(self, max_steps: int = 2000) -> None:
        # bounded, so that the server keeps reading its sockets (and can be stopped) however
        # busy the bus is
        if self.lockstep:
            self._run_due_lockstep(max_steps)
            return
        for _ in range(max_steps):
            now = self.now()
            progressed = False
            while (item := self._take_due(now)) is not None:
                progressed = True
                self._run_item(item)
            if self._arbitrate(now):
                continue
            if not progressed:
                return

    @cython.locals(now=cython.longlong, t=object, bu=cython.longlong, deadline=cython.longlong,
                   advance=cython.bint, connected=cython.bint, progressed=cython.bint, m=Member,
                   e=Event, _pass=cython.Py_ssize_t, wt=cython.longlong, t_next=cython.longlong,
                   a=cython.longlong, no_deadline=cython.longlong)
    def _run_due_lockstep(self, max_steps: int) -> None:
        """Lockstep: run everything due, advance virtual time while every member waits."""
        # (the per-frame path: _may_advance and _next_event inlined. A pass runs what is due at
        # one instant; when nothing else can happen before the next instant (no event, no
        # remote deadline), time moves on inside the pass and a frame that can start there is
        # arbitrated at once, as a pass at that instant would: a frame costs one pass, its
        # end of frame, instead of three)
        events = self.events
        remote = self.remote
        by_id = self.by_id
        config = self.config
        no_deadline = bp.NO_DEADLINE
        for _pass in range(max_steps):
            now = self.vnow
            progressed = False
            while (item := self._take_due(now)) is not None:
                progressed = True
                self._run_item(item)
            # may virtual time move (_may_advance)? and the earliest remote deadline
            advance = bool(by_id) and self.joined_ever >= config.start_members
            connected = self._n_local > 0
            deadline = no_deadline
            if remote:
                for m in remote.values():
                    w = m.waiting
                    if w is None:
                        advance = False
                        continue
                    wt = w[0]
                    if wt <= now:
                        for m in list(remote.values()):
                            w = m.waiting
                            if w is not None and w[0] <= now:
                                m.waiting = None
                                self._wake(m, now)
                        progressed = True
                        advance = False     # (recomputed on the next pass)
                        break
                    else:
                        if wt < deadline:
                            deadline = wt
                        connected = connected or not m.leaving
                else:
                    progressed = False      # (no wake: what the events did is seen above)
            else:
                progressed = False
            # (progressed now means: a wait ended; the next pass sees that member running)
            advance = advance and connected
            if advance and self.busy_until <= now and self._arbitrate(now):
                if self._due(now) or self._corrupt:
                    continue
            if progressed or self._due(now):
                continue
            if not advance:
                self._maybe_speculate()
                return
            # nothing more at this instant: on to the next one (the earliest event, frame start
            # or remote deadline); while nothing but a frame start is due there, arbitrate it
            # here (a pass there would find nothing else to do)
            while True:
                # (the next instant: NO_DEADLINE while none is known, which no event reaches)
                if events:
                    e = events[0]
                    t_next = e.t
                else:
                    t_next = no_deadline
                p = self.ending
                if p is not None and p.eof < t_next:
                    t_next = p.eof
                # (a head starts at max(ready, busy_until) >= busy_until: an event due by then,
                # such as the end of the frame on the wire, comes first whatever is ready)
                bu = self.busy_until
                if (self._queued or self.babbler is not None) and t_next > bu:
                    if now < bu < deadline:
                        # nothing is due before the bus is free: a frame ready by then starts
                        # there (the instant it would be arbitrated at; none ready: time does
                        # not move, the earliest ready head is looked for below)
                        self.vnow = bu
                        if self._arbitrate(bu):
                            now = bu
                            if self._corrupt or self._due(now):
                                break
                            continue
                        self.vnow = now
                    ready = self._earliest_ready()
                    if ready is not None:
                        a = ready
                        if a < bu:
                            a = bu
                        if a < t_next:
                            t_next = a
                if deadline < t_next:
                    t_next = deadline
                if t_next == no_deadline or t_next <= now:
                    self._maybe_speculate()   # (only at rest: nothing due, nothing to advance to)
                    return
                self.vnow = now = t_next
                if self._due(now) or deadline <= now:
                    break                     # a full pass at this instant
                if not (self.busy_until <= now and self._arbitrate(now)):
                    break                     # (cannot happen: t was a frame start; to be safe)
                if self._corrupt or self._due(now):
                    break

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
                or self.events or any(p.receivers for p in (self.ending, *self.ending_after)
                                      if p is not None)):
            runner = None
        other_deadline = bp.NO_DEADLINE
        if runner is not None:
            for m in self.by_id.values():
                if m is runner:
                    continue
                if m.waiting is None or not runner.connected:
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
            owner, can_id = best.owner, best.info.can_id
            route = routes.get((owner.id, can_id))
            if route is None:
                route = routes[(owner.id, can_id)] = self._spec_route(owner, can_id, runner)
            to_runner, wakes_other, others, off = route
            if wakes_other:
                break
            if to_runner:
                entries.append(spec_pack(eof, bp.FRAME_OWN if owner is runner else 0, info.packed))
                times.append(eof)
            plan.append((best, sof, eof, to_runner, others, off))
            head[1] += 1
            if head[1] == len(owner.queue):
                active.remove(head)
            bus_free = sof + info.dur_ns
        runner.spec = times
        runner.spec_plan = plan
        self._release(runner, b"".join(entries))

    def _spec_route(self, owner, can_id: int, runner: Member) -> tuple[bool, bool, list, list]:
        """Where a frame of ``owner`` with ``can_id`` goes while planning a lookahead:
        (to the runner, wakes another member, the members that get it without waking, the
        bus-off members that would have got it)."""
        to_runner, wakes_other, others, off = False, False, [], []
        for m in self.by_id.values():
            if m is owner and not m.recv_own:
                continue
            if not m.acceptance.accepts(can_id):
                continue
            if m.state == "bus_off":
                off.append(m)
                continue
            if m is runner:
                to_runner = True
            elif m.waiting is not None and m.waiting[1] and not m.leaving:
                wakes_other = True
            else:
                others.append(m)  # sleeping or gone: gets it without waking
        return to_runner, wakes_other, others, off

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
        for p, sof, eof, to_runner, others, off in plan:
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
            for o in off:
                o.rx_bus_off += 1
                self.stats.dropped["rx_bus_off"] += 1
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

    def _stats_path(self, path) -> Path:
        """Where a member may have the bus write its statistics (the server narrows this)."""
        return Path(path)

    def write_stats(self, path) -> str:
        return write_json(path, self.snapshot())



class LocalPort:
    """An in-process member's door to the bus for its data frames: ``send_frame(ident, data,
    extended=False)`` is :meth:`BusModel.local_send_frame` of that member (False when refused,
    the reason in ``member.rejected``). Compiled, it is a C method, so a compiled node that holds
    its port typed sends with a C call."""

    def __init__(self, model: BusModel, member: LocalMember):
        self.model = model
        self.member = member

    def send_frame(self, ident: int, data: bytes, extended: bool = False) -> bool:
        return self.model.local_send_frame(self.member, ident, data, extended)
