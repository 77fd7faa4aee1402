"""In-process members of the bus model (the co-simulation's nodes): their send paths, timing and
bad input, checked against the frame-timing definition and the generic 16-byte path."""
from __future__ import annotations

import itertools
import random

import pytest

from can_emulator.bus_model import BusConfig, BusModel, _frame_info
from can_emulator.can_frame import CAN_EFF_FLAG, CAN_FRAME
from can_emulator.frame_timing import frame_bits


def _model(**kw) -> BusModel:
    return BusModel(BusConfig(channel="t", clock="lockstep", **kw))


def _run(model: BusModel) -> None:
    for _ in range(100):
        model._run_due(100000)
        if model.next_scheduled_ns() is None:
            return


def test_local_send_frame_gives_the_generic_paths_frame_info():
    rng = random.Random(3)
    for _ in range(300):
        ext = rng.random() < 0.3
        ident = rng.randrange(1 << 29) if ext else rng.randrange(1 << 11)
        data = bytes(rng.randrange(256) for _ in range(rng.randrange(9)))
        model = _model()
        m = model.add_local_member("a", lambda *a: None)
        assert model.local_send_frame(m, ident, data, ext)
        got = m.queue[0].info
        want = _frame_info(CAN_FRAME.pack(ident | (CAN_EFF_FLAG if ext else 0), len(data), 0, 0,
                                          0, data), model.bitrate)
        for attr in ("can_id", "dlc", "data", "packed", "bits", "arb", "eof_ns", "dur_ns",
                     "extended", "ident"):
            assert getattr(got, attr) == getattr(want, attr), attr
        assert got.bits == frame_bits(ident, data, is_extended_id=ext)


def test_a_members_struct_can_frame_gives_the_frame_info_its_definition_gives():
    """A member's 16 bytes, whatever its pad bytes, its data past the length and a remote
    frame's data bytes: the FrameInfo of the canonical frame (those zeroed), its length and
    timing by the frame-timing definitions; what the bus cannot carry is a FrameError."""
    from can_emulator.can_frame import CAN_RTR_FLAG, FrameError
    from can_emulator.frame_timing import arbitration_key
    rng = random.Random(8)
    bitrate = 500_000
    for _ in range(3000):
        ext, rtr = rng.random() < 0.4, rng.random() < 0.2
        ident, dlc = rng.randrange(1 << 29 if ext else 1 << 11), rng.randrange(9)
        raw_data = bytes(rng.randrange(256) for _ in range(8))
        can_id = ident | (CAN_EFF_FLAG if ext else 0) | (CAN_RTR_FLAG if rtr else 0)
        pads = [rng.choice([0, rng.randrange(256)]) for _ in range(3)]
        info = _frame_info(CAN_FRAME.pack(can_id, dlc, *pads, raw_data), bitrate)
        data = b"" if rtr else raw_data[:dlc]
        bits = frame_bits(ident, data, is_extended_id=ext, is_remote_frame=rtr, dlc=dlc)
        assert (info.can_id, info.dlc, info.data, info.bits, info.extended, info.ident) == \
            (can_id, dlc, data, bits, ext, ident)
        assert info.packed == CAN_FRAME.pack(can_id, dlc, 0, 0, 0, data)
        assert info.arb == arbitration_key(ident, ext, rtr)
        assert info.dur_ns == (bits * 10**9 + bitrate // 2) // bitrate
        assert info.eof_ns == ((bits - 3) * 10**9 + bitrate // 2) // bitrate
    for payload, why in ((CAN_FRAME.pack(0x123, 9, 0, 0, 0, b""), "9"),
                         (CAN_FRAME.pack(0x800, 1, 0, 0, 0, b""), "out of range"),
                         (CAN_FRAME.pack(0x20000001, 1, 0, 0, 0, b""), "error"),
                         (CAN_FRAME.pack(0x123, 1, 0, 0, 0, b"")[:15], "16 bytes")):
        with pytest.raises(FrameError, match=why):
            _frame_info(payload, bitrate)


def test_local_members_exchange_at_exact_frame_times():
    """Two in-process members answer each other: every end of frame is the previous one plus
    the intermission and the frame's own bits (frame_timing's definition), as on the wire."""
    model = _model()
    got = []
    counter = itertools.count()

    def on_b(t, packed, flags):
        got.append((t, packed))
        k = next(counter)
        if k < 50:
            model.local_send_frame(b, 0x7F0, bytes((k, k ^ 0x5A, 0xFF)))

    def on_a(t, packed, flags):
        got.append((t, packed))
        k = next(counter)
        if k < 50:
            model.local_send_frame(a, 0x10, bytes((k, 0, 0, 0, 0, k)))

    a = model.add_local_member("a", on_a, filters=[(0x7F0, 0x7FF)])
    b = model.add_local_member("b", on_b, filters=[(0x10, 0x7FF)])
    model.local_send_frame(a, 0x10, bytes(6))
    _run(model)
    assert len(got) == 51 and model.stats.frames == 51
    eof = -3_000                # (the bus is free at 0)
    for t, packed in got:
        can_id, dlc, _p, _r, _l, data = CAN_FRAME.unpack(packed)
        bits = frame_bits(can_id & 0x7FF, data[:dlc])
        eof += 3_000 + (bits - 3) * 1_000      # 1 Mbit/s: a bit is 1000 ns
        assert t == eof
    assert model.stats.dropped.get("invalid_frame", 0) == 0


@pytest.mark.parametrize("ident, data, ext, words", [
    (0x800, b"\x01", False, "out of range"),
    (1 << 29, b"", True, "out of range"),
    (0x10, bytes(9), False, "8"),
    (-1, b"", False, "out of range"),
])
def test_local_send_frame_refuses_what_the_bus_cannot_carry(ident, data, ext, words):
    model = _model()
    seen = []
    a = model.add_local_member("a", lambda *x: None)
    model.add_local_member("b", lambda t, p, f: seen.append(p))
    assert not model.local_send_frame(a, ident, data, ext)
    assert words in a.rejected and "rejected" in a.rejected
    assert model.stats.dropped["invalid_frame"] == 1 and a.dropped == 1 and not a.queue
    assert model.local_send_frame(a, 0x20, b"\x07")          # the bus goes on
    _run(model)
    assert len(seen) == 1 and model.stats.frames == 1


@pytest.mark.parametrize("generic", [False, True])
def test_realtime_local_frame_starts_when_sent(generic):
    """Realtime: an in-process member's frame onto an idle bus starts when it is sent (its end
    of frame at least its duration after the send), not at the bus's last free instant."""
    model = BusModel(BusConfig(channel="t", clock="realtime"))
    got = []
    a = model.add_local_member("a", lambda *x: None)
    model.add_local_member("b", lambda t, p, f: got.append(t))
    while model.now() < 20_000_000:          # the bus idle for 20 ms of its clock
        pass
    sent = model.now()
    if generic:
        assert model.local_send(a, CAN_FRAME.pack(0x10, 2, 0, 0, 0, b"\x01\x02"))
    else:
        assert model.local_send_frame(a, 0x10, b"\x01\x02")
    while not got:
        model._run_due()
    bits = frame_bits(0x10, b"\x01\x02")
    assert got[0] >= sent + (bits - 3) * 1_000


def test_arbitration_picks_as_the_definition_does():
    """_arbitrate's one pass against the rule written out: the start of frame is the later of
    the bus-free instant and the earliest ready head (the babbler's next frame counts as a
    head), and of the heads ready by then the smallest arbitration key wins; nothing starts
    when that instant is past the horizon. Heads ready before, at and after the bus-free instant,
    ties in time, equal IDs (member name order) and a babbler, at random."""
    from can_emulator.bus_model import Babbler, FrameInfo, Pending
    from can_emulator.bus_faults import Babble
    rng = random.Random(11)
    for case in range(400):
        model = _model()
        members = [model.add_local_member(rng.choice("abcd") + str(k), lambda *a: None)
                   for k in range(rng.randrange(1, 6))]
        busy = rng.choice([0, 1000, 5000])
        model.busy_until = busy
        heads = []
        for m in members:
            for _ in range(rng.randrange(0, 3)):
                ident = rng.choice([0x10, 0x11, 0x120, 0x7FF])
                packed = CAN_FRAME.pack(ident, 1, 0, 0, 0, b"\x01")
                info = _frame_info(packed, model.bitrate)
                p = Pending(info, m, rng.choice([0, 999, 1000, 1001, 5000, 7000]))
                m.queue.append(p)
                if not m.in_queued:          # (listed as _enqueue lists a sender)
                    m.in_queued = True
                    model._queued.append(m)
            if m.queue and rng.random() < 0.2:
                m.on_wire = 1          # (its head cannot compete while one of its frames is out)
            elif m.queue:
                heads.append(m.queue[0])
        if rng.random() < 0.3:
            model.babbler = Babbler(Babble(id=0x300, data="00", period=0.0,
                                           start=rng.choice([0, 2e-6, 6e-6])), model.bitrate)
        got = []
        model._transmit = lambda p, sof: got.append((p, sof))
        now = rng.choice([busy, busy + 500, 8000])
        started = model._arbitrate(now)
        # the rule
        cands = list(heads)
        if model.babbler is not None:
            cands.append(model.babbler.head())
        want = None
        if cands and busy <= now:
            sof = max(busy, min(p.queued_ns for p in cands))
            if sof <= now:
                win = min((p for p in cands if p.queued_ns <= sof), key=lambda p: p.key)
                want = (win.owner, win.info.can_id, sof)
        if want is None:
            assert not started and not got, case
        else:
            assert started and len(got) == 1, case
            p, sof = got[0]
            assert (p.owner, p.info.can_id, sof) == want, case


def test_the_list_of_senders_holds_each_once_and_forgets_an_emptied_queue():
    """The model's list of members that may have frames queued (kept lazily): a member is listed
    once however many frames it queues, leaves it when its last frame goes onto the wire, and
    one whose queue was emptied otherwise (flushed: bus-off, flush_tx) is pruned at the next
    arbitration and listed again by its next send, whose frame then goes out."""
    model = _model()
    got = []
    a = model.add_local_member("a", lambda *x: None)
    b = model.add_local_member("b", lambda *x: None)
    model.add_local_member("rx", lambda t, packed, flags: got.append(packed[0]))
    for k in range(3):
        assert model.local_send_frame(a, 0x20 + k, b"")
    assert model.local_send_frame(b, 0x10, b"")
    assert model._queued == [a, b] and a.in_queued and b.in_queued
    a.queue.clear()                                     # (what a flush does)
    _run(model)
    assert got == [0x10] and model._queued == [] and not a.in_queued and not b.in_queued
    assert model.local_send_frame(a, 0x30, b"")
    assert model._queued == [a]
    _run(model)
    assert got == [0x10, 0x30] and model._queued == [] and not a.in_queued


def test_a_local_port_sends_as_local_send_frame_does():
    """LocalPort.send_frame is local_send_frame of its member: the frame goes out (received
    by another member as sent), an invalid one is refused with the member's reason."""
    from can_emulator.bus_model import LocalPort
    model = _model()
    got = []
    a = model.add_local_member("a", lambda *args: None)
    model.add_local_member("b", lambda t, packed, flags: got.append(packed))
    port = LocalPort(model, a)
    assert port.model is model and port.member is a
    assert port.send_frame(0x123, b"\x01\x02")
    assert port.send_frame(0x1ABCDE, b"\x03", True)
    while len(got) < 2:
        model._run_due()
    assert got == [CAN_FRAME.pack(0x123, 2, 0, 0, 0, b"\x01\x02"),
                   CAN_FRAME.pack(0x1ABCDE | CAN_EFF_FLAG, 1, 0, 0, 0, b"\x03")]
    assert not port.send_frame(0x800, b"")              # (11-bit ID out of range)
    assert a.rejected.startswith("frame rejected: arbitration ID 2048 out of range")


def test_a_frame_receiver_member_gets_what_a_callable_member_gets():
    """An in-process member given a FrameReceiver (a Python subclass here: the compiled model's
    C call finds its override) is handed every frame through ``receive``, at the same times and
    with the same bytes and flags as a member given a callable, at the end of frame and, with
    jitter, by the model's later delivery events."""
    from can_emulator.bus_model import FrameReceiver

    class Receiver(FrameReceiver):
        def __init__(self):
            self.got = []

        def receive(self, t_ns, packed, flags):
            self.got.append((t_ns, packed, flags))

    for faults in ({}, {"jitter": 2e-5}):
        runs = []
        for as_receiver in (True, False):      # (twin buses: the same random draws)
            model = _model(seed=1)
            model.set_faults(faults)
            receiver, called = Receiver(), []
            r = model.add_local_member("r", receiver if as_receiver else
                                       lambda *frame: called.append(frame))
            if as_receiver:
                assert r.receiver is receiver and r.on_frame == receiver.receive
            a = model.add_local_member("a", lambda *f: None)
            for k in range(40):
                model.local_send_frame(a, 0x100 + k % 3, bytes((k,)) * (k % 9))
                _run(model)
            runs.append(receiver.got if as_receiver else called)
        assert len(runs[0]) == 40 and runs[0] == runs[1]
    with pytest.raises(NotImplementedError, match="FrameReceiver.receive"):
        FrameReceiver().receive(0, bytes(16), 0)


def test_a_frame_record_keeps_every_frame_and_the_command_to_reply_latency():
    """FrameRecord as a frame hook (the compiled model calls it in C): every frame's end of
    frame and struct can_frame in order (24-byte records), as a plain Python hook sees them; per
    reply (its first byte the motor) its end of frame minus its motor's latest unanswered
    command's; a reply with no such command, or a second one, adds nothing; ``on_full`` gets the
    records each time ``full`` of them are held and empties them."""
    from can_emulator.bus_stats import RECORD, REPLY, FrameRecord
    model = _model()
    seen = []
    model.frame_hooks.append(lambda info, sof, eof, owner: seen.append((eof, info.packed)))
    written = []

    def on_full(records):
        assert len(records) == 3 * RECORD.size
        written.append(list(RECORD.iter_unpack(records)))
        records.clear()
    record = FrameRecord({0x001: 1, 0x002: 2, 0x000: REPLY}, 3, on_full)
    model.frame_hooks.append(record)
    ctrl = model.add_local_member("ctrl", lambda *a: None)
    motors = model.add_local_member("motors", lambda *a: None)
    sends = [(ctrl, 0x001, b"\x00" * 8), (motors, 0x000, b"\x01" + b"\x00" * 5),   # 1, answered
             (motors, 0x000, b"\x01" + b"\x00" * 5),                            # again: nothing
             (ctrl, 0x002, b"\x00" * 8), (ctrl, 0x002, b"\x00" * 8),             # 2, twice
             (motors, 0x000, b"\x02" + b"\x00" * 5),                            # the latest one
             (motors, 0x000, b""),                                              # no motor byte
             (motors, 0x123, b"\x01")]                                          # not looked at
    for m, ident, data in sends:
        n = len(seen)
        assert model.local_send_frame(m, ident, data)
        while len(seen) == n:            # (one frame at a time: their order is the sends')
            model._run_due()
    assert len(seen) == len(sends)
    assert written == [seen[0:3], seen[3:6]] and list(RECORD.iter_unpack(record.records)) == seen[6:]
    eof = [e for e, _p in seen]
    assert sorted(record.latency.sample) == sorted([eof[1] - eof[0], eof[5] - eof[4]])
    assert record.latency.n == 2 and record.last_command_eof == {}


def test_the_bus_model_runs_its_calls_by_time_then_in_the_order_they_were_scheduled():
    """The model's own event queue (compiled: its heap push and pop in C, interpreted:
    heapq's), with calls scheduled from calls and some events pushed by heapq itself in
    between (the two keep the same heap): every call runs once, by time, and calls at one
    instant in the order they were scheduled."""
    from heapq import heappush
    from can_emulator.bus_model import Event
    model = _model()
    model.add_local_member("a", lambda *a: None)
    rng = random.Random(7)
    ran, scheduled = [], []

    def call_for(k):
        def call(t):
            ran.append((t, k))
            if rng.random() < 0.3:
                schedule(t + rng.choice([0, 0, 3, 10**6]))
        return call

    def schedule(t):
        k = len(scheduled)
        scheduled.append(t)
        if rng.random() < 0.1:
            model.event_seq += 1
            heappush(model.events, Event(t, model.event_seq, "call", call_for(k)))
        else:
            model.call_at(t, call_for(k))

    for _ in range(3000):
        schedule(rng.choice([0, 5, 5, 7, 2**40, rng.randrange(10**9)]))
    _run(model)
    assert len(ran) == len(scheduled) > 3500
    assert ran == sorted(ran) and sorted(t for t, _k in ran) == sorted(scheduled)


def test_an_end_of_frame_runs_among_the_calls_of_its_instant_in_the_order_scheduled():
    """A frame's end of frame is kept apart from the event heap (BusModel.ending) but is
    ordered with the events as one of them: after the calls at its instant scheduled before
    the frame went onto the wire, before those scheduled after; several frames in a row,
    each end of frame at its own instant."""
    model = _model()
    tx = model.add_local_member("tx", lambda *a: None)
    seen = []
    model.add_local_member("rx", lambda t, packed, flags: seen.append(("frame", t)))
    for k in range(3):
        assert model.local_send_frame(tx, 0x10 + k, bytes([k]))
    eofs, start = [], 0
    for p in tx.queue:                                  # back to back from t = 0
        eofs.append(start + p.info.eof_ns)
        start += p.info.dur_ns
    for i, t in enumerate(eofs):
        model.call_at(t, lambda t, i=i: seen.append(("before", t)))
    model._run_due(1)                                   # the first frame starts at 0: on the wire
    assert model.ending is not None and model.ending.eof == eofs[0]
    assert model.next_scheduled_ns() == eofs[0]
    for t in eofs:
        model.call_at(t, lambda t: seen.append(("after", t)))
    _run(model)
    assert model.ending is None and model.next_scheduled_ns() is None
    # the first frame was on the wire before its "after" call was scheduled; the others went
    # on the wire after every call had been scheduled: their ends come last at their instant
    assert seen == [("before", eofs[0]), ("frame", eofs[0]), ("after", eofs[0]),
                    ("before", eofs[1]), ("after", eofs[1]), ("frame", eofs[1]),
                    ("before", eofs[2]), ("after", eofs[2]), ("frame", eofs[2])]


def test_the_event_queue_pops_by_time_then_by_push_order():
    """Events (the bus's heap entries) come out by time, events at one instant in the order
    they were pushed, whatever the order of their times when pushed."""
    from heapq import heappop, heappush
    from can_emulator.bus_model import Event
    rng = random.Random(5)
    heap, pushed = [], []
    for seq in range(2000):
        e = Event(rng.choice([0, 5, 5, 7, 2**62, rng.randrange(10**9)]), seq, "call", None)
        heappush(heap, e)
        pushed.append(e)
    out = [heappop(heap) for _ in pushed]
    assert [(e.t, e.seq) for e in out] == sorted((e.t, e.seq) for e in pushed)
    assert not Event(5, 1, "call", None) < Event(5, 1, "call", None)
