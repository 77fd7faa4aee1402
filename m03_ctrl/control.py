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

import math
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

    # (the per-tick path: plain loops over each row's non-zero terms, summed left to right
    # from 0.0 in column order — the same floats as ``sum()`` of the products)
    def to_motor(self, q: dict) -> list[float]:
        """Motor angles for joint angles {joint: rad}: offset_i + sum_j A_ij q_j."""
        out = []
        for row, o in zip(self._fwd, self.offset):
            s = 0.0
            for j, a in row:
                s += a * q[j]
            out.append(o + s)
        return out

    def to_motor_rate(self, dq: dict) -> list[float]:
        """Motor speeds for joint speeds: sum_j A_ij dq_j."""
        out = []
        for row in self._fwd:
            s = 0.0
            for j, a in row:
                s += a * dq[j]
            out.append(s)
        return out

    def to_joint(self, m: list[float]) -> dict:
        """Joint angles from motor angles (the motor-side estimate: cable stretch ignored):
        sum_i A^-1_ji (m_i - offset_i)."""
        d = [x - o for x, o in zip(m, self.offset)]
        return self.to_joint_rate(d)

    def to_joint_rate(self, dm: list[float]) -> dict:
        """Joint speeds from motor speeds: sum_i A^-1_ji dm_i."""
        out = {}
        for j, row in self._inv:
            s = 0.0
            for c, a in row:
                s += a * dm[c]
            out[j] = s
        return out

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

    def reference_qv(self, t: float) -> tuple[dict, dict]:
        """({joint: q}, {joint: dq}) of :meth:`reference` (see :func:`reference_qv`); from
        ``reference`` itself where a subclass or the instance replaced it."""
        if type(self).reference is not PlanTask.reference or "reference" in self.__dict__:
            return _qv_of(self.reference(t))
        if self.periodic:
            return self.plan.eval_qv((t - self.t0) % self.plan.duration)
        return self.plan.eval_qv(t - self.t0)


def reference_qv(task: Task, t: float) -> tuple[dict, dict]:
    """The joint angle and velocity references of ``task`` at t as two dicts: the task's own
    ``reference_qv`` where it has one (the same numbers without the accelerations), else from
    its ``reference``."""
    fast = getattr(task, "reference_qv", None)
    if fast is not None:
        return fast(t)
    return _qv_of(task.reference(t))


def _qv_of(ref: dict) -> tuple[dict, dict]:
    return {j: r[0] for j, r in ref.items()}, {j: r[1] for j, r in ref.items()}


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
        q_ref, dq_ref = reference_qv(self.task, t)
        p = self.jmap.to_motor(q_ref)
        v = self.jmap.to_motor_rate(dq_ref)
        cmds = [MitCommand(pi, vi, kp, kd, 0.0) for pi, vi, kp, kd in zip(p, v, self.kp, self.kd)]
        return ControlOutput(cmds, q_ref, dq_ref, {})


def virtual_leg_gains(K_l: float, D_l: float, l: float, j_kt: float, j_kc: float):
    """Eq. (22)'s joint gains: (K_l W^2, D_l W W') with W = -l sin(j_kt/2), W' = -l sin(j_kc/2).

    tau = K_l W^2 (j_kt - j_kc) - D_l W W' dj_kc is the knee torque of the virtual-leg force
    F = K_l (l_v - l'_v) - D_l dl'_v (eq. 20) through tau = F W (eq. 19), linearised in the
    error (sin(e) ~ e). SI: K_l in N/m, D_l in N*s/m, l in m -> N*m/rad, N*m*s/rad."""
    w = -l * math.sin(j_kt / 2.0)
    w_c = -l * math.sin(j_kc / 2.0)
    return K_l * w * w, D_l * w * w_c


class PaperController:
    """The paper's knee controllers with the Sec. 3 estimator, and the balance a sagittal robot
    needs to squat (m03_ctrl/README.md, "The paper's controllers").

    ``law = "pd"``: eqs. (1)-(2), constant joint gains K_k k_unit, D_k d_unit; ``law =
    "virtual_leg"``: eq. (22), joint gains K_l W^2, D_l W W' (K_l = K k_unit / W_ref^2).
    Per knee, through the motor's MIT law (r = the 3:1 cable):
    kp = K_joint / r^2, kd = D_joint / r^2, p_des = r (j_kt + e_k1), v_des = 0 (the paper's
    damping of dj_kc; ``knee_damping = "error"``: r dj_kt), t_ff = 0 — so the motor's torque is
    r kp (e_k1 + e_k2) - r kd dm/r, eq. (2) / (22) with e_k1 from Hooke's law.
    Ankles: eq. (1) with the config's constant gains and e_a1, the motor target taking the
    knee's estimated angle (m_a = r (j_at + c j_kc)) so the ankle loop adds no knee stiffness
    through the cable over the knee pulley. Hips: the torso-pitch loop of [balance] on top of
    the plan (constant gains of the config)."""

    estimate_suffixes = ("e1", "e2")

    def __init__(self, jmap: JointMap, task: Task, gains: dict, cfg, law: str,
                 K: float | None = None, D: float | None = None):
        from .estimator import CableSpec, JointErrorEstimator
        if cfg.cables is None or cfg.paper is None:
            raise ValueError(f"controller {law!r} needs the config's [cables] and [paper] tables "
                             f"({cfg.path} has {'no [cables]' if cfg.cables is None else 'no [paper]'})")
        if law not in ("pd", "virtual_leg"):
            raise ValueError(f"unknown knee law {law!r}")
        self.jmap, self.task, self.law, self.cfg = jmap, task, law, cfg
        self.paper = cfg.paper
        self.K = cfg.paper.K if K is None else float(K)
        self.D = cfg.paper.D if D is None else float(D)
        c = cfg.cables
        cables = {m.name: CableSpec(c.motor_pulley_radius, m.ratio * c.motor_pulley_radius,
                                    c.EA / c.length[m.kind], c.pretension)
                  for m in jmap.motors if m.kind in ("knee", "ankle")}
        self.estimator = JointErrorEstimator(jmap, cables)
        self.estimate_names = [f"{n}_est" for n in self.estimator.names]
        self.kp = [gains[m.kind].kp for m in jmap.motors]
        self.kd = [gains[m.kind].kd for m in jmap.motors]
        self.hold_gains = list(zip(self.kp, self.kd))
        self.kinds = [m.kind for m in jmap.motors]
        self.ratio = [m.sign * m.ratio for m in jmap.motors]
        self.coupling = [m.coupling for m in jmap.motors]
        self.joints = [m.joint for m in jmap.motors]
        self._knees = [i for i, k in enumerate(self.kinds) if k == "knee"]
        self.balance = cfg.balance
        self.pitch0 = None
        self.i_pitch = 0.0
        self.t_last = None
        w2 = self.paper.w_ref ** 2
        # SI gains: eqs. (1)-(2) at the joint; eq. (22) along the virtual leg
        if law == "pd":
            self.K_si, self.D_si = self.K * self.paper.k_unit, self.D * self.paper.d_unit
        else:
            self.K_si, self.D_si = self.K * self.paper.k_unit / w2, self.D * self.paper.d_unit / w2
        # entering motor mode: the knees hold with this case's gains at the ready pose
        k0, d0 = self.K * self.paper.k_unit, self.D * self.paper.d_unit
        self.hold_gains = [(k0 / (r * r), d0 / (r * r)) if kind == "knee" else g
                           for g, kind, r in zip(self.hold_gains, self.kinds, self.ratio)]

    def joint_estimate(self, state: RobotState) -> dict:
        """Joint angles from the motor angles minus the cable stretch of the Sec. 3 estimator
        (the motor-side angles ``state.joint_q`` ignore it): q = A^-1 (m - offset - r e_1)."""
        self.estimator.estimate(state, dict(state.joint_q))
        m = [q - r * e for q, r, e in zip(state.motor_q, self.ratio, self.estimator.e1)]
        return self.jmap.to_joint(m)

    def start(self, t: float, state: RobotState) -> None:
        self.task.start(t, self.joint_estimate(state))      # the ready pose: where the joints are
        p = state.imu.get("pitch", math.nan) if state.imu else math.nan
        self.pitch0 = p if math.isfinite(p) else None
        self.t_last = t

    def knee_gains(self, j_kt: float, j_kc: float) -> tuple[float, float]:
        """(stiffness N*m/rad, damping N*m*s/rad) at the knee joint for this tick."""
        if self.law == "pd":
            return self.K_si, self.D_si
        return virtual_leg_gains(self.K_si, self.D_si, self.paper.leg_length, j_kt, j_kc)

    def _balance(self, t: float, state: RobotState) -> tuple[float, float]:
        """(hip angle correction, hip rate correction) from the torso pitch."""
        b = self.balance
        imu = state.imu or {}
        p, rate = imu.get("pitch", math.nan), imu.get("pitch_rate", math.nan)
        dt = 0.0 if self.t_last is None else max(0.0, t - self.t_last)
        self.t_last = t
        if b is None or not math.isfinite(p):
            return 0.0, 0.0
        if self.pitch0 is None:
            self.pitch0 = p
        e = p - self.pitch0
        self.i_pitch = min(b.i_limit, max(-b.i_limit, self.i_pitch + b.ki * e * dt))
        return b.kp * e + self.i_pitch, (b.kd * rate if math.isfinite(rate) else 0.0)

    def compute(self, t: float, state: RobotState) -> ControlOutput:
        q_ref, dq_ref = reference_qv(self.task, t)
        est = self.estimator.estimate(state, q_ref)
        e1 = self.estimator.e1
        dhip, dhip_rate = self._balance(t, state)
        jq, off = state.joint_q, self.jmap.offset
        # the knees' angles as the controller estimates them: motor side minus the cable stretch
        j_c = {self.joints[i]: jq[self.joints[i]] - e1[i] for i in self._knees}
        error_damping = self.paper.knee_damping == "error"
        cmds = []
        for i, (j, r, kind) in enumerate(zip(self.joints, self.ratio, self.kinds)):
            if kind == "hip":
                cmds.append(MitCommand(off[i] + r * (q_ref[j] + dhip), r * (dq_ref[j] + dhip_rate),
                                       self.kp[i], self.kd[i], 0.0))
            elif kind == "knee":
                j_kt = q_ref[j]
                k_j, d_j = self.knee_gains(j_kt, j_c[j])
                cmds.append(MitCommand(off[i] + r * (j_kt + e1[i]),
                                       r * dq_ref[j] if error_damping else 0.0,
                                       k_j / (r * r), d_j / (r * r), 0.0))
            else:                        # ankle: eq. (1), target on the knee's estimated angle
                q_c = dq_c = 0.0         # (the coupled joints' terms summed left to right from 0.0:
                for k, c in self.coupling[i]:               # the definition, on every Python)
                    q_c += c * j_c.get(k, jq[k])
                    dq_c += c * state.joint_dq[k]
                q_sum, dq_sum = q_ref[j] + q_c, dq_ref[j] + dq_c
                cmds.append(MitCommand(off[i] + r * (q_sum + e1[i]), r * dq_sum, self.kp[i],
                                       self.kd[i], 0.0))
        return ControlOutput(cmds, q_ref, dq_ref, est)


PaperController.needs_config = True


class PaperPdController(PaperController):
    """Eqs. (1)-(2) with the estimator: ``--controller paper_pd --gain-k K --gain-d D``."""

    def __init__(self, jmap, task, gains, cfg, K=None, D=None):
        super().__init__(jmap, task, gains, cfg, "pd", K, D)


class VirtualLegController(PaperController):
    """Eq. (22), the virtual-leg correction: ``--controller virtual_leg --gain-k K_l --gain-d D_l``."""

    def __init__(self, jmap, task, gains, cfg, K=None, D=None):
        super().__init__(jmap, task, gains, cfg, "virtual_leg", K, D)


CONTROLLERS = {"pd": JointPdController, "paper_pd": PaperPdController,
               "virtual_leg": VirtualLegController}
"""Controllers by the name ``--controller`` takes. Each is built as ``cls(jmap, task, gains)``
(a class with ``needs_config`` as ``cls(jmap, task, gains, cfg, K=, D=)``) and has
``start(t, state)``, ``compute(t, state) -> ControlOutput``, optionally ``hold_gains`` and
``estimate_names`` (the log's estimate columns)."""
