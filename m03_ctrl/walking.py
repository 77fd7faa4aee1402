"""Walking (paper Sec. 4.1-4.2, Figure 6): LIPM/DCM foot placement, leg inverse kinematics,
quintic swing trajectories and the locomotion state machine, as a controller of
:mod:`m03_ctrl.control`'s extension point (``start(t, state)``, ``compute(t, state)``).

State machine (Figure 6, ``PHASES``): SETTLE (hold the ready pose) -> READY (joint quintic from
the ready state to the walking posture, eqs. 8-10) -> per step DOUBLE support (both feet down,
COP on the new stance foot) -> SINGLE support = lifting the other leg (the next footstep is
chosen at this transition: the DCM predicted at the end of the step by eq. (6) minus the
capture recursion's DCM offset; the swing leg follows joint quintics through via points to the
IK of the footstep, their joint velocities by eq. (7)) -> touchdown (planned time, or early
when the estimated swing sole is in the floor) -> DOUBLE ... -> after the last step FINAL double
support (DCM captured) -> HOLD.

The reference is an LIPM (x'' = w^2 (x - u), closed form per constant-COP segment); the COP of
each step is modulated inside the stance foot so that the reference DCM reaches the
recursion's end-of-step value. The hip is placed so that the COM of the mass model follows the
LIPM's COM; every leg on the floor follows by inverse kinematics (foot flat, torso upright).
Estimate: hip angles from the motors, knee and ankle from the joint encoders (motor side if an
encoder is missing), torso pitch from the IMU; the hip's position from the stance foot (world x
by odometry over touchdowns), the COM from the mass model, its velocity by a filtered
difference. The measured DCM enters the footstep only with ``dcm_feedback`` > 0 and the pitch
only with ``pitch_gain``/``swing_pitch_comp`` > 0 (both off: m03_ctrl/README.md, Walking, says
why). Standard library only.
"""
from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass
from pathlib import Path

from can_emulator.ak_protocol import MitCommand

from . import dcm
from .config import ConfigError
from .control import ControlOutput
from .kinematics import LegGeometry, MassModel, Unreachable, com_offset, fk_leg, ik_leg, joint_rates
from .trajectory import Quintic

SIDES = ("l", "r")
SETTLE, READY, DOUBLE, SINGLE, FINAL, HOLD = "settle", "ready", "double", "single", "final", "hold"
PHASES = (SETTLE, READY, DOUBLE, SINGLE, FINAL, HOLD)

_GAIT_KEYS = {
    "hip_height": (0.3, 0.545), "com_start": (-0.05, 0.12), "t_settle": (0.0, 10.0),
    "t_ready": (0.05, 10.0), "t_ds": (0.0, 2.0), "t_ss": (0.1, 3.0), "clearance": (0.0, 0.2),
    "zmp_offset": (-0.05, 0.15), "zmp_min": (-0.05, 0.15), "zmp_max": (-0.05, 0.15),
    "n_capture": (1, 50), "max_step": (0.0, 0.4), "dcm_feedback": (0.0, 5.0),
    "pitch_gain": (-5.0, 5.0), "pitch_rate_gain": (-2.0, 2.0), "swing_pitch_comp": (0.0, 2.0),
    "touchdown_height": (-0.05, 0.05), "t_final": (0.0, 30.0),
}


@dataclass
class WalkConfig:
    path: str
    geo: LegGeometry
    masses: MassModel
    gait: dict
    gains: dict          # kind -> (kp, kd)


def load_walk_config(path=None) -> WalkConfig:
    """gaits/walk.toml or ``path``; every key checked, one-line :class:`ConfigError`."""
    p = Path(path) if path else Path(__file__).with_name("gaits") / "walk.toml"
    try:
        raw = tomllib.loads(p.read_text())
    except OSError as exc:
        raise ConfigError(f"{p}: cannot read: {exc.strerror}") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{p}: not valid TOML: {exc}") from None

    def table(name):
        t = raw.get(name)
        if not isinstance(t, dict):
            raise ConfigError(f"{p}: missing table [{name}]")
        return t

    extra = set(raw) - {"geometry", "masses", "gait", "gains"}
    if extra:
        raise ConfigError(f"{p}: unknown table(s) {sorted(extra)}")

    def num(t, key, where, lo, hi):
        if key not in t:
            raise ConfigError(f"{p}: {where}.{key} missing")
        x = t[key]
        if isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(x) \
                or not lo <= x <= hi:
            raise ConfigError(f"{p}: {where}.{key} = {x!r}: a number in [{lo}, {hi}]")
        return float(x)

    g = table("geometry")
    if set(g) != {"thigh", "shank", "ankle_height", "heel_x", "toe_x"}:
        raise ConfigError(f"{p}: [geometry] needs exactly thigh, shank, ankle_height, heel_x, toe_x")
    geo = LegGeometry(num(g, "thigh", "geometry", 0.01, 2), num(g, "shank", "geometry", 0.01, 2),
                      num(g, "ankle_height", "geometry", 0, 1), num(g, "heel_x", "geometry", -1, 0),
                      num(g, "toe_x", "geometry", 0, 1))
    m = table("masses")
    if set(m) != {"torso", "thigh", "shank", "foot"}:
        raise ConfigError(f"{p}: [masses] needs exactly torso, thigh, shank, foot")
    parts = {}
    for k, v in m.items():
        if not (isinstance(v, list) and len(v) == 3 and all(
                isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)
                for x in v) and v[0] >= 0):
            raise ConfigError(f"{p}: masses.{k} must be [mass >= 0, com_x, com_z]")
        parts[k] = tuple(float(x) for x in v)
    masses = MassModel(**parts)
    if masses.total <= 0:
        raise ConfigError(f"{p}: [masses] total mass must be positive")
    t = table("gait")
    extra = set(t) - set(_GAIT_KEYS)
    if extra:
        raise ConfigError(f"{p}: unknown gait key(s) {sorted(extra)}")
    gait = {k: num(t, k, "gait", *r) for k, r in _GAIT_KEYS.items()}
    gait["n_capture"] = int(gait["n_capture"])
    if not gait["zmp_min"] <= gait["zmp_offset"] <= gait["zmp_max"]:
        raise ConfigError(f"{p}: gait.zmp_offset must lie in [zmp_min, zmp_max]")
    if not geo.heel_x <= gait["zmp_min"] and gait["zmp_max"] <= geo.toe_x:
        raise ConfigError(f"{p}: gait.zmp_min/zmp_max must lie inside the foot [heel_x, toe_x]")
    gt = table("gains")
    gains = {}
    for kind in ("hip", "knee", "ankle"):
        v = gt.get(kind)
        if not isinstance(v, dict) or set(v) != {"kp", "kd"}:
            raise ConfigError(f"{p}: gains.{kind} must be {{ kp = ..., kd = ... }}")
        gains[kind] = (num(v, "kp", f"gains.{kind}", 0, 500), num(v, "kd", f"gains.{kind}", 0, 5))
    return WalkConfig(str(p), geo, masses, gait, gains)


def velocity_profile(velocity: float, steps: int, back_and_forth: bool) -> list[float]:
    """Desired COM velocity per step: ``steps`` steps at ``velocity``; back-and-forth: the first
    half forward, the second half at -velocity (the paper's back-and-forth walking)."""
    if steps < 1:
        raise ValueError("--steps must be at least 1")
    if not back_and_forth:
        return [velocity] * steps
    half = steps // 2
    return [velocity] * half + [-velocity] * (steps - half)


def planned_duration(cfg: WalkConfig, steps: int) -> float:
    """Settle, ready move, the steps, the final double support, and 0.5 s of holding."""
    g = cfg.gait
    return g["t_settle"] + g["t_ready"] + steps * (g["t_ds"] + g["t_ss"]) + g["t_final"] + 0.5


class WalkingController:
    """The walking controller; ``profile`` is the desired velocity of each step."""

    def __init__(self, jmap, cfg: WalkConfig, profile: list[float], period: float = 0.005,
                 log_path=None, err=None):
        self.err = err
        self.jmap, self.cfg, self.profile = jmap, cfg, list(profile)
        self.geo, self.mm, self.g = cfg.geo, cfg.masses, cfg.gait
        self.period = period
        need = {f"{j}_{s}" for j in ("hip", "knee", "ankle") for s in SIDES}
        if set(jmap.joints) != need:
            raise ConfigError(f"walking needs the joints {sorted(need)}, the config has "
                              f"{sorted(jmap.joints)}")
        kinds = {m.joint: m.kind for m in jmap.motors}
        self.kp = [cfg.gains[kinds[j]][0] for j in jmap.joints]
        self.kd = [cfg.gains[kinds[j]][1] for j in jmap.joints]
        self.hold_gains = list(zip(self.kp, self.kd))
        self.phase = SETTLE
        self.steps_done = 0
        self.step = -1
        self.events: list[tuple[float, str]] = []
        self._log = open(log_path, "w") if log_path else None
        self._rows, self._logged_phase = 0, None
        if self._log:
            self._log.write(",".join(LOG_COLUMNS) + "\n")
        self.duration = None

    # ---- estimate --------------------------------------------------------------------------
    def _joints(self, state):
        q = dict(state.joint_q)
        for name, val in state.encoders.items():
            if name in q and val is not None and math.isfinite(val):
                q[name] = val
        return q

    def _legs(self, q):
        return {s: (q[f"hip_{s}"], q[f"knee_{s}"], q[f"ankle_{s}"]) for s in SIDES}

    def _pitch(self, state):
        p = state.imu.get("pitch", math.nan) if state.imu else math.nan
        r = state.imu.get("pitch_rate", math.nan) if state.imu else math.nan
        return (p if math.isfinite(p) else 0.0), (r if math.isfinite(r) else 0.0)

    def _estimate(self, q, pitch):
        """Hip position (world x, height above the floor) from the stance foot, the COM."""
        legs = self._legs(q)
        _, _, ax, az, fa = fk_leg(self.geo, pitch, *legs[self.stance])
        sole = min(self._sole_points(az, fa))
        hip_x = self.foot_x[self.stance] - ax
        hip_z = -sole
        cx, cz = com_offset(self.geo, self.mm, pitch, [legs["l"], legs["r"]])
        return hip_x, hip_z, hip_x + cx, hip_z + cz, legs

    def _sole_points(self, az, fa):
        """z of the heel and toe (relative to the hip) for an ankle at az, foot at angle fa."""
        out = []
        for px in (self.geo.heel_x, self.geo.toe_x):
            out.append(az + math.sin(fa) * px - math.cos(fa) * self.geo.ankle_height)
        return out

    # ---- reference LIPM --------------------------------------------------------------------
    def _lipm(self, t):
        x0, v0, u, ts = self._seg
        return dcm.lipm_state(x0, v0, u, self.w, t - ts)

    def _new_segment(self, t, u):
        x, v, _ = self._lipm(t)
        self._seg = (x, v, u, t)

    def _footplan(self, k):
        """Nominal COPs u_k, u_{k+1}, ..., u_{k+N} for the capture recursion from step k."""
        T = self.g["t_ds"] + self.g["t_ss"]
        us = [self.foot_x[self.stance] + self.g["zmp_offset"]]
        for j in range(k, k + self.g["n_capture"]):
            v = self.profile[j] if 0 <= j < len(self.profile) else 0.0
            us.append(us[-1] + v * T)
        return us

    # ---- state machine ---------------------------------------------------------------------
    def start(self, t, state):
        q = self._joints(state)
        pitch, _ = self._pitch(state)
        self.t0 = t
        self.ready = {j: q[j] for j in self.jmap.joints}
        self.stance = "r"
        # feet where the ready pose puts them, world x = 0 at the right ankle
        legs = self._legs(q)
        ax = {s: fk_leg(self.geo, pitch, *legs[s])[2] for s in SIDES}
        self.foot_x = {s: ax[s] - ax["r"] for s in SIDES}
        # the walking posture: both ankles below the hip at hip_height, COM com_start ahead
        h = self.g["hip_height"] - self.geo.ankle_height
        mean_ax = sum(self.foot_x.values()) / 2
        hip_x = mean_ax + self.g["com_start"]
        for _ in range(4):
            pose = {s: ik_leg(self.geo, self.foot_x[s] - hip_x, -h) for s in SIDES}
            cx, cz = com_offset(self.geo, self.mm, 0.0, [pose["l"], pose["r"]])
            hip_x = mean_ax + self.g["com_start"] - cx
        self.posture = {f"{j}_{s}": pose[s][i] for s in SIDES
                        for i, j in enumerate(("hip", "knee", "ankle"))}
        self.com_z = self.g["hip_height"] + cz
        self.w = dcm.omega(self.com_z)
        self._hip_x_ref = hip_x
        self._com_off, self._com_off_valid = cx, False
        x0 = hip_x + cx
        self._seg = (x0, 0.0, x0, 0.0)
        self._ready_plan = {j: Quintic.between(self.ready[j], self.posture[j], self.g["t_ready"])
                            for j in self.jmap.joints}
        self._phase_t = t
        self._x_est_prev = None
        self._dx_est = 0.0
        self._pitch_f = 0.0
        self.swing_plan = None
        self.next_foot = None
        self.xi_end_des = math.nan
        self._last_q_ref = dict(self.ready)
        self._last_dq_ref = {}
        self._land_bias = 0.0
        self.u = math.nan
        self.offset_b = 0.0
        self.duration = planned_duration(self.cfg, len(self.profile))

    def _event(self, t, text):
        self.events.append((t, text))
        if self.err is not None:
            print(f"m03_ctrl walk: t={t:.3f} s: {text}", file=self.err, flush=True)

    def _to(self, t, phase, why=""):
        self._event(t, f"{self.phase}->{phase}" + (f" ({why})" if why else ""))
        self.phase, self._phase_t = phase, t

    def _begin_step(self, t, xi_ref):
        """Double support of step k: the COP goes onto the new stance foot; its place in the
        foot modulated so that the DCM reaches the recursion's end-of-step value."""
        self.step += 1
        k = self.step
        T = self.g["t_ds"] + self.g["t_ss"]
        us = self._footplan(k)
        self.xi_end_des = dcm.capture_recursion(us, self.w, T)[0]
        self.offset_b = self.xi_end_des - us[1]
        e = math.exp(self.w * T)
        u = (self.xi_end_des - xi_ref * e) / (1.0 - e)
        a = self.foot_x[self.stance]
        u = min(max(u, a + self.g["zmp_min"]), a + self.g["zmp_max"])
        self.u = u
        self._new_segment(t, u)
        self._to(t, DOUBLE, f"step {k}, stance {self.stance}, cop {u - a:+.4f} m")

    def _lift(self, t, xi_fb, hip_z):
        """Double support -> lifting the swing leg: the next footstep from the DCM offset."""
        a = self.foot_x[self.stance]
        t_left = self.g["t_ss"]
        foot = dcm.next_footstep(xi_fb, self.u, self.w, t_left, self.offset_b) - self.g["zmp_offset"]
        ms = self.g["max_step"]
        foot = min(max(foot, a - ms), a + ms)
        self.next_foot = foot
        sw = self.swing
        h = self.g["hip_height"] - self.geo.ankle_height
        # swing leg: joint quintics lift-off -> apex -> touchdown (eqs. 8-10), the end states
        # from the IK and eq. (7) at the planned hip (the LIPM reference of this step)
        x_end, v_end, _ = self._lipm(t + t_left)
        off = self._com_off
        x0 = self.foot_x[sw]
        # keep the touchdown inside the leg's reach at the planned hip (90 % of the horizontal
        # reach at this hip height): a clamped step is logged, the walk goes on
        reach = 0.9 * math.sqrt(max(0.0, (0.999 * (self.geo.thigh + self.geo.shank)) ** 2
                                    - (h + 0.002) ** 2))
        hip_end = x_end - off
        if abs(foot - hip_end) > reach:
            foot = hip_end + math.copysign(reach, foot - hip_end)
            self._event(t, f"footstep clamped to the leg's reach: {foot:+.4f} m")
            self.next_foot = foot
        try:
            self.swing_plan = self._swing_plan(t, foot, x0, h, hip_z, off, t_left)
        except Unreachable as exc:
            # a via point beyond the leg's reach: step next to the stance foot instead
            self._event(t, f"swing to {foot:+.4f} m unreachable ({exc}); stepping beside the "
                           f"stance foot")
            foot = self.next_foot = self.foot_x[self.stance]
            try:
                self.swing_plan = self._swing_plan(t, foot, x0, h, hip_z, off, t_left)
            except Unreachable:
                # nothing reachable (the robot is falling): the swing leg holds its reference
                self._event(t, "no reachable footstep: the swing leg holds its pose")
                names = [f"{j}_{sw}" for j in ("hip", "knee", "ankle")]
                self.swing_plan = [[Quintic.between(self._last_q_ref[n], self._last_q_ref[n],
                                                    t_left) for n in names]]
        self._to(t, SINGLE, f"lift {sw}, next foot {foot:+.4f} m")

    def _swing_plan(self, t, foot, x0, h, hip_z, off, t_left):
        """Joint quintics of the swing leg through the sole's via points (see _lift)."""
        sw = self.swing
        # via points of the sole (fraction of the swing, fraction of the way, height above the
        # floor, world foot velocity x, z): the apex, a pre-landing point (the foot stays up
        # until late, so the descent and the contact come at the planned time), touchdown
        # aim corrected by the landing overshoot (along the step) learnt from the previous
        # touchdowns: the foot lands a few mm beyond its IK target (joint sag, the contact)
        self._step_sign = 1.0 if foot >= x0 else -1.0
        c, d = self.g["clearance"], foot - self._step_sign * self._land_bias - x0
        vias = [(0.5, 0.5, c, 1.5 * d / t_left, 0.0),
                (0.8, 0.95, c / 3, 0.25 * d / t_left, -(c / 3) / (0.2 * t_left)),
                (1.0, 1.0, 0.0, 0.0, -0.05)]
        # heights from the measured hip (the stance leg's sag under the robot's weight lowers it
        # below hip_height by several mm: a swing planned from hip_height lands early)
        h_sw = min(h, hip_z - self.geo.ankle_height)
        names = [f"{j}_{sw}" for j in ("hip", "knee", "ankle")]
        qa = [self._last_q_ref[n] for n in names]
        va = [self._last_dq_ref.get(n, 0.0) for n in names]
        sa = 0.0
        segs = []
        for sf, xf, zf, vx, vz in vias:
            xh, vh, _ = self._lipm(t + sf * t_left)
            hip = xh - off
            qb = ik_leg(self.geo, x0 + xf * d - hip, -h_sw + zf)
            vb = joint_rates(self.geo, 0.0, qb, (vx - vh, vz, 0.0))
            dur = (sf - sa) * t_left
            segs.append([Quintic.between(qa[i], qb[i], dur, v0=va[i], v1=vb[i]) for i in range(3)])
            qa, va, sa = qb, vb, sf
        return segs

    def _touchdown(self, t, legs, pitch, why):
        sw = self.swing
        ax_sw = fk_leg(self.geo, pitch, *legs[sw])[2]
        ax_st = fk_leg(self.geo, pitch, *legs[self.stance])[2]
        measured = self.foot_x[self.stance] - ax_st + ax_sw
        self.foot_x[sw] = measured        # odometry: the landed foot where the kinematics put it
        if self.next_foot is not None:
            self._land_bias += LAND_BIAS_GAIN * (measured - self.next_foot) * self._step_sign
        self.steps_done += 1
        self.stance = sw
        self.swing_plan = None
        self._event(t, f"touchdown {sw} at {measured:+.4f} m, planned {self.next_foot:+.4f} m "
                       f"({why})")

    @property
    def swing(self):
        return "l" if self.stance == "r" else "r"

    # ---- the control law -------------------------------------------------------------------
    def compute(self, t, state):
        q = self._joints(state)
        pitch, rate = self._pitch(state)
        a = min(1.0, self.period / 0.02)
        self._pitch_f += a * (pitch - self._pitch_f)
        hip_x, hip_z, x_est, z_est, legs = self._estimate(q, pitch)
        if self._x_est_prev is not None:
            self._dx_est += a * ((x_est - self._x_est_prev) / self.period - self._dx_est)
        self._x_est_prev = x_est
        xi_est = dcm.dcm(x_est, self._dx_est, self.w)
        x_ref, v_ref, _ = self._lipm(t)
        xi_ref = dcm.dcm(x_ref, v_ref, self.w)
        xi_fb = xi_ref + self.g["dcm_feedback"] * (xi_est - xi_ref)
        s = t - self._phase_t

        # transitions (Figure 6)
        if self.phase == SETTLE and s >= self.g["t_settle"]:
            self._to(t, READY)
        elif self.phase == READY and s >= self.g["t_ready"]:
            self._seg = (self._seg[0], 0.0, self._seg[2], t)
            if self.profile:
                self._begin_step(t, xi_ref)
            else:
                self._to(t, FINAL)
        elif self.phase == DOUBLE and s >= self.g["t_ds"] - 1e-9:
            if self.step < len(self.profile):
                self._lift(t, xi_fb, hip_z)
        elif self.phase == SINGLE:
            sole = min(self._sole_height(legs, pitch, hip_z))
            if s >= self.g["t_ss"] - 1e-9:
                self._touchdown(t, legs, pitch, "planned time")
                self._after_touchdown(t, xi_ref, xi_fb)
            elif s >= 0.6 * self.g["t_ss"] and sole <= self.g["touchdown_height"]:
                self._touchdown(t, legs, pitch, f"early, sole at {sole * 1000:.1f} mm")
                self._after_touchdown(t, xi_ref, xi_fb)
        elif self.phase == FINAL and s >= self.g["t_final"]:
            self._to(t, HOLD)
        s = t - self._phase_t

        # references
        q_ref, dq_ref = {}, {}
        if self.phase == SETTLE:
            q_ref = dict(self.ready)
            dq_ref = {j: 0.0 for j in q_ref}
        elif self.phase == READY:
            for j, p in self._ready_plan.items():
                q_ref[j], dq_ref[j], _ = p.eval(s)
        else:
            x_ref, v_ref, _ = self._lipm(t)
            legs_ref = self._legs(self._last_q_ref)
            cx, _ = com_offset(self.geo, self.mm, 0.0, [legs_ref["l"], legs_ref["r"]])
            dcx = (cx - self._com_off) / self.period if self._com_off_valid else 0.0
            self._com_off, self._com_off_valid = cx, True
            hx = x_ref - cx
            v_hip = v_ref - dcx
            self._hip_x_ref = hx
            h = self.g["hip_height"] - self.geo.ankle_height
            dpitch = self.g["pitch_gain"] * self._pitch_f + self.g["pitch_rate_gain"] * rate
            for sd in SIDES:
                names = [f"{j}_{sd}" for j in ("hip", "knee", "ankle")]
                if self.phase == SINGLE and sd == self.swing:
                    r = s
                    for seg in self.swing_plan:
                        if r < seg[0].duration or seg is self.swing_plan[-1]:
                            break
                        r -= seg[0].duration
                    vals = [qs.eval(r) for qs in seg]
                    qq = [v[0] for v in vals]
                    dd = [v[1] for v in vals]
                    qq[0] -= self.g["swing_pitch_comp"] * self._pitch_f
                else:
                    try:
                        qq = list(ik_leg(self.geo, self.foot_x[sd] - hx, -h))
                        dd = list(joint_rates(self.geo, 0.0, qq, (-v_hip, 0.0, 0.0)))
                    except Unreachable:
                        qq = [self._last_q_ref[n] for n in names]
                        dd = [0.0, 0.0, 0.0]
                    qq[0] += dpitch
                for n, x, v in zip(names, qq, dd):
                    q_ref[n], dq_ref[n] = x, v
        self._last_q_ref = dict(q_ref)
        self._last_dq_ref = dict(dq_ref)
        p = self.jmap.to_motor(q_ref)
        v = self.jmap.to_motor_rate(dq_ref)
        cmds = [MitCommand(pi, vi, kp, kd, 0.0) for pi, vi, kp, kd in zip(p, v, self.kp, self.kd)]
        if self._log:
            nf = self.next_foot if self.next_foot is not None else math.nan
            v_des = self.profile[self.step] if 0 <= self.step < len(self.profile) else 0.0
            self._log.write(f"{t!r},{self.phase},{self.stance},{self.step},{self.steps_done},"
                            + ",".join(map(repr, (
                                x_ref, v_ref, xi_ref, x_est, self._dx_est, xi_est, hip_x, hip_z,
                                z_est, pitch, self.u, self.xi_end_des, nf, self.foot_x["l"],
                                self.foot_x["r"], v_des))) + "\n")
            self._rows += 1
            if self._rows % LOG_FLUSH_ROWS == 0 or self.phase != self._logged_phase:
                self._log.flush()
                self._logged_phase = self.phase
        return ControlOutput(cmds, q_ref, dq_ref, {})

    def _after_touchdown(self, t, xi_ref, xi_fb):
        if self.step + 1 < len(self.profile):
            self._begin_step(t, xi_ref)
        else:
            # captured: the COP onto the DCM (between the feet), the COM converges to it
            a, b = sorted(self.foot_x.values())
            u = min(max(xi_fb, a + self.g["zmp_min"]), b + self.g["zmp_max"])
            self.u = u
            self._new_segment(t, u)
            self._to(t, FINAL, f"after {self.steps_done} steps, cop {u:+.4f} m")

    def _sole_height(self, legs, pitch, hip_z):
        _, _, ax, az, fa = fk_leg(self.geo, pitch, *legs[self.swing])
        return [hip_z + z for z in self._sole_points(az, fa)]

    def close(self):
        if self._log:
            self._log.close()
            self._log = None


LAND_BIAS_GAIN = 0.5    # per touchdown: overshoot += gain * (landed - planned) along the step
LOG_FLUSH_ROWS = 20     # the walking log is flushed every 20 rows (100 ms) and at each phase change
LOG_COLUMNS = ("t", "phase", "stance", "step", "steps_done", "x_com_ref", "dx_com_ref", "xi_ref",
               "x_com_est", "dx_com_est", "xi_est", "hip_x_est", "hip_z_est", "com_z_est",
               "pitch", "cop_ref", "xi_end_des", "next_foot", "foot_x_l", "foot_x_r", "v_des")
