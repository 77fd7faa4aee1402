"""Exact length on the wire of classical CAN 2.0A / 2.0B frames, and their duration at a bitrate.

A frame's bits: SOF, arbitration field, control field, data, CRC-15 — all bit-stuffed (after five
equal bits the transmitter inserts one of opposite value, and that stuff bit counts towards the next
run) — then CRC delimiter, ACK slot, ACK delimiter, 7-bit EOF and the 3-bit intermission, which
are not stuffed. The CRC-15 (polynomial 0x4599, initial value 0) covers SOF through the last data
bit before stuffing. The numbers equal can-utils' ``canframelen.c`` in its "exact" mode for data
frames (see tests/test_can_bus_timing.py for the reference vectors and their provenance).

One deliberate difference: a remote (RTR) frame carries no data field on the wire, whatever its
DLC; can-utils counts ``dlc`` data bytes for RTR frames too. Here an RTR frame is counted as the
real bus sends it.

CAN FD is not modelled (can-utils has no exact FD count either).
"""
from __future__ import annotations

import re
from functools import lru_cache

#: bits after the CRC that are never stuffed: CRC delimiter 1, ACK slot 1, ACK delimiter 1, EOF 7,
#: intermission 3.
TRAILER_BITS = 3 + 7 + 3

#: an error frame as the emulator puts it on the bus after a detected error: 6-bit error flag,
#: up to 6 bits of superposed flags from other nodes, 8-bit delimiter, 3-bit intermission.
ERROR_FRAME_BITS = 6 + 6 + 8 + 3

_CRC15_POLY = 0x4599
_RUNS = re.compile(r"0+|1+")


def _crc15_table() -> tuple[int, ...]:
    table = []
    for byte in range(256):
        crc = byte << 7
        for _ in range(8):
            crc = ((crc << 1) ^ _CRC15_POLY) if crc & 0x4000 else (crc << 1)
            crc &= 0x7FFF
        table.append(crc)
    return tuple(table)


_CRC15_TABLE = _crc15_table()


def crc15(bits: int, nbits: int) -> int:
    """CAN CRC-15 of the ``nbits`` least significant bits of ``bits`` (MSB first).

    Leading zero bits do not change a CRC with initial value 0, so the sequence is left-padded
    with zeros to whole bytes and run through the byte-wise table.
    """
    nbytes = (nbits + 7) // 8
    crc = 0
    for byte in bits.to_bytes(nbytes, "big"):
        crc = (_CRC15_TABLE[((crc >> 7) ^ byte) & 0xFF] ^ (crc << 8)) & 0x7FFF
    return crc


def stuff_bit_count(bitstring: str) -> int:
    """Number of stuff bits a transmitter inserts into ``bitstring`` (a str of '0'/'1').

    After five consecutive equal bits one opposite bit is inserted; that stuff bit starts the
    next run, so a run that ends exactly with a stuff bit lends one bit to the following run.
    A run of five that ends on the last bit still gets its stuff bit (as on the wire, where the
    CRC delimiter follows it).
    """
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


# The same rule as a byte-wise automaton, for the per-frame hot path (every distinct frame on the
# bus needs its length; MIT traffic makes nearly every frame distinct). State = (value of the
# last bit on the wire, how many equal bits end the wire so far: 0..4) as v * 5 + count; state 5
# (value 1, none yet) is the start, as :func:`stuff_bit_count` begins. A count reaching 5
# inserts a stuff bit of the other value, which then counts 1.
def _stuff_step(state: int, bit: int) -> tuple[int, int]:
    v, count = divmod(state, 5)
    if bit != v or count == 0:
        return 0, bit * 5 + 1
    if count + 1 == 5:
        return 1, (1 - v) * 5 + 1
    return 0, state + 1


def _run_bits(state: int, value: int, h: int, step) -> tuple[int, int]:
    """Feed the ``h`` low bits of ``value`` (MSB first) from ``state``: (stuff bits, state)."""
    n = 0
    for k in range(h - 1, -1, -1):
        inc, state = step[state][(value >> k) & 1]
        n += inc
    return n, state


_STUFF_START = 5
_STEP = tuple(tuple(_stuff_step(state, bit) for bit in (0, 1)) for state in range(10))


def _stuff_table() -> tuple[tuple[int, int], ...]:
    """Per state and byte: (stuff bits, state after the byte), at index state * 256 + byte."""
    return tuple(_run_bits(state, byte, 8, _STEP) for state in range(10) for byte in range(256))


def _stuff_head_table() -> tuple[tuple[int, int], ...]:
    """From the start state, the first ``h`` (0..7) bits of a stream with value ``x``:
    (stuff bits, state), at index h * 256 + x."""
    return tuple(_run_bits(_STUFF_START, x, h, _STEP) for h in range(8) for x in range(256))


_STUFF_TABLE = _stuff_table()
_STUFF_HEAD = _stuff_head_table()


def stuff_bits_of(bits: int, nbits: int) -> int:
    """:func:`stuff_bit_count` of the ``nbits`` least significant bits of ``bits`` (MSB first),
    a byte at a time (the ``nbits % 8`` leading bits first)."""
    head = nbits % 8
    body = nbits - head
    stuffed, state = _STUFF_HEAD[head * 256 + ((bits >> body) & 0xFF)]
    table = _STUFF_TABLE
    for byte in (bits & ((1 << body) - 1)).to_bytes(body // 8, "big"):
        inc, state = table[state * 256 + byte]
        stuffed += inc
    return stuffed


def _unstuffed_bits(arbitration_id: int, is_extended_id: bool, is_remote_frame: bool,
                    dlc: int, data: bytes) -> tuple[int, int]:
    """(bits, nbits) of SOF..last data bit, MSB first, before stuffing."""
    rtr = 1 if is_remote_frame else 0
    payload = b"" if is_remote_frame else bytes(data[:dlc])
    if is_extended_id:
        base = (arbitration_id >> 18) & 0x7FF
        ext = arbitration_id & 0x3FFFF
        # SOF(0) base(11) SRR(1) IDE(1) ext(18) RTR r1(0) r0(0) DLC(4)
        bits = (((((base << 2) | 0b11) << 18 | ext) << 1 | rtr) << 2) << 4 | (dlc & 0xF)
        nbits = 1 + 11 + 1 + 1 + 18 + 1 + 2 + 4
    else:
        # SOF(0) ID(11) RTR IDE(0) r0(0) DLC(4)
        bits = (((arbitration_id & 0x7FF) << 1 | rtr) << 2) << 4 | (dlc & 0xF)
        nbits = 1 + 11 + 1 + 2 + 4
    for byte in payload:
        bits = (bits << 8) | byte
    nbits += 8 * len(payload)
    return bits, nbits


def exact_frame_bits(arbitration_id: int, is_extended_id: bool, is_remote_frame: bool,
                     dlc: int, data: bytes) -> int:
    """:func:`frame_bits` of an already validated frame (``data`` = its ``dlc`` data bytes, b""
    for a remote frame), without the checks and uncached: the bus server's per-frame path, which
    caches whole frames itself."""
    bits, nbits = _unstuffed_bits(arbitration_id, is_extended_id, is_remote_frame, dlc, data)
    crc = crc15(bits, nbits)
    return nbits + 15 + stuff_bits_of((bits << 15) | crc, nbits + 15) + TRAILER_BITS


_frame_bits_cached = lru_cache(maxsize=65536)(exact_frame_bits)


def frame_bits(arbitration_id: int, data: bytes = b"", *, is_extended_id: bool = False,
               is_remote_frame: bool = False, dlc: int | None = None) -> int:
    """Exact number of bit times the frame occupies the bus, intermission included.

    ``dlc`` defaults to ``len(data)``; for a remote frame it is the requested length (no data is
    sent). Raises ValueError for an identifier or length a classical CAN frame cannot carry.
    """
    if dlc is None:
        dlc = len(data)
    limit = 0x1FFFFFFF if is_extended_id else 0x7FF
    if not 0 <= arbitration_id <= limit:
        kind = "extended (29-bit)" if is_extended_id else "standard (11-bit)"
        raise ValueError(f"arbitration ID 0x{arbitration_id:X} out of range for a {kind} frame")
    if not 0 <= dlc <= 8:
        raise ValueError(f"DLC {dlc} out of range 0..8 for a classical CAN frame")
    if not is_remote_frame and len(data) < dlc:
        raise ValueError(f"DLC {dlc} but only {len(data)} data bytes")
    return _frame_bits_cached(arbitration_id, bool(is_extended_id), bool(is_remote_frame), dlc,
                              bytes(data[:dlc]) if not is_remote_frame else b"")


def message_bits(msg) -> int:
    """:func:`frame_bits` of a ``can.Message`` (error frames: :data:`ERROR_FRAME_BITS`)."""
    if msg.is_error_frame:
        return ERROR_FRAME_BITS
    if msg.is_fd:
        raise ValueError("CAN FD frames are not modelled by the emulator (classical CAN only)")
    return frame_bits(msg.arbitration_id, bytes(msg.data), is_extended_id=msg.is_extended_id,
                      is_remote_frame=msg.is_remote_frame, dlc=msg.dlc)


def bits_to_ns(bits: int, bitrate: int) -> int:
    """Duration in integer nanoseconds of ``bits`` bit times at ``bitrate`` bit/s (rounded)."""
    return (bits * 1_000_000_000 + bitrate // 2) // bitrate


def frame_duration(arbitration_id: int, data: bytes = b"", bitrate: int = 1_000_000, **kw) -> float:
    """Seconds the frame occupies the bus at ``bitrate`` (see :func:`frame_bits`)."""
    return frame_bits(arbitration_id, data, **kw) / bitrate


def arbitration_key(arbitration_id: int, is_extended_id: bool, is_remote_frame: bool = False) -> int:
    """Sort key that orders frames as bus arbitration does: smaller wins.

    The bits compared, in order, are the 11 base-ID bits, then for a standard frame RTR (0 data,
    1 remote) and IDE=0, for an extended frame SRR=1 and IDE=1, then the 18 ID-extension bits
    and RTR. So a standard frame beats an extended frame with the same 11 base bits, and a
    data frame beats a remote frame with the same ID.
    """
    if is_extended_id:
        base = (arbitration_id >> 18) & 0x7FF
        ext = arbitration_id & 0x3FFFF
        return (((base << 2) | 0b11) << 19) | (ext << 1) | (1 if is_remote_frame else 0)
    rtr = 1 if is_remote_frame else 0
    return ((((arbitration_id & 0x7FF) << 2) | (rtr << 1)) << 19)
