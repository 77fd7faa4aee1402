"""Building blocks shared by every plant: small functions on CasADi SX expressions.

Each physical law is written once here and reused by all models (never copied):
motor inner law and limits, cable strand tension, point contact, composite inertia.
"""
from __future__ import annotations

import math

import casadi as ca


def mit_torque(p_des, v_des, kp, kd, tau_ff, q, dq):
    """AK-series MIT-mode inner law on the output-shaft side: kp(p_des - q) + kd(v_des - dq) + tau_ff.

    The real motor runs it at 40 kHz; here it is part of the continuous dynamics. ``tau_ff`` is
    the feed-forward the law uses: in the builder's MIT motor the firmware-filtered one."""
    return kp * (p_des - q) + kd * (v_des - dq) + tau_ff


#: BK's AK-series firmware (docs/ak_series_can.md): every control cycle of 25 us (40 kHz) the
#: feed-forward torque the MIT law uses is filtered, ``f <- 0.9 f + 0.1 t_ff``.
BK_TFF_KEEP = 0.9
BK_CYCLE_S = 25e-6
#: its time constant, -25 us / ln 0.9 = 237 us (the continuous limit ``tff_filter_rate`` uses)
BK_TFF_TIME_CONSTANT = -BK_CYCLE_S / math.log(BK_TFF_KEEP)


def tff_filter_target(tau_ff, enable):
    """What the firmware's t_ff filter tends to: t_ff while enabled, 0 while disabled (no torque
    loop runs then; the filter starts from 0 when the motor is enabled again, an assumption)."""
    return ca.if_else(enable > 0.5, tau_ff, 0.0)


def tff_filter_update(f, tau_ff, enable, h):
    """The firmware's t_ff filter over a span of ``h`` seconds with the inputs held: the exact
    discrete update (f_next, f_mean). ``h`` spans c = h / 25 us control cycles; cycle k = 1..c
    runs the law with f_k = target + gap 0.9^k (gap = f - target), so

        f_next = target + gap 0.9^c,
        f_mean = target + gap 0.9 (1 - 0.9^c) / (0.1 c)   (the mean of f_1..f_c),

    and h * f_mean is the impulse the firmware's law gets from the feed-forward, cycle by cycle.
    A fraction of a cycle (h not a multiple of 25 us) is counted as that fraction of the
    continuous extension 0.9^c: the impulse from the start of a held command is then the
    firmware's at every whole cycle, however the span is cut into sub-steps (as the emulator's
    tiny plant does). Disabled: the filter is reset, f_next = f_mean = 0."""
    target = tff_filter_target(tau_ff, enable)
    gap = ca.if_else(enable > 0.5, f, 0.0) - target
    cycles = h / BK_CYCLE_S
    keep = BK_TFF_KEEP ** cycles
    # (at h = 0 the mean is its limit for c -> 0, 0.9 (-ln 0.9) / 0.1, not 0/0)
    share = ca.if_else(cycles > 0, (1.0 - keep) / (cycles * (1.0 - BK_TFF_KEEP)),
                       -math.log(BK_TFF_KEEP) / (1.0 - BK_TFF_KEEP))
    mean = target + gap * BK_TFF_KEEP * share
    return target + gap * keep, mean


def tff_filter_rate(f, tau_ff, enable):
    """df/dt of the filter's continuous limit (time constant 237 us), for consumers of the
    plant's ``ode`` alone; the integrators (and so the FMU) use ``tff_filter_update``."""
    return (tff_filter_target(tau_ff, enable) - f) / BK_TFF_TIME_CONSTANT


def torque_speed_envelope(tau, dq, tau_peak, speed_no_load, speed_full_torque):
    """Clamp ``tau`` to the motor's torque-speed envelope (exact, piecewise linear).

    Motoring torque (same sign as dq) is tau_peak up to ``speed_full_torque`` and falls linearly
    to zero at ``speed_no_load`` (the voltage limit: back-EMF eats the supply); braking torque
    (opposite sign) is always available up to tau_peak (current limit only). Symmetric in sign.
    """
    span = ca.fmax(speed_no_load - speed_full_torque, 1e-9)
    up = tau_peak * ca.fmin(1.0, ca.fmax(0.0, (speed_no_load - dq) / span))    # limit for tau > 0
    lo = -tau_peak * ca.fmin(1.0, ca.fmax(0.0, (speed_no_load + dq) / span))   # limit for tau < 0
    return ca.fmin(up, ca.fmax(lo, tau))


def motor_torque(p_des, v_des, kp, kd, tau_ff, enable, q, dq, tau_peak, speed_no_load,
                 speed_full_torque):
    """Torque the motor commands and reports: MIT law, envelope-limited, zero unless enable > 0.5.

    ``enable`` is an input in [0, 1]; the plant treats it as a switch (threshold 0.5)."""
    tau = mit_torque(p_des, v_des, kp, kd, tau_ff, q, dq)
    tau = torque_speed_envelope(tau, dq, tau_peak, speed_no_load, speed_full_torque)
    return ca.if_else(enable > 0.5, tau, 0.0)


def joint_stop_torque(q, dq, lower, upper, stiffness, damping):
    """End stops of a joint's range [lower, upper]: a spring-damper that acts only beyond the
    range and only pushes back (max/min, never pulls the joint out of the stop); 0 inside."""
    below = ca.fmax(0.0, stiffness * (lower - q) - damping * dq)
    above = ca.fmin(0.0, stiffness * (upper - q) - damping * dq)
    return ca.if_else(q < lower, below, 0.0) + ca.if_else(q > upper, above, 0.0)


def strand_tension(unclamped):
    """A strand cannot push: exact max(0, T) (no smoothing, so a slack strand carries exactly 0)."""
    return ca.fmax(0.0, unclamped)


def contact_point_force(z, vx, vz, stiffness, damping, friction, v_slip):
    """Compliant ground contact of a point at height ``z`` above the ground plane z = 0.

    Normal: Fn = max(0, k*pen - d*vz) while pen = -z > 0, else 0: a linear spring-damper that
    never pulls (the max) and is inactive in the air. Tangential: regularised Coulomb
    Ft = -mu*Fn*tanh(vx/v_slip). Returns (Fn, Ft) in world z and x.
    """
    pen = -z
    fn = ca.if_else(pen > 0, ca.fmax(0.0, stiffness * pen - damping * vz), 0.0)
    ft = -friction * fn * ca.tanh(vx / v_slip)
    return fn, ft


def combine_inertia(parts):
    """Composite of rigid parts in one body frame.

    ``parts``: iterable of (mass, com_x, com_z, inertia_about_own_com). Returns
    (mass, com_x, com_z, inertia about the composite COM) by the parallel-axis theorem."""
    parts = list(parts)
    m = sum(p[0] for p in parts)
    cx = sum(p[0] * p[1] for p in parts) / m
    cz = sum(p[0] * p[2] for p in parts) / m
    inertia = sum(p[3] + p[0] * ((p[1] - cx) ** 2 + (p[2] - cz) ** 2) for p in parts)
    return m, cx, cz, inertia


def rod_inertia(mass, length):
    """Inertia of a slender uniform rod about its centre (m L^2 / 12)."""
    return mass * length ** 2 / 12.0


def box_inertia(mass, a, b):
    """Inertia of a uniform a x b plate about its centre, axis normal to it (m (a^2+b^2) / 12)."""
    return mass * (a ** 2 + b ** 2) / 12.0
