"""Build ``m03.dbc``: every frame of the project (AK MIT command and reply, servo frames, sensors).

The DBC is generated from the codec's own tables (ranges, IDs, scales) so the two cannot drift;
a test decodes traffic recorded from the emulated nodes with cantools and compares every signal
with the codec's decode, which checks this layout independently of the codec's bit arithmetic.
Regenerate after changing the protocol: ``python -m can_emulator.dbc [motor IDs, default 1..6]``.

Not expressible in DBC and therefore only in comments: the special frames FF..FC/FD/FE share the
command ID; 6-byte legacy replies are the first 6 bytes of MIT_REPLY (decode with
``allow_truncated``); the temperature byte is the raw encoding (degC; offset40 firmware: -40).
"""
from __future__ import annotations

import sys
from pathlib import Path

import cantools
from cantools.database.can import Message, Node, Signal
from cantools.database.conversion import BaseConversion

from . import ak_protocol as ak
from . import sensor_protocol as sn

DBC_PATH = Path(__file__).with_name("m03.dbc")
M03_MOTOR_IDS = (1, 2, 3, 4, 5, 6)       # hip, knee, ankle motors of both legs


def _sig(name, start, length, scale=1.0, offset=0.0, signed=False, big=True, unit=None,
         minimum=None, maximum=None, comment=None, choices=None):
    conversion = BaseConversion.factory(scale=scale, offset=offset, choices=choices)
    return Signal(name, start, length, byte_order="big_endian" if big else "little_endian",
                  is_signed=signed, conversion=conversion, unit=unit, minimum=minimum,
                  maximum=maximum, comment=comment)


ERROR_CHOICES = {int(e): e.name for e in ak.MitError}
ORIGIN_CHOICES = {0: "TEMPORARY", 1: "PERMANENT", 2: "RESTORE_DEFAULT"}


def _span(lo, hi, bits):
    return (hi - lo) / ((1 << bits) - 1)


def mit_messages(motor_ids, ranges: ak.MitRanges) -> list[Message]:
    r = ranges
    out = []
    for i in motor_ids:
        out.append(Message(
            frame_id=i, name=f"MIT_CMD_{i}", length=8, senders=["MASTER"],
            comment=(f"MIT command to AK motor {i} ({r.name} ranges). FF FF FF FF FF FF FF FC/FD/FE "
                     "on this ID = enter motor mode / exit / set zero."),
            signals=[
                _sig("p_des", 7, 16, _span(r.p_min, r.p_max, 16), r.p_min, unit="rad",
                     minimum=r.p_min, maximum=r.p_max),
                _sig("v_des", 23, 12, _span(r.v_min, r.v_max, 12), r.v_min, unit="rad/s",
                     minimum=r.v_min, maximum=r.v_max),
                _sig("kp", 27, 12, _span(r.kp_min, r.kp_max, 12), r.kp_min, unit="Nm/rad",
                     minimum=r.kp_min, maximum=r.kp_max),
                _sig("kd", 47, 12, _span(r.kd_min, r.kd_max, 12), r.kd_min, unit="Nm.s/rad",
                     minimum=r.kd_min, maximum=r.kd_max),
                _sig("t_ff", 51, 12, _span(r.t_min, r.t_max, 12), r.t_min, unit="Nm",
                     minimum=r.t_min, maximum=r.t_max),
            ]))
    out.append(Message(
        frame_id=ak.MASTER_ID, name="MIT_REPLY", length=8, senders=[f"AK_{i}" for i in motor_ids],
        comment="MIT reply of every motor to the master; data[0] = motor ID. Legacy firmware: 6 bytes.",
        signals=[
            _sig("motor_id", 7, 8),
            _sig("position", 15, 16, _span(r.p_min, r.p_max, 16), r.p_min, unit="rad"),
            _sig("velocity", 31, 12, _span(r.v_min, r.v_max, 12), r.v_min, unit="rad/s"),
            _sig("torque", 35, 12, _span(r.t_min, r.t_max, 12), r.t_min, unit="Nm"),
            _sig("temperature", 55, 8, unit="degC", comment="raw encoding; offset40 firmware: byte - 40"),
            _sig("error", 63, 8, choices=ERROR_CHOICES, comment="TCC's error table"),
        ]))
    return out


def servo_messages(motor_ids) -> list[Message]:
    out = []
    for i in motor_ids:
        def msg(mode, length, signals, comment):
            out.append(Message(frame_id=ak.servo_id(mode, i), name=f"SERVO_{mode.name}_{i}",
                               length=length, signals=signals, is_extended_frame=True,
                               senders=["MASTER"], comment=comment))
        M = ak.ServoMode
        msg(M.DUTY, 4, [_sig("duty", 7, 32, 1e-5, signed=True)], "servo duty cycle")
        msg(M.CURRENT, 4, [_sig("current", 7, 32, 1e-3, signed=True, unit="A")], "servo q-axis current")
        msg(M.CURRENT_BRAKE, 4, [_sig("brake_current", 7, 32, 1e-3, signed=True, unit="A")],
            "servo brake current")
        msg(M.RPM, 4, [_sig("speed", 7, 32, 1.0, signed=True, unit="ERPM")], "servo speed")
        msg(M.POSITION, 4, [_sig("position", 7, 32, 1e-4, signed=True, unit="deg")], "servo position")
        msg(M.SET_ORIGIN, 1, [_sig("origin_mode", 7, 8, choices=ORIGIN_CHOICES)],
            "0 temporary origin, 1 permanent, 2 restore default")
        msg(M.POSITION_SPEED, 8, [_sig("position", 7, 32, 1e-4, signed=True, unit="deg"),
                                  _sig("speed", 39, 16, 10.0, signed=True, unit="ERPM"),
                                  _sig("acceleration", 55, 16, 10.0, signed=True, unit="ERPM/s")],
            "servo position with trapezoid speed and acceleration limits")
        out.append(Message(
            frame_id=ak.servo_id(ak.SERVO_STATUS, i), name=f"SERVO_STATUS_{i}", length=8,
            is_extended_frame=True, senders=[f"AK_{i}"], comment="servo-mode status, periodic",
            signals=[_sig("position", 7, 16, 0.1, signed=True, unit="deg"),
                     _sig("speed", 23, 16, 10.0, signed=True, unit="ERPM"),
                     _sig("current", 39, 16, 0.01, signed=True, unit="A"),
                     _sig("temperature", 55, 8, signed=True, unit="degC"),
                     _sig("error", 63, 8, choices=ERROR_CHOICES)]))
    return out


def sensor_messages() -> list[Message]:
    out = []
    for joint, can_id in sn.ENCODER_IDS.items():
        out.append(Message(
            frame_id=can_id, name=f"ENCODER_{joint.upper()}", length=4, senders=["SENSORS"],
            comment=f"absolute {joint} joint encoder, 14 bit; crc = CRC-8/SAE-J1850 over ID (LE) + bytes 0-2",
            signals=[_sig("angle", 0, 16, sn.ENCODER_COUNT, signed=True, big=False, unit="rad"),
                     _sig("counter", 16, 8, big=False), _sig("crc", 24, 8, big=False)]))
    out.append(Message(
        frame_id=sn.IMU_ORIENTATION_ID, name="IMU_ORIENTATION", length=6, senders=["SENSORS"],
        comment="torso IMU pitch and pitch rate; crc over ID (LE) + bytes 0-4",
        signals=[_sig("pitch", 0, 16, sn.PITCH_SCALE, signed=True, big=False, unit="rad"),
                 _sig("pitch_rate", 16, 16, sn.RATE_SCALE, signed=True, big=False, unit="rad/s"),
                 _sig("counter", 32, 8, big=False), _sig("crc", 40, 8, big=False)]))
    out.append(Message(
        frame_id=sn.IMU_ACCEL_ID, name="IMU_ACCEL", length=6, senders=["SENSORS"],
        comment="torso IMU accelerations (torso frame, x forward, z up); crc over ID (LE) + bytes 0-4",
        signals=[_sig("ax", 0, 16, sn.ACCEL_SCALE, signed=True, big=False, unit="m/s^2"),
                 _sig("az", 16, 16, sn.ACCEL_SCALE, signed=True, big=False, unit="m/s^2"),
                 _sig("counter", 32, 8, big=False), _sig("crc", 40, 8, big=False)]))
    return out


def build_database(motor_ids=M03_MOTOR_IDS, ranges="AK80-9") -> cantools.database.can.Database:
    """The project's CAN database for these motor IDs and MIT ranges."""
    nodes = [Node("MASTER"), Node("SENSORS")] + [Node(f"AK_{i}") for i in motor_ids]
    messages = mit_messages(motor_ids, ak.mit_ranges(ranges)) + servo_messages(motor_ids) + sensor_messages()
    return cantools.database.can.Database(messages=messages, nodes=nodes, version="m03-1")


def write_dbc(path=DBC_PATH, motor_ids=M03_MOTOR_IDS) -> Path:
    path = Path(path)
    path.write_text(build_database(motor_ids).as_dbc_string())
    return path


if __name__ == "__main__":
    ids = tuple(int(x) for x in sys.argv[1:]) or M03_MOTOR_IDS
    print(write_dbc(motor_ids=ids))
