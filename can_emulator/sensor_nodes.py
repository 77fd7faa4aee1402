"""Sensor nodes of M03: absolute joint encoders (knee, ankle, per leg) and a torso IMU.

The frames are ours (no standard exists for them); they are described in ``m03.dbc`` and packed
and unpacked here with the standard library only, so a controller can import this module
with python-can alone.
All sensor frames are standard 11-bit IDs, little-endian (Intel) integers, with a rolling
8-bit counter and a CRC-8/SAE-J1850 (poly 0x1D, init 0xFF, xor-out 0xFF, check("123456789") =
0x4B) over the two ID bytes (little-endian) and the payload before it, so a controller can detect
stale, repeated or mis-addressed data end to end. IDs 0x110.. are below the motors' priority
(motor IDs 1..6, replies on 0), so sensors never delay a motor frame in arbitration.

JOINT_ENCODER (0x110 knee_l, 0x111 ankle_l, 0x112 knee_r, 0x113 ankle_r), DLC 4
    int16 angle in counts of 2 pi / 2^14 rad (a 14-bit absolute magnetic encoder, 0.022 deg),
          wrapped to [-pi, pi) (an absolute single-turn sensor), | uint8 counter | uint8 crc
IMU_ORIENTATION (0x120), DLC 6: int16 pitch 1e-4 rad (+-3.28 rad) | int16 pitch rate 1e-3 rad/s
    (+-32.8 rad/s, a +-2000 deg/s gyro range) | uint8 counter | uint8 crc
IMU_ACCEL (0x121), DLC 6: int16 ax 0.01 m/s^2 | int16 az 0.01 m/s^2 (+-327 m/s^2, 33 g)
    | uint8 counter | uint8 crc
Values past a field's range saturate at its limit. Default rate 500 Hz (``period`` 0.002 s).
"""
from __future__ import annotations

import math
import struct
from dataclasses import dataclass
from typing import Callable

import can

ENCODER_IDS = {"knee_l": 0x110, "ankle_l": 0x111, "knee_r": 0x112, "ankle_r": 0x113}
IMU_ORIENTATION_ID = 0x120
IMU_ACCEL_ID = 0x121

ENCODER_BITS = 14
ENCODER_COUNT = 2 * math.pi / (1 << ENCODER_BITS)      # rad per count
PITCH_SCALE, RATE_SCALE, ACCEL_SCALE = 1e-4, 1e-3, 1e-2


def crc8_sae_j1850(data: bytes) -> int:
    """CRC-8/SAE-J1850: poly 0x1D, init 0xFF, no reflection, xor-out 0xFF."""
    crc = 0xFF
    for b in data:
        crc ^= b
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1D) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
    return crc ^ 0xFF


def _crc(can_id: int, body: bytes) -> int:
    return crc8_sae_j1850(struct.pack("<H", can_id) + body)


def _i16(x: float, scale: float) -> int:
    return min(max(int(round(x / scale)), -32768), 32767)


def pack_encoder(can_id: int, angle: float, counter: int) -> bytes:
    """4 data bytes for an encoder reading (rad; wrapped to [-pi, pi), quantised to 14 bits)."""
    wrapped = (angle + math.pi) % (2 * math.pi) - math.pi
    counts = int(round(wrapped / ENCODER_COUNT))
    if counts >= 1 << (ENCODER_BITS - 1):
        counts -= 1 << ENCODER_BITS
    body = struct.pack("<hB", counts, counter & 0xFF)
    return body + bytes((_crc(can_id, body),))


def _pack_pair(can_id: int, a: float, b: float, scale_a: float, scale_b: float, counter: int) -> bytes:
    body = struct.pack("<hhB", _i16(a, scale_a), _i16(b, scale_b), counter & 0xFF)
    return body + bytes((_crc(can_id, body),))


def pack_imu_orientation(pitch: float, pitch_rate: float, counter: int) -> bytes:
    return _pack_pair(IMU_ORIENTATION_ID, pitch, pitch_rate, PITCH_SCALE, RATE_SCALE, counter)


def pack_imu_accel(ax: float, az: float, counter: int) -> bytes:
    return _pack_pair(IMU_ACCEL_ID, ax, az, ACCEL_SCALE, ACCEL_SCALE, counter)


@dataclass(frozen=True)
class SensorReading:
    """A decoded sensor frame: ``name`` (e.g. ``knee_l``, ``imu_orientation``), values in SI
    (``angle``; or ``pitch``, ``pitch_rate``; or ``ax``, ``az``), the counter and whether the CRC held."""
    name: str
    values: dict
    counter: int
    crc_ok: bool


_NAMES = {v: k for k, v in ENCODER_IDS.items()}


def unpack_sensor(can_id: int, data: bytes) -> SensorReading:
    """Decode any sensor frame; ValueError for a foreign ID or a wrong length."""
    d = bytes(data)
    if can_id in _NAMES:
        if len(d) != 4:
            raise ValueError(f"encoder frame 0x{can_id:x} needs 4 bytes, got {len(d)}")
        counts, counter = struct.unpack("<hB", d[:3])
        return SensorReading(_NAMES[can_id], {"angle": counts * ENCODER_COUNT}, counter,
                             _crc(can_id, d[:3]) == d[3])
    if can_id in (IMU_ORIENTATION_ID, IMU_ACCEL_ID):
        if len(d) != 6:
            raise ValueError(f"IMU frame 0x{can_id:x} needs 6 bytes, got {len(d)}")
        a, b, counter = struct.unpack("<hhB", d[:5])
        if can_id == IMU_ORIENTATION_ID:
            name, values = "imu_orientation", {"pitch": a * PITCH_SCALE, "pitch_rate": b * RATE_SCALE}
        else:
            name, values = "imu_accel", {"ax": a * ACCEL_SCALE, "az": b * ACCEL_SCALE}
        return SensorReading(name, values, counter, _crc(can_id, d[:5]) == d[5])
    raise ValueError(f"0x{can_id:x} is not a sensor frame ID")


class _PeriodicNode:
    """A node that sends its frames every ``period`` s, first at start + ``phase``; it ignores input."""

    def __init__(self, period: float, phase: float, send=None):
        if period <= 0:
            raise ValueError(f"sensor period must be positive, got {period!r}")
        self.period, self.phase = float(period), float(phase)
        self._send = send
        self._next: float | None = None
        self.counter = 0
        self.frames_sent = 0
        self.send_errors = 0

    def attach(self, send) -> None:
        self._send = send

    def handle(self, msg, now: float) -> None:      # sensors listen to nothing
        pass

    def next_deadline(self) -> float | None:
        return self._next

    def poll(self, now: float) -> None:
        if self._next is None:
            self._start, self._k = now + self.phase, 0
            self._next = self._start
        if now < self._next:
            return
        for arb, data in self._frames(now):
            try:
                self._send(can.Message(arbitration_id=arb, data=data, is_extended_id=False))
                self.frames_sent += 1
            except can.CanError:
                self.send_errors += 1
        self.counter = (self.counter + 1) & 0xFF
        # on a fixed grid start + k * period (no drift); samples missed by a late wake are skipped
        self._k = max(self._k + 1, math.floor((now - self._start) / self.period + 1e-9) + 1)
        self._next = self._start + self._k * self.period

    def _frames(self, t: float):
        raise NotImplementedError


class JointEncoderNode(_PeriodicNode):
    """An absolute joint encoder. ``read_angle(t)`` gives the joint angle in rad at time t."""

    def __init__(self, joint: str, read_angle: Callable[[float], float], period: float = 0.002,
                 phase: float = 0.0, send=None):
        if joint not in ENCODER_IDS:
            raise ValueError(f"unknown joint {joint!r}; known: {', '.join(ENCODER_IDS)}")
        super().__init__(period, phase, send)
        self.joint, self.can_id, self.read_angle = joint, ENCODER_IDS[joint], read_angle

    def _frames(self, t):
        yield self.can_id, pack_encoder(self.can_id, self.read_angle(t), self.counter)


class ImuNode(_PeriodicNode):
    """The torso IMU. ``read(t)`` gives (pitch rad, pitch rate rad/s, ax m/s^2, az m/s^2) at time t."""

    def __init__(self, read: Callable[[float], tuple[float, float, float, float]],
                 period: float = 0.002, phase: float = 0.0, send=None):
        super().__init__(period, phase, send)
        self.read = read

    def _frames(self, t):
        pitch, rate, ax, az = self.read(t)
        yield IMU_ORIENTATION_ID, pack_imu_orientation(pitch, rate, self.counter)
        yield IMU_ACCEL_ID, pack_imu_accel(ax, az, self.counter)
