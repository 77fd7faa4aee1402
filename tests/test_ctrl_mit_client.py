"""m03_ctrl's MIT client and sensor reader on a recording fake bus: frames out, replies in
(matched on data[0] as TMotorCANControl does; 8- and 6-byte), position unwrapping past the
16-bit range, missed periods, faults, clamping, sensor CRC/counter errors."""
from __future__ import annotations

import copy
import can
import pytest

from can_emulator import ak_protocol as ak
from can_emulator import sensor_protocol as sp
from m03_ctrl.config import MotorSpec
from m03_ctrl.mit_client import MitClient
from m03_ctrl.sensors import SensorReader

AK = ak.MIT_RANGES["AK80-9"]
HIP = ak.MitRanges("hip", -12.5, 12.5, -50, 50, 0, 500, 0, 5, -83, 83)


class FakeBus:
    def __init__(self):
        self.sent: list[can.Message] = []

    def send(self, msg, timeout=None):
        self.sent.append(copy.deepcopy(msg))   # (a bus takes the frame's bytes as they are now)


def motors():
    return [MotorSpec("a", 1, "hip", HIP, "a"), MotorSpec("b", 2, "knee", AK, "b", ratio=3.0)]


def reply(mid, p, v, t, ranges=AK, length=8, error=0, temp=30, stamp=0.0, arb=0):
    return can.Message(arbitration_id=arb, is_extended_id=False, timestamp=stamp,
                       data=ak.pack_mit_reply(mid, p, v, t, ranges, temperature=temp, error=error,
                                              length=length))


def test_commands_are_packed_with_each_motors_ranges():
    bus = FakeBus()
    c = MitClient(bus, motors())
    c.send_command(0, ak.MitCommand(0.3, 1.0, 60.0, 2.0, 40.0))      # 40 N m: inside the hip's 83
    c.send_command(1, ak.MitCommand(-1.2, -0.5, 30.0, 1.0, 0.0))
    assert [m.arbitration_id for m in bus.sent] == [1, 2]
    a = ak.unpack_mit_command(bus.sent[0].data, HIP)
    b = ak.unpack_mit_command(bus.sent[1].data, AK)
    assert a.t_ff == pytest.approx(40.0, abs=2 * HIP.t_quantum)
    assert a.p_des == pytest.approx(0.3, abs=2 * HIP.p_quantum)
    assert b.p_des == pytest.approx(-1.2, abs=2 * AK.p_quantum) and b.kp == pytest.approx(30, abs=0.3)
    assert c.state[0].clamped == 0
    c.send_command(1, ak.MitCommand(0.0, 0.0, 0.0, 0.0, 40.0))       # 40 N m > AK80-9's 18
    assert c.state[1].clamped == 1
    assert ak.unpack_mit_command(bus.sent[-1].data, AK).t_ff == pytest.approx(18.0, abs=0.02)


def test_replies_match_on_data0_and_use_the_motors_ranges():
    c = MitClient(FakeBus(), motors())
    assert c.handle(reply(1, 0.5, 1.0, 60.0, HIP, stamp=1.5))
    assert c.handle(reply(2, -0.7, -2.0, 5.0, length=6, stamp=1.6))
    a, b = c.state
    assert a.q == pytest.approx(0.5, abs=HIP.p_quantum) and a.tau == pytest.approx(60.0, abs=0.05)
    assert (a.temperature, a.error, a.stamp) == (30, 0, 1.5)
    assert b.q == pytest.approx(-0.7, abs=AK.p_quantum) and b.temperature is None and b.error is None
    assert not c.handle(reply(3, 0, 0, 0))                  # not our motor
    assert not c.handle(reply(1, 0, 0, 0, arb=5))           # not on the reply ID
    assert c.handle(can.Message(arbitration_id=0, is_extended_id=False, data=b"\x02\x00\x00"))
    assert c.state[1].malformed == 1
    assert (a.replies, b.replies) == (1, 1)


def test_position_is_unwrapped_past_the_range():
    """The firmware keeps the low 16 bits: 12.6 rad arrives as about -12.4 rad."""
    c = MitClient(FakeBus(), motors())
    truth = [12.0, 12.3, 12.49, 12.7, 13.5, 14.0, 12.2, 11.0, 4.0, -4.0, -11.0, -12.4, -12.6,
             -13.0, -14.5, -12.0]
    got = []
    for q in truth:
        c.handle(reply(2, q, 0, 0))
        got.append(c.state[1].q)
    assert got == pytest.approx(truth, abs=2 * AK.p_quantum)


def test_missed_periods_and_their_longest_run():
    c = MitClient(FakeBus(), motors())
    pattern = [True, False, False, False, True, False, True]     # motor b answers these periods
    for answered in pattern:
        for i in range(2):
            c.send_command(i, ak.MitCommand(0, 0, 0, 0, 0))
        c.handle(reply(1, 0, 0, 0, HIP))
        if answered:
            c.handle(reply(2, 0, 0, 0))
        c.end_period()
    a, b = c.state
    assert (a.missed, a.max_missed_run) == (0, 0)
    assert (b.missed, b.max_missed_run, b.missed_run) == (4, 3, 0)
    c.end_period()                                  # nothing commanded: nothing missed
    assert b.missed == 4


def test_a_fault_is_reported_once_with_its_code():
    c = MitClient(FakeBus(), motors())
    c.handle(reply(2, 0, 0, 0))
    assert c.take_new_faults() == []
    c.handle(reply(2, 0, 0, 0, error=ak.MitError.OVER_CURRENT))
    c.handle(reply(2, 0, 0, 0, error=ak.MitError.OVER_CURRENT))
    assert c.take_new_faults() == [1] and c.take_new_faults() == []
    assert c.state[1].faulted and c.state[1].faults == 1 and c.state[1].fault_code == 2


class FakeClock:
    def __init__(self):
        self.t = 0.0

    def now(self):
        return self.t

    def sleep(self, s):
        self.t += s


def test_enter_retries_and_names_the_silent_motor():
    bus = FakeBus()
    c = MitClient(bus, motors())
    answered = []

    def drain():                    # motor 1 answers every frame to it from its 5th frame on
        to1 = [m for m in bus.sent if m.arbitration_id == 1]
        while len(answered) < len(to1):
            answered.append(1)
            if len(to1) >= 5:
                c.handle(reply(1, 0.1, 0, 0, HIP))
    clock = FakeClock()
    silent = c.enter(clock, drain, retries=5, interval=0.02, hold=[(60.0, 2.0), (30.0, 1.0)])
    assert silent == [1]
    fc_to = [m.arbitration_id for m in bus.sent if bytes(m.data) == ak.ENTER_MOTOR_MODE]
    assert fc_to.count(1) == 3 and fc_to.count(2) == 5
    # motor 1: limp, FC (unanswered) twice; then limp (answered), hold at the replied position, FC
    to1 = [bytes(m.data) for m in bus.sent if m.arbitration_id == 1]
    assert len(to1) == 7 and to1[-1] == ak.ENTER_MOTOR_MODE
    hold = ak.unpack_mit_command(to1[-2], HIP)
    assert hold.p_des == pytest.approx(0.1, abs=2 * HIP.p_quantum)
    assert (round(hold.kp), round(hold.kd, 1)) == (60, 2.0)
    # every other command before an FC is limp (zero gains): a firmware that applies its last
    # command on entering motor mode applies nothing stale
    limp = [d for d in to1[:-2] if d != ak.ENTER_MOTOR_MODE]
    limp += [bytes(m.data) for m in bus.sent if m.arbitration_id == 2
             and bytes(m.data) != ak.ENTER_MOTOR_MODE]
    assert len(limp) == 3 + 5
    assert all(ak.unpack_mit_command(d, AK).kp == 0 and ak.unpack_mit_command(d, AK).kd == 0
               for d in limp)
    # motor 2 never answers: each attempt waits the interval after the limp command and after
    # FC (polling every 1 ms), 5 attempts
    assert clock.t == pytest.approx(5 * 2 * 0.02)
    c.exit_all()
    assert [bytes(m.data) for m in bus.sent[-2:]] == [ak.EXIT_MOTOR_MODE] * 2


def test_sensor_reader_counts_crc_and_counter_errors():
    r = SensorReader({"knee_l": (0x110, "knee_l")}, (sp.IMU_ORIENTATION_ID, sp.IMU_ACCEL_ID))

    def enc(angle, counter, corrupt=False):
        d = bytearray(sp.pack_encoder(0x110, angle, counter))
        if corrupt:
            d[0] ^= 0x01
        return can.Message(arbitration_id=0x110, is_extended_id=False, data=bytes(d), timestamp=1.0)
    assert r.handle(enc(-0.5, 10))
    assert r.encoder["knee_l"] == pytest.approx(-0.5, abs=sp.ENCODER_COUNT)
    r.handle(enc(-0.4, 11))
    r.handle(enc(-0.3, 11))                       # repeated counter
    r.handle(enc(-0.2, 15))                       # 12, 13, 14 missing
    r.handle(enc(0.9, 16, corrupt=True))          # bad CRC: dropped
    assert r.encoder["knee_l"] == pytest.approx(-0.2, abs=sp.ENCODER_COUNT)
    r.handle(can.Message(arbitration_id=sp.IMU_ORIENTATION_ID, is_extended_id=False,
                         data=sp.pack_imu_orientation(0.05, -0.2, 0)))
    r.handle(can.Message(arbitration_id=sp.IMU_ACCEL_ID, is_extended_id=False, data=b"\x00"))
    assert r.imu["pitch"] == pytest.approx(0.05) and r.imu["pitch_rate"] == pytest.approx(-0.2)
    assert r.as_dict() == {"frames": 6, "crc_errors": 1, "counter_gaps": 3, "repeats": 1,
                           "malformed": 1}
    assert not r.handle(can.Message(arbitration_id=0x200, is_extended_id=False, data=b"\x00"))


class QueueBus:
    """A bus with a transmit queue of ``limit`` frames that empties by ``per_ms`` frames per
    millisecond of its clock (ENOBUFS when full, as SocketCAN and the emulator raise), and
    motors that answer every command and FC/FD they are sent."""

    def __init__(self, clock, client_ref, limit=10, per_ms=8):
        self.clock, self.client_ref, self.limit, self.per_ms = clock, client_ref, limit, per_ms
        self.queue: list = []
        self.sent: list = []
        self.refused = 0
        self._t = 0.0

    def send(self, msg, timeout=None):
        self.carry()
        if len(self.queue) >= self.limit:
            self.refused += 1
            raise can.CanOperationError("Failed to transmit: [Errno 105] No buffer space available",
                                        error_code=105)
        self.queue.append(copy.deepcopy(msg))   # (a bus takes the frame's bytes as they are now)

    def carry(self):
        n = int(round((self.clock.t - self._t) * 1000 * self.per_ms))
        if n:
            self._t = self.clock.t
            for msg in self.queue[:n]:
                self.sent.append(msg)
                self.client_ref[0].handle(reply(msg.arbitration_id, 0.1, 0, 0, AK))
            del self.queue[:n]


def test_a_full_transmit_queue_is_waited_out_at_start_up_and_fd():
    """Entering motor mode sends limp, hold and FC to six motors (12 frames at once after the
    first replies), more than a CAN interface's default transmit queue of 10: the client waits
    on the bus clock for room instead of losing frames (send_errors stays 0, every motor gets
    its FC in the first attempt); FD to all likewise. Without pacing the same burst loses
    frames (counted)."""
    import errno
    assert errno.ENOBUFS == 105
    six = [MotorSpec(f"m{i}", i, "knee", AK, f"j{i}", ratio=3.0) for i in range(1, 7)]
    clock, ref = FakeClock(), [None]
    bus = QueueBus(clock, ref)
    c = ref[0] = MitClient(bus, six)
    silent = c.enter(clock, bus.carry, retries=3, interval=0.02, hold=[(30.0, 1.0)] * 6)
    assert silent == [] and c.send_errors == 0 and bus.refused > 0     # it was full, and waited
    fc_to = [m.arbitration_id for m in bus.sent + bus.queue if bytes(m.data) == ak.ENTER_MOTOR_MODE]
    assert fc_to == [1, 2, 3, 4, 5, 6]                                  # one attempt each
    clock.sleep(0.01)
    bus.carry()
    bus.queue[:] = [can.Message(arbitration_id=9, data=b"")] * 8       # someone filled it
    c.exit_all(lambda: (clock.sleep(0.001), bus.carry()))
    clock.sleep(0.01)
    bus.carry()
    assert c.send_errors == 0
    assert [m.arbitration_id for m in bus.sent if bytes(m.data) == ak.EXIT_MOTOR_MODE] == [1, 2, 3, 4, 5, 6]
    bus.queue[:] = [can.Message(arbitration_id=9, data=b"")] * 8
    c.exit_all()                                                        # no pacing: 4 lost
    assert c.send_errors == 4
