"""SocketCAN semantics of the emulated bus: arbitration, EOF timestamps, bounded queues, filters,
own-message echo, both clocks. Expected times come from adding can-utils-checked frame lengths."""
from __future__ import annotations

import errno
import random
import time

import can
import pytest

from can_bus_helpers import (bits_of, bus_server, join, msg, ns, run_members, serial_eof_times_ns,
                             wait_until)
from can_emulator.can_frame import Acceptance, filters_from_python_can
from can_emulator.interface import EmulatorBus

MIT_ZERO = bytes.fromhex("8000800000000800")


def collect(n, timeout=1.0):
    def fn(bus):
        out = []
        while len(out) < n:
            m = bus.recv(timeout)
            if m is None:
                break
            out.append(m)
        return out
    return fn


def sender(*messages, then_wait=0.01):
    def fn(bus):
        for m in messages:
            bus.send(m)
        bus.clock.sleep(then_wait)
    return fn


def test_interface_is_registered_with_python_can():
    with bus_server() as srv:
        bus = join(srv)
        try:
            assert isinstance(bus, EmulatorBus)
            assert bus.state == can.BusState.ACTIVE
            assert bus.protocol == can.CanProtocol.CAN_20
        finally:
            bus.shutdown()


def test_arbitration_lowest_id_first_and_eof_timestamps():
    # Three nodes queue at t=0; the bus sends them lowest arbitration field first:
    # standard 0x100 < extended with base 0x100 < standard 0x300.
    a = msg(0x300, MIT_ZERO)
    b = msg(0x100, b"\x01\x02")
    c = msg(0x100 << 18 | 0x155, b"\xff" * 8, extended=True)
    with bus_server() as srv:
        got, *_ = run_members(srv, (collect(3), {}), (sender(a), {}), (sender(b), {}),
                              (sender(c), {}))
    order = [(m.arbitration_id, m.is_extended_id) for m in got]
    assert order == [(0x100, False), (0x100 << 18 | 0x155, True), (0x300, False)]
    expected = serial_eof_times_ns([b, c, a])
    assert [ns(m.timestamp) for m in got] == expected
    assert [bytes(m.data) for m in got] == [bytes(b.data), bytes(c.data), bytes(a.data)]


def test_per_member_queue_is_fifo():
    # Like a Linux host's qdisc: only the head of a node's queue competes.
    first, second = msg(0x300, b"\x01"), msg(0x001, b"\x02")
    other = msg(0x200, b"\x03")
    with bus_server() as srv:
        got, *_ = run_members(srv, (collect(3), {}), (sender(first, second), {}),
                              (sender(other), {}))
    assert [m.arbitration_id for m in got] == [0x200, 0x300, 0x001]
    assert [ns(m.timestamp) for m in got] == serial_eof_times_ns([other, first, second])


def test_bounded_queue_raises_enobufs_then_recovers():
    def fn(bus):
        for i in range(3):
            bus.send(msg(0x10 + i, b"\x00"))
        with pytest.raises(can.CanOperationError, match="ENOBUFS|No buffer space") as exc:
            bus.send(msg(0x20, b"\x00"))
        assert exc.value.error_code == errno.ENOBUFS
        bus.clock.sleep(0.001)          # let the bus drain the queue
        bus.send(msg(0x21, b"\x00"))    # room again
        bus.clock.sleep(0.001)
        return True

    with bus_server() as srv:
        got, ok = run_members(srv, (collect(4, timeout=0.01), {}), (fn, {"tx_queue_len": 3}))
        stats = srv.snapshot()
    assert ok
    assert [m.arbitration_id for m in got] == [0x10, 0x11, 0x12, 0x21]
    assert stats["dropped_total"] == 0  # refused at the sender, nothing lost silently


def test_own_messages_only_when_asked():
    m1 = msg(0x123, b"\xaa")

    def talker(bus):
        bus.send(m1)
        return collect(1, timeout=0.01)(bus)

    with bus_server() as srv:
        echo, = run_members(srv, (talker, {"receive_own_messages": True}))
        silent, = run_members(srv, (talker, {"receive_own_messages": False}))
    assert len(echo) == 1 and echo[0].is_rx is False and echo[0].arbitration_id == 0x123
    assert silent == []


def test_filters_end_to_end():
    frames = [msg(0x100, b"\x01"), msg(0x1FF, b"\x02"), msg(0x200, b"\x03"),
              msg(0x100, b"\x04", extended=True)]
    filters = [{"can_id": 0x100, "can_mask": 0x700, "extended": False}]
    with bus_server() as srv:
        got, _ = run_members(srv, (collect(4, timeout=0.01), {"can_filters": filters}),
                             (sender(*frames), {}))
    assert [bytes(m.data) for m in got] == [b"\x01", b"\x02"]


def test_set_filters_at_runtime():
    def rx(bus):
        bus.set_filters([{"can_id": 0x7, "can_mask": 0x7FF}])
        bus.clock.sleep(0.0005)
        return collect(3, timeout=0.01)(bus)

    def tx(bus):
        bus.clock.sleep(0.001)
        for i in (5, 7, 9):
            bus.send(msg(i, b"\x00"))
        bus.clock.sleep(0.01)

    with bus_server() as srv:
        got, _ = run_members(srv, (rx, {}), (tx, {}))
    assert [m.arbitration_id for m in got] == [7]


def test_filter_semantics_match_python_can_software_filter():
    # python-can's own BusABC._matches_filters is an independent implementation of the same rule
    # for in-range IDs; ours follows the kernel (af_can.c) and must agree with it.
    rng = random.Random(5)
    for _ in range(300):
        filters = []
        for _ in range(rng.randint(1, 3)):
            f = {"can_id": rng.randrange(1 << 11), "can_mask": rng.choice([0x7FF, 0x700, 0x0F0, 0])}
            if rng.random() < 0.5:
                f["extended"] = rng.random() < 0.5
            if f.get("extended"):
                f["can_id"] = rng.randrange(1 << 29)
                f["can_mask"] = rng.choice([0x1FFFFFFF, 0x1FFFFF00, 0xFF, 0])
            filters.append(f)
        acc = Acceptance(filters_from_python_can(filters))
        ref = can.Bus(interface="virtual", channel="filter-reference", can_filters=filters)
        for _ in range(20):
            ext = rng.random() < 0.5
            ident = rng.randrange(1 << (29 if ext else 11))
            can_id = ident | (0x80000000 if ext else 0)
            m = msg(ident, extended=ext)
            assert acc.accepts(can_id) == ref._matches_filters(m), (filters, hex(ident), ext)
        ref.shutdown()


def test_bad_frames_rejected_at_sender():
    with bus_server() as srv:
        bus = join(srv)
        try:
            with pytest.raises(ValueError, match="out of range"):
                bus.send(msg(0x800, b""))
            with pytest.raises(ValueError, match="out of range"):
                bus.send(msg(1 << 29, b"", extended=True))
            with pytest.raises(ValueError, match="DLC"):
                bus.send(can.Message(arbitration_id=1, is_extended_id=False, data=bytes(9),
                                     check=False))
            with pytest.raises(ValueError, match="FD"):
                bus.send(can.Message(arbitration_id=1, is_extended_id=False, is_fd=True,
                                     data=bytes(12)))
        finally:
            bus.shutdown()


def test_realtime_frames_arrive_at_their_eof_time():
    frames = [msg(i, MIT_ZERO) for i in range(1, 7)]

    def rx(bus):
        out = []
        for _ in range(6):
            m = bus.recv(2.0)
            assert m is not None
            out.append((m, bus.clock.now()))
        return out

    def tx(bus):
        for m in frames:
            bus.send(m)
        bus.clock.sleep(0.01)

    with bus_server(clock="realtime") as srv:
        got, _ = run_members(srv, (rx, {}), (tx, {}))
    ts = [ns(m.timestamp) for m, _ in got]
    assert [m.arbitration_id for m, _ in got] == [1, 2, 3, 4, 5, 6]
    for prev, cur, m in zip(ts, ts[1:], frames[1:]):
        assert cur - prev >= bits_of(m) * 1000  # one frame at a time on the medium
    for m, seen in got:
        assert seen >= m.timestamp  # never handed out before its end of frame


def test_lockstep_sleep_and_timeout_are_virtual():
    def fn(bus):
        t0 = bus.clock.now()
        bus.clock.sleep(3600.0)  # an hour of bus time, instantly
        assert bus.recv(timeout=0.25) is None
        return bus.clock.now() - t0

    with bus_server() as srv:
        dt, = run_members(srv, (fn, {}))
    assert ns(dt) == ns(3600.25)


def test_stats_json_written(tmp_path):
    frames = [msg(1, MIT_ZERO), msg(0, bytes.fromhex("0180008008001900"))]

    def tx(bus):
        for m in frames:
            bus.send(m)
        bus.clock.sleep(0.001)
        path = bus.write_bus_stats(tmp_path / "bus.json")
        return bus.bus_stats(), path

    with bus_server() as srv:
        (stats, path), = run_members(srv, (tx, {}))
    import json
    on_disk = json.loads(open(path).read())
    assert on_disk["frames"] == stats["frames"] == 2
    assert stats["per_id"]["0x001"]["bits"] == 125 and stats["per_id"]["0x000"]["bits"] == 125
    # queue-to-EOF latency; one member's queue is FIFO, so ID 0 waits behind ID 1
    assert stats["per_id"]["0x001"]["latency_s"]["max"] == pytest.approx(122e-6)
    assert stats["per_id"]["0x000"]["latency_s"]["max"] == pytest.approx(247e-6)
    assert stats["bus_load"] == pytest.approx(250e-6 / stats["time_s"])


def test_latency_statistics_stay_bounded_and_exact_where_promised(monkeypatch):
    import statistics

    from can_emulator import bus_stats
    monkeypatch.setattr(bus_stats, "SAMPLES", 2000)
    rng = random.Random(1)
    values = [rng.randrange(10**6) for _ in range(50_000)]
    s = bus_stats.Series()
    for v in values:
        s.add(v)
    d = s.summary()
    assert len(s.sample) == 2000                                  # bounded memory
    assert d["min"] == min(values) * 1e-9 and d["max"] == max(values) * 1e-9   # exact
    assert d["mean"] == pytest.approx(statistics.fmean(values) * 1e-9)
    assert d["p50"] == pytest.approx(statistics.median(values) * 1e-9, rel=0.05)  # sampled


def test_a_full_reservoir_stays_a_uniform_sample_of_the_whole_series():
    """Past its cap a series keeps a uniform sample of all its values (Li's algorithm L, the
    next replacement drawn ahead): of 0..n-1 in order, each tenth of the stream holds about a
    tenth of the sample, the last tenth as much as the first; every value at most once; the
    same sample every time (a fixed seed)."""
    from can_emulator import bus_stats
    cap, n = 20_000, 2_000_000
    samples = []
    for _ in range(2):
        s = bus_stats.Series(cap=cap)
        for v in range(n):
            s.add(v)
        samples.append(list(s.sample))
    sample = samples[0]
    assert samples[1] == sample and len(sample) == cap == len(set(sample))
    tenths = [0] * 10
    for v in sample:
        tenths[v * 10 // n] += 1
    # each tenth ~ binomial(20000, 0.1): 2000 +- 42; chi-square with 9 degrees of freedom (a
    # sampler that takes in half the values it should puts ~2,500 in the first tenth)
    chi2 = sum((c - cap / 10) ** 2 / (cap / 10) for c in tenths)
    assert chi2 < 27.9 and all(abs(c - cap / 10) < 250 for c in tenths), tenths  # (p < 0.001)
    assert s.n == n and s.summary()["max"] == (n - 1) * 1e-9


def test_a_series_hands_out_a_copy_of_its_sample_and_grows_under_a_view_of_it():
    """``sample`` is a copy (the series' own array grows in place, compiled): a view held on
    one, e.g. numpy's for the figures, stays valid while the series grows, and shows the values
    of the moment it was taken."""
    import numpy as np
    from can_emulator import bus_stats
    s = bus_stats.Series()
    for v in range(10):
        s.add(v)
    view = np.frombuffer(s.sample, dtype=np.int64)
    for v in range(10, 5000):
        s.add(v)
    assert view.tolist() == list(range(10)) and list(s.sample) == list(range(5000))
    assert s.sample is not s.sample


def test_series_min_max_mean_from_the_first_value_on_and_nan_when_empty():
    """A series' extremes are its values' from the first one on (negative ones too: a realtime
    lateness can be), its mean the exact sum over the count; an empty series has none."""
    import math
    from can_emulator import bus_stats
    empty = bus_stats.Series().summary()
    assert all(math.isnan(empty[k]) for k in ("min", "mean", "p50", "p99", "max"))
    s = bus_stats.Series()
    s.add(-5)
    assert (s.summary()["min"], s.summary()["max"]) == (-5 * 1e-9, -5 * 1e-9)
    for v in (7, -12, 3, 2**40):
        s.add(v)
    d = s.summary()
    assert (d["min"], d["max"], s.n) == (-12 * 1e-9, 2**40 * 1e-9, 5)
    assert d["mean"] == (-5 + 7 - 12 + 3 + 2**40) / 5 * 1e-9


def test_tx_latency_delays_eligibility_in_the_model():
    # A frame competes for the bus tx_latency after send(): its EOF moves by exactly that much.
    f = msg(0x20, MIT_ZERO)
    with bus_server(tx_latency=200e-6) as srv:
        got, _ = run_members(srv, (collect(1), {}), (sender(f), {}))
    assert ns(got[0].timestamp) == 200_000 + serial_eof_times_ns([f])[0]


@pytest.mark.parametrize("tx_latency", [0.0, 150e-6])
def test_lookahead_is_invisible_with_and_without_tx_latency(tx_latency):
    # Six request/reply pairs plus a listener; logs with the lookahead on and off must agree.
    import threading

    def scenario(lookahead):
        stop = threading.Event()

        def controller(bus):
            out = []
            for k in range(8):
                for j in range(1, 7):
                    bus.send(msg(j, bytes([k, j]) + bytes(6)))
                for _ in range(6):
                    m = bus.recv(0.1)
                    out.append((ns(m.timestamp), m.arbitration_id, bytes(m.data)))
            stop.set()
            return out

        def motors(bus):
            while not stop.is_set():
                m = bus.recv(0.01)
                if m is not None:
                    bus.send(msg(0, bytes([m.arbitration_id]) + bytes(m.data[:2])))

        def listener(bus):
            out = []
            while (m := bus.recv(0.05)) is not None:
                out.append((ns(m.timestamp), m.arbitration_id, bytes(m.data)))
            return out

        only0 = {"can_filters": [{"can_id": 0, "can_mask": 0x7FF, "extended": False}]}
        cmds = {"can_filters": [{"can_id": j, "can_mask": 0x7FF, "extended": False}
                                for j in range(1, 7)]}
        with bus_server(tx_latency=tx_latency, lookahead=lookahead) as srv:
            return run_members(srv, (controller, only0), (motors, cmds), (listener, {}))

    on, off = scenario(2048), scenario(0)
    assert on[0] == off[0] and on[2] == off[2]
    assert len(on[2]) == 8 * 12


def test_shutdown_server_stops_it_and_reports_real_problems():
    with bus_server() as srv:
        a, b = join(srv), join(srv)
        a.shutdown_server()                   # the server closes the connection: that is success
        wait_until(lambda: not srv.path.exists(), what="the server to stop")
        b.shutdown_server()                   # already gone: nothing to do, no error
        a.shutdown()
        b.shutdown()
        with pytest.raises(can.CanOperationError, match="shut down"):
            a.shutdown_server()               # a caller error is reported, not swallowed


def test_received_message_fields_match_python_cans_own_constructor():
    """Members build python-can Messages from the wire bytes on a fast path (positional
    arguments); every field must equal what python-can's keyword constructor gives for the same
    frame: data and remote frames, standard and extended IDs, error frames, short DLCs, own frames."""
    from can_emulator import bus_protocol as bp
    from can_emulator.can_frame import (CAN_EFF_FLAG, CAN_ERR_FLAG, CAN_FRAME, CAN_RTR_FLAG)
    from can_emulator.interface import _ENTRY

    class Member:
        channel = "m03"

    rng = random.Random(5)
    fields = [f for f in can.Message.__slots__ if f != "__weakref__"]
    for _ in range(2000):
        kind = rng.choice(["std", "ext", "rtr", "ext_rtr", "err"])
        ext = kind in ("ext", "ext_rtr")
        ident = rng.randrange(1 << 29) if ext else rng.randrange(1 << 11)
        dlc = rng.randrange(9)
        data = bytes(rng.randrange(256) for _ in range(8))
        can_id = ident | (CAN_EFF_FLAG if ext else 0)
        if kind in ("rtr", "ext_rtr"):
            can_id |= CAN_RTR_FLAG
        if kind == "err":
            ident = rng.randrange(1 << 29)
            can_id = ident | CAN_ERR_FLAG
            dlc = 8
        own = rng.random() < 0.3
        t_ns = rng.randrange(1 << 40)
        # the receive queue's entry as the member unpacks it from a WAKE's SPEC_ENTRY record
        entry = _ENTRY.unpack(bp.SPEC_ENTRY.pack(t_ns, bp.FRAME_OWN if own else 0,
                                                 CAN_FRAME.pack(can_id, dlc, 0, 0, 0, data)))
        got = EmulatorBus._message(Member(), entry)
        rtr = "rtr" in kind
        want = can.Message(timestamp=t_ns * 1e-9, arbitration_id=ident, is_extended_id=ext,
                           is_remote_frame=rtr, is_error_frame=kind == "err", dlc=dlc,
                           data=None if rtr else data[:dlc], channel="m03", is_rx=not own)
        for f in fields:
            assert getattr(got, f) == getattr(want, f), (kind, f, getattr(got, f), getattr(want, f))
            assert type(getattr(got, f)) is type(getattr(want, f)), (kind, f)
        assert type(got) is can.Message and got.equals(want)
        assert type(got.data) is bytearray


@pytest.mark.filterwarnings("error::pytest.PytestUnhandledThreadExceptionWarning")  # server thread
def test_one_bus_object_shared_by_a_receiving_and_a_sending_thread():
    """As python-can's Notifier or TMotorCANControl use a bus: one thread blocked in recv(), another
    sending on the same object. Neither may see an error from the other's socket reading, and the
    frames of a peer all arrive."""
    import threading
    n = 3000
    with bus_server(clock="realtime") as srv:
        shared = join(srv, name="shared", tx_queue_len=n)
        peer = join(srv, name="peer", tx_queue_len=n)
        errors, got = [], []
        stop = threading.Event()

        def receive():
            try:
                while not stop.is_set():
                    m = shared.recv(0.0005)   # short timeouts: the drain/poll path runs constantly
                    if m is not None:
                        got.append(m.arbitration_id)
            except Exception as exc:  # noqa: BLE001 - reported below
                errors.append(exc)

        th = threading.Thread(target=receive)
        th.start()
        try:
            for i in range(n):
                shared.send(msg(0x100 + (i & 0xFF), MIT_ZERO))
                if i % 10 == 0:
                    peer.send(msg(0x20, MIT_ZERO))
        except Exception as exc:  # noqa: BLE001
            errors.append(exc)
        deadline = time.monotonic() + 30
        while len(got) < n // 10 and time.monotonic() < deadline and not errors:
            time.sleep(0.01)
        stop.set()
        th.join(10)
        shared.shutdown()
        peer.shutdown()
    assert not errors, errors
    assert got == [0x20] * (n // 10)


def test_wire_layout_equals_python_cans_socketcan_packing():
    """The frames members send and receive are Linux `struct can_frame`s as python-can's own
    socketcan interface packs and reads them (its build_can_frame / dissect_can_frame: an
    independent implementation of <linux/can.h>). One deliberate difference: python-can writes
    the DLC into len8_dlc as well, which the kernel ignores for DLC <= 8; we leave it 0."""
    from can.interfaces.socketcan.socketcan import build_can_frame, dissect_can_frame
    from can_emulator.can_frame import make_frame
    from can_emulator.interface import _SEND_DATAGRAM, _wire_frame
    rng = random.Random(8)
    for _ in range(3000):
        ext = rng.random() < 0.5
        rtr = rng.random() < 0.2
        ident = rng.randrange(1 << 29) if ext else rng.randrange(1 << 11)
        dlc = rng.randrange(9)
        data = b"" if rtr else bytes(rng.randrange(256) for _ in range(dlc))
        m = can.Message(arbitration_id=ident, is_extended_id=ext, is_remote_frame=rtr, dlc=dlc,
                        data=data)
        theirs = build_can_frame(m)
        sent = _SEND_DATAGRAM.pack(2, 0, 0, 0, 0, *_wire_frame(m))[16:]     # what send() writes
        delivered = make_frame(ident, data, is_extended_id=ext, is_remote_frame=rtr,
                               dlc=dlc).pack()                          # what receivers get
        for ours in (sent, delivered):
            assert len(ours) == len(theirs) == 16
            assert ours[:7] + ours[8:] == theirs[:7] + theirs[8:], (m, ours.hex(), theirs.hex())
            assert ours[7] == 0 and theirs[7] == dlc
            assert dissect_can_frame(ours) == dissect_can_frame(theirs)


def test_unread_frames_are_bounded_by_the_receive_queue():
    """A member that sleeps (or only sends) does not read; like a SocketCAN socket with a full
    receive buffer it keeps the oldest rx_queue_len frames and drops, counting, the rest — its
    memory stays bounded — and it receives normally once it reads again."""
    frames = [msg(0x100 + (i % 8), bytes([i & 0xFF, i >> 8])) for i in range(1000)]

    def sleeper(bus):
        bus.clock.sleep(0.5)                          # the whole stream passes meanwhile
        kept = [bytes(m.data) for m in iter(lambda: bus.recv(0), None)]
        after = bus.recv(0.2)                         # the sender's last frame, sent later
        return kept, bus.rx_overflow, after

    def sender(bus):
        for m in frames:
            bus.send(m)
        bus.clock.sleep(0.6)
        bus.send(msg(0x7FF, b"late"))
        bus.clock.sleep(0.1)

    with bus_server() as srv:
        (kept, dropped, after), _ = run_members(
            srv, (sleeper, {"rx_queue_len": 100}), (sender, {"tx_queue_len": len(frames)}))
        stats = srv.snapshot()
    assert kept == [bytes(m.data) for m in frames[:100]]      # the oldest are kept, in order
    assert dropped == 900
    # the member reported its drops: the server's statistics count them too
    assert stats["dropped"].get("rx_overflow") == 900
    assert after is not None and bytes(after.data) == b"late"
    with pytest.raises(ValueError, match="rx_queue_len"):
        with bus_server() as srv:
            join(srv, rx_queue_len=0)


def test_a_sleeping_member_gets_every_frame_the_server_held_for_it_in_its_wake():
    """A member asleep in lockstep gets the frames delivered meanwhile in its WAKE datagram; the
    server holds up to RX_BACKLOG_LIMIT (8,192) for it, drops (counting) the rest, and the
    WAKE carrying all 8,192 fits what a member reads (MAX_DATAGRAM): none is lost unseen."""
    from can_emulator import bus_protocol as bp
    from can_emulator.bus_model import RX_BACKLOG_LIMIT
    n = RX_BACKLOG_LIMIT + 808
    frames = [msg(0x100 + (i % 8), bytes([i & 0xFF, i >> 8])) for i in range(n)]

    def sleeper(bus):
        bus.clock.sleep(2.0)                          # the whole stream passes meanwhile
        return [bytes(m.data) for m in iter(lambda: bus.recv(0), None)], bus.rx_overflow

    def sender(bus):
        for m in frames:
            bus.send(m)
        bus.clock.sleep(2.5)

    with bus_server() as srv:
        (kept, member_dropped), _ = run_members(
            srv, (sleeper, {"rx_queue_len": 2 * n}), (sender, {"tx_queue_len": n}))
        stats = srv.snapshot()
    assert kept == [bytes(m.data) for m in frames[:RX_BACKLOG_LIMIT]]   # in order, none lost
    assert member_dropped == 0
    assert stats["dropped"].get("rx_overflow") == n - RX_BACKLOG_LIMIT


def test_batched_sends_travel_with_the_next_wait_and_change_nothing_else():
    """``batch_sends=True`` (lockstep): frames sent go to the server with the member's next wait,
    one datagram; the server has none of them before that wait, and what the bus does with them
    (order, end-of-frame timestamps, data) is exactly what one datagram per frame gives."""
    results = {}
    for batch in (False, True):
        with bus_server() as srv:
            ctl = join(srv, control_only=True)
            seen = {}

            def tx(bus):
                for i in range(3):
                    bus.send(msg(0x22 - i, bytes([i]) * (i + 1)))
                seen["before_wait"] = next(m["tx_frames"] for m in ctl.members()
                                           if m["name"] == "tx")
                bus.clock.sleep(0.001)
                return next(m["tx_frames"] for m in ctl.members() if m["name"] == "tx")

            def rx(bus):
                out = []
                while (m := bus.recv(0.002)) is not None:
                    out.append((m.timestamp, m.arbitration_id, bytes(m.data)))
                return out

            after, got = run_members(srv, (tx, {"name": "tx", "batch_sends": batch}),
                                     (rx, {"name": "rx"}))
            ctl.shutdown()
        results[batch] = (seen["before_wait"], after, got)
    assert results[True][0] == 0            # nothing reached the server before the wait
    assert results[True][1] == results[False][1] == 3
    # (one member's queue is FIFO: no arbitration among its own frames)
    assert len(results[True][2]) == 3 and [g[1] for g in results[True][2]] == [0x22, 0x21, 0x20]
    assert results[True][2] == results[False][2]
