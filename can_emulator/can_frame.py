"""Linux SocketCAN frame layout and acceptance filtering, as the kernel defines them.

``struct can_frame`` (<linux/can.h>), 16 bytes, host byte order::

    canid_t can_id;   /* 11/29-bit ID | CAN_EFF_FLAG | CAN_RTR_FLAG | CAN_ERR_FLAG */
    __u8    len;      /* payload length 0..8 */
    __u8    __pad, __res0;
    __u8    len8_dlc; /* DLC 9..15 for an 8-byte payload (unused here: always 0) */
    __u8    data[8];

Filtering follows net/can/af_can.c and raw.c: a frame is delivered to a socket when any of its
``(can_id, can_mask)`` filters matches (``CAN_INV_FILTER`` inverts one); error frames bypass those
filters and are delivered when their error class is in the socket's error mask. python-can's
``can_filters`` dictionaries are converted exactly as python-can's socketcan interface does.
"""
from __future__ import annotations

import operator
import struct
from dataclasses import dataclass

CAN_EFF_FLAG = 0x80000000
CAN_RTR_FLAG = 0x40000000
CAN_ERR_FLAG = 0x20000000
CAN_SFF_MASK = 0x000007FF
CAN_EFF_MASK = 0x1FFFFFFF
CAN_ERR_MASK = 0x1FFFFFFF
CAN_INV_FILTER = 0x20000000

# error classes (linux/can/error.h), in the can_id of an error frame
CAN_ERR_TX_TIMEOUT = 0x00000001
CAN_ERR_LOSTARB = 0x00000002
CAN_ERR_CRTL = 0x00000004
CAN_ERR_PROT = 0x00000008
CAN_ERR_TRX = 0x00000010
CAN_ERR_ACK = 0x00000020
CAN_ERR_BUSOFF = 0x00000040
CAN_ERR_BUSERROR = 0x00000080
CAN_ERR_RESTARTED = 0x00000100
# data[1] controller status, data[2] protocol error type
CAN_ERR_CRTL_TX_PASSIVE = 0x20
CAN_ERR_CRTL_RX_PASSIVE = 0x10
CAN_ERR_PROT_BIT = 0x01
CAN_ERR_PROT_FORM = 0x02
CAN_ERR_PROT_STUFF = 0x04

CAN_FRAME = struct.Struct("=IBBBB8s")
CAN_MTU = CAN_FRAME.size  # 16


@dataclass(frozen=True, slots=True)
class Frame:
    """One classical CAN frame as the bus carries it (immutable)."""

    can_id: int          # with CAN_EFF_FLAG / CAN_RTR_FLAG / CAN_ERR_FLAG as in struct can_frame
    dlc: int
    data: bytes          # exactly ``dlc`` bytes for data frames, b"" for remote frames

    @property
    def arbitration_id(self) -> int:
        return self.can_id & (CAN_EFF_MASK if self.can_id & CAN_EFF_FLAG else CAN_SFF_MASK)

    @property
    def is_extended(self) -> bool:
        return bool(self.can_id & CAN_EFF_FLAG)

    @property
    def is_remote(self) -> bool:
        return bool(self.can_id & CAN_RTR_FLAG)

    @property
    def is_error(self) -> bool:
        return bool(self.can_id & CAN_ERR_FLAG)

    def pack(self) -> bytes:
        """The 16-byte ``struct can_frame``."""
        return CAN_FRAME.pack(self.can_id, self.dlc, 0, 0, 0, self.data.ljust(8, b"\0"))


class FrameError(ValueError):
    """A frame that a classical CAN bus cannot carry (bad ID, length, flags)."""


def make_frame(arbitration_id: int, data: bytes = b"", *, is_extended_id: bool = False,
               is_remote_frame: bool = False, dlc: int | None = None) -> Frame:
    """A validated data or remote frame; raises :class:`FrameError` naming what is wrong."""
    data = bytes(data)
    if dlc is None:
        dlc = len(data)
    limit = CAN_EFF_MASK if is_extended_id else CAN_SFF_MASK
    try:   # (any integer type: numpy's too, as python-can's socketcan packs them; not a float)
        arbitration_id = operator.index(arbitration_id)
    except TypeError:
        raise FrameError(f"arbitration ID {arbitration_id!r} is not an int") from None
    if not 0 <= arbitration_id <= limit:
        kind = "extended 29-bit" if is_extended_id else "standard 11-bit"
        raise FrameError(f"arbitration ID {arbitration_id!r} out of range 0..0x{limit:X} "
                         f"for a {kind} frame")
    if not 0 <= dlc <= 8:
        raise FrameError(f"DLC {dlc} out of range 0..8 (classical CAN; CAN FD is not emulated)")
    if is_remote_frame:
        data = b""
    elif len(data) != dlc:
        raise FrameError(f"DLC {dlc} does not match {len(data)} data bytes")
    can_id = arbitration_id | (CAN_EFF_FLAG if is_extended_id else 0) | \
        (CAN_RTR_FLAG if is_remote_frame else 0)
    return Frame(can_id, dlc, data)


def unpack_frame(buf: bytes) -> Frame:
    """Parse and validate a 16-byte ``struct can_frame`` sent by a member.

    Raises :class:`FrameError` for a wrong size, an error-frame flag (members may not send error
    frames), an ID beyond its format's range or a length above 8.
    """
    if len(buf) != CAN_MTU:
        raise FrameError(f"struct can_frame must be {CAN_MTU} bytes, got {len(buf)}")
    can_id, length, _pad, _res0, _len8_dlc, data = CAN_FRAME.unpack(buf)
    if can_id & CAN_ERR_FLAG:
        raise FrameError("members may not transmit error frames (CAN_ERR_FLAG set)")
    extended = bool(can_id & CAN_EFF_FLAG)
    ident = can_id & ~(CAN_EFF_FLAG | CAN_RTR_FLAG)
    return make_frame(ident, data[:length] if length <= 8 else data, is_extended_id=extended,
                      is_remote_frame=bool(can_id & CAN_RTR_FLAG), dlc=length)


def unpack_any(buf: bytes) -> Frame:
    """Parse a ``struct can_frame`` received from the bus (error frames allowed, no checks)."""
    can_id, length, _pad, _res0, _len8_dlc, data = CAN_FRAME.unpack(buf)
    length = min(length, 8)
    return Frame(can_id, length, b"" if can_id & CAN_RTR_FLAG else data[:length])


def error_frame(err_class: int, data: bytes = bytes(8)) -> Frame:
    """An error frame (CAN_ERR_FLAG | class bits) with the 8 error-detail bytes."""
    return Frame(CAN_ERR_FLAG | (err_class & CAN_ERR_MASK), 8, bytes(data).ljust(8, b"\0")[:8])


# -- acceptance filters -------------------------------------------------------------------------

@dataclass(frozen=True, slots=True)
class KernelFilter:
    """One ``struct can_filter`` after af_can.c's normalisation (can_id already masked)."""

    can_id: int
    mask: int
    inverted: bool

    def matches(self, can_id: int) -> bool:
        hit = (can_id & self.mask) == self.can_id
        return hit != self.inverted


def kernel_filter(can_id: int, can_mask: int) -> KernelFilter:
    """Normalise a ``struct can_filter`` as ``can_rcv_list_find`` in net/can/af_can.c does."""
    inverted = bool(can_id & CAN_INV_FILTER)
    mask = can_mask & ~CAN_ERR_FLAG  # the error-flag bit of a filter mask selects nothing here
    # "ensure valid values in can_mask for 'SFF only' frame filtering"
    if (mask & CAN_EFF_FLAG) and not (can_id & CAN_EFF_FLAG):
        mask &= CAN_SFF_MASK | CAN_EFF_FLAG | CAN_RTR_FLAG
    return KernelFilter(can_id & mask & ~CAN_INV_FILTER, mask, inverted)


def filters_from_python_can(can_filters) -> list[tuple[int, int]]:
    """``struct can_filter`` pairs for python-can ``can_filters`` (as python-can's socketcan packs
    them): ``None`` passes everything; ``"extended": True/False`` restricts to 29/11-bit frames."""
    if can_filters is None:
        return [(0, 0)]
    pairs = []
    for f in can_filters:
        try:
            can_id, can_mask = int(f["can_id"]), int(f["can_mask"])
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(f"bad CAN filter {f!r}: needs integer 'can_id' and 'can_mask'") from exc
        if "extended" in f:
            can_mask |= CAN_EFF_FLAG
            if f["extended"]:
                can_id |= CAN_EFF_FLAG
        pairs.append((can_id & 0xFFFFFFFF, can_mask & 0xFFFFFFFF))
    return pairs


class Acceptance:
    """A socket's receive side: its filter list and error mask (``CAN_RAW_ERR_FILTER``).

    python-can's socketcan interface sets the error mask to all classes, so that is the default.
    """

    def __init__(self, pairs: list[tuple[int, int]] | None = None, err_mask: int = CAN_ERR_MASK):
        self.set(pairs if pairs is not None else [(0, 0)], err_mask)

    def set(self, pairs: list[tuple[int, int]], err_mask: int | None = None) -> None:
        self.filters = [kernel_filter(i, m) for i, m in pairs]
        self.pass_all = any(f.mask == 0 and not f.inverted for f in self.filters)
        if err_mask is not None:
            self.err_mask = err_mask & CAN_ERR_MASK

    def accepts(self, can_id: int) -> bool:
        if can_id & CAN_ERR_FLAG:
            return bool(can_id & self.err_mask)
        if self.pass_all:
            return True
        return any(f.matches(can_id) for f in self.filters)
