"""Sagittal leg kinematics of M03 (paper Sec. 4.2): forward and inverse kinematics of one leg,
its Jacobian and the joint velocities of eq. (7), and the whole robot's centre of mass.

Conventions (m03_plant/params/m03.toml notes): x forward, z up, angles counter-clockwise seen
from the robot's right side; torso pitch + = leaning back; hip flexion +, knee flexion -, ankle
dorsiflexion +. A link at absolute angle a points along ``(sin a, -cos a)`` from its proximal
joint; thigh angle a1 = pitch + hip, shank a2 = a1 + knee, foot a3 = a2 + ankle (0 = flat).
The leg is the chain hip -> knee (thigh_length) -> ankle (shank_length); the foot's sole lies
``ankle_height`` below the ankle axis. Standard library only (the controller has no numpy).
"""
from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True)
class LegGeometry:
    thigh: float          # hip axis -> knee axis (m)
    shank: float          # knee axis -> ankle axis (m)
    ankle_height: float   # ankle axis above the sole (m)
    heel_x: float         # heel contact point forward of the ankle axis (m, negative)
    toe_x: float          # toe contact point forward of the ankle axis (m)


def fk_leg(geo: LegGeometry, pitch: float, hip: float, knee: float, ankle: float):
    """(knee_x, knee_z, ankle_x, ankle_z, foot_angle) relative to the hip axis, world axes."""
    a1 = pitch + hip
    a2 = a1 + knee
    kx, kz = geo.thigh * math.sin(a1), -geo.thigh * math.cos(a1)
    ax, az = kx + geo.shank * math.sin(a2), kz - geo.shank * math.cos(a2)
    return kx, kz, ax, az, a2 + ankle


class Unreachable(ValueError):
    """The asked ankle position lies outside the leg's workspace."""


def ik_leg(geo: LegGeometry, dx: float, dz: float, pitch: float = 0.0, foot_angle: float = 0.0,
           max_extension: float = 0.999):
    """Joint angles (hip, knee, ankle) that put the ankle axis at (dx, dz) from the hip axis
    (world axes) with the torso at ``pitch`` and the foot at ``foot_angle`` (0 = flat); knee
    flexed (knee <= 0, the knee in front as M03's). A target farther than ``max_extension`` of
    the straight leg raises :class:`Unreachable` (the caller decides what to do)."""
    L1, L2 = geo.thigh, geo.shank
    d2 = dx * dx + dz * dz
    d = math.sqrt(d2)
    if d > max_extension * (L1 + L2) or d < abs(L1 - L2) + 1e-6:
        raise Unreachable(f"ankle target ({dx:.4f}, {dz:.4f}) m from the hip is {d:.4f} m away: "
                          f"outside the leg's reach ({abs(L1 - L2):.3f}..{max_extension * (L1 + L2):.4f} m)")
    c = (d2 - L1 * L1 - L2 * L2) / (2 * L1 * L2)
    knee = -math.acos(max(-1.0, min(1.0, c)))
    alpha = math.atan2(dx, -dz)                     # direction of hip->ankle from straight down
    beta = math.atan2(L2 * math.sin(knee), L1 + L2 * math.cos(knee))
    a1 = alpha - beta
    hip = a1 - pitch
    ankle = foot_angle - a1 - knee
    return hip, knee, ankle


def jacobian(geo: LegGeometry, pitch: float, hip: float, knee: float, ankle: float):
    """3x3 Jacobian d(ankle_x, ankle_z, foot_angle)/d(hip, knee, ankle) at a fixed torso pitch."""
    a1 = pitch + hip
    a2 = a1 + knee
    c1, s1, c2, s2 = math.cos(a1), math.sin(a1), math.cos(a2), math.sin(a2)
    L1, L2 = geo.thigh, geo.shank
    return [[L1 * c1 + L2 * c2, L2 * c2, 0.0],
            [L1 * s1 + L2 * s2, L2 * s2, 0.0],
            [1.0, 1.0, 1.0]]


def joint_rates(geo: LegGeometry, pitch: float, q: tuple, xdot: tuple):
    """Eq. (7): joint velocities Theta' = J^-1 X' for the ankle velocity (vx, vz) and the foot's
    angular velocity (relative to the hip, torso pitch held). Closed-form inverse of the 2x2
    position block (det = L1 L2 sin(knee): singular with the leg straight)."""
    J = jacobian(geo, pitch, *q)
    (a, b, _), (c, d, _), _ = J
    det = a * d - b * c
    if abs(det) < 1e-9:
        raise Unreachable("leg straight: the Jacobian of eq. (7) is singular")
    vx, vz, w = xdot
    dh = (d * vx - b * vz) / det
    dk = (-c * vx + a * vz) / det
    return dh, dk, w - dh - dk


@dataclass(frozen=True)
class MassModel:
    """Rigid parts for the centre of mass: (mass, com_x, com_z) in each link's frame (origin at
    its proximal joint, axes of the link at angle 0; the torso's at the hip axis)."""
    torso: tuple
    thigh: tuple
    shank: tuple
    foot: tuple

    @property
    def total(self) -> float:
        return self.torso[0] + 2 * (self.thigh[0] + self.shank[0] + self.foot[0])


def com_offset(geo: LegGeometry, mm: MassModel, pitch: float, legs):
    """Centre of mass relative to the hip axis (world axes) for the torso at ``pitch`` and
    ``legs`` = [(hip, knee, ankle), (hip, knee, ankle)] (each part's COM rotated with its link)."""
    (mt, tx, tz), (m1, x1, z1), (m2, x2, z2), (m3, x3, z3) = mm.torso, mm.thigh, mm.shank, mm.foot
    c, s = math.cos(pitch), math.sin(pitch)
    sx, sz = mt * (c * tx - s * tz), mt * (s * tx + c * tz)
    L1, L2 = geo.thigh, geo.shank
    for hip, knee, ankle in legs:
        a1 = pitch + hip
        a2 = a1 + knee
        a3 = a2 + ankle
        c1, s1, c2, s2, c3, s3 = (math.cos(a1), math.sin(a1), math.cos(a2), math.sin(a2),
                                  math.cos(a3), math.sin(a3))
        kx, kz = L1 * s1, -L1 * c1
        ax, az = kx + L2 * s2, kz - L2 * c2
        sx += m1 * (c1 * x1 - s1 * z1) + m2 * (kx + c2 * x2 - s2 * z2) + m3 * (ax + c3 * x3 - s3 * z3)
        sz += m1 * (s1 * x1 + c1 * z1) + m2 * (kz + s2 * x2 + c2 * z2) + m3 * (az + s3 * x3 + c3 * z3)
    m = mm.total
    return sx / m, sz / m
