"""Faults on request, seeded: each observable as specified and reproducible by seed."""
from __future__ import annotations

import can
import pytest

from can_bus_helpers import bits_of, bus_server, msg, ns, run_members, serial_eof_times_ns
import errno

from can_emulator.can_frame import CAN_ERR_BUSOFF, CAN_ERR_CRTL, CAN_ERR_PROT, CAN_ERR_RESTARTED

N = 100
FRAMES = [msg(0x100 + (i % 7), bytes([i, 0x55, i ^ 0xFF])) for i in range(N)]


def sender(frames=FRAMES, settle=0.05):
    def fn(bus):
        echoes = []
        for m in frames:
            bus.send(m)
        while (m := bus.recv(settle)) is not None:
            echoes.append(m)
        return echoes
    return fn, {"tx_queue_len": len(frames), "receive_own_messages": True, "name": "sender"}


def receiver(window=0.05):
    def fn(bus):
        out = []
        while (m := bus.recv(window)) is not None:
            out.append(m)
        return out
    return fn, {"name": "receiver"}


def run(faults, seed=0, frames=FRAMES):
    with bus_server(faults=faults, seed=seed) as srv:
        got, echoes = run_members(srv, receiver(), sender(frames))
        stats = srv.snapshot()
    return got, echoes, stats


def log_of(msgs):
    return [(ns(m.timestamp), m.is_error_frame, m.arbitration_id, bytes(m.data)) for m in msgs]


def test_loss_seeded_and_counted():
    got, echoes, stats = run({"loss": 0.3}, seed=3)
    lost = N - len(got)
    assert 15 <= lost <= 45                      # binomial(100, 0.3), far from the tails
    assert stats["lost"] == lost == sum(v["lost"] for v in stats["per_id"].values())
    for i in range(7):                           # per ID: its frames sent minus those received
        ident = 0x100 + i
        sent = sum(1 for m in FRAMES if m.arbitration_id == ident)
        received = sum(1 for m in got if m.arbitration_id == ident)
        assert stats["per_id"][f"0x{ident:03X}"]["lost"] == sent - received
    assert len(echoes) == N                      # the sender saw every frame go out
    again, _, _ = run({"loss": 0.3}, seed=3)
    other, _, _ = run({"loss": 0.3}, seed=4)
    assert log_of(again) == log_of(got)
    assert log_of(other) != log_of(got)


def test_loss_restricted_to_ids():
    got, _, stats = run({"loss": 1.0, "ids": [0x100]})
    assert all(m.arbitration_id != 0x100 for m in got)
    assert len(got) == N - sum(1 for m in FRAMES if m.arbitration_id == 0x100) == N - stats["lost"]
    # per ID: every frame of 0x100 lost, none of the others
    assert stats["per_id"]["0x100"]["lost"] == stats["per_id"]["0x100"]["count"] == stats["lost"]
    assert all(v["lost"] == 0 for k, v in stats["per_id"].items() if k != "0x100")


def test_corruption_gives_error_frames_and_retransmission():
    got, _, stats = run({"corrupt": 0.2}, seed=1)
    data = [m for m in got if not m.is_error_frame]
    errors = [m for m in got if m.is_error_frame]
    assert [bytes(m.data) for m in data] == [bytes(m.data) for m in FRAMES]  # all, in order
    assert 5 <= len(errors) == stats["corrupted"] == stats["retransmissions"] <= 40
    assert all(m.arbitration_id & CAN_ERR_PROT for m in errors)
    # each destroyed attempt costs bus time: the last frame ends later than without faults
    assert ns(data[-1].timestamp) > serial_eof_times_ns(FRAMES)[-1]
    again, _, _ = run({"corrupt": 0.2}, seed=1)
    assert log_of(again) == log_of(got)


def test_error_counter_drives_sender_bus_off():
    # Every attempt is destroyed: TEC +8 each time, error-passive at 128 (16 errors),
    # bus-off above 255 (32 errors); then the sender's sends fail and its queue is flushed.
    def fn(bus):
        bus.send(msg(0x123, b"\x01"))
        bus.send(msg(0x124, b"\x02"))
        seen = []
        while (m := bus.recv(0.01)) is not None:
            seen.append(m)
        state = bus.state
        with pytest.raises(can.CanOperationError, match="bus-off"):
            bus.send(msg(0x125, b"\x03"))
        return seen, state

    with bus_server(faults={"corrupt": 1.0}) as srv:
        got, (seen, state) = run_members(srv, receiver(), (fn, {"name": "sender"}))
        stats = srv.snapshot()
    assert state == can.BusState.ERROR
    bus_errors = [m for m in got if m.arbitration_id & CAN_ERR_PROT]
    assert len(bus_errors) == 32 and not [m for m in got if not m.is_error_frame]
    assert any(m.is_error_frame and m.arbitration_id & CAN_ERR_CRTL for m in seen)   # passive
    assert any(m.is_error_frame and m.arbitration_id & CAN_ERR_BUSOFF for m in seen)
    assert stats["dropped"] == {"bus_off": 2}


US = 1000  # ns


def _drive_to_bus_off(bus):
    """Every attempt of 0x123 is destroyed (faults corrupt=1.0 on that ID): 32 errors, bus-off."""
    bus.send(msg(0x123, b"\x01"))
    seen = []
    while not any(m.is_error_frame and m.arbitration_id & CAN_ERR_BUSOFF for m in seen):
        m = bus.recv(0.05)
        assert m is not None, "no bus-off"
        seen.append(m)
    return ns(seen[-1].timestamp)


def _restarted(bus, timeout=0.1):
    """Timestamp (ns) of the CAN_ERR_RESTARTED error frame, reading what comes before it."""
    while (m := bus.recv(timeout)) is not None:
        if m.is_error_frame and m.arbitration_id & CAN_ERR_RESTARTED:
            return ns(m.timestamp)
    return None


def _recovery_end(t_restart, recessive_intervals, bit_ns=1000, need=128):
    """Reference: walk the recessive stretches of the bus after the restart, one occurrence per
    whole 11 bits of each; the instant the 128th completes."""
    for a, b in recessive_intervals:
        a = max(a, t_restart)
        k = (b - a) // (11 * bit_ns)
        if k >= need:
            return a + need * 11 * bit_ns
        need -= max(0, k)
    raise AssertionError("not enough recessive bits")


def test_bus_off_restart_ms_recovers_after_128_runs_of_11_recessive_bits():
    # idle bus after the bus-off: restart restart_ms later, error-active 128 x 11 bit times after
    def fn(bus):
        t_off = _drive_to_bus_off(bus)
        t_back = _restarted(bus)
        state = bus.state
        bus.send(msg(0x200, b"\x02"))            # it transmits again
        bus.clock.sleep(0.001)
        return t_off, t_back, state

    def rx(bus):
        return [m for m in iter(lambda: bus.recv(0.05), None) if not m.is_error_frame]

    with bus_server(faults={"corrupt": 1.0, "ids": [0x123]}) as srv:
        got, (t_off, t_back, state) = run_members(srv, (rx, {}),
                                                  (fn, {"name": "sender", "restart_ms": 5}))
    assert state == can.BusState.ACTIVE
    assert t_back == t_off + 5_000 * US + 128 * 11 * US
    assert [(m.arbitration_id, bytes(m.data)) for m in got] == [(0x200, b"\x02")]


def test_manual_restart_counts_runs_between_other_nodes_frames():
    # restart_ms 0 (the default) stays bus-off; restart_controller() at 20 ms; from 20.1 ms a
    # talker keeps the bus busy, so the sequence is counted frame by frame (each frame's
    # ACK delimiter + EOF + intermission is one run of 11)
    talk = [msg(0x300 + (i % 5), bytes([i & 0xFF, 0xA5, 0x0F])) for i in range(300)]

    def victim(bus):
        _drive_to_bus_off(bus)
        assert _restarted(bus, timeout=0.005) is None        # no automatic restart
        bus.clock.sleep(0.020 - bus.clock.now())
        t_restart = ns(bus.clock.now())
        bus.restart_controller()
        return t_restart, _restarted(bus)

    def talker(bus):
        bus.clock.sleep(0.0201)
        t0 = ns(bus.clock.now())
        for m in talk:
            bus.send(m)
        bus.clock.sleep(0.02)
        return t0

    with bus_server(faults={"corrupt": 1.0, "ids": [0x123]}) as srv:
        (t_restart, t_back), t0 = run_members(
            srv, (victim, {"name": "victim", "can_filters": [{"can_id": 0x7FF, "can_mask": 0x7FF}]}),
            (talker, {"name": "talker", "tx_queue_len": len(talk)}))
    eofs = serial_eof_times_ns(talk, start_ns=t0)
    ends = [e + 3 * US for e in eofs]                       # bus free after the intermission
    sofs = [t0] + ends[:-1]
    recessive = [(t_restart, t0)] + [(end - 11 * US, nxt) for end, nxt in zip(ends, sofs[1:])]
    assert t_back == _recovery_end(t_restart, recessive)
    assert t0 < t_back < ends[-1]                           # it finished during the talk


def test_restart_refused_unless_bus_off():
    with bus_server(faults={"bus_off": ["held"]}) as srv:
        def active(bus):
            with pytest.raises(can.CanOperationError, match="not bus-off") as exc:
                bus.restart_controller()
            return exc.value.error_code

        def held(bus):
            with pytest.raises(can.CanOperationError, match="fault") as exc:
                bus.restart_controller()
            return exc.value.error_code, bus.state

        code_active, (code_held, state) = run_members(srv, (active, {}), (held, {"name": "held"}))
    assert code_active == code_held == errno.EBUSY and state == can.BusState.ERROR
    with bus_server() as srv:
        with pytest.raises(can.CanInitializationError, match="restart_ms"):
            can.Bus(interface="can_emulator", channel=srv.config.channel,
                    socket_dir=srv.config.socket_dir, autostart=False, restart_ms=-1)


def test_latency_and_jitter_seeded():
    faults = {"latency": 0.001, "jitter": 0.0005}
    frames = FRAMES[:30]
    got, echoes, _ = run(faults, seed=9, frames=frames)
    eof = serial_eof_times_ns(frames)
    delays = [ns(m.timestamp) - e for m, e in zip(got, eof)]
    assert len(got) == 30
    assert all(1_000_000 <= d < 1_500_000 + 500_000 for d in delays)
    assert [ns(m.timestamp) for m in got] == sorted(ns(m.timestamp) for m in got)  # FIFO kept
    assert len(set(delays)) > 10                  # it does jitter
    again, _, _ = run(faults, seed=9, frames=frames)
    assert log_of(again) == log_of(got)


def test_forced_bus_off_and_restart_at_runtime():
    def victim(bus):
        first = bus.state
        with pytest.raises(can.CanOperationError, match="bus-off"):
            bus.send(msg(0x10, b"\x01"))
        bus.clock.sleep(0.01)                     # the operator restarts it meanwhile
        second = bus.state
        bus.send(msg(0x11, b"\x02"))
        bus.clock.sleep(0.001)
        return first, second

    def operator(bus):
        bus.clock.sleep(0.005)
        bus.set_faults(bus_off=[])
        return [m for m in iter(lambda: bus.recv(0.01), None)]

    with bus_server(faults={"bus_off": ["victim"]}) as srv:
        (first, second), got = run_members(srv, (victim, {"name": "victim"}), (operator, {}))
    assert first == can.BusState.ERROR and second == can.BusState.ACTIVE
    assert [(m.arbitration_id, bytes(m.data)) for m in got] == [(0x11, b"\x02")]


def test_babbling_node_starves_lower_priority_ids():
    def low(bus):
        bus.send(msg(0x100, b"low"))
        bus.clock.sleep(0.02)   # stays on the bus (leaving would drop its queued frame)

    def high(bus):
        bus.send(msg(0x010, b"high"))
        bus.clock.sleep(0.02)

    def watch(bus):
        out = []
        end = 0.02
        while bus.clock.now() < end:
            m = bus.recv(end - bus.clock.now())
            if m is not None:
                out.append(m)
        return out

    babble = {"id": 0x050, "data": "ffffffffffffffff"}
    with bus_server(faults={"babble": babble}) as srv:
        got, *_ = run_members(srv, (watch, {}), (low, {"tx_queue_len": 2}),
                              (high, {"tx_queue_len": 2}))
        stats = srv.snapshot()
    ids = [m.arbitration_id for m in got]
    assert 0x010 in ids and 0x100 not in ids      # priority above the babbler passes, below starves
    babble_bits = bits_of(msg(0x050, b"\xff" * 8))
    # back to back from t=0: one babble frame per frame time, apart from the one 0x010 frame
    assert ids.count(0x050) == pytest.approx(0.02e6 / babble_bits, abs=2)
    assert stats["per_id"]["0x050"]["load"] > 0.9


def test_babble_with_period():
    babble = {"id": 0x700, "data": "01", "period": 0.001}

    def watch(bus):
        return [ns(bus.recv(0.0105).timestamp) for _ in range(10)]

    with bus_server(faults={"babble": babble}) as srv:
        ts, = run_members(srv, (watch, {}))
    assert [b - a for a, b in zip(ts, ts[1:])] == [1_000_000] * 9


def test_bad_fault_config_is_named():
    with pytest.raises(ValueError, match="unknown fault"):
        with bus_server(faults={"lose": 0.1}):
            pass
    with pytest.raises(ValueError, match="probability"):
        with bus_server(faults={"loss": 2}):
            pass
