"""Sensor nodes: frames, rates, resolution, counter and CRC, in virtual time."""
from __future__ import annotations

import math

import pytest

from can_emulator import sensor_nodes as sn
from can_emulator import sensor_protocol as sp


def test_crc8_sae_j1850_catalogue_check_value():
    # Reveng CRC catalogue, CRC-8/SAE-J1850: check = 0x4B for b"123456789"
    assert sn.crc8_sae_j1850(b"123456789") == 0x4B
    assert sn.crc8_sae_j1850_bitwise(b"123456789") == 0x4B


def test_crc8_table_equals_bitwise_definition():
    import random
    rng = random.Random(5)
    for n in range(0, 12):
        for _ in range(200):
            data = bytes(rng.randrange(256) for _ in range(n))
            assert sn.crc8_sae_j1850(data) == sn.crc8_sae_j1850_bitwise(data)


def run(node, until):
    """Poll the node at each deadline it announces up to ``until``; [(send time, message)]."""
    sent = []
    t_now = [0.0]
    node.attach(lambda m: sent.append((t_now[0], m)))
    node.poll(0.0)
    while True:
        d = node.next_deadline()
        if d is None or d > until + 1e-12:
            break
        t_now[0] = d
        node.poll(d)
    return sent


def test_encoder_rate_values_and_counter():
    angle = lambda t: 0.4 * math.sin(2 * math.pi * t)
    node = sn.JointEncoderNode("ankle_r", angle, period=0.002)
    sent = run(node, 1.0)
    assert len(sent) == 501                                   # t = 0, 0.002, ..., 1.0
    assert {m.arbitration_id for _, m in sent} == {0x113}
    assert all(m.dlc == 4 and not m.is_extended_id for _, m in sent)
    for k, (t, m) in enumerate(sent):
        r = sn.unpack_sensor(m.arbitration_id, m.data)
        assert r.name == "ankle_r" and r.crc_ok and r.counter == k % 256
        assert t == pytest.approx(0.002 * k, abs=1e-12)
        assert r.values["angle"] == pytest.approx(angle(t), abs=sn.ENCODER_COUNT / 2 + 1e-12)


def test_encoder_wraps_like_a_single_turn_absolute_sensor():
    data = sn.pack_encoder(0x110, math.pi + 0.1, 0)
    assert sn.unpack_sensor(0x110, data).values["angle"] == pytest.approx(-math.pi + 0.1, abs=4e-4)
    assert 2 * math.pi / sn.ENCODER_COUNT == 2 ** 14


def test_crc_detects_corruption_and_misaddressing():
    data = bytearray(sn.pack_encoder(0x110, 0.3, 7))
    assert sn.unpack_sensor(0x110, bytes(data)).crc_ok
    assert not sn.unpack_sensor(0x111, bytes(data)).crc_ok         # same bytes, other joint's ID
    data[0] ^= 0x04
    assert not sn.unpack_sensor(0x110, bytes(data)).crc_ok


def test_imu_frames_values_and_saturation():
    node = sn.ImuNode(lambda t: (0.25, -2.0, 1.5, -9.81), period=0.005)
    sent = run(node, 0.1)
    ids = [m.arbitration_id for _, m in sent]
    assert ids.count(0x120) == ids.count(0x121) == 21
    o = sn.unpack_sensor(0x120, sent[0][1].data)
    a = sn.unpack_sensor(0x121, sent[1][1].data)
    assert o.values == {"pitch": pytest.approx(0.25), "pitch_rate": pytest.approx(-2.0)}
    assert a.values == {"ax": pytest.approx(1.5), "az": pytest.approx(-9.81)}
    assert o.crc_ok and a.crc_ok and o.counter == a.counter == 0
    big = sn.unpack_sensor(0x121, sn.pack_imu_accel(1e4, -1e4, 0)).values
    assert big == {"ax": pytest.approx(327.67), "az": pytest.approx(-327.68)}


def test_bad_sensor_input():
    with pytest.raises(ValueError, match="unknown joint"):
        sn.JointEncoderNode("hip_l", lambda t: 0.0)
    with pytest.raises(ValueError, match="needs 4 bytes"):
        sn.unpack_sensor(0x110, b"\x00\x00")
    with pytest.raises(ValueError, match="not a sensor"):
        sn.unpack_sensor(0x300, b"\x00" * 4)
    with pytest.raises(ValueError, match="period"):
        sn.ImuNode(lambda t: (0, 0, 0, 0), period=0.0)


def test_unpack_sensor_fields_crc_and_values_equal_the_definition():
    """The per-frame decoder (CRC continued from each ID's precomputed register, unrolled)
    against the plain definition: CRC-8/SAE-J1850 over the two little-endian ID bytes and the
    body, values = raw integers times the scales; random bodies (most CRCs wrong) and packed frames."""
    import random
    import struct as st
    rng = random.Random(11)
    ids = {**{cid: 4 for cid in sp.ENCODER_IDS.values()}, sp.IMU_ORIENTATION_ID: 6, sp.IMU_ACCEL_ID: 6}
    for _ in range(5000):
        cid = rng.choice(list(ids))
        n = ids[cid]
        body = bytes(rng.randrange(256) for _ in range(n - 1))
        last = sp.crc8_sae_j1850(st.pack("<H", cid) + body) if rng.random() < 0.5 else rng.randrange(256)
        data = bytearray(body + bytes((last,)))
        kind, a, b, counter, crc_ok = sp.unpack_sensor_fields(cid, data)
        assert crc_ok == (sp.crc8_sae_j1850(st.pack("<H", cid) + body) == last)
        if n == 4:
            assert (kind, a, b, counter) == (sp.ENCODER, st.unpack("<h", body[:2])[0] * sp.ENCODER_COUNT, None, body[2])
        else:
            x, y = st.unpack("<hh", body[:4])
            sa, sb = ((sp.PITCH_SCALE, sp.RATE_SCALE) if cid == sp.IMU_ORIENTATION_ID
                      else (sp.ACCEL_SCALE, sp.ACCEL_SCALE))
            assert (a, b, counter) == (x * sa, y * sb, body[4])


def test_sensor_node_counts_refused_send_frames():
    """send_frame returning False (the bus refused the frame) is a send error, True a frame
    sent: an IMU sends two frames per sample."""
    from can_emulator.sensor_nodes import ImuNode
    answers = iter([True, False, False, True])
    node = ImuNode(lambda t: (0.1, 0.2, 0.3, 9.8), period=0.002)
    node.attach(None, lambda arb, data, ext: next(answers))
    node.poll(0.0)
    node.poll(0.002)
    assert (node.frames_sent, node.send_errors) == (2, 2)


# -- the co-simulation's readers of the plant's outputs, ports and group (compiled or not) --------

def _reference_reader(yl, idx, gain, bias):
    """The master's reader before PlantOutput (cosim.py's ``_reader``): the reference."""
    if gain == 1.0 and bias == 0.0:
        return lambda t: yl[idx]
    return lambda t: (yl[idx] - bias) / gain


def _bits(x: float) -> bytes:
    import struct
    return struct.pack("<d", x)


def test_a_plant_output_reads_exactly_what_the_masters_lambda_read():
    """The very same float (bit for bit: -0.0, infinities, NaN, subnormals too) as the
    lambdas it replaces, with gain and bias or without, from the vector as it is updated in
    place."""
    import random

    import numpy as np
    rng = random.Random(2)
    y = np.zeros(6)
    yl = memoryview(y)
    cases = [(1.0, 0.0), (2.5, 0.1), (-3.0, 1e-3), (1.0, 0.5), (0.3, 0.0), (1 / 3, -2.0),
             (1e-7, 1e7)]
    readers = [(sn.PlantOutput(y, i % 6, g, b), _reference_reader(yl, i % 6, g, b))
               for i, (g, b) in enumerate(cases)]
    specials = [0.0, -0.0, math.inf, -math.inf, math.nan, 5e-324, -1e308]
    for _ in range(3000):
        y[:] = [rng.uniform(-1, 1) * 10.0 ** rng.randint(-8, 8) for _ in range(6)]   # in place
        y[rng.randrange(6)] = rng.choice(specials)
        for out, ref in readers:
            got = out(rng.random())
            assert type(got) is float and _bits(got) == _bits(ref(0.0))
            assert _bits(out.value()) == _bits(got)


def test_nodes_read_by_plant_outputs_send_what_the_lambdas_sent():
    """An encoder and the IMU read through PlantOutput / ImuOutputs send the same frames as
    with the master's former lambdas; a Python callable set later is read as before."""
    import numpy as np
    y = np.zeros(5)
    yl = memoryview(y)
    enc_ref = sn.JointEncoderNode("knee_r", _reference_reader(yl, 0, 0.5, 0.25))
    enc = sn.JointEncoderNode("knee_r", sn.PlantOutput(y, 0, 0.5, 0.25))
    imu_idx = [(1, 1.0, 0.0), (2, -2.0, 0.0), (3, 1.0, 0.3), (4, 9.81, -1.0)]

    def imu_read(t):
        (i0, g0, b0), (i1, g1, b1), (i2, g2, b2), (i3, g3, b3) = imu_idx
        return ((yl[i0] - b0) / g0, (yl[i1] - b1) / g1, (yl[i2] - b2) / g2,
                (yl[i3] - b3) / g3)
    imu_ref = sn.ImuNode(imu_read)
    imu = sn.ImuNode(sn.ImuOutputs(*(sn.PlantOutput(y, i, g, b) for i, g, b in imu_idx)))
    sent = {n: [] for n in (enc_ref, enc, imu_ref, imu)}
    for node, out in sent.items():
        node.attach(None, lambda arb, data, ext, out=out: out.append((arb, data, ext)) or True)
    for k in range(400):
        t = 0.002 * k
        y[:] = [3.0 * math.sin(7 * t + j) for j in range(5)]
        for node in sent:
            node.poll(t)
    assert len(sent[enc]) == 400 and len(sent[imu]) == 800
    assert sent[enc] == sent[enc_ref] and sent[imu] == sent[imu_ref]
    enc.read_angle = lambda t: 1.0          # a Python callable again: read through the call
    enc.poll(0.8)
    assert sp.unpack_sensor(0x112, sent[enc][-1][1]).values["angle"] == pytest.approx(1.0, abs=4e-4)
    assert enc.read_angle(0.0) == 1.0


def test_plant_output_bad_input():
    import numpy as np
    with pytest.raises(TypeError, match="1-D float64"):
        sn.PlantOutput(np.zeros(3, dtype=np.int64), 0)
    with pytest.raises(TypeError, match="1-D float64"):
        sn.PlantOutput(np.zeros((2, 2)), 0)
    with pytest.raises(IndexError, match="index 3 outside the 3 outputs"):
        sn.PlantOutput(np.zeros(3), 3)
    with pytest.raises(TypeError, match="ImuOutputs.ax must be a PlantOutput"):
        out = sn.PlantOutput(np.zeros(3), 0)
        sn.ImuOutputs(out, out, lambda t: 0.0, out)


def _bus():
    from can_emulator.bus_model import BusConfig, BusModel
    return BusModel(BusConfig(channel="t", clock="lockstep"))


def test_a_node_attached_to_a_local_port_sends_through_it():
    """The third argument of attach, the member's LocalPort: frames go to that member's queue
    (not through send or send_frame), a refused one (full queue) is a send error."""
    from can_emulator.bus_model import LocalPort
    model = _bus()
    member = model.add_local_member("encoder.knee_l", lambda *a: None, tx_queue_len=1)
    node = sn.JointEncoderNode("knee_l", lambda t: 0.5)
    unused = []
    node.attach(unused.append, lambda *a: unused.append(a), LocalPort(model, member))
    node.poll(0.0)
    node.poll(0.002)                                  # the queue holds one frame: refused
    assert [p.info.data for p in member.queue] == [sp.pack_encoder(0x110, 0.5, 0)]
    assert (node.frames_sent, node.send_errors, unused) == (1, 1, [])


class _WatchedEncoder(sn.JointEncoderNode):
    """An encoder whose polls are counted per bus instant (a Python override of the compiled
    poll, which the group still calls): a group polling it again and again at one instant fails."""

    def __init__(self, model, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.model, self.polls_at = model, {}

    def poll(self, now):
        t_ns = self.model.now()
        self.polls_at[t_ns] = self.polls_at.get(t_ns, 0) + 1
        assert self.polls_at[t_ns] <= 2, f"polled again and again at {t_ns} ns"
        super().poll(now)


def _polled_times(period=0.002, phase=0.0, stop_at=None, until_ns=20_000_000):
    """Bus times (ns) at which a SensorGroup of an encoder and the IMU read its sensors, run
    on a lockstep bus model up to ``until_ns``; the group told the plant stopped at the first
    reading past ``stop_at`` ns (if given)."""
    model = _bus()
    readings = []
    group = sn.SensorGroup(model, period, phase)

    def read_angle(t):
        t_ns = model.now()
        readings.append(t_ns)
        if stop_at is not None and t_ns > stop_at:
            group.plant_stopped()
        return 0.0
    nodes = [_WatchedEncoder(model, "ankle_l", read_angle, period=period, phase=phase),
             sn.ImuNode(lambda t: (0.0, 0.0, 0.0, 9.81), period=period, phase=phase)]
    for i, node in enumerate(nodes):
        member = model.add_local_member(f"s{i}", lambda *a: None)
        node.attach(None, lambda arb, data, ext, m=member: model.local_send_frame(m, arb, data, ext))
        group.add(node)
    group.start()
    while (t := model.next_scheduled_ns()) is not None and t <= until_ns:
        model._run_due(1)        # (one instant a pass, at most)
    return readings, nodes, model


def test_the_sensor_group_polls_its_nodes_on_their_grid():
    readings, nodes, _model = _polled_times()
    assert readings == [2_000_000 * k for k in range(11)]       # t = 0, 2 ms, ..., 20 ms
    assert [n.frames_sent for n in nodes] == [11, 22]
    # an instant off the ns grid: the first ns at or after it (ceil(d * 1e9 - 1e-3))
    phase = 1e-4 / 3
    readings, _nodes, _model = _polled_times(phase=phase, until_ns=6_000_000)
    assert readings == [math.ceil((phase + 0.002 * k) * 1e9 - 1e-3) for k in range(3)]


def test_the_sensor_group_never_polls_twice_at_one_instant():
    """A grid instant a hair past a ns (1 ns + 1 ulp): polled at 1 ns its node is not due yet,
    so the next poll is at now + 1 ns, not again at 1 ns."""
    readings, nodes, _model = _polled_times(phase=1.0000000000000003e-09, until_ns=10)
    assert readings == [2] and nodes[0].polls_at == {0: 1, 1: 1, 2: 1}


def test_the_sensor_group_stops_when_told_the_plant_stopped():
    """Told the plant stopped, the group polls nothing more and schedules nothing (the poll
    at t = 0 still happens: the plant's first outputs are there before its first step)."""
    polls, nodes, model = _polled_times(stop_at=5_000_000)
    assert polls == [0, 2_000_000, 4_000_000, 6_000_000]         # told during the 6 ms poll
    assert [n.frames_sent for n in nodes] == [4, 8]
    assert not any(e.kind == "call" for e in model.events)
    model = _bus()
    group = sn.SensorGroup(model, 0.002, 0.0)
    node = sn.JointEncoderNode("knee_l", lambda t: 0.0)
    member = model.add_local_member("s", lambda *a: None)
    node.attach(None, lambda arb, data, ext: model.local_send_frame(member, arb, data, ext))
    group.add(node)
    group.plant_stopped()
    group.start()
    for _ in range(5):
        model._run_due(50)
    assert node.frames_sent == 1


def test_a_sensor_group_takes_only_nodes_of_its_grid():
    model = _bus()
    group = sn.SensorGroup(model, 0.002, 0.0)
    with pytest.raises(ValueError, match="period 0.004"):
        group.add(sn.ImuNode(lambda t: (0, 0, 0, 0), period=0.004))
    with pytest.raises(TypeError, match="periodic sensor nodes"):
        group.add(object())
    nodes = [sn.JointEncoderNode("knee_l", lambda t: 0.0), sn.ImuNode(lambda t: (0, 0, 0, 0)),
             sn.JointEncoderNode("knee_r", lambda t: 0.0, phase=0.001), object()]
    groups = sn.group_by_grid(model, nodes)
    assert [g.nodes for g in groups] == [nodes[:2], nodes[2:3]]


# -- the packers against their definition (struct, the bitwise CRC, Python's round) -------------

def _definition_encoder(can_id, angle, counter):
    import struct
    wrapped = (angle + math.pi) % (2 * math.pi) - math.pi
    counts = int(round(wrapped / sp.ENCODER_COUNT))
    if counts >= 1 << (sp.ENCODER_BITS - 1):
        counts -= 1 << sp.ENCODER_BITS
    body = struct.pack("<hB", counts, counter & 0xFF)
    return body + bytes((sp.crc8_sae_j1850_bitwise(struct.pack("<H", can_id) + body),))


def _definition_pair(can_id, a, b, scale_a, scale_b, counter):
    import struct
    ia, ib = (min(max(int(round(v / s)), -32768), 32767) for v, s in ((a, scale_a), (b, scale_b)))
    body = struct.pack("<hhB", ia, ib, counter & 0xFF)
    return body + bytes((sp.crc8_sae_j1850_bitwise(struct.pack("<H", can_id) + body),))


def _packers_and_definitions():
    return [(lambda v, c: sp.pack_encoder(0x111, v, c),
             lambda v, c: _definition_encoder(0x111, v, c)),
            (lambda v, c: sp.pack_imu_orientation(v, -3 * v, c),
             lambda v, c: _definition_pair(0x120, v, -3 * v, sp.PITCH_SCALE, sp.RATE_SCALE, c)),
            (lambda v, c: sp.pack_imu_accel(v / 7, v, c),
             lambda v, c: _definition_pair(0x121, v / 7, v, sp.ACCEL_SCALE, sp.ACCEL_SCALE, c))]


def test_the_packers_give_the_frames_of_their_definition():
    """Random readings, readings exactly halfway between two counts (rounded to even, as
    Python's round), -0.0, the wrap, saturation, counters past 255; NaN and infinities refused
    as the definition refuses them (round's ValueError / OverflowError)."""
    import random
    rng = random.Random(8)
    scales = (sp.PITCH_SCALE, sp.RATE_SCALE, sp.ACCEL_SCALE)
    values = [rng.uniform(-1, 1) * 10.0 ** rng.randint(-6, 4) for _ in range(20000)]
    values += [(k + 0.5) * s for k in range(-400, 400) for s in scales]
    values += [(k + 0.5) * sp.ENCODER_COUNT for k in range(-8300, 8300, 3)]
    values += [0.0, -0.0, math.pi, -math.pi, 2 * math.pi, 1e300, -1e300, 5e-324, 3.2767, -3.2768,
               327.67, 327.675, 32.7675, -32.7685]
    ties = sum((v / s) % 1 == 0.5 for v in values for s in scales)
    assert ties > 1000          # (the halfway cases are there: round half to even matters)
    for v in values:
        counter = rng.randrange(1000)
        for pack, definition in _packers_and_definitions():
            assert pack(v, counter) == definition(v, counter), (v, counter)
    for bad in (math.nan, math.inf, -math.inf):
        for pack, definition in _packers_and_definitions():
            with pytest.raises((ValueError, OverflowError)) as want:
                definition(bad, 0)
            with pytest.raises(want.type, match=str(want.value)):
                pack(bad, 0)


def test_the_packers_take_a_numpy_float32_as_its_value():
    """A float32 reading is quantised from its value in double arithmetic, as every reading
    (numpy's own float32 arithmetic would round differently now and then)."""
    import random

    import numpy as np
    rng = random.Random(4)
    for _ in range(20000):
        x = np.float32(rng.uniform(-300, 300))
        assert sp.pack_encoder(0x110, x, 1) == sp.pack_encoder(0x110, float(x), 1)
        assert sp.pack_imu_accel(x, x, 1) == sp.pack_imu_accel(float(x), float(x), 1)
        assert (sp.pack_imu_orientation(x / 100, x, 1)
                == sp.pack_imu_orientation(float(x / 100), float(x), 1))
    with pytest.raises(TypeError, match="must be real number, not str"):
        sp.pack_encoder(0x110, "0.5", 1)
