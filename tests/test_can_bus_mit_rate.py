"""Six MIT-style request/reply pairs: the loop rate the bus sustains and what a faster controller sees.

The responders are tiny scripted nodes (reply on ID 0 with data[0] = motor ID, as the AK80-9
firmware does). The expected numbers are computed here from frame lengths alone (checked against
can-utils), independently of the server's scheduler: the bus carries at most one command + reply
per motor per cycle, so the highest loop rate is 1e6 / sum(command + reply bits) at 1 Mbit/s, and
a controller that asks for more sees every reply later by exactly the backlog it built up.
"""
from __future__ import annotations

import threading

import can
import pytest

from can_bus_helpers import bits_of, bus_server, msg, ns, run_members

MOTORS = range(1, 7)


def command(motor: int, cycle: int) -> can.Message:
    p = (32768 + 97 * cycle + 13 * motor) & 0xFFFF  # varying payloads: stuffing differs per frame
    return msg(motor, bytes([p >> 8, p & 0xFF, 0x80, 0x00, 0x00, 0x00, 0x08, 0x00]))


def reply(motor: int, cmd: can.Message) -> can.Message:
    d = bytes(cmd.data)
    return msg(0, bytes([motor, d[0], d[1], 0x80, 0x08, 0x00, 0x19, 0x00]))


def responder(motor: int, stop: threading.Event, latency: float = 0.0):
    def fn(bus):
        while not stop.is_set():
            m = bus.recv(0.05)
            if m is None or m.is_error_frame:
                continue
            if latency:
                bus.clock.sleep(latency)
            bus.send(reply(motor, m))
    return fn, {"can_filters": [{"can_id": motor, "can_mask": 0x7FF, "extended": False}],
                "name": f"motor{motor}"}


def cycle_bits(cycle: int) -> int:
    return sum(bits_of(command(j, cycle)) + bits_of(reply(j, command(j, cycle))) for j in MOTORS)


def test_closed_loop_rate_equals_bus_capacity():
    cycles = 20
    stop = threading.Event()

    def controller(bus):
        starts = []
        for k in range(cycles):
            starts.append(ns(bus.clock.now()))
            for j in MOTORS:
                bus.send(command(j, k))
            got = 0
            while got < 6:
                m = bus.recv(0.1)
                assert m is not None, "reply missing"
                got += 1
        stop.set()
        return starts, ns(bus.clock.now())

    filt = {"can_filters": [{"can_id": 0, "can_mask": 0x7FF, "extended": False}]}
    with bus_server() as srv:
        (starts, end), *_ = run_members(srv, (controller, filt),
                                        *[responder(j, stop) for j in MOTORS])
    periods = [b - a for a, b in zip(starts, starts[1:])]
    # cycle k starts at the end of frame of cycle k-1's last reply, 3 bits (intermission) before
    # the bus is free; cycle 0 started at t=0 on an idle bus, so its period is 3 bits shorter.
    expected = [cycle_bits(k) * 1000 for k in range(cycles - 1)]
    expected[0] -= 3 * 1000
    assert periods == expected
    sustained = (cycles - 2) / ((starts[-1] - starts[1]) * 1e-9)
    mean_bits = sum(cycle_bits(k) for k in range(1, cycles - 1)) / (cycles - 2)
    assert sustained == pytest.approx(1e6 / mean_bits, rel=1e-12)
    # the facts file's range for 6 motors: 617..751 Hz
    assert 617 <= 1e6 / cycle_bits(0) <= 751


def _open_loop(period_ns: int, cycles: int, tx_queue_len: int):
    """Controller sends 6 commands every ``period_ns`` regardless of replies."""
    stop = threading.Event()

    def controller(bus):
        replies, refused = [], []
        for k in range(cycles):
            tick = k * period_ns
            while ns(bus.clock.now()) < tick:
                m = bus.recv((tick - ns(bus.clock.now())) * 1e-9)
                if m is not None:
                    replies.append((m.data[0], m.data[1] << 8 | m.data[2], ns(m.timestamp)))
            for j in MOTORS:
                try:
                    bus.send(command(j, k))
                except can.CanOperationError:
                    refused.append((k, j))
        while True:
            m = bus.recv(0.01)
            if m is None:
                break
            replies.append((m.data[0], m.data[1] << 8 | m.data[2], ns(m.timestamp)))
        stop.set()
        return replies, refused

    filt = {"can_filters": [{"can_id": 0, "can_mask": 0x7FF, "extended": False}],
            "tx_queue_len": tx_queue_len}
    with bus_server() as srv:
        (replies, refused), *_ = run_members(srv, (controller, filt),
                                             *[responder(j, stop) for j in MOTORS])
        stats = srv.snapshot()
    return replies, refused, stats


def _model(period_ns: int, cycles: int, tx_queue_len: int):
    """Reference schedule. Frames go strictly command, reply, command, reply, ...: a reply (ID 0)
    is queued at its command's end of frame and wins the next arbitration, and the controller's
    queue is FIFO, so each accepted command starts at the later of bus-free and its tick, and its
    whole schedule is known when it is accepted. A send is refused when ``tx_queue_len`` accepted
    commands have not reached their end of frame yet."""
    bus_free = 0
    cmd_eof: list[int] = []
    reply_eof, refused = {}, []
    for k in range(cycles):
        tick = k * period_ns
        for j in MOTORS:
            if sum(1 for e in cmd_eof if e > tick) >= tx_queue_len:
                refused.append((k, j))
                continue
            c = command(j, k)
            r = reply(j, c)
            sof = max(bus_free, tick)
            cmd_eof.append(sof + (bits_of(c) - 3) * 1000)
            bus_free = sof + bits_of(c) * 1000
            reply_eof[(j, bytes(c.data[:2]))] = bus_free + (bits_of(r) - 3) * 1000
            bus_free += bits_of(r) * 1000
    return reply_eof, refused


@pytest.mark.parametrize("rate_hz, tx_queue_len", [(500, 10), (900, 64), (900, 10)])
def test_open_loop_controller_sees_model_latencies(rate_hz, tx_queue_len):
    period_ns = round(1e9 / rate_hz)
    cycles = 25
    replies, refused, stats = _open_loop(period_ns, cycles, tx_queue_len)
    model_eof, model_refused = _model(period_ns, cycles, tx_queue_len)
    assert refused == model_refused
    got = {(j, bytes([p >> 8, p & 0xFF])): t for j, p, t in replies}
    assert got == model_eof
    capacity_hz = 1e6 / cycle_bits(0)
    lat = stats["per_id"]["0x001"]["latency_s"]
    if rate_hz < capacity_hz:
        assert not refused
        assert lat["max"] < 1e-3            # a command waits at most one cycle of traffic
    else:
        # saturated: the backlog grows by (cycle time - period) every cycle until the queue is full
        growth = cycle_bits(0) * 1e-6 - period_ns * 1e-9
        last_eof = max(model_eof.values()) * 1e-9
        assert stats["busy_s"] / last_eof > 0.95   # never idle once the backlog exists
        if tx_queue_len == 64:
            assert not refused
            assert lat["max"] - lat["min"] > 0.9 * (cycles - 2) * growth
        else:
            assert refused  # the controller is told (ENOBUFS), nothing is dropped silently
        assert stats["dropped_total"] == 0


def test_closed_loop_rate_with_ak80_9_nodes():
    """The same capacity check with the real emulated AK80-9 firmware (engineer aknode's nodes,
    all six served by one member through NodeRunner): replies are whatever the firmware sends."""
    from can_emulator.ak_node import AkNode, AkNodeConfig
    from can_emulator.node_runner import NodeRunner
    from can_emulator.tiny_plant import TinyPlant

    cycles = 12
    stop = threading.Event()
    enter = bytes.fromhex("FFFFFFFFFFFFFFFC")

    def nodes(bus):
        runner = NodeRunner(bus, [AkNode(AkNodeConfig(motor_id=j), TinyPlant()) for j in MOTORS])
        while not stop.is_set():
            runner.step()

    def controller(bus):
        for j in MOTORS:                       # enter motor mode, one reply each
            bus.send(msg(j, enter))
        entered = [bus.recv(0.1) for _ in MOTORS]  # one MIT reply (ID 0, data[0] = motor) each
        assert all(r is not None and r.arbitration_id == 0 for r in entered), entered
        assert sorted(r.data[0] for r in entered) == list(MOTORS)
        starts, frames = [], []
        for k in range(cycles):
            starts.append(ns(bus.clock.now()))
            cmds = [command(j, k) for j in MOTORS]
            for c in cmds:
                bus.send(c)
            replies = [bus.recv(0.1) for _ in MOTORS]
            assert all(r is not None and r.arbitration_id == 0 for r in replies)
            assert sorted(r.data[0] for r in replies) == list(MOTORS)
            frames.append(cmds + replies)
        stop.set()
        return starts, frames

    filt = {"can_filters": [{"can_id": 0, "can_mask": 0x7FF, "extended": False}],
            "name": "controller"}
    with bus_server() as srv:
        (starts, frames), _ = run_members(srv, (controller, filt), (nodes, {"name": "ak-nodes"}))
    periods = [b - a for a, b in zip(starts, starts[1:])]
    sums = [sum(bits_of(f) for f in fr) * 1000 for fr in frames]
    # every cycle starts at the EOF of the previous cycle's last reply (as cycle 0 starts at
    # the EOF of the last enter-mode reply), so each lasts exactly its frames' bit times
    assert periods == sums[:-1]
    assert 617 <= 1e9 / (sum(periods) / len(periods)) <= 751
