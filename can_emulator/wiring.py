"""Wiring files: which FMU variables carry each emulated node's commands and state.

A wiring file (TOML, format in ``can_emulator/WIRING.md``) names an FMU, the master step, start
and parameter overrides, the bus, the motor nodes, the sensor nodes and the controller command.
:func:`load_wiring` parses it and checks its schema without the FMU; :meth:`Wiring.bind` resolves
every name against fmpy's ``ModelDescription`` (value references, types, causality, units) and
returns a :class:`BoundWiring`, the plain numbers the co-simulation master runs on.

Everything on the node side is SI at the MOTOR OUTPUT SHAFT (rad, rad/s, N m, N m/rad,
N m s/rad, 0/1 for enable); each bound variable is one affine map

    fmu_value = gain * si_value + bias          si_value = (fmu_value - bias) / gain

whose gain folds in the unit conversion, the sign, a scale (gear ratio) and, for a torque carried
as a current, the torque constant. Every problem is one line of :class:`WiringError` naming the
file, the key and what is wrong, raised before anything starts.

This module knows FMUs only through fmpy's model description: it never imports ``m03_plant``
(``[fmu] model = "m03"`` runs ``m03 build-fmu`` as a subprocess).
"""
from __future__ import annotations

import difflib
import math
import os
import shlex
import shutil
import string
import subprocess
import sys
import tomllib
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np

from . import ak_protocol as ak
from . import sensor_protocol as sp

WIRINGS_DIR = Path(__file__).with_name("wirings")
"""The shipped wirings (``m03.toml``, ``joint_bench.toml``, ``example_user_fmu.toml``)."""


class WiringError(ValueError):
    """A wiring problem: ``str(e)`` is one line ``FILE: KEY: PROBLEM``."""

    def __init__(self, source: str | os.PathLike, key: str, problem: str):
        self.source, self.key, self.problem = str(source), key, problem
        super().__init__(f"{self.source}: {key}: {problem}" if key else f"{self.source}: {problem}")


# ---------------------------------------------------------------------------------------------
# Quantities and units
# ---------------------------------------------------------------------------------------------

_BASE = ("kg", "m", "s", "A", "K", "mol", "cd", "rad")
"""The FMI BaseUnit exponents, in fmpy's order."""


def _dim(**exps) -> tuple:
    return tuple(int(exps.get(b, 0)) for b in _BASE)


ANGLE, RATE = _dim(rad=1), _dim(s=-1, rad=1)
TORQUE, CURRENT = _dim(kg=1, m=2, s=-2), _dim(A=1)
STIFFNESS, DAMPING = _dim(kg=1, m=2, s=-2, rad=-1), _dim(kg=1, m=2, s=-1, rad=-1)
ONE, ACCEL = _dim(), _dim(m=1, s=-2)

_SI_NAMES = {ANGLE: "rad", RATE: "rad/s", TORQUE: "N*m", STIFFNESS: "N*m/rad",
             DAMPING: "N*m*s/rad", ONE: "1", ACCEL: "m/s2", CURRENT: "A"}

COMMAND_QUANTITIES = {
    "setpoint": {"p_des": ANGLE, "v_des": RATE, "kp": STIFFNESS, "kd": DAMPING, "tau_ff": TORQUE,
                 "enable": ONE},
    "torque": {"tau": TORQUE},
}
"""Command quantities per motor interface and their node-side (SI) dimension."""
REQUIRED_COMMANDS = {"setpoint": ("p_des", "v_des", "kp", "kd", "tau_ff"), "torque": ("tau",)}
STATE_QUANTITIES = {"q": ANGLE, "dq": RATE, "tau": TORQUE}
REQUIRED_STATES = {"setpoint": ("q", "dq", "tau"), "torque": ("q", "dq")}
IMU_QUANTITIES = {"pitch": ANGLE, "rate": RATE, "ax": ACCEL, "az": ACCEL}

SENSOR_IDS = {**{f"encoder {j}": i for j, i in sp.ENCODER_IDS.items()},
              "imu orientation": sp.IMU_ORIENTATION_ID, "imu accel": sp.IMU_ACCEL_ID}
CONTROLLER_PLACEHOLDERS = ("channel", "interface", "duration", "log", "run", "seed", "python",
                           "wiring", "wiring_dir")
"""Placeholders a ``[controller] command`` may use (``{python}`` = the master's interpreter,
``{wiring}`` = the wiring file's absolute path, ``{wiring_dir}`` = its folder)."""

CARRIED_TYPES = {"2": {"Real", "Integer", "Enumeration", "Boolean"},
                 "3": {"Float64", "Int32", "Boolean"}}
"""FMI types a bound variable may have, per FMI major version: those the master's FMU port reads
and writes (FMI 2 Real/Integer/Enumeration/Boolean; FMI 3 Float64/Int32/Boolean)."""


@dataclass(frozen=True)
class Unit:
    """A unit as FMI's BaseUnit has it: ``si = factor * value + offset``, SI exponents ``dims``."""
    name: str
    factor: float
    offset: float
    dims: tuple


def _dims_text(dims: tuple) -> str:
    if dims in _SI_NAMES:
        return _SI_NAMES[dims]
    parts = [f"{b}^{e}" if e != 1 else b for b, e in zip(_BASE, dims) if e]
    return "*".join(parts) or "1"


def _fmi_to_pint(text: str) -> str:
    """FMI/Modelica unit syntax (``m/s2``, ``N.m``, ``kg.m2``) in pint's (``m/s**2``, ``N*m``)."""
    import re
    s = re.sub(r"(?<=[A-Za-z])\.(?=[A-Za-z])", "*", text.strip())
    return re.sub(r"(?<=[A-Za-z])(-?\d+)", r"**\1", s)


_PINT_BASE = {"kilogram": "kg", "meter": "m", "second": "s", "ampere": "A", "kelvin": "K",
              "mole": "mol", "candela": "cd", "radian": "rad"}
_UREG = None


def parse_unit(text: str) -> Unit:
    """A unit string (``deg``, ``rpm``, ``N*m``, ``mA``, ``m/s2``, ...) parsed with pint into SI
    base units. ValueError if pint does not know it or it is not made of SI base units."""
    global _UREG
    if text.strip() in ("", "1"):
        return Unit(text, 1.0, 0.0, ONE)
    import pint
    if _UREG is None:
        _UREG = pint.UnitRegistry()
    try:
        q0 = _UREG.Quantity(0.0, _fmi_to_pint(text)).to_base_units()
        q1 = _UREG.Quantity(1.0, _fmi_to_pint(text)).to_base_units()
    except Exception as e:  # pint raises several error types for a bad unit string
        raise ValueError(f"unit {text!r} is not understood ({type(e).__name__}: {e})") from None
    exps = {}
    for name, exp in q1.unit_items():
        if name not in _PINT_BASE:
            raise ValueError(f"unit {text!r} reduces to {name!r}, not an SI base unit")
        if exp != int(exp):
            raise ValueError(f"unit {text!r} has a fractional exponent")
        exps[_PINT_BASE[name]] = int(exp)
    offset = float(q0.magnitude)
    return Unit(text, float(q1.magnitude) - offset, offset, _dim(**exps))


def fmu_unit(md, name: str) -> Unit | None:
    """The unit ``name`` as the FMU's ``<UnitDefinitions>`` define it (BaseUnit exponents,
    factor, offset), or None if the FMU does not define it."""
    for u in md.unitDefinitions or ():
        if u.name == name and u.baseUnit is not None:
            b = u.baseUnit
            return Unit(name, float(b.factor), float(b.offset), tuple(int(getattr(b, k)) for k in _BASE))
    return None


def declared_unit(md, variable) -> str | None:
    """The unit a variable declares: its own ``unit`` or that of its ``declaredType``."""
    if getattr(variable, "unit", None):
        return variable.unit
    t = getattr(variable, "declaredType", None)
    return getattr(t, "unit", None) if t is not None else None


def _compatible(quantity_dims: tuple, unit_dims: tuple) -> bool:
    """Same SI dimension; an FMU unit may leave the angle out (rad exponent 0), as many do."""
    return quantity_dims[:7] == unit_dims[:7] and unit_dims[7] in (quantity_dims[7], 0)


# ---------------------------------------------------------------------------------------------
# Bound result
# ---------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class VarBinding:
    """One FMU variable bound to a node quantity: ``fmu = gain * si + bias``."""
    quantity: str
    name: str
    vr: int
    type: str                    # fmpy's type name: "Real"/"Float64"/"Boolean"/"Integer"/...
    gain: float
    bias: float
    unit: str = ""               # the FMU-side unit the gain converts to ("" = none declared)
    causality: str = ""
    variability: str = ""
    min: float | None = None     # the FMU's declared bounds (FMU units)
    max: float | None = None

    def to_fmu(self, si):
        """FMU value(s) for node-side SI value(s) (floats or numpy arrays)."""
        return self.gain * si + self.bias

    def from_fmu(self, value):
        """Node-side SI value(s) for FMU value(s)."""
        return (value - self.bias) / self.gain

    def si_bounds(self) -> tuple[float, float]:
        """The FMU's [min, max] in node-side SI (-inf/inf where undeclared)."""
        lo = -math.inf if self.min is None else self.from_fmu(self.min)
        hi = math.inf if self.max is None else self.from_fmu(self.max)
        return (min(lo, hi), max(lo, hi))


@dataclass(frozen=True)
class MotorBinding:
    name: str
    can_id: int
    node_options: dict           # AkNodeConfig(**node_options) (motor_id = can_id included)
    interface: str               # "setpoint" | "torque"
    law_substep: float | None    # torque only: the MIT law's step (divides the master step)
    command: dict                # quantity -> VarBinding
    state: dict                  # quantity -> VarBinding
    law_substeps: int = 0        # torque only: MIT-law evaluations per master step

    def node_config(self):
        """The node's :class:`~can_emulator.ak_node.AkNodeConfig`."""
        from .ak_node import AkNodeConfig
        return AkNodeConfig(**self.node_options)

    @property
    def ranges(self) -> ak.MitRanges:
        return ak.mit_ranges(self.node_options.get("ranges", "AK80-9"))


@dataclass(frozen=True)
class SensorBinding:
    """An encoder (``joint`` from sensor_protocol.ENCODER_IDS, ``var`` its angle) or the IMU
    (``joint`` = "imu"; ``pitch``, ``rate``, ``ax``, ``az``); ``period``, ``phase`` in s;
    ``can_id`` the (first) frame ID it sends."""
    joint: str
    period: float
    phase: float
    can_id: int
    var: VarBinding | None = None
    pitch: VarBinding | None = None
    rate: VarBinding | None = None
    ax: VarBinding | None = None
    az: VarBinding | None = None

    @property
    def bindings(self) -> list:
        """Its VarBindings: [var] for an encoder, [pitch, rate, ax, az] for the IMU."""
        return [self.var] if self.var is not None else [self.pitch, self.rate, self.ax, self.az]


@dataclass
class BoundWiring:
    """A wiring resolved against one FMU: what the master needs, as numbers."""
    source: Path
    fmu_path: Path | None
    fmi_version: str                        # "2.0" or "3.0"
    model_identifier: str
    step: float
    stop_time: float | None
    start: list                             # [(vr, type, value)], FMU units, set before init
    bus: dict
    controller: dict                        # command (list with placeholders), cwd, env
    motors: list
    encoders: list
    imu: SensorBinding | None
    record: list                            # output names, in model-description order
    record_vars: list                       # [(name, vr, type)] of record
    warnings: list = field(default_factory=list)
    figures: list = field(default_factory=list)   # [[figure]]: file, title, ylabel, signals, derived
    faults: list = field(default_factory=list)    # [[fault]] tables (bus_faults.parse_schedule)
    log_categories: list = field(default_factory=list)   # the FMU's declared <LogCategories>
    fmu_log: list | None = None             # [fmu] log: None off; [] every category; or these

    def as_dict(self) -> dict:
        """The bound wiring as plain JSON-ready data (for a run folder): paths as strings, MIT
        ranges and thermal models as tables, every VarBinding with its vr, type, gain, bias."""
        import dataclasses

        def plain(x):
            if dataclasses.is_dataclass(x) and not isinstance(x, type):
                return {f.name: plain(getattr(x, f.name)) for f in fields(x)}
            if isinstance(x, dict):
                return {str(k): plain(v) for k, v in x.items()}
            if isinstance(x, (list, tuple)):
                return [plain(v) for v in x]
            if isinstance(x, Path):
                return str(x)
            if isinstance(x, float) and not math.isfinite(x):
                return None
            return x
        return plain(self)

    def motor(self, name: str) -> MotorBinding:
        for m in self.motors:
            if m.name == name:
                return m
        raise KeyError(name)

    def controller_command(self, **values) -> list[str]:
        """The controller command with its placeholders filled (``python``, ``wiring`` and
        ``wiring_dir`` default to this interpreter, the wiring file and its folder). KeyError
        names a placeholder without a value."""
        values.setdefault("python", sys.executable)
        values.setdefault("wiring", str(self.source))
        values.setdefault("wiring_dir", str(Path(self.source).parent))
        return [part.format(**{k: str(v) for k, v in values.items()})
                for part in self.controller["command"]]


def affine_vectors(bindings) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(value references, gains, biases) of a list of VarBindings as numpy arrays, for converting
    whole vectors at once: ``fmu = gains * si + biases``."""
    b = list(bindings)
    return (np.array([x.vr for x in b], dtype=np.uint32), np.array([x.gain for x in b], float),
            np.array([x.bias for x in b], float))


# ---------------------------------------------------------------------------------------------
# Parsed (unbound) wiring
# ---------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class VarSpec:
    """A variable as the wiring names it (before the FMU is known)."""
    key: str                     # where it is in the file, for messages
    var: str
    unit: str | None = None
    scale: float = 1.0
    offset: float = 0.0          # added in the FMU variable's unit
    sign: int = 1
    torque_constant: float | None = None   # N m per A of the FMU variable (after scale)


@dataclass(frozen=True)
class MotorSpec:
    key: str
    name: str
    can_id: int
    node_options: dict
    interface: str
    law_substep: float | None
    command: dict
    state: dict


@dataclass(frozen=True)
class SensorSpec:
    key: str
    joint: str
    vars: dict                   # quantity -> VarSpec ("angle" for an encoder)
    period: float
    phase: float


_TOP_KEYS = ("fmu", "bus", "motor", "encoder", "imu", "controller", "record", "figure", "fault")
_FMU_KEYS = ("path", "model", "fmi", "step", "stop_time", "start", "log")
_BUS_KEYS = ("channel", "bitrate", "clock", "tx_queue_len", "seed", "faults", "tx_latency")
_MOTOR_KEYS = ("name", "can_id", "interface", "law_substep", "command", "state")
_VAR_KEYS = ("var", "unit", "scale", "offset", "sign", "torque_constant")
_ENCODER_KEYS = ("joint", "var", "unit", "scale", "offset", "sign", "period", "phase")
_IMU_KEYS = ("pitch", "rate", "ax", "az", "period", "phase")
_CONTROLLER_KEYS = ("command", "cwd", "env")
_RECORD_KEYS = ("outputs",)
_FIGURE_KEYS = ("file", "title", "ylabel", "signals", "derived")
_DERIVED_KEYS = ("a", "b", "scale")


def _node_option_names() -> tuple[str, ...]:
    from .ak_node import AkNodeConfig
    return tuple(f.name for f in fields(AkNodeConfig) if f.name != "motor_id")


def table_array(d: dict, key: str, err) -> list:
    """``d[key]`` as a TOML array of tables (``[[key]]``; absent: empty); ``err(key, message)``
    makes the exception for anything else (the wiring's and the sweep spec's parsers)."""
    v = d.get(key, [])
    if isinstance(v, dict):
        raise err(key, f"must be an array of tables: write [[{key}]], not [{key}]")
    if not isinstance(v, list) or not all(isinstance(x, dict) for x in v):
        raise err(key, f"must be an array of tables [[{key}]]")
    return v


def _suggest(name: str, candidates) -> str:
    close = difflib.get_close_matches(name, list(candidates), n=3, cutoff=0.6)
    return f"; did you mean {' or '.join(repr(c) for c in close)}?" if close else ""


@dataclass
class Wiring:
    """A parsed wiring file. :meth:`fmu_path` finds or builds the FMU, :meth:`bind` resolves it."""
    source: Path
    data: dict                   # the TOML as read
    fmu_file: Path | None        # [fmu] path, resolved against the wiring's folder
    model: str | None            # [fmu] model
    fmi: int | None              # [fmu] fmi (2 or 3)
    step: float
    stop_time: float | None
    start: dict                  # name -> (value, unit or None)
    bus: dict
    motors: list
    encoders: list
    imu: SensorSpec | None
    controller: dict
    record: list | None
    figures: list = field(default_factory=list)   # [[figure]] tables (see WIRING.md)
    faults: list = field(default_factory=list)    # [[fault]] tables, checked (see WIRING.md)
    fmu_log: bool | list = False  # [fmu] log: false, true (every category) or category names

    def _err(self, key: str, problem: str) -> WiringError:
        return WiringError(self.source, key, problem)

    # -- the FMU ---------------------------------------------------------------------------
    def fmu_path(self, build_dir: str | os.PathLike | None = None) -> Path:
        """The FMU file: ``[fmu] path`` (must exist), or ``[fmu] model`` built with
        ``m03 build-fmu --model NAME --fmi V --out DIR`` (a subprocess; it skips an up-to-date
        FMU) into ``build_dir`` (default ``$M03_FMU_DIR``, else ``build/fmu`` in the current
        directory)."""
        if self.fmu_file is not None:
            if not self.fmu_file.is_file():
                raise self._err("fmu.path", f"FMU file not found: {self.fmu_file}")
            return self.fmu_file
        out = Path(build_dir if build_dir is not None else os.environ.get("M03_FMU_DIR", "build/fmu"))
        fmi = self.fmi or 3
        m03 = Path(sys.executable).with_name("m03")
        exe = [str(m03)] if m03.is_file() else ([shutil.which("m03")] if shutil.which("m03") else None)
        if exe is None:
            exe = [sys.executable, "-m", "m03_plant.cli"]
        cmd = [*exe, "build-fmu", "--model", self.model, "--fmi", str(fmi), "--out", str(out)]
        try:
            r = subprocess.run(cmd, capture_output=True, text=True)
        except OSError as e:
            raise self._err("fmu.model", f"cannot run {shlex.join(cmd)}: {e}") from None
        if r.returncode != 0:
            tail = (r.stderr or r.stdout).strip().splitlines()
            raise self._err("fmu.model", f"building model {self.model!r} failed ({shlex.join(cmd)} "
                                         f"exit {r.returncode}): {tail[-1] if tail else 'no output'}")
        path = out / f"{self.model}_fmi{fmi}.fmu"
        if not path.is_file():
            raise self._err("fmu.model", f"{shlex.join(cmd)} did not produce {path}")
        return path

    # -- binding ---------------------------------------------------------------------------
    def bind(self, model_description=None, fmu_path: str | os.PathLike | None = None) -> BoundWiring:
        """Resolve every name against an fmpy ``ModelDescription`` (or read it from ``fmu_path``,
        or from :meth:`fmu_path` when neither is given)."""
        from fmpy import read_model_description
        if model_description is None:
            fmu_path = Path(fmu_path) if fmu_path is not None else self.fmu_path()
            try:
                model_description = read_model_description(str(fmu_path))
            except Exception as e:
                raise self._err("fmu", f"cannot read the model description of {fmu_path}: {e}") from None
        elif isinstance(model_description, (str, os.PathLike)):
            fmu_path = Path(model_description)
            try:
                model_description = read_model_description(str(fmu_path))
            except Exception as e:
                raise self._err("fmu", f"cannot read the model description of {fmu_path}: {e}") from None
        return _Binder(self, model_description, fmu_path).bind()


def load_wiring(path: str | os.PathLike) -> Wiring:
    """Parse a wiring file and check its schema (no FMU needed). Raises :class:`WiringError`."""
    source = Path(path).resolve() if Path(path).exists() else Path(path)
    if not source.is_file():
        raise WiringError(path, "", "wiring file not found")
    try:
        data = tomllib.loads(source.read_text(encoding="utf-8"))
    except tomllib.TOMLDecodeError as e:
        raise WiringError(source, "", f"not valid TOML: {e}") from None
    except (OSError, UnicodeDecodeError) as e:
        raise WiringError(source, "", f"cannot read: {e}") from None
    return _Parser(source, data).parse()


def log_request(value) -> bool | list[str]:
    """``[fmu] log`` (or ``m03 cosim --fmu-log``) checked without the FMU: false, true, or a
    non-empty list of distinct category names. ValueError says what is wrong."""
    if isinstance(value, bool):
        return value
    if not isinstance(value, list) or not value or \
            not all(isinstance(c, str) and c.strip() for c in value):
        raise ValueError(f"true, false or a non-empty list of log category names, got {value!r}")
    twice = sorted({c for c in value if value.count(c) > 1})
    if twice:
        raise ValueError(f"log category {twice[0]!r} is named twice")
    return list(value)


def log_categories(request: bool | list[str], declared: list[str], fmu_name: str) -> list | None:
    """What the master asks of the FMU for a checked :func:`log_request`: None (logging off),
    [] (every category: FMI's nCategories = 0, also for an FMU that declares none) or the
    categories named, each one the FMU declares in its <LogCategories> (ValueError names the
    first that is not, and lists the declared ones)."""
    if request is False:
        return None
    if request is True:
        return []
    if not declared:
        raise ValueError(f"{fmu_name} declares no log categories (no <LogCategories>), so none "
                         f"can be named: give log = true (all its messages) or false")
    for c in request:
        if c not in declared:
            raise ValueError(f"{fmu_name} declares no log category {c!r}{_suggest(c, declared)} "
                             f"(it declares: {', '.join(declared)})")
    return list(request)


# ---------------------------------------------------------------------------------------------
# Parsing (schema)
# ---------------------------------------------------------------------------------------------

class _Parser:
    def __init__(self, source: Path, data: dict):
        self.source, self.data = source, data

    def err(self, key, problem):
        return WiringError(self.source, key, problem)

    def keys(self, table: dict, allowed, where: str, extra=()):
        if not isinstance(table, dict):
            raise self.err(where, f"must be a table, got {type(table).__name__}")
        valid = tuple(allowed) + tuple(extra)
        for k in table:
            if k not in valid:
                raise self.err(f"{where}.{k}" if where else k,
                               f"unknown key{_suggest(k, valid)} (valid: {', '.join(valid)})")

    def number(self, table, key, where, default=None, positive=False, nonneg=False, required=False):
        if key not in table:
            if required:
                raise self.err(f"{where}.{key}", "missing (required)")
            return default
        v = table[key]
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise self.err(f"{where}.{key}", f"must be a finite number, got {v!r}")
        if positive and v <= 0:
            raise self.err(f"{where}.{key}", f"must be > 0, got {v!r}")
        if nonneg and v < 0:
            raise self.err(f"{where}.{key}", f"must be >= 0, got {v!r}")
        return float(v)

    def text(self, table, key, where, required=False, default=None):
        if key not in table:
            if required:
                raise self.err(f"{where}.{key}", "missing (required)")
            return default
        v = table[key]
        if not isinstance(v, str) or not v:
            raise self.err(f"{where}.{key}", f"must be a non-empty string, got {v!r}")
        return v

    def parse(self) -> Wiring:
        d = self.data
        self.keys(d, _TOP_KEYS, "")
        if "fmu" not in d:
            raise self.err("fmu", "missing section [fmu]")
        fmu = d["fmu"]
        self.keys(fmu, _FMU_KEYS, "fmu")
        path, model = self.text(fmu, "path", "fmu"), self.text(fmu, "model", "fmu")
        if (path is None) == (model is None):
            raise self.err("fmu", "give exactly one of path = \"FILE.fmu\" or model = \"NAME\"")
        fmi = fmu.get("fmi")
        if fmi is not None and (isinstance(fmi, bool) or fmi not in (2, 3)):
            raise self.err("fmu.fmi", f"must be 2 or 3, got {fmi!r}")
        if model is not None and not all(c.isalnum() or c == "_" for c in model):
            raise self.err("fmu.model", f"model name {model!r}: letters, digits and _ only")
        step = self.number(fmu, "step", "fmu", positive=True, required=True)
        stop = self.number(fmu, "stop_time", "fmu", positive=True)
        start = self.start(fmu.get("start", {}))
        try:
            fmu_log = log_request(fmu.get("log", False))
        except ValueError as e:
            raise self.err("fmu.log", str(e)) from None
        file = None
        if path is not None:
            file = Path(path) if Path(path).is_absolute() else (self.source.parent / path).resolve()
        motors = [self.motor(m, i, step) for i, m in enumerate(self.array(d, "motor"))]
        self.check_ids(motors)
        encoders = [self.encoder(e, i) for i, e in enumerate(self.array(d, "encoder"))]
        joints = [e.joint for e in encoders]
        for j in joints:
            if joints.count(j) > 1:
                raise self.err("encoder", f"joint {j!r} has more than one encoder")
        imu = self.imu(d["imu"]) if "imu" in d else None
        record = None
        if "record" in d:
            self.keys(d["record"], _RECORD_KEYS, "record")
            outs = d["record"].get("outputs")
            if not isinstance(outs, list) or not all(isinstance(o, str) and o for o in outs):
                raise self.err("record.outputs", "must be a list of FMU variable names")
            record = list(outs)
        return Wiring(self.source, d, file, model, fmi, step, stop, start,
                      self.bus(d.get("bus", {})), motors, encoders, imu,
                      self.controller(d.get("controller")), record,
                      self.figures(d), self.faults(d, motors), fmu_log)

    def faults(self, d, motors) -> list:
        """[[fault]]: the schedule's schema (bus_faults.parse_schedule); motor names known."""
        from .bus_faults import EVENT_KEYS, parse_schedule
        tables = self.array(d, "fault")
        for i, t in enumerate(tables):
            self.keys(t, EVENT_KEYS, f"fault[{i}]")
        try:
            parse_schedule(tables)
        except ValueError as exc:
            raise self.err("", str(exc)) from None      # (names fault[i].key itself)
        names = [m.name for m in motors]
        for i, e in enumerate(tables):
            if "motor" in e and e["motor"] not in names:
                raise self.err(f"fault[{i}].motor", f"no motor {e['motor']!r} (motors: "
                                                    f"{', '.join(names) or 'none'})")
        return [dict(t) for t in tables]

    def figures(self, d) -> list:
        figs = [self.figure(f, i) for i, f in enumerate(self.array(d, "figure"))]
        names = [f["file"] for f in figs]
        for i, n in enumerate(names):
            if n in names[:i]:
                raise self.err(f"figure[{i}].file", f"{n!r} is written by figure[{names.index(n)}] too")
        return figs

    def figure(self, f, i) -> dict:
        where = f"figure[{i}]"
        self.keys(f, _FIGURE_KEYS, where)
        name = self.text(f, "file", where, required=True)
        if not name.endswith(".png") or name != Path(name).name or name.startswith("."):
            raise self.err(f"{where}.file", f"{name!r}: a plain file name ending .png (it is "
                           f"written into the run folder)")
        for k in ("title", "ylabel"):
            if k in f and not isinstance(f[k], str):
                raise self.err(f"{where}.{k}", f"must be a string, got {f[k]!r}")
        signals = f.get("signals", [])
        if not isinstance(signals, list) or not all(isinstance(x, str) and x for x in signals):
            raise self.err(f"{where}.signals", "must be a list of signal names or patterns")
        derived = f.get("derived", {})
        if not isinstance(derived, dict):
            raise self.err(f"{where}.derived", "must be a table name = { a =, b =, scale = }")
        out = {}
        for dname, dspec in derived.items():
            dw = f"{where}.derived.{dname}"
            self.keys(dspec, _DERIVED_KEYS, dw)
            out[dname] = {"a": self.text(dspec, "a", dw, required=True),
                          "b": self.text(dspec, "b", dw, required=True),
                          "scale": self.number(dspec, "scale", dw, 1.0)}
        if not signals and not out:
            raise self.err(where, "needs signals = [...] or derived")
        return {"file": name, "title": f.get("title", name), "ylabel": f.get("ylabel", ""),
                "signals": list(signals), "derived": out}

    def array(self, d, key) -> list:
        return table_array(d, key, self.err)

    def start(self, table) -> dict:
        self.keys(table, (), "fmu.start", extra=tuple(table) if isinstance(table, dict) else ())
        out = {}
        for name, v in table.items():
            where = f"fmu.start.{name}"
            unit = None
            if isinstance(v, dict):
                self.keys(v, ("value", "unit"), where)
                if "value" not in v:
                    raise self.err(where, "a table needs value = ...")
                unit = self.text(v, "unit", where)
                v = v["value"]
            if isinstance(v, float) and not math.isfinite(v):
                raise self.err(where, f"must be a finite number, got {v!r}")
            if not isinstance(v, (bool, int, float, str)):
                raise self.err(where, f"must be a number, boolean or string, got {v!r}")
            if unit is not None and (isinstance(v, (bool, str))):
                raise self.err(where, "a unit needs a numeric value")
            out[name] = (v, unit)
        return out

    def bus(self, table) -> dict:
        self.keys(table, _BUS_KEYS, "bus")
        bus = {"channel": None, "bitrate": 1_000_000, "clock": "lockstep", "tx_queue_len": None,
               "seed": 0, "faults": {}, "tx_latency": 0.0}
        bus.update(table)
        if not isinstance(bus["faults"], dict):
            raise self.err("bus.faults", f"must be a table of faults, got {bus['faults']!r}")
        from .bus_faults import Faults
        self.keys(bus["faults"], [f.name for f in fields(Faults)], "bus.faults", extra=("seed",))
        check = {k: v for k, v in bus.items() if v is not None}
        check.setdefault("channel", "wiring-check")
        from .bus_server import BusConfig
        try:
            cfg = BusConfig(**check)
        except (ValueError, TypeError) as e:
            raise self.err("bus", str(e)) from None
        if bus["tx_queue_len"] is None:
            bus["tx_queue_len"] = cfg.tx_queue_len
        if isinstance(bus["seed"], bool) or not isinstance(bus["seed"], int):
            raise self.err("bus.seed", f"must be an integer, got {bus['seed']!r}")
        return bus

    def controller(self, table) -> dict:
        if table is None:
            return {"command": None, "cwd": None, "env": {}}
        self.keys(table, _CONTROLLER_KEYS, "controller")
        cmd = table.get("command")
        if isinstance(cmd, str):
            cmd = shlex.split(cmd)
        if not isinstance(cmd, list) or not cmd or not all(isinstance(c, str) for c in cmd):
            raise self.err("controller.command", "must be a non-empty list of strings")
        for part in cmd:
            try:
                names = [f for _, f, _, _ in string.Formatter().parse(part) if f is not None]
            except ValueError as e:
                raise self.err("controller.command", f"{part!r}: {e}") from None
            for n in names:
                if n not in CONTROLLER_PLACEHOLDERS:
                    raise self.err("controller.command", f"unknown placeholder {{{n}}} in {part!r}"
                                   f"{_suggest(n, CONTROLLER_PLACEHOLDERS)} (valid: "
                                   f"{', '.join('{' + p + '}' for p in CONTROLLER_PLACEHOLDERS)})")
        cwd = self.text(table, "cwd", "controller")
        if cwd is not None:
            cwd = str(Path(cwd) if Path(cwd).is_absolute() else (self.source.parent / cwd).resolve())
        env = table.get("env", {})
        if not isinstance(env, dict) or not all(isinstance(v, str) for v in env.values()):
            raise self.err("controller.env", "must be a table of strings")
        return {"command": list(cmd), "cwd": cwd, "env": dict(env)}

    def var(self, v, where, dims) -> VarSpec:
        if isinstance(v, str):
            if not v:
                raise self.err(where, "empty variable name")
            return VarSpec(where, v)
        if not isinstance(v, dict):
            raise self.err(where, f"must be \"VAR\" or {{var = ..., unit = ...}}, got {v!r}")
        self.keys(v, _VAR_KEYS, where)
        name = self.text(v, "var", where, required=True)
        unit = v.get("unit")
        if unit is not None and not isinstance(unit, str):
            raise self.err(f"{where}.unit", f"must be a string, got {unit!r}")
        scale = self.number(v, "scale", where, 1.0)
        if scale == 0:
            raise self.err(f"{where}.scale", "must not be 0")
        offset = self.number(v, "offset", where, 0.0)
        sign = v.get("sign", 1)
        if sign not in (1, -1) or isinstance(sign, bool):
            raise self.err(f"{where}.sign", f"must be 1 or -1, got {sign!r}")
        kt = self.number(v, "torque_constant", where, positive=True)
        if kt is not None and dims != TORQUE:
            raise self.err(f"{where}.torque_constant", "only a torque can be carried as a current")
        return VarSpec(where, name, unit, scale, offset, int(sign), kt)

    def motor(self, m, i, step) -> MotorSpec:
        where = f"motor[{i}]"
        if isinstance(m.get("name"), str) and m["name"]:
            where = f"motor[{m['name']}]"
        options = _node_option_names()
        self.keys(m, _MOTOR_KEYS, where, extra=options)
        name = self.text(m, "name", where, required=True)
        can_id = m.get("can_id")
        if isinstance(can_id, bool) or not isinstance(can_id, int):
            raise self.err(f"{where}.can_id", f"must be an integer, got {can_id!r}")
        sensors = {v: k for k, v in SENSOR_IDS.items()}
        if can_id in sensors:
            raise self.err(f"{where}.can_id", f"CAN ID 0x{can_id:X} is the {sensors[can_id]} sensor "
                           f"frame's ID")
        if not 1 <= can_id <= 0xFF:   # (AkNodeConfig's motor_id rule, named by the wiring's key)
            raise self.err(f"{where}.can_id", f"{can_id} (0x{can_id:X}) not in 1..255: the AK80-9's "
                           f"CAN ID is one byte (0 is the reply ID)")
        interface = m.get("interface", "setpoint")
        if interface not in COMMAND_QUANTITIES:
            raise self.err(f"{where}.interface", f"{interface!r}: one of {', '.join(COMMAND_QUANTITIES)}")
        law = self.number(m, "law_substep", where, positive=True)
        if law is not None:
            if interface != "torque":
                raise self.err(f"{where}.law_substep", "only a torque-interface motor evaluates the MIT law")
            n = round(step / law)
            if n < 1 or abs(n * law - step) > 1e-9 * step:
                raise self.err(f"{where}.law_substep", f"{law!r} s does not divide the master step {step!r} s")
        elif interface == "torque":
            law = step
        node = {k: v for k, v in m.items() if k in options}
        node = self.node_options(node, can_id, where)
        command = self.quantities(m.get("command"), f"{where}.command", COMMAND_QUANTITIES[interface],
                                  REQUIRED_COMMANDS[interface], interface)
        state = self.quantities(m.get("state"), f"{where}.state", STATE_QUANTITIES,
                                REQUIRED_STATES[interface], interface)
        return MotorSpec(where, name, can_id, node, interface, law, command, state)

    def node_options(self, node: dict, can_id: int, where: str) -> dict:
        from .ak_node import AkNodeConfig, ThermalModel
        node = dict(node)
        if "ranges" in node:
            node["ranges"] = self.ranges(node["ranges"], f"{where}.ranges")
        if "thermal" in node:
            t = node["thermal"]
            self.keys(t, [f.name for f in fields(ThermalModel)], f"{where}.thermal")
            try:
                node["thermal"] = ThermalModel(**t)
            except (TypeError, ValueError) as e:
                raise self.err(f"{where}.thermal", str(e)) from None
        node["motor_id"] = can_id
        try:
            AkNodeConfig(**node)
        except (TypeError, ValueError) as e:
            raise self.err(where, str(e)) from None
        return node

    def ranges(self, r, where):
        if isinstance(r, str):
            try:
                return ak.mit_ranges(r).name
            except ValueError as e:
                raise self.err(where, str(e)) from None
        if not isinstance(r, dict):
            raise self.err(where, f"must be a range-set name or a table, got {r!r}")
        names = [f.name for f in fields(ak.MitRanges)]
        self.keys(r, ["base"] + names, where)
        base_name = r.get("base", "AK80-9")
        try:
            base = ak.mit_ranges(base_name)
        except ValueError as e:
            raise self.err(f"{where}.base", str(e)) from None
        values = {f: getattr(base, f) for f in names}
        values["name"] = r.get("name", f"{base.name}+wiring")
        values["source"] = r.get("source", f"wiring {self.source.name}")
        for k in names:
            if k in r and k not in ("name", "source"):
                values[k] = self.number(r, k, where)
        for lo, hi in (("p_min", "p_max"), ("v_min", "v_max"), ("kp_min", "kp_max"),
                       ("kd_min", "kd_max"), ("t_min", "t_max")):
            if not values[lo] < values[hi]:
                raise self.err(where, f"{lo} {values[lo]} must be below {hi} {values[hi]}")
        return ak.MitRanges(**values)

    def quantities(self, table, where, allowed: dict, required, interface) -> dict:
        if table is None:
            raise self.err(where, f"missing; {interface} needs {', '.join(required)}")
        if not isinstance(table, dict):
            raise self.err(where, "must be a table quantity = \"VAR\"")
        for k in table:
            if k not in allowed:
                raise self.err(f"{where}.{k}", f"not a quantity of the {interface} interface"
                               f"{_suggest(k, allowed)} (valid: {', '.join(allowed)})")
        for k in required:
            if k not in table:
                raise self.err(f"{where}.{k}", f"missing: the {interface} interface needs "
                               f"{', '.join(required)}")
        return {k: self.var(v, f"{where}.{k}", allowed[k]) for k, v in table.items()}

    def check_ids(self, motors):
        names, ids = {}, {}
        sensors = {v: k for k, v in SENSOR_IDS.items()}
        replies = {m.node_options.get("reply_id", ak.MASTER_ID): m for m in motors}
        for m in motors:
            if m.name in names:
                raise self.err(f"{m.key}.name", f"duplicate motor name {m.name!r}")
            if m.can_id in ids:
                raise self.err(f"{m.key}.can_id", f"duplicate CAN ID 0x{m.can_id:X} "
                               f"(also {ids[m.can_id]})")
            if m.can_id in replies:
                raise self.err(f"{m.key}.can_id", f"CAN ID 0x{m.can_id:X} is the reply ID of "
                               f"{replies[m.can_id].key}")
            names[m.name], ids[m.can_id] = m.key, m.key
            rid = m.node_options.get("reply_id", ak.MASTER_ID)
            if rid in sensors:
                raise self.err(f"{m.key}.reply_id", f"0x{rid:X} is the {sensors[rid]} sensor frame's ID")

    def sensor_timing(self, t, where):
        period = self.number(t, "period", where, 0.002, positive=True)
        phase = self.number(t, "phase", where, 0.0, nonneg=True)
        return period, phase

    def encoder(self, e, i) -> SensorSpec:
        where = f"encoder[{e.get('joint', i)}]"
        self.keys(e, _ENCODER_KEYS, where)
        joint = self.text(e, "joint", where, required=True)
        if joint not in sp.ENCODER_IDS:
            raise self.err(f"{where}.joint", f"unknown joint {joint!r}{_suggest(joint, sp.ENCODER_IDS)}"
                           f" (valid: {', '.join(sp.ENCODER_IDS)})")
        if "var" not in e:
            raise self.err(f"{where}.var", "missing (required)")
        spec = {k: e[k] for k in _VAR_KEYS if k in e}
        if isinstance(e["var"], dict):
            raise self.err(f"{where}.var", "give the name; unit, scale, offset, sign sit beside it")
        period, phase = self.sensor_timing(e, where)
        return SensorSpec(where, joint, {"angle": self.var(spec, where, ANGLE)}, period, phase)

    def imu(self, t) -> SensorSpec:
        where = "imu"
        self.keys(t, _IMU_KEYS, where)
        for q in IMU_QUANTITIES:
            if q not in t:
                raise self.err(f"imu.{q}", f"missing: the IMU sends {', '.join(IMU_QUANTITIES)}")
        period, phase = self.sensor_timing(t, where)
        return SensorSpec(where, "imu", {q: self.var(t[q], f"imu.{q}", IMU_QUANTITIES[q])
                                         for q in IMU_QUANTITIES}, period, phase)


# ---------------------------------------------------------------------------------------------
# Binding (against the model description)
# ---------------------------------------------------------------------------------------------

_COMMAND_CAUSALITY = ("input",)
_STATE_CAUSALITY = ("output", "local")
_RECORD_CAUSALITY = ("output", "calculatedParameter", "local")


class _Binder:
    def __init__(self, w: Wiring, md, fmu_path):
        self.w, self.md, self.fmu_path = w, md, Path(fmu_path) if fmu_path else None
        self.vars = {v.name: v for v in md.modelVariables}
        self.written: dict[int, str] = {}   # vr -> key of the command that writes it
        self.warnings: list[str] = []

    def err(self, key, problem):
        return WiringError(self.w.source, key, problem)

    def bind(self) -> BoundWiring:
        md, w = self.md, self.w
        version = str(md.fmiVersion)
        if md.coSimulation is None:
            raise self.err("fmu", f"{self.fmu_name()} has no Co-Simulation interface (FMI "
                                  f"{version}, Model Exchange only)")
        if w.fmi is not None and not version.startswith(f"{w.fmi}."):
            raise self.err("fmu.fmi", f"the wiring asks for FMI {w.fmi} but {self.fmu_name()} is "
                                      f"FMI {version}")
        if self.fmu_path is not None:
            self.check_platform()
        stop = w.stop_time      # None: the master's --duration decides
        de = md.defaultExperiment
        if de is not None and de.stepSize:
            ratio = w.step / float(de.stepSize)
            if abs(ratio - round(ratio)) > 1e-9 * max(1.0, ratio) or round(ratio) < 1:
                self.warnings.append(f"fmu.step: {w.step:g} s is not a multiple of the FMU's "
                                     f"default experiment step {float(de.stepSize):g} s")
        start = [self.start_value(n, v, u) for n, (v, u) in w.start.items()]
        motors = [self.motor(m) for m in w.motors]
        encoders = [self.sensor(e, sp.ENCODER_IDS[e.joint]) for e in w.encoders]
        imu = self.sensor(w.imu, None) if w.imu is not None else None
        record = self.record()
        read = [v.name for m in motors for v in m.state.values()] + \
            [v.name for e in encoders + ([imu] if imu else []) for v in e.bindings]
        written = [v.name for m in motors for v in m.command.values()]
        self.check_figures(list(dict.fromkeys([*record, *read, *written])))
        declared = [c.name for c in md.logCategories]
        try:
            fmu_log = log_categories(w.fmu_log, declared, self.fmu_name())
        except ValueError as e:
            raise self.err("fmu.log", str(e)) from None
        return BoundWiring(
            source=w.source, fmu_path=self.fmu_path, fmi_version=version,
            model_identifier=md.coSimulation.modelIdentifier, step=w.step, stop_time=stop,
            start=start, bus=dict(w.bus), controller=dict(w.controller), motors=motors,
            encoders=encoders, imu=imu, record=record,
            record_vars=[(n, self.vars[n].valueReference, self.vars[n].type) for n in record],
            warnings=self.warnings, figures=[dict(f) for f in w.figures],
            faults=[dict(f) for f in w.faults], log_categories=declared, fmu_log=fmu_log)

    def check_platform(self):
        """The FMU file carries a binary for this machine (else fmpy fails only at
        instantiation, after the run has started)."""
        import fmpy
        platforms = fmpy.supported_platforms(str(self.fmu_path))
        if fmpy.platform in platforms:
            return
        binaries = [p for p in platforms if p != "c-code"]
        raise self.err("fmu", f"{self.fmu_name()} has no binary for this platform ({fmpy.platform}"
                              f"); it has: {', '.join(binaries) or 'no binary'}" +
                       ("; its C sources must be compiled for this platform first (e.g. "
                        "fmpy.build.build_platform_binary)" if "c-code" in platforms else ""))

    def fmu_name(self):
        return self.fmu_path.name if self.fmu_path else f"FMU {self.md.modelName!r}"

    def lookup(self, key, name):
        v = self.vars.get(name)
        if v is None:
            raise self.err(key, f"unknown FMU variable {name!r}{_suggest(name, self.vars)}")
        return v

    def unit_of(self, key, text) -> Unit:
        u = fmu_unit(self.md, text)
        if u is not None:
            return u
        try:
            return parse_unit(text)
        except ValueError as e:
            raise self.err(key, str(e)) from None

    def conversion(self, spec: VarSpec, v, dims) -> tuple[float, float, str]:
        """(gain, bias, unit) of ``fmu = gain * si + bias`` for a VarSpec bound to variable v."""
        declared = declared_unit(self.md, v)
        unit_text = spec.unit if spec.unit is not None else declared
        if spec.unit is not None and declared:
            given, fmu_u = self.unit_of(spec.key, spec.unit), self.unit_of(spec.key, declared)
            if (given.dims != fmu_u.dims or not math.isclose(given.factor, fmu_u.factor, rel_tol=1e-12)
                    or not math.isclose(given.offset, fmu_u.offset, abs_tol=1e-12)):
                raise self.err(f"{spec.key}.unit", f"the wiring says {spec.var!r} is in "
                               f"{spec.unit!r} but the FMU declares {declared!r}")
        unit = self.unit_of(spec.key, unit_text) if unit_text else Unit("", 1.0, 0.0, dims)
        as_current = spec.torque_constant is not None
        if as_current:
            if unit.dims != CURRENT:
                raise self.err(f"{spec.key}.torque_constant", f"{spec.var!r} is in "
                               f"{unit.name or 'no unit'} ({_dims_text(unit.dims)}), not a current")
        elif not _compatible(dims, unit.dims):
            hint = " (give torque_constant = N*m per A)" if dims == TORQUE and unit.dims == CURRENT else ""
            raise self.err(spec.key, f"cannot convert {_SI_NAMES.get(dims)} to {spec.var!r}'s unit "
                           f"{unit.name!r} ({_dims_text(unit.dims)}){hint}")
        # fmu = (sign*scale*si / kt - unit.offset) / unit.factor + offset
        kt = spec.torque_constant or 1.0
        gain = spec.sign * spec.scale / kt / unit.factor
        bias = spec.offset - unit.offset / unit.factor
        if not (math.isfinite(gain) and gain != 0 and math.isfinite(bias)):
            raise self.err(spec.key, f"conversion gives gain {gain!r}, bias {bias!r}")
        return gain, bias, unit.name

    def binding(self, spec: VarSpec, quantity: str, dims, role: str) -> VarBinding:
        v = self.lookup(spec.key, spec.var)
        carried = CARRIED_TYPES[str(self.md.fmiVersion)[0]]
        if v.type not in carried:
            raise self.err(spec.key, f"{spec.var!r} is a {v.type}: a bound variable must be one of "
                           f"{', '.join(sorted(carried))}")
        if getattr(v, "dimensions", None):
            raise self.err(spec.key, f"{spec.var!r} is an array (shape {tuple(v.shape)}): bind a scalar")
        if role == "command":
            tunable = v.causality == "parameter" and v.variability == "tunable"
            if v.causality not in _COMMAND_CAUSALITY and not tunable:
                raise self.err(spec.key, f"{spec.var!r} has causality {v.causality!r} (variability "
                               f"{v.variability!r}): a command must be an input or a tunable parameter")
            if v.valueReference in self.written:
                raise self.err(spec.key, f"{spec.var!r} is already written by "
                               f"{self.written[v.valueReference]}")
            self.written[v.valueReference] = spec.key
        elif v.causality not in _STATE_CAUSALITY:
            raise self.err(spec.key, f"{spec.var!r} has causality {v.causality!r}: a state or "
                           f"sensor reading must be an output or a local")
        gain, bias, unit = self.conversion(spec, v, dims)
        if v.type == "Boolean":
            if quantity != "enable":
                raise self.err(spec.key, f"{spec.var!r} is a Boolean; only enable can be one")
            if gain != 1.0 or bias != 0.0:
                raise self.err(spec.key, f"Boolean {spec.var!r} bound with gain {gain:g}, bias "
                               f"{bias:g}: a Boolean takes only 0/1 (gain 1, no offset)")
        return VarBinding(quantity, spec.var, int(v.valueReference), v.type, gain, bias, unit,
                          v.causality, v.variability, _float(v.min), _float(v.max))

    def motor(self, m: MotorSpec) -> MotorBinding:
        command = {q: self.binding(s, q, COMMAND_QUANTITIES[m.interface][q], "command")
                   for q, s in m.command.items()}
        state = {q: self.binding(s, q, STATE_QUANTITIES[q], "state") for q, s in m.state.items()}
        self.check_ranges(m, command)
        n = 0 if m.law_substep is None else int(round(self.w.step / m.law_substep))
        return MotorBinding(m.name, m.can_id, dict(m.node_options), m.interface, m.law_substep,
                            command, state, n)

    def check_ranges(self, m: MotorSpec, command: dict):
        """The node's MIT ranges must fit the FMU's input bounds (the FMU rejects a value past
        them); a node range narrower than the FMU's is legal but worth a warning. A torque
        motor's law torque is limited to the torque range, so that range must fit ``tau``'s."""
        r = ak.mit_ranges(m.node_options.get("ranges", "AK80-9"))
        for q, lo, hi in (("p_des", r.p_min, r.p_max), ("v_des", r.v_min, r.v_max),
                          ("kp", r.kp_min, r.kp_max), ("kd", r.kd_min, r.kd_max),
                          ("tau_ff", r.t_min, r.t_max), ("tau", r.t_min, r.t_max)):
            b = command.get(q)
            if b is None:
                continue
            flo, fhi = b.si_bounds()
            tol = 1e-9 * max(1.0, abs(lo), abs(hi))
            if lo < flo - tol or hi > fhi + tol:
                raise self.err(f"{m.key}.ranges", f"the node's {q} range [{lo:g}, {hi:g}] "
                               f"({r.name}) exceeds {b.name!r}'s bounds [{flo:g}, {fhi:g}] (SI); "
                               f"give the motor a ranges table that fits")
            if (math.isfinite(flo) and lo > flo + tol) or (math.isfinite(fhi) and hi < fhi - tol):
                self.warnings.append(f"{m.key}: the node's {q} range [{lo:g}, {hi:g}] ({r.name}) is "
                                     f"narrower than {b.name!r}'s [{flo:g}, {fhi:g}]")

    def sensor(self, s: SensorSpec, can_id) -> SensorBinding:
        dims = {"angle": ANGLE, **IMU_QUANTITIES}
        bound = {q: self.binding(v, q, dims[q], "sensor") for q, v in s.vars.items()}
        if s.joint == "imu":
            return SensorBinding("imu", s.period, s.phase, sp.IMU_ORIENTATION_ID, **bound)
        return SensorBinding(s.joint, s.period, s.phase, can_id, var=bound["angle"])

    def start_value(self, name, value, unit):
        key = f"fmu.start.{name}"
        v = self.lookup(key, name)
        if getattr(v, "dimensions", None):
            raise self.err(key, f"{name!r} is an array (shape {tuple(v.shape)}): start values are "
                           f"for scalars")
        settable = v.causality in ("parameter", "input", "structuralParameter") or (
            v.initial in ("exact", "approx") and v.variability != "constant")
        if not settable or v.variability == "constant":
            raise self.err(key, f"{name!r} has causality {v.causality!r}, variability "
                           f"{v.variability!r}: it takes no start value")
        t = v.type
        settable_types = CARRIED_TYPES[str(self.md.fmiVersion)[0]] | {"String"}
        if t not in settable_types:
            raise self.err(key, f"{name!r} is a {t}: a start value can be set on "
                           f"{', '.join(sorted(settable_types))}")
        if t == "String":
            if not isinstance(value, str):
                raise self.err(key, f"{name!r} is a String, got {value!r}")
            return (int(v.valueReference), t, value)
        if isinstance(value, str):
            raise self.err(key, f"{name!r} is a {t}, got the string {value!r}")
        if t == "Boolean":
            if not isinstance(value, bool) and value not in (0, 1):
                raise self.err(key, f"{name!r} is a Boolean, got {value!r}")
            return (int(v.valueReference), t, bool(value))
        if isinstance(value, bool):
            raise self.err(key, f"{name!r} is a {t}, got {value!r}")
        x = float(value)
        if unit is not None:
            declared = declared_unit(self.md, v)
            if not declared:
                raise self.err(key, f"{name!r} declares no unit to convert {unit!r} to: give the "
                               f"value in the FMU's own unit (a plain number)")
            src, dst = self.unit_of(key, unit), self.unit_of(key, declared)
            if not _compatible(src.dims, dst.dims) and not _compatible(dst.dims, src.dims):
                raise self.err(key, f"cannot convert {unit!r} ({_dims_text(src.dims)}) to {name!r}'s "
                               f"unit {declared!r} ({_dims_text(dst.dims)})")
            x = ((src.factor * x + src.offset) - dst.offset) / dst.factor
        if t not in ("Real", "Float64", "Float32"):
            if x != round(x):
                raise self.err(key, f"{name!r} is an {t}, {x!r} is not a whole number")
            x = int(round(x))
        lo, hi = _float(v.min), _float(v.max)
        if (lo is not None and x < lo) or (hi is not None and x > hi):
            raise self.err(key, f"{x!r} outside {name!r}'s range [{lo}, {hi}]")
        return (int(v.valueReference), t, x)

    def check_figures(self, names):
        """Figure signals name recorded signals (patterns: fnmatch): the master records the
        ``record`` outputs, every bound state and sensor variable and every command input. A
        name that is none of them is an error with close names; a pattern matching none a
        warning."""
        import fnmatch
        for i, f in enumerate(self.w.figures):
            for pat in f["signals"]:
                if any(c in pat for c in "*?["):
                    if not fnmatch.filter(names, pat):
                        self.warnings.append(f"figure[{i}].signals: {pat!r} matches no recorded signal")
                elif pat not in names:
                    raise self.err(f"figure[{i}].signals", f"{pat!r} is not a recorded signal"
                                   f"{_suggest(pat, names)}")
            for dname, d in f["derived"].items():
                for k in ("a", "b"):
                    if d[k] not in names:
                        raise self.err(f"figure[{i}].derived.{dname}.{k}", f"{d[k]!r} is not a "
                                       f"recorded signal{_suggest(d[k], names)}")

    def record(self) -> list:
        # calculated parameters (e.g. M03's mass.total) are readable after initialisation like
        # outputs: recorded too, so a run folder shows what a start value made of them
        if self.w.record is None:
            return [v.name for v in self.md.modelVariables
                    if v.causality in ("output", "calculatedParameter")]
        for n in self.w.record:
            v = self.lookup("record.outputs", n)
            if v.causality not in _RECORD_CAUSALITY:
                raise self.err("record.outputs", f"{n!r} has causality {v.causality!r}: record "
                               f"outputs, calculated parameters or locals")
        return list(self.w.record)


def _float(x) -> float | None:
    if x is None:
        return None
    try:
        return float(x)
    except (TypeError, ValueError):
        return None


def load_and_bind(path, build_dir=None, fmu_path=None) -> BoundWiring:
    """:func:`load_wiring` then :meth:`Wiring.bind` on its FMU (built if it names a model)."""
    w = load_wiring(path)
    return w.bind(fmu_path=fmu_path if fmu_path is not None else w.fmu_path(build_dir))


def _shipped_names() -> str:
    return ", ".join(sorted(q.stem for q in WIRINGS_DIR.glob("*.toml")))


def shipped_wiring(name: str) -> Path:
    """Path of a shipped wiring by name (``m03``, ``joint_bench``, ``example_user_fmu``)."""
    p = WIRINGS_DIR / (name if name.endswith(".toml") else f"{name}.toml")
    if not p.is_file():
        raise WiringError(p, "", f"no shipped wiring {name!r}; shipped: {_shipped_names()}")
    return p


def find_wiring(ref: str | os.PathLike, base: str | os.PathLike | None = None) -> Path:
    """The wiring file ``ref`` names: a path (relative to the folder ``base`` if given, e.g. a
    sweep spec's, else to the working directory), or the name of a shipped wiring (``m03``,
    ``joint_bench``, ...) when no such file exists and ``ref`` is a plain name."""
    name = Path(ref)
    path = name.expanduser()
    if base is not None and not path.is_absolute():
        path = (Path(base) / path).resolve()
    if path.is_file():
        return path
    shipped = WIRINGS_DIR / f"{name.name}.toml"
    if len(name.parts) == 1 and name.suffix != ".toml" and shipped.is_file():
        return shipped
    raise WiringError(path, "", f"wiring file not found (shipped wirings, by name: "
                                f"{_shipped_names()})")


# ---------------------------------------------------------------------------------------------
# m03 wiring check
# ---------------------------------------------------------------------------------------------

def describe(b: BoundWiring) -> str:
    """A human-readable table of a bound wiring (what `m03 wiring check` prints)."""
    def var(v: VarBinding) -> str:
        conv = "" if (v.gain == 1.0 and v.bias == 0.0) else f"  fmu = {v.gain:.10g} * si + {v.bias:.10g}"
        return f"{v.name} (vr {v.vr}, {v.type}{', ' + v.unit if v.unit else ''}){conv}"
    lines = [f"FMU {b.fmu_path} (FMI {b.fmi_version}, {b.model_identifier}); step {b.step:g} s; "
             f"stop {b.stop_time if b.stop_time is not None else 'from --duration'}",
             f"bus {', '.join(f'{k}={v}' for k, v in b.bus.items() if k != 'faults')}"
             + (f", faults {b.bus['faults']}" if b.bus.get("faults") else "")]
    for vr, t, value in b.start:
        lines.append(f"start vr {vr} ({t}) = {value!r}")
    for m in b.motors:
        law = f", law every {m.law_substep:g} s ({m.law_substeps}/step)" if m.interface == "torque" else ""
        lines.append(f"motor {m.name}: CAN ID {m.can_id}, {m.interface}{law}, ranges {m.ranges.name}")
        for role, group in (("command", m.command), ("state", m.state)):
            for q, v in group.items():
                lines.append(f"  {role} {q:7s} <- {var(v)}" if role == "state" else
                             f"  {role} {q:7s} -> {var(v)}")
    for e in b.encoders:
        lines.append(f"encoder {e.joint} (0x{e.can_id:X}, every {e.period:g} s): {var(e.var)}")
    if b.imu is not None:
        lines.append(f"imu (0x{sp.IMU_ORIENTATION_ID:X}/0x{sp.IMU_ACCEL_ID:X}, every {b.imu.period:g} s)")
        for q in ("pitch", "rate", "ax", "az"):
            lines.append(f"  {q:5s} <- {var(getattr(b.imu, q))}")
    if b.controller.get("command"):
        lines.append(f"controller: {shlex.join(b.controller['command'])}")
    lines.append(f"record: {len(b.record)} variables")
    lines.append("fmu log: " + ("off" if b.fmu_log is None else ", ".join(b.fmu_log) or
                                "every category") +
                 f" (the FMU declares: {', '.join(b.log_categories) or 'no categories'})")
    for f in b.figures:
        lines.append(f"figure {f['file']}: {', '.join([*f['signals'], *f['derived']])}")
    lines += [f"warning: {w}" for w in b.warnings]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    """``m03 wiring check FILE``: parse a wiring, find (or build) its FMU, resolve every name."""
    import argparse
    ap = argparse.ArgumentParser(prog="m03 wiring", description=main.__doc__)
    sub = ap.add_subparsers(dest="cmd", required=True)
    c = sub.add_parser("check", help="validate a wiring file against its FMU and print the binding")
    c.add_argument("wiring", help="wiring file, or the name of a shipped one (m03, joint_bench, ...)")
    c.add_argument("--fmu", help="bind against this FMU instead of the wiring's [fmu]")
    c.add_argument("--build-dir", help="where [fmu] model = ... is built (default build/fmu)")
    c.add_argument("--no-fmu", action="store_true", help="only parse and check the schema")
    sub.add_parser("list", help="list the shipped wirings")
    args = ap.parse_args(sys.argv[1:] if argv is None else argv)
    if args.cmd == "list":
        for p in sorted(WIRINGS_DIR.glob("*.toml")):
            print(p)
        return 0
    try:
        path = find_wiring(args.wiring)
        w = load_wiring(path)
        if args.no_fmu:
            print(f"{path}: schema ok ({len(w.motors)} motors, {len(w.encoders)} encoders, "
                  f"imu {'yes' if w.imu else 'no'})")
            return 0
        fmu = Path(args.fmu) if args.fmu else w.fmu_path(args.build_dir)
        print(describe(w.bind(fmu_path=fmu)))
    except WiringError as e:
        print(f"m03 wiring: {e}", file=sys.stderr)
        return 1
    return 0
