"""Bus statistics: load, per-ID counts and queue-to-end-of-frame latency, drops by reason.

Plain Python that runs compiled by Cython (:mod:`can_emulator.compiled`; the classes' C layout is
declared in ``bus_stats.pxd``); interpreted it gives the same numbers.

Counts, sums, minima and maxima are exact; percentiles come from at most SAMPLES values per
series (a uniform reservoir sample with a fixed seed once a series is longer), so memory stays
bounded in long runs and the numbers stay reproducible.
"""
from __future__ import annotations

import json
import math
import random
import struct
from array import array
from collections import Counter
from pathlib import Path

import cython

SAMPLES = 1_000_000
ID_SAMPLES = 20_000     # per-ID latency reservoir (per-ID percentiles; memory stays bounded)
MAX_IDS = 4096          # IDs counted one by one; frames of further IDs go to "other"


class Series:
    """Exact count/sum/min/max of integer nanoseconds plus a bounded sample for percentiles."""

    __slots__ = ("n", "total", "lo", "hi", "_sample", "_rng", "cap", "_w", "_next")

    def __init__(self, cap: int | None = None):
        self.cap = SAMPLES if cap is None else cap   # (read at construction: tests patch it)
        self.n = 0
        self.total = 0              # (of int64 ns: exact far past any run's sum)
        self.lo = 0                 # (lo and hi: meaningful once n > 0)
        self.hi = 0
        self._sample = array("q")
        self._rng = None
        self._w = 0.0               # (the reservoir's state once it is full: see _skip)
        self._next = 0

    @cython.locals(k=cython.Py_ssize_t)
    def add(self, v):              # (v: int; C types in bus_stats.pxd)
        self.n += 1
        self.total += v
        if self.n == 1 or v < self.lo:
            self.lo = v
        if self.n == 1 or v > self.hi:
            self.hi = v
        k = len(self._sample)
        if k < self.cap:
            if cython.compiled:   # (the append in C: no method call, no int object)
                carray.resize_smart(self._sample, k + 1)  # noqa: F821 (bus_stats.pxd)
                self._sample.data.as_longlongs[k] = v
            else:
                self._sample.append(v)
            if k + 1 == self.cap:          # full: the first value it will take in
                self._rng = random.Random(0)
                self._w = 1.0
                self._next = self.n
                self._skip()
        elif self.n == self._next:         # the reservoir takes this one in for a random one
            self._sample[self._rng.randrange(self.cap)] = v
            self._skip()

    @cython.locals(u=cython.double, skip=cython.double)
    def _skip(self):               # (a C method: bus_stats.pxd)
        """Reservoir sampling by Li's algorithm L: a uniform sample of ``cap`` values of the
        series, whose next replacement is drawn ahead (the count of values passed over is
        geometric), so a value costs no random number unless it is taken in (algorithm R draws
        one per value: a Python call per frame once an ID's reservoir is full)."""
        u = 1.0 - self._rng.random()                  # (0, 1]: its log is finite
        self._w *= math.exp(math.log(u) / self.cap)
        u = 1.0 - self._rng.random()
        # (w is 1 only after a 0.0 drawn: the next value is taken; log1p(-w), exact for a small
        # w, is negative for every w in (0, 1); a skip past 2^62 values is as good as never)
        skip = math.floor(math.log(u) / math.log1p(-self._w)) if self._w < 1.0 else 0.0
        if skip > 4.0e18:
            skip = 4.0e18
        self._next += int(skip) + 1

    @property
    def sample(self) -> array:
        """The values kept for percentiles (int64 ns; a copy: the series' own array grows in
        place, so it is never handed out)."""
        return array("q", self._sample)

    def summary(self) -> dict:
        s = sorted(self._sample)
        nan = float("nan")
        return {"min": self.lo * 1e-9 if self.n else nan,
                "mean": self.total / self.n * 1e-9 if self.n else nan,
                "p50": _percentile(s, 50), "p99": _percentile(s, 99),
                "max": self.hi * 1e-9 if self.n else nan}


def _percentile(sorted_ns: list[int], q: float) -> float:
    """Nearest-rank percentile in seconds of an ascending list of nanoseconds."""
    if not sorted_ns:
        return float("nan")
    rank = max(1, -(-int(q * len(sorted_ns) * 1000) // 100000))  # ceil(q/100 * n)
    return sorted_ns[min(rank, len(sorted_ns)) - 1] * 1e-9


class IdStats:
    __slots__ = ("count", "bits", "busy_ns", "latency", "lost")

    def __init__(self):
        self.count = 0
        self.bits = 0
        self.busy_ns = 0
        self.latency = Series(ID_SAMPLES)
        self.lost = 0               # of ``count``: on the wire, delivered to no receiver


class BusStats:
    """Everything the bus counts. ``snapshot()`` gives a JSON-ready dict."""

    def __init__(self, bitrate: int):
        self.bitrate = bitrate
        self.per_id = {}            # (extended, ID) -> IdStats
        self._slots = {}            # struct can_frame ID -> per_id's IdStats (looked up per frame)
        self.busy_ns = 0            # data frames + error frames
        self.frames = 0             # data/remote frames completed on the wire
        self.lost = 0
        self.corrupted = 0
        self.error_frames = 0
        self.retransmissions = 0
        self.deliveries = 0
        self.dropped = Counter()    # frames not carried, by reason
        self.send_lead = Series()  # realtime: EOF minus the wall time the frame was sent

    @cython.locals(s=IdStats)
    def frame_done(self, can_id, extended, ident, bits, dur_ns, latency_ns):   # (bus_stats.pxd)
        """A frame completed on the wire: ``can_id`` its struct can_frame ID with the flags
        (keys its statistics' slot), ``extended`` and ``ident`` name it, its length in ``bits``
        and ``dur_ns`` (SOF to bus free) are counted, and the latency from its queueing to its
        end of frame."""
        s = self._slots.get(can_id)
        if s is None:
            s = self._slots[can_id] = self._id_stats(extended, ident)
        s.count += 1
        s.bits += bits
        s.busy_ns += dur_ns
        s.latency.add(latency_ns)
        self.busy_ns += dur_ns
        self.frames += 1

    def _id_stats(self, extended: bool, arbitration_id: int) -> IdStats:
        """The statistics of an ID, made on its first frame; past MAX_IDS distinct IDs the
        "other" bucket's (bounded memory)."""
        key = (extended, arbitration_id)
        if key not in self.per_id and len(self.per_id) >= MAX_IDS:
            key = (None, 0)
        s = self.per_id.get(key)
        if s is None:
            s = self.per_id[key] = IdStats()
        return s

    def frame_lost(self, extended: bool, arbitration_id: int) -> None:
        """A frame on the wire that the loss fault kept from every receiver (it still completes:
        :meth:`frame_done` counts it on the wire)."""
        self.lost += 1
        (self.per_id.get((extended, arbitration_id)) or self._id_stats(extended, arbitration_id)).lost += 1

    def _lead(self) -> dict:
        d = self.send_lead.summary()
        s = sorted(self.send_lead.sample)
        return {"count": self.send_lead.n, "min": d["min"], "p1": _percentile(s, 1),
                "p50": d["p50"]}

    def snapshot(self, now_ns: int, members: list[dict] | None = None) -> dict:
        elapsed = now_ns * 1e-9
        per_id = {}
        for (ext, ident), s in sorted(self.per_id.items(),
                                      key=lambda kv: (kv[0][0] is None, bool(kv[0][0]), kv[0][1])):
            name = "other" if ext is None else f"0x{ident:08X}" if ext else f"0x{ident:03X}"
            per_id[name] = {
                "extended": ext,
                "count": s.count,
                "lost": s.lost,
                "bits": s.bits,
                "load": (s.busy_ns * 1e-9 / elapsed) if elapsed > 0 else 0.0,
                "latency_s": s.latency.summary(),
            }
        return {
            "time_s": elapsed,
            "bitrate": self.bitrate,
            "bus_load": (self.busy_ns * 1e-9 / elapsed) if elapsed > 0 else 0.0,
            "busy_s": self.busy_ns * 1e-9,
            "frames": self.frames,
            "deliveries": self.deliveries,
            "lost": self.lost,
            "corrupted": self.corrupted,
            "error_frames": self.error_frames,
            "retransmissions": self.retransmissions,
            "dropped": dict(sorted(self.dropped.items())),
            "dropped_total": sum(self.dropped.values()),
            "per_id": per_id,
            "realtime_send_lead_s": self._lead(),
            "members": members or [],
        }


REPLY = -1      # FrameRecord role of a reply ID: its first data byte names the motor
# A FrameRecord's record of a frame (the co-simulation's can.frames): its end of frame in ns and
# its struct can_frame, 24 bytes in the host's byte order
RECORD = struct.Struct("=q16s")
_RECORD_PACK = RECORD.pack
_RECORD_SIZE = RECORD.size      # (compiled, a C integer: bus_stats.pxd)


class FrameRecord:
    """Every completed frame, in order, and the command->reply latency of motors.

    A frame hook of the bus model (``model.frame_hooks``; compiled, the model calls
    :meth:`frame_done` in C): ``records`` holds each frame's :data:`RECORD` (end of frame ns,
    struct can_frame), in order, until ``on_full(records)`` is called with ``full`` of them (it
    empties the bytearray: e.g. writes it out) or the owner takes them. ``roles`` maps a struct can_frame ID to a motor's number
    (a command to that motor) or :data:`REPLY` (a reply, whose first data byte is the motor's
    number); ``latency`` gets, per reply, its end of frame minus that of the latest command to
    its motor not yet answered. Other IDs are only recorded."""

    def __init__(self, roles: dict, full: int, on_full):
        self.records = bytearray()
        self.latency = Series()
        self.roles = dict(roles)
        self.last_command_eof = {}       # motor -> end of frame of its latest unanswered command
        self.full = int(full)
        self.on_full = on_full

    def __call__(self, info, sof, eof, owner) -> None:
        """The frame hook's call (``hook(info, sof_ns, eof_ns, owner)``)."""
        self.frame_done(info.can_id, info.data, info.packed, eof)

    @cython.locals(n=cython.Py_ssize_t, at=cython.p_char)
    def frame_done(self, can_id, data, packed, eof):    # (C types in bus_stats.pxd)
        n = len(self.records)
        if cython.compiled and len(packed) == 16:   # (the record written in place: no objects)
            PyByteArray_Resize(self.records, n + _RECORD_SIZE)  # noqa: F821 (bus_stats.pxd)
            at = PyByteArray_AS_STRING(self.records) + n  # noqa: F821
            memcpy(at, cython.address(eof), 8)  # noqa: F821
            memcpy(at + 8, PyBytes_AS_STRING(packed), 16)  # noqa: F821
        else:
            self.records += _RECORD_PACK(eof, packed)
        role = self.roles.get(can_id)
        if role is not None:
            if role != REPLY:
                self.last_command_eof[role] = eof      # a command to motor ``role``
            elif data:                                 # a reply: its first byte names the motor
                t0 = self.last_command_eof.pop(data[0], None)
                if t0 is not None:
                    self.latency.add(eof - t0)
        if n + _RECORD_SIZE >= self.full * _RECORD_SIZE:
            self.on_full(self.records)


def write_json(path, obj) -> str:
    """Write ``obj`` as JSON to ``path`` atomically (a temporary file renamed into place, so a
    reader never sees half a file); returns the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(obj, indent=2, allow_nan=True))
    tmp.replace(path)
    return str(path)
