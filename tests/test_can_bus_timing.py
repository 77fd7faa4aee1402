"""Frame lengths on the wire equal can-utils' exact values (canframelen.c, CFL_EXACT mode).

Reference values are not computed by this project: FACTS_VECTORS come from the facts file
(../shared/docs/ak_series_can.md); CAN_UTILS_VECTORS were produced by compiling can-utils'
``canframelen.c`` (github linux-can/can-utils, commit 95aae6bf83acbb1063a0ce9c2521279ab9f1132e) with
gcc and a 10-line driver that fills a ``struct canfd_frame`` (can_id with CAN_EFF_FLAG for
extended frames, len, data) and prints ``can_frame_length(&f, CFL_EXACT, CAN_MTU)``. The frames
were drawn with ``random.Random(2026)``: standard and extended IDs, DLC 0..8, every third frame
biased to stuffing-heavy bytes (00, FF, 0F, F0, 1F, 83, AA, 55) and extreme IDs. The same driver
agreed with this module on 50,000 further random frames (not recorded here).
"""
from __future__ import annotations

import re
import struct

import pytest

from can_emulator.frame_timing import (
    ERROR_FRAME_BITS, arbitration_key, bits_to_ns, can_frame_bits, crc15, frame_bits,
    frame_duration, stuff_bits_of,
)

_RUNS = re.compile(r"0+|1+")


def stuff_bit_count(bitstring: str) -> int:
    """Reference (pure Python, by runs): stuff bits a transmitter inserts into ``bitstring``.

    After five consecutive equal bits one opposite bit is inserted; that stuff bit starts the
    next run, so a run that ends exactly with a stuff bit lends one bit to the following run.
    A run of five that ends on the last bit still gets its stuff bit (as on the wire, where the
    CRC delimiter follows it). The package computes this in C (can_emulator/native)."""
    stuffed = 0
    carry = 0  # 1 when the previous run ended with a stuff bit (of this run's value)
    for run in _RUNS.finditer(bitstring):
        length = run.end() - run.start()
        first = 5 - carry  # original bits of this run until the first stuff bit
        if length >= first:
            extra = length - first
            stuffed += 1 + extra // 5
            carry = 1 if extra % 5 == 0 else 0
        else:
            carry = 0
    return stuffed

# (arbitration ID, extended, data hex, exact bits incl. 3-bit intermission)
FACTS_VECTORS = [
    (0x001, False, "8000800000000800", 125),  # MIT zero command to motor 1
    (0x000, False, "0180008008001900", 125),  # 8-byte MIT reply
    (0x000, False, "018000800800", 106),      # 6-byte legacy MIT reply
]

CAN_UTILS_VECTORS = [
    (0x7FF, False, "", 50),
    (0x0E4A4B48, True, "34", 76),
    (0x70E, False, "d7fb", 67),
    (0x1FFFFFFF, True, "f000ff", 103),
    (0x507, False, "32e605fb", 83),
    (0x18160732, True, "6bcb80b2b6", 112),
    (0x241, False, "ff83ff1f1f55", 102),
    (0x19858089, True, "9e0cbcbaecd82e", 126),
    (0x067, False, "ff3bd9fbcb84d7f5", 116),
    (0x00000000, True, "", 74),
    (0x1A4, False, "19", 57),
    (0x091D498F, True, "dbf0", 86),
    (0x74F, False, "55f0ff", 76),
    (0x1EA62E6B, True, "f080cd9d", 100),
    (0x025, False, "cddd679689", 89),
    (0x10A5A694, True, "000f555583f0", 120),
    (0x752, False, "f8eefede1194a2", 106),
    (0x110DC7FC, True, "32e084e75dd9f520", 138),
    (0x0C741B67, True, "31", 77),
    (0x730, False, "d24a", 64),
    (0x1CE0F525, True, "00ff00", 96),
    (0x0B6, False, "2a657e3d", 82),
    (0x1F7CBF16, True, "89b64f02a0", 113),
    (0x6AF, False, "0ff0550f1fff", 101),
    (0x18107C43, True, "51459cd2c74c64", 125),
    (0x068, False, "0736c7251ab1b40d", 116),
    (0x1FFFFFFF, True, "", 74),
    (0x733, False, "9b", 58),
    (0x1FD82E7E, True, "a63e", 88),
    (0x7FF, False, "550f0f", 74),
    (0x198BCA1A, True, "acea7723", 103),
    (0x73A, False, "1164581718", 90),
    (0x0A43D743, True, "f055000ff00f", 123),
    (0x4E0, False, "5fc78bd9d428c4", 105),
    (0x1DEECD95, True, "5fb05986edfed493", 135),
    (0x1C740BD4, True, "f6", 78),
    (0x183, False, "3d8c", 65),
    (0x1FFFFFFF, True, "f0f000", 102),
    (0x5A1, False, "a9d05d0d", 80),
    (0x0DB94DC9, True, "50b46e388f", 108),
    (0x000, False, "1f1f0fff1fff", 105),
    (0x04172F14, True, "361eb65e36a08d", 127),
    (0x41C, False, "95a15285832007d2", 118),
    (0x18B, False, "1d", 56),
    (0x13D5B523, True, "780b", 85),
]


@pytest.mark.parametrize("can_id, extended, data, bits", FACTS_VECTORS + CAN_UTILS_VECTORS)
def test_exact_length_equals_can_utils(can_id, extended, data, bits):
    assert frame_bits(can_id, bytes.fromhex(data), is_extended_id=extended) == bits


def test_lengths_between_unstuffed_and_worst_case():
    # can-utils' CFL_NO_BITSTUFFING and CFL_WORSTCASE bounds: 47+8n..55+10n, 67+8n..80+10n
    for can_id, extended, data, bits in FACTS_VECTORS + CAN_UTILS_VECTORS:
        n = len(data) // 2
        lo, hi = (67 + 8 * n, 80 + 10 * n) if extended else (47 + 8 * n, 55 + 10 * n)
        assert lo <= bits <= hi


def test_duration_at_bitrate():
    assert frame_duration(0x001, bytes.fromhex("8000800000000800"), 1_000_000) == pytest.approx(125e-6)
    assert frame_duration(0x001, bytes.fromhex("8000800000000800"), 500_000) == pytest.approx(250e-6)
    assert bits_to_ns(125, 1_000_000) == 125_000
    assert bits_to_ns(125, 800_000) == 156_250


def test_crc15_known_value():
    # CRC-15/CAN check value from the CRC catalogue (reveng): "123456789" -> 0x059E
    msg = b"123456789"
    assert crc15(int.from_bytes(msg, "big"), 8 * len(msg)) == 0x059E


def test_stuffing_rule():
    assert stuff_bit_count("0000") == 0
    assert stuff_bit_count("00000") == 1          # stuff after the 5th, even at the end
    assert stuff_bit_count("0000011110") == 2     # the stuff bit (1) starts the next run of ones
    assert stuff_bit_count("0" * 10) == 2
    assert stuff_bit_count("0" * 9) == 1


def test_compiled_stuffing_equals_the_run_rule():
    """The compiled stuff-bit counter counts what the run rule counts, on random and
    run-heavy streams of every length a classical frame can have (and short ones)."""
    import random
    rng = random.Random(11)
    for n in [*range(1, 41), *range(40, 161)]:
        for _ in range(60):
            if rng.random() < 0.5:
                x = rng.getrandbits(n)
            else:  # runs of 1..11 equal bits: every stuffing case, incl. runs ending on a stuff bit
                s = "".join(rng.choice("01") * rng.randrange(1, 12) for _ in range(n))[:n]
                x = int(s, 2)
            assert stuff_bits_of(x, n) == stuff_bit_count(format(x, f"0{n}b")), (n, x)


def _stuffed_on_the_wire(bitstring: str) -> str:
    """What a transmitter sends: after five equal bits (counting stuff bits) one opposite bit."""
    out, run, last = [], 0, None
    for b in bitstring:
        out.append(b)
        run = run + 1 if b == last else 1
        last = b
        if run == 5:
            last = "1" if b == "0" else "0"
            out.append(last)
            run = 1
    return "".join(out)


def _frame_bits_iso(ident: int, ext: bool, rtr: bool, dlc: int, data: bytes) -> int:
    """Frame length as ISO 11898-1 describes the transmitter, bit by bit: the fields as a bit
    string, the CRC-15 register shifted bit-serially, stuffing by :func:`_stuffed_on_the_wire`."""
    if ext:
        head = "0" + f"{ident >> 18:011b}" + "11" + f"{ident & 0x3FFFF:018b}" + str(int(rtr)) + "00"
    else:
        head = "0" + f"{ident:011b}" + str(int(rtr)) + "00"
    body = head + f"{dlc:04b}" + "".join(f"{b:08b}" for b in ([] if rtr else data[:dlc]))
    crc = 0
    for b in body:
        nxt = int(b) ^ (crc >> 14)
        crc = (crc << 1) & 0x7FFF
        if nxt:
            crc ^= 0x4599
    return len(_stuffed_on_the_wire(body + f"{crc:015b}")) + 3 + 7 + 3


def test_frame_bits_equal_a_bit_serial_transmitter_on_random_frames():
    import random
    rng = random.Random(11)
    for _ in range(3000):
        ext, rtr = rng.random() < 0.5, rng.random() < 0.1
        ident, dlc = rng.randrange(1 << 29 if ext else 1 << 11), rng.randrange(9)
        data = bytes(rng.choice((0, 0xFF, 0x0F, 0xF0, rng.randrange(256))) for _ in range(dlc))
        assert frame_bits(ident, data, is_extended_id=ext, is_remote_frame=rtr, dlc=dlc) == \
            _frame_bits_iso(ident, ext, rtr, dlc, data), (ident, ext, rtr, dlc, data.hex())


def test_remote_frame_has_no_data_field():
    # A remote frame with DLC 8 is as long as a data frame with no data (different DLC bits).
    assert frame_bits(0x123, is_remote_frame=True, dlc=8) < frame_bits(0x123, bytes(8))
    assert 47 <= frame_bits(0x123, is_remote_frame=True, dlc=8) <= 55


def test_the_c_length_refuses_a_dlc_past_8():
    """The C length's buffer holds 8 data bytes: a DLC outside 0..8 is refused (-2 from the C
    function, a ValueError from exact_frame_bits), not written past it."""
    from can_emulator import native
    from can_emulator.frame_timing import exact_frame_bits
    for dlc in (9, 15, 40, -1):
        assert native.frame_bits(0x1FFFFFFF, 1, 0, dlc, b"\xff" * 8) == -2
        with pytest.raises(ValueError, match="DLC"):
            exact_frame_bits(0x1FFFFFFF, True, False, dlc, b"\xff" * 8)
    assert exact_frame_bits(0x1FFFFFFF, True, False, 8, b"\xff" * 8) == \
        frame_bits(0x1FFFFFFF, b"\xff" * 8, is_extended_id=True)


def test_out_of_range_rejected():
    with pytest.raises(ValueError, match="out of range"):
        frame_bits(0x800, b"")
    with pytest.raises(ValueError, match="out of range"):
        frame_bits(0x20000000, b"", is_extended_id=True)
    with pytest.raises(ValueError, match="DLC 9"):
        frame_bits(0x1, bytes(9))
    assert ERROR_FRAME_BITS > 0


def test_arbitration_order_matches_wire_bits():
    # standard beats extended with the same base ID; data beats remote; lower ID wins
    std = arbitration_key(0x100, False)
    ext_same_base = arbitration_key(0x100 << 18, True)
    assert std < ext_same_base
    assert arbitration_key(0x100, False, True) < ext_same_base
    assert std < arbitration_key(0x100, False, True)
    assert arbitration_key(0x0FF << 18 | 0x3FFFF, True) < std
    assert arbitration_key(0x000, False) < arbitration_key(0x001, False)


def test_packed_frames_equal_a_bit_serial_transmitter_and_invalid_ones_are_refused():
    """The bus's per-frame entry (a member's 16-byte struct can_frame, compiled) gives the
    bit-serial transmitter's length for random frames, whatever the bytes beyond the DLC, and
    refuses what the bus must refuse."""
    import random
    rng = random.Random(7)
    for _ in range(3000):
        ext, rtr = rng.random() < 0.5, rng.random() < 0.1
        ident, dlc = rng.randrange(1 << 29 if ext else 1 << 11), rng.randrange(9)
        raw = bytes(rng.choice((0, 0xFF, 0x0F, 0xF0, rng.randrange(256))) for _ in range(8))
        can_id = ident | (0x80000000 if ext else 0) | (0x40000000 if rtr else 0)
        packed = struct.pack("=IBBBB8s", can_id, dlc, 0, 0, 0, raw)
        assert can_frame_bits(packed) == _frame_bits_iso(ident, ext, rtr, dlc, raw[:dlc]), \
            (hex(can_id), dlc, raw.hex())
    assert can_frame_bits(struct.pack("=IB3x8s", 0x20000001, 1, b"")) == -1   # error flag
    assert can_frame_bits(struct.pack("=IB3x8s", 0x123, 9, b"")) == -2        # length > 8
    assert can_frame_bits(struct.pack("=IB3x8s", 0x800, 1, b"")) == -3        # 12-bit ID, SFF
    assert can_frame_bits(struct.pack("=IB3x8s", 0x80000000 | 0x1FFFFFFF, 0, b"")) == 74


def test_missing_c_compiler_is_a_clear_error(monkeypatch):
    """The compiled frame length cannot be built without a C compiler: the error says so and
    what to do (the library already built is left alone)."""
    from can_emulator import native
    monkeypatch.setenv("CC", "/nonexistent/cc")
    with pytest.raises(native.NativeBuildError, match="C compiler.*make"):
        native.build()
    assert native.library_path().is_file()
