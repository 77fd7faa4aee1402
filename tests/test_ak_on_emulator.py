"""The AK80-9 nodes on the project's bus (can_emulator interface) in lockstep virtual time:
reply timing from exact frame lengths, replies competing in arbitration, the bus-limited loop
rate of 6 motors, and determinism. Frame lengths come from can_emulator.frame_timing, which the
bus engineer checked against can-utils' canframelen (the facts file's 125-bit vectors are
re-checked here)."""
from __future__ import annotations

import importlib.metadata
import uuid

import can
import pytest
from ak_harness import private_socket_dir

from can_emulator import ak_protocol as ak
from can_emulator import sensor_nodes as sn
from can_emulator.ak_node import AkNode, AkNodeConfig
from can_emulator.node_runner import NodeRunner
from can_emulator.tiny_plant import TinyPlant

if not any(ep.name == "can_emulator" for ep in importlib.metadata.entry_points(group="can.interface")):
    pytest.skip("the can_emulator python-can interface is not installed", allow_module_level=True)

from can_emulator.frame_timing import frame_bits  # noqa: E402

US = 1e-6                      # one bit time at 1 Mbit/s
INTERMISSION = 3               # bits after EOF before the next SOF; timestamps are EOF times


def bits(msg_or_id, data=None):
    if data is None:
        return frame_bits(msg_or_id.arbitration_id, bytes(msg_or_id.data),
                          is_extended_id=msg_or_id.is_extended_id)
    return frame_bits(msg_or_id, data)


class Lockstep:
    """A lockstep channel with the nodes in a runner thread and a client bus in the test."""

    def __init__(self, nodes, **client_kw):
        kw = dict(interface="can_emulator", channel=f"ak-{uuid.uuid4().hex[:8]}", clock="lockstep",
                  start_members=2, socket_dir=private_socket_dir(), idle_exit=1.0)
        self.node_bus = can.Bus(name="ak-nodes", **kw)
        self.client = can.Bus(name="client", **kw, **client_kw)
        self.runner = NodeRunner(self.node_bus, nodes).start()

    def send(self, arb, data, ext=False):
        self.client.send(can.Message(arbitration_id=arb, data=data, is_extended_id=ext))

    def recv(self, n, timeout=0.1):
        out = []
        while len(out) < n:
            m = self.client.recv(timeout)
            if m is None:
                break
            out.append(m)
        return out

    def close(self):
        self.client.shutdown()          # the runner alone waits now, so virtual time moves on
        self.runner.stop()
        self.node_bus.shutdown_server()
        self.node_bus.shutdown()


def test_facts_file_frame_lengths():
    assert frame_bits(1, bytes.fromhex("8000800000000800")) == 125
    assert frame_bits(0, bytes.fromhex("0180008008001900")) == 125
    assert frame_bits(0, bytes.fromhex("018000800800")) == 106


@pytest.mark.parametrize("latency_us", [0, 300])
def test_replies_compete_in_arbitration_with_exact_timing(latency_us):
    """Two commands queued at t = 0. Without processing latency motor 1's reply (ID 0) is queued
    at the command's EOF and wins arbitration against the second command (ID 2); with 300 us
    the second command goes first and the reply waits for its latency."""
    L = latency_us * US
    nodes = [AkNode(AkNodeConfig(motor_id=i, processing_latency=L), TinyPlant()) for i in (1, 2)]
    bus = Lockstep(nodes)
    try:
        c1, c2 = ak.ENTER_MOTOR_MODE, ak.ENTER_MOTOR_MODE
        t0 = bus.client.clock.now()
        bus.send(1, c1)
        bus.send(2, c2)
        r = bus.recv(2)
        assert [m.data[0] for m in r] == [1, 2]
        B1, B2, R1, R2 = bits(1, c1), bits(2, c2), bits(r[0]), bits(r[1])
        if latency_us == 0:
            # cmd1 | reply1 | cmd2 | reply2, back to back
            assert r[0].timestamp - t0 == pytest.approx((B1 + R1 - INTERMISSION) * US, abs=1e-9)
            assert r[1].timestamp - t0 == pytest.approx((B1 + R1 + B2 + R2 - INTERMISSION) * US, abs=1e-9)
        else:
            # cmd1 | cmd2 | (latency) reply1 | reply2
            q1 = (B1 - INTERMISSION) * US + L                  # reply1 queued
            assert q1 > (B1 + B2) * US                         # bus already free then
            assert r[0].timestamp - t0 == pytest.approx(q1 + (R1 - INTERMISSION) * US, abs=1e-9)
            q2 = (B1 + B2 - INTERMISSION) * US + L
            start2 = max(q2, q1 + R1 * US)
            assert r[1].timestamp - t0 == pytest.approx(start2 + (R2 - INTERMISSION) * US, abs=1e-9)
    finally:
        bus.close()


def test_six_motor_cycle_takes_exactly_the_sum_of_frame_lengths():
    """6 motors polled as fast as the bus allows: one cycle = sum of command + reply bits, so the
    highest loop rate is 1e6 / sum (617-751 Hz by the facts file)."""
    nodes = [AkNode(AkNodeConfig(motor_id=i, watchdog_timeout=None), TinyPlant()) for i in range(1, 7)]
    bus = Lockstep(nodes)
    try:
        for i in range(1, 7):
            bus.send(i, ak.ENTER_MOTOR_MODE)
        bus.recv(6)
        rates = []
        for cycle in range(5):
            t0 = bus.client.clock.now()
            cmds = [ak.pack_mit_command(0.1 * i, 0.0, 20.0, 0.5, 0.1 * cycle) for i in range(1, 7)]
            for i, data in enumerate(cmds, 1):
                bus.send(i, data)
            replies = bus.recv(6)
            assert sorted(m.data[0] for m in replies) == [1, 2, 3, 4, 5, 6]
            total = sum(bits(i, d) for i, d in enumerate(cmds, 1)) + sum(bits(m) for m in replies)
            # t0 is the previous reply's EOF: the bus is free 3 bits later, and this cycle's last
            # reply ends 3 bits before its frame's end, so EOF to EOF is exactly the sum
            assert replies[-1].timestamp - t0 == pytest.approx(total * US, abs=1e-9)
            rates.append(1.0 / (total * US))
        assert all(617 <= r <= 751 for r in rates), rates
    finally:
        bus.close()


@pytest.mark.parametrize("rate_hz", [500, 900])
def test_faster_controller_sees_queueing_and_late_replies_as_modelled(rate_hz):
    """6 AK80-9 nodes, a controller sending 6 commands every 1/rate s whatever came back. The
    model, from frame lengths alone: the bus carries command, reply, command, reply, ... (a
    reply, ID 0, is queued at its command's end of frame and wins the next arbitration); each
    command starts at the later of its tick and the bus being free. Below the bus limit
    (694 Hz for these frames) every reply ends one command + reply after its tick; above it
    the backlog grows by (cycle bits - period) every cycle, and every reply is exactly that
    late."""
    nodes = [AkNode(AkNodeConfig(motor_id=i), TinyPlant()) for i in range(1, 7)]
    bus = Lockstep(nodes, tx_queue_len=64)
    period, cycles = 1.0 / rate_hz, 16
    try:
        for i in range(1, 7):
            bus.send(i, ak.ENTER_MOTOR_MODE)
        bus.recv(6)
        bus.client.clock.sleep(0.001)                 # an idle bus to start from
        t0 = bus.client.clock.now()
        sent, replies = [], []
        for k in range(cycles):
            tick = t0 + k * period
            while (left := tick - bus.client.clock.now()) > 1e-12:
                m = bus.client.recv(left)
                if m is not None:
                    replies.append(m)
            for i in range(1, 7):
                data = ak.pack_mit_command(0.05 * i, 0.0, 20.0, 0.5, 0.01 * k)
                bus.send(i, data)
                sent.append((tick, i, data))
        while (m := bus.client.recv(0.01)) is not None:
            replies.append(m)
    finally:
        bus.close()
    assert len(replies) == len(sent) == 6 * cycles
    # replies come back in command order (one FIFO of commands, each answered before the next)
    assert [m.data[0] for m in replies] == [i for _, i, _ in sent]
    bus_free, model_eof = 0.0, []
    for (tick, i, data), rep in zip(sent, replies):
        sof = max(bus_free, tick)
        bus_free = sof + bits(i, data) * US
        model_eof.append(bus_free + (bits(rep) - INTERMISSION) * US)
        bus_free += bits(rep) * US
    assert [m.timestamp for m in replies] == pytest.approx(model_eof, abs=1e-9)
    # each cycle's bus time: its 6 commands and 6 replies (stuff bits differ cycle to cycle)
    cycle_s = [sum(bits(i, d) for _, i, d in sent[6 * k:6 * k + 6]) * US
               + sum(bits(m) for m in replies[6 * k:6 * k + 6]) * US for k in range(cycles)]
    lateness = [m.timestamp - tick for m, (tick, _, _) in zip(replies, sent)]
    if period > max(cycle_s):
        assert max(lateness) < max(cycle_s)             # never more than one cycle of traffic
    else:
        # saturated from the first cycle: the last reply of cycle k is late by its own cycle
        # plus the backlog sum(cycle_j - period, j < k) (EOF vs end of intermission: -3 bits)
        for k in range(cycles):
            backlog = sum(c - period for c in cycle_s[:k])
            assert lateness[6 * k + 5] == pytest.approx(backlog + cycle_s[k] - INTERMISSION * US,
                                                        abs=1e-9)
        assert lateness[-1] > 10 * (min(cycle_s) - period)   # and it keeps growing


def _scripted_run():
    plants = [TinyPlant() for _ in range(6)]
    nodes = [AkNode(AkNodeConfig(motor_id=i + 1, processing_latency=50e-6), p)
             for i, p in enumerate(plants)]
    nodes.append(sn.JointEncoderNode("knee_l", lambda t, p=plants[1]: p.q / 3.0, period=0.002))
    nodes.append(sn.ImuNode(lambda t: (0.0, 0.0, 0.0, 9.81), period=0.002))
    bus = Lockstep(nodes)
    log = []
    try:
        for i in range(1, 7):
            bus.send(i, ak.ENTER_MOTOR_MODE)
        bus.client.clock.sleep(0.002)
        for k in range(60):
            for i in range(1, 7):
                bus.send(i, ak.pack_mit_command(0.3 * i, 0, 30, 1, 0))
            bus.client.clock.sleep(0.002)
            while True:
                m = bus.client.recv(0)
                if m is None:
                    break
                log.append((round(m.timestamp * 1e9), m.arbitration_id, bytes(m.data)))
    finally:
        bus.close()     # (after this the runner runs on alone: plant states are not compared)
    return log


def test_lockstep_runs_are_identical():
    """'Lockstep determinism: the same scripted traffic twice gives identical logs.'"""
    log1 = _scripted_run()
    log2 = _scripted_run()
    assert len(log1) > 500
    assert log1 == log2
    ids = {a for _, a, _ in log1}
    assert {0, sn.ENCODER_IDS["knee_l"], sn.IMU_ORIENTATION_ID, sn.IMU_ACCEL_ID} <= ids
    last = {d[0]: ak.unpack_mit_reply(d) for _, a, d in log1 if a == 0}
    assert last[6].position == pytest.approx(1.8, abs=0.06)  # 0.12 s in: nearly at the target
    knee = [sn.unpack_sensor(a, d) for _, a, d in log1 if a == sn.ENCODER_IDS["knee_l"]]
    assert knee[-1].values["angle"] == pytest.approx(0.6 / 3.0, abs=0.02)


def test_servo_status_frames_on_the_bus_clock():
    """Servo status every 10 ms: on the lockstep bus each frame ends exactly its bit length after
    the scheduled send time (the bus is otherwise idle)."""
    node = AkNode(AkNodeConfig(motor_id=4, mode="servo", servo_status_period=0.01,
                               servo_watchdog_timeout=None), TinyPlant())
    bus = Lockstep([node])
    try:
        arb, data = ak.pack_servo_command(ak.ServoMode.RPM, 4, 2000)
        bus.send(arb, data, ext=True)
        frames = bus.recv(20, timeout=0.05)
    finally:
        bus.close()
    assert len(frames) == 20 and all(m.arbitration_id == 0x2904 and m.is_extended_id for m in frames)
    starts = [m.timestamp - (bits(m) - INTERMISSION) * US for m in frames]
    gaps = [b - a for a, b in zip(starts, starts[1:])]
    assert gaps == pytest.approx([0.01] * 19, abs=1e-9)
    speeds = [ak.unpack_servo_status(m.arbitration_id, m.data).speed_erpm for m in frames]
    assert speeds[-1] == pytest.approx(2000, abs=30)        # the speed loop reached the command


def test_zeroing_pause_and_watchdog_on_the_lockstep_bus():
    """The firmware timers in bus time: after FE the next reply ends exactly zero_pause + its
    length after the FE frame's end; after 30 ms without frames (watchdog 25 ms) the motor's
    torque reads zero."""
    node = AkNode(AkNodeConfig(motor_id=1, zero_pause=0.7), TinyPlant(load_torque=-3.0))
    bus = Lockstep([node])
    try:
        bus.send(1, ak.ENTER_MOTOR_MODE)
        bus.recv(1)
        bus.send(1, ak.SET_ZERO)
        t_fe_start = bus.client.clock.now() + INTERMISSION * US    # bus free after the last EOF
        (rep,) = bus.recv(1, timeout=2.0)
        t_fe_eof = t_fe_start + (bits(1, ak.SET_ZERO) - INTERMISSION) * US
        assert rep.timestamp - t_fe_eof == pytest.approx(0.7 + (bits(rep) - INTERMISSION) * US, abs=1e-9)
        assert abs(ak.unpack_mit_reply(rep.data).position) <= ak.mit_ranges("AK80-9").p_quantum
        bus.send(1, ak.pack_mit_command(0, 0, 0, 0, 3.0))             # hold against the load
        bus.recv(1)
        bus.client.clock.sleep(0.005)                                  # the t_ff filter settles
        bus.send(1, ak.pack_mit_command(0, 0, 0, 0, 3.0))
        assert ak.unpack_mit_reply(bus.recv(1)[0].data).torque == pytest.approx(3.0, abs=0.01)
        bus.client.clock.sleep(0.030)
        bus.send(1, ak.ENTER_MOTOR_MODE)                               # probe: does not set gains
        assert ak.unpack_mit_reply(bus.recv(1)[0].data).torque == pytest.approx(0.0, abs=0.01)
        assert node.stats.watchdog_trips == 1
    finally:
        bus.close()
