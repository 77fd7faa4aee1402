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
