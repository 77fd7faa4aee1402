"""Quintic joint trajectories, the paper's eqs. (8)-(10) (Sec. 4.2).

One quintic per joint and segment, ``gamma(t) = c0 + c1 t + ... + c5 t^5`` on ``0 <= t <= T``,
fixed by position, velocity and acceleration at both ends (six conditions, six coefficients).
The paper starts each plan from the ready state (velocity and acceleration 0) and ends at the
target with the desired velocity and zero acceleration. Standard library only.
"""
from __future__ import annotations

import bisect
import math
from dataclasses import dataclass


def quintic_coefficients(q0: float, v0: float, a0: float, q1: float, v1: float, a1: float,
                         duration: float) -> tuple[float, float, float, float, float, float]:
    """(c0..c5) of the quintic with gamma(0)=q0, gamma'(0)=v0, gamma''(0)=a0 and the same at
    t = ``duration`` with q1, v1, a1 (closed form of the 6x6 boundary-value system)."""
    T = float(duration)
    if not (T > 0 and math.isfinite(T)):
        raise ValueError(f"quintic duration must be positive and finite, got {duration!r}")
    for name, x in (("q0", q0), ("v0", v0), ("a0", a0), ("q1", q1), ("v1", v1), ("a1", a1)):
        if not math.isfinite(x):
            raise ValueError(f"quintic boundary value {name} must be finite, got {x!r}")
    h = q1 - q0
    c3 = (20 * h - (8 * v1 + 12 * v0) * T - (3 * a0 - a1) * T ** 2) / (2 * T ** 3)
    c4 = (-30 * h + (14 * v1 + 16 * v0) * T + (3 * a0 - 2 * a1) * T ** 2) / (2 * T ** 4)
    c5 = (12 * h - 6 * (v1 + v0) * T + (a1 - a0) * T ** 2) / (2 * T ** 5)
    return (q0, v0, a0 / 2.0, c3, c4, c5)


@dataclass(frozen=True)
class Quintic:
    """One segment: coefficients ``c`` (eq. 8) valid on [0, duration] of local time."""
    c: tuple[float, float, float, float, float, float]
    duration: float

    @classmethod
    def between(cls, q0, q1, duration, v0=0.0, a0=0.0, v1=0.0, a1=0.0) -> "Quintic":
        return cls(quintic_coefficients(q0, v0, a0, q1, v1, a1, duration), float(duration))

    def eval(self, t: float) -> tuple[float, float, float]:
        """(angle, velocity, acceleration) at local time t, eqs. (8), (9), (10); t is clamped
        to [0, duration] (outside it the boundary state is returned)."""
        t = min(max(t, 0.0), self.duration)
        c0, c1, c2, c3, c4, c5 = self.c
        q = c0 + t * (c1 + t * (c2 + t * (c3 + t * (c4 + t * c5))))
        v = c1 + t * (2 * c2 + t * (3 * c3 + t * (4 * c4 + t * 5 * c5)))
        a = 2 * c2 + t * (6 * c3 + t * (12 * c4 + t * 20 * c5))
        return q, v, a


class PiecewiseQuintic:
    """Rest-to-rest quintic segments through waypoints, for several joints at once.

    ``start``: {joint: angle} at t = 0; ``segments``: [(duration, {joint: angle at its end})],
    a joint missing from a segment's targets keeps its angle. Each segment starts and ends at
    rest (velocity and acceleration 0, as the paper's plan from the ready state), so velocity
    and acceleration are continuous across segments. After the last segment the final pose is
    held."""

    def __init__(self, start: dict[str, float], segments: list[tuple[float, dict[str, float]]]):
        self.joints = list(start)
        self.times = [0.0]
        self._segs: list[dict[str, Quintic]] = []
        pose = {j: float(q) for j, q in start.items()}
        for duration, targets in segments:
            unknown = set(targets) - set(pose)
            if unknown:
                raise ValueError(f"trajectory segment names unknown joints {sorted(unknown)}")
            end = {**pose, **{j: float(q) for j, q in targets.items()}}
            self._segs.append({j: Quintic.between(pose[j], end[j], duration) for j in pose})
            self.times.append(self.times[-1] + float(duration))
            pose = end
        self.final = pose
        # per segment (duration, ((joint, coefficients), ...)): eval_qv's per-tick path
        self._qv = [(float(d), tuple((j, seg[j].c) for j in self.joints))
                    for (d, _targets), seg in zip(segments, self._segs)]

    @property
    def duration(self) -> float:
        return self.times[-1]

    def eval(self, t: float) -> dict[str, tuple[float, float, float]]:
        """{joint: (angle, velocity, acceleration)} at time t (held outside [0, duration])."""
        if not self._segs or t >= self.duration:
            return {j: (q, 0.0, 0.0) for j, q in self.final.items()}
        i = max(0, bisect.bisect_right(self.times, t) - 1)
        seg, t0 = self._segs[i], self.times[i]
        return {j: seg[j].eval(t - t0) for j in self.joints}

    def eval_qv(self, t: float) -> tuple[dict[str, float], dict[str, float]]:
        """({joint: angle}, {joint: velocity}) at time t: the first two entries of
        :meth:`eval`'s tuples (the same operations), without the accelerations (a controller's
        per-tick path)."""
        if not self._segs or t >= self.duration:
            return dict(self.final), dict.fromkeys(self.final, 0.0)
        i = max(0, bisect.bisect_right(self.times, t) - 1)
        duration, coefs = self._qv[i]
        t = t - self.times[i]
        t = 0.0 if 0.0 > t else t               # = min(max(t, 0.0), duration), as Quintic.eval
        t = duration if duration < t else t
        q, v = {}, {}
        for j, (c0, c1, c2, c3, c4, c5) in coefs:
            q[j] = c0 + t * (c1 + t * (c2 + t * (c3 + t * (c4 + t * c5))))
            v[j] = c1 + t * (2 * c2 + t * (3 * c3 + t * (4 * c4 + t * 5 * c5)))
        return q, v
