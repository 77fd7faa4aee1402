"""The co-simulation master: a plant FMU behind emulated AK80-9 motors and sensor nodes on the
bus, the controller in its own process, fmpy stepping the FMU.

One process hosts the bus model, every emulated node and the FMU; only the controller's frames
cross a process boundary (see :mod:`can_emulator.bus_model`). Time is the bus's: in lockstep the
FMU steps are events on the virtual-time queue, so a run is deterministic (same wiring, same seed,
same controller → byte-identical CAN log and signals); in realtime they are paced by the wall
clock and their lateness is measured.

Per master step ``h`` at ``t_k = k h``: the FMU steps from ``t_{k-1}`` to ``t_k`` with the
command inputs latched at ``t_{k-1}`` (zero-order hold, as FMI Co-Simulation prescribes), its
outputs become what the nodes report and the sensors sample until ``t_{k+1}``, and the commands
the motors hold at ``t_k`` are latched for the next step. A motor command that arrives between two
steps therefore acts from the next step on (at most ``h`` late), and a reply reports the state of
the last step (at most ``h`` old); a finer master step shrinks both.

Motors bound through MIT setpoints (``interface = "setpoint"``) hand the setpoints to the FMU,
whose continuous dynamics contain the motor's MIT law (the right place for it: stiff gains stay
stable inside the plant's integrator). For an FMU that takes a torque (``interface = "torque"``)
the master evaluates the MIT law itself on the FMU's latest state every ``law_substep`` and
writes the torque — an explicit, sampled law, which needs a small step for stiff gains.
"""
from __future__ import annotations

import gc
import json
import logging
import tomllib
from array import array
import math
import os
import shutil
import signal
import struct
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import can
import numpy as np

from . import bus_protocol as bp
from . import compiled
from .ak_node import AkNode, AkNodeConfig, AkNodeHost, ArrayPlant, PlantInputs
from .bus_faults import faults_at, parse_schedule
from .bus_model import LocalPort
from .bus_server import BusConfig, BusServer
from .bus_stats import RECORD, REPLY, FrameRecord, Series
from .can_frame import CAN_EFF_FLAG, CAN_RTR_FLAG, filters_from_python_can
from .fmu_port import LOG_FILE_HEADER, FmuError, FmuPort
from .fmu_stepper import FmuStepper
from .sensor_nodes import (ImuNode, ImuOutputs, JointEncoderNode, PlantOutput, _PeriodicNode,
                           group_by_grid)
from .tiny_plant import mit_torque

log = logging.getLogger("can_emulator.cosim")

_CAN_FRAME = struct.Struct("=IB3x8s")
GRACE_AFTER_DEATH = 0.1   # s of bus time simulated after a participant died (watchdogs, limp)
# s of bus time a controller may stay on the bus after the last step (it is given {duration}):
# one still there then is disconnected, so that a controller or driver that outstays the run
# cannot keep the master running and recording past its end
LEAVE_AFTER_END = 0.1
_CHUNK_ROWS = 100_000      # rows / frames converted at a time when the run folder is written
STARTED = "started.json"   # what the master knew at the start, for --recover (removed at the end)
SOCKET_DIR_PREFIX = "m03-cosim-"   # a run's own socket folder (a temporary one)
# the raw signals and frames reach the disk every SIGNAL_ROWS rows and RAW_FRAMES frames (the
# memory they take), and at least every FLUSH_WALL_S s of wall time (what a SIGKILLed master loses)
SIGNAL_ROWS = 1000
RAW_FRAMES = 20000
FLUSH_WALL_S = 1.0


class CosimError(RuntimeError):
    """The co-simulation could not start (bad set-up); nothing ran."""


@dataclass
class RunOptions:
    """What one run does beyond its wiring."""
    out: Path
    duration: float
    clock: str = "lockstep"
    controller: list[str] | None = None   # command (placeholders filled), or None
    controller_cwd: str | None = None     # its working folder (default: the current one)
    controller_env: dict = field(default_factory=dict)   # added to its environment
    external: bool = False                # wait for a controller started by hand
    join_timeout: float = 120.0           # wall s to wait for the controller to join (external,
                                          # or realtime: the plant waits for it), then end early
    start_now: bool = False               # realtime: the plant starts at once, not when the
                                          # controller joins
    seed: int | None = None
    progress: bool = True
    stall_timeout: float = 30.0           # lockstep: wall s without virtual-time progress
    controller_exit_timeout: float = 20.0  # wall s to wait for the controller after the end
    figures: bool = True
    socket_dir: str | None = None         # where the bus socket goes (default: a private temp
                                          # folder; with external, the usual bus_protocol folder)
    record_every: int = 1                 # signals: one row every N master steps (long runs)
    cpu: int | None = None                # the master and the controller it starts on this one
                                          # CPU (see CoSimulation.run); None: where the OS puts
                                          # them
    faults: list = field(default_factory=list)   # fault tables in bus time, after the wiring's
                                                 # [[fault]] ones (bus_faults.FaultEvent)


# --------------------------------------------------------------------------------------------
# the nodes' side of the FMU
# --------------------------------------------------------------------------------------------

class MotorPort:
    """One motor of the master: its binding, its node and its ``plant``, the node's
    :class:`~can_emulator.ak_node.MotorPlant`: an :class:`~can_emulator.ak_node.ArrayPlant` on
    the master's vectors (compiled, the node calls it with C calls). Its ``set_command`` writes
    the motor's MIT setpoints into the master's command vector (SI at the output shaft; the
    torque interface: into the plant's setpoint only, which ``_law`` evaluates), its ``state``
    reads the FMU outputs of the last master step (the torque interface without a torque output:
    the law's last torque, ``law_tau``), its ``advance_to`` does nothing (the master steps the
    FMU on its own grid)."""

    def __init__(self, binding, index: int):
        self.binding = binding
        self.index = index
        self.plant = ArrayPlant()
        self.in_idx: dict[str, int] = {}      # command quantity -> its input (set by the master)
        self.state_idx: dict = {}             # state quantity -> (output, gain, bias)

    def bind_vectors(self, inputs: PlantInputs, y: np.ndarray) -> None:
        """(The master, once its vectors are made.) Where the plant writes (setpoint interface:
        each field to its input in ``inputs.u``) and reads (``y``, the outputs of the last step)."""
        if self.binding.interface == "setpoint":
            self.plant.bind_inputs(inputs, self.in_idx)
        si = self.state_idx
        self.plant.bind_outputs(y, si["q"], si["dq"], si.get("tau"))


# --------------------------------------------------------------------------------------------
# the master
# --------------------------------------------------------------------------------------------

class CoSimulation:
    """One co-simulation run. ``run()`` returns the summary (also written to the run folder)."""

    def __init__(self, bound, fmu_path: Path, options: RunOptions):
        self.bound = bound
        self.fmu_path = Path(fmu_path)
        self.opt = options
        if options.clock not in bp.CLOCKS:
            raise CosimError(f"clock {options.clock!r}: one of {', '.join(bp.CLOCKS)}")
        if not options.duration > 0:
            raise CosimError(f"duration {options.duration!r}: must be positive")
        if not options.join_timeout > 0:
            raise CosimError(f"join_timeout {options.join_timeout!r}: must be positive")
        if options.start_now and not (options.clock == "realtime"
                                      and (options.external or options.controller)):
            raise CosimError("--start-now: only for a realtime run with a controller (lockstep "
                             "time begins when it joins; without a controller nothing waits)")
        if options.cpu is not None:
            usable = sorted(os.sched_getaffinity(0))
            if isinstance(options.cpu, bool) or options.cpu not in usable:
                raise CosimError(f"cpu {options.cpu!r}: one of the CPUs this process may use, "
                                 f"{usable}")
        if not (isinstance(options.record_every, int) and options.record_every >= 1):
            raise CosimError(f"record_every {options.record_every!r}: must be an integer >= 1")
        self.h = float(bound.step)
        self.h_ns = int(round(self.h * 1e9))
        if self.h_ns <= 0:
            raise CosimError(f"master step {bound.step!r} s: must be positive")
        self.n_steps = _whole_steps(options.duration, self.h)
        self.end_reason: str | None = None
        self.ended_early = False
        self.problems: list[str] = []
        self._frame_record = None           # (made with the run folder: _run)
        self._unpinned_cpus: set[int] = set()   # (run: the CPUs left to the controller's log)
        self._step_late = Series()
        self.figure_specs = _figure_specs(getattr(bound, "source", None))

        self._check()

    def _check(self) -> None:
        """Everything that can be refused before anything starts (a one-line CosimError)."""
        busd = {k: v for k, v in self.bound.bus.items() if v is not None}
        busd["clock"] = self.opt.clock
        if self.opt.seed is not None:
            busd["seed"] = self.opt.seed
        expects_member = bool(self.opt.controller) or self.opt.external
        busd["start_members"] = 1 if expects_member else 0
        busd.setdefault("channel", "m03")
        try:
            self.config = BusConfig(**busd)
        except (TypeError, ValueError) as exc:
            raise CosimError(f"bus configuration: {exc}") from None
        self.node_configs = []
        for mb in self.bound.motors:
            try:
                self.node_configs.append(AkNodeConfig(**{"motor_id": mb.can_id,
                                                         **mb.node_options}))
            except (TypeError, ValueError) as exc:
                raise CosimError(f"motor {mb.name}: {exc}") from None
        if not self.fmu_path.is_file():
            raise CosimError(f"FMU file not found: {self.fmu_path}")
        if self._starts_on_join() and (self.bound.bus.get("faults") or {}).get("babble"):
            # (it would babble while the bus waits for the controller, before bus time 0)
            raise CosimError("bus configuration: a babbler in [bus] faults of a realtime run "
                             "that starts when its controller joins: schedule it as a "
                             "[[fault]] window (bus time from the join) or give --start-now")
        self._check_faults()

    def _starts_on_join(self) -> bool:
        """Realtime with a controller (started by the master or by hand): the bus clock and the
        plant start when it joins (bus time 0 is its join, so it sees the plant's first step),
        unless --start-now."""
        return (self.opt.clock == "realtime" and not self.opt.start_now
                and bool(self.opt.external or self.opt.controller))

    def _check_faults(self) -> None:
        """The fault schedule: the wiring's [[fault]] tables, then RunOptions.faults (indices
        count over both), with every name, time and participant it needs known."""
        tables = list(getattr(self.bound, "faults", None) or []) + list(self.opt.faults or [])
        try:
            self.fault_events = parse_schedule(tables)
        except ValueError as exc:
            raise CosimError(f"fault schedule: {exc}") from None
        b = self.bound
        members = [m.name for m in b.motors] + [f"encoder.{e.joint}" for e in b.encoders] + \
            (["imu"] if b.imu is not None else []) + ["controller"]
        motors = [m.name for m in b.motors]
        end = self.n_steps * self.h
        for e in self.fault_events:
            what = e.describe()
            if e.at >= end:
                raise CosimError(f"fault schedule: {what}: not before the end of the run "
                                 f"({end:g} s)")
            unknown = [n for n in e.bus_off if n not in members and not n.startswith("#")]
            if unknown:
                raise CosimError(f"fault schedule: {what}: no bus member {unknown[0]!r} "
                                 f"(members: {', '.join(members)})")
            if e.kind == "motor" and e.motor not in motors:
                raise CosimError(f"fault schedule: {what}: no motor {e.motor!r} (motors: "
                                 f"{', '.join(motors) or 'none'})")
            if e.kind == "kill" and not self.opt.controller:
                raise CosimError(f"fault schedule: {what}: needs a controller the master "
                                 f"starts (a --controller command or the wiring's, not "
                                 f"--external)")
            if "controller" in e.bus_off and not (self.opt.controller or self.opt.external):
                raise CosimError(f"fault schedule: {what}: there is no controller")

    # -- set-up ------------------------------------------------------------------------------------
    def _build(self, sock_dir: str) -> None:
        b = self.bound
        self.config.socket_dir = sock_dir
        # the FMU: inputs = every command binding; outputs = what is recorded, reported, sampled
        self.inputs = []           # (name, vr, type)
        self.in_gain, self.in_bias = [], []
        self.motors = []
        for i, mb in enumerate(b.motors):
            port = MotorPort(mb, i)
            for q, vb in mb.command.items():
                port.in_idx[q] = len(self.inputs)
                self.inputs.append((vb.name, vb.vr, vb.type))
                self.in_gain.append(vb.gain)
                self.in_bias.append(vb.bias)
            self.motors.append(port)
        # every input in the FMU's own unit already (gain 1, bias 0: the usual wiring): the
        # command vector goes to the FMU as it is (no arithmetic per step)
        self.in_identity = all(g == 1.0 for g in self.in_gain) and all(b == 0.0 for b in self.in_bias)
        self.in_gain = np.array(self.in_gain, float)
        self.in_bias = np.array(self.in_bias, float)
        self.u_si = np.zeros(len(self.inputs))
        out_names: list[str] = []
        out_index: dict[str, int] = {}
        self.outputs = []

        def want(name, vr, typ):
            if name not in out_index:
                out_index[name] = len(self.outputs)
                self.outputs.append((name, vr, typ))
                out_names.append(name)
            return out_index[name]

        def want_vb(vb):
            return want(vb.name, vb.vr, vb.type)

        for name, vr, typ in b.record_vars:
            want(name, vr, typ)
        for port in self.motors:
            port.state_idx = {q: (want_vb(vb), vb.gain, vb.bias)
                              for q, vb in port.binding.state.items()}
        self.sensor_idx = []
        for eb in b.encoders:
            self.sensor_idx.append(want_vb(eb.var))
        if b.imu is not None:
            self.imu_idx = [(want_vb(vb), vb.gain, vb.bias) for vb in
                            (b.imu.pitch, b.imu.rate, b.imu.ax, b.imu.az)]
        self.out_names = out_names
        # one signals row: time, outputs, inputs as the FMU gets them; y (the outputs, written
        # by the FMU's step) and, with identity units, the command vector are views into it,
        # so a row is recorded in one copy
        ny = len(self.outputs)
        self._rowbuf = np.zeros(1 + ny + len(self.inputs))
        self.y = self._rowbuf[1:1 + ny]
        if self.in_identity:
            self.u_si = self._rowbuf[1 + ny:]
        # the vector the motors' plants write (changed: it holds values the FMU has not been
        # given yet)
        self.commands = PlantInputs(self.u_si)
        for port in self.motors:
            port.bind_vectors(self.commands, self.y)
        self.fmu = FmuPort(self.fmu_path, self.inputs, self.outputs, start=b.start, step=self.h,
                           stop_time=self.n_steps * self.h,
                           instance_name=Path(self.fmu_path).stem,
                           log_categories=b.fmu_log, log_file=self._fmu_log)
        self._read_outputs()
        self.server = BusServer(self.config)
        self.model = self.server
        self.model.leave_hooks.append(self._on_member_gone)
        self.model.join_hooks.append(self._on_member_joined)
        # nodes: each its own member of the bus (its own transmit queue, as a real node)
        self.nodes = []
        for port, cfg in zip(self.motors, self.node_configs):
            mb = port.binding
            node = AkNode(cfg, port.plant)
            port.node = node
            port.tau_max = node.ranges.t_max
            filters = filters_from_python_can([
                {"can_id": mb.can_id, "can_mask": 0x7FF, "extended": False},
                {"can_id": mb.can_id, "can_mask": 0xFF, "extended": True}])
            self._add_node(mb.name, node, filters)
        for eb, idx in zip(b.encoders, self.sensor_idx):
            vb = eb.var
            node = JointEncoderNode(eb.joint, PlantOutput(self.y, idx, vb.gain, vb.bias),
                                    period=eb.period, phase=eb.phase)
            self._add_node(f"encoder.{eb.joint}", node, [])
        if b.imu is not None:
            node = ImuNode(ImuOutputs(*(PlantOutput(self.y, i, g, bias)
                                        for i, g, bias in self.imu_idx)),
                           period=b.imu.period, phase=b.imu.phase)
            self._add_node("imu", node, [])
        # periodic sensor nodes on one time grid (the same period and phase: they always poll
        # at the same instants) are polled by one bus event per instant, in their wiring order
        self.sensor_groups = group_by_grid(self.model, [entry["node"] for entry in self.nodes])
        group_of = {id(node): group for group in self.sensor_groups for node in group.nodes}
        for entry in self.nodes:
            entry["group"] = group_of.get(id(entry["node"]))
        self.torque_ports = [p for p in self.motors if p.binding.interface == "torque"]
        if self.torque_ports:
            self.law_substeps = max(max(1, round(self.h / p.binding.law_substep))
                                    for p in self.torque_ports)
        else:
            self.law_substeps = 1

    def _add_node(self, name: str, node, filters) -> None:
        """A node of the master on the bus: a motor with its host, which receives its frames
        (the compiled model calls it in C) and keeps its polls scheduled; or a periodic sensor,
        which listens to nothing (no filter) and is polled by its time grid's group."""
        entry = {"node": node}
        if isinstance(node, AkNode):
            host = entry["host"] = AkNodeHost(node, self.model)
            on_frame = host
        elif isinstance(node, _PeriodicNode) and not filters:
            on_frame = _listens_to_nothing
        else:
            raise CosimError(f"node {name}: the master hosts AkNode motors and periodic sensor "
                             f"nodes without filters, not {type(node).__name__}")
        member = self.model.add_local_member(name, on_frame, filters=filters, err_mask=0)
        entry["member"] = member
        # the nodes' frames: (arbitration_id, data, extended) -> False when refused (the reason
        # in member.rejected), through the member's port (a C method of the compiled bus model)
        port = LocalPort(self.model, member)

        def send(msg: can.Message):
            if not port.send_frame(msg.arbitration_id, bytes(msg.data), msg.is_extended_id):
                raise can.CanOperationError(member.rejected)

        node.attach(send, port.send_frame, port)
        self.nodes.append(entry)

    # -- what the nodes see ------------------------------------------------------------------------
    def _read_outputs(self) -> None:
        """The FMU's outputs into ``y`` (numpy, for the signals; the motors read it through
        their ArrayPlant, the sensors through their PlantOutput readers: a value read only when
        a frame needs it)."""
        self.fmu.read(self.y)

    # -- the FMU's step --------------------------------------------------------------------------
    def _law(self) -> None:
        """Torque-interface motors: the MIT law on the FMU's latest state (limited to the
        motor's peak torque), written as the torque input."""
        for port in self.torque_ports:
            plant = port.plant
            p_des, v_des, kp, kd, tau_ff, enabled = plant.setpoint
            q, dq, _tau = plant.state()
            tau = mit_torque(kp, kd, p_des, v_des, q, dq, tau_ff, port.tau_max) if enabled else 0.0
            if tau != tau:   # NaN: from q or dq (the torque limit keeps any other value finite)
                raise FmuError(self._nan_state(port, q, dq))
            plant.law_tau = tau
            self.u_si[port.in_idx["tau"]] = tau

    def _nan_state(self, port: MotorPort, q: float, dq: float) -> str:
        """Why the MIT law of a torque-interface motor has no torque to write: the FMU output(s)
        its q / dq come from, the motor, the FMU time of those outputs."""
        mb = port.binding
        bad = [f"{mb.state[k].name} = {v!r} (its {k})" for k, v in (("q", q), ("dq", dq))
               if not math.isfinite(v)] or [f"q = {q!r}, dq = {dq!r}"]
        return (f"the FMU's output {' and '.join(bad)} at t = {self.fmu.time:.6f} s: motor "
                f"{mb.name}'s MIT law (torque interface) would write a NaN torque into "
                f"{mb.command['tau'].name}; the run ended before it")

    def _fmu_inputs(self) -> np.ndarray:
        """The command vector in the FMU's units."""
        if self.in_identity:
            return self.u_si
        return self.in_gain * self.u_si + self.in_bias

    @property
    def k(self) -> int:
        """The FMU steps made (the stepper's count)."""
        return self.stepper.k

    @property
    def steps_done(self) -> bool:
        """The plant takes no more steps (:meth:`_stop_steps`)."""
        return self.stepper.done

    def _attach_stepper(self) -> None:
        """The FMU, the bus and the vectors to the stepper (fmu_stepper.py: each master step is
        its bus event; what is here are its rare paths). Its signals rows go into a chunk of
        SIGNAL_ROWS rows, written by _flush_signals."""
        chunk = np.zeros((SIGNAL_ROWS, len(self._rowbuf)))
        self.stepper.attach(
            self.fmu, self.model, self.commands, self._rowbuf, self.y, chunk,
            fmu_inputs=self._fmu_inputs,
            row_inputs=None if self.in_identity else self._inputs_into_row,
            law=self._law if self.torque_ports else None, substeps=self.law_substeps,
            step_late=None if self.opt.clock == "lockstep" else self._step_late,
            flush=self._flush_signals, last_step=self._after_last_step)

    def _inputs_into_row(self) -> None:
        """The signals row's inputs as the FMU gets them (inputs through units: not the
        command vector itself)."""
        self._rowbuf[1 + len(self.y):] = self._fmu_inputs()

    def _after_last_step(self, t_ns: int) -> None:
        """The stepper's last step (the run's last, or one the plant stopped at): after the
        run's last, the time left to leave is scheduled; no step follows."""
        if self.k >= self.n_steps and not self.steps_done:
            self.model.call_at(t_ns + int(LEAVE_AFTER_END * 1e9), self._leave_time_over)
        self._stop_steps()

    def _flush_signals(self) -> None:
        st = self.stepper
        if st.row:
            st.chunk[:st.row].tofile(self._sig_file)
            self._sig_file.flush()
            self._rows_total += st.row
            st.row = 0

    def _start_plant(self) -> None:
        """The first events on the bus's clock: the FMU's first step, the fault schedule, every
        node's first poll at t = 0."""
        if not self.torque_ports:     # (torque inputs are latched by the law, per sub-step)
            self.stepper.latch()
        self.model.call_at(self.h_ns, self.stepper.step)
        self._schedule_faults()
        for entry in self.nodes:     # start every node (first poll at t = 0)
            group = entry.get("group")
            if "host" in entry:
                self.model.call_at(0, entry["host"].start)
            elif group.nodes[0] is entry["node"]:
                group.start()
        self.plant_started = True

    def _on_member_joined(self, m) -> None:
        if self.t_joined is None:
            self.t_joined = time.monotonic()      # the run's wall clock starts here (lockstep:
            self.cpu_joined = time.process_time()  # before it, the controller was starting up)
            if self.start_on_join:
                # (a join hook runs before the member's WELCOME: it gets the new epoch)
                self.server.restart_clock()
                self._start_plant()
            if self.opt.external:
                print(f"m03 cosim: {m.name} (pid {m.pid or '?'}) joined: the run starts",
                      file=sys.stderr, flush=True)
        if self.opt.external:   # who drove the run: summary.json's participants.drivers
            self._drivers[m.id] = {"name": m.name, "pid": m.pid,
                                   "joined_s": self.model.now() * 1e-9}
            self.participants.setdefault("drivers", []).append(self._drivers[m.id])

    def _on_member_gone(self, m, why: str, now_ns: int) -> None:
        """A member over the socket left: if it was the only one (the controller), note the bus
        time; the run goes on for GRACE_AFTER_DEATH (the motors' watchdogs act meanwhile)
        unless it left at the end."""
        if m.id in self._drivers:
            info = m.info()
            self._drivers.pop(m.id).update(
                left_s=now_ns * 1e-9, left=why,
                **{k: info[k] for k in ("tx_frames", "rx_frames", "rx_overflow", "dropped")})
        if m.local or self.model.remote:
            return
        if self.opt.external and not self.steps_done:
            return   # a driver started by hand may leave and come back: the run goes on
        if self.steps_done:
            # the end: nothing may move the bus any more (in lockstep in-process members alone
            # would let time run on)
            self.config.start_members = 1 << 30
            self.all_left = True
            return
        self.left_at_ns = now_ns
        self.left_why = why
        if self.k < self.n_steps:
            self.model.call_at(now_ns + int(GRACE_AFTER_DEATH * 1e9), self._grace_over)

    def _leave_time_over(self, t_ns: int) -> None:
        """LEAVE_AFTER_END after the last step: who is still on the bus over the socket is
        disconnected (the loop ends, the server closes) and named in the summary."""
        stayed = [m.name for m in self.model.by_id.values() if not m.local]
        if stayed:
            self.outstayed = stayed
            self.config.start_members = 1 << 30   # (lockstep: time stops here)

    def _grace_over(self, t_ns: int) -> None:
        self._stop_steps()
        # the end: nothing may move the bus any more, as at a normal end (else lockstep time
        # would run on with the in-process members alone until the loop looks, and the bus's
        # statistics would cover however far it got)
        self.config.start_members = 1 << 30

    # -- scheduled faults (bus time) ------------------------------------------------------------------
    def _schedule_faults(self) -> None:
        """Every fault of the schedule as an event on the bus's clock: the bus's fault set is
        recomputed at each window's start and end (bus_faults.faults_at over the wiring's
        [bus] faults), motor faults and the controller's kill happen at their time."""
        evs = self.fault_events
        times = sorted({e.at for e in evs if e.kind == "bus"}
                       | {e.until for e in evs if e.kind == "bus" and e.until is not None})
        for t in times:
            self.model.call_at(_ns(t), lambda t_ns, t=t: self._apply_bus_faults(t, t_ns))
        for e in evs:
            if e.kind != "bus":
                self.model.call_at(_ns(e.at), lambda t_ns, e=e: self._fire(e, t_ns))

    def _apply_bus_faults(self, t: float, t_ns: int) -> None:
        if self.steps_done:
            return
        active = faults_at(self.bound.bus.get("faults") or {}, self.fault_events, t)
        if "controller" in active.get("bus_off", []):   # the member(s) over the socket
            off = [n for n in active["bus_off"] if n != "controller"]
            off += [f"#{m.id}" for m in self.model.by_id.values() if not m.local]
            active["bus_off"] = off
        self.model.set_faults(active)
        self.fault_log.append({"t": t_ns / 1e9, "event": "bus faults", "active": active})
        log.info("t = %.6f s: bus faults now %s", t_ns * 1e-9, active)

    def _fire(self, e, t_ns: int) -> None:
        if self.steps_done:
            return
        entry = {"t": t_ns / 1e9, "event": e.describe()}
        if e.kind == "motor":
            port = next(p for p in self.motors if p.binding.name == e.motor)
            port.node.inject_fault(e.motor_fault)
            for n in self.nodes:
                if n["node"] is port.node:
                    n["host"].reschedule()
        elif e.kind == "kill":
            proc = self._proc
            if proc is None or proc.poll() is not None:
                entry["note"] = "the controller had already ended"
            else:
                os.kill(proc.pid, getattr(signal, e.signal))
                entry["pid"] = proc.pid
        self.fault_log.append(entry)
        log.info("t = %.6f s: %s", t_ns * 1e-9, entry["event"])

    # -- traffic ---------------------------------------------------------------------------------
    def _flush_frames(self) -> None:
        """Append the frames recorded so far to ``can.frames`` (raw: end of frame ns + struct
        can_frame, 24 bytes each; the run's own loop writes no text). ``can.log`` is made from it
        at the end by python-can's writer."""
        if self._frame_record is not None:
            self._write_frames(self._frame_record.records)

    def _write_frames(self, records: bytearray) -> None:
        if not records:
            return
        self._raw_can.write(records)
        self._raw_can.flush()
        records.clear()

    def _latency(self) -> Series:
        """The command->reply latencies (ns): the frame record's (none before the run began)."""
        return self._frame_record.latency if self._frame_record is not None else Series()

    def latency_samples(self) -> array:
        """The command->reply latencies (ns) kept for percentiles."""
        return self._latency().sample

    # -- the run ---------------------------------------------------------------------------------
    def run(self, late_signals: str = "restore") -> dict:
        """Run to the end (or until it ends early), write the run folder, return the summary.
        Meanwhile SIGINT, SIGTERM and SIGHUP end the run (the folder is still written) and,
        while it is written, are only noted. Afterwards ``late_signals`` "restore" gives the
        caller's handlers back; "ignore" (``m03 cosim``, a process that only has the summary to
        print) ignores them from then on, so a late one cannot kill it once the folder exists.

        ``RunOptions.cpu``: the master runs on that CPU for the run (its affinity is given back
        after it) and the controller it starts inherits it. In lockstep the two run one after
        the other, never at once, so one CPU loses no parallelism, and each hand-over is then a
        switch on that CPU instead of a wake-up of another, idle one (on a VM a halted vCPU's
        wake-up goes through the hypervisor: tests/bench/README.md)."""
        if late_signals not in ("restore", "ignore"):
            raise ValueError(f"late_signals {late_signals!r}: 'restore' or 'ignore'")
        affinity = None
        self._unpinned_cpus = set()      # the CPUs the master had but the one it runs on
        if self.opt.cpu is not None:
            affinity = os.sched_getaffinity(0)
            os.sched_setaffinity(0, {self.opt.cpu})
            self._unpinned_cpus = affinity - {self.opt.cpu}
        try:
            return self._run(late_signals)
        finally:
            if affinity is not None:
                os.sched_setaffinity(0, affinity)

    def _run(self, late_signals: str) -> dict:
        out = Path(self.opt.out)
        own_dir = self.opt.socket_dir is None and not self.opt.external
        sock_dir = None if own_dir else str(bp.socket_dir(self.opt.socket_dir))
        if sock_dir is not None:   # a shared socket folder: a channel taken is refused up front
            taken = Path(sock_dir) / f"{self.config.channel}.sock"
            if bp.server_listens(taken):
                raise CosimError(f"a bus server already runs on channel {self.config.channel!r} "
                                 f"({taken}): another run, m03 can-bus or m03 motors; stop it, "
                                 f"or give another --socket-dir or [bus] channel")
        _prepare_run_folder(out)
        if sock_dir is None:
            sock_dir = tempfile.mkdtemp(prefix=SOCKET_DIR_PREFIX)
        self.own_socket_dir = sock_dir if own_dir else None   # (removed at the end; --recover)
        self.socket_path = Path(sock_dir) / f"{self.config.channel}.sock"
        t_wall0 = time.monotonic()
        self.stepper = FmuStepper(self.n_steps, self.h, self.h_ns, self.opt.record_every)
        self.sensor_groups = []      # (made with the nodes; told when the plant stops)
        self.t_joined = self.cpu_joined = None
        self.left_at_ns = None       # bus time the controller's connection closed
        self.all_left = False
        self.outstayed: list[str] = []   # still on the bus LEAVE_AFTER_END after the end
        self.loop_wall = self.loop_cpu = self.startup_wall = None   # set by the loop
        self._rows_total = 0
        self.participants: dict[str, dict | list] = {}
        self._drivers: dict[int, dict] = {}   # --external: the record of each driver on the bus
        self.fault_log: list[dict] = []   # the scheduled faults as they happened (bus time)
        self._proc = None
        self._stats_at_end = None    # bus statistics taken when the bus had to close early
        self.start_on_join = False   # realtime with a controller: the plant starts at the join
        self.plant_started = False   # its first events are on the bus's clock
        self.t_listening = None      # wall time the socket listened (external: the wait)
        self._fmu_log = None         # fmu.log, open while the FMU may log
        proc = None
        ctrl_out = None
        loop_left = False            # the loop ended by itself (not by an exception)
        handlers = _interrupt_on_signals()
        try:
            # every message the FMU logs, a line each as it comes (line-buffered: each reaches
            # the OS at once, so a master that dies in the FMU keeps them)
            self._fmu_log = open(out / "fmu.log", "w", buffering=1, encoding="utf-8")
            self._fmu_log.write(LOG_FILE_HEADER)
            self._build(sock_dir)
            # every frame for can.frames, and the command->reply latency: by a frame's struct
            # can_frame ID (standard frames, data or remote), a motor's command (its ID) or a
            # reply (REPLY); other frames are only recorded
            roles = {}
            if self.motors:
                reply_id = self.motors[0].node.config.reply_id
                roles[reply_id] = roles[reply_id | CAN_RTR_FLAG] = REPLY
            for p in self.motors:
                i = p.binding.can_id
                roles[i] = roles[i | CAN_RTR_FLAG] = i
            self._frame_record = FrameRecord(roles, RAW_FRAMES, self._write_frames)
            self.model.frame_hooks.append(self._frame_record)
            self.columns = ["time", *self.out_names, *[f"{n}" for n, _vr, _t in self.inputs]]
            self._attach_stepper()
            self._sig_file = open(out / "signals.f64", "wb")
            (out / "signals.columns.json").write_text(json.dumps(self.columns))
            (out / STARTED).write_text(json.dumps(self._started(), indent=1))
            self._raw_can = open(out / "can.frames", "wb")
            self.stepper.record(0)
            # realtime with a controller: the bus clock and the plant start when it joins
            # (_on_member_joined); otherwise now (lockstep time stays at 0 until it joins)
            self.start_on_join = self._starts_on_join()
            if not self.start_on_join:
                self._start_plant()
            self.server.begin()
            if self.opt.external:    # (only now: the socket listens, a driver can bind)
                when = ("the bus clock and the plant run from now on" if self.opt.start_now
                        else "the bus clock and the plant start when it joins"
                        if self.start_on_join else "time starts when it joins")
                print(f"m03 cosim: waiting for a controller: can.Bus(interface='can_emulator', "
                      f"channel='{self.config.channel}') with M03_CAN_DIR={sock_dir} "
                      f"({self.opt.clock}: {when}; " + (
                          "no time limit)" if math.isinf(self.opt.join_timeout) else
                          f"at most {self.opt.join_timeout:g} s)"),
                      file=sys.stderr, flush=True)
            self.t_listening = time.monotonic()
            if self.opt.controller:
                ctrl_out = open(out / "controller.out", "w")
                env = dict(os.environ, **self.opt.controller_env, M03_CAN_DIR=sock_dir,
                           PYTHONUNBUFFERED="1")
                if self._unpinned_cpus:
                    # (it inherits the master's CPU; its log's writer process takes the others
                    # the master had: m03_ctrl/log.py)
                    env["M03_CTRL_LOG_CPUS"] = ",".join(map(str, sorted(self._unpinned_cpus)))
                env["CAN_CONFIG"] = _with_batch_sends(env.get("CAN_CONFIG"))
                # (the children's CPU counted from here: poll() in the loop may reap the
                # controller before _stop_process looks)
                children_cpu0 = _children_cpu()
                try:
                    proc = subprocess.Popen(self.opt.controller, stdout=ctrl_out,
                                            stderr=subprocess.STDOUT, env=env,
                                            cwd=self.opt.controller_cwd, start_new_session=True)
                except OSError as exc:
                    raise CosimError(f"cannot start the controller {self.opt.controller[0]!r}: "
                                     f"{exc}") from None
                self.participants["controller"] = {"command": self.opt.controller,
                                                   "pid": proc.pid}
                self._proc = proc
            cpu0 = time.process_time()
            # what the set-up made (FMU, nodes, imports) is kept out of the cyclic garbage
            # collector's scans while the loop runs (~5 % of the loop's CPU otherwise, a full
            # collection pausing it for tens of ms); unfrozen after it
            gc.collect()
            gc.freeze()
            try:
                self._loop(proc, t_wall0)
                loop_left = True
            finally:
                gc.unfreeze()
            self.loop_cpu = time.process_time() - (self.cpu_joined or cpu0)
        except (FmuError, CosimError) as exc:
            self._end(str(exc), early=True)
        except RuntimeError as exc:      # e.g. a bus server already runs on the channel
            self._end(f"could not start: {exc}", early=True)
        except KeyboardInterrupt as exc:   # SIGINT, or SIGTERM / SIGHUP (_interrupt_on_signals)
            self._end(f"interrupted ({getattr(exc, 'signal_name', 'SIGINT')})", early=True)
        except Exception as exc:   # noqa: BLE001 - a failed run still writes what it has
            bad = self._non_finite_outputs()
            if bad:   # the FMU's doing (a NaN no node can encode), not the master's: no traceback
                self._end(f"the FMU's output(s) {bad} at t = {self.k * self.h:.6f} s "
                          f"({type(exc).__name__}: {exc})", early=True)
            else:
                log.exception("co-simulation failed")
                self._end(f"master failed: {type(exc).__name__}: {exc}", early=True)
        finally:
            # from here on a further SIGINT/SIGTERM/SIGHUP must not cut the run folder short
            _defer_signals(handlers)
            try:
                if self.opt.external and self.t_joined is None and hasattr(self, "server"):
                    # (realtime --start-now runs the plant whether or not a driver came)
                    self._end("no controller joined the bus (--external)", early=True)
                wall = time.monotonic() - t_wall0
                if self.loop_wall is None:   # the loop never ran (or failed): the whole attempt
                    self.loop_wall = wall
                if proc is not None:
                    timeout = self.opt.controller_exit_timeout
                    if ((not loop_left or self.outstayed) and proc.poll() is None
                            and hasattr(self, "server")):
                        # nobody serves the bus any more, so the controller cannot finish on
                        # its own: its connection is closed (a wait it is in returns) and it
                        # gets a moment to exit before SIGTERM
                        self._stats_at_end = self.server.snapshot()
                        self.server.close()   # (once: it closes file descriptors)
                        timeout = 2.0
                    self.participants["controller"].update(_stop_process(
                        proc, timeout, children_cpu0))
                if ctrl_out is not None:
                    ctrl_out.close()
                summary = self._finish(out, wall)
                if own_dir:
                    shutil.rmtree(sock_dir, ignore_errors=True)
            finally:
                _restore_signals(handlers, ignore=late_signals == "ignore")
        return summary

    def _started(self) -> dict:
        """What ``m03 cosim --recover`` needs from a run whose master died before it wrote the
        folder (the raw files do not say it)."""
        return {"clock": self.opt.clock, "channel": self.config.channel,
                "fmu": str(self.fmu_path), "wiring": str(getattr(self.bound, "source", "")),
                "master_step_s": self.h, "duration_s": self.n_steps * self.h,
                "record_every": self.opt.record_every, "seed": self.config.seed,
                "socket_dir": self.own_socket_dir,
                "controller": ("external" if self.opt.external else self.opt.controller),
                "started_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
                "master_pid": os.getpid(), "master_start_ticks": _start_ticks(os.getpid())}

    def _non_finite_outputs(self) -> str:
        """The FMU outputs that are NaN or infinite now, named ('' when none, or before the FMU
        ran)."""
        y = getattr(self, "y", None)
        if y is None or not hasattr(self, "out_names"):
            return ""
        bad = [f"{self.out_names[i]} = {float(y[i])!r}" for i in np.flatnonzero(~np.isfinite(y))]
        return (", ".join(bad[:5]) + (f" and {len(bad) - 5} more" if len(bad) > 5 else "") +
                " not finite") if bad else ""

    def _loop(self, proc, t_wall0: float) -> None:
        bar = _progress(self.opt.progress, self.opt.duration)
        lockstep = self.opt.clock == "lockstep"
        last_v, last_progress = -1, time.monotonic()
        died_at = None
        end_ns = self.n_steps * self.h_ns
        next_check = 0.0
        next_flush = time.monotonic() + FLUSH_WALL_S
        while True:
            self.server.serve_once(max_block=0.02)
            if self.all_left or self.outstayed:
                break      # (the end: at once, not at the next check, up to 30 ms of wall later)
            now_wall = time.monotonic()
            if now_wall < next_check:
                continue
            next_check = now_wall + 0.01
            if now_wall >= next_flush:
                # (a run of few frames or rows would otherwise keep them in memory for many
                # seconds: lost to a SIGKILL)
                self._flush_signals()
                self._flush_frames()
                next_flush = now_wall + FLUSH_WALL_S
            t_ns = self._plant_ns()
            if ((self.opt.external or self.start_on_join) and self.t_joined is None
                    and now_wall - self.t_listening > self.opt.join_timeout):
                self._end(f"no controller joined the bus within {self.opt.join_timeout:g} s" +
                          (" (--external)" if self.opt.external else ""), early=True)
                break
            if bar is not None:
                bar.update(min(t_ns, end_ns) * 1e-9 - bar.n)
            if proc is not None and died_at is None and proc.poll() is not None:
                code = proc.returncode
                died_at = self.left_at_ns if self.left_at_ns is not None else t_ns
                if self.k < self.n_steps:
                    if self.left_at_ns is None:
                        # died before it joined: nothing will wait for it
                        self.config.start_members = 0
                        self.model.call_at(t_ns + int(GRACE_AFTER_DEATH * 1e9),
                                           self._grace_over)
                    how = (f"killed by signal {signal.Signals(-code).name}" if code < 0
                           else f"exited with code {code}")
                    self._end(f"controller {how} at t = {died_at * 1e-9:.4f} s (bus time it "
                              f"left the bus); simulated {GRACE_AFTER_DEATH:g} s more",
                              early=True, stop_steps=False)
            if died_at is not None and self.steps_done:
                break
            if self.steps_done and self.opt.external and not any(
                    not m.local for m in self.model.by_id.values()):
                break        # the driver left before the end (else lockstep time runs on)
            if self.steps_done and not self.opt.external and (proc is None
                                                              or proc.poll() is not None):
                break
            if lockstep:
                if t_ns != last_v:
                    last_v, last_progress = t_ns, now_wall
                elif (now_wall - last_progress > self.opt.stall_timeout and not self.steps_done
                      and not (self.opt.external and self.t_joined is None)):
                    who = [m.name for m in self.model.by_id.values()
                           if not m.local and m.waiting is None]
                    if self.t_joined is None:
                        why = "the controller never joined the bus"
                    else:
                        why = (f"member(s) {', '.join(who) or '?'} never waited (a program that "
                               f"sleeps on the wall clock needs --clock realtime)")
                    self._end(f"lockstep time stood still for {self.opt.stall_timeout:g} wall s: "
                              f"{why}", early=True)
                    break
                elif self.steps_done and now_wall - last_progress > self.opt.controller_exit_timeout:
                    break
            elif self.steps_done and self.opt.external:
                break
        t_end = time.monotonic()
        self.loop_wall = t_end - (self.t_joined or t_wall0)
        self.startup_wall = (self.t_joined - t_wall0) if self.t_joined else 0.0
        if bar is not None:
            bar.update(min(self._plant_ns(), end_ns) * 1e-9 - bar.n)   # (where the loop ended)
            bar.close()

    def _plant_ns(self) -> int:
        """The bus time the plant has reached (0 before it starts)."""
        return self.model.now() if self.plant_started else 0

    def _end(self, reason: str, early: bool, stop_steps: bool = True) -> None:
        if self.end_reason is None:
            self.end_reason = reason
            self.ended_early = early
            log.warning("co-simulation: %s", reason)
        if stop_steps:
            self._stop_steps()

    def _stop_steps(self) -> None:
        """The plant takes no more steps: the sensors stop sending (the motors still answer)."""
        self.stepper.done = True
        for group in self.sensor_groups:
            group.plant_stopped()

    # -- the run folder --------------------------------------------------------------------------
    def _finish(self, out: Path, wall: float) -> dict:
        sim_t = self.k * self.h
        files = {}
        if hasattr(self, "_sig_file"):
            self._flush_signals()
            self._sig_file.close()
            files["signals"] = _write_signals_csv(out, self.columns)
        if hasattr(self, "_raw_can"):
            self._flush_frames()
            self._raw_can.close()
            files["can_log"] = _write_can_log(out, self.config.channel)
        stats = None
        if hasattr(self, "server"):
            stats = self._stats_at_end or self.server.snapshot()
            (out / "bus_stats.json").write_text(json.dumps(stats, indent=1, allow_nan=True))
            files["bus_stats"] = "bus_stats.json"
            for entry in self.nodes:
                node = entry["node"]
                st = (node.stats.as_dict() if isinstance(node, AkNode) else
                      {"frames_sent": node.frames_sent, "send_errors": node.send_errors})
                self.participants.setdefault("nodes", {})[entry["member"].name] = st
            if self._stats_at_end is None:
                self.server.close()
        if hasattr(self, "fmu"):
            self.fmu.close()         # (what it logs while it terminates is in both logs)
            fmu_log = self.bound.fmu_log
            self.participants["fmu"] = {"file": str(self.fmu_path), "status":
                                        "failed" if self.end_reason and "FMU" in
                                        (self.end_reason or "") else "ok",
                                        "time": self.fmu.time,
                                        "log_categories": "all" if fmu_log == [] else fmu_log,
                                        "log": self.fmu.log.summary()}
            if self.fmu.log_file_error:
                self.problems.append(f"fmu.log: {self.fmu.log_file_error}; the messages after "
                                     f"it are not in it (only counted in summary.json)")
        if self._fmu_log is not None:
            self._fmu_log.close()
            files["fmu_log"] = "fmu.log"
        ctrl_log = out / "controller.csv"
        latency = self._latency()
        summary = {
            "status": "ended_early" if self.ended_early else "ok",
            "ended_early": self.ended_early,
            "reason": self.end_reason,
            "clock": self.opt.clock,
            "fmu": str(self.fmu_path),
            "master_step_s": self.h,
            "simulated_time_s": sim_t,
            "wall_time_s": self.loop_wall,
            "real_time_factor": (sim_t / self.loop_wall) if self.loop_wall else None,
            "master_cpu_time_s": self.loop_cpu,
            "cpu": self.opt.cpu,
            "compiled": compiled.status(),
            "startup_wall_time_s": self.startup_wall,
            "frames": stats["frames"] if stats else 0,
            "bus_load": stats.get("bus_load") if stats else None,
            "latency_command_to_reply_s": latency.summary() | {"n": latency.n},
            "participants": self.participants,
            "files": files,
        }
        if getattr(self, "fault_events", None):
            summary["faults"] = {"schedule": [e.describe() for e in self.fault_events],
                                 "applied": getattr(self, "fault_log", [])}
        if self.opt.clock == "realtime":
            summary["master_step_lateness_s"] = self._step_late.summary() | {"n": self._step_late.n}
        if self.outstayed:
            summary["disconnected_after_end"] = self.outstayed
        if files.get("signals"):
            summary["tracking"] = _tracking(out, self.motors)
        if ctrl_log.exists():
            files["controller_log"] = ctrl_log.name
        ctrl_summary = out / "controller.csv.summary.json"   # m03_ctrl's own counters
        if ctrl_summary.exists():
            try:
                cs = json.loads(ctrl_summary.read_text())
                summary["controller"] = {k: cs[k] for k in ("periods", "compute_us", "overruns",
                                                            "send_errors", "reason") if k in cs}
            except (ValueError, OSError) as exc:
                self.problems.append(f"controller summary: {exc}")
        if self.opt.figures and files.get("signals"):
            try:
                from .cosim_figures import write_figures
                files["figures"] = write_figures(out, self)
            except Exception as exc:   # noqa: BLE001 - figures must not lose the run
                self.problems.append(f"figures: {type(exc).__name__}: {exc}")
        if self.problems:
            summary["problems"] = self.problems
        (out / "summary.json").write_text(json.dumps(summary, indent=1, allow_nan=True,
                                                     default=str))
        (out / STARTED).unlink(missing_ok=True)    # (summary.json says all it said)
        return summary


# --------------------------------------------------------------------------------------------
# helpers
# --------------------------------------------------------------------------------------------

def _listens_to_nothing(t_ns: int, packed: bytes, flags: int) -> None:
    """The frame handler of a member that no frame reaches (no acceptance filter)."""


def _with_batch_sends(can_config: str | None) -> str:
    """python-can's ``CAN_CONFIG`` (JSON of extra ``can.Bus`` arguments, merged by ``can.Bus``)
    for the controller: lockstep sends batched into its waits (``batch_sends``, see
    :mod:`can_emulator.interface`: one datagram per control period instead of one per frame)
    unless it says otherwise. An unreadable CAN_CONFIG is passed on as it is (python-can reports
    it)."""
    try:
        cfg = json.loads(can_config) if can_config else {}
    except ValueError:
        return can_config
    if not isinstance(cfg, dict):
        return can_config
    cfg.setdefault("batch_sends", True)
    return json.dumps(cfg)


def _whole_steps(duration: float, h: float) -> int:
    """The number of master steps of ``duration``: it must be a whole number of steps ``h``
    (to float noise, e.g. 6.0 s of 0.001 s steps), else the run would end at another time than
    the one asked for (a CosimError naming the two nearest durations that are)."""
    steps = duration / h
    n = round(steps)
    if n >= 1 and math.isclose(n * h, duration, rel_tol=1e-9, abs_tol=0.0):
        return n
    below, above = max(1, math.floor(steps)) * h, max(1, math.ceil(steps)) * h
    nearest = (f"{below:.12g} s" if math.isclose(below, above) else
               f"{below:.12g} s or {above:.12g} s")
    raise CosimError(f"duration {duration:g} s: not a whole number of master steps "
                     f"({h:g} s, the wiring's [fmu] step): {steps:.6g} steps; give {nearest}")


def _ns(t: float) -> int:
    return int(round(t * 1e9))


def _figure_specs(source) -> list[dict]:
    """The wiring's ``[[figure]]`` tables: file, title, ylabel, signals (name patterns), derived
    ({name: {a, b, scale}} = scale * (a - b))."""
    if source is None or not Path(source).is_file():
        return []
    specs = tomllib.loads(Path(source).read_text(encoding="utf-8")).get("figure", [])
    out = []
    for i, spec in enumerate(specs):
        if not isinstance(spec, dict) or not str(spec.get("file", "")).endswith(".png"):
            raise CosimError(f"{source}: figure[{i}]: needs file = \"NAME.png\"")
        out.append(spec)
    return out


def _is_run_folder(out: Path) -> bool:
    """A run's folder: its summary or its signal columns, or (a master killed while the FMU
    initialised) only the master's fmu.log."""
    if (out / "summary.json").exists() or (out / "signals.columns.json").exists():
        return True
    try:
        with open(out / "fmu.log", encoding="utf-8", errors="replace") as f:
            return f.readline() == LOG_FILE_HEADER
    except OSError:
        return False


def _prepare_run_folder(out: Path) -> None:
    """An empty folder, or a previous run folder (replaced); anything else is refused."""
    if out.exists():
        if not out.is_dir():
            raise CosimError(f"--out {out}: exists and is not a folder")
        contents = list(out.iterdir())
        if contents and not _is_run_folder(out):
            raise CosimError(f"--out {out}: a non-empty folder that is not a run folder; "
                             f"give a new or empty folder")
        shutil.rmtree(out)
    out.mkdir(parents=True)


def _write_signals_csv(out: Path, columns: list[str]) -> str | None:
    """``signals.f64`` (raw rows) -> ``signals.npy`` and ``signals.csv``, a chunk of rows at a
    time (memory stays bounded however long the run)."""
    raw = out / "signals.f64"
    rows = raw.stat().st_size // (8 * len(columns))
    shape = (rows, len(columns))
    npy = np.lib.format.open_memmap(out / "signals.npy", mode="w+", dtype=np.float64,
                                    shape=shape)
    if rows:
        data = np.memmap(raw, dtype=np.float64, mode="r", shape=shape)
    with open(out / "signals.csv", "w") as f:
        f.write(",".join(columns) + "\n")
        for i in range(0, rows, _CHUNK_ROWS):
            block = np.array(data[i:i + _CHUNK_ROWS])
            npy[i:i + len(block)] = block
            np.savetxt(f, block, delimiter=",", fmt="%.10g")
    npy.flush()
    del npy
    if rows:
        del data
    raw.unlink()
    return "signals.csv"


def _write_can_log(out: Path, channel: str) -> str:
    """``can.frames`` -> ``can.log`` (candump format) with python-can's writer; the raw file goes."""
    raw = out / "can.frames"
    with open(raw, "rb") as src, open(out / "can.log", "w") as f:
        w = can.CanutilsLogWriter(f, channel=channel)
        while True:   # a chunk at a time: memory stays bounded however long the run
            data = src.read(_CHUNK_ROWS * RECORD.size)
            n = len(data) // RECORD.size
            if not n:
                break
            for eof, packed in RECORD.iter_unpack(data[:n * RECORD.size]):
                can_id, dlc, payload = _CAN_FRAME.unpack(packed)
                ext = bool(can_id & CAN_EFF_FLAG)
                w.on_message_received(can.Message(
                    timestamp=eof * 1e-9, arbitration_id=can_id & (0x1FFFFFFF if ext else 0x7FF),
                    is_extended_id=ext, is_remote_frame=bool(can_id & CAN_RTR_FLAG), dlc=dlc,
                    data=payload[:dlc], channel=channel, check=False))
        w.stop()
    raw.unlink()
    return "can.log"


def recover(run: Path) -> dict:
    """Make the run folder's products from the raw files a master left when it died before it
    could write them (SIGKILL, a crash inside an FMU): ``signals.f64`` -> ``signals.csv`` /
    ``.npy``, ``can.frames`` -> ``can.log``, and a ``summary.json`` of what can be known from
    them (``recovered``, ``ended_early``, the end unknown). Returns that summary; CosimError
    when the folder is not a run folder or has nothing to recover."""
    run = Path(run)
    if not (run / "signals.columns.json").is_file():
        raise CosimError(f"--recover {run}: not a run folder (no signals.columns.json)")
    if (run / "summary.json").exists():
        raise CosimError(f"--recover {run}: a complete run folder (summary.json is there); "
                         f"nothing to recover")
    columns = json.loads((run / "signals.columns.json").read_text())
    started_file = run / STARTED
    started = json.loads(started_file.read_text()) if started_file.is_file() else {}
    pid = started.get("master_pid")
    if pid and started.get("master_start_ticks") is not None and \
            _start_ticks(pid) == started["master_start_ticks"]:
        raise CosimError(f"--recover {run}: its master (pid {pid}) still runs; it writes the "
                         f"folder itself when it ends")
    _remove_dead_socket_dir(started.get("socket_dir"), started.get("channel") or "m03")
    files = {}
    if (run / "signals.f64").exists():
        files["signals"] = _write_signals_csv(run, columns)
    elif (run / "signals.npy").exists():   # (died while writing the folder, after that file)
        files["signals"] = "signals.csv"
    channel = started.get("channel") or "m03"
    if (run / "can.frames").exists():
        files["can_log"] = _write_can_log(run, channel)
    elif (run / "can.log").exists():
        files["can_log"] = "can.log"
    if not files:
        raise CosimError(f"--recover {run}: neither signals.f64 nor can.frames is there")
    rows = np.load(run / "signals.npy", mmap_mode="r") if files.get("signals") else None
    frames, last_frame = 0, None
    if files.get("can_log"):
        with open(run / "can.log") as f:
            for line in f:
                frames += 1
                last_frame = line
    for key, name in (("controller_log", "controller.csv"), ("controller_out", "controller.out"),
                      ("fmu_log", "fmu.log")):
        if (run / name).exists():
            files[key] = name
    summary = {
        "status": "ended_early",
        "ended_early": True,
        "recovered": True,
        "reason": "recovered from the raw files (m03 cosim --recover): the master ended "
                  "without writing its run folder (killed or crashed); how the run ended is "
                  "unknown",
        "clock": started.get("clock"),
        "fmu": started.get("fmu"),
        "master_step_s": started.get("master_step_s"),
        "planned_duration_s": started.get("duration_s"),
        # the last row on disk (see SIGNAL_ROWS: at most ~FLUSH_WALL_S of wall time old)
        "simulated_time_s": float(rows[-1, 0]) if rows is not None and len(rows) else 0.0,
        "signal_rows": int(len(rows)) if rows is not None else 0,
        "frames": frames,
        "last_frame_s": float(last_frame.split(")")[0].lstrip("(")) if last_frame else None,
        "started": started or None,
        "unknown": ["wall and CPU time", "bus statistics (bus_stats.json)", "latencies",
                    "participants' exits", "figures"],
        "files": files,
    }
    del rows
    if files.get("signals"):
        try:   # tracking needs the motors' bindings: the wiring and FMU the run started with
            from types import SimpleNamespace
            from .wiring import load_wiring
            bound = load_wiring(started["wiring"]).bind(fmu_path=started["fmu"])
            summary["tracking"] = _tracking(run, [SimpleNamespace(binding=mb)
                                                  for mb in bound.motors])
        except Exception as exc:   # noqa: BLE001 - moved or changed since: tracking unknown
            summary["unknown"].append(f"tracking ({type(exc).__name__}: {exc})")
    (run / "summary.json").write_text(json.dumps(summary, indent=1, allow_nan=True, default=str))
    started_file.unlink(missing_ok=True)
    return summary


def _remove_dead_socket_dir(folder: str | None, channel: str) -> None:
    """The temporary socket folder of a master that died (it removes it when it ends): its
    bus socket, then the folder, if that is all it holds (anything else stays)."""
    if not folder or not Path(folder).name.startswith(SOCKET_DIR_PREFIX):
        return
    try:
        (Path(folder) / f"{channel}.sock").unlink(missing_ok=True)
        Path(folder).rmdir()
    except OSError:          # gone already, or holding something else: left as it is
        pass


def _start_ticks(pid: int) -> int | None:
    """When process ``pid`` started (Linux: clock ticks since boot, /proc/PID/stat field 22),
    which tells it from a later process given the same pid; None when unknown or gone."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
        return int(stat.rsplit(")", 1)[1].split()[19])
    except (OSError, IndexError, ValueError):
        return None


def load_signals(run: Path) -> dict[str, np.ndarray]:
    """A run folder's signals by column name."""
    run = Path(run)
    columns = json.loads((run / "signals.columns.json").read_text())
    data = np.load(run / "signals.npy")
    return {c: data[:, i] for i, c in enumerate(columns)}


def _tracking(out: Path, motors) -> dict:
    """Per motor: commanded position vs the motor's angle (SI at the shaft), over the samples
    in which the motor was enabled."""
    sig = load_signals(out)
    res = {}
    for port in motors:
        mb = port.binding
        pv = mb.command.get("p_des")
        qv = mb.state.get("q")
        if pv is None or qv is None or pv.name not in sig or qv.name not in sig:
            continue
        p = pv.from_fmu(sig[pv.name])     # recorded as the FMU got it; SI at the shaft here
        q = qv.from_fmu(sig[qv.name])
        en = mb.command.get("enable")
        mask = (en.from_fmu(sig[en.name]) > 0.5 if en is not None and en.name in sig
                else np.ones(len(p), bool))
        kp = mb.command.get("kp")
        if kp is not None and kp.name in sig:
            mask &= kp.from_fmu(sig[kp.name]) > 0   # zero stiffness: not tracking
        if not mask.any():
            res[mb.name] = {"samples": 0}
            continue
        e = p[mask] - q[mask]
        res[mb.name] = {"rms_rad": float(np.sqrt(np.mean(e * e))),
                        "max_abs_rad": float(np.max(np.abs(e))), "samples": int(mask.sum())}
    return res


class _Interrupted(KeyboardInterrupt):
    """SIGTERM or SIGHUP to the master: the run ends as on Ctrl-C (its folder written)."""

    def __init__(self, signal_name: str):
        super().__init__(signal_name)
        self.signal_name = signal_name


_END_SIGNALS = ("SIGINT", "SIGTERM", "SIGHUP")


def _interrupt_on_signals() -> dict | None:
    """While a run loops, SIGTERM and SIGHUP (``timeout``, a CI job cancelled, a closed
    terminal) end it as SIGINT does: the run folder is still written. Only in the main thread
    (Python lets only it set handlers); the previous handlers are returned for
    ``_restore_signals``."""
    import threading
    if threading.current_thread() is not threading.main_thread():
        return None
    def raise_interrupt(signum, _frame):
        raise _Interrupted(signal.Signals(signum).name)
    previous = {name: signal.getsignal(getattr(signal, name)) for name in _END_SIGNALS}
    for name in _END_SIGNALS[1:]:
        if previous[name] == signal.SIG_DFL:   # (an ignored one stays ignored: nohup)
            signal.signal(getattr(signal, name), raise_interrupt)
    return previous


def _defer_signals(handlers: dict | None) -> None:
    """While the run folder is written: a further SIGINT/SIGTERM/SIGHUP only says so (SIGKILL
    still abandons it)."""
    if handlers is None:
        return
    def note(signum, _frame):
        print(f"m03 cosim: {signal.Signals(signum).name}: still writing the run folder (it keeps "
              f"what was recorded; SIGKILL abandons it)", file=sys.stderr, flush=True)
    for name in _END_SIGNALS:
        if handlers[name] != signal.SIG_IGN:
            signal.signal(getattr(signal, name), note)


def _restore_signals(handlers: dict | None, ignore: bool = False) -> None:
    """The handlers from before the run back (``ignore``: SIG_IGN instead)."""
    if handlers is None:
        return
    for name, handler in handlers.items():
        if ignore:
            handler = signal.SIG_IGN
        signal.signal(getattr(signal, name), handler if handler is not None else signal.SIG_DFL)


def _children_cpu() -> float:
    """CPU seconds (user + system) of this process's children reaped so far."""
    import resource
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def _stop_process(proc: subprocess.Popen, timeout: float, children_cpu0: float) -> dict:
    """Wait for a participant process, then SIGTERM, then SIGKILL; its exit status and its CPU
    time (with its own reaped children's, e.g. the controller's log writer): the children's CPU
    since ``children_cpu0``, taken just before it was started (the master starts no other
    process meanwhile)."""
    forced = None
    try:
        proc.wait(timeout)
    except subprocess.TimeoutExpired:
        forced = "SIGTERM"
        proc.terminate()
        try:
            proc.wait(5)
        except subprocess.TimeoutExpired:
            forced = "SIGKILL"
            proc.kill()
            proc.wait()
    code = proc.returncode
    info = {"returncode": code,
            "cpu_time_s": _children_cpu() - children_cpu0,
            "exit": (f"killed by signal {signal.Signals(-code).name}" if code < 0
                     else f"exited with code {code}")}
    if forced:
        info["stopped_by_master"] = forced
    return info


def _progress(enabled: bool, total: float):
    if not enabled:
        return None
    try:
        from tqdm import tqdm
    except ImportError:
        return None
    # disable=None: no bar when stderr is not a terminal (CI logs, pipes)
    return tqdm(total=total, unit="sim s", disable=None, mininterval=0.5, file=sys.stderr,
                bar_format="{l_bar}{bar}| {n:.2f}/{total:.2f} sim s [{elapsed}<{remaining}]")


# --------------------------------------------------------------------------------------------
# command line: m03 cosim
# --------------------------------------------------------------------------------------------

def _parser():
    import argparse
    p = argparse.ArgumentParser(
        prog="m03 cosim",
        usage="m03 cosim --wiring WIRING --out RUN [options]\n       m03 cosim --recover RUN",
        description="Co-simulate a plant FMU behind emulated AK80-9 motors and sensor nodes on "
                    "the virtual CAN bus, with the controller in its own process (fmpy steps "
                    "the FMU). Writes one run folder.")
    p.add_argument("--wiring", help="wiring file (TOML; can_emulator/WIRING.md), or the name of a "
                                    "shipped one (m03, joint_bench, ...); required")
    p.add_argument("--out", type=Path, help="run folder to write; required")
    p.add_argument("--recover", type=Path, metavar="RUN",
                   help="instead of a run: make the run folder RUN of a master that died (killed, "
                        "crashed) from its raw files: signals, CAN log, a summary.json marked "
                        "recovered")
    p.add_argument("--clock", choices=bp.CLOCKS, default=None,
                   help="lockstep (virtual time, deterministic) or realtime (wall clock); "
                        "default: the wiring's [bus] clock, else lockstep")
    p.add_argument("--duration", type=float, default=None,
                   help="simulated seconds, a whole number of master steps (the wiring's "
                        "[fmu] step; another is refused); default: the wiring's [fmu] "
                        "stop_time, else 5")
    p.add_argument("--seed", type=int, default=None, help="seed of the bus's fault generator "
                                                          "(default: the wiring's)")
    p.add_argument("--fmu", default=None, help="use this FMU file instead of the wiring's")
    p.add_argument("--fmu-log", nargs="?", const="", default=None, metavar="CATEGORIES",
                   help="switch the FMU's debug logging on for this run: every category it "
                        "declares, or the comma-separated CATEGORIES (instead of the wiring's "
                        "[fmu] log); its messages go to fmu.log in the run folder")
    p.add_argument("--build-dir", default=None,
                   help="where a wiring's [fmu] model is built (default $M03_FMU_DIR or build/fmu)")
    p.add_argument("--external", action="store_true",
                   help="start no controller: wait for one started by hand on the bus "
                        "(interface can_emulator, the channel printed, M03_CAN_DIR printed); "
                        "time starts when it joins (see --start-now, --join-timeout)")
    p.add_argument("--join-timeout", type=float, default=120.0, metavar="S",
                   help="--external, or realtime (the plant waits for the controller): wall "
                        "seconds to wait for it to join; then the run ends early saying so "
                        "(default 120; inf: no limit)")
    p.add_argument("--start-now", action="store_true",
                   help="realtime: start the bus clock and the plant at once, so the "
                        "controller joins a running plant (default: they start when it joins, "
                        "at bus time 0)")
    p.add_argument("--socket-dir", default=None,
                   help="folder of the bus socket (default: a private one; with --external the "
                        "usual $M03_CAN_DIR / $XDG_RUNTIME_DIR/m03-can / /tmp/m03-can-UID)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--no-figures", action="store_true", help="no figures")
    p.add_argument("--fault", action="append", default=[], metavar="TABLE",
                   help="a scheduled fault as an inline TOML table, e.g. '{at = 2, until = 2.5, "
                        "loss = 0.1}', '{at = 3, bus_off = [\"knee_r\"], until = 3.1}', "
                        "'{at = 1, motor = \"knee_l\", motor_fault = \"over_temperature\"}', "
                        "'{at = 4, kill_controller = \"SIGKILL\"}' (repeatable; after the "
                        "wiring's [[fault]] tables; can_emulator/COSIM.md)")
    p.add_argument("--cpu", default=None, metavar="N|auto",
                   help="run the master and the controller it starts on CPU N (auto: the "
                        "lowest this process may use): lockstep runs them one after the other, "
                        "so one CPU loses nothing and saves each hand-over a cross-CPU wake-up")
    p.add_argument("--record-every", type=int, default=1, metavar="N",
                   help="signals: one row every N master steps (default 1; long runs)")
    p.add_argument("--controller", nargs=argparse.REMAINDER, default=None, metavar="CMD",
                   help="the controller's command line (the rest of the arguments; placeholders "
                        "{channel} {interface} {duration} {log} {run} {seed} {python} {wiring} "
                        "{wiring_dir}); "
                        "default: the wiring's [controller] command")
    return p


def end_process(code: int):
    """End this process after a run with exit status ``code``: Python's own exit handlers run
    (logging's shutdown among them), the standard streams are flushed, then the process ends
    without the C libraries' exit code. An FMU's binary may bring its own, and pythonfmu's FMUs
    finalize their embedded interpreter there, reading memory the exit has already freed
    (valgrind shows it), which glibc sometimes answers by aborting a run that has finished (exit
    status -6 instead of the run's). Every file a run writes is closed when :func:`main` or
    :meth:`CoSimulation.run` returns. (For a process that does nothing else after its run: a
    thread still running is not waited for.)"""
    import atexit
    atexit._run_exitfuncs()
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):   # (closed, or its reader gone)
            pass
    os._exit(code)


def main(argv: list[str] | None = None) -> int:
    """``m03 cosim``: one co-simulation run: an FMU behind emulated CAN nodes, the controller in its own process.

    Exit 0 when it ran to the end, 1 when it ended early (the run folder says why), 2 when it
    could not start."""
    from .wiring import WiringError, find_wiring, load_wiring, log_categories, log_request
    parser = _parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="m03 cosim: %(message)s")
    if args.recover is not None:
        if args.wiring or args.out:
            parser.error("--recover RUN: the run folder is RUN (no --wiring, no --out)")
        return _recover_main(args.recover)
    missing = [flag for flag, value in (("--wiring", args.wiring), ("--out", args.out))
               if value is None]
    if missing:
        parser.error(f"the following arguments are required: {', '.join(missing)}")
    try:
        wiring = load_wiring(find_wiring(args.wiring))
        fmu = Path(args.fmu) if args.fmu else wiring.fmu_path(args.build_dir)
        bound = wiring.bind(fmu_path=fmu)
    except (WiringError, OSError) as exc:
        print(f"m03 cosim: {exc}", file=sys.stderr)
        return 2
    if args.fmu_log is not None:
        try:
            request = log_request([c.strip() for c in args.fmu_log.split(",")]
                                  if args.fmu_log else True)
            bound.fmu_log = log_categories(request, bound.log_categories, fmu.name)
        except ValueError as exc:
            print(f"m03 cosim: --fmu-log {args.fmu_log}: {exc}", file=sys.stderr)
            return 2
    faults = []
    for text in args.fault:
        try:
            faults.append(tomllib.loads(f"fault = {text}")["fault"])
        except tomllib.TOMLDecodeError as exc:
            print(f"m03 cosim: --fault {text!r}: not an inline TOML table ({exc})",
                  file=sys.stderr)
            return 2
    clock = args.clock or bound.bus.get("clock") or "lockstep"
    cpu = None
    if args.cpu is not None:
        try:
            cpu = min(os.sched_getaffinity(0)) if args.cpu == "auto" else int(args.cpu)
        except ValueError:
            print(f"m03 cosim: --cpu {args.cpu!r}: a CPU number or auto", file=sys.stderr)
            return 2
    duration = args.duration if args.duration is not None else (bound.stop_time or 5.0)
    out = args.out.resolve()
    values = dict(channel=bound.bus.get("channel") or "m03", interface="can_emulator",
                  duration=f"{duration:g}", log=str(out / "controller.csv"), run=str(out),
                  seed=str(args.seed if args.seed is not None else bound.bus.get("seed", 0)))
    controller = None
    ctrl_cwd, ctrl_env = None, {}
    if not args.external:
        try:
            if args.controller:
                controller = [part.format(**values, python=sys.executable,
                                          wiring=str(bound.source),
                                          wiring_dir=str(Path(bound.source).parent))
                              for part in args.controller]
            elif bound.controller.get("command"):
                controller = bound.controller_command(**values)
                ctrl_cwd = bound.controller.get("cwd")
                ctrl_env = bound.controller.get("env") or {}
        except (KeyError, IndexError, ValueError) as exc:
            print(f"m03 cosim: controller command: unknown placeholder {exc}", file=sys.stderr)
            return 2
    opts = RunOptions(out=out, duration=duration, clock=clock, controller=controller,
                      external=args.external, join_timeout=args.join_timeout,
                      start_now=args.start_now, seed=args.seed, progress=not args.no_progress,
                      figures=not args.no_figures, socket_dir=args.socket_dir,
                      controller_cwd=ctrl_cwd, controller_env=ctrl_env,
                      record_every=args.record_every, faults=faults, cpu=cpu)
    try:
        sim = CoSimulation(bound, fmu, opts)
        summary = sim.run(late_signals="ignore")
    except CosimError as exc:
        print(f"m03 cosim: {exc}", file=sys.stderr)
        return 2
    print(_summary_text(summary, out, no_controller=controller is None and not args.external))
    return 0 if not summary["ended_early"] else 1


def _recover_main(run: Path) -> int:
    """``m03 cosim --recover RUN``: exit 0 when the folder was made, 2 when there was nothing to
    make it from."""
    try:
        s = recover(run)
    except (CosimError, OSError, ValueError) as exc:
        print(f"m03 cosim: {exc}", file=sys.stderr)
        return 2
    print(f"m03 cosim: recovered {run}: {s['signal_rows']} signal rows to t = "
          f"{s['simulated_time_s']:.3f} s, {s['frames']} frames in can.log; summary.json "
          f"marked recovered (how the run ended is unknown)")
    return 0


def _last_line(path: Path) -> str:
    """The last non-blank line of a text file ("" when there is none): the one a failed
    controller's traceback or error message ends with. python-can's "... was not properly shut
    down" (printed at exit after any crash that skipped ``bus.shutdown()``) is passed over: the
    line before it says why."""
    try:
        with open(path, "rb") as fh:
            fh.seek(max(0, fh.seek(0, os.SEEK_END) - 4096))
            tail = fh.read().decode("utf-8", "replace")
    except OSError:
        return ""
    return next((ln.strip() for ln in reversed(tail.splitlines())
                 if ln.strip() and not ln.strip().endswith("was not properly shut down")), "")


def _summary_text(s: dict, out: Path, no_controller: bool = False) -> str:
    """The lines `m03 cosim` prints; ``no_controller``: the run was given no controller (no
    command, not ``--external``), so silent motors are no sign of wrong CAN IDs."""
    lat = s.get("latency_command_to_reply_s") or {}
    if lat.get("n"):
        replies = f"command->reply p50 {1e6 * lat['p50']:.0f} us, p99 {1e6 * lat['p99']:.0f} us"
    elif no_controller:
        replies = ("no controller was given (--controller CMD, the wiring's [controller] "
                   "command, or --external): nothing commanded the motors")
    else:
        replies = "no motor replied to a command (wrong CAN IDs?)"
    lines = [f"m03 cosim: {s['status']}" + (f" ({s['reason']})" if s.get("reason") else ""),
             f"  simulated {s['simulated_time_s']:.3f} s in {s['wall_time_s']:.2f} s wall "
             f"({s['real_time_factor'] or 0:.2f}x real time, {s['clock']})",
             f"  {s['frames']} frames, bus load {100 * (s.get('bus_load') or 0):.1f} %, {replies}"]
    for name, t in (s.get("tracking") or {}).items():
        if t.get("samples"):
            lines.append(f"  {name}: tracking rms {t['rms_rad']:.2e} rad, max {t['max_abs_rad']:.2e}")
        else:
            lines.append(f"  {name}: never enabled with kp > 0 (no tracking samples)")
    for name in s.get("disconnected_after_end") or ():
        lines.append(f"  {name}: still on the bus {LEAVE_AFTER_END:g} s after the end: disconnected")
    for name, p in (s.get("participants") or {}).items():
        if isinstance(p, dict) and "exit" in p:
            failed = p["exit"].startswith("exited with code") and p["exit"] != "exited with code 0"
            last = _last_line(out / "controller.out") if name == "controller" and failed else ""
            lines.append(f"  {name}: {p['exit']}" +
                         (f"; controller.out ends: {last[:200]!r}" if last else ""))
    fmu_log = ((s.get("participants") or {}).get("fmu") or {}).get("log") or {}
    if fmu_log.get("messages"):
        top = fmu_log["kinds"][0]
        lines.append(f"  FMU: logged {fmu_log['messages']} message(s), most often ({top['count']}) "
                     f"{top['status']} {top['message'][:80]!r}" +
                     (f"; {fmu_log['not_kept']} not kept (counted by kind in summary.json)"
                      if fmu_log["not_kept"] else ""))
    lines.append(f"  run folder: {out}")
    return "\n".join(lines)
