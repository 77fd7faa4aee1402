"""Faults the bus injects on request: a plain, validated description of which ones are on.

All randomness comes from one ``random.Random(seed)`` owned by the server and drawn in a fixed
order per frame (corruption, then loss, then one jitter draw per receiving member in join order),
so in lockstep mode the same traffic and the same seed give the same faults.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, field, fields


@dataclass
class Babble:
    """A babbling node: a frame with this ID always pending (period 0) or every ``period`` s.

    It competes in arbitration like any node, so it starves every frame whose ID loses against
    its own, and lets lower (higher-priority) IDs through, as on a real bus.
    """

    id: int
    extended: bool = False
    data: str = "00" * 8          # payload, hex
    period: float = 0.0           # seconds between its frames; 0 = back-to-back
    start: float = 0.0            # bus time (s) it starts babbling

    def __post_init__(self):
        limit = 0x1FFFFFFF if self.extended else 0x7FF
        if not isinstance(self.id, int) or not 0 <= self.id <= limit:
            raise ValueError(f"babble id {self.id!r} out of range 0..0x{limit:X}")
        try:
            payload = bytes.fromhex(self.data)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"babble data {self.data!r} is not hex") from exc
        if len(payload) > 8:
            raise ValueError("babble data longer than 8 bytes")
        if self.period < 0 or self.start < 0:
            raise ValueError("babble period and start must be >= 0")


@dataclass
class Faults:
    """Which faults are on. Probabilities are per frame; times in seconds.

    - ``loss``: the frame is sent (the sender sees it succeed) but no receiver gets it.
    - ``corrupt``: a bit error destroys the frame at a random bit; every member receives an error
      frame (CAN_ERR_PROT), the transmitter's error counter rises by 8 (bus-off above 255) and it
      retransmits automatically, as CAN controllers do.
    - ``latency`` + uniform ``[0, jitter)``: added to each delivery (timestamps move with it);
      order per receiver is kept.
    - ``ids``: if given, loss/corrupt/latency/jitter apply only to these arbitration IDs.
    - ``bus_off``: member names (or ``"#<member id>"``) held bus-off: their queues are flushed,
      their sends fail, they receive nothing but the bus-off error frame. Removing a name restarts
      that member's controller.
    - ``babble``: a babbling node (see :class:`Babble`) or None.
    """

    loss: float = 0.0
    corrupt: float = 0.0
    latency: float = 0.0
    jitter: float = 0.0
    ids: list[int] | None = None
    bus_off: list[str] = field(default_factory=list)
    babble: Babble | None = None

    def __post_init__(self):
        for name in ("loss", "corrupt"):
            p = getattr(self, name)
            if not isinstance(p, (int, float)) or not 0.0 <= p <= 1.0:
                raise ValueError(f"fault {name}={p!r}: a probability in [0, 1]")
        for name in ("latency", "jitter"):
            v = getattr(self, name)
            if not isinstance(v, (int, float)) or v < 0:
                raise ValueError(f"fault {name}={v!r}: seconds >= 0")
        if self.ids is not None:
            self.ids = [int(i) for i in self.ids]
        self.bus_off = [str(n) for n in self.bus_off]
        if isinstance(self.babble, dict):
            self.babble = Babble(**self.babble)

    def applies_to(self, arbitration_id: int) -> bool:
        return self.ids is None or arbitration_id in self.ids

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict | None) -> "Faults":
        """Faults from a dict (e.g. JSON); unknown keys are an error naming them."""
        d = dict(d or {})
        known = {f.name for f in fields(cls)}
        unknown = set(d) - known - {"seed"}
        if unknown:
            raise ValueError(f"unknown fault(s) {sorted(unknown)}; known: {sorted(known)}")
        d.pop("seed", None)
        return cls(**d)
