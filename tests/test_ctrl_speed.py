"""The controller's fast paths give what the plain definitions give: python-can Messages built by
the plugin's slot stores, the per-ID sensor decoder and the MIT reply decoder (against the frames' definitions), the MIT packer's cached gains, a reused
command Message, JointMap's loops (the same floats as the sum() they replaced), the quintic plan's angle/speed evaluation, the log's
writer process — and the whole controller, on a fixed input sequence, the same log and frames as
before this work (digests of commit 07b3794's output, below)."""
from __future__ import annotations

import hashlib
import math
import os
import random
import signal
import struct
import sys
import tempfile
from collections import deque
from pathlib import Path

import can
import pytest

from can_emulator import ak_protocol as ak
from can_emulator import interface as itf
from can_emulator import sensor_protocol as sp

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))


# --- the plugin's Message construction ----------------------------------------------------------

def test_the_fast_message_guard_accepts_the_installed_python_can_and_refuses_another_layout(
        monkeypatch):
    assert itf._fast_message_ok(), f"python-can {can.__version__}: fast path off"

    class Wider(can.Message):        # a python-can whose Message has a slot more
        __slots__ = ("extra",)
    monkeypatch.setattr(itf, "Message", Wider)
    assert not itf._fast_message_ok()


def test_received_messages_equal_constructed_ones_on_a_lockstep_bus():
    """Frames through a real server: every field (value and type) as python-can's keyword
    constructor gives it, for every DLC and for remote and extended frames."""
    from can_bus_helpers import bus_server, run_members
    rng = random.Random(3)
    sent = []
    for k in range(60):
        dlc = k % 9
        ext = k % 7 == 3
        rtr = k % 11 == 5
        ident = rng.randrange(1 << 29) if ext else rng.randrange(1 << 11)
        sent.append(can.Message(arbitration_id=ident, is_extended_id=ext, is_remote_frame=rtr,
                                dlc=dlc, data=None if rtr else bytes(rng.randrange(256)
                                                                     for _ in range(dlc))))
    def sender(bus):
        for k in range(0, len(sent), 8):     # (a transmit queue of 10)
            for m in sent[k:k + 8]:
                bus.send(m)
            bus.clock.sleep(0.002)

    def receiver(bus):
        return [bus.recv(1.0) for _ in sent]
    with bus_server("lockstep", start_members=2) as srv:
        _, got = run_members(srv, (sender, {"batch_sends": True}), (receiver, {}))
    fields = [f for f in can.Message.__slots__ if f != "__weakref__"]
    for g, m in zip(got, sent):
        want = can.Message(timestamp=g.timestamp, arbitration_id=m.arbitration_id,
                           is_extended_id=m.is_extended_id, is_remote_frame=m.is_remote_frame,
                           dlc=m.dlc, data=None if m.is_remote_frame else m.data,
                           channel=g.channel, is_rx=True)
        assert type(g) is can.Message
        for f in fields:
            assert getattr(g, f) == getattr(want, f) and type(getattr(g, f)) is type(
                getattr(want, f)), f


def test_each_received_message_has_its_own_data():
    """The plugin builds a Message's bytearray from a shared empty one (bytearray + bytes):
    every received frame, empty ones included, gets a bytearray of its own, so changing one
    changes no other and leaves no trace in the next frames."""
    bus = itf.EmulatorBus.__new__(itf.EmulatorBus)
    bus.channel = "m03"
    entries = [(1000 * k, 0, 0x10 + k, dlc, bytes(range(k, k + 8))) for k, dlc in
               enumerate((0, 8, 0, 3, 8))]
    got = [bus._message(e) for e in entries]
    for m in got:
        m.data.extend(b"\xff")
    again = [bus._message(e) for e in entries]
    assert [bytes(m.data) for m in again] == [e[4][:e[3]] for e in entries]
    assert len({id(m.data) for m in got + again}) == len(got + again)
    assert itf._NO_BYTES == bytearray()


def _held_frames_bus(n: int):
    """An EmulatorBus (no server: its receive state only) in lockstep holding n frames."""
    import threading
    bus = itf.EmulatorBus.__new__(itf.EmulatorBus)
    bus.channel, bus.lockstep, bus._is_shutdown, bus.control_only = "m03", True, False, False
    bus._lock, bus._log_recv, bus._ready = threading.RLock(), False, None
    bus._batch, bus._spec_ok, bus._spec = True, False, deque()
    bus._rx = deque((1000 * k, 0, k & 0x7FF, 8, k.to_bytes(8, "little")) for k in range(n))
    return bus


def test_held_frames_are_received_while_another_thread_holds_the_bus_lock():
    """A lockstep member's recv hands out the frames it holds without the bus's lock (which
    guards the socket: a thread blocked in recv() holds it while it waits), so a second
    thread's recv of held frames is not held up by it."""
    import threading
    bus = _held_frames_bus(3)
    locked, release = threading.Event(), threading.Event()

    def holder():
        with bus._lock:
            locked.set()
            release.wait(10)
    t = threading.Thread(target=holder)
    t.start()
    try:
        assert locked.wait(10)
        got = []
        reader = threading.Thread(target=lambda: got.extend(bus.recv(0) for _ in range(3)))
        reader.start()
        reader.join(5)
        assert not reader.is_alive(), "recv of a held frame waited for the lock"
        assert [m.arbitration_id for m in got] == [0, 1, 2]
    finally:
        release.set()
        t.join()
        bus._is_shutdown = True              # (no server to leave)


def test_two_threads_draining_one_member_get_every_frame_once():
    """recv's lock-free path and the locked one take each held frame exactly once, however
    two threads' calls interleave (the last frame taken by one between the other's check and
    its pop is no error: that one finds the queue empty)."""
    import sys as _sys
    import threading
    n = 20000
    bus = _held_frames_bus(n)
    got, errors = [[], []], []
    start = threading.Barrier(2)

    def drain(out):
        start.wait()
        try:
            while (m := bus.recv(0)) is not None:
                out.append(int.from_bytes(m.data, "little"))
        except Exception as exc:             # noqa: BLE001 - reported below
            errors.append(exc)
    old = _sys.getswitchinterval()
    _sys.setswitchinterval(1e-6)             # (switch threads as often as possible)
    try:
        threads = [threading.Thread(target=drain, args=(g,)) for g in got]
        for t in threads:
            t.start()
        for t in threads:
            t.join(60)
    finally:
        _sys.setswitchinterval(old)
        bus._is_shutdown = True              # (no server to leave)
    assert not errors
    assert sorted(got[0] + got[1]) == list(range(n)) and got[0] == sorted(got[0])


def test_a_reused_message_sent_twice_with_new_data_gives_two_frames():
    """The controller reuses one Message per motor and replaces its data in place: the plugin
    takes the bytes at send(), batched or not."""
    from can_bus_helpers import bus_server, run_members

    def sender(bus):
        msg = can.Message(arbitration_id=5, is_extended_id=False, data=bytes(8))
        for k in range(3):
            msg.data[:] = bytes([k + 1] * 8)
            bus.send(msg)
        msg.data[:] = bytes([9] * 8)          # after the last send: must not leak out
        bus.clock.sleep(0.01)

    def receiver(bus):
        return [bytes(bus.recv(1.0).data) for _ in range(3)]
    for batch in (True, False):
        with bus_server("lockstep", start_members=2) as srv:
            _, got = run_members(srv, (sender, {"batch_sends": batch}), (receiver, {}))
        assert got == [bytes([k + 1] * 8) for k in range(3)], batch


# --- codecs -------------------------------------------------------------------------------------

def test_the_per_id_sensor_decoder_equals_unpack_sensor_fields():
    rng = random.Random(17)
    ids = [*sp.ENCODER_IDS.values(), sp.IMU_ORIENTATION_ID, sp.IMU_ACCEL_ID]
    dec = {cid: sp.sensor_decoder(cid) for cid in ids + [0x300]}
    for _ in range(4000):
        cid = rng.choice(ids + [0x300])
        n = rng.choice([4, 6, 6, 4, 3, 8, 0])
        body = bytes(rng.randrange(256) for _ in range(max(n - 1, 0)))
        data = bytearray(body + (bytes((sp.crc8_sae_j1850(struct.pack("<H", cid) + body),))
                                 if n and rng.random() < 0.5 else bytes((rng.randrange(256),) * (n > 0))))
        try:
            want = sp.unpack_sensor_fields(cid, data)
        except ValueError as exc:
            with pytest.raises(ValueError, match=str(exc).split(" got")[0].replace("(", r"\(")):
                dec[cid](data)
            continue
        assert dec[cid](data) == want


def test_the_sensor_decoders_equal_the_frame_definitions():
    """Each decoder against the module docstring's layout, field by field: little-endian int16
    values times their scale, the counter byte, and the CRC-8 bit by bit over the ID's two bytes
    and the body."""
    rng = random.Random(18)
    layouts = {**{cid: ("<h", (sp.ENCODER_COUNT,)) for cid in sp.ENCODER_IDS.values()},
               sp.IMU_ORIENTATION_ID: ("<hh", (sp.PITCH_SCALE, sp.RATE_SCALE)),
               sp.IMU_ACCEL_ID: ("<hh", (sp.ACCEL_SCALE, sp.ACCEL_SCALE))}
    for cid, (fmt, scales) in layouts.items():
        decode = sp.sensor_decoder(cid)
        n = struct.calcsize(fmt) + 2
        for k in range(1500):
            body = bytes(rng.randrange(256) for _ in range(n - 1))
            good = sp.crc8_sae_j1850_bitwise(struct.pack("<H", cid) + body)
            data = bytearray(body + bytes((good if k % 2 else rng.randrange(256),)))
            values = [v * sc for v, sc in zip(struct.unpack_from(fmt, data), scales)]
            kind, a, b, counter, crc_ok = decode(data)
            assert [a, b][:len(values)] == values and (b is None) == (len(values) == 1)
            assert counter == data[-2] and crc_ok == (data[-1] == good)


def test_the_mit_reply_decoder_equals_uint_to_float_per_field():
    rng = random.Random(19)
    for ranges in (ak.MIT_RANGES["AK80-9"], ak.MitRanges("odd", -12.5, 12.0, -50.0, 45.5, 0.0, 500.0,
                                                         0.0, 5.0, -83, 80)):
        for enc in ("raw", "offset40"):
            decode = ak.mit_reply_decoder(ranges, enc)
            for _ in range(2000):
                d = bytearray(rng.randrange(256) for _ in range(rng.choice((8, 6))))
                want = (d[0], ak.uint_to_float((d[1] << 8) | d[2], ranges.p_min, ranges.p_max, 16),
                        ak.uint_to_float((d[3] << 4) | (d[4] >> 4), ranges.v_min, ranges.v_max, 12),
                        ak.uint_to_float(((d[4] & 0xF) << 8) | d[5], ranges.t_min, ranges.t_max, 12),
                        ak.decode_temperature(d[6], enc) if len(d) == 8 else None,
                        d[7] if len(d) == 8 else None)
                assert decode(d) == want
            for n in (0, 5, 7, 9):
                with pytest.raises(ValueError, match="6 or 8 data bytes"):
                    decode(bytearray(n))


def test_the_mit_packer_with_held_gains_equals_the_reference_encoder():
    """Commands whose gains and t_ff repeat (the packer keeps their counts), change, are ints,
    -0.0, out of range; a non-finite value raises whatever was cached."""
    rng = random.Random(23)
    for r in (ak.MIT_RANGES["AK80-9"], ak.MitRanges("hip", -12.5, 12.5, -50, 50, 0, 500, 0, 5, -83, 83)):
        pack = ak._packer(r, "tcc")          # (fresh cache state per ranges is not assumed)
        gains = [(30.0, 1.0, 0.0), (30, 1, 0), (0.0, -0.0, -0.0), (600.0, 7.0, 99.0),
                 (12.5, 0.25, -3.0)]
        for _ in range(3000):
            kp, kd, t = rng.choice(gains) if rng.random() < 0.8 else (
                rng.uniform(-10, 600), rng.uniform(-1, 6), rng.uniform(-30, 30))
            p, v = rng.uniform(-15, 15), rng.uniform(-60, 60)
            want = ak.pack_mit_raw(*(ak.float_to_uint_tcc(float(x), lo, hi, bits) for x, lo, hi, bits in (
                (p, r.p_min, r.p_max, ak.P_BITS), (v, r.v_min, r.v_max, ak.V_BITS),
                (kp, r.kp_min, r.kp_max, ak.KP_BITS), (kd, r.kd_min, r.kd_max, ak.KD_BITS),
                (t, r.t_min, r.t_max, ak.T_BITS))))
            assert pack(p, v, kp, kd, t) == want
        pack(0.1, 0.0, 30.0, 1.0, 0.0)
        for bad in ((math.nan, 0.0, 30.0, 1.0, 0.0), (0.0, math.inf, 30.0, 1.0, 0.0),
                    (0.0, 0.0, math.nan, 1.0, 0.0)):
            with pytest.raises(ValueError):
                pack(*bad)


def test_mit_command_is_still_a_frozen_dataclass():
    import dataclasses
    c = ak.MitCommand(0.1, 0.2, 30.0, 1.0, 0.0)
    assert c == ak.MitCommand(0.1, 0.2, 30.0, 1.0, 0.0) and hash(c) == hash(
        ak.MitCommand(0.1, 0.2, 30.0, 1.0, 0.0))
    assert dataclasses.replace(c, kp=5.0).kp == 5.0 and repr(c).startswith("MitCommand(p_des=0.1")
    with pytest.raises(dataclasses.FrozenInstanceError):
        c.kp = 1.0
    assert [f.name for f in dataclasses.fields(c)] == ["p_des", "v_des", "kp", "kd", "t_ff"]


# --- control --------------------------------------------------------------------------------------

def _routing(rng):
    from m03_ctrl.config import MotorSpec
    joints = [f"j{i}" for i in range(6)]
    motors = []
    for i, j in enumerate(joints):
        coupling = ((joints[i - 1], rng.choice([1.0, -0.5, 2.0])),) if i % 3 == 2 else ()
        motors.append(MotorSpec(f"m{i}", i + 1, "knee", ak.MIT_RANGES["AK80-9"], j,
                                ratio=rng.choice([1.0, 3.0, 9.0]), sign=rng.choice([1.0, -1.0]),
                                offset=rng.choice([0.0, 0.25, -1.5]), coupling=coupling))
    return motors


def test_the_joint_maps_equal_the_matrix_sums():
    """Each map against the sum() over the non-zero terms of A (A^-1) in column
    order, bit for bit; M03's routing and random ones with couplings, signs and offsets."""
    from m03_ctrl.config import load_config
    from m03_ctrl.control import JointMap
    rng = random.Random(5)
    for motors in [load_config("m03").motors] + [_routing(rng) for _ in range(20)]:
        jm = JointMap(motors)
        for _ in range(50):
            q = {j: rng.uniform(-2, 2) for j in jm.joints}
            m = [rng.uniform(-5, 5) for _ in jm.joints]
            assert jm.to_motor(q) == [o + sum(a * q[j] for j, a in row)
                                      for row, o in zip(jm._fwd, jm.offset)]
            assert jm.to_motor_rate(q) == [sum(a * q[j] for j, a in row) for row in jm._fwd]
            d = [x - o for x, o in zip(m, jm.offset)]
            assert jm.to_joint(m) == {j: sum(a * d[c] for c, a in row) for j, row in jm._inv}
            assert jm.to_joint_rate(m) == {j: sum(a * m[c] for c, a in row) for j, row in jm._inv}
            assert all(math.copysign(1, x) == math.copysign(1, y) for x, y in
                       zip(jm.to_motor_rate({j: -0.0 for j in jm.joints}),
                           [sum(a * -0.0 for _j, a in row) for row in jm._fwd]))


def test_the_plans_angle_and_speed_evaluation_equals_eval():
    from m03_ctrl.trajectory import PiecewiseQuintic
    rng = random.Random(9)
    for _ in range(20):
        start = {f"j{i}": rng.uniform(-1, 1) for i in range(6)}
        segs = [(rng.uniform(0.1, 2.0), {j: rng.uniform(-1, 1) for j in start
                                         if rng.random() < 0.7}) for _ in range(rng.randrange(0, 5))]
        plan = PiecewiseQuintic(start, segs)
        for t in [-1.0, -0.0, 0.0, plan.duration, plan.duration + 1] + [
                rng.uniform(-0.5, plan.duration + 0.5) for _ in range(300)] + list(plan.times):
            full = plan.eval(t)
            q, v = plan.eval_qv(t)
            assert q == {j: x[0] for j, x in full.items()} and v == {j: x[1] for j, x in full.items()}


def test_reference_qv_follows_a_replaced_reference():
    """A task whose ``reference`` a subclass or the instance replaced: the controllers' angle and
    speed references come from that reference, not from the plan underneath."""
    from m03_ctrl.control import PlanTask, hold_task, reference_qv
    task = hold_task({"a": 0.5}, 1.0)
    task.start(0.0, {"a": 0.0})
    q, v = reference_qv(task, 0.5)
    assert (q, v) == ({"a": task.reference(0.5)["a"][0]}, {"a": task.reference(0.5)["a"][1]})
    task.reference = lambda t: {"a": (7.0, 8.0, 9.0)}
    assert reference_qv(task, 0.5) == ({"a": 7.0}, {"a": 8.0})

    class Shifted(PlanTask):
        def reference(self, t):
            return {j: (x[0] + 1.0, x[1], x[2]) for j, x in super().reference(t).items()}
    sub = Shifted("s", lambda ready: hold_task({"a": 0.5}, 1.0)._build(ready), None)
    sub.start(0.0, {"a": 0.0})
    assert reference_qv(sub, 0.5)[0] == {"a": task.plan.eval(0.5)["a"][0] + 1.0}


# --- the log --------------------------------------------------------------------------------------

def _rows(rng, n):
    class Odd:                           # a value marshal cannot carry: written by its repr
        def __repr__(self):
            return "Odd(1, 2)"
    out = []
    for k in range(n):
        row = [k * 0.005, rng.random(), None, "run" if k % 7 else "safe",
               'a "quoted", event' if k % 13 == 0 else "", 25, 0, True, -0.0, math.nan,
               math.inf, 10 ** 20]
        row += [rng.choice([0.1, 0.25, 1 / 3]) for _ in range(20)] + [rng.random() for _ in range(30)]
        if k == 17:
            row.append(Odd())
        out.append(row)
    return out


def test_the_writer_process_writes_what_the_inline_writer_writes(tmp_path):
    from m03_ctrl.log import TickLog
    rows = _rows(random.Random(2), 400)
    texts = []
    for writer in ("inline", "process"):
        path = tmp_path / f"{writer}.csv"
        log = TickLog(path, ["m"], ["j"], ["e"], True, ["j.e_k1_est"], writer=writer)
        for r in rows:
            log.write(r)
        log.close()
        assert log.rows == len(rows)
        texts.append(path.read_bytes())
    assert texts[0] == texts[1]
    assert texts[0].count(b"\n") == len(rows) + 1 and b'"a ""quoted"", event"' in texts[0]


def test_the_writer_wakes_when_the_log_closes_not_at_its_next_poll(tmp_path, monkeypatch):
    """close() waits for the writer, which sleeps between polls of its pipe: it wakes when the
    log closes (its end pipe), not at the next poll. With an hour between polls a writer that
    only polled would keep close() waiting that hour (here: the thread still alive)."""
    import threading
    from m03_ctrl import log as ctrl_log
    monkeypatch.setattr(ctrl_log, "_POLL_S", 3600.0)      # (the forked writer inherits it)
    path = tmp_path / "w.csv"
    log = ctrl_log.TickLog(path, ["m"], ["j"], ["e"], True, ["j.e_k1_est"], writer="process")
    rows = _rows(random.Random(5), 50)
    for r in rows:
        log.write(r)
    closer = threading.Thread(target=log.close, daemon=True)
    closer.start()
    closer.join(120)
    assert not closer.is_alive(), "close() still waiting for the writer's next poll"
    assert path.read_bytes().count(b"\n") == len(rows) + 1


def test_a_writer_started_ahead_is_the_next_logs_and_writes_the_same_bytes(tmp_path):
    """start_writer_ahead forks the writer before the log exists (python -m m03_ctrl does, before
    its bus): the next process-writer log takes it, the one after forks its own; the bytes are
    those of the inline writer."""
    from m03_ctrl import log as ctrl_log
    rows = _rows(random.Random(6), 200)
    ctrl_log.start_writer_ahead("process")
    try:
        ahead = ctrl_log._AHEAD.pid
        logs = [ctrl_log.TickLog(tmp_path / f"{k}.csv", ["m"], ["j"], ["e"], True, ["j.e_k1_est"],
                                 writer=writer) for k, writer in enumerate(("process", "process",
                                                                            "inline"))]
        assert logs[0]._pid == ahead and logs[1]._pid not in (None, ahead)
        assert ctrl_log._AHEAD is None
        for log in logs:
            for r in rows:
                log.write(r)
            log.close()
    finally:
        ctrl_log.stop_writer_ahead()
    texts = [(tmp_path / f"{k}.csv").read_bytes() for k in range(3)]
    assert texts[0] == texts[1] == texts[2] and texts[0].count(b"\n") == len(rows) + 1


def test_a_writer_started_ahead_that_no_log_takes_ends_with_stop(tmp_path):
    from m03_ctrl import log as ctrl_log
    ctrl_log.start_writer_ahead("inline")
    assert ctrl_log._AHEAD is None                  # (inline: no writer process)
    ctrl_log.start_writer_ahead("process")
    pid = ctrl_log._AHEAD.pid
    ctrl_log.stop_writer_ahead()
    assert ctrl_log._AHEAD is None
    with pytest.raises(ChildProcessError):          # (reaped: it ended)
        os.waitpid(pid, os.WNOHANG)


def test_end_tells_the_writer_and_close_waits_for_it(tmp_path):
    """end(): no more rows, nothing waited for (a controller leaves its bus then); close()
    after it waits for the writer: every row is in the file."""
    from m03_ctrl.log import TickLog
    path = tmp_path / "e.csv"
    log = TickLog(path, ["m"], ["j"], ["e"], True, ["j.e_k1_est"], writer="process")
    rows = _rows(random.Random(7), 300)
    for r in rows:
        log.write(r)
    log.end()
    log.end()                                       # (twice: nothing more)
    with pytest.raises(ValueError, match="ended"):
        log.write(rows[0])                          # (a row after the end: not lost silently)
    log.close()
    assert path.read_bytes().count(b"\n") == len(rows) + 1


def test_a_killed_process_keeps_every_row_it_handed_to_the_writer(tmp_path):
    """SIGKILL of the writing process right after its rows: the writer, reading the pipe to its
    end, still writes them all (a process forked here stands for the controller)."""
    from m03_ctrl.log import TickLog
    path = tmp_path / "k.csv"
    rows = _rows(random.Random(4), 300)
    pid = os.fork()
    if pid == 0:
        try:
            log = TickLog(path, ["m"], ["j"], ["e"], True, ["j.e_k1_est"], writer="process")
            for r in rows:
                log.write(r)
        finally:
            os.kill(os.getpid(), signal.SIGKILL)
    _, st = os.waitpid(pid, 0)
    assert os.WIFSIGNALED(st) and os.WTERMSIG(st) == signal.SIGKILL
    ref = tmp_path / "ref.csv"
    log = TickLog(ref, ["m"], ["j"], ["e"], True, ["j.e_k1_est"], writer="inline")
    for r in rows:
        log.write(r)
    log.close()
    import time
    deadline = time.monotonic() + 30
    while path.read_bytes() != ref.read_bytes() and time.monotonic() < deadline:
        time.sleep(0.02)                 # (the writer finishes on its own after the kill)
    assert path.read_bytes() == ref.read_bytes()


@pytest.mark.skipif(not hasattr(os, "sched_setaffinity") or len(os.sched_getaffinity(0)) < 2,
                    reason="needs two CPUs this process may use")
@pytest.mark.parametrize("named", [True, False])
def test_the_writer_leaves_the_cpu_its_controller_was_pinned_to(tmp_path, monkeypatch, named):
    """A controller pinned to one CPU: its log's writer process runs on the CPUs the master
    names in $M03_CTRL_LOG_CPUS (what m03 cosim --cpu does), else on those the controller had
    when the log module was imported (a pin by the bus's cpu option comes after)."""
    from m03_ctrl import log as ctrl_log
    usable = os.sched_getaffinity(0)
    cpu = min(usable)
    others = usable - {cpu}
    if named:
        monkeypatch.setenv(ctrl_log.ENV_LOG_CPUS, ",".join(map(str, sorted(others))))
    else:
        monkeypatch.delenv(ctrl_log.ENV_LOG_CPUS, raising=False)
    r, w = os.pipe()
    pid = os.fork()
    if pid == 0:                              # (the controller, pinned)
        code = 1
        try:
            os.sched_setaffinity(0, {cpu})
            log = ctrl_log.TickLog(tmp_path / "p.csv", ["m"], ["j"], [], False, [],
                                   writer="process")
            import time
            deadline = time.monotonic() + 10
            while os.sched_getaffinity(log._pid) == {cpu} and time.monotonic() < deadline:
                time.sleep(0.01)              # (until the writer has set its own)
            os.write(w, repr(sorted(os.sched_getaffinity(log._pid))).encode())
            log.close()
            code = 0
        finally:
            os._exit(code)
    os.close(w)
    got = os.read(r, 4096)
    os.close(r)
    _, st = os.waitpid(pid, 0)
    assert os.WIFEXITED(st) and os.WEXITSTATUS(st) == 0
    assert set(eval(got)) == (others if named else ctrl_log._AFFINITY)


def test_the_master_names_the_other_cpus_for_the_controllers_log(tmp_path):
    """m03 cosim --cpu N: the controller it starts gets $M03_CTRL_LOG_CPUS, the CPUs the master
    had but N; without --cpu, none."""
    import json
    import sys
    from can_emulator.cosim import CoSimulation, RunOptions
    from can_emulator.wiring import load_wiring
    from pathlib import Path
    wiring = Path(__file__).resolve().parents[1] / "can_emulator" / "wirings" / "m03.toml"
    fmu = Path(__file__).resolve().parents[1] / "build" / "fmu" / "m03_fmi3.fmu"
    if not fmu.is_file():
        pytest.skip(f"{fmu} not built (make fmu)")
    usable = os.sched_getaffinity(0)
    for cpu in (min(usable), None):
        out = tmp_path / f"run{cpu}"
        env_file = tmp_path / f"env{cpu}.json"
        script = ("import json, os, sys; json.dump(os.environ.get('M03_CTRL_LOG_CPUS'), "
                  f"open({str(env_file)!r}, 'w'))")
        bound = load_wiring(wiring).bind(fmu_path=fmu)
        CoSimulation(bound, fmu, RunOptions(out=out, duration=0.01, controller=[sys.executable,
                     "-c", script], progress=False, figures=False, cpu=cpu)).run()
        named = json.loads(env_file.read_text())
        if cpu is None:
            assert named is None
        else:
            assert named == (",".join(map(str, sorted(usable - {cpu}))) or None)


def test_a_writer_that_fails_is_a_clear_error(tmp_path):
    from m03_ctrl.log import TickLog
    log = TickLog(tmp_path / "w.csv", ["m"], ["j"], [], False, [], writer="process")
    os.kill(log._pid, signal.SIGKILL)
    with pytest.raises(OSError, match="log writer .* (gone|failed)"):
        for r in _rows(random.Random(1), 20000):     # (fills the pipe if it has not broken)
            log.write(r)
        log.close()
    log.close()                          # (closing again: nothing left to report)


# --- the whole controller on a fixed input sequence -----------------------------------------------

class ScriptBus(can.BusABC):
    """Replies of six motors every 5 ms, four encoders and the IMU every 2 ms, on a bus clock,
    whatever the controller sends (recorded); a CRC error, a counter gap and a malformed reply
    on the way, and a motor fault at 1.2 s for the fault run."""

    def __init__(self, fault: bool):
        from m03_ctrl.config import load_config
        cfg = load_config("m03")
        frames = []
        rng = random.Random(31)
        for k in range(1, 400):          # 2 s of traffic at 5 ms
            t = k * 0.005
            for i, m in enumerate(cfg.motors):
                q = 0.2 * (i - 2.5) + 0.05 * math.sin(3.0 * t + i) + rng.uniform(-1e-3, 1e-3)
                err = 2 if fault and i == 1 and t >= 1.2 else 0
                data = ak.pack_mit_reply(m.can_id, q, 0.4 * math.cos(3.0 * t + i),
                                         1.5 * math.sin(2.0 * t) + i, m.ranges, error=err)
                if k == 150 and i == 3:
                    data = data[:5]      # malformed
                frames.append((t - 0.004 + 1.2e-4 * i, 0, data))
        for k in range(1, 1000):
            t = k * 0.002 + 3e-5
            for n, (name, cid) in enumerate(sp.ENCODER_IDS.items()):
                data = sp.pack_encoder(cid, 0.3 * math.sin(t + n), k)
                if k == 300 and n == 1:
                    data = data[:3] + bytes((data[3] ^ 1,))   # CRC error
                if not (k == 400 and n == 2):                  # counter gap
                    frames.append((t + 1e-5 * n, cid, data))
            frames.append((t + 5e-5, sp.IMU_ORIENTATION_ID,
                           sp.pack_imu_orientation(0.02 * math.sin(t), 0.01 * math.cos(t), k)))
            frames.append((t + 6e-5, sp.IMU_ACCEL_ID, sp.pack_imu_accel(0.1, 9.81, k)))
        frames.sort(key=lambda f: f[0])
        self.frames = deque(frames)
        self.rx = deque()
        self.now = 0.0
        self.sent = []
        bus = self

        class Clock:
            def now(self):
                return bus.now

            def sleep(self, s):
                if s > 0:
                    bus.now += s
                    while bus.frames and bus.frames[0][0] <= bus.now:
                        bus.rx.append(bus.frames.popleft())
        self.clock = Clock()
        super().__init__(channel="script")

    def _recv_internal(self, timeout):
        if self.rx:
            t, cid, data = self.rx.popleft()
            return can.Message(timestamp=t, arbitration_id=cid, is_extended_id=False,
                               data=data), True
        return None, True

    def send(self, msg, timeout=None):
        self.sent.append((round(self.now, 9), msg.arbitration_id, bytes(msg.data)))


def run_script(controller: str, task: str = "squat", fault: bool = False, checks=None) -> str:
    """SHA-256 of the controller's CSV log and the frames it sent for the fixed sequence
    (``checks``: a dict that gets the exit code, the log's text and the summary)."""
    from m03_ctrl.config import load_config
    from m03_ctrl.control import CONTROLLERS, JointMap, hold_task, squat_task
    from m03_ctrl.runner import ControllerRun
    cfg = load_config("m03")
    kinds = {m.joint: m.kind for m in cfg.motors}
    if task == "squat":
        plan, gains = squat_task(cfg.squat, kinds), cfg.gains["squat"]
    else:
        plan, gains = hold_task({j: 0.1 for j in kinds}, 0.5), cfg.gains["hold"]
    cls = CONTROLLERS[controller]
    factory = ((lambda jm: cls(jm, plan, gains, cfg)) if getattr(cls, "needs_config", False)
               else (lambda jm: cls(jm, plan, gains)))
    JointMap(cfg.motors)
    bus = ScriptBus(fault)
    with tempfile.TemporaryDirectory() as d:
        log = Path(d) / "c.csv"
        run = ControllerRun(bus, cfg, factory, task, 1.8, cfg.period, 10, "safe", str(log),
                            err=open(os.devnull, "w"))
        code = run.run()
        bus.shutdown()
        text = log.read_bytes()
    if checks is not None:
        checks.update(code=code, text=text.decode(), summary=run.summary, sent=bus.sent)
    h = hashlib.sha256(text)
    h.update(repr((code, bus.sent)).encode())
    return h.hexdigest()


# SHA-256 of run_script's log and frames, computed with the code of commit 07b3794 (before the
# controller's fast paths: `python tests/test_ctrl_speed.py` prints them for the code at hand)
GOLDEN = {
    ("pd", "squat", False): "8cc240df6ecac0c0eb3eefb01e4e234a9a0a8cd6a064697a097b6d84caa0b495",
    ("paper_pd", "squat", False): "ff15c20fb4613d511b7247e09bb84fd49396e486d807b957f92da47b41cd1580",
    ("virtual_leg", "squat", False): "a1b1b268b2b696c35ee78bb15adeeec88edc83d63d92e7be8421b2dd7c2b5027",
    ("pd", "hold", False): "1857ab391d6b4811a8ec8ab145c3090b4a317b598acf23942c6599cca2446ead",
    ("virtual_leg", "squat", True): "686551840976c2e63e6b1016495219df12e3adc2fcf375c1d7b37ce4a486187e",
}


@pytest.mark.parametrize("case", list(GOLDEN))
def test_the_controller_gives_the_logs_and_frames_of_the_code_before_its_fast_paths(case):
    got = {}
    assert run_script(*case, checks=got) == GOLDEN[case]
    # (what the digest covers: a run through the plan, the counters' paths, the safe action)
    s, rows = got["summary"], got["text"].splitlines()
    assert len(rows) > 300 and len(got["sent"]) > 6 * 300
    assert s["sensors"]["crc_errors"] == 1 and s["sensors"]["counter_gaps"] == 2   # (+ the dropped one)
    assert s["motors"]["hip_r"]["malformed_replies"] == 1
    if case[2]:
        assert got["code"] == 5 and any(",safe," in r for r in rows)
    else:
        assert got["code"] == 0 and not any(",safe," in r for r in rows)


if __name__ == "__main__":
    for case in GOLDEN:
        print(f"    {case!r}: {run_script(*case)!r},")
