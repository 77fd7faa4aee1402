"""Joint encoder and IMU frames (codec :mod:`can_emulator.sensor_protocol`): latest values and
counters. A CRC error, a repeated or skipped rolling counter, a malformed frame are counted,
never fatal: a frame with a bad CRC is dropped (its value is not used), a counter gap keeps the
value (the frame itself is intact)."""
from __future__ import annotations

import math

import can

from can_emulator import sensor_protocol as sp


class SensorReader:
    def __init__(self, encoders: dict, imu_ids: tuple[int, int] | None, stamp_of=None):
        """``encoders``: {name: (can_id, joint or None)}; ``imu_ids``: (orientation, accel) or None."""
        self.stamp_of = stamp_of or (lambda msg: msg.timestamp)
        self.encoder_names = list(encoders)
        self._enc_by_id = {cid: name for name, (cid, _j) in encoders.items()}
        self._imu_ids = set(imu_ids or ())
        self.encoder = {n: math.nan for n in self.encoder_names}
        self.encoder_stamp = {n: None for n in self.encoder_names}
        self.imu = {k: math.nan for k in ("pitch", "pitch_rate", "ax", "az")} if imu_ids else {}
        self.imu_stamp = None
        self._last_counter: dict[int, int] = {}
        self.frames = 0
        self.crc_errors = 0
        self.counter_gaps = 0          # frames missing according to the rolling counter
        self.repeats = 0               # frames with the previous frame's counter
        self.malformed = 0

    def handle(self, msg: can.Message) -> bool:
        cid = msg.arbitration_id
        if msg.is_extended_id or msg.is_error_frame or (cid not in self._enc_by_id
                                                        and cid not in self._imu_ids):
            return False
        try:
            kind, a, b, counter, crc_ok = sp.unpack_sensor_fields(cid, msg.data)
        except ValueError:
            self.malformed += 1
            return True
        self.frames += 1
        if not crc_ok:
            self.crc_errors += 1
            return True
        last = self._last_counter.get(cid)
        if last is not None:
            if counter == last:
                self.repeats += 1
            else:
                self.counter_gaps += (counter - last - 1) & 0xFF
        self._last_counter[cid] = counter
        stamp = self.stamp_of(msg)
        name = self._enc_by_id.get(cid)
        if name is not None:
            self.encoder[name] = a
            self.encoder_stamp[name] = stamp
        else:
            imu = self.imu
            if kind == sp.IMU_ORIENTATION:
                imu["pitch"], imu["pitch_rate"] = a, b
            elif kind == sp.IMU_ACCEL:
                imu["ax"], imu["az"] = a, b
            else:                       # (an encoder's frame under an IMU id of the config)
                imu["angle"] = a
            self.imu_stamp = stamp
        return True

    def as_dict(self) -> dict:
        return {"frames": self.frames, "crc_errors": self.crc_errors,
                "counter_gaps": self.counter_gaps, "repeats": self.repeats,
                "malformed": self.malformed}
