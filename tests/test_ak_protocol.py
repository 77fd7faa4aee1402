"""The AK codec against the published test vectors (docs/ak_series_can.md) and against
TMotorCANControl's own pack/unpack functions (a real client, imported from the installed package)."""
from __future__ import annotations

import math
import random
import struct

import pytest

from can_emulator import ak_protocol as ak

mit_can = pytest.importorskip("TMotorCANControl.mit_can")


class TccCodec:
    """TCC's CAN_Manager codec methods, called on a stand-in ``self``: a real CAN_Manager instance
    would open can0 in ``__new__`` and run ``sudo ip link`` in ``__del__``."""
    debug = False

    def __init__(self, cls=None):
        self.cls = cls or mit_can.CAN_Manager
        self.sent = []

    def send_MIT_message(self, motor_id, data):
        self.sent.append((motor_id, bytes(data)))

    def MIT_controller(self, *args):
        return self.cls.MIT_controller(self, *args)

    def parse_MIT_message(self, data, motor_type):
        return self.cls.parse_MIT_message(self, data, motor_type)

    def parse_servo_message(self, data):
        return self.cls.parse_servo_message(self, data)


def tcc_manager():
    return TccCodec()


# --- published vectors ---------------------------------------------------------------------------

def test_zero_command_vector():
    assert ak.pack_mit_command(0, 0, 0, 0, 0) == bytes.fromhex("8000800000000800")


def test_tcc_mit_controller_vector():
    assert ak.pack_mit_command(1, 2, 10, 1, 3, convention="tcc") == bytes.fromhex("8a3d851051333955")


def test_tcc_encoder_endpoints():
    # facts: TCC maps 0 rad -> 32768 and +12.5 rad -> 65534
    assert ak.float_to_uint_tcc(0.0, -12.5, 12.5, 16) == 32768
    assert ak.float_to_uint_tcc(12.5, -12.5, 12.5, 16) == 65534
    assert ak.float_to_uint_tcc(99.0, -12.5, 12.5, 16) == 65534
    assert ak.float_to_uint_tcc(-99.0, -12.5, 12.5, 16) == 0
    with pytest.raises(TypeError, match="real number"):      # text is not parsed
        ak.float_to_uint_tcc("1.5", -12.5, 12.5, 16)


def test_bk_encoder_truncates_and_does_not_clamp():
    # (0 + 12.5) * 65535 / 25 = 32767.5 -> 32767 (truncation), unlike TCC's 32768
    assert ak.float_to_uint_bk(0.0, -12.5, 12.5, 16) == 32767
    assert ak.float_to_uint_bk(12.5, -12.5, 12.5, 16) == 65535
    assert ak.float_to_uint_bk(13.0, -12.5, 12.5, 16) > 65535      # no clamp
    assert ak.wrap_uint(ak.float_to_uint_bk(13.0, -12.5, 12.5, 16), 16) < 2000  # wraps to the bottom


def test_quanta_match_facts():
    r = ak.mit_ranges("AK80-9")
    assert r.p_quantum == pytest.approx(3.815e-4, rel=1e-3)
    assert r.v_quantum == pytest.approx(0.0244, rel=2e-3)
    assert r.t_quantum == pytest.approx(0.00879, rel=1e-3)


def test_special_frames():
    assert ak.ENTER_MOTOR_MODE == bytes.fromhex("FFFFFFFFFFFFFFFC")
    assert ak.EXIT_MOTOR_MODE == bytes.fromhex("FFFFFFFFFFFFFFFD")
    assert ak.SET_ZERO == bytes.fromhex("FFFFFFFFFFFFFFFE")
    assert ak.parse_special(bytes.fromhex("FFFFFFFFFFFFFFFC")) is ak.Special.ENTER_MOTOR_MODE
    assert ak.parse_special(bytes.fromhex("FFFFFFFFFFFFFFFE")) is ak.Special.SET_ZERO
    assert ak.parse_special(bytes.fromhex("FFFFFFFFFFFFFFFB")) is None
    assert ak.parse_special(bytes.fromhex("FFFFFFFFFFFFFC")) is None          # 7 bytes
    assert ak.parse_special(bytes.fromhex("8000800000000800")) is None


def test_reply_layout_vector():
    # facts: reply `01 80 00 80 08 00 19 00`: ID 1, p = 32768, v = 2048, t = 2048, 25 degC, no error
    rep = ak.unpack_mit_reply(bytes.fromhex("0180008008001900"))
    assert rep.motor_id == 1
    assert rep.position == pytest.approx(32768 * 25 / 65535 - 12.5)
    assert rep.velocity == pytest.approx(2048 * 100 / 4095 - 50)
    assert rep.torque == pytest.approx(2048 * 36 / 4095 - 18)
    assert (rep.temperature, rep.error) == (0x19, 0)
    legacy = ak.unpack_mit_reply(bytes.fromhex("018000800800"))
    assert legacy.temperature is None and legacy.error is None
    assert legacy.position == rep.position


def test_reply_pack_layout_by_hand():
    # position 0 rad with the motor's (BK) encoder is 32767 = 7F FF; v 0 -> 2047 = 0x7FF; t 0 -> 0x7FF
    data = ak.pack_mit_reply(3, 0.0, 0.0, 0.0, temperature=31, error=ak.MitError.OVER_CURRENT)
    assert data == bytes((3, 0x7F, 0xFF, 0x7F, 0xF7, 0xFF, 31, 2))
    assert ak.pack_mit_reply(3, 0.0, 0.0, 0.0, length=6) == data[:6]


def test_reply_wraps_past_range():
    r = ak.mit_ranges("AK80-9")
    span = r.p_max - r.p_min
    rep = ak.unpack_mit_reply(ak.pack_mit_reply(1, 12.5 + 0.3, 0, 0))
    assert rep.position == pytest.approx(12.5 + 0.3 - span, abs=2 * r.p_quantum)
    rep = ak.unpack_mit_reply(ak.pack_mit_reply(1, 0, -50.0 - 1.0, 0))
    assert rep.velocity == pytest.approx(-51.0 + 100.0, abs=2 * r.v_quantum)


def test_temperature_encodings():
    assert ak.encode_temperature(25, "raw") == 25
    assert ak.encode_temperature(25, "offset40") == 65
    assert ak.decode_temperature(65, "offset40") == 25
    assert ak.encode_temperature(400, "offset40") == 255
    with pytest.raises(ValueError, match="temperature encoding"):
        ak.encode_temperature(25, "kelvin")


def test_ranges_are_data():
    assert ak.mit_ranges("AK80-9-DFKI-V1.1").v_max == 22.5
    assert ak.mit_ranges("AK80-9-DFKI-V2").v_max == 25.64
    v3 = ak.mit_ranges("AK80-9-V3")
    assert (v3.p_max, v3.v_max) == (12.56, 65.0)
    custom = ak.MitRanges("x", -1, 1, -2, 2, 0, 10, 0, 1, -3, 3)
    assert ak.unpack_mit_command(ak.pack_mit_command(0.5, 0, 0, 0, 0, custom), custom).p_des == \
        pytest.approx(0.5, abs=1e-4)
    with pytest.raises(ValueError, match="unknown MIT range set"):
        ak.mit_ranges("AK99")


def test_bad_values_are_named():
    with pytest.raises(ValueError, match="kp"):
        ak.pack_mit_command(0, 0, float("nan"), 0, 0)
    with pytest.raises(ValueError, match="8 data bytes"):
        ak.unpack_mit_command(b"\x00" * 6)
    with pytest.raises(ValueError, match="6 or 8"):
        ak.unpack_mit_reply(b"\x00" * 7)
    with pytest.raises(ValueError, match="convention"):
        ak.pack_mit_command(0, 0, 0, 0, 0, convention="vesc")


# --- cross-checks against TMotorCANControl's own functions ---------------------------------------

def test_matches_tcc_mit_controller_on_random_commands():
    man = tcc_manager()
    rng = random.Random(7)
    p = mit_can.MIT_Params["AK80-9"]
    for _ in range(500):
        cmd = (rng.uniform(-14, 14), rng.uniform(-55, 55), rng.uniform(0, 520), rng.uniform(0, 5.5),
               rng.uniform(-20, 20))
        man.MIT_controller(5, "AK80-9", *cmd)
        motor_id, tcc_bytes = man.sent.pop()
        assert motor_id == 5
        assert ak.pack_mit_command(*cmd, convention="tcc") == tcc_bytes, cmd
    assert ak.mit_ranges("AK80-9").t_max == p["T_max"] and ak.mit_ranges("AK80-9").v_max == p["V_max"]


def test_matches_tcc_float_to_uint_and_back():
    rng = random.Random(3)
    for bits, (lo, hi) in [(16, (-12.5, 12.5)), (12, (-50, 50)), (12, (0, 500)), (12, (-18, 18))]:
        for _ in range(300):
            x = rng.uniform(lo - 1, hi + 1)
            assert ak.float_to_uint_tcc(x, lo, hi, bits) == mit_can.CAN_Manager.float_to_uint(x, lo, hi, bits)
            u = rng.randrange(1 << bits)
            assert ak.uint_to_float(u, lo, hi, bits) == mit_can.CAN_Manager.uint_to_float(u, lo, hi, bits)


def test_tcc_parses_our_replies():
    man = tcc_manager()
    rng = random.Random(11)
    for _ in range(300):
        pos, vel, tau = rng.uniform(-12.4, 12.4), rng.uniform(-49, 49), rng.uniform(-17.9, 17.9)
        temp, err = rng.randrange(0, 50), rng.choice(list(ak.MitError))
        data = ak.pack_mit_reply(1, pos, vel, tau, temperature=temp, error=err)
        theirs = man.parse_MIT_message(data, "AK80-9")
        ours = ak.unpack_mit_reply(data)
        assert (theirs.position, theirs.velocity, theirs.current) == (ours.position, ours.velocity, ours.torque)
        assert (theirs.temperature, theirs.error) == (ours.temperature, ours.error) == (temp, int(err))
        assert ours.position == pytest.approx(pos, abs=ak.mit_ranges("AK80-9").p_quantum * 1.01)
        legacy = man.parse_MIT_message(data[:6], "AK80-9")
        assert legacy.position == ours.position and legacy.temperature is None


def test_error_codes_match_tcc_table():
    for code in ak.MitError:
        assert code.value in mit_can.MIT_Params["ERROR_CODES"]
    assert set(mit_can.MIT_Params["ERROR_CODES"]) == {c.value for c in ak.MitError}


def test_command_decode_roundtrip_within_a_quantum():
    r = ak.mit_ranges("AK80-9")
    for conv in ("tcc", "bk"):
        cmd = ak.unpack_mit_command(ak.pack_mit_command(1.234, -3.21, 123.0, 2.5, -7.7, convention=conv))
        assert cmd.p_des == pytest.approx(1.234, abs=r.p_quantum * 1.01)
        assert cmd.v_des == pytest.approx(-3.21, abs=r.v_quantum * 1.01)
        assert cmd.kp == pytest.approx(123.0, abs=500 / 4095 * 1.01)
        assert cmd.t_ff == pytest.approx(-7.7, abs=r.t_quantum * 1.01)


# --- servo mode ----------------------------------------------------------------------------------

def test_servo_ids_and_payloads_by_the_manual():
    arb, data = ak.pack_servo_command(ak.ServoMode.DUTY, 0x68, 0.2)
    assert arb == 0x068 and data == struct.pack(">i", 20000)
    arb, data = ak.pack_servo_command(ak.ServoMode.CURRENT, 1, -4.0)
    assert arb == 0x101 and data == bytes.fromhex("fffff060")   # -4000 mA
    arb, data = ak.pack_servo_command(ak.ServoMode.CURRENT_BRAKE, 1, 4.0)
    assert arb == 0x201 and data == bytes.fromhex("00000fa0")
    arb, data = ak.pack_servo_command(ak.ServoMode.RPM, 2, 3000)
    assert arb == 0x302 and data == bytes.fromhex("00000bb8")
    arb, data = ak.pack_servo_command(ak.ServoMode.POSITION, 2, 90.0)
    assert arb == 0x402 and data == struct.pack(">i", 900000)
    arb, data = ak.pack_servo_command(ak.ServoMode.SET_ORIGIN, 2, 1)
    assert arb == 0x502 and data == b"\x01"
    arb, data = ak.pack_servo_command(ak.ServoMode.POSITION_SPEED, 2, -45.5, 12000, 40000)
    assert arb == 0x602 and data == struct.pack(">ihh", -455000, 1200, 4000)
    cmd = ak.unpack_servo_command(arb, data)
    assert (cmd.mode, cmd.node_id, cmd.value, cmd.speed_erpm, cmd.accel_erpm_s) == \
        (ak.ServoMode.POSITION_SPEED, 2, -45.5, 12000, 40000)


def test_servo_status_roundtrip_and_tcc_parser():
    smod = pytest.importorskip("TMotorCANControl.servo_can")
    arb, data = ak.pack_servo_status(7, -123.4, 5430.0, -2.57, 36, 0)
    assert arb == 0x2907 and data == struct.pack(">hhhbB", -1234, 543, -257, 36, 0)
    st = ak.unpack_servo_status(arb, data)
    assert (st.node_id, st.position_deg, st.speed_erpm, st.current_a, st.temperature, st.error) == \
        (7, pytest.approx(-123.4), 5430.0, pytest.approx(-2.57), 36, 0)
    # TCC's status parser (its command side is broken; under numpy 2 its np.int16() of the raw
    # unsigned word also overflows for negative fields, so only positive values are compared).
    arb, data = ak.pack_servo_status(7, 123.4, 5430.0, 2.57, 36, 0)
    st = ak.unpack_servo_status(arb, data)
    theirs = TccCodec(smod.CAN_Manager_servo).parse_servo_message(data)
    assert theirs.position == pytest.approx(st.position_deg)
    assert theirs.velocity == pytest.approx(st.speed_erpm)
    assert theirs.current == pytest.approx(st.current_a)
    assert theirs.temperature == 36


def test_servo_bad_frames():
    with pytest.raises(ValueError, match="needs 4 data bytes"):
        ak.unpack_servo_command(0x101, b"\x00\x00")
    with pytest.raises(ValueError, match="not a servo command"):
        ak.unpack_servo_command(0x0901, b"\x00" * 4)
    with pytest.raises(ValueError, match="fit"):
        ak.pack_servo_command(ak.ServoMode.POSITION_SPEED, 1, 0.0, speed_erpm=1e7)


def test_erpm_conversion():
    # 1 output rev/s at 9:1 and 21 pole pairs = 9 * 21 * 60 ERPM
    assert ak.erpm_from_output_speed(2 * math.pi) == pytest.approx(9 * 21 * 60)
    assert ak.output_speed_from_erpm(ak.erpm_from_output_speed(3.3)) == pytest.approx(3.3)


def test_codecs_import_nothing_heavy():
    """A controller imports the motor and sensor codecs without python-can, numpy or the emulator."""
    import subprocess
    import sys
    code = ("import sys, can_emulator.ak_protocol, can_emulator.sensor_protocol; "
            "bad = [m for m in ('numpy', 'can', 'fmpy', 'casadi') if m in sys.modules]; "
            "print(bad); sys.exit(1 if bad else 0)")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert res.returncode == 0, res.stdout + res.stderr


def tcc_float_to_uint(x: float, lo: float, hi: float, bits: int) -> int:
    """TMotorCANControl's encoder, restated here apart from the module's code (which both the
    fast packer and float_to_uint_tcc share): clamp to [lo, hi - 2 span / 2^bits], scale by
    2^bits / span, truncate, keep inside 0 .. span * 2^bits / span."""
    span = hi - lo
    counts_per_unit = (1 << bits) / span
    x = min(max(x, lo), hi - 2.0 / counts_per_unit)
    return min(max(int((x - lo) * counts_per_unit), 0), int(span * counts_per_unit))


def test_the_per_motor_codecs_equal_the_field_by_field_definition():
    """mit_command_packer / mit_reply_decoder (the scales computed once: a client's per-frame
    path, which pack_mit_command / unpack_mit_reply use) give exactly what the per-field
    definitions give: TMotorCANControl's encoder per field (restated in this test) + pack_mit_raw,
    uint_to_float per field —
    on every range set, at the clamps, signed zeros, subnormals and far outside the range."""
    import random
    rng = random.Random(20261217)
    for r in ak.MIT_RANGES.values():
        pack, decode = ak.mit_command_packer(r), ak.mit_reply_decoder(r, "offset40")
        fields = [(r.p_min, r.p_max, ak.P_BITS), (r.v_min, r.v_max, ak.V_BITS),
                  (r.kp_min, r.kp_max, ak.KP_BITS), (r.kd_min, r.kd_max, ak.KD_BITS),
                  (r.t_min, r.t_max, ak.T_BITS)]
        special = [0.0, -0.0, 5e-324, -5e-324, 1e300, -1e300, 3]
        for _ in range(3000):
            cmd = []
            for lo, hi, _bits in fields:
                pick = rng.random()
                cmd.append(rng.choice(special + [lo, hi, hi - 1e-12, lo + 1e-12]) if pick < 0.3
                           else rng.uniform(lo - 0.2 * (hi - lo), hi + 0.2 * (hi - lo)))
            expected = ak.pack_mit_raw(*(tcc_float_to_uint(float(x), lo, hi, bits)
                                         for x, (lo, hi, bits) in zip(cmd, fields)))
            assert pack(*cmd) == expected == ak.pack_mit_command(*cmd, r), cmd
            data = bytes(rng.randrange(256) for _ in range(rng.choice((6, 8))))
            got = decode(bytearray(data))
            p, v, t = (data[1] << 8) | data[2], (data[3] << 4) | (data[4] >> 4), ((data[4] & 0xF) << 8) | data[5]
            assert got[:4] == (data[0], ak.uint_to_float(p, r.p_min, r.p_max, ak.P_BITS),
                               ak.uint_to_float(v, r.v_min, r.v_max, ak.V_BITS),
                               ak.uint_to_float(t, r.t_min, r.t_max, ak.T_BITS))
            assert got[4:] == ((data[6] - 40, data[7]) if len(data) == 8 else (None, None))
        with pytest.raises(ValueError, match="kd must be a finite number"):
            pack(0.0, 0.0, 0.0, float("nan"), 0.0)
        with pytest.raises(ValueError, match="6 or 8 data bytes, got 7"):
            decode(bytes(7))


def test_command_fields_are_the_commands_fields():
    """MitCodec.command_fields (the emulated motor's path) gives the fields of command()'s
    MitCommand, exactly."""
    rng = random.Random(2)
    for name in ("AK80-9", "AK80-9-DFKI-V2"):
        codec = ak.MitCodec.of(ak.mit_ranges(name))
        for _ in range(300):
            data = bytes(rng.randrange(256) for _ in range(8))
            c = codec.command(data)
            assert codec.command_fields(data) == (c.p_des, c.v_des, c.kp, c.kd, c.t_ff)
    with pytest.raises(ValueError, match="8 data bytes"):
        codec.command_fields(b"\x00" * 7)


def test_float_to_uint_tcc_takes_a_float32_as_the_float_it_is():
    """A numpy float32 reading is encoded as the same value as a Python float (double
    arithmetic, as the packer takes every field with float()): numpy's own float32 arithmetic
    on it gave another count for some values."""
    import random
    import numpy as np
    rng = random.Random(1)
    for _ in range(20000):
        v = np.float32(rng.uniform(-13, 13))
        assert ak.float_to_uint_tcc(v, -12.5, 12.5, 16) == ak.float_to_uint_tcc(float(v), -12.5,
                                                                               12.5, 16), v
