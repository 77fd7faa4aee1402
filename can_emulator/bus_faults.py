"""Faults the bus injects on request: a plain, validated description of which ones are on.

All randomness comes from one ``random.Random(seed)`` owned by the server and drawn in a fixed
order per frame (corruption, then loss, then one jitter draw per receiving member in join order),
so in lockstep mode the same traffic and the same seed give the same faults.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field, fields

# The longest fault time (s): bus times are int64 nanoseconds (below 2^63 ns, ~292 years), so a
# delay or a start beyond this could not be scheduled (and nan or inf not at all)
MAX_FAULT_TIME_S = 1e9


def _fault_time(v) -> bool:
    """Whether ``v`` is a fault time in seconds: a finite number in [0, MAX_FAULT_TIME_S]."""
    return isinstance(v, (int, float)) and math.isfinite(v) and 0 <= v <= MAX_FAULT_TIME_S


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
        for name in ("period", "start"):
            v = getattr(self, name)
            if not _fault_time(v):
                raise ValueError(f"babble {name} {v!r}: seconds in [0, {MAX_FAULT_TIME_S:g}]")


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
            if not _fault_time(v):
                raise ValueError(f"fault {name}={v!r}: seconds in [0, {MAX_FAULT_TIME_S:g}]")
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


# --------------------------------------------------------------------------------------------
# A schedule of faults in bus time (the co-simulation master's [[fault]] tables)
# --------------------------------------------------------------------------------------------

WINDOW_KEYS = ("loss", "corrupt", "latency", "jitter", "ids", "babble")
MOTOR_FAULTS = ("over_temperature", "over_current", "over_voltage", "under_voltage", "encoder",
                "phase_current_unbalance")   # the AK80-9's MIT error codes 1..6
SIGNALS = ("SIGKILL", "SIGTERM", "SIGINT", "SIGSEGV", "SIGABRT")


@dataclass
class FaultEvent:
    """One entry of a fault schedule, in bus time (s). Exactly one kind:

    - a **bus window** (``kind == "bus"``): any of ``loss corrupt latency jitter ids babble``
      (as :class:`Faults`) and/or ``bus_off`` (member names held bus-off) from ``at`` to
      ``until`` (default: the end of the run); outside its windows the bus has its base faults;
    - a **motor fault** (``"motor"``): motor ``motor`` latches fault ``motor_fault`` (a name of
      :data:`MOTOR_FAULTS` or its code 1..6) at ``at``, as the firmware's own faults (limp, the
      code in every reply, FD clears it);
    - **killing the controller** (``"kill"``): signal ``kill_controller`` (``"SIGKILL"`` …, or
      ``true`` for SIGKILL) to the controller process at ``at``.
    """
    at: float
    kind: str
    until: float | None = None
    bus: dict = field(default_factory=dict)     # the window's Faults keys
    bus_off: list[str] = field(default_factory=list)
    motor: str | None = None
    motor_fault: int | None = None
    signal: str | None = None

    def describe(self) -> str:
        if self.kind == "bus":
            parts = [f"{k}={v}" for k, v in self.bus.items()]
            if self.bus_off:
                parts.append(f"bus_off={','.join(self.bus_off)}")
            end = "the end" if self.until is None else f"{self.until:g} s"
            return f"bus faults {' '.join(parts)} from {self.at:g} s to {end}"
        if self.kind == "motor":
            return f"motor {self.motor} fault {MOTOR_FAULTS[self.motor_fault - 1]} " \
                   f"(code {self.motor_fault}) at {self.at:g} s"
        return f"{self.signal} to the controller at {self.at:g} s"


# the keys of a [[fault]] schedule entry
EVENT_KEYS = ("at", "until", "bus_off", "motor", "motor_fault", "kill_controller", *WINDOW_KEYS)


def parse_fault_event(d: dict, where: str = "fault") -> FaultEvent:
    """One schedule entry from a table (TOML / JSON); ValueError naming ``where`` and the key."""
    if not isinstance(d, dict):
        raise ValueError(f"{where}: must be a table, got {d!r}")
    known = set(EVENT_KEYS)
    unknown = sorted(set(d) - known)
    if unknown:
        raise ValueError(f"{where}: unknown key(s) {unknown}; known: {sorted(known)}")
    at = d.get("at")
    if isinstance(at, bool) or not isinstance(at, (int, float)) or not at >= 0 or at != at \
            or at == float("inf"):
        raise ValueError(f"{where}.at: the bus time (s >= 0) it happens, got {at!r}")
    at = float(at)
    window = {k: d[k] for k in WINDOW_KEYS if k in d}
    kinds = [k for k, on in (("bus", bool(window) or "bus_off" in d),
                             ("motor", "motor" in d or "motor_fault" in d),
                             ("kill", "kill_controller" in d)) if on]
    if len(kinds) != 1:
        raise ValueError(f"{where}: give exactly one of a bus window ({', '.join(WINDOW_KEYS)}, "
                         f"bus_off), a motor fault (motor + motor_fault) or kill_controller"
                         + (f"; got {' and '.join(kinds)}" if kinds else ""))
    kind = kinds[0]
    until = d.get("until")
    if until is not None:
        if kind != "bus":
            raise ValueError(f"{where}.until: only a bus window has an end ({kind} happens "
                             f"once, at {at:g} s)")
        if isinstance(until, bool) or not isinstance(until, (int, float)) or not until > at:
            raise ValueError(f"{where}.until: must be a time after at = {at:g} s, got {until!r}")
        until = float(until)
    ev = FaultEvent(at=at, kind=kind, until=until)
    if kind == "bus":
        try:
            Faults.from_dict(window)            # the same checks as the bus's own faults
        except (TypeError, ValueError) as exc:
            raise ValueError(f"{where}: {exc}") from None
        ev.bus = window
        off = d.get("bus_off", [])
        if isinstance(off, str):
            off = [off]
        if not isinstance(off, list) or not all(isinstance(n, str) and n for n in off):
            raise ValueError(f"{where}.bus_off: a list of member names, got {off!r}")
        ev.bus_off = list(off)
    elif kind == "motor":
        name, code = d.get("motor"), d.get("motor_fault")
        if not isinstance(name, str) or not name:
            raise ValueError(f"{where}.motor: the motor's name, got {name!r}")
        if isinstance(code, str) and code.lower() in MOTOR_FAULTS:
            code = MOTOR_FAULTS.index(code.lower()) + 1
        if isinstance(code, bool) or not isinstance(code, int) or not 1 <= code <= 6:
            raise ValueError(f"{where}.motor_fault: one of {', '.join(MOTOR_FAULTS)} or its "
                             f"code 1..6, got {d.get('motor_fault')!r}")
        ev.motor, ev.motor_fault = name, code
    else:
        sig = d["kill_controller"]
        if sig is True:
            sig = "SIGKILL"
        if not isinstance(sig, str) or sig.upper() not in SIGNALS:
            raise ValueError(f"{where}.kill_controller: true (SIGKILL) or one of "
                             f"{', '.join(SIGNALS)}, got {sig!r}")
        ev.signal = sig.upper()
    return ev


def parse_schedule(tables: list, where: str = "fault") -> list[FaultEvent]:
    """A fault schedule (a list of tables), sorted by time. Two bus windows that overlap in
    time may not both set the same key of :data:`WINDOW_KEYS` (which would win is not
    obvious); their ``bus_off`` names add up."""
    if not isinstance(tables, list):
        raise ValueError(f"{where}: a list of tables ([[fault]]), got {tables!r}")
    events = [parse_fault_event(t, f"{where}[{i}]") for i, t in enumerate(tables)]
    inf = float("inf")
    windows = [(i, e) for i, e in enumerate(events) if e.kind == "bus"]
    for a, (i, e) in enumerate(windows):
        for j, f in windows[a + 1:]:
            if e.at < (f.until or inf) and f.at < (e.until or inf):
                both = sorted(set(e.bus) & set(f.bus))
                if both:
                    raise ValueError(f"{where}[{i}] and {where}[{j}] overlap in time and both "
                                     f"set {', '.join(both)}: split them into windows that do "
                                     f"not overlap")
    return sorted(events, key=lambda e: e.at)


def faults_at(base: dict, events: list[FaultEvent], t: float) -> dict:
    """The bus's faults at bus time ``t``: ``base`` with every bus window active at ``t``
    (``at <= t < until``) laid over it; ``bus_off`` names are the union."""
    out = dict(base or {})
    off = list(out.get("bus_off") or [])
    for e in events:
        if e.kind == "bus" and e.at <= t and (e.until is None or t < e.until):
            out.update(e.bus)
            off += [n for n in e.bus_off if n not in off]
    if off:
        out["bus_off"] = off
    return out
