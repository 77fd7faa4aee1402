"""Joint space <-> motor space, the tasks (joint references) and the joint PD of eqs. (1)-(2).

The PD runs "in joint space with the motor's own MIT law": a task gives joint references
(angle, velocity) from quintic plans (eqs. 8-10); :class:`JointMap` maps them to motor angles
and speeds through the cable routing of the config; the motor's law
``tau = kp (p_des - m) + kd (v_des - dm) + t_ff`` then closes the loop at the motor's 40 kHz.
With motor angle m = r (q + c q_other) the law is, at the joint, a PD of stiffness A^T Kp A
(:meth:`JointMap.joint_stiffness`; r^2 kp on the diagonal for an uncoupled r:1 cable) — the
paper's eqs. (1)-(2) with constant gains, acting on the motor-side estimate of the joint error
(the cable's elastic error e_1 is not fed back; that is the estimator of issue 9).

Extension point (issue 9): a controller is any object with ``start(t, state)`` and
``compute(t, state) -> ControlOutput``; the virtual-leg controller and the DCM planner plug in
here, and ``ControlOutput.estimates`` carries the joint-error estimate e_k1 into the log.
"""
from __future__ import annotations

from dataclasses import dataclass, field

from can_emulator.ak_protocol import MitCommand

from .trajectory import PiecewiseQuintic


class JointMap:
    """The linear cable routing ``m = offset + A q`` of a config's motors (A square, invertible).

    Row i of A: ``sign_i * ratio_i`` at motor i's joint plus ``sign_i * ratio_i * c`` at each
    coupled joint (M03's ankle cable over the knee pulley: m_ankle = 3 (q_ankle + 1 * q_knee))."""

    def __init__(self, motors):
        self.motors = list(motors)
        self.joints = [m.joint for m in self.motors]
        col = {j: i for i, j in enumerate(self.joints)}
        n = len(self.motors)
        self.A = [[0.0] * n for _ in range(n)]
        for i, m in enumerate(self.motors):
            self.A[i][col[m.joint]] += m.sign * m.ratio
            for j, c in m.coupling:
                self.A[i][col[j]] += m.sign * m.ratio * c
        self.offset = [m.offset for m in self.motors]
        self.A_inv = _inverse(self.A)
        # sparse rows (the routing couples at most a joint or two): the per-tick maps
        self._fwd = [tuple((self.joints[c], a) for c, a in enumerate(row) if a != 0.0)
                     for row in self.A]
        self._inv = [(j, tuple((c, a) for c, a in enumerate(row) if a != 0.0))
                     for j, row in zip(self.joints, self.A_inv)]

    def to_motor(self, q: dict) -> list[float]:
        """Motor angles for joint angles {joint: rad}."""
        return [o + sum(a * q[j] for j, a in row) for row, o in zip(self._fwd, self.offset)]

    def to_motor_rate(self, dq: dict) -> list[float]:
        return [sum(a * dq[j] for j, a in row) for row in self._fwd]

    def to_joint(self, m: list[float]) -> dict:
        """Joint angles from motor angles (the motor-side estimate: cable stretch ignored)."""
        d = [x - o for x, o in zip(m, self.offset)]
        return {j: sum(a * d[c] for c, a in row) for j, row in self._inv}

    def to_joint_rate(self, dm: list[float]) -> dict:
        return {j: sum(a * dm[c] for c, a in row) for j, row in self._inv}

    def joint_stiffness(self, kp: list[float]) -> list[list[float]]:
        """A^T diag(kp) A: the joint-space stiffness (N m/rad) of motor-side gains kp."""
        n = len(kp)
        return [[sum(self.A[k][i] * kp[k] * self.A[k][j] for k in range(n)) for j in range(n)]
                for i in range(n)]


def _inverse(a: list[list[float]]) -> list[list[float]]:
    """Gauss-Jordan inverse with partial pivoting; ValueError if singular."""
    n = len(a)
    m = [list(row) + [1.0 if i == j else 0.0 for j in range(n)] for i, row in enumerate(a)]
    scale = max((abs(x) for row in a for x in row), default=1.0) or 1.0
    for c in range(n):
        p = max(range(c, n), key=lambda r: abs(m[r][c]))
        if abs(m[p][c]) < 1e-9 * scale:
            raise ValueError("the cable routing (motors' ratio/coupling) is singular: the joint "
                             "angles cannot be recovered from the motor angles")
        m[c], m[p] = m[p], m[c]
        piv = m[c][c]
        m[c] = [x / piv for x in m[c]]
        for r in range(n):
            if r != c and m[r][c] != 0.0:
                f = m[r][c]
                m[r] = [x - f * y for x, y in zip(m[r], m[c])]
    return [row[n:] for row in m]


# ---------------------------------------------------------------------------------------------
# State in, commands out
# ---------------------------------------------------------------------------------------------

@dataclass
class RobotState:
    """What the controller knows at a tick: per motor (in config order) the latest reply, the
    motor-side joint estimate, the joint encoders and the IMU (None where nothing came yet)."""
    motor_q: list
    motor_dq: list
    motor_tau: list
    joint_q: dict
    joint_dq: dict
    encoders: dict
    imu: dict


@dataclass
class ControlOutput:
    commands: list                                   # MitCommand per motor, config order
    q_ref: dict                                      # joint -> rad
    dq_ref: dict                                     # joint -> rad/s
    estimates: dict = field(default_factory=dict)    # e.g. "knee_l.e_k1" -> rad (issue 9)


class Task:
    """Joint references: ``start(t0, ready)`` once, then ``reference(t)`` -> {joint: (q, dq, ddq)}."""
    name = "task"
    duration: float | None = None

    def start(self, t0: float, ready: dict) -> None:
        raise NotImplementedError

    def reference(self, t: float) -> dict:
        raise NotImplementedError


class PlanTask(Task):
    """A :class:`PiecewiseQuintic` plan built from the ready pose at start."""

    def __init__(self, name: str, build, duration: float | None, periodic: bool = False):
        self.name, self._build, self.duration = name, build, duration
        self.periodic = periodic          # the plan starts and ends at rest in the same pose:
        self.plan: PiecewiseQuintic | None = None   # repeated back to back, no end
        self.t0 = 0.0

    def start(self, t0: float, ready: dict) -> None:
        self.t0 = t0
        self.plan = self._build(ready)

    def reference(self, t: float) -> dict:
        if self.periodic:
            return self.plan.eval((t - self.t0) % self.plan.duration)
        return self.plan.eval(t - self.t0)


def squat_task(plan, kinds: dict, repeat: bool = False) -> PlanTask:
    """Stand, down (quintic), hold, up (quintic), stand: every joint moves by
    ``plan.depth * plan.direction[kind]`` from the ready pose (hip +d, knee -2d, ankle +d keeps
    the torso upright and the feet flat: the demo's mapping, m03_plant/demo.py). ``repeat``:
    the cycle again and again (no end of its own), for long runs."""
    def build(ready):
        low = {j: q + plan.depth * plan.direction[kinds[j]] for j, q in ready.items()}
        return PiecewiseQuintic(ready, [(plan.stand, {}), (plan.down, low), (plan.hold, {}),
                                        (plan.up, dict(ready)), (plan.final_stand, {})])
    return PlanTask("squat", build, None if repeat else plan.duration, periodic=repeat)


def hold_task(targets: dict | None, move_time: float) -> PlanTask:
    """Hold the ready pose, or move to ``targets`` {joint: rad} in ``move_time`` s (one
    rest-to-rest quintic) and hold them."""
    def build(ready):
        if not targets:
            return PiecewiseQuintic(ready, [])
        unknown = set(targets) - set(ready)
        if unknown:
            raise ValueError(f"hold target names unknown joints {sorted(unknown)}")
        return PiecewiseQuintic(ready, [(move_time, dict(targets))])
    return PlanTask("hold", build, None)


class JointPdController:
    """Eqs. (1)-(2): constant-gain joint PD through the motors' MIT law, t_ff = 0.

    p_des, v_des = the task's joint references mapped to motor angles; kp, kd per motor kind
    from the config (motor shaft units, what the MIT frame carries)."""

    def __init__(self, jmap: JointMap, task: Task, gains: dict):
        self.jmap, self.task = jmap, task
        self.kp = [gains[m.kind].kp for m in jmap.motors]
        self.kd = [gains[m.kind].kd for m in jmap.motors]
        self.hold_gains = list(zip(self.kp, self.kd))   # (kp, kd) per motor for entering motor mode

    def start(self, t: float, state: RobotState) -> None:
        self.task.start(t, dict(state.joint_q))

    def compute(self, t: float, state: RobotState) -> ControlOutput:
        ref = self.task.reference(t)
        q_ref = {j: r[0] for j, r in ref.items()}
        dq_ref = {j: r[1] for j, r in ref.items()}
        p = self.jmap.to_motor(q_ref)
        v = self.jmap.to_motor_rate(dq_ref)
        cmds = [MitCommand(pi, vi, kp, kd, 0.0) for pi, vi, kp, kd in zip(p, v, self.kp, self.kd)]
        return ControlOutput(cmds, q_ref, dq_ref, {})


CONTROLLERS = {"pd": JointPdController}
"""Controllers by the name ``--controller`` takes. Each is built as ``cls(jmap, task, gains)``
and has ``start(t, state)``, ``compute(t, state) -> ControlOutput`` and optionally
``hold_gains``; issue 9's virtual-leg controller registers here."""
