"""Bus statistics: load, per-ID counts and queue-to-end-of-frame latency, drops by reason."""
from __future__ import annotations

from array import array
from collections import Counter


def _percentile(sorted_ns: list[int], q: float) -> float:
    """Nearest-rank percentile in seconds of an ascending list of nanoseconds."""
    if not sorted_ns:
        return float("nan")
    rank = max(1, -(-int(q * len(sorted_ns) * 1000) // 100000))  # ceil(q/100 * n)
    return sorted_ns[min(rank, len(sorted_ns)) - 1] * 1e-9


class IdStats:
    __slots__ = ("count", "bits", "busy_ns", "latency_ns")

    def __init__(self):
        self.count = 0
        self.bits = 0
        self.busy_ns = 0
        self.latency_ns = array("q")


class BusStats:
    """Everything the bus counts. ``snapshot()`` gives a JSON-ready dict."""

    def __init__(self, bitrate: int):
        self.bitrate = bitrate
        self.per_id: dict[tuple[bool, int], IdStats] = {}
        self.busy_ns = 0            # data frames + error frames
        self.frames = 0             # data/remote frames completed on the wire
        self.lost = 0
        self.corrupted = 0
        self.error_frames = 0
        self.retransmissions = 0
        self.deliveries = 0
        self.dropped: Counter[str] = Counter()
        self.send_lead_ns = array("q")  # realtime: EOF minus the wall time the frame was sent

    def frame_done(self, extended: bool, arbitration_id: int, bits: int, busy_ns: int,
                   latency_ns: int) -> None:
        s = self.per_id.get((extended, arbitration_id))
        if s is None:
            s = self.per_id[(extended, arbitration_id)] = IdStats()
        s.count += 1
        s.bits += bits
        s.busy_ns += busy_ns
        s.latency_ns.append(latency_ns)
        self.busy_ns += busy_ns
        self.frames += 1

    def _lead(self) -> dict:
        lead = sorted(self.send_lead_ns)
        return {"count": len(lead), "min": lead[0] * 1e-9 if lead else float("nan"),
                "p1": _percentile(lead, 1), "p50": _percentile(lead, 50)}

    def snapshot(self, now_ns: int, members: list[dict] | None = None) -> dict:
        elapsed = now_ns * 1e-9
        per_id = {}
        for (ext, ident), s in sorted(self.per_id.items(), key=lambda kv: (kv[0][0], kv[0][1])):
            lat = sorted(s.latency_ns)
            per_id[f"0x{ident:08X}" if ext else f"0x{ident:03X}"] = {
                "extended": ext,
                "count": s.count,
                "bits": s.bits,
                "load": (s.busy_ns * 1e-9 / elapsed) if elapsed > 0 else 0.0,
                "latency_s": {
                    "min": lat[0] * 1e-9 if lat else float("nan"),
                    "mean": (sum(lat) / len(lat)) * 1e-9 if lat else float("nan"),
                    "p50": _percentile(lat, 50),
                    "p99": _percentile(lat, 99),
                    "max": lat[-1] * 1e-9 if lat else float("nan"),
                },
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
