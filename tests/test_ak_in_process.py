"""An AkNode hosted in the bus model's process (the co-simulation master's motors): the
array-backed plant (ArrayPlant, the master's FMU vectors) against a Python plant doing the same,
the node's replies through its LocalPort against a send_frame callable, and AkNodeHost's frame
delivery and poll scheduling against its rules written out here in Python (a frame handled,
then the next deadline at ceil(d * 1e9 - 1e-3) ns, at least now + 1 ns; a superseded poll does
nothing)."""
from __future__ import annotations

import math
import random

import numpy as np
import pytest

from can_emulator import ak_protocol as ak
from can_emulator.ak_node import (SETPOINT_FIELDS, AkNode, AkNodeConfig, AkNodeHost, ArrayPlant,
                                  PlantInputs)
from can_emulator.bus_model import BusConfig, BusModel, LocalPort
from can_emulator.can_frame import CAN_EFF_FLAG, CAN_ERR_FLAG, CAN_FRAME, CAN_RTR_FLAG

R = ak.mit_ranges("AK80-9")
# where the two plants read and write (any order, gains and biases on the state)
IN_INDEX = {"kd": 7, "enable": 2, "p_des": 4, "tau_ff": 0, "v_des": 5, "kp": 1}
Q, DQ, TAU = (3, 2.0, 0.5), (0, 1.0, 0.0), (5, -0.5, 0.25)


class VectorPlant:
    """A plain Python MotorPlant doing what ArrayPlant does, on Python lists."""

    def __init__(self, n_in: int, n_out: int):
        self.u = [0.0] * n_in
        self.y = [0.0] * n_out
        self.advanced = []

    def set_command(self, p_des, v_des, kp, kd, tau_ff, enabled):
        values = dict(zip(SETPOINT_FIELDS, (p_des, v_des, kp, kd, tau_ff,
                                            1.0 if enabled else 0.0)))
        for name, i in IN_INDEX.items():
            self.u[i] = float(values[name])

    def advance_to(self, t):
        self.advanced.append(t)

    def state(self):
        return tuple((self.y[i] - b) / g for i, g, b in (Q, DQ, TAU))


def _unpacked(packed: bytes) -> tuple[int, bytes]:
    """A struct can_frame's ID (with its flags) and data bytes."""
    can_id, n, _pad, _res0, _len8, data = CAN_FRAME.unpack(packed)
    return can_id, data[:n]


def _random_frame(rng: random.Random, motor_id: int) -> tuple[int, bytes]:
    """A struct can_frame ID (with flags) and data: commands, special frames, remote frames,
    wrong lengths, foreign and servo IDs, error frames."""
    kind = rng.randrange(10)
    data = ak.pack_mit_command(rng.uniform(-3, 3), rng.uniform(-5, 5), rng.uniform(0, 80),
                               rng.uniform(0, 4), rng.uniform(-5, 5), R)
    if kind == 1:
        return motor_id, rng.choice([ak.ENTER_MOTOR_MODE] * 4 + [ak.EXIT_MOTOR_MODE, ak.SET_ZERO])
    if kind == 2:
        return motor_id | CAN_RTR_FLAG, b""
    if kind == 3:
        return motor_id, data[:rng.randrange(8)]
    if kind == 4:
        return ((2 << 8) | motor_id) | CAN_EFF_FLAG, data
    if kind == 5:
        return rng.choice([motor_id + 1, 0x7FF]), data
    if kind == 6:
        return CAN_ERR_FLAG | 0x4, bytes(8)
    return motor_id, data


def test_an_array_plant_node_answers_as_a_python_plant_node():
    """Twin nodes, one on an ArrayPlant (C calls compiled) replying through its LocalPort, one
    on a Python plant with the same vectors replying through a send_frame callable: for a
    random mix of frames, polls, plant outputs (over-current faults among them) and an injected
    fault, the same frames out, the same setpoints written, the same counters and state."""
    rng = random.Random(11)
    cfg = AkNodeConfig(motor_id=4, watchdog_timeout=0.004, thermal_period=0.002,
                       overcurrent_a=10.0)
    u, y = np.zeros(8), np.zeros(6)
    inputs = PlantInputs(u)
    array_plant = ArrayPlant()
    array_plant.bind_inputs(inputs, IN_INDEX)
    array_plant.bind_outputs(y, Q, DQ, TAU)
    py_plant = VectorPlant(8, 6)
    a, b = AkNode(cfg, array_plant), AkNode(cfg, py_plant)

    model = BusModel(BusConfig(channel="t", clock="lockstep", tx_queue_len=64))
    member = model.add_local_member("motor", lambda *f: None)
    got_a, got_b = [], []
    model.add_local_member("sink", lambda t, packed, flags: got_a.append(_unpacked(packed)))
    a.attach(None, None, LocalPort(model, member))
    b.attach(None, lambda ident, data, ext: got_b.append((ident, data)) or True)

    t = 0.0
    for k in range(1500):
        t += rng.choice([1e-4, 5e-4, 1e-3, 3e-3])
        y[:] = [rng.uniform(-2, 2) for _ in y]
        if k % 97 == 50:
            y[TAU[0]] = 30.0            # a torque whose current trips the over-current check
        py_plant.y = [float(v) for v in y]
        if rng.random() < 0.3:
            a.poll(t)
            b.poll(t)
        elif k == 700:
            a.inject_fault(ak.MitError.ENCODER)
            b.inject_fault(ak.MitError.ENCODER)
        else:
            can_id, data = _random_frame(rng, cfg.motor_id)
            a.handle_frame(can_id, data, t)
            b.handle_frame(can_id, data, t)
        for _ in range(4):
            model._run_due(100000)
        assert got_a == got_b, k
        assert list(u) == py_plant.u, k
        assert a.stats.as_dict() == b.stats.as_dict(), k
        assert (a.state, a.error, a.temperature, a.next_deadline()) == \
            (b.state, b.error, b.temperature, b.next_deadline()), k
    st = a.stats.as_dict()
    assert min(st["commands"], st["replies"], st["malformed"], st["faults"],
               st["watchdog_trips"], st["ignored_in_fault"], st["ignored_in_rest"]) > 0, st
    assert inputs.changed


def test_an_array_plant_refuses_bindings_outside_its_vectors():
    plant = ArrayPlant()
    with pytest.raises(RuntimeError, match="no output vector bound"):
        plant.state()
    with pytest.raises(ValueError, match="no setpoint field 'torque'"):
        plant.bind_inputs(PlantInputs(np.zeros(3)), {"torque": 0})
    with pytest.raises(ValueError, match="kp at 3, outside the vector's 3 entries"):
        plant.bind_inputs(PlantInputs(np.zeros(3)), {"kp": 3})
    with pytest.raises(ValueError, match="dq at -1, outside"):
        plant.bind_outputs(np.zeros(3), (0, 1.0, 0.0), (-1, 1.0, 0.0), None)
    plant.set_command(1.0, 2.0, 3.0, 4.0, 5.0, True)      # (nothing bound: fields only)
    assert plant.setpoint == [1.0, 2.0, 3.0, 4.0, 5.0, 1.0]


class _Recorder:
    """A Python plant that records when the node brings it to a time (its polls and frames)."""

    def __init__(self):
        self.advanced = []

    def set_command(self, *setpoint):
        pass

    def advance_to(self, t):
        self.advanced.append(t)

    def state(self):
        return 0.1, -0.2, 0.3


class _SchedulingModel(BusModel):
    """A bus model that notes the time of every call event scheduled on it."""

    def __init__(self, config):
        super().__init__(config)
        self.scheduled = []

    def call_at(self, t_ns, fn):
        self.scheduled.append(t_ns)
        super().call_at(t_ns, fn)


def _generic_member(model: BusModel, node: AkNode, name: str):
    """A node behind Python closures on a bus member: what AkNodeHost must do, in Python."""
    entry = {"sched": None}

    def reschedule():
        d = node.next_deadline()
        if d is None:
            return
        d_ns = math.ceil(d * 1e9 - 1e-3)
        now = model.now()
        if d_ns <= now:
            d_ns = now + 1
        if entry["sched"] is None or d_ns < entry["sched"]:
            entry["sched"] = d_ns
            model.call_at(d_ns, due)

    def due(t_ns):
        if entry["sched"] != t_ns:
            return
        entry["sched"] = None
        node.poll(t_ns * 1e-9)
        reschedule()

    def on_frame(t_ns, packed, flags):
        node.handle_frame(*_unpacked(packed), t_ns * 1e-9)
        reschedule()

    member = model.add_local_member(name, on_frame)
    model.call_at(0, lambda t: (node.poll(t * 1e-9), reschedule()))
    return member


@pytest.mark.parametrize("jitter", [0.0, 3e-5], ids=["at_eof", "delayed_deliveries"])
def test_the_host_delivers_and_polls_as_the_masters_generic_path(jitter):
    """Two buses with the same traffic (a driver's commands and special frames, with pauses
    that trip the watchdog; jitter: deliveries after their end of frame, the model's delivery
    events): a node behind an AkNodeHost and a node behind the generic closures are brought to
    the same times by the same call events, send the same replies at the same ends of frame,
    count the same."""
    runs = []
    for hosted in (True, False):
        model = _SchedulingModel(BusConfig(channel="t", clock="lockstep", seed=2))
        if jitter:
            model.set_faults({"jitter": jitter})
        plant = _Recorder()
        node = AkNode(AkNodeConfig(motor_id=2, processing_latency=40e-6, thermal_period=0.003),
                      plant)
        if hosted:
            host = AkNodeHost(node, model)
            member = model.add_local_member("motor", host)
            assert member.receiver is host and member.on_frame == host.receive
            model.call_at(0, host.start)
        else:
            member = _generic_member(model, node, "motor")
        node.attach(None, None, LocalPort(model, member))
        frames = []
        driver = model.add_local_member("driver", lambda t, packed, flags: frames.append(
            (t, packed)))
        rng = random.Random(4)
        t_ns = 0
        for k in range(120):
            t_ns += rng.choice([300_000, 1_000_000, 1_000_000, 31_000_000])   # (> 25 ms: trips)
            data = (ak.ENTER_MOTOR_MODE if k % 40 == 0 else
                    ak.pack_mit_command(rng.uniform(-1, 1), 0.0, 20.0, 1.0, 0.0, R))
            model.call_at(t_ns, lambda t, data=data: model.local_send_frame(driver, 2, data))
        end_ns = t_ns + 50_000_000
        while (t := model.next_scheduled_ns()) is not None and t <= end_ns:   # (polls forever)
            model._run_due(1)
        runs.append((plant.advanced, frames, node.stats.as_dict(), model.scheduled))
    (adv_h, frames_h, st_h, sched_h), (adv_g, frames_g, st_g, sched_g) = runs
    assert frames_h == frames_g and adv_h == adv_g and st_h == st_g
    assert sched_h == sched_g and len(sched_h) > 400
    assert st_h["watchdog_trips"] > 3 and st_h["replies"] > 100, st_h


def test_a_host_refuses_what_is_not_a_node_on_a_model():
    model = BusModel(BusConfig(channel="t", clock="lockstep"))
    node = AkNode(AkNodeConfig(), _Recorder())
    with pytest.raises(TypeError, match="needs an AkNode and a BusModel, got _Recorder"):
        AkNodeHost(_Recorder(), model)
    with pytest.raises(TypeError, match="port must be a LocalPort or None, not function"):
        node.attach(None, None, lambda *a: True)
