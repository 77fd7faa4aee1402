"""The controller's configuration file (TOML): motor map, MIT ranges, cable routing, sensors,
gains, the squat plan. Loaded and checked completely before the controller touches the bus;
every problem is a :class:`ConfigError` whose message names the file, the key and the reason.

Shipped files: ``configs/m03.toml`` (the biped: 6 motors, 4 joint encoders, IMU) and
``configs/joint_bench.toml`` (one AK80-9 driving one 3:1 cable joint). The format is described
in ``m03_ctrl/README.md`` and commented in both files.
"""
from __future__ import annotations

import math
import os
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

from can_emulator import ak_protocol as ak
from can_emulator import sensor_protocol as sp

CONFIG_DIR = Path(__file__).with_name("configs")
KINDS = ("hip", "knee", "ankle")


class ConfigError(ValueError):
    """A bad configuration file; the message names the file, the key and the problem."""


@dataclass(frozen=True)
class MotorSpec:
    """One motor: CAN ID, kind, MIT ranges and how its angle follows the joints.

    motor angle = offset + sign * ratio * (q[joint] + sum(c * q[j] for j, c in coupling))
    """
    name: str
    can_id: int
    kind: str
    ranges: ak.MitRanges
    joint: str
    ratio: float = 1.0
    sign: float = 1.0
    offset: float = 0.0
    coupling: tuple[tuple[str, float], ...] = ()


@dataclass(frozen=True)
class Gains:
    kp: float
    kd: float


@dataclass(frozen=True)
class SquatPlan:
    """Squat-stand in joint space: each joint moves by depth * direction[kind] (rad)."""
    depth: float = 0.25
    stand: float = 1.0
    down: float = 1.5
    hold: float = 0.5
    up: float = 1.5
    final_stand: float = 1.0
    direction: dict = field(default_factory=lambda: {"hip": 1.0, "knee": -2.0, "ankle": 1.0})

    @property
    def duration(self) -> float:
        return self.stand + self.down + self.hold + self.up + self.final_stand


@dataclass(frozen=True)
class CableParams:
    """The cable loops of the knee/ankle drives (the Sec. 3 estimator's Hooke's law): motor
    pulley radius (m), strand axial stiffness EA (N), pretension (N), free strand length per
    motor kind (m). Strand stiffness = EA / length; joint pulley radius = ratio * motor pulley."""
    motor_pulley_radius: float
    EA: float
    pretension: float
    length: dict              # kind -> m


@dataclass(frozen=True)
class PaperGains:
    """How the paper's dimensionless gains (Sec. 5: K = 2 / 1, D = 2 / 1) become SI.

    eqs. (1)-(2): joint stiffness K_k * k_unit (N*m/rad), damping D_k * d_unit (N*m*s/rad);
    eq. (22): K_l * k_unit / W_ref^2 (N/m per unit along the virtual leg) and D_l * d_unit /
    W_ref^2, W_ref = -l sin(knee_ref / 2): both laws have the same joint gains at knee_ref."""
    k_unit: float
    d_unit: float
    leg_length: float
    knee_ref: float
    knee_damping: str         # "velocity" (the paper: -D * dj_kc) or "error" (D * (dj_kt - dj_kc))
    K: float                  # default gains when the command line gives none
    D: float

    @property
    def w_ref(self) -> float:
        return -self.leg_length * math.sin(self.knee_ref / 2.0)


@dataclass(frozen=True)
class BalanceGains:
    """The torso-pitch loop through the hips (m03_ctrl/README.md, Balance): hip reference +=
    kp * e + ki * integral(e) (rad per rad, 1/s) and hip rate reference += kd * pitch rate, with
    e = IMU pitch - its value at the start; the integral clamped to +-i_limit rad."""
    kp: float
    ki: float
    kd: float
    i_limit: float


@dataclass(frozen=True)
class Config:
    path: str
    description: str
    period: float
    reply_id: int
    missing_limit: int
    safe_time: float
    temperature_encoding: str
    enter_retries: int
    enter_retry_interval: float
    exit_wait: float
    motors: tuple[MotorSpec, ...]
    encoders: dict            # name -> (can_id, joint or None)
    imu_ids: tuple[int, int] | None
    gains: dict               # task -> {kind: Gains}
    safe: dict                # kind -> Gains of the safe action (kp 0 = damping only)
    squat: SquatPlan
    cables: CableParams | None = None
    paper: PaperGains | None = None
    balance: BalanceGains | None = None

    @property
    def joints(self) -> list[str]:
        return [m.joint for m in self.motors]

    def motor(self, name: str) -> MotorSpec:
        return next(m for m in self.motors if m.name == name)


def resolve_config_path(name_or_path: str) -> Path:
    """The shipped config of that name (``m03``, ``joint_bench``, ...) when the argument is a
    bare name (no path separator, no ``.toml`` ending), whatever the working directory holds;
    otherwise the path as given (``./m03`` or ``my.toml`` for a file of one's own)."""
    s = str(name_or_path)
    is_path = os.sep in s or (os.altsep is not None and os.altsep in s) or s.endswith(".toml")
    if not is_path:
        shipped = CONFIG_DIR / f"{s}.toml"
        if shipped.is_file():
            return shipped
    return Path(s)


def load_config(name_or_path: str) -> Config:
    path = resolve_config_path(name_or_path)
    try:
        raw = tomllib.loads(path.read_text())
    except FileNotFoundError:
        shipped = ", ".join(sorted(p.stem for p in CONFIG_DIR.glob("*.toml")))
        raise ConfigError(f"config {name_or_path}: no such file (shipped configs: {shipped})") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"config {path}: cannot read: {exc}") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"config {path}: not valid TOML: {exc}") from None
    try:
        return _parse(raw, str(path))
    except ConfigError as exc:
        raise ConfigError(f"config {path}: {exc}") from None


# ---------------------------------------------------------------------------------------------

def _only(table: dict, where: str, allowed: set[str]) -> None:
    unknown = sorted(set(table) - allowed)
    if unknown:
        raise ConfigError(f"[{where}]: unknown key(s) {', '.join(unknown)}; allowed: "
                          f"{', '.join(sorted(allowed))}")


def _table(raw: dict, key: str, where: str, required: bool = True) -> dict:
    v = raw.get(key)
    if v is None:
        if required:
            raise ConfigError(f"[{where}] is missing")
        return {}
    if not isinstance(v, dict):
        raise ConfigError(f"{where} must be a table, got {type(v).__name__}")
    return v


def _num(table: dict, key: str, where: str, default=None, lo=-math.inf, hi=math.inf,
         lo_open=False) -> float:
    if key not in table:
        if default is None:
            raise ConfigError(f"{where}.{key} is missing")
        return float(default)
    v = table[key]
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise ConfigError(f"{where}.{key} must be a number, got {v!r}")
    v = float(v)
    if not math.isfinite(v) or v < lo or v > hi or (lo_open and v == lo):
        rng = f"{'(' if lo_open else '['}{lo:g}, {hi:g}]"
        raise ConfigError(f"{where}.{key} = {v!r} is outside {rng}")
    return v


def _int(table: dict, key: str, where: str, default=None, lo=0, hi=2 ** 31) -> int:
    if key not in table:
        if default is None:
            raise ConfigError(f"{where}.{key} is missing")
        return int(default)
    v = table[key]
    if isinstance(v, bool) or not isinstance(v, int):
        raise ConfigError(f"{where}.{key} must be an integer, got {v!r}")
    if not lo <= v <= hi:
        raise ConfigError(f"{where}.{key} = {v} is outside [{lo}, {hi}]")
    return v


def _str(table: dict, key: str, where: str, default=None) -> str:
    v = table.get(key, default)
    if not isinstance(v, str):
        raise ConfigError(f"{where}.{key} must be a string, got {v!r}")
    return v


def _parse(raw: dict, path: str) -> Config:
    _only(raw, "top level", {"controller", "ranges", "motors", "encoders", "imu", "gains",
                             "squat", "cables", "paper", "balance"})
    c = _table(raw, "controller", "controller")
    _only(c, "controller", {"description", "period", "reply_id", "missing_limit", "safe_time",
                            "temperature_encoding", "enter_retries", "enter_retry_interval",
                            "exit_wait", "source"})
    period = _num(c, "period", "controller", 0.005, lo=0.0, hi=1.0, lo_open=True)
    reply_id = _int(c, "reply_id", "controller", ak.MASTER_ID, 0, 0x7FF)
    temp_enc = _str(c, "temperature_encoding", "controller", "raw")
    if temp_enc not in ak.TEMPERATURE_OFFSETS:
        raise ConfigError(f"controller.temperature_encoding {temp_enc!r}: one of "
                          f"{', '.join(ak.TEMPERATURE_OFFSETS)}")

    ranges = _ranges(_table(raw, "ranges", "ranges", required=False))
    motors = _motors(_table(raw, "motors", "motors"), ranges, reply_id)
    gains, safe = _gains(_table(raw, "gains", "gains"), motors)
    encoders = _encoders(_table(raw, "encoders", "encoders", required=False), motors)
    imu = _table(raw, "imu", "imu", required=False)
    _only(imu, "imu", {"orientation_id", "accel_id", "source"})
    imu_ids = None
    if imu:
        imu_ids = (_int(imu, "orientation_id", "imu", sp.IMU_ORIENTATION_ID, 0, 0x7FF),
                   _int(imu, "accel_id", "imu", sp.IMU_ACCEL_ID, 0, 0x7FF))
        if imu_ids != (sp.IMU_ORIENTATION_ID, sp.IMU_ACCEL_ID):
            raise ConfigError(f"[imu]: the sensor codec knows the IMU frames at 0x"
                              f"{sp.IMU_ORIENTATION_ID:x}/0x{sp.IMU_ACCEL_ID:x} only")
    taken = {m.can_id: f"motor {m.name}" for m in motors}
    taken[reply_id] = "controller.reply_id"
    for name, (cid, _j) in encoders.items():
        if cid in taken:
            raise ConfigError(f"encoders.{name}.id 0x{cid:x} is already {taken[cid]}")
        taken[cid] = f"encoder {name}"
    for cid in imu_ids or ():
        if cid in taken:
            raise ConfigError(f"[imu] id 0x{cid:x} is already {taken[cid]}")
    squat = _squat(_table(raw, "squat", "squat", required=False), motors)
    cfg = Config(
        path=path, description=_str(c, "description", "controller", ""), period=period,
        reply_id=reply_id,
        missing_limit=_int(c, "missing_limit", "controller", 20, 1, 10 ** 6),
        safe_time=_num(c, "safe_time", "controller", 0.5, lo=0.0, hi=60.0),
        temperature_encoding=temp_enc,
        enter_retries=_int(c, "enter_retries", "controller", 10, 1, 1000),
        enter_retry_interval=_num(c, "enter_retry_interval", "controller", 0.02, lo=0.0, hi=10.0,
                                  lo_open=True),
        exit_wait=_num(c, "exit_wait", "controller", 0.02, lo=0.0, hi=10.0),
        motors=motors, encoders=encoders, imu_ids=imu_ids, gains=gains, safe=safe,
        squat=squat, cables=_cables(_table(raw, "cables", "cables", required=False), motors),
        paper=_paper(_table(raw, "paper", "paper", required=False)),
        balance=_balance(_table(raw, "balance", "balance", required=False)))
    from .control import JointMap                      # invertibility of the routing
    try:
        JointMap(cfg.motors)
    except ValueError as exc:
        raise ConfigError(str(exc)) from None
    return cfg


def _ranges(table: dict) -> dict[str, ak.MitRanges]:
    out = dict(ak.MIT_RANGES)
    for name, r in table.items():
        where = f"ranges.{name}"
        if not isinstance(r, dict):
            raise ConfigError(f"{where} must be a table")
        if name in ak.MIT_RANGES:
            raise ConfigError(f"{where}: {name!r} is already a known range set "
                              f"(ak_protocol.MIT_RANGES); choose another name")
        _only(r, where, {"p_max", "v_max", "kp_max", "kd_max", "t_max", "source"})
        vals = {k: _num(r, k, where, lo=0.0, lo_open=True)
                for k in ("p_max", "v_max", "kp_max", "kd_max", "t_max")}
        out[name] = ak.MitRanges(name, -vals["p_max"], vals["p_max"], -vals["v_max"],
                                 vals["v_max"], 0.0, vals["kp_max"], 0.0, vals["kd_max"],
                                 -vals["t_max"], vals["t_max"], str(r.get("source", "")))
    return out


def _motors(table: dict, ranges: dict, reply_id: int) -> tuple[MotorSpec, ...]:
    if not table:
        raise ConfigError("[motors] lists no motor")
    out, ids, joints = [], {}, {}
    for name, m in table.items():
        where = f"motors.{name}"
        if not isinstance(m, dict):
            raise ConfigError(f"{where} must be a table")
        _only(m, where, {"id", "kind", "ranges", "joint", "ratio", "sign", "offset", "coupling",
                         "source"})
        cid = _int(m, "id", where, lo=1, hi=0x7FF)
        if cid in ids:
            raise ConfigError(f"{where}.id {cid} is also motor {ids[cid]}'s")
        if cid == reply_id:
            raise ConfigError(f"{where}.id {cid} equals controller.reply_id (the replies' ID)")
        ids[cid] = name
        kind = _str(m, "kind", where)
        if kind not in KINDS:
            raise ConfigError(f"{where}.kind {kind!r}: one of {', '.join(KINDS)}")
        rname = _str(m, "ranges", where, "AK80-9")
        if rname not in ranges:
            raise ConfigError(f"{where}.ranges {rname!r} is unknown; known: "
                              f"{', '.join(sorted(ranges))} (or define [ranges.{rname}])")
        joint = _str(m, "joint", where, name)
        if joint in joints:
            raise ConfigError(f"{where}.joint {joint!r} is also driven by motor {joints[joint]}")
        joints[joint] = name
        sign = _num(m, "sign", where, 1.0)
        if sign not in (1.0, -1.0):
            raise ConfigError(f"{where}.sign must be 1 or -1, got {sign:g}")
        coupling = m.get("coupling", {})
        if not isinstance(coupling, dict):
            raise ConfigError(f"{where}.coupling must be a table {{joint = factor}}")
        out.append(MotorSpec(
            name=name, can_id=cid, kind=kind, ranges=ranges[rname], joint=joint,
            ratio=_num(m, "ratio", where, 1.0, lo=0.0, lo_open=True), sign=sign,
            offset=_num(m, "offset", where, 0.0),
            coupling=tuple((j, _num(coupling, j, f"{where}.coupling")) for j in coupling)))
    for m in out:
        for j, _c in m.coupling:
            if j not in joints:
                raise ConfigError(f"motors.{m.name}.coupling names joint {j!r}, which no motor "
                                  f"drives; joints: {', '.join(joints)}")
            if j == m.joint:
                raise ConfigError(f"motors.{m.name}.coupling names its own joint {j!r}")
    return tuple(out)


def _gains(table: dict, motors) -> tuple[dict, dict]:
    kinds = sorted({m.kind for m in motors})
    out = {}
    for task in ("hold", "squat"):
        where = f"gains.{task}"
        t = _table(table, task, where, required=(task == "hold"))
        if not t:
            continue
        _only(t, where, set(KINDS) | {"source"})
        g = {}
        for kind in kinds:
            k = _table(t, kind, f"{where}.{kind}")
            _only(k, f"{where}.{kind}", {"kp", "kd"})
            g[kind] = Gains(_num(k, "kp", f"{where}.{kind}", lo=0.0),
                            _num(k, "kd", f"{where}.{kind}", lo=0.0))
        out[task] = g
    out.setdefault("squat", out["hold"])
    safe = _table(table, "safe", "gains.safe")
    _only(safe, "gains.safe", set(KINDS) | {"source"})
    safe_g = {}
    for kind in kinds:
        k = _table(safe, kind, f"gains.safe.{kind}")
        _only(k, f"gains.safe.{kind}", {"kp", "kd"})
        safe_g[kind] = Gains(_num(k, "kp", f"gains.safe.{kind}", 0.0, lo=0.0),
                             _num(k, "kd", f"gains.safe.{kind}", lo=0.0))
    for m in motors:
        r = m.ranges
        for task, g in [*out.items(), ("safe", safe_g)]:
            if not (g[m.kind].kp <= r.kp_max and g[m.kind].kd <= r.kd_max):
                raise ConfigError(f"gains.{task}.{m.kind} (kp {g[m.kind].kp:g}, kd "
                                  f"{g[m.kind].kd:g}) exceed motor {m.name}'s {r.name} range "
                                  f"(kp <= {r.kp_max:g}, kd <= {r.kd_max:g})")
    return out, safe_g


def _encoders(table: dict, motors) -> dict:
    joints = {m.joint for m in motors}
    out = {}
    for name, e in table.items():
        where = f"encoders.{name}"
        if not isinstance(e, dict):
            raise ConfigError(f"{where} must be a table")
        _only(e, where, {"id", "joint", "source"})
        cid = _int(e, "id", where, sp.ENCODER_IDS.get(name), 0, 0x7FF)
        if cid not in sp.ENCODER_IDS.values():
            raise ConfigError(f"{where}.id 0x{cid:x} is not a joint encoder frame of the sensor "
                              f"codec (known: {', '.join(f'{k}=0x{v:x}' for k, v in sp.ENCODER_IDS.items())})")
        joint = e.get("joint")
        if joint is not None and joint not in joints:
            raise ConfigError(f"{where}.joint {joint!r} is driven by no motor; joints: "
                              f"{', '.join(sorted(joints))}")
        out[name] = (cid, joint)
    return out


def _squat(table: dict, motors) -> SquatPlan:
    _only(table, "squat", {"depth", "stand", "down", "hold", "up", "final_stand", "direction",
                           "source"})
    d = table.get("direction", {"hip": 1.0, "knee": -2.0, "ankle": 1.0})
    if not isinstance(d, dict):
        raise ConfigError("squat.direction must be a table {kind = factor}")
    _only(d, "squat.direction", set(KINDS))
    direction = {k: _num(d, k, "squat.direction", 0.0) for k in KINDS}
    return SquatPlan(
        depth=_num(table, "depth", "squat", 0.25, lo=-2.0, hi=2.0),
        stand=_num(table, "stand", "squat", 1.0, lo=0.0, hi=3600.0),
        down=_num(table, "down", "squat", 1.5, lo=0.0, hi=3600.0, lo_open=True),
        hold=_num(table, "hold", "squat", 0.5, lo=0.0, hi=3600.0),
        up=_num(table, "up", "squat", 1.5, lo=0.0, hi=3600.0, lo_open=True),
        final_stand=_num(table, "final_stand", "squat", 1.0, lo=0.0, hi=3600.0),
        direction=direction)


def _cables(table: dict, motors) -> CableParams | None:
    if not table:
        return None
    _only(table, "cables", {"motor_pulley_radius", "EA", "pretension", "length", "source"})
    length = table.get("length")
    if not isinstance(length, dict):
        raise ConfigError("cables.length must be a table {kind = m}")
    _only(length, "cables.length", {"knee", "ankle"})
    kinds = {m.kind for m in motors} & {"knee", "ankle"}
    missing = sorted(kinds - set(length))
    if missing:
        raise ConfigError(f"cables.length gives no length for {', '.join(missing)}")
    return CableParams(
        motor_pulley_radius=_num(table, "motor_pulley_radius", "cables", lo=0.0, lo_open=True),
        EA=_num(table, "EA", "cables", lo=0.0, lo_open=True),
        pretension=_num(table, "pretension", "cables", lo=0.0),
        length={k: _num(length, k, "cables.length", lo=0.0, lo_open=True) for k in length})


def _paper(table: dict) -> PaperGains | None:
    if not table:
        return None
    _only(table, "paper", {"k_unit", "d_unit", "leg_length", "knee_ref", "knee_damping", "K", "D",
                           "source"})
    damping = _str(table, "knee_damping", "paper", "velocity")
    if damping not in ("velocity", "error"):
        raise ConfigError(f"paper.knee_damping {damping!r}: one of velocity, error")
    g = PaperGains(
        k_unit=_num(table, "k_unit", "paper", lo=0.0, lo_open=True),
        d_unit=_num(table, "d_unit", "paper", lo=0.0),
        leg_length=_num(table, "leg_length", "paper", lo=0.0, lo_open=True),
        knee_ref=_num(table, "knee_ref", "paper", lo=-math.pi, hi=math.pi),
        knee_damping=damping,
        K=_num(table, "K", "paper", 2.0, lo=0.0), D=_num(table, "D", "paper", 2.0, lo=0.0))
    if abs(g.w_ref) < 1e-3:
        raise ConfigError(f"paper.knee_ref = {g.knee_ref:g} rad: W = -l sin(knee_ref/2) = "
                          f"{g.w_ref:.2e} m; a straight knee leaves the virtual leg's gain W^2 "
                          "at 0 (choose a bent reference pose)")
    return g


def _balance(table: dict) -> BalanceGains | None:
    if not table:
        return None
    _only(table, "balance", {"kp", "ki", "kd", "i_limit", "source"})
    return BalanceGains(kp=_num(table, "kp", "balance", lo=0.0, hi=2.0),
                        ki=_num(table, "ki", "balance", 0.0, lo=0.0),
                        kd=_num(table, "kd", "balance", 0.0, lo=0.0),
                        i_limit=_num(table, "i_limit", "balance", 0.2, lo=0.0))
