"""Sensor nodes of M03: absolute joint encoders (knee, ankle, per leg) and a torso IMU.

Each node sends its frames (:mod:`can_emulator.sensor_protocol`) periodically on a fixed time grid
of the bus clock, reading its value from a callable of time (the plant, in a co-simulation).
The frame codec is re-exported here for convenience.

In a co-simulation the master reads the values from the plant FMU's output vector: a
:class:`PlantOutput` (one value of that vector, in the sensor's unit) is such a callable, and a
node given one (an :class:`ImuOutputs` of four for the IMU) reads it directly. The master polls
the nodes of one time grid with one bus event per instant (:class:`SensorGroup`) and gives
each node its bus port (``attach``).

This module is plain Python that Cython compiles (pure Python mode, :mod:`can_emulator.compiled`):
``sensor_nodes.pxd`` makes the readers, the nodes and the group extension types with typed
attributes, and the calls of a sensor frame's path C calls: the bus's call event into the
group, the group into each node's ``poll``, the node into its reader (a C read of the output
vector) and into its :class:`~can_emulator.bus_model.LocalPort` (the bus model's C method).
A Python callable as reader, or a node on a python-can bus, goes through the generic calls.
Interpreted it runs the same code and gives the same results (tested).
"""
from __future__ import annotations

import math
from typing import Callable

import can
import cython

from .sensor_protocol import (  # noqa: F401  (re-exported)
    ACCEL_SCALE, ENCODER_BITS, ENCODER_COUNT, ENCODER_IDS, IMU_ACCEL_ID, IMU_ORIENTATION_ID,
    PITCH_SCALE, RATE_SCALE, SensorReading, crc8_sae_j1850, crc8_sae_j1850_bitwise, pack_encoder, pack_imu_accel,
    pack_imu_orientation, unpack_sensor,
)


_C_EXACT = 2.0 ** 62     # a float's floor / ceil below it in magnitude is a C long long exactly


@cython.cfunc
@cython.inline
@cython.locals(x=cython.double)
@cython.returns(cython.longlong)
def _floor(x: float) -> int:
    """``math.floor(x)``; compiled, C's floor where the result is a C long long (else
    ``math.floor`` as it is: its ValueError / OverflowError for a NaN or an infinity)."""
    if cython.compiled and -_C_EXACT < x < _C_EXACT:
        return cython.cast(cython.longlong, floor(x))  # noqa: F821 (sensor_nodes.pxd)
    return math.floor(x)


@cython.cfunc
@cython.inline
@cython.locals(x=cython.double)
@cython.returns(cython.longlong)
def _ceil(x: float) -> int:
    """``math.ceil(x)``, as :func:`_floor`."""
    if cython.compiled and -_C_EXACT < x < _C_EXACT:
        return cython.cast(cython.longlong, ceil(x))  # noqa: F821 (sensor_nodes.pxd)
    return math.ceil(x)


class PlantOutput:
    """One value of a plant's output vector as a sensor reads it: ``(y[index] - bias) / gain``
    (just ``y[index]`` for gain 1 and bias 0), ``y`` a 1-D float64 buffer (the master's numpy
    output vector, updated in place at every step). Called with a time it returns the value
    now (the vector holds the plant's outputs at the bus's current time), so it is a reader
    of any node; a node given one reads it directly (compiled, in C)."""

    def __init__(self, y, index: int, gain: float = 1.0, bias: float = 0.0):
        view = memoryview(y)
        if view.format != "d" or view.ndim != 1:
            raise TypeError(f"PlantOutput needs a 1-D float64 buffer, got format "
                            f"{view.format!r} with {view.ndim} dimension(s)")
        if not 0 <= index < len(view):
            raise IndexError(f"PlantOutput index {index} outside the {len(view)} outputs")
        self.y = view        # (interpreted, a memoryview's items are Python floats)
        self.index = index
        self.gain, self.bias = float(gain), float(bias)
        self.identity = self.gain == 1.0 and self.bias == 0.0

    def value(self) -> float:
        if self.identity:
            return self.y[self.index]     # ((y - 0) / 1 is y exactly: the same value)
        return (self.y[self.index] - self.bias) / self.gain

    def __call__(self, t: float) -> float:
        return self.value()


class ImuOutputs:
    """The IMU's four readings from a plant's outputs, each a :class:`PlantOutput`: called with a
    time, (pitch rad, pitch rate rad/s, ax m/s^2, az m/s^2) now, as :class:`ImuNode` reads."""

    def __init__(self, pitch: PlantOutput, rate: PlantOutput, ax: PlantOutput, az: PlantOutput):
        for name, out in (("pitch", pitch), ("rate", rate), ("ax", ax), ("az", az)):
            if not isinstance(out, PlantOutput):
                raise TypeError(f"ImuOutputs.{name} must be a PlantOutput, got {type(out).__name__}")
        self.pitch, self.rate, self.ax, self.az = pitch, rate, ax, az

    def __call__(self, t: float) -> tuple:
        return self.pitch.value(), self.rate.value(), self.ax.value(), self.az.value()


class _PeriodicNode:
    """A node that sends its frames every ``period`` s, first at start + ``phase``; it ignores input."""

    def __init__(self, period: float, phase: float, send=None):
        if period <= 0:
            raise ValueError(f"sensor period must be positive, got {period!r}")
        self.period, self.phase = float(period), float(phase)
        self._send = send
        self._send_frame = None
        self._port = None
        self._started = False     # (the grid starts at the first poll)
        self._start = self._next = 0.0
        self._k = 0
        self.counter = 0
        self.frames_sent = 0
        self.send_errors = 0

    def attach(self, send, send_frame=None, port=None) -> None:
        """``send(msg)`` puts a frame on the bus (``can.CanError`` when it cannot);
        ``send_frame(arbitration_id, data, is_extended_id)`` (optional) the same without a
        ``can.Message`` per frame, returning False when the frame was refused; ``port``
        (optional, a :class:`~can_emulator.bus_model.LocalPort`: an in-process member of the
        bus model) the same as its ``send_frame``, which the node then calls directly."""
        self._send = send
        self._send_frame = send_frame
        self._port = port

    def handle(self, msg, now: float) -> None:      # sensors listen to nothing
        pass

    def handle_frame(self, can_id: int, data: bytes, now: float) -> None:
        pass

    def next_deadline(self) -> float | None:
        return self._next if self._started else None

    def poll(self, now: float) -> None:
        if not self._started:
            self._start, self._k = now + self.phase, 0
            self._next = self._start
            self._started = True
        if now < self._next:
            return
        self._sample(now)
        self.counter = (self.counter + 1) & 0xFF
        # on a fixed grid start + k * period (no drift); samples missed by a late wake are skipped
        self._k = max(self._k + 1, _floor((now - self._start) / self.period + 1e-9) + 1)
        self._next = self._start + self._k * self.period

    def _sample(self, t: float) -> None:
        """Read the sensor at ``t`` and send its frame(s) (:meth:`_send_one` each)."""
        raise NotImplementedError

    def _send_one(self, arb: int, data: bytes) -> None:
        if self._port is not None:
            sent = self._port.send_frame(arb, data, False)
        elif self._send_frame is not None:
            sent = self._send_frame(arb, data, False)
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


class JointEncoderNode(_PeriodicNode):
    """An absolute joint encoder. ``read_angle(t)`` gives the joint angle in rad at time t (a
    :class:`PlantOutput` is read directly)."""

    def __init__(self, joint: str, read_angle: Callable[[float], float], period: float = 0.002,
                 phase: float = 0.0, send=None):
        if joint not in ENCODER_IDS:
            raise ValueError(f"unknown joint {joint!r}; known: {', '.join(ENCODER_IDS)}")
        super().__init__(period, phase, send)
        self.joint, self.can_id = joint, ENCODER_IDS[joint]
        self.read_angle = read_angle

    @property
    def read_angle(self):
        return self._read_angle

    @read_angle.setter
    def read_angle(self, read_angle):
        self._read_angle = read_angle
        self._output = read_angle if isinstance(read_angle, PlantOutput) else None

    @cython.locals(angle=cython.double)
    def _sample(self, t: float) -> None:
        if self._output is not None:
            angle = self._output.value()
        else:
            angle = self._read_angle(t)
        self._send_one(self.can_id, pack_encoder(self.can_id, angle, self.counter))


class ImuNode(_PeriodicNode):
    """The torso IMU. ``read(t)`` gives (pitch rad, pitch rate rad/s, ax m/s^2, az m/s^2) at time t
    (an :class:`ImuOutputs` is read directly)."""

    def __init__(self, read: Callable[[float], tuple[float, float, float, float]],
                 period: float = 0.002, phase: float = 0.0, send=None):
        super().__init__(period, phase, send)
        self.read = read

    @property
    def read(self):
        return self._read

    @read.setter
    def read(self, read):
        self._read = read
        self._outputs = read if isinstance(read, ImuOutputs) else None

    @cython.locals(pitch=cython.double, rate=cython.double, ax=cython.double, az=cython.double)
    def _sample(self, t: float) -> None:
        # (compiled, the readings C doubles: taken as the codec's C double arguments take them)
        out = self._outputs
        if out is not None:
            pitch, rate = out.pitch.value(), out.rate.value()
            ax, az = out.ax.value(), out.az.value()
        else:
            pitch, rate, ax, az = self._read(t)
        orientation = pack_imu_orientation(pitch, rate, self.counter)
        accel = pack_imu_accel(ax, az, self.counter)
        self._send_one(IMU_ORIENTATION_ID, orientation)
        self._send_one(IMU_ACCEL_ID, accel)


class SensorGroup:
    """Periodic sensor nodes on one time grid (the same period and phase: they always poll at the
    same instants), polled by one event of the bus model per instant, in the order they were
    added. :meth:`start` schedules the first poll at t = 0; each poll schedules the next at
    the group's next grid instant (``ceil(d * 1e9 - 1e-3)`` ns, at least the bus's now + 1 ns:
    never two polls at one instant). After :meth:`plant_stopped` a poll past t = 0 does
    nothing and schedules nothing (the sensors have nothing new to say)."""

    def __init__(self, model, period: float, phase: float):
        self.model = model          # a BusModel (compiled, its class: typed)
        self.period, self.phase = float(period), float(phase)
        self.nodes = []
        self.plant_running = True
        self.due = self.poll_at     # (the bus event's callable, made once)

    def add(self, node: _PeriodicNode) -> None:
        if not isinstance(node, _PeriodicNode):
            raise TypeError(f"a sensor group polls periodic sensor nodes, not {type(node).__name__}")
        if (node.period, node.phase) != (self.period, self.phase):
            raise ValueError(f"node on the grid (period {node.period}, phase {node.phase}) added "
                             f"to the group of (period {self.period}, phase {self.phase})")
        self.nodes.append(node)

    def start(self) -> None:
        self.model.call_at(0, self.due)

    def plant_stopped(self) -> None:
        """The plant took its last step: the sensors stop sending."""
        self.plant_running = False

    @cython.locals(t_ns=cython.longlong, now=cython.double, d=cython.double, n=cython.double,
                   d_ns=cython.longlong, now_ns=cython.longlong, first=cython.bint,
                   node=_PeriodicNode)
    def poll_at(self, t_ns: int) -> None:
        """The bus's event at ``t_ns``: poll every node, then schedule the group's next instant."""
        if not self.plant_running and t_ns:
            return
        now = t_ns * 1e-9
        d = 0.0      # the group's next instant: the earliest of its nodes' (all the same)
        first = True
        for node in self.nodes:
            node.poll(now)
            n = node._next
            if first or n < d:
                d, first = n, False
        d_ns = _ceil(d * 1e9 - 1e-3)
        now_ns = self.model.now()
        if d_ns <= now_ns:
            d_ns = now_ns + 1   # due now: poll on the next instant (never loop at one instant)
        self.model.call_at(d_ns, self.due)


def group_by_grid(model, nodes) -> list[SensorGroup]:
    """The periodic sensor nodes among ``nodes`` in :class:`SensorGroup` s of ``model``, one per
    time grid (period, phase), in the order of each grid's first node; other nodes left out."""
    grids: dict = {}
    for node in nodes:
        if isinstance(node, _PeriodicNode):
            group = grids.get((node.period, node.phase))
            if group is None:
                group = grids[(node.period, node.phase)] = SensorGroup(model, node.period,
                                                                       node.phase)
            group.add(node)
    return list(grids.values())
