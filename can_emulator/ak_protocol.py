"""The AK-series (CubeMars / T-Motor) CAN protocol: the one codec both sides of the bus use.

Pure Python, standard library only (no numpy, no emulator), so a controller can import it cheaply;
where it is built, the same code runs compiled by Cython (:mod:`can_emulator.compiled`;
``ak_protocol.pxd`` declares :class:`MitCodec`, the emulated motor's per-frame arithmetic, and
:class:`MitPacker` / :class:`MitReplyDecoder`, a client's).
Every fact below is from ``docs/ak_series_can.md`` in the steering repository, which names its
sources: MAN = CubeMars AK Series Actuator Driver Manual V1.0.8, TCC = TMotorCANControl 1.2.6,
BK = Ben Katz's motorcontrol firmware, DFKI = mini-cheetah-tmotor-python-can.

MIT mode (standard 11-bit IDs, 8-byte command to ID = motor ID)
    command  p 16 bit | v 12 | kp 12 | kd 12 | t_ff 12, big-endian bit packing
    reply    [motor ID, p 16, v 12, torque 12, temperature, error] (8 bytes; 6 on old firmware,
             without temperature and error), sent to the master ID (0 by default, BK) and matched
             by clients on data[0] (TCC)
    special  FF FF FF FF FF FF FF FC / FD / FE: enter motor mode / exit motor mode / set zero

Two float->uint conventions exist and both are here, because they give different bytes:
    BK  ``float_to_uint_bk``  ``int((x - min) * (2^b - 1) / span)``: truncates toward zero, no
        clamp; the motor's firmware uses it for replies, and since only the low b bits reach the
        frame, values past the range wrap around (what TCC unwraps by counting crossings).
    TCC ``float_to_uint_tcc`` clamps x to [min, max - 2*span/2^b], then ``int((x-min)*2^b/span)``:
        0 rad -> 32768, +12.5 rad -> 65534. The test vectors in the facts file use it.
Decoding is the same everywhere: ``x = u * span / (2^b - 1) + min`` (``uint_to_float``).

Servo mode (extended 29-bit IDs, ID = (mode << 8) | node ID, big-endian integers, MAN)
    0 duty int32 x100000 | 1 current int32 mA | 2 brake current int32 mA | 3 speed int32 ERPM
    4 position int32 deg x10000 | 5 set origin uint8 (0 temporary, 1 permanent, 2 restore default)
    6 position+speed: int32 deg x10000, int16 ERPM/10, int16 ERPM/s /10
    status from the motor on 0x2900 | id: int16 0.1 deg, int16 10 ERPM, int16 10 mA, int8 degC,
    uint8 error.  (TCC 1.2.6 sends position mode as x1e6, the VESC scale; we follow MAN.)
"""
from __future__ import annotations

import functools
import math
from math import isfinite
import struct
from dataclasses import dataclass
from enum import IntEnum

from .compiled import is_build   # (standard library only, as this module)

# ---------------------------------------------------------------------------------------------
# MIT mode: ranges per motor type and firmware version (data, not constants in the code paths)
# ---------------------------------------------------------------------------------------------

P_BITS, V_BITS, KP_BITS, KD_BITS, T_BITS = 16, 12, 12, 12, 12

MASTER_ID = 0
"""Arbitration ID of MIT replies by default: BK replies to the CAN master, ID 0."""


@dataclass(frozen=True)
class MitRanges:
    """The float ranges one firmware maps onto the MIT fields; ``source`` says where they are from."""
    name: str
    p_min: float
    p_max: float
    v_min: float
    v_max: float
    kp_min: float
    kp_max: float
    kd_min: float
    kd_max: float
    t_min: float
    t_max: float
    source: str = ""

    @property
    def p_quantum(self) -> float:
        """Position resolution of one count in rad (3.815e-4 rad for AK80-9)."""
        return (self.p_max - self.p_min) / ((1 << P_BITS) - 1)

    @property
    def v_quantum(self) -> float:
        return (self.v_max - self.v_min) / ((1 << V_BITS) - 1)

    @property
    def t_quantum(self) -> float:
        return (self.t_max - self.t_min) / ((1 << T_BITS) - 1)


def _ranges(name, p, v, t, source, kp=500.0, kd=5.0) -> MitRanges:
    return MitRanges(name, -p, p, -v, v, 0.0, kp, 0.0, kd, -t, t, source)


MIT_RANGES: dict[str, MitRanges] = {
    r.name: r
    for r in (
        _ranges("AK80-9", 12.5, 50.0, 18.0, "CubeMars manual V1.0.8 table; TCC 1.2.6 MIT_Params"),
        _ranges("AK80-9-DFKI-V1.1", 12.5, 22.5, 18.0, "DFKI canmotorlib AK80_9_V1p1_PARAMS"),
        _ranges("AK80-9-DFKI-V2", 12.5, 25.64, 18.0, "DFKI canmotorlib AK80_9_V2_PARAMS"),
        _ranges("AK80-9-V3", 12.56, 65.0, 18.0, "V3 firmware (epicallypowerful MOTOR_PARAMS 'AK80-9-V3')"),
    )
}
"""Known MIT ranges by name. Add a firmware by adding a :class:`MitRanges` here or passing one."""


def mit_ranges(name_or_ranges: "str | MitRanges") -> MitRanges:
    """The :class:`MitRanges` for a name in :data:`MIT_RANGES` (or the argument if it already is one)."""
    if isinstance(name_or_ranges, MitRanges):
        return name_or_ranges
    try:
        return MIT_RANGES[name_or_ranges]
    except KeyError:
        raise ValueError(f"unknown MIT range set {name_or_ranges!r}; known: "
                         f"{', '.join(sorted(MIT_RANGES))}") from None


# ---------------------------------------------------------------------------------------------
# float <-> uint
# ---------------------------------------------------------------------------------------------

def _finite(name: str, x: float) -> float:
    x = float(x)
    if not math.isfinite(x):
        raise ValueError(f"{name} must be a finite number, got {x!r}")
    return x


def float_to_uint_bk(x: float, x_min: float, x_max: float, bits: int) -> int:
    """BK firmware encoder: ``int((x - min) * (2^bits - 1) / span)``, truncating toward zero.

    Not clamped: the result may lie outside [0, 2^bits - 1]; :func:`wrap_uint` keeps the low bits
    as the frame does. Used by the motor for its replies.
    """
    return int((x - x_min) * ((1 << bits) - 1) / (x_max - x_min))


def _tcc_params(x_min: float, x_max: float, bits: int) -> tuple[float, float, float, int]:
    """(lower clamp, upper clamp, counts per unit, top count) of :func:`float_to_uint_tcc`."""
    span = x_max - x_min
    ratio = (1 << bits) / span
    return x_min, x_max - 2.0 / ratio, ratio, int(span * ratio)


def _tcc_count(x: float, lo: float, hi: float, ratio: float, top: int) -> int:
    """:func:`float_to_uint_tcc` on its precomputed :func:`_tcc_params`. (The clamps as
    comparisons: max(x, lo) is lo exactly when x < lo, min(y, hi) is hi exactly when y > hi —
    the same values as min/max, without two calls per clamp.) Compiled, a C function on C
    doubles (ak_protocol.pxd): a NaN raises what ``int`` raises for it, where a C cast would
    give a number."""
    x = lo if x < lo else (hi if x > hi else x)
    y = (x - lo) * ratio
    if y != y:
        raise ValueError("cannot convert float NaN to integer")
    c = int(y)
    return 0 if c < 0 else (top if c > top else c)


def float_to_uint_tcc(x: float, x_min: float, x_max: float, bits: int) -> int:
    """TMotorCANControl encoder: clamp x to [min, max - 2*span/2^bits], then
    ``int((x-min)*2^bits/span)`` (x taken as a float: a float32 or an int computes in double, as
    the packer does)."""
    if isinstance(x, (str, bytes, bytearray)):      # (float() would parse text)
        raise TypeError(f"float_to_uint_tcc: x must be a real number, got {x!r}")
    lo, hi, ratio, top = _tcc_params(x_min, x_max, bits)
    return _tcc_count(float(x), lo, hi, ratio, top)


def wrap_uint(u: int, bits: int) -> int:
    """The low ``bits`` bits of u (two's complement for negatives), as a CAN frame carries them."""
    return u & ((1 << bits) - 1)


def uint_to_float(u: int, x_min: float, x_max: float, bits: int) -> float:
    """Decoder common to all firmwares and clients: ``u * span / (2^bits - 1) + min``."""
    return u * (x_max - x_min) / ((1 << bits) - 1) + x_min


ENCODERS = {"tcc": float_to_uint_tcc, "bk": float_to_uint_bk}


def _encode(x: float, lo: float, hi: float, bits: int, convention: str) -> int:
    if convention == "bk":
        # BK's host-side pack_cmd clamps to the range first (fminf/fmaxf), then truncates.
        return float_to_uint_bk(min(max(x, lo), hi), lo, hi, bits)
    if convention == "tcc":
        return float_to_uint_tcc(x, lo, hi, bits)
    raise ValueError(f"unknown encoder convention {convention!r}; use 'tcc' or 'bk'")


# ---------------------------------------------------------------------------------------------
# MIT command
# ---------------------------------------------------------------------------------------------

@dataclass(frozen=True, init=False)
class MitCommand:
    """An MIT-mode setpoint: tau = kp (p_des - q) + kd (v_des - dq) + t_ff, in output-side units."""
    p_des: float
    v_des: float
    kp: float
    kd: float
    t_ff: float

    def __init__(self, p_des: float, v_des: float, kp: float, kd: float, t_ff: float):
        # the dataclass's frozen __init__ stores each field through object.__setattr__; one
        # instance dict made whole and set is the same object at a fraction of the cost, and its
        # fields read faster than from the instance dict filled in place (a controller makes
        # six per period and reads each field twice: the frame, the log)
        _set_attr(self, "__dict__", {"p_des": p_des, "v_des": v_des, "kp": kp, "kd": kd,
                                     "t_ff": t_ff})


_set_attr = object.__setattr__


def pack_mit_raw(p: int, v: int, kp: int, kd: int, t: int) -> bytes:
    """Pack already-quantised field values into the 8-byte MIT command layout."""
    return bytes((
        (p >> 8) & 0xFF, p & 0xFF,
        (v >> 4) & 0xFF, ((v & 0xF) << 4) | ((kp >> 8) & 0xF),
        kp & 0xFF,
        (kd >> 4) & 0xFF, ((kd & 0xF) << 4) | ((t >> 8) & 0xF),
        t & 0xFF,
    ))


def unpack_mit_raw(data: bytes) -> tuple[int, int, int, int, int]:
    """The five raw field values (p, v, kp, kd, t) of an 8-byte MIT command."""
    d = bytes(data)
    if len(d) != 8:
        raise ValueError(f"MIT command needs 8 data bytes, got {len(d)}")
    return ((d[0] << 8) | d[1], (d[2] << 4) | (d[3] >> 4), ((d[3] & 0xF) << 8) | d[4],
            (d[5] << 4) | (d[6] >> 4), ((d[6] & 0xF) << 8) | d[7])


def pack_mit_command(p_des: float, v_des: float, kp: float, kd: float, t_ff: float,
                     ranges: "str | MitRanges" = "AK80-9", convention: str = "tcc") -> bytes:
    """The 8 data bytes of an MIT command. Out-of-range values are clamped (both conventions)."""
    return mit_command_packer(ranges, convention)(p_des, v_des, kp, kd, t_ff)


@functools.lru_cache(maxsize=64)
def _packer(r: MitRanges, convention: str):
    if convention != "tcc":
        return functools.partial(_pack_mit_command, ranges=r, convention=convention)
    return MitPacker(r).pack


class MitPacker:
    """:func:`pack_mit_command` with TCC's encoder for one range set, its per-field scales
    computed once (:func:`_tcc_params`): a client's per-command path. Compiled
    (ak_protocol.pxd) an extension type, its scales C doubles and :meth:`pack` C arithmetic:
    the same expressions, so the same bytes."""

    def __init__(self, r: MitRanges):
        self.ranges = r
        self.p_lo, self.p_hi, self.p_ratio, self.p_top = _tcc_params(r.p_min, r.p_max, P_BITS)
        self.v_lo, self.v_hi, self.v_ratio, self.v_top = _tcc_params(r.v_min, r.v_max, V_BITS)
        self.kp_lo, self.kp_hi, self.kp_ratio, self.kp_top = _tcc_params(r.kp_min, r.kp_max,
                                                                         KP_BITS)
        self.kd_lo, self.kd_hi, self.kd_ratio, self.kd_top = _tcc_params(r.kd_min, r.kd_max,
                                                                         KD_BITS)
        self.t_lo, self.t_hi, self.t_ratio, self.t_top = _tcc_params(r.t_min, r.t_max, T_BITS)

    def pack(self, p_des, v_des, kp, kd, t_ff) -> bytes:
        """The 8 data bytes: float_to_uint_tcc per field, then pack_mit_raw's layout as four
        big-endian 16-bit words: p (16 bits); v (12) and kp's high 4; kp's low 8 and kd's high
        8; kd's low 4 and t (12). ValueError naming the first value that is not finite."""
        x_p, x_v, x_kp, x_kd, x_t = float(p_des), float(v_des), float(kp), float(kd), float(t_ff)
        # (x - x is 0.0 exactly for every finite x, NaN for a NaN or an infinity)
        if not (x_p - x_p == 0.0 and x_v - x_v == 0.0 and x_kp - x_kp == 0.0
                and x_kd - x_kd == 0.0 and x_t - x_t == 0.0):
            return _pack_mit_command(x_p, x_v, x_kp, x_kd, x_t, self.ranges, "tcc")   # (raises)
        p = _tcc_count(x_p, self.p_lo, self.p_hi, self.p_ratio, self.p_top)
        v = _tcc_count(x_v, self.v_lo, self.v_hi, self.v_ratio, self.v_top)
        k = _tcc_count(x_kp, self.kp_lo, self.kp_hi, self.kp_ratio, self.kp_top)
        d = _tcc_count(x_kd, self.kd_lo, self.kd_hi, self.kd_ratio, self.kd_top)
        t = _tcc_count(x_t, self.t_lo, self.t_hi, self.t_ratio, self.t_top)
        return _MIT_WORDS.pack(p & 0xFFFF, ((v & 0xFFF) << 4) | ((k >> 8) & 0xF),
                               ((k & 0xFF) << 8) | ((d >> 4) & 0xFF),
                               ((d & 0xF) << 12) | (t & 0xFFF))


_MIT_WORDS = struct.Struct(">4H")     # an MIT command's 8 bytes as four 16-bit words


def mit_command_packer(ranges: "str | MitRanges" = "AK80-9", convention: str = "tcc"):
    """``pack(p_des, v_des, kp, kd, t_ff) -> bytes``: :func:`pack_mit_command` for one motor's
    ranges, its per-field scales computed once (a client's per-command path)."""
    return _packer(mit_ranges(ranges), convention)


def _pack_mit_command(p_des, v_des, kp, kd, t_ff, ranges, convention) -> bytes:
    r = ranges
    vals = [_finite(n, x) for n, x in
            (("p_des", p_des), ("v_des", v_des), ("kp", kp), ("kd", kd), ("t_ff", t_ff))]
    return pack_mit_raw(
        _encode(vals[0], r.p_min, r.p_max, P_BITS, convention),
        _encode(vals[1], r.v_min, r.v_max, V_BITS, convention),
        _encode(vals[2], r.kp_min, r.kp_max, KP_BITS, convention),
        _encode(vals[3], r.kd_min, r.kd_max, KD_BITS, convention),
        _encode(vals[4], r.t_min, r.t_max, T_BITS, convention),
    )


def unpack_mit_command(data: bytes, ranges: "str | MitRanges" = "AK80-9") -> MitCommand:
    """Decode 8 command bytes as the firmware does (``uint_to_float`` per field)."""
    return MitCodec.of(mit_ranges(ranges)).command(data)


_P_N, _V_N, _KP_N, _KD_N, _T_N = ((1 << b) - 1 for b in (P_BITS, V_BITS, KP_BITS, KD_BITS, T_BITS))

# whether this module runs as its compiled build (told without importing Cython: the codec
# stays standard library only)
_COMPILED = is_build(__file__)


class MitCodec:
    """The per-frame arithmetic of one range set with its constants computed once: the same
    expressions as :func:`uint_to_float` and :func:`float_to_uint_bk` (``u * span / n + min``,
    ``int((x - min) * n / span)``, span = max - min, n = 2^bits - 1), so the same numbers — the
    path :func:`unpack_mit_command` and :func:`pack_mit_reply` take, and the emulated motor's.
    Compiled (ak_protocol.pxd) the constants are C doubles (a range's ints converted exactly, as
    Python's mixed arithmetic converts them) and a compiled caller calls its methods in C."""

    _cache = {}

    def __init__(self, r: MitRanges):
        self.ranges = r
        self._encoding, self._offset = "raw", TEMPERATURE_OFFSETS["raw"]   # (reply: the last)
        self.p_min, self.p_span = r.p_min, r.p_max - r.p_min
        self.v_min, self.v_span = r.v_min, r.v_max - r.v_min
        self.kp_min, self.kp_span = r.kp_min, r.kp_max - r.kp_min
        self.kd_min, self.kd_span = r.kd_min, r.kd_max - r.kd_min
        self.t_min, self.t_span = r.t_min, r.t_max - r.t_min

    @classmethod
    def of(cls, r: MitRanges) -> "MitCodec":
        c = cls._cache.get(r)
        if c is None:
            if len(cls._cache) >= 64:     # (bounded, as the client side's lru_caches)
                cls._cache.clear()
            c = cls._cache[r] = cls(r)
        return c

    def command(self, data: bytes) -> MitCommand:
        """:func:`unpack_mit_command`."""
        return MitCommand(*self.command_fields(data))

    def command_fields(self, data: bytes) -> tuple[float, float, float, float, float]:
        """:meth:`command` as the tuple (p_des, v_des, kp, kd, t_ff), without the object (the
        emulated motor's path, once per command)."""
        d = data if type(data) is bytes else bytes(data)   # (a node's frame data: bytes)
        if len(d) != 8:
            raise ValueError(f"MIT command needs 8 data bytes, got {len(d)}")
        return (((d[0] << 8) | d[1]) * self.p_span / _P_N + self.p_min,
                ((d[2] << 4) | (d[3] >> 4)) * self.v_span / _V_N + self.v_min,
                (((d[3] & 0xF) << 8) | d[4]) * self.kp_span / _KP_N + self.kp_min,
                ((d[5] << 4) | (d[6] >> 4)) * self.kd_span / _KD_N + self.kd_min,
                (((d[6] & 0xF) << 8) | d[7]) * self.t_span / _T_N + self.t_min)

    def reply(self, motor_id: int, position: float, velocity: float, torque: float,
              temperature: float = 25.0, error: int = 0, length: int = 8,
              temperature_encoding: str = "raw") -> bytes:
        """:func:`pack_mit_reply`."""
        mid = int(motor_id)
        if not 0 <= mid <= 0xFF:
            raise ValueError(f"motor_id must be 0..255, got {motor_id!r}")
        if length not in (6, 8):
            raise ValueError(f"MIT reply length must be 6 or 8, got {length!r}")
        x_p, x_v, x_t = float(position), float(velocity), float(torque)
        # (x - x is 0.0 exactly for every finite x, NaN for a NaN or an infinity)
        if not (x_p - x_p == 0.0 and x_v - x_v == 0.0 and x_t - x_t == 0.0):
            _finite("position", x_p)             # (raises, naming the first one that is not)
            _finite("velocity", x_v)
            _finite("torque", x_t)
        # float_to_uint_bk, then wrap_uint (the low bits, as the frame keeps them); compiled,
        # the same in C integers (see _c_wrap in the .pxd)
        if _COMPILED:
            p = _c_wrap((x_p - self.p_min) * _P_N / self.p_span, _P_N)  # noqa: F821 (the .pxd)
            v = _c_wrap((x_v - self.v_min) * _V_N / self.v_span, _V_N)  # noqa: F821
            t = _c_wrap((x_t - self.t_min) * _T_N / self.t_span, _T_N)  # noqa: F821
        else:
            p = int((x_p - self.p_min) * _P_N / self.p_span) & _P_N
            v = int((x_v - self.v_min) * _V_N / self.v_span) & _V_N
            t = int((x_t - self.t_min) * _T_N / self.t_span) & _T_N
        # (the layout of pack_mit_reply's bytes as id, p, v's high 8 bits, v's low 4 and t as a
        # 16-bit word, temperature, error: one struct call; compiled, an 8-byte reply's bytes are
        # written in C)
        w = ((v & 0xF) << 12) | t
        if length == 6:
            return _MIT_REPLY6.pack(mid, p, v >> 4, w)
        if temperature_encoding is self._encoding:   # (a node asks with one encoding: its offset
            off = self._offset                       # is looked up once)
        else:
            off = TEMPERATURE_OFFSETS.get(temperature_encoding)
            if off is not None:
                self._encoding, self._offset = temperature_encoding, off
        if off is not None:
            x_temp = float(temperature)
        if off is None or not isfinite(x_temp):
            temp = encode_temperature(temperature, temperature_encoding)   # (raises)
        elif _COMPILED:
            # encode_temperature in C: rint is round-half-even, as Python's round of a float;
            # the saturation on the double (no C integer overflow for a large temperature)
            r = rint(x_temp) + off  # noqa: F821 (ak_protocol.pxd)
            temp = 0 if r < 0.0 else 255 if r > 255.0 else int(r)
        else:
            temp = min(max(int(round(x_temp)) + off, 0), 255)      # encode_temperature
        if _COMPILED:
            return _c_bytes8(mid, p >> 8, p & 0xFF, v >> 4, w >> 8, w & 0xFF, temp,  # noqa: F821
                             int(error) & 0xFF)
        return _MIT_REPLY8.pack(mid, p, v >> 4, w, temp, int(error) & 0xFF)


_MIT_REPLY6, _MIT_REPLY8 = struct.Struct(">BHBH"), struct.Struct(">BHBHBB")


# ---------------------------------------------------------------------------------------------
# Special frames
# ---------------------------------------------------------------------------------------------

class Special(IntEnum):
    """Last byte of the special MIT frames (the first seven bytes are all 0xFF)."""
    ENTER_MOTOR_MODE = 0xFC
    EXIT_MOTOR_MODE = 0xFD
    SET_ZERO = 0xFE


def special_frame(kind: Special) -> bytes:
    """The 8 data bytes of a special frame, e.g. ``FF FF FF FF FF FF FF FC`` for enter."""
    return b"\xff" * 7 + bytes((int(Special(kind)),))


ENTER_MOTOR_MODE = special_frame(Special.ENTER_MOTOR_MODE)
EXIT_MOTOR_MODE = special_frame(Special.EXIT_MOTOR_MODE)
SET_ZERO = special_frame(Special.SET_ZERO)


def parse_special(data: bytes) -> Special | None:
    """Which special frame ``data`` is, or None for an ordinary command (or anything else)."""
    d = bytes(data)
    if len(d) == 8 and d[:7] == b"\xff" * 7 and d[7] in (0xFC, 0xFD, 0xFE):
        return Special(d[7])
    return None


# ---------------------------------------------------------------------------------------------
# Reply, temperature, error codes
# ---------------------------------------------------------------------------------------------

class MitError(IntEnum):
    """Error byte of an 8-byte MIT reply (TCC's table)."""
    NONE = 0
    OVER_TEMPERATURE = 1
    OVER_CURRENT = 2
    OVER_VOLTAGE = 3
    UNDER_VOLTAGE = 4
    ENCODER = 5
    PHASE_CURRENT_UNBALANCE = 6


TEMPERATURE_OFFSETS = {"raw": 0, "offset40": 40}
"""Temperature byte encodings: ``raw`` byte = degC (what TCC reads; it faults above 50), and
``offset40`` byte = degC + 40 (newer CubeMars manual)."""


def encode_temperature(celsius: float, encoding: str = "raw") -> int:
    """The temperature byte for ``celsius`` (rounded, saturated to 0..255)."""
    off = _temperature_offset(encoding)
    return min(max(int(round(_finite("temperature", celsius))) + off, 0), 255)


def decode_temperature(byte: int, encoding: str = "raw") -> int:
    """Degrees Celsius from a temperature byte."""
    return int(byte) - _temperature_offset(encoding)


def _temperature_offset(encoding: str) -> int:
    try:
        return TEMPERATURE_OFFSETS[encoding]
    except KeyError:
        raise ValueError(f"unknown temperature encoding {encoding!r}; known: "
                         f"{', '.join(TEMPERATURE_OFFSETS)}") from None


@dataclass(frozen=True)
class MitReply:
    """A decoded MIT reply. ``temperature`` (degC) and ``error`` are None for a 6-byte reply."""
    motor_id: int
    position: float
    velocity: float
    torque: float
    temperature: int | None = None
    error: int | None = None


def pack_mit_reply(motor_id: int, position: float, velocity: float, torque: float,
                   ranges: "str | MitRanges" = "AK80-9", temperature: float = 25.0,
                   error: int = 0, length: int = 8, temperature_encoding: str = "raw") -> bytes:
    """A reply as the firmware builds it: BK encoder, low bits kept, so p and v wrap past the range.

    ``length`` 8 (with temperature and error bytes) or 6 (legacy firmware).
    """
    return MitCodec.of(mit_ranges(ranges)).reply(motor_id, position, velocity, torque, temperature,
                                                 error, length, temperature_encoding)


def unpack_mit_reply(data: bytes, ranges: "str | MitRanges" = "AK80-9",
                     temperature_encoding: str = "raw") -> MitReply:
    """Decode a 6- or 8-byte MIT reply."""
    return MitReply(*mit_reply_decoder(ranges, temperature_encoding)(data))


@functools.lru_cache(maxsize=64)
def _reply_decoder(r: MitRanges, temperature_encoding: str):
    return MitReplyDecoder(r, temperature_encoding).decode


class MitReplyDecoder:
    """:func:`unpack_mit_reply`'s fields for one range set and temperature encoding, the
    scales computed once: a client's per-reply path. uint_to_float per field, ``u * span /
    (2^bits - 1) + min``, the span and the divisor computed once (the divisor as a float: the
    same quotient). Compiled (ak_protocol.pxd) an extension type, its scales C doubles and
    :meth:`decode` C arithmetic on the bytes: the same expressions, so the same numbers."""

    def __init__(self, r: MitRanges, temperature_encoding: str):
        self.temperature_encoding = temperature_encoding
        self.offset = TEMPERATURE_OFFSETS.get(temperature_encoding)   # (None: unknown)
        self.p0, self.ps, self.pd = r.p_min, r.p_max - r.p_min, float((1 << P_BITS) - 1)
        self.v0, self.vs, self.vd = r.v_min, r.v_max - r.v_min, float((1 << V_BITS) - 1)
        self.t0, self.ts, self.td = r.t_min, r.t_max - r.t_min, float((1 << T_BITS) - 1)

    def decode(self, data) -> tuple:
        """(motor_id, position, velocity, torque, temperature, error) of a 6- or 8-byte reply
        (temperature and error None for 6); ValueError for another length."""
        n = len(data)
        if n != 8 and n != 6:
            raise ValueError(f"MIT reply must have 6 or 8 data bytes, got {n}")
        # (a received python-can Message's data is a bytearray: read as it is, not copied)
        d = data if type(data) is bytearray else bytearray(data)
        temp = err = None
        if n == 8:
            if self.offset is None:
                _temperature_offset(self.temperature_encoding)     # (raises, naming it)
            temp, err = d[6] - self.offset, d[7]
        vt = d[4]
        return (d[0], (d[1] * 256 + d[2]) * self.ps / self.pd + self.p0,
                (d[3] * 16 + (vt >> 4)) * self.vs / self.vd + self.v0,
                ((vt & 0xF) * 256 + d[5]) * self.ts / self.td + self.t0, temp, err)


def mit_reply_decoder(ranges: "str | MitRanges" = "AK80-9", temperature_encoding: str = "raw"):
    """``decode(data) -> (motor_id, position, velocity, torque, temperature, error)``:
    :func:`unpack_mit_reply`'s fields as a tuple, for one motor's ranges (the scales computed
    once: a client's per-reply path); ValueError for a length other than 6 or 8."""
    return _reply_decoder(mit_ranges(ranges), temperature_encoding)


# ---------------------------------------------------------------------------------------------
# Servo mode
# ---------------------------------------------------------------------------------------------

class ServoMode(IntEnum):
    """Servo-mode packet types: the high bits of the extended ID (MAN)."""
    DUTY = 0
    CURRENT = 1
    CURRENT_BRAKE = 2
    RPM = 3
    POSITION = 4
    SET_ORIGIN = 5
    POSITION_SPEED = 6


SERVO_STATUS = 0x29
"""Packet type of the status frame the motor sends in servo mode: ID 0x2900 | node ID."""


def servo_id(mode: int, node_id: int) -> int:
    """Extended arbitration ID ``(mode << 8) | node_id``."""
    if not 0 <= int(node_id) <= 0xFF:
        raise ValueError(f"servo node_id must be 0..255, got {node_id!r}")
    return (int(mode) << 8) | int(node_id)


def split_servo_id(arbitration_id: int) -> tuple[int, int]:
    """(packet type, node ID) of an extended servo-mode ID."""
    return (arbitration_id >> 8) & 0x1FFFFF, arbitration_id & 0xFF


@dataclass(frozen=True)
class ServoCommand:
    """A decoded servo-mode command. ``value`` is, by mode: duty (-1..1), current A, brake current A,
    speed ERPM, position deg, origin mode (0/1/2), position deg (with ``speed_erpm``, ``accel_erpm_s``).
    """
    mode: ServoMode
    node_id: int
    value: float
    speed_erpm: float = 0.0
    accel_erpm_s: float = 0.0


_INT32 = (-(1 << 31), (1 << 31) - 1)
_INT16 = (-(1 << 15), (1 << 15) - 1)


def _int_in(name: str, x: float, lim: tuple[int, int]) -> int:
    i = int(_finite(name, x))  # C cast: truncation toward zero, as the manual's sample code
    if not lim[0] <= i <= lim[1]:
        raise ValueError(f"{name} = {x!r} does not fit the frame's integer field")
    return i


def pack_servo_command(mode: ServoMode, node_id: int, value: float, speed_erpm: float = 0.0,
                       accel_erpm_s: float = 0.0) -> tuple[int, bytes]:
    """(extended arbitration ID, data) of a servo-mode command. See the module doc for units."""
    mode = ServoMode(mode)
    if mode == ServoMode.DUTY:
        data = struct.pack(">i", _int_in("duty", value * 100000.0, _INT32))
    elif mode in (ServoMode.CURRENT, ServoMode.CURRENT_BRAKE):
        data = struct.pack(">i", _int_in("current", value * 1000.0, _INT32))
    elif mode == ServoMode.RPM:
        data = struct.pack(">i", _int_in("speed", value, _INT32))
    elif mode == ServoMode.POSITION:
        data = struct.pack(">i", _int_in("position", value * 10000.0, _INT32))
    elif mode == ServoMode.SET_ORIGIN:
        if int(value) not in (0, 1, 2):
            raise ValueError(f"set-origin mode must be 0, 1 or 2, got {value!r}")
        data = bytes((int(value),))
    else:  # POSITION_SPEED
        data = struct.pack(">ihh", _int_in("position", value * 10000.0, _INT32),
                           _int_in("speed", speed_erpm / 10.0, _INT16),
                           _int_in("acceleration", accel_erpm_s / 10.0, _INT16))
    return servo_id(mode, node_id), data


_SERVO_DLC = {ServoMode.DUTY: 4, ServoMode.CURRENT: 4, ServoMode.CURRENT_BRAKE: 4,
              ServoMode.RPM: 4, ServoMode.POSITION: 4, ServoMode.SET_ORIGIN: 1,
              ServoMode.POSITION_SPEED: 8}


def unpack_servo_command(arbitration_id: int, data: bytes) -> ServoCommand:
    """Decode a servo-mode command frame; ValueError for an unknown packet type or wrong length."""
    mode_raw, node_id = split_servo_id(arbitration_id)
    try:
        mode = ServoMode(mode_raw)
    except ValueError:
        raise ValueError(f"extended ID 0x{arbitration_id:x}: packet type {mode_raw} is not a "
                         f"servo command") from None
    d = bytes(data)
    if len(d) != _SERVO_DLC[mode]:
        raise ValueError(f"servo {mode.name} frame needs {_SERVO_DLC[mode]} data bytes, got {len(d)}")
    if mode == ServoMode.SET_ORIGIN:
        return ServoCommand(mode, node_id, float(d[0]))
    if mode == ServoMode.POSITION_SPEED:
        pos, spd, acc = struct.unpack(">ihh", d)
        return ServoCommand(mode, node_id, pos / 10000.0, spd * 10.0, acc * 10.0)
    (raw,) = struct.unpack(">i", d)
    scale = {ServoMode.DUTY: 1e-5, ServoMode.CURRENT: 1e-3, ServoMode.CURRENT_BRAKE: 1e-3,
             ServoMode.RPM: 1.0, ServoMode.POSITION: 1e-4}[mode]
    return ServoCommand(mode, node_id, raw * scale)


@dataclass(frozen=True)
class ServoStatus:
    """The servo-mode status frame: output position deg, speed ERPM, current A, degC, error code."""
    node_id: int
    position_deg: float
    speed_erpm: float
    current_a: float
    temperature: int
    error: int


def _sat(x: float, lim: tuple[int, int]) -> int:
    return min(max(int(round(x)), lim[0]), lim[1])


def pack_servo_status(node_id: int, position_deg: float, speed_erpm: float, current_a: float,
                      temperature: float, error: int = 0) -> tuple[int, bytes]:
    """(0x2900 | id, 8 data bytes). Values past a field's range saturate at its limit."""
    data = struct.pack(">hhhbB", _sat(_finite("position", position_deg) * 10.0, _INT16),
                       _sat(_finite("speed", speed_erpm) / 10.0, _INT16),
                       _sat(_finite("current", current_a) * 100.0, _INT16),
                       _sat(_finite("temperature", temperature), (-128, 127)), int(error) & 0xFF)
    return servo_id(SERVO_STATUS, node_id), data


def unpack_servo_status(arbitration_id: int, data: bytes) -> ServoStatus:
    mode, node_id = split_servo_id(arbitration_id)
    if mode != SERVO_STATUS:
        raise ValueError(f"extended ID 0x{arbitration_id:x} is not a servo status frame")
    d = bytes(data)
    if len(d) != 8:
        raise ValueError(f"servo status frame needs 8 data bytes, got {len(d)}")
    pos, spd, cur, temp, err = struct.unpack(">hhhbB", d)
    return ServoStatus(node_id, pos * 0.1, spd * 10.0, cur * 0.01, temp, err)


def erpm_from_output_speed(omega_out: float, pole_pairs: int = 21, gear_ratio: float = 9.0) -> float:
    """Electrical RPM of the rotor for an output speed in rad/s (AK80-9: 21 pole pairs, 9:1)."""
    return omega_out * gear_ratio * pole_pairs * 60.0 / (2.0 * math.pi)


def output_speed_from_erpm(erpm: float, pole_pairs: int = 21, gear_ratio: float = 9.0) -> float:
    """Output speed in rad/s for an electrical RPM."""
    return erpm * 2.0 * math.pi / (60.0 * gear_ratio * pole_pairs)
