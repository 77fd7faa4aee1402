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

from functools import lru_cache

from . import native

#: bits after the CRC that are never stuffed: CRC delimiter 1, ACK slot 1, ACK delimiter 1, EOF 7,
#: intermission 3.
TRAILER_BITS = 3 + 7 + 3

#: an error frame as the emulator puts it on the bus after a detected error: 6-bit error flag,
#: up to 6 bits of superposed flags from other nodes, 8-bit delimiter, 3-bit intermission.
ERROR_FRAME_BITS = 6 + 6 + 8 + 3

# The arithmetic (CRC-15 over SOF..data, stuffing of SOF..CRC) is compiled code on the bus's
# per-frame path: can_emulator/native/m03_frame.c, through :mod:`can_emulator.native`.
# tests/test_can_bus_timing.py checks it against can-utils' vectors and a bit-serial transmitter.
_frame_bits_c = native.frame_bits
can_frame_bits = native.can_frame_bits
"""Exact bits of a member's 16-byte ``struct can_frame`` (host byte order), or a negative
number when the bus must refuse it (-1 error flag, -2 length above 8, -3 ID out of range)."""


def crc15(bits: int, nbits: int) -> int:
    """CAN CRC-15 (polynomial 0x4599, initial value 0) of the ``nbits`` least significant bits
    of ``bits`` (MSB first, at most 160)."""
    if not 0 <= nbits <= 160:
        raise ValueError(f"nbits {nbits}: 0..160")
    return native.crc15_bytes(bits.to_bytes((nbits + 7) // 8, "big"), nbits)


def stuff_bits_of(bits: int, nbits: int) -> int:
    """Number of stuff bits a transmitter inserts into the ``nbits`` least significant bits of
    ``bits`` (MSB first, at most 160): after five consecutive equal bits one opposite bit, which
    starts the next run; a run of five ending on the last bit still gets its stuff bit (as on
    the wire, where the CRC delimiter follows it)."""
    if not 0 <= nbits <= 160:
        raise ValueError(f"nbits {nbits}: 0..160")
    return native.stuff_bits_bytes(bits.to_bytes((nbits + 7) // 8, "big"), nbits)


def exact_frame_bits(arbitration_id: int, is_extended_id: bool, is_remote_frame: bool,
                     dlc: int, data: bytes) -> int:
    """:func:`frame_bits` of an already validated frame (``data`` = its ``dlc`` data bytes, b""
    for a remote frame), without the checks and uncached (but a DLC outside 0..8, which the C
    length refuses, is a ValueError)."""
    bits = _frame_bits_c(arbitration_id, 1 if is_extended_id else 0, 1 if is_remote_frame else 0,
                         dlc, bytes(data).ljust(8, b"\0"))
    if bits < 0:
        raise ValueError(f"exact_frame_bits: DLC {dlc!r} is not 0..8")
    return bits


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
