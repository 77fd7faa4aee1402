"""Sensor nodes of M03: absolute joint encoders (knee, ankle, per leg) and a torso IMU.

Each node sends its frames (:mod:`can_emulator.sensor_protocol`) periodically on a fixed time grid
of the bus clock, reading its value from a callable of time (the plant, in a co-simulation).
The frame codec is re-exported here for convenience.
"""
from __future__ import annotations

import math
from typing import Callable

import can

from .sensor_protocol import (  # noqa: F401  (re-exported)
    ACCEL_SCALE, ENCODER_BITS, ENCODER_COUNT, ENCODER_IDS, IMU_ACCEL_ID, IMU_ORIENTATION_ID,
    PITCH_SCALE, RATE_SCALE, SensorReading, crc8_sae_j1850, crc8_sae_j1850_bitwise, pack_encoder, pack_imu_accel,
    pack_imu_orientation, unpack_sensor,
)


class _PeriodicNode:
    """A node that sends its frames every ``period`` s, first at start + ``phase``; it ignores input."""

    def __init__(self, period: float, phase: float, send=None):
        if period <= 0:
            raise ValueError(f"sensor period must be positive, got {period!r}")
        self.period, self.phase = float(period), float(phase)
        self._send = send
        self._send_frame = None
        self._next: float | None = None
        self.counter = 0
        self.frames_sent = 0
        self.send_errors = 0

    def attach(self, send, send_frame=None, port=None) -> None:
        """``send(msg)`` puts a frame on the bus (``can.CanError`` when it cannot);
        ``send_frame(arbitration_id, data, is_extended_id)`` (optional) the same without a
        ``can.Message`` per frame, returning False when the frame was refused. ``port`` (the
        in-process member's LocalPort, given by the master as to every node) is not used here:
        the frames go through ``send_frame``."""
        self._send = send
        self._send_frame = send_frame

    def handle(self, msg, now: float) -> None:      # sensors listen to nothing
        pass

    def handle_frame(self, can_id: int, data: bytes, now: float) -> None:
        pass

    def next_deadline(self) -> float | None:
        return self._next

    def poll(self, now: float) -> None:
        if self._next is None:
            self._start, self._k = now + self.phase, 0
            self._next = self._start
        if now < self._next:
            return
        send_frame = self._send_frame
        for arb, data in self._frames(now):     # (a tuple of (ID, data): one or two frames)
            if send_frame is not None:
                sent = send_frame(arb, data, False)
            else:
                try:
                    self._send(can.Message(arbitration_id=arb, data=data, is_extended_id=False))
                    sent = True
                except can.CanError:
                    sent = False
            if sent:
                self.frames_sent += 1
            else:
                self.send_errors += 1
        self.counter = (self.counter + 1) & 0xFF
        # on a fixed grid start + k * period (no drift); samples missed by a late wake are skipped
        self._k = max(self._k + 1, math.floor((now - self._start) / self.period + 1e-9) + 1)
        self._next = self._start + self._k * self.period

    def _frames(self, t: float) -> tuple:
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
        return ((self.can_id, pack_encoder(self.can_id, self.read_angle(t), self.counter)),)


class ImuNode(_PeriodicNode):
    """The torso IMU. ``read(t)`` gives (pitch rad, pitch rate rad/s, ax m/s^2, az m/s^2) at time t."""

    def __init__(self, read: Callable[[float], tuple[float, float, float, float]],
                 period: float = 0.002, phase: float = 0.0, send=None):
        super().__init__(period, phase, send)
        self.read = read

    def _frames(self, t):
        pitch, rate, ax, az = self.read(t)
        return ((IMU_ORIENTATION_ID, pack_imu_orientation(pitch, rate, self.counter)),
                (IMU_ACCEL_ID, pack_imu_accel(ax, az, self.counter)))
