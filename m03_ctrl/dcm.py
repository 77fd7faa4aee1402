"""LIPM with the divergent component of motion (paper Sec. 4.1, eqs. 3-6), the N-step capture
recursion and the DCM offset that gives the next footstep. Sagittal: x is a scalar.

    x'' = w^2 (x - u)                   (3)   w = sqrt(g / z)
    xi  = x + x'/w                      DCM
    x'  = w (xi - x)                    (4)   the COM converges to the DCM
    xi' = w (xi - u)                    (5)   the COP u pushes the DCM away
    xi(T) = (xi - u) e^{wT} + u         (6)

Capture recursion: footsteps u_0 (current stance), u_1 .. u_N, step time T; the terminal
condition is the captured state xi_end,N = u_N (the DCM rests on the last foot). Going back,
xi_end,i = u_{i+1} + (xi_end,{i+1} - u_{i+1}) e^{-wT} — eq. (6) solved for the start of step
i+1. The DCM offset b = xi_end,0 - u_1 (where the DCM should be, at the end of the current step,
relative to the next footstep); the next footstep is then u_1 = xi_end,predicted - b, with the
prediction from the measured DCM by eq. (6). Standard library only.
"""
from __future__ import annotations

import math


def omega(z: float, g: float = 9.81) -> float:
    if not (z > 0 and g > 0):
        raise ValueError(f"LIPM needs a positive COM height and gravity, got z={z!r}, g={g!r}")
    return math.sqrt(g / z)


def dcm(x: float, dx: float, w: float) -> float:
    return x + dx / w


def dcm_after(xi: float, u: float, w: float, t: float) -> float:
    """Eq. (6): the DCM after t s with the COP held at u."""
    return (xi - u) * math.exp(w * t) + u


def lipm_state(x0: float, v0: float, u: float, w: float, t: float):
    """(x, x', x'') of eq. (3) after t s from (x0, v0) with the COP held at u (closed form)."""
    ch, sh = math.cosh(w * t), math.sinh(w * t)
    x = u + (x0 - u) * ch + v0 / w * sh
    v = (x0 - u) * w * sh + v0 * ch
    return x, v, w * w * (x - u)


def capture_recursion(footsteps: list[float], w: float, T: float) -> list[float]:
    """xi_end,i for i = 0..N-1 (end of step i, whose stance foot is footsteps[i]) from the
    captured terminal state xi_end = footsteps[-1]; ``footsteps`` = [u_0, u_1, ..., u_N]."""
    if len(footsteps) < 2:
        raise ValueError("the capture recursion needs the current and at least one next footstep")
    if not T > 0:
        raise ValueError(f"step time must be positive, got {T!r}")
    e = math.exp(-w * T)
    xi = footsteps[-1]
    out = []
    for u_next in reversed(footsteps[1:]):
        xi = u_next + (xi - u_next) * e
        out.append(xi)
    out.reverse()
    return out


def dcm_offset(footsteps: list[float], w: float, T: float) -> float:
    """b = xi_end,0 - u_1: the DCM at the end of the current step relative to the next footstep."""
    return capture_recursion(footsteps, w, T)[0] - footsteps[1]


def steady_offset(step_length: float, w: float, T: float) -> float:
    """The N -> infinity limit of the offset for equal steps L: b = L / (e^{wT} - 1)."""
    return step_length / (math.exp(w * T) - 1.0)


def next_footstep(xi: float, u: float, w: float, t_left: float, b: float) -> float:
    """The next footstep: the DCM predicted at the end of the step by eq. (6), minus the offset."""
    return dcm_after(xi, u, w, t_left) - b
