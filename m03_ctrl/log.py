"""The controller's per-tick CSV log, flushed every tick (a crash loses at most the tick being
written). Floats are written with ``repr`` (shortest exact round trip), so two lockstep runs
give byte-identical files; nothing wall-clock-dependent goes in (compute times go to the
summary JSON)."""
from __future__ import annotations


_TEXT_CACHE_MAX = 1 << 16     # entries; the cache starts afresh past this (bounded memory)
MOTOR_FIELDS = ("q", "dq", "tau", "temp", "err", "age", "p_des", "v_des", "kp", "kd", "t_ff")


def _fmt(x) -> str:
    """repr of a float/int (shortest exact: 'nan', 'inf' included), '' for None, a string
    quoted as CSV does when it holds a comma or a quote."""
    if x is None:
        return ""
    if type(x) is str:
        return '"' + x.replace('"', '""') + '"' if ("," in x or '"' in x) else x
    return repr(x)


class _Uncached(dict):
    """A value of a type without its own cache: formatted on every lookup."""

    def __missing__(self, v):
        return _fmt(v)


class _FloatText(dict):
    """float -> its text, remembered except for zeros (0.0 == -0.0 as dict keys) and NaN."""

    def __missing__(self, v):
        s = _fmt(v)
        if v and v == v:
            self[v] = s
        return s


class _ExactText(dict):
    """int / str / None -> its text (no two values of one such type compare equal)."""

    def __missing__(self, v):
        s = self[v] = _fmt(v)
        return s


class _TextCaches(dict):
    """type -> the cache of its values' texts, one per type, so that values of different types
    that compare equal (0 == 0.0, 25 == 25.0, True == 1) never share a text."""

    def __missing__(self, t):
        return _UNCACHED


_UNCACHED = _Uncached()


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
            self._f.write(",".join(cols) + "\n")
            self._f.flush()
        self.rows = 0
        self._text = _TextCaches({float: _FloatText(), int: _ExactText(), str: _ExactText(),
                                  type(None): _ExactText()})   # (format_row)

    def format_row(self, values: list) -> str:
        """The row's text (without the newline): ``_fmt`` of each value, taken from a per-type
        cache where that is exact (``repr`` of a float is most of a row's cost, and most of a
        row's values recur from tick to tick: the replies' quantised angles, speeds and
        torques, gains, ages). The lookups run in C (``map``); only new values reach Python."""
        caches = self._text
        if sum(map(len, caches.values())) > _TEXT_CACHE_MAX:
            for c in caches.values():
                c.clear()
        return ",".join(map(dict.__getitem__, map(caches.__getitem__, map(type, values)),
                            values))

    def write(self, values: list) -> None:
        """One row; values are floats, ints, None (empty) and short strings (mode, event)."""
        if self._f is None:
            return
        self._f.write(self.format_row(values) + "\n")
        self._f.flush()
        self.rows += 1

    def close(self) -> None:
        if self._f is not None:
            self._f.close()
            self._f = None
