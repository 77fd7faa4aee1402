"""The controller's per-tick CSV log, flushed every tick (a crash loses at most the tick being
written). Floats are written with ``repr`` (shortest exact round trip), so two lockstep runs
give byte-identical files; nothing wall-clock-dependent goes in (compute times go to the
summary JSON)."""
from __future__ import annotations

import csv
import math

MOTOR_FIELDS = ("q", "dq", "tau", "temp", "err", "age", "p_des", "v_des", "kp", "kd", "t_ff")


def _fmt(x) -> str:
    if x is None:
        return ""
    if isinstance(x, float):
        return repr(x) if math.isfinite(x) else ("nan" if math.isnan(x) else repr(x))
    return str(x)


class TickLog:
    """Columns: t (bus time of the tick), t_loop (since the loop's first tick), late (time the
    tick's inputs were read minus tick time: 0 in lockstep), mode (run/safe), event; per motor ``<m>.q .. <m>.t_ff``; per joint
    ``<j>.q_ref, <j>.dq_ref, <j>.q_motor`` (joint angle from the motor angles); per encoder
    ``enc.<e>, enc.<e>.age``; IMU ``imu.pitch, imu.pitch_rate, imu.ax, imu.az, imu.age``; the
    estimates ``<knee>.e_k1_est`` (the paper's Sec. 3 estimator: issue 9; empty until then)."""

    def __init__(self, path, motors, joints, encoders, imu: bool, estimate_names):
        self.motors, self.joints, self.encoders = list(motors), list(joints), list(encoders)
        self.imu, self.estimate_names = imu, list(estimate_names)
        cols = ["t", "t_loop", "late", "mode", "event"]
        cols += [f"{m}.{f}" for m in self.motors for f in MOTOR_FIELDS]
        cols += [f"{j}.{f}" for j in self.joints for f in ("q_ref", "dq_ref", "q_motor")]
        cols += [c for e in self.encoders for c in (f"enc.{e}", f"enc.{e}.age")]
        if imu:
            cols += ["imu.pitch", "imu.pitch_rate", "imu.ax", "imu.az", "imu.age"]
        cols += list(self.estimate_names)
        self.columns = cols
        self._f = open(path, "w", newline="") if path else None
        if self._f:
            self._w = csv.writer(self._f, lineterminator="\n")   # quotes events with commas
            self._w.writerow(cols)
            self._f.flush()
        self.rows = 0

    def write(self, values: list) -> None:
        if self._f is None:
            return
        self._w.writerow([_fmt(v) for v in values])
        self._f.flush()
        self.rows += 1

    def close(self) -> None:
        if self._f is not None:
            self._f.close()
            self._f = None
