"""The joint-error estimator of the paper's Section 3, per cable-driven joint, every control period.

For a joint driven by a motor through an r:1 cable loop (motor pulley radius r_m, joint pulley
radius r_j = r * r_m, two pretensioned strands of stiffness k = EA / length each, pretension T0):

- **e_1, the elastic error** (the paper's e_k1, e_a1) from the motor's measured output torque by
  Hooke's law. The net strand force is F = tau_m / r_m. While both strands are taut
  (|F| <= 2 T0) the loop's stiffness is 2k (one strand stretches, the other relaxes), so the
  strand stretch is s = F / (2k); past that one strand is slack and s = sign(F) (|F| - T0) / k.
  e_1 = s / r_j, a joint angle (rad): the paper's ``e_k1 = F_k / K = tau_mk / (K r_mk)`` written
  dimensionally (its F/K is a length; divided by the joint pulley radius it is the angle
  m/3 - j by which the motor-side joint estimate leads the joint). The paper's subscripts there
  are swapped (knee error from the ankle motor's torque); this uses each joint's own motor.
- **e_2, the motor-execution error** (e_k2, e_a2): (m_t - m_c) / r, the motor target of the joint
  reference minus the motor angle, in joint units.

Then e_1 + e_2 = j_t - j for an uncoupled joint (eq. in Sec. 3). M03's ankle cable also wraps the
knee pulley (m_ankle = 3 (q_ankle + c q_knee)): its e_a1 + e_a2 is the error of q_ankle + c q_knee,
so the ankle's own error is e_a1 + e_a2 - c (e_k1 + e_k2).

What Hooke's law leaves out (named, not hidden): the strands' damping (tension c * ds/dt), the
motor pulley's and rotor's inertia (tau_m also accelerates them), the torque's 12-bit
quantisation in the MIT reply (0.0088 N*m = 1.6e-5 rad at the knee) and the reply's age (one
control period). ``tests/test_ctrl_estimator.py`` measures the estimate against the FMU's true
strand stretch in a co-simulation.

Standard library only (the controller's process imports no numpy).
"""
from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True)
class CableSpec:
    """One cable loop, in SI: motor pulley radius (m), joint pulley radius (m), per-strand
    stiffness (N/m), pretension (N)."""
    motor_radius: float
    joint_radius: float
    strand_stiffness: float
    pretension: float

    def stretch(self, tau_motor: float) -> float:
        """Strand stretch (m) carrying the motor's output torque ``tau_motor`` (N*m), Hooke's law
        on the pretensioned two-strand loop (stiffness 2k while both are taut, k past slack)."""
        f = tau_motor / self.motor_radius
        k, t0 = self.strand_stiffness, self.pretension
        if abs(f) <= 2.0 * t0:
            return f / (2.0 * k)
        return math.copysign((abs(f) - t0) / k, f)

    def elastic_error(self, tau_motor: float) -> float:
        """e_1 (rad at the joint) = stretch / joint pulley radius."""
        return self.stretch(tau_motor) / self.joint_radius

    def joint_stiffness(self) -> float:
        """The cable's own joint stiffness while both strands are taut: 2 k r_j^2 (N*m/rad)."""
        return 2.0 * self.strand_stiffness * self.joint_radius ** 2


ERROR_NAMES = {"knee": ("e_k1", "e_k2"), "ankle": ("e_a1", "e_a2")}
"""The paper's names of the two parts per joint kind."""


class JointErrorEstimator:
    """e_1 and e_2 for every cable-driven motor of a :class:`~m03_ctrl.control.JointMap`.

    ``cables``: {motor name: CableSpec}. ``estimate(state, q_ref)`` returns
    {"<joint>.e_k1": rad, "<joint>.e_k2": rad, ...} (knee: e_k1/e_k2, ankle: e_a1/e_a2) and keeps
    the per-motor elastic errors in ``self.e1`` (motor order) for the control law."""

    def __init__(self, jmap, cables: dict):
        self.jmap = jmap
        self.index = []                 # (motor index, ratio, CableSpec, e_1's name, e_2's name)
        self.names = []
        for i, m in enumerate(jmap.motors):
            if m.name in cables:
                n1, n2 = (f"{m.joint}.{n}" for n in ERROR_NAMES.get(m.kind, ("e1", "e2")))
                self.index.append((i, m.sign * m.ratio, cables[m.name], n1, n2))
                self.names += [n1, n2]
        self.e1 = [0.0] * len(jmap.motors)

    def estimate(self, state, q_ref: dict) -> dict:
        m_target = self.jmap.to_motor(q_ref)
        tau_all, m_all, isfinite, e1_all = state.motor_tau, state.motor_q, math.isfinite, self.e1
        out = {}
        for i, r, cable, n1, n2 in self.index:
            tau, m = tau_all[i], m_all[i]
            if tau is None or m is None or not (isfinite(tau) and isfinite(m)):
                e1 = e2 = math.nan
            else:
                # e_1 = m / (sign r) - j: a motor counted the other way (sign -1) flips it
                e1 = math.copysign(1.0, r) * cable.elastic_error(tau)
                e2 = (m_target[i] - m) / r
            e1_all[i] = e1 if isfinite(e1) else 0.0
            out[n1] = e1
            out[n2] = e2
        return out
