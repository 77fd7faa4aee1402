"""A one-joint motor plant for the node's own tests and for ``m03 motors --plant tiny``.

Output-side rotor inertia, viscous friction and an optional constant load, driven by the AK
motor's MIT law  tau = clip(kp (p_des - q) + kd (v_des - dq) + t_ff_filtered, +-tau_max),
integrated on the clock's time with fixed sub-steps (semi-implicit Euler). It implements
:class:`can_emulator.ak_node.MotorPlant`; the real plant (an FMU through fmpy) replaces it.

Assumptions (the AK80-9 rotor inertia is not published):
- ``inertia`` 5e-3 kg m^2 at the output: an 80 mm outrunner rotor of about 6e-5 kg m^2 seen
  through the 9:1 gear (J * 81), plus a little for the output flange.
- ``damping`` 0.02 N m s/rad: a small viscous loss so an unpowered rotor coasts down.
- ``tau_max`` 18 N m, the AK80-9 peak torque (CubeMars), as the firmware's current limit.
- Sub-step 1e-4 s: for kp = 500 and kd = 5 (the range maxima) h * sqrt(kp/J) = 0.03 and
  h * kd / J = 0.1, well inside the stable region of the integrator.
The MIT law runs at 40 kHz on the motor; here it is evaluated every sub-step, i.e. treated as
continuous, as the design asks.

The feed-forward torque is low-pass filtered as in BK's firmware (docs/ak_series_can.md): every
25 us control cycle ``f <- 0.9 f + 0.1 t_ff``, and the law uses f (time constant
-25 us / ln 0.9 = 237 us; a step of t_ff loses 9 cycles = 225 us of impulse). A sub-step spans
h / 25 us cycles; it uses the mean of f over those cycles, so the t_ff impulse equals the
firmware's cycle by cycle. The filter starts from zero whenever the motor is disabled (no torque
loop runs then; an assumption). ``tff_filter_cycle=None`` turns it off (t_ff acts at once).
"""
from __future__ import annotations

import math

BK_TFF_KEEP = 0.9
"""BK firmware: share of the previous filtered t_ff kept each control cycle (0.1 is new)."""
BK_CYCLE_S = 25e-6
"""BK firmware control cycle (40 kHz)."""


def mit_torque(kp: float, kd: float, p_des: float, v_des: float, q: float, dq: float,
               t_ff: float, tau_max: float) -> float:
    """The AK firmware's MIT law at the output, limited to the peak torque."""
    tau = kp * (p_des - q) + kd * (v_des - dq) + t_ff
    return min(max(tau, -tau_max), tau_max)


class TinyPlant:
    """Rotor inertia + MIT law + torque limit. ``state()`` is (q, dq, tau) at ``time``."""

    def __init__(self, inertia: float = 5e-3, damping: float = 0.02, tau_max: float = 18.0,
                 load_torque: float = 0.0, substep: float = 1e-4, q0: float = 0.0,
                 dq0: float = 0.0, t0: float | None = None,
                 tff_filter_cycle: float | None = BK_CYCLE_S):
        if inertia <= 0 or substep <= 0 or tau_max <= 0:
            raise ValueError("inertia, tau_max and substep must be positive")
        if tff_filter_cycle is not None and tff_filter_cycle <= 0:
            raise ValueError("tff_filter_cycle must be positive, or None for no t_ff filter")
        self.inertia, self.damping, self.tau_max = float(inertia), float(damping), float(tau_max)
        self.load_torque, self.substep = float(load_torque), float(substep)
        self.tff_filter_cycle = tff_filter_cycle
        self.q, self.dq = float(q0), float(dq0)
        self.time = t0                    # None until the first advance_to: starts there
        self.p_des = self.v_des = self.kp = self.kd = self.tau_ff = 0.0
        self.tau_ff_filtered = 0.0        # what the law uses (= tau_ff without the filter)
        self.enabled = False
        self.tau = 0.0

    def set_command(self, p_des: float, v_des: float, kp: float, kd: float, tau_ff: float,
                    enabled: bool) -> None:
        self.p_des, self.v_des, self.kp, self.kd, self.tau_ff = p_des, v_des, kp, kd, tau_ff
        self.enabled = bool(enabled)
        if not self.enabled:
            self.tau_ff_filtered = 0.0
        elif self.tff_filter_cycle is None:
            self.tau_ff_filtered = tau_ff
        self.tau = self._motor_torque(self.tau_ff_filtered)

    def _motor_torque(self, t_ff: float) -> float:
        if not self.enabled:
            return 0.0
        return mit_torque(self.kp, self.kd, self.p_des, self.v_des, self.q, self.dq, t_ff,
                          self.tau_max)

    def advance_to(self, t: float) -> None:
        """Integrate up to time ``t`` (the node's clock); earlier times are ignored."""
        if self.time is None:
            self.time = t
        remaining = t - self.time
        if remaining <= 0:
            return
        n = max(1, math.ceil(remaining / self.substep - 1e-9))
        h = remaining / n
        # The t_ff filter over one sub-step of h s = h / 25 us firmware cycles (the same for every
        # sub-step, so its factors are worked out once): the filtered value decays towards the
        # target by keep = 0.9^cycles; cycles k = 1..m see target + gap 0.9^k, whose mean is
        # target + gap 0.9 (1 - keep) / (m 0.1).
        target = self.tau_ff if self.enabled else 0.0
        filtered = self.tau_ff_filtered
        if self.tff_filter_cycle is None:
            filtered = target
            keep = one_minus_keep = 0.0
            cycles_new = 1.0
        else:
            cycles = h / self.tff_filter_cycle
            keep = BK_TFF_KEEP ** cycles
            one_minus_keep = 1.0 - keep
            cycles_new = cycles * (1.0 - BK_TFF_KEEP)
        enabled, kp, kd, p_des, v_des, tau_max = (self.enabled, self.kp, self.kd, self.p_des,
                                                  self.v_des, self.tau_max)
        damping, load, inertia = self.damping, self.load_torque, self.inertia
        q, dq = self.q, self.dq
        for _ in range(n):
            gap = filtered - target
            mean = target + gap * BK_TFF_KEEP * one_minus_keep / cycles_new
            filtered = target + gap * keep
            tau = mit_torque(kp, kd, p_des, v_des, q, dq, mean, tau_max) if enabled else 0.0
            acc = (tau - damping * dq + load) / inertia
            dq += h * acc
            q += h * dq          # semi-implicit Euler: the new speed moves the angle
        self.q, self.dq, self.tau_ff_filtered = q, dq, filtered
        self.time = t
        self.tau = self._motor_torque(filtered)

    def state(self) -> tuple[float, float, float]:
        """(output angle rad, speed rad/s, motor torque N m) at ``self.time``."""
        return self.q, self.dq, self.tau
