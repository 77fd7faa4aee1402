"""Frames of M03's sensor nodes: absolute joint encoders (knee, ankle, per leg) and a torso IMU.

The frames are ours (no standard exists for them); they are described in ``m03.dbc`` and packed
and unpacked here with the standard library only, so a controller can import this module (where
it is built, the same code runs compiled by Cython: :mod:`can_emulator.compiled`; the packers,
on every sensor frame's path of a co-simulation, are C functions there, declared in
``sensor_protocol.pxd``, that the compiled sensor nodes call directly, their float and integer
arithmetic C; a reader's decoder, :class:`SensorDecoder`, is an extension type the same way; the
results are the same, tested against the definition in both modes).
The nodes that send them are in :mod:`can_emulator.sensor_nodes`.
All sensor frames are standard 11-bit IDs, little-endian (Intel) integers, with a rolling
8-bit counter and a CRC-8/SAE-J1850 (poly 0x1D, init 0xFF, xor-out 0xFF, check("123456789") =
0x4B) over the two ID bytes (little-endian) and the payload before it, so a controller can detect
stale, repeated or mis-addressed data end to end. IDs 0x110.. lose arbitration to every motor
frame (motor IDs 1..6, replies on 0); a sensor frame already on the bus can still delay a motor
frame by up to its own length (CAN does not pre-empt).

JOINT_ENCODER (0x110 knee_l, 0x111 ankle_l, 0x112 knee_r, 0x113 ankle_r), DLC 4
    int16 angle in counts of 2 pi / 2^14 rad (a 14-bit absolute magnetic encoder, 0.022 deg),
          wrapped to [-pi, pi) (an absolute single-turn sensor), | uint8 counter | uint8 crc
IMU_ORIENTATION (0x120), DLC 6: int16 pitch 1e-4 rad (+-3.28 rad) | int16 pitch rate 1e-3 rad/s
    (+-32.8 rad/s, a +-2000 deg/s gyro range) | uint8 counter | uint8 crc
IMU_ACCEL (0x121), DLC 6: int16 ax 0.01 m/s^2 | int16 az 0.01 m/s^2 (+-327 m/s^2, 33 g)
    | uint8 counter | uint8 crc
Values past a field's range saturate at its limit. Default rate 500 Hz (``period`` 0.002 s).
"""
from __future__ import annotations

import math
import struct
from dataclasses import dataclass

from .compiled import is_build   # (standard library only, as this module)

ENCODER_IDS = {"knee_l": 0x110, "ankle_l": 0x111, "knee_r": 0x112, "ankle_r": 0x113}
IMU_ORIENTATION_ID = 0x120
IMU_ACCEL_ID = 0x121

ENCODER_BITS = 14
ENCODER_COUNT = 2 * math.pi / (1 << ENCODER_BITS)      # rad per count
PITCH_SCALE, RATE_SCALE, ACCEL_SCALE = 1e-4, 1e-3, 1e-2


def crc8_sae_j1850_bitwise(data: bytes) -> int:
    """CRC-8/SAE-J1850: poly 0x1D, init 0xFF, no reflection, xor-out 0xFF (bit by bit: the
    definition; :func:`crc8_sae_j1850` is the same by table)."""
    crc = 0xFF
    for b in data:
        crc ^= b
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1D) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
    return crc ^ 0xFF


def _crc_table() -> tuple[int, ...]:
    """The CRC's table as a tuple (indexing a tuple by an int is one of the interpreter's
    specialised fast paths; indexing bytes is its generic one): every sensor frame's path."""
    table = []
    for i in range(256):
        crc = i
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1D) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
        table.append(crc)
    return tuple(table)


_CRC8_TABLE = _crc_table()


def crc8_sae_j1850(data: bytes) -> int:
    """CRC-8/SAE-J1850: poly 0x1D, init 0xFF, no reflection, xor-out 0xFF (table-driven; every
    sensor frame carries one, so this is on the co-simulation's per-frame path)."""
    crc = 0xFF
    table = _CRC8_TABLE
    for b in data:
        crc = table[crc ^ b]
    return crc ^ 0xFF


# whether this module runs as its compiled build (told without importing Cython: the codec
# stays standard library only); its C declarations, the packers' argument and local types, are
# in sensor_protocol.pxd
_COMPILED = is_build(__file__)


def _as_double(x) -> float:
    """A reading as the packers' C double arguments take it compiled (``PyFloat_AsDouble``: a
    number's value as a float, a numpy float32 widened, so the arithmetic is double's; text
    or None a TypeError), done interpreted: ``ldexp(x, 0)`` takes its argument so and
    returns it as it is."""
    return math.ldexp(x, 0)


def _round(x: float) -> float:
    """``round(x)`` of a float, as a float (half to even; ValueError for a NaN, OverflowError
    for an infinity, as ``round``). Compiled, a finite x is rounded by C's ``rint``: IEEE
    round to nearest, ties to even, the same value as ``round`` gives."""
    if x - x != 0.0:         # (NaN or an infinity: x - x is 0 for every finite x)
        return round(x)      # (raises what round raises)
    if _COMPILED:
        return rint(x)  # noqa: F821 (declared in sensor_protocol.pxd)
    return float(round(x))


def _i16(x: float, scale: float) -> int:
    """x in counts of ``scale``, saturated to an int16 (``min(max(round(x / scale), -32768),
    32767)``, clamped before it is made an int: the same for every finite value)."""
    return int(min(max(_round(x / scale), -32768.0), 32767.0))


_ID_CRC: dict[int, int] = {}   # CRC register after an ID's two bytes (every frame's CRC starts there)


def _id_crc(can_id: int) -> int:
    """The CRC register after the frame's two ID bytes, made once per ID (compiled, a C
    function the packers call per frame: sensor_protocol.pxd)."""
    ids = _ID_CRC
    c = ids.get(can_id)
    if c is None:
        c = 0xFF
        for b in struct.pack("<H", can_id):
            c = _CRC8_TABLE[c ^ b]
        ids[can_id] = c
    return c


_PI, _TWO_PI = math.pi, 2 * math.pi
_HALF_TURN, _TURN = 1 << (ENCODER_BITS - 1), 1 << ENCODER_BITS      # in counts
# the frames' bytes from their values (one C call, no tuple of them made first)
_BYTES4, _BYTES6 = struct.Struct("4B").pack, struct.Struct("6B").pack


def pack_encoder(can_id: int, angle: float, counter: int) -> bytes:
    """4 data bytes for an encoder reading (rad; wrapped to [-pi, pi), quantised to 14 bits).
    The reading is taken as a C double is (:func:`_as_double`)."""
    if not _COMPILED:
        angle = _as_double(angle)
    pi, two_pi, count = _PI, _TWO_PI, ENCODER_COUNT
    wrapped = (angle + pi) % two_pi - pi
    counts = int(_round(wrapped / count))
    half_turn, turn = _HALF_TURN, _TURN
    if counts >= half_turn:
        counts -= turn
    # struct "<hB" and the CRC over the ID bytes and that body, by hand (every sensor frame's
    # path in a co-simulation; tests/test_ak_sensors.py checks it against the definition);
    # compiled, the arithmetic is C on C ints (a table entry read once into each register)
    lo, hi, cnt = counts & 0xFF, (counts >> 8) & 0xFF, counter & 0xFF
    t = _CRC8_TABLE
    c = _id_crc(can_id)
    c = t[c ^ lo]
    c = t[c ^ hi]
    c = t[c ^ cnt]
    if _COMPILED:
        return _c_bytes4(lo, hi, cnt, c ^ 0xFF)  # noqa: F821 (sensor_protocol.pxd)
    return _BYTES4(lo, hi, cnt, c ^ 0xFF)


def _pack_pair(can_id: int, a: float, b: float, scale_a: float, scale_b: float, counter: int) -> bytes:
    ia, ib = _i16(a, scale_a), _i16(b, scale_b)        # struct "<hhB" and the CRC, by hand
    b0, b1, b2, b3, cnt = ia & 0xFF, (ia >> 8) & 0xFF, ib & 0xFF, (ib >> 8) & 0xFF, counter & 0xFF
    t = _CRC8_TABLE
    c = _id_crc(can_id)
    c = t[c ^ b0]
    c = t[c ^ b1]
    c = t[c ^ b2]
    c = t[c ^ b3]
    c = t[c ^ cnt]
    if _COMPILED:
        return _c_bytes6(b0, b1, b2, b3, cnt, c ^ 0xFF)  # noqa: F821 (sensor_protocol.pxd)
    return _BYTES6(b0, b1, b2, b3, cnt, c ^ 0xFF)


def pack_imu_orientation(pitch: float, pitch_rate: float, counter: int) -> bytes:
    """6 data bytes for the IMU's pitch (rad) and pitch rate (rad/s), taken as C doubles are."""
    if not _COMPILED:
        pitch, pitch_rate = _as_double(pitch), _as_double(pitch_rate)
    return _pack_pair(IMU_ORIENTATION_ID, pitch, pitch_rate, PITCH_SCALE, RATE_SCALE, counter)


def pack_imu_accel(ax: float, az: float, counter: int) -> bytes:
    """6 data bytes for the IMU's ax and az (m/s^2), taken as C doubles are."""
    if not _COMPILED:
        ax, az = _as_double(ax), _as_double(az)
    return _pack_pair(IMU_ACCEL_ID, ax, az, ACCEL_SCALE, ACCEL_SCALE, counter)


@dataclass(frozen=True)
class SensorReading:
    """A decoded sensor frame: ``name`` (e.g. ``knee_l``, ``imu_orientation``), values in SI
    (``angle``; or ``pitch``, ``pitch_rate``; or ``ax``, ``az``), the counter and whether the CRC held."""
    name: str
    values: dict
    counter: int
    crc_ok: bool


_NAMES = {v: k for k, v in ENCODER_IDS.items()}


def unpack_sensor(can_id: int, data: bytes) -> SensorReading:
    """Decode any sensor frame (bytes, or any iterable of byte values); ValueError for a foreign
    ID or a wrong length."""
    if not isinstance(data, (bytes, bytearray, memoryview)):
        data = bytes(data)
    kind, a, b, counter, crc_ok = unpack_sensor_fields(can_id, data)
    if kind == ENCODER:
        return SensorReading(_NAMES[can_id], {"angle": a}, counter, crc_ok)
    if kind == IMU_ORIENTATION:
        return SensorReading("imu_orientation", {"pitch": a, "pitch_rate": b}, counter, crc_ok)
    return SensorReading("imu_accel", {"ax": a, "az": b}, counter, crc_ok)


ENCODER, IMU_ORIENTATION, IMU_ACCEL = 0, 1, 2      # unpack_sensor_fields' kinds


for _cid in (*ENCODER_IDS.values(), IMU_ORIENTATION_ID, IMU_ACCEL_ID):
    _id_crc(_cid)        # the shipped IDs' CRC registers made now (the receive path reads them)
_LAYOUT = {**{cid: (ENCODER, 4) for cid in ENCODER_IDS.values()},
           IMU_ORIENTATION_ID: (IMU_ORIENTATION, 6), IMU_ACCEL_ID: (IMU_ACCEL, 6)}
_DECODERS: dict = {}            # frame ID -> its sensor_decoder (the sensor IDs only)


def unpack_sensor_fields(can_id: int, data) -> tuple:
    """:func:`unpack_sensor` as plain values, for a reader's per-frame path:
    ``(kind, a, b, counter, crc_ok)`` with kind ENCODER (a = angle rad, b = None),
    IMU_ORIENTATION (pitch, pitch_rate) or IMU_ACCEL (ax, az); ValueError for a foreign ID or
    a wrong length (the ID's :func:`sensor_decoder`)."""
    decode = _DECODERS.get(can_id)
    if decode is None:
        if can_id not in _LAYOUT:
            raise ValueError(f"0x{can_id:x} is not a sensor frame ID")
        decode = _DECODERS[can_id] = sensor_decoder(can_id)
    return decode(data)


def sensor_decoder(can_id: int):
    """``decode(data) -> (kind, a, b, counter, crc_ok)`` of one frame ID (the fields as
    :func:`unpack_sensor_fields` gives them, which calls it), its layout and the CRC register
    after its ID bytes looked up once (a reader's per-frame path): a :class:`SensorDecoder`'s
    ``decode``; ValueError for a wrong length, and for an ID that is not a sensor frame's a
    decoder that raises that ValueError on every frame."""
    if can_id not in _LAYOUT:
        def foreign(data):
            raise ValueError(f"0x{can_id:x} is not a sensor frame ID")
        return foreign
    return SensorDecoder(can_id).decode


class SensorDecoder:
    """The decoder of one sensor frame ID: the int16 fields little-endian times their scale,
    the counter byte, and crc8_sae_j1850 over the ID bytes and the body (unrolled from the
    register after the ID). Compiled (sensor_protocol.pxd) an extension type whose ``decode``
    is C arithmetic on the bytes: the same expressions (an int16 times a double scale), so
    the same numbers."""

    def __init__(self, can_id: int):
        self.can_id = can_id
        self.kind, self.size = _LAYOUT[can_id]
        self.crc0 = _ID_CRC[can_id]
        self.scale_a, self.scale_b = ((ENCODER_COUNT, 0.0) if self.kind == ENCODER else
                                      (PITCH_SCALE, RATE_SCALE) if self.kind == IMU_ORIENTATION
                                      else (ACCEL_SCALE, ACCEL_SCALE))

    def decode(self, data) -> tuple:
        """(kind, a, b, counter, crc_ok); b is None for an encoder frame."""
        n = len(data)
        if n != self.size:
            what = "encoder" if self.kind == ENCODER else "IMU"
            raise ValueError(f"{what} frame 0x{self.can_id:x} needs {self.size} bytes, got {n}")
        # (a received python-can Message's data is a bytearray: read as it is, not copied)
        d = data if type(data) is bytearray else bytearray(data)
        t = _CRC8_TABLE
        ia = d[0] | (d[1] << 8)                 # struct "<h": the low byte first, signed
        if ia >= 0x8000:
            ia -= 0x10000
        c = t[self.crc0 ^ d[0]]
        c = t[c ^ d[1]]
        if self.kind == ENCODER:
            counter = d[2]
            c = t[c ^ counter]
            return (self.kind, ia * self.scale_a, None, counter, (c ^ 0xFF) == d[3])
        ib = d[2] | (d[3] << 8)
        if ib >= 0x8000:
            ib -= 0x10000
        counter = d[4]
        c = t[c ^ d[2]]
        c = t[c ^ d[3]]
        c = t[c ^ counter]
        return (self.kind, ia * self.scale_a, ib * self.scale_b, counter, (c ^ 0xFF) == d[5])
