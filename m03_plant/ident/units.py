"""Unit conversion for log columns: a small table of units by physical dimension.

A log column's unit (from MAP.toml) is converted to the unit of the model signal it feeds
(``Variable.unit`` of the plant). Both must be in the table and of the same dimension; anything
else is a :class:`MapError` naming the unit. Spellings of the same unit are aliases
(``N*m``, ``N.m``, ``Nm``, ``N·m``).
"""
from __future__ import annotations

import math

from .errors import MapError

# unit -> (dimension, factor to the dimension's SI unit)
_UNITS: dict[str, tuple[str, float]] = {
    # time
    "s": ("time", 1.0), "ms": ("time", 1e-3), "us": ("time", 1e-6), "µs": ("time", 1e-6),
    "ns": ("time", 1e-9), "min": ("time", 60.0),
    # angle
    "rad": ("angle", 1.0), "mrad": ("angle", 1e-3), "deg": ("angle", math.pi / 180.0),
    "rev": ("angle", 2.0 * math.pi), "turn": ("angle", 2.0 * math.pi),
    # angular velocity
    "rad/s": ("angular_velocity", 1.0), "deg/s": ("angular_velocity", math.pi / 180.0),
    "rpm": ("angular_velocity", 2.0 * math.pi / 60.0), "rev/s": ("angular_velocity", 2.0 * math.pi),
    # angular acceleration
    "rad/s2": ("angular_acceleration", 1.0), "rad/s^2": ("angular_acceleration", 1.0),
    "deg/s2": ("angular_acceleration", math.pi / 180.0),
    "deg/s^2": ("angular_acceleration", math.pi / 180.0),
    # torque; the MIT gains (a motor's kp, kd: the joint bench's and M03's setpoint inputs)
    "N*m": ("torque", 1.0), "mN*m": ("torque", 1e-3),
    "N*m/rad": ("rotational_stiffness", 1.0), "N*m/deg": ("rotational_stiffness", 180.0 / math.pi),
    "N*m*s/rad": ("rotational_damping", 1.0),
    "N*m*s/deg": ("rotational_damping", 180.0 / math.pi),
    # length, velocity, acceleration, force, mass
    "m": ("length", 1.0), "mm": ("length", 1e-3), "cm": ("length", 1e-2),
    "m/s": ("velocity", 1.0), "mm/s": ("velocity", 1e-3),
    "m/s2": ("acceleration", 1.0), "m/s^2": ("acceleration", 1.0), "g0": ("acceleration", 9.80665),
    "N": ("force", 1.0), "kN": ("force", 1e3),
    "kg": ("mass", 1.0), "g": ("mass", 1e-3),
    # electrical, temperature (for logged motor data), dimensionless
    "A": ("current", 1.0), "mA": ("current", 1e-3), "V": ("voltage", 1.0),
    "degC": ("temperature", 1.0),
    "1": ("dimensionless", 1.0), "": ("dimensionless", 1.0), "-": ("dimensionless", 1.0),
}

_ALIASES = {"N.m": "N*m", "Nm": "N*m", "N·m": "N*m", "N m": "N*m", "mNm": "mN*m", "mN.m": "mN*m",
            "mN·m": "mN*m", "sec": "s", "rad/sec": "rad/s", "°": "deg", "°/s": "deg/s",
            "rad/s²": "rad/s2", "m/s²": "m/s2", "1/1": "1",
            # (the project's DBC writes the gains' units so)
            "Nm/rad": "N*m/rad", "N.m/rad": "N*m/rad", "Nm.s/rad": "N*m*s/rad",
            "N.m.s/rad": "N*m*s/rad", "Nm*s/rad": "N*m*s/rad"}


def canonical(unit: str) -> str:
    """The table's spelling of ``unit``; MapError naming it if unknown."""
    u = (unit or "").strip()
    u = _ALIASES.get(u, u)
    if u not in _UNITS:
        raise MapError(f"unknown unit {unit!r}; known units: {', '.join(sorted(k for k in _UNITS if k))}")
    return u


def dimension(unit: str) -> str:
    return _UNITS[canonical(unit)][0]


def factor(from_unit: str, to_unit: str, what: str = "") -> float:
    """Multiplier taking a value in ``from_unit`` to ``to_unit``; MapError if unknown or of
    different dimensions (``what`` names the signal in the message)."""
    a, b = canonical(from_unit), canonical(to_unit)
    (da, fa), (db, fb) = _UNITS[a], _UNITS[b]
    if da != db:
        raise MapError(f"{what}: unit {from_unit!r} ({da}) cannot be converted to {to_unit!r} ({db})")
    return fa / fb


def to_model(from_unit: str, model_unit: str, what: str = "") -> float:
    """Multiplier from a log unit to a model signal's unit. A model signal without a unit
    (``""``, e.g. a generalised coordinate that may be an angle or a length) takes the SI unit of
    the log unit's dimension (rad, rad/s, m, N*m, ...)."""
    canonical(from_unit)
    if not (model_unit or "").strip():
        return _UNITS[canonical(from_unit)][1]
    return factor(from_unit, model_unit, what)
