"""Joint encoder and IMU frames (codec :mod:`can_emulator.sensor_protocol`): latest values and
counters. A CRC error, a repeated or skipped rolling counter, a malformed frame are counted,
never fatal: a frame with a bad CRC is dropped (its value is not used), a counter gap keeps the
value (the frame itself is intact)."""
from __future__ import annotations

import math

import can

from can_emulator import sensor_protocol as sp


class SensorReader:
    def __init__(self, encoders: dict, imu_ids: tuple[int, int] | None, stamp_of=None,
                 stamp_offset: float = 0.0):
        """``encoders``: {name: (can_id, joint or None)}; ``imu_ids``: (orientation, accel) or
        None. A frame's stamp is ``stamp_of(msg)`` if given, else ``msg.timestamp -
        stamp_offset`` (the same number, without a call per frame)."""
        self.stamp_of = stamp_of
        self.encoder_names = list(encoders)
        self._enc_by_id = {cid: name for name, (cid, _j) in encoders.items()}
        self._imu_ids = set(imu_ids or ())
        self.encoder = {n: math.nan for n in self.encoder_names}
        self.encoder_stamp = {n: None for n in self.encoder_names}
        self.imu = {k: math.nan for k in ("pitch", "pitch_rate", "ax", "az")} if imu_ids else {}
        self.imu_stamp = None
        self.frames = 0
        self.crc_errors = 0
        self.counter_gaps = 0          # frames missing according to the rolling counter
        self.repeats = 0               # frames with the previous frame's counter
        self.malformed = 0
        # per frame ID its handler: the codec's decoder for that ID and where the values go
        self._handlers = {cid: self._handler(cid, stamp_offset)
                          for cid in (*self._enc_by_id, *self._imu_ids)}

    def _handler(self, cid: int, stamp_offset: float):
        """The handler of frame ID ``cid``: decode (the codec's decoder for that ID), count,
        keep the value and its stamp."""
        decode = sp.sensor_decoder(cid)
        stamp_of = self.stamp_of
        name = self._enc_by_id.get(cid)
        encoder, encoder_stamp, imu = self.encoder, self.encoder_stamp, self.imu
        ORIENTATION, ACCEL = sp.IMU_ORIENTATION, sp.IMU_ACCEL
        last = None                     # this ID's previous counter

        def handle(msg) -> bool:
            nonlocal last
            if msg.is_extended_id or msg.is_error_frame:
                return False
            try:
                kind, a, b, counter, crc_ok = decode(msg.data)
            except ValueError:
                self.malformed += 1
                return True
            self.frames += 1
            if not crc_ok:
                self.crc_errors += 1
                return True
            if last is not None and counter != (last + 1) & 0xFF:   # (the next one: no gap)
                if counter == last:
                    self.repeats += 1
                else:
                    self.counter_gaps += (counter - last - 1) & 0xFF
            last = counter
            stamp = msg.timestamp - stamp_offset if stamp_of is None else stamp_of(msg)
            if name is not None:
                encoder[name] = a
                encoder_stamp[name] = stamp
            else:
                if kind == ORIENTATION:
                    imu["pitch"], imu["pitch_rate"] = a, b
                elif kind == ACCEL:
                    imu["ax"], imu["az"] = a, b
                else:                   # (an encoder's frame under an IMU id of the config)
                    imu["angle"] = a
                self.imu_stamp = stamp
            return True
        return handle

    def handlers(self) -> dict:
        """{frame ID: handler(msg) -> bool}: :meth:`handle` for the frames of one ID (for a
        reader that routes frames by their ID itself)."""
        return dict(self._handlers)

    def handle(self, msg: can.Message) -> bool:
        """Take ``msg`` if it is one of the configured sensor frames (True), else False."""
        h = self._handlers.get(msg.arbitration_id)
        return False if h is None else h(msg)

    def as_dict(self) -> dict:
        return {"frames": self.frames, "crc_errors": self.crc_errors,
                "counter_gaps": self.counter_gaps, "repeats": self.repeats,
                "malformed": self.malformed}
