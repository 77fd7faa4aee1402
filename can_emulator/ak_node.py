"""An emulated AK80-9 motor node: the firmware's CAN behaviour in front of a plant.

The node speaks the protocol of :mod:`can_emulator.ak_protocol` on any python-can bus (ours, the
``virtual`` interface, or a real SocketCAN channel) and does NOT integrate physics: it hands its
setpoints to a :class:`MotorPlant` and reports the plant's angle, speed and torque, quantised as
the protocol does. Facts and their sources: ``docs/ak_series_can.md`` (abbreviations as there).

Firmware behaviour modelled (MIT mode, defaults in :class:`AkNodeConfig`):
- States: ``rest`` (motor mode exited, limp: the "off" of the firmware), ``motor``, ``zeroing``,
  ``fault``. FC enters motor mode, FD exits, FE sets the current position as zero.
- One reply per accepted frame addressed to the motor's ID (BK replies in rest mode too), on
  ``reply_id`` (0, the master, as BK) with data[0] = motor ID; 8 bytes, or 6 (legacy firmware).
- ``reply_state="before"``: the reply carries the state sampled when the command arrived, before
  the command acts (BK packs it in the receive interrupt); ``"after"``: sampled when sent.
- ``processing_latency``: the reply is queued that long after the command; it then goes to the
  bus like any frame and competes in arbitration there.
- Watchdog (BK CAN_TIMEOUT): no ordinary command for ``watchdog_timeout`` s (special frames do
  not reset it, as in BK's receive interrupt) -> setpoints and gains zero, the motor goes limp but
  stays in motor mode; the next command resumes. ``None`` disables it.
- A command received in rest mode does not act, but is kept (BK unpacks commands in every
  state): with ``remember_last_command`` entering motor mode applies it (DFKI's "kick").
- Zeroing: after FE the motor is silent for ``zero_pause`` s (0.5-1.5 s on real motors), frames
  are dropped (counted), then it replies once with the new zero.
- Position and velocity wrap at the range limits (the firmware keeps only the low bits).
- Errors: a first-order thermal model (I^2 R heating, thermal resistance and capacitance) gives the
  temperature byte and the over-temperature fault; the plant's torque gives the q-axis current
  for the over-current check. A fault latches: the motor goes limp, replies carry the code,
  commands are ignored; FD clears it (over-temperature only once cooled below ``clear_below_c``).
- Unknown IDs are ignored; frames to our ID with a wrong DLC, remote or FD frames are counted as
  malformed and ignored (no reply). Nothing here raises on bus input.

Servo mode (``mode="servo"``, same node and plant): extended IDs (packet << 8) | ID; duty,
current, brake, speed, position (profiled at the manual's default 12000 ERPM, 40000 ERPM/s),
set-origin and position+speed (trapezoidal profile); a status frame 0x2900 | ID every
``servo_status_period`` s; its CAN timeout is ``servo_watchdog_timeout`` (1 s). MIT frames are
ignored in servo mode and servo frames in MIT mode. In servo mode a fault is cleared by the next command once
its cause is gone (over-temperature: cooled below ``clear_below_c``), an assumption.
How each servo command becomes MIT-law setpoints is documented at :meth:`AkNode._servo_setpoint`.

In the co-simulation master each motor node is an in-process member of the bus model
(:class:`AkNodeHost`) driving the FMU's vectors (:class:`ArrayPlant`). The module is plain Python
that Cython compiles (pure Python mode, :mod:`can_emulator.compiled`): ``ak_node.pxd`` makes
those classes, the node and its counters extension types with typed attributes and the MIT
command path's methods C methods, so that a command's path from the bus model's delivery to the
reply queued is C calls (six commands and their replies per control period, and every poll).
Interpreted (``M03_INTERPRETED=1``) it runs the same code with byte-identical results (tested).
"""
from __future__ import annotations

import math
import struct
import sys
from collections import deque
from dataclasses import dataclass, field
from enum import Enum
from typing import Callable, Protocol

import can
import cython

from . import ak_protocol as ak
from .bus_model import BusModel, FrameReceiver, LocalPort
from .can_frame import CAN_EFF_FLAG, CAN_EFF_MASK, CAN_ERR_FLAG, CAN_RTR_FLAG

# the CAN ID flags the per-frame path tests, as C constants compiled
_EFF = cython.declare(cython.longlong, CAN_EFF_FLAG)
_EFF_MASK = cython.declare(cython.longlong, CAN_EFF_MASK)
_ERR = cython.declare(cython.longlong, CAN_ERR_FLAG)
_RTR = cython.declare(cython.longlong, CAN_RTR_FLAG)


class MotorPlant(Protocol):
    """What a node drives. Output-side SI units (rad, rad/s, N m); time in seconds of the node's clock.

    - ``set_command``: the MIT law's setpoints, applied from the plant's current time on
      (tau = kp (p_des - q) + kd (v_des - dq) + tau_ff, limited by the motor; ``enabled`` False
      means no torque at all).
    - ``advance_to(t)``: bring the plant to time t before the node reads or commands it. A plant
      stepped by somebody else (the co-simulation master doing ``doStep`` on an FMU) may treat it
      as a no-op and simply hold its latest outputs.
    - ``state()``: (motor output angle, speed, torque) at the plant's current time; the angle is
      unwrapped (multi-turn); the node applies the zero offset and the protocol's wrap.
    """

    def set_command(self, p_des: float, v_des: float, kp: float, kd: float, tau_ff: float,
                    enabled: bool) -> None: ...

    def advance_to(self, t: float) -> None: ...

    def state(self) -> tuple[float, float, float]: ...


SETPOINT_FIELDS = ("p_des", "v_des", "kp", "kd", "tau_ff", "enable")
"""The MIT setpoint's fields, as :class:`ArrayPlant` names its inputs (enable: 1.0 or 0.0)."""


class PlantInputs:
    """The float64 input vector of a plant stepped by somebody else, which :class:`ArrayPlant`
    write their setpoints into, and whether one did since the stepper last took it
    (``changed``: the stepper clears it)."""

    def __init__(self, u):
        self.u = u                # (a numpy array or any float64 buffer: written in place)
        self._u = memoryview(u)
        self.changed = True


class ArrayPlant:
    """The :class:`MotorPlant` of a plant that somebody else steps (the co-simulation master's
    FMU): ``set_command`` writes the setpoint's fields into their inputs of a :class:`PlantInputs`
    vector, ``state`` reads (q, dq, tau) in SI from a float64 output vector, each ``(y[i] - bias)
    / gain``, the torque the ``law_tau`` the stepper wrote where the plant has no torque output;
    ``advance_to`` does nothing. The latest setpoint stays in its fields (``setpoint``: as a list,
    enable 1.0 or 0.0) for a stepper that evaluates the law itself.

    Compiled (ak_node.pxd) it is an extension type whose methods a node calls with C calls: the
    master's motors, the path every command takes. Any other plant goes through Python calls."""

    def __init__(self):
        self.p_des = self.v_des = self.kp = self.kd = self.tau_ff = 0.0
        self.enabled = False
        self.law_tau = 0.0
        self._inputs = None
        self._u_p = self._u_v = self._u_kp = self._u_kd = self._u_tau = self._u_en = -1
        self._y = None
        self._q = self._dq = self._tau = -1
        self._q_gain = self._dq_gain = self._tau_gain = 1.0
        self._q_bias = self._dq_bias = self._tau_bias = 0.0

    def bind_inputs(self, inputs: PlantInputs, index: dict) -> None:
        """Where ``set_command`` writes: ``index`` maps setpoint fields (:data:`SETPOINT_FIELDS`)
        to their positions in ``inputs.u`` (a field without one is not written)."""
        unknown = set(index) - set(SETPOINT_FIELDS)
        if unknown:
            raise ValueError(f"ArrayPlant inputs: no setpoint field {sorted(unknown)[0]!r} "
                             f"(fields: {', '.join(SETPOINT_FIELDS)})")
        n = len(inputs.u)
        for name, i in index.items():
            if not 0 <= i < n:
                raise ValueError(f"ArrayPlant inputs: {name} at {i!r}, outside the vector's "
                                 f"{n} entries")
        self._inputs = inputs
        self._u_p, self._u_v, self._u_kp, self._u_kd, self._u_tau, self._u_en = (
            index.get(name, -1) for name in SETPOINT_FIELDS)

    def bind_outputs(self, y, q: tuple, dq: tuple, tau: tuple | None) -> None:
        """Where ``state`` reads: ``q``, ``dq``, ``tau`` are (index in ``y``, gain, bias); ``tau``
        None: the torque is ``law_tau``."""
        n = len(y)
        for name, where in (("q", q), ("dq", dq), ("tau", tau)):
            if where is not None and not 0 <= where[0] < n:
                raise ValueError(f"ArrayPlant outputs: {name} at {where[0]!r}, outside the "
                                 f"vector's {n} entries")
        self._y = memoryview(y)   # (read in place: the stepper writes y at every step)
        self._q, self._q_gain, self._q_bias = q
        self._dq, self._dq_gain, self._dq_bias = dq
        if tau is not None:
            self._tau, self._tau_gain, self._tau_bias = tau
        else:
            self._tau = -1

    @property
    def setpoint(self) -> list:
        """The latest setpoint: [p_des, v_des, kp, kd, tau_ff, enable 1.0 or 0.0]."""
        return [self.p_des, self.v_des, self.kp, self.kd, self.tau_ff,
                1.0 if self.enabled else 0.0]

    @cython.locals(inputs=PlantInputs, u=cython.double[:])
    def set_command(self, p_des, v_des, kp, kd, tau_ff, enabled) -> None:
        self.p_des, self.v_des, self.kp, self.kd, self.tau_ff = p_des, v_des, kp, kd, tau_ff
        self.enabled = enabled
        inputs = self._inputs
        if inputs is None:
            return
        u = inputs._u
        # (float(): a memoryview's "d" items take floats only, as the C doubles compiled are)
        if self._u_p >= 0:
            u[self._u_p] = float(p_des)
        if self._u_v >= 0:
            u[self._u_v] = float(v_des)
        if self._u_kp >= 0:
            u[self._u_kp] = float(kp)
        if self._u_kd >= 0:
            u[self._u_kd] = float(kd)
        if self._u_tau >= 0:
            u[self._u_tau] = float(tau_ff)
        if self._u_en >= 0:
            u[self._u_en] = 1.0 if enabled else 0.0
        inputs.changed = True

    def advance_to(self, t) -> None:
        pass

    @cython.locals(y=cython.double[:])
    def state(self) -> tuple:
        """(q, dq, tau) in SI from the output vector as it is now."""
        y = self._y
        if y is None:
            raise RuntimeError("ArrayPlant.state: no output vector bound (bind_outputs)")
        q = (y[self._q] - self._q_bias) / self._q_gain
        dq = (y[self._dq] - self._dq_bias) / self._dq_gain
        if self._tau >= 0:
            tau = (y[self._tau] - self._tau_bias) / self._tau_gain
        else:
            tau = self.law_tau
        return q, dq, tau


class FirmwareState(str, Enum):
    REST = "rest"          # motor mode exited: limp (the firmware's "off")
    MOTOR = "motor"
    ZEROING = "zeroing"
    FAULT = "fault"


# The members the per-command path compares with, as module names: reading a member off its Enum
# class goes through EnumType.__getattr__ (~0.3 us each here, several per command)
_MOTOR, _ZEROING, _FAULT = FirmwareState.MOTOR, FirmwareState.ZEROING, FirmwareState.FAULT
_SET_ZERO, _ENTER_MOTOR_MODE, _EXIT_MOTOR_MODE = (ak.Special.SET_ZERO, ak.Special.ENTER_MOTOR_MODE,
                                                  ak.Special.EXIT_MOTOR_MODE)


@dataclass(frozen=True)
class ThermalModel:
    """Winding temperature, first order: C dT/dt = 1.5 R i_q^2 - (T - T_amb) / R_th.

    1.5 R i_q^2 is the copper loss of three phases for an amplitude-invariant q-axis current.
    The AK80-9's thermal data are not published; the defaults are assumptions of the right order
    for an 80 mm, 485 g actuator: R = 0.17 ohm phase resistance, R_th = 1.5 K/W to ambient,
    C = 400 J/K (time constant 10 min), fault at 80 degC, clearable below 70 degC.
    """
    resistance_ohm: float = 0.17
    thermal_resistance_k_per_w: float = 1.5
    thermal_capacitance_j_per_k: float = 400.0
    ambient_c: float = 25.0
    over_temperature_c: float = 80.0
    clear_below_c: float = 70.0

    def heating_power(self, current_a: float) -> float:
        return _copper_loss(self.resistance_ohm, current_a)

    def step(self, temperature: float, current_a: float, dt: float) -> float:
        """Temperature after dt s at constant current (the exact solution of the linear ODE)."""
        return _thermal_step(self.ambient_c, self.heating_power(current_a),
                             self.thermal_resistance_k_per_w, self.thermal_capacitance_j_per_k,
                             temperature, dt)


# The thermal model's two equations, once: ThermalModel's methods call them, and so does a node of
# the stock model with its constants held as C doubles (compiled: C calls, the same libm exp).
@cython.cfunc
@cython.locals(resistance=cython.double, current=cython.double)
@cython.returns(cython.double)
def _copper_loss(resistance: float, current: float) -> float:
    """1.5 R i_q^2: the three phases' copper loss of an amplitude-invariant q-axis current."""
    return 1.5 * resistance * current * current


@cython.cfunc
@cython.locals(ambient=cython.double, power=cython.double, r_th=cython.double,
               c_th=cython.double, temperature=cython.double, dt=cython.double,
               t_inf=cython.double)
@cython.returns(cython.double)
def _thermal_step(ambient: float, power: float, r_th: float, c_th: float, temperature: float,
                  dt: float) -> float:
    """C dT/dt = P - (T - T_amb) / R_th over dt at constant P, solved exactly."""
    t_inf = ambient + power * r_th
    return t_inf + (temperature - t_inf) * math.exp(-dt / (r_th * c_th))


BK_LOOP_HZ = 40_000.0
"""Rate of the BK firmware's control loop, which counts the CAN timeout in cycles."""


def can_timeout_seconds(cycles: int, loop_hz: float = BK_LOOP_HZ) -> float | None:
    """``watchdog_timeout`` for a firmware CAN_TIMEOUT given in loop cycles (0 = off -> None);
    BK's default 1000 cycles at 40 kHz is 0.025 s."""
    if cycles < 0 or loop_hz <= 0:
        raise ValueError(f"CAN timeout needs cycles >= 0 and loop_hz > 0, got {cycles}, {loop_hz}")
    return None if cycles == 0 else cycles / loop_hz


@dataclass(frozen=True)
class AkNodeConfig:
    """Options of one emulated motor; defaults follow the facts file (sources in brackets)."""
    motor_id: int = 1
    mode: str = "mit"                              # "mit" or "servo" (set in the motor's tool)
    ranges: "str | ak.MitRanges" = "AK80-9"        # MIT float ranges of the firmware [MAN, TCC]
    reply_id: int = ak.MASTER_ID                   # BK replies to the master, ID 0
    reply_length: int = 8                          # 6 = legacy firmware (no temperature/error)
    reply_state: str = "before"                    # "before" (BK) or "after" the command acts
    processing_latency: float = 0.0                # s from command arrival to reply queued
    reply_in_rest: bool = True                     # BK answers every frame to its ID
    remember_last_command: bool = True             # FC re-applies the last command (DFKI "kick")
    temperature_encoding: str = "raw"              # "raw" (TCC reads degC) or "offset40" (MAN)
    watchdog_timeout: float | None = 0.025         # BK CAN_TIMEOUT 1000 cycles at 40 kHz
    servo_watchdog_timeout: float | None = 1.0     # servo mode (VESC lineage: app timeout 1000 ms)
    zero_pause: float = 1.0                        # s of silence after FE (0.5-1.5 s, TCC, DFKI)
    thermal: ThermalModel = field(default_factory=ThermalModel)
    thermal_period: float = 0.01                   # s between thermal/over-current updates
    overcurrent_a: float | None = 25.0             # q-axis A; 18 N m needs 17.4 A (assumption)
    torque_constant: float = 0.115                 # N m/A motor side [TCC's measurement]
    gear_ratio: float = 9.0                        # [CubeMars]
    pole_pairs: int = 21                           # [CubeMars]
    bus_voltage: float = 48.0                      # V, for duty mode
    # servo mode
    servo_status_period: float | None = 0.02       # s between status frames (configurable in the motor)
    servo_position_kp: float = 60.0                # N m/rad, the servo position loop (assumed)
    servo_position_kd: float = 1.0                 # N m s/rad
    servo_speed_kd: float = 2.0                    # N m s/rad, the servo speed loop (assumed)
    servo_default_speed_erpm: float = 12000.0      # position mode profile [MAN via TCC comment]
    servo_default_accel_erpm_s: float = 40000.0
    servo_profile_period: float = 0.001            # s between profile setpoint updates
    servo_current_limit_a: float = 60.0            # current / brake commands clamp here [MAN]
    servo_speed_limit_erpm: float = 100000.0       # speed commands clamp here [MAN via TCC]

    def __post_init__(self):
        problems = []
        if not 0 < self.motor_id <= 0xFF:       # data[0] of the reply carries it: one byte
            problems.append(f"motor_id {self.motor_id} not in 1..255")
        if self.mode == "mit" and self.motor_id == self.reply_id:
            problems.append(f"motor_id {self.motor_id} equals reply_id")
        if self.mode not in ("mit", "servo"):
            problems.append(f"mode {self.mode!r} is not 'mit' or 'servo'")
        if self.reply_length not in (6, 8):
            problems.append(f"reply_length {self.reply_length} is not 6 or 8")
        if self.reply_state not in ("before", "after"):
            problems.append(f"reply_state {self.reply_state!r} is not 'before' or 'after'")
        if self.temperature_encoding not in ak.TEMPERATURE_OFFSETS:
            problems.append(f"temperature_encoding {self.temperature_encoding!r} unknown")
        if self.processing_latency < 0 or self.zero_pause < 0 or self.thermal_period <= 0:
            problems.append("processing_latency, zero_pause must be >= 0, thermal_period > 0")
        for name in ("watchdog_timeout", "servo_watchdog_timeout"):
            value = getattr(self, name)
            if value is not None and value <= 0:
                problems.append(f"{name} must be positive or None")
        th = self.thermal
        for name in ("resistance_ohm", "thermal_resistance_k_per_w", "thermal_capacitance_j_per_k",
                     "ambient_c", "over_temperature_c", "clear_below_c"):
            value = getattr(th, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) \
                    or not math.isfinite(value):
                problems.append(f"thermal.{name} = {value!r} is not a finite number")
            elif name in ("thermal_resistance_k_per_w", "thermal_capacitance_j_per_k") \
                    and value <= 0:
                problems.append(f"thermal.{name} must be > 0, got {value!r}")
            elif name == "resistance_ohm" and value < 0:
                problems.append(f"thermal.resistance_ohm must be >= 0, got {value!r}")
        if problems:
            raise ValueError("AkNodeConfig: " + "; ".join(problems))
        ak.mit_ranges(self.ranges)                     # raises for an unknown name

    @property
    def active_watchdog(self) -> float | None:
        """The CAN timeout of the configured mode (s), None if off."""
        return self.servo_watchdog_timeout if self.mode == "servo" else self.watchdog_timeout

    @property
    def torque_per_amp(self) -> float:
        """Output torque per q-axis ampere: Kt * gear ratio."""
        return self.torque_constant * self.gear_ratio


class NodeStats:
    """Counters a node keeps; nothing it drops goes uncounted (C integers compiled)."""
    FIELDS = (
        "received",               # frames addressed to this node
        "commands",               # MIT or servo commands applied
        "replies",
        "status_frames",
        "malformed",              # wrong DLC / remote / FD frames to our ID
        "wrong_mode",             # MIT frames in servo mode or servo frames in MIT mode
        "ignored_in_rest",
        "ignored_in_fault",
        "dropped_while_zeroing",
        "watchdog_trips",
        "faults",
        "send_errors",
    )

    def __init__(self, **counts):
        for name in NodeStats.FIELDS:
            setattr(self, name, counts.pop(name, 0))
        if counts:
            raise TypeError(f"NodeStats: no counter {sorted(counts)[0]!r}")

    def as_dict(self) -> dict:
        return {name: getattr(self, name) for name in NodeStats.FIELDS}

    def __eq__(self, other):
        if not isinstance(other, NodeStats):
            return NotImplemented
        return self.as_dict() == other.as_dict()

    def __repr__(self) -> str:
        return "NodeStats(" + ", ".join(f"{k}={v}" for k, v in self.as_dict().items()) + ")"


_SERVO_PACKETS = frozenset(m.value for m in ak.ServoMode)


class AkNode:
    """One AK80-9 on a bus. Event driven: the runner calls :meth:`handle` for each received frame,
    :meth:`poll` when time passes, and sleeps until :meth:`next_deadline`.

    ``send`` is where the node's frames go (``bus.send`` normally). Time is whatever clock the
    runner passes in (``clock_of(bus).now()``).

    Compiled (ak_node.pxd) it is an extension type: the MIT command path (``handle_frame`` ->
    ``_handle_mit`` -> plant -> reply -> ``LocalPort.send_frame``) and the timers (``poll``,
    ``next_deadline``) are C methods calling each other, an :class:`ArrayPlant` and a
    :class:`~can_emulator.bus_model.LocalPort` with C calls; the config values that path reads
    are cached in C fields (AkNodeConfig is frozen). Other plants and ``send`` callables are
    called as Python objects, as are the servo, zeroing and fault paths.
    """

    def __init__(self, config: AkNodeConfig, plant: MotorPlant,
                 send: Callable[[can.Message], None] | None = None):
        self.config = config
        self.plant = plant
        self._array_plant = plant if isinstance(plant, ArrayPlant) else None
        self.ranges = ak.mit_ranges(config.ranges)
        self._codec = ak.MitCodec.of(self.ranges)   # its per-frame arithmetic, made once
        self._watchdog = config.active_watchdog     # (the mode's CAN timeout: fixed by config)
        self._mit = config.mode == "mit"
        self._motor_id = config.motor_id
        self._reply_id = config.reply_id
        self._reply_length = config.reply_length
        self._temperature_encoding = config.temperature_encoding
        self._reply_before = config.reply_state == "before"
        self._reply_in_rest = config.reply_in_rest
        self._remember_last_command = config.remember_last_command
        self._processing_latency = config.processing_latency
        self._thermal_period = config.thermal_period
        self._torque_per_amp = config.torque_per_amp
        th = config.thermal
        self._stock_thermal = type(th) is ThermalModel   # (a subclass's step is its own)
        self._th_ambient, self._th_r = th.ambient_c, th.resistance_ohm
        self._th_rth, self._th_cth = th.thermal_resistance_k_per_w, th.thermal_capacitance_j_per_k
        self._th_over = th.over_temperature_c
        self._send = send
        self._send_frame = None
        self._port = None
        self.stats = NodeStats()
        self.state = FirmwareState.MOTOR if config.mode == "servo" else FirmwareState.REST
        self.error = ak.MitError.NONE
        self.temperature = config.thermal.ambient_c
        self.zero_offset = 0.0              # plant angle that reads as 0
        # the last ordinary command (p_des, v_des, kp, kd, t_ff), as MitCodec.command_fields
        self._last_mit: tuple[float, float, float, float, float] | None = None
        self._last_command_time: float | None = None
        self._limp = True
        self._pending: deque[tuple[float, object]] = deque()   # (due, payload or snapshot)
        self._zero_until: float | None = None
        self._zero_return_state = FirmwareState.REST
        self._thermal_time: float | None = None
        self._next_status: float | None = None
        self._profile = None                # servo trapezoid in progress
        self._next_profile: float | None = None
        self._status_start = self._status_count = None   # servo status grid (first service)
        self._plant_set(0.0, 0.0, 0.0, 0.0, 0.0, False)

    # --- the plant (an ArrayPlant with C calls compiled, any other MotorPlant as it is) ----------

    def _plant_set(self, p_des, v_des, kp, kd, tau_ff, enabled) -> None:
        if self._array_plant is not None:
            self._array_plant.set_command(p_des, v_des, kp, kd, tau_ff, enabled)
        else:
            self.plant.set_command(p_des, v_des, kp, kd, tau_ff, enabled)

    def _plant_state(self) -> tuple:
        if self._array_plant is not None:
            return self._array_plant.state()
        return self.plant.state()

    def _plant_advance(self, now) -> None:
        if self._array_plant is not None:
            self._array_plant.advance_to(now)
        else:
            self.plant.advance_to(now)

    # --- wiring ----------------------------------------------------------------------------------

    def attach(self, send: Callable[[can.Message], None],
               send_frame: Callable[[int, bytes, bool], None] | None = None,
               port: LocalPort | None = None) -> None:
        """``send(msg)`` puts a frame on the bus (``can.CanError`` when it cannot be sent); a
        host may also give ``send_frame(arbitration_id, data, is_extended_id)``, the same without
        a ``can.Message`` per frame (the master's in-process path), returning False when the
        frame was refused, and the in-process member's ``port``
        (:class:`~can_emulator.bus_model.LocalPort`, whose ``send_frame`` that is): replies then
        go through it, a C call compiled."""
        if port is not None and not isinstance(port, LocalPort):
            raise TypeError(f"AkNode.attach: port must be a LocalPort or None, not "
                            f"{type(port).__name__}")
        self._send = send
        self._send_frame = send_frame
        self._port = port

    def _emit(self, msg: can.Message) -> None:
        try:
            self._send(msg)
        except can.CanError:
            self.stats.send_errors += 1     # e.g. a full transmit queue (ENOBUFS): count, go on

    def _emit_reply(self, snap) -> None:
        if self._port is not None:
            sent = self._port.send_frame(self._reply_id, self._reply_data(snap), False)
        elif self._send_frame is not None:
            sent = self._send_frame(self._reply_id, self._reply_data(snap), False)
        else:
            self._emit(self._reply_message(snap))
            return
        if not sent:
            self.stats.send_errors += 1

    # --- time ------------------------------------------------------------------------------------

    def next_deadline(self) -> float | None:
        """The earliest time at which :meth:`poll` has something to do."""
        # the runner asks every node twice per received frame: no temporary lists here
        t = None if self._thermal_time is None else self._thermal_time + self._thermal_period
        if self._pending:
            p = self._pending[0][0]
            t = p if t is None or p < t else t
        if self._zero_until is not None:
            t = self._zero_until if t is None or self._zero_until < t else t
        if not self._limp and self._last_command_time is not None and self.state == _MOTOR:
            wd = self._watchdog
            if wd is not None:
                w = self._last_command_time + wd
                t = w if t is None or w < t else t
        d = self._next_status
        if d is not None and (t is None or d < t):
            t = d
        d = self._next_profile
        if d is not None and (t is None or d < t):
            t = d
        return t

    def poll(self, now: float) -> None:
        """Do everything due by ``now``: thermal update, watchdog, end of zeroing, profile, frames.

        Cheap when nothing is due (the runner polls every node on every frame)."""
        due = self.next_deadline()
        if due is not None and now < due:
            return
        self._service(now)

    def _service(self, now: float) -> None:
        self._plant_advance(now)
        if self._thermal_time is None:
            self._thermal_time = now
            if not self._mit and self.config.servo_status_period:
                self._status_start, self._status_count = now, 1
                self._next_status = now + self.config.servo_status_period
        if now >= self._thermal_time + self._thermal_period:
            self._update_thermal(now)
        if self._zero_until is not None and now >= self._zero_until:
            self._finish_zeroing(now)
        cfg = self.config
        wd = self._watchdog
        if (wd is not None and not self._limp and self.state == _MOTOR
                and self._last_command_time is not None and now >= self._last_command_time + wd):
            self._go_limp(enabled=True)
            self._last_mit = None             # BK zero_commands: the remembered command is zero
            self._profile = self._next_profile = None
            self.stats.watchdog_trips += 1
        if self._next_profile is not None and now >= self._next_profile:
            self._advance_profile(now)
        while self._pending and self._pending[0][0] <= now:
            _, payload = self._pending.popleft()
            self._emit_reply(payload if payload is not None else self._snapshot())
        if self._next_status is not None and now >= self._next_status:
            self._emit(self._status_message())
            self.stats.status_frames += 1
            # on a fixed grid start + k * period (no drift); samples missed by a late wake are skipped
            period = cfg.servo_status_period
            self._status_count = max(self._status_count + 1,
                                     math.floor((now - self._status_start) / period + 1e-9) + 1)
            self._next_status = self._status_start + self._status_count * period

    # --- thermal and faults ----------------------------------------------------------------------

    def current_a(self) -> float:
        """The q-axis current the plant's torque implies."""
        return self._plant_state()[2] / self._torque_per_amp

    @cython.locals(dt=cython.double, i=cython.double)
    def _update_thermal(self, now: float) -> None:
        dt = now - self._thermal_time
        self._thermal_time = now
        i = self.current_a()
        if self._stock_thermal:
            self.temperature = _thermal_step(self._th_ambient, _copper_loss(self._th_r, i),
                                             self._th_rth, self._th_cth, self.temperature, dt)
        else:
            self.temperature = self.config.thermal.step(self.temperature, i, dt)
        if self.state == _FAULT:
            return
        if self.temperature >= self._th_over:
            self._fault(ak.MitError.OVER_TEMPERATURE)
        elif self.config.overcurrent_a is not None and abs(i) > self.config.overcurrent_a:
            self._fault(ak.MitError.OVER_CURRENT)

    def inject_fault(self, code: "ak.MitError | int") -> None:
        """Put the motor into a fault with this error code now (e.g. 3 over-voltage, 5 encoder:
        faults the model does not produce by itself), to test how a driver handles it. It
        behaves as a modelled fault: limp, code in every reply, FD clears it."""
        self._fault(ak.MitError(code))

    def _fault(self, code: ak.MitError) -> None:
        self.error = code
        self.state = FirmwareState.FAULT
        self.stats.faults += 1
        self._profile = self._next_profile = None
        self._go_limp(enabled=False)

    def _go_limp(self, enabled: bool) -> None:
        self._plant_set(0.0, 0.0, 0.0, 0.0, 0.0, enabled)
        self._limp = True

    # --- frames in -------------------------------------------------------------------------------

    def handle(self, msg: can.Message, now: float) -> None:
        """React to one received frame (anything: foreign, malformed, error frames are fine)."""
        if msg.is_error_frame:
            return
        if self._mit:
            can_id = (msg.arbitration_id | (CAN_EFF_FLAG if msg.is_extended_id else 0)
                      | (CAN_RTR_FLAG if msg.is_remote_frame else 0))
            self._handle_mit(can_id, msg.dlc, bytes(msg.data), getattr(msg, "is_fd", False), now)
        else:
            self._handle_servo(msg, now)

    def handle_frame(self, can_id: int, data: bytes, now: float) -> None:
        """:meth:`handle` of a classical frame given as its struct can_frame ID (with the
        EFF/RTR/ERR flags) and its data bytes, without a ``can.Message`` (the master's
        in-process path)."""
        if can_id & _ERR:
            return
        if self._mit:
            self._handle_mit(can_id, len(data), data if type(data) is bytes else bytes(data),
                             False, now)
        else:
            ext = bool(can_id & _EFF)
            self._handle_servo(can.Message(
                timestamp=now, arbitration_id=can_id & _EFF_MASK, is_extended_id=ext,
                is_remote_frame=bool(can_id & _RTR), dlc=len(data), data=data), now)

    def _addressed_mit(self, msg: can.Message) -> bool:
        return not msg.is_extended_id and msg.arbitration_id == self.config.motor_id

    def _addressed_servo(self, extended: bool, arbitration_id: int) -> bool:
        if not extended or (arbitration_id & 0xFF) != self.config.motor_id:
            return False
        return (arbitration_id >> 8) in _SERVO_PACKETS

    def _handle_mit(self, can_id: int, dlc: int, data: bytes, fd: bool, now: float) -> None:
        """A frame in MIT mode: ``can_id`` its struct can_frame ID with the EFF/RTR flags."""
        if can_id & ~_RTR != self._motor_id:   # (not a standard frame to us)
            if can_id & _EFF and self._addressed_servo(True, can_id & _EFF_MASK):
                self.stats.wrong_mode += 1
            return
        self.stats.received += 1
        self._service(now)                    # plant, timers and thermal state up to now
        if can_id & _RTR or fd or dlc != 8 or len(data) != 8:
            self.stats.malformed += 1
            return
        if self.state == _ZEROING:
            self.stats.dropped_while_zeroing += 1
            return
        # (a special frame ends in 0xFC..0xFE: an ordinary command is known without the call)
        special = ak.parse_special(data) if 0xFC <= data[7] <= 0xFE else None
        before = self._snapshot() if self._reply_before else None
        if special is None and self.state != _FAULT:
            # BK's receive interrupt unpacks an ordinary command in every state and only then
            # resets the CAN timeout (special frames do not); it acts in motor mode only
            self._last_command_time = now
            cmd = self._codec.command_fields(data)   # ak.unpack_mit_command's fields
            self._last_mit = cmd
        if special is _SET_ZERO:
            if self.state == _FAULT:
                self.stats.ignored_in_fault += 1
            else:
                self._start_zeroing(now)
                return                        # the reply comes when zeroing is done
        elif special is _ENTER_MOTOR_MODE:
            if self.state == _FAULT:
                self.stats.ignored_in_fault += 1
            else:
                self.state = _MOTOR
                if self._remember_last_command and self._last_mit is not None:
                    self._apply_mit(self._last_mit)
                else:
                    self._go_limp(enabled=True)
        elif special is _EXIT_MOTOR_MODE:
            if self.state == _FAULT and not self._fault_clearable():
                self.stats.ignored_in_fault += 1
            else:
                self.state = FirmwareState.REST
                self.error = ak.MitError.NONE
                self._go_limp(enabled=False)
        elif self.state == _MOTOR:
            self._apply_mit(cmd)
            self.stats.commands += 1
        elif self.state == _FAULT:
            self.stats.ignored_in_fault += 1
        else:
            self.stats.ignored_in_rest += 1
            if not self._reply_in_rest:
                return
        self._queue_reply(now, before)

    def _fault_clearable(self) -> bool:
        if self.error == ak.MitError.OVER_TEMPERATURE:
            return self.temperature < self.config.thermal.clear_below_c
        return True

    def _apply_mit(self, cmd: tuple[float, float, float, float, float]) -> None:
        p_des, v_des, kp, kd, t_ff = cmd
        self._plant_set(p_des + self.zero_offset, v_des, kp, kd, t_ff, True)
        self._limp = False

    def _start_zeroing(self, now: float) -> None:
        self._zero_return_state = self.state
        self.state = FirmwareState.ZEROING
        self._zero_until = now + self.config.zero_pause
        self._go_limp(enabled=False)

    def _finish_zeroing(self, now: float) -> None:
        self._zero_until = None
        self.zero_offset = self._plant_state()[0]
        self.state = self._zero_return_state
        self._last_mit = None
        self._go_limp(enabled=self.state == FirmwareState.MOTOR)
        self._last_command_time = now
        self._queue_reply(now, None)

    # --- frames out ------------------------------------------------------------------------------

    def _snapshot(self) -> tuple[float, float, float, float]:
        """What the motor measures now: (angle from its zero, speed, torque, temperature)."""
        q, dq, tau = self._plant_state()
        return q - self.zero_offset, dq, tau, self.temperature

    def _queue_reply(self, now: float, before) -> None:
        self.stats.replies += 1
        if self._processing_latency > 0:
            self._pending.append((now + self._processing_latency, before))
        else:
            self._emit_reply(before if before is not None else self._snapshot())

    def _reply_data(self, snap) -> bytes:
        # The measurement may be from before the command; the error byte is the firmware's flag
        # when the reply is packed (after a special frame such as FD has been processed).
        q, dq, tau, temp = snap
        # (ak.pack_mit_reply with this node's ranges)
        return self._codec.reply(self._motor_id, q, dq, tau, temp, int(self.error),
                                 self._reply_length, self._temperature_encoding)

    def _reply_message(self, snap) -> can.Message:
        return can.Message(arbitration_id=self._reply_id, data=self._reply_data(snap),
                           is_extended_id=False)

    def _status_message(self) -> can.Message:
        q, dq, tau, temp = self._snapshot()
        err = int(self.error)
        cfg = self.config
        arb, data = ak.pack_servo_status(
            cfg.motor_id, math.degrees(q), ak.erpm_from_output_speed(dq, cfg.pole_pairs, cfg.gear_ratio),
            tau / cfg.torque_per_amp, temp, err)
        return can.Message(arbitration_id=arb, data=data, is_extended_id=True)

    # --- servo mode ------------------------------------------------------------------------------

    def _handle_servo(self, msg: can.Message, now: float) -> None:
        if self._addressed_mit(msg):
            self.stats.wrong_mode += 1
            return
        if not self._addressed_servo(msg.is_extended_id, msg.arbitration_id):
            return
        self.stats.received += 1
        self._service(now)
        if msg.is_remote_frame or getattr(msg, "is_fd", False):
            self.stats.malformed += 1
            return
        try:
            cmd = ak.unpack_servo_command(msg.arbitration_id, bytes(msg.data[:msg.dlc]))
        except ValueError:
            self.stats.malformed += 1
            return
        self._last_command_time = now
        if self.state == FirmwareState.FAULT:
            if not self._fault_clearable():
                self.stats.ignored_in_fault += 1
                return
            # servo mode has no FD frame: a command clears a fault whose cause is gone (the
            # VESC lineage does not latch faults; the AK's servo behaviour is unpublished)
            self.state = FirmwareState.MOTOR
            self.error = ak.MitError.NONE
        self._servo_setpoint(cmd, now)
        self.stats.commands += 1

    def _servo_setpoint(self, cmd: ak.ServoCommand, now: float) -> None:
        """Servo commands as MIT-law setpoints for the plant (output side; offsets applied):

        - duty d (|d| <= 0.95): an ideal bridge and a resistive winding, i = (d V - Ke w_rotor) / R
          with Ke = Kt, so tau = Kt GR d V / R - (Kt GR)^2 / R * w: t_ff and kd of the MIT law.
        - current I: t_ff = Kt GR I.   brake current: hold the present angle (position law).
        - speed (ERPM): v_des from ERPM / (pole pairs * GR), kd = ``servo_speed_kd``.
        - position, position+speed: a trapezoidal profile from the present angle, updated every
          ``servo_profile_period``; p_des, v_des follow it with the servo position gains.
        - set origin: 0/1 make the present angle zero, 2 restores the factory zero.
        The real motor's loops are PI/PID with unpublished gains: these are stated assumptions.
        """
        cfg = self.config
        self._profile = self._next_profile = None
        self._limp = False
        q_now = self._plant_state()[0]
        mode = cmd.mode
        if mode == ak.ServoMode.DUTY:
            d = min(max(cmd.value, -0.95), 0.95)
            r = cfg.thermal.resistance_ohm
            kd = cfg.torque_per_amp ** 2 / r
            self._plant_set(0.0, 0.0, 0.0, kd, cfg.torque_per_amp * d * cfg.bus_voltage / r, True)
        elif mode == ak.ServoMode.CURRENT:
            i = min(max(cmd.value, -cfg.servo_current_limit_a), cfg.servo_current_limit_a)
            self._plant_set(0.0, 0.0, 0.0, 0.0, cfg.torque_per_amp * i, True)
        elif mode == ak.ServoMode.CURRENT_BRAKE:
            self._plant_set(q_now, 0.0, cfg.servo_position_kp, cfg.servo_position_kd, 0.0, True)
        elif mode == ak.ServoMode.RPM:
            erpm = min(max(cmd.value, -cfg.servo_speed_limit_erpm), cfg.servo_speed_limit_erpm)
            v = ak.output_speed_from_erpm(erpm, cfg.pole_pairs, cfg.gear_ratio)
            self._plant_set(0.0, v, 0.0, cfg.servo_speed_kd, 0.0, True)
        elif mode == ak.ServoMode.SET_ORIGIN:
            self.zero_offset = 0.0 if int(cmd.value) == 2 else q_now
            self._go_limp(enabled=True)
        else:
            if mode == ak.ServoMode.POSITION:
                speed, accel = cfg.servo_default_speed_erpm, cfg.servo_default_accel_erpm_s
            else:
                speed, accel = cmd.speed_erpm, cmd.accel_erpm_s
            to_rad = lambda erpm: abs(ak.output_speed_from_erpm(erpm, cfg.pole_pairs, cfg.gear_ratio))
            self._profile = TrapezoidProfile(q_now, math.radians(cmd.value) + self.zero_offset,
                                             to_rad(speed), to_rad(accel), now)
            self._advance_profile(now)

    def _advance_profile(self, now: float) -> None:
        prof = self._profile
        p, v = prof.at(now)
        self._plant_set(p, v, self.config.servo_position_kp, self.config.servo_position_kd,
                               0.0, True)
        if now >= prof.t_end:
            self._profile = self._next_profile = None
        else:
            self._next_profile = now + self.config.servo_profile_period


class TrapezoidProfile:
    """Rest-to-rest move from p0 to p1 with speed limit vmax and acceleration amax, starting at t0.

    Triangular when the distance is too short to reach vmax. A zero limit means "unlimited" (a step).
    """

    def __init__(self, p0: float, p1: float, vmax: float, amax: float, t0: float):
        self.p0, self.p1, self.t0 = p0, p1, t0
        dist = abs(p1 - p0)
        self.sign = 1.0 if p1 >= p0 else -1.0
        if dist == 0 or vmax <= 0 or amax <= 0:
            self.vpeak, self.amax, self.t_acc, self.t_flat = 0.0, 0.0, 0.0, 0.0
        else:
            self.amax = amax
            self.vpeak = min(vmax, math.sqrt(dist * amax))
            self.t_acc = self.vpeak / amax
            self.t_flat = max(0.0, dist / self.vpeak - self.t_acc)
        self.t_end = t0 + 2 * self.t_acc + self.t_flat

    def at(self, t: float) -> tuple[float, float]:
        """(position, velocity) at time t."""
        if self.vpeak == 0.0 or t >= self.t_end:
            return self.p1, 0.0
        s = max(0.0, t - self.t0)
        a, vp, ta, tf = self.amax, self.vpeak, self.t_acc, self.t_flat
        if s < ta:
            d, v = 0.5 * a * s * s, a * s
        elif s < ta + tf:
            d, v = 0.5 * a * ta * ta + vp * (s - ta), vp
        else:
            r = self.t_end - self.t0 - s
            d, v = abs(self.p1 - self.p0) - 0.5 * a * r * r, a * r
        return self.p0 + self.sign * d, self.sign * v


# ---------------------------------------------------------------------------------------------
# an AkNode in the process of the bus model (the co-simulation master's motors)
# ---------------------------------------------------------------------------------------------

_CAN_FRAME = struct.Struct("=IB3x8s")             # struct can_frame: ID, length, data
_LITTLE_ENDIAN = cython.declare(cython.bint, sys.byteorder == "little")
# bus times are int64 ns: a deadline whose ns are not below this is outside them
_NS_LIMIT = cython.declare(cython.double, 9.2e18)


class AkNodeHost(FrameReceiver):
    """An :class:`AkNode` as an in-process member of a :class:`~can_emulator.bus_model.BusModel`:
    its frame receiver (the member's ``on_frame``) and its timer on the bus's clock.

    - ``receive(t_ns, packed, flags)``: the frame (its struct can_frame) to the node's
      ``handle_frame`` at its time in s (``t_ns * 1e-9``), then :meth:`reschedule`.
    - :meth:`reschedule`: the node's next deadline as a bus call event at ``ceil(d * 1e9 - 1e-3)``
      ns (the ns a deadline a rounding error past a whole ns still falls on), at least one ns
      after the bus's present (never a loop at one instant), unless an earlier one is pending.
    - :meth:`due` (the event): a superseded instant does nothing; else the node's ``poll``, then
      :meth:`reschedule`. :meth:`start`: the first poll, whenever it is called.

    Compiled (ak_node.pxd), the model calls ``receive`` with a C call and the whole path — the
    node's command handling, its reply through its LocalPort, the rescheduling — is C calls; the
    bus's call event is one Python call into :meth:`due` (a bound method made once)."""

    def __init__(self, node: AkNode, model: BusModel):
        if not isinstance(node, AkNode) or not isinstance(model, BusModel):
            raise TypeError(f"AkNodeHost(node, model) needs an AkNode and a BusModel, got "
                            f"{type(node).__name__} and {type(model).__name__}")
        self.node = node
        self.model = model
        self._scheduled = False    # a poll is pending at _sched_ns
        self._sched_ns = 0
        self._due = self.due       # (the event's callable, made once)

    @cython.locals(packed=bytes, can_id=cython.longlong, dlc=cython.int)
    def receive(self, t_ns, packed, flags):
        if _LITTLE_ENDIAN:     # (the struct's ID in native order: read in C, no unpack call)
            can_id = (packed[0] | (packed[1] << 8) | (packed[2] << 16)
                      | (cython.cast(cython.longlong, packed[3]) << 24))
            dlc = packed[4]
            data = packed[8:8 + dlc]                 # (dlc <= 8 on the bus)
        else:
            can_id, dlc, data = _CAN_FRAME.unpack(packed)
            data = data[:dlc]
        self.node.handle_frame(can_id, data, t_ns * 1e-9)
        self.reschedule()

    @cython.locals(x=cython.double, d_ns=cython.longlong, now=cython.longlong)
    def reschedule(self) -> None:
        """Schedule the node's next poll (see the class)."""
        d = self.node.next_deadline()
        if d is None:
            return
        x = d * 1e9 - 1e-3
        if not -_NS_LIMIT < x < _NS_LIMIT:
            raise ValueError(f"motor {self.node.config.motor_id}: its next deadline {d!r} s is "
                             f"outside the bus's time range")
        d_ns = cython.cast(cython.longlong, x)    # math.ceil(x), in C compiled
        if d_ns < x:
            d_ns += 1
        now = self.model.now()
        if d_ns <= now:
            d_ns = now + 1   # due now: poll on the next instant (never loop at one instant)
        if not self._scheduled or d_ns < self._sched_ns:
            self._scheduled = True
            self._sched_ns = d_ns
            self.model.call_at(d_ns, self._due)

    def due(self, t_ns) -> None:
        """The bus's call event at ``t_ns``: the node's poll there, unless superseded."""
        if not self._scheduled or self._sched_ns != t_ns:
            return  # superseded by an earlier deadline
        self._scheduled = False
        self.node.poll(t_ns * 1e-9)
        self.reschedule()

    def start(self, t_ns) -> None:
        """The node's first poll, at ``t_ns`` (a bus call event), then its next one scheduled."""
        self.node.poll(t_ns * 1e-9)
        self.reschedule()
