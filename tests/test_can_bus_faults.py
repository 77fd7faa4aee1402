"""Faults on request, seeded: each observable as specified and reproducible by seed."""
from __future__ import annotations

import can
import pytest

from can_bus_helpers import bits_of, bus_server, msg, ns, run_members, serial_eof_times_ns
from can_emulator.can_frame import CAN_ERR_BUSOFF, CAN_ERR_CRTL, CAN_ERR_PROT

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
    assert stats["lost"] == lost
    assert len(echoes) == N                      # the sender saw every frame go out
    again, _, _ = run({"loss": 0.3}, seed=3)
    other, _, _ = run({"loss": 0.3}, seed=4)
    assert log_of(again) == log_of(got)
    assert log_of(other) != log_of(got)


def test_loss_restricted_to_ids():
    got, _, stats = run({"loss": 1.0, "ids": [0x100]})
    assert all(m.arbitration_id != 0x100 for m in got)
    assert len(got) == N - sum(1 for m in FRAMES if m.arbitration_id == 0x100) == N - stats["lost"]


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
