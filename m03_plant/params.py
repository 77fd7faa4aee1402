"""Parameter files: TOML → ``Parameter`` objects (see ``framework.Parameter``), with provenance.

File layout (``m03_plant/params/<model>.toml``)::

    [model]
    name = "m03"                       # which plant the file is for
    description = "..."
    notes = ["stated simplification", ...]

    [parameters.thigh_length]          # one table per parameter; order is kept
    value = 0.25                       # required, a number (not a bool, not a string)
    unit = "m"                         # required ("" for dimensionless, "1" also accepted)
    source = "Sec. 2.2: '...250 mm'"   # the paper's place, OR
    why = "reasoning for an assumed value"
    description = "..."                # optional
    min = 0.0                          # bounds (checked against the value); -inf / inf =
    max = 1.0                          # unbounded on that side, stated (packaged files give both)
    variability = "fixed"              # optional: "fixed" (default), "tunable" or "constant" (FMI meaning)

Every problem is a ``ParameterError`` whose message names the file and the key.
"""
from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Mapping

from .framework import Parameter

PARAMS_DIR = Path(__file__).resolve().parent / "params"
_FIELDS = {"value", "unit", "source", "why", "description", "min", "max", "variability"}


class ParameterError(ValueError):
    """A parameter file or override is wrong; the message names the file and the key."""


@dataclass
class ParamFile:
    """A loaded parameter file: ``parameters`` maps name → Parameter in file order."""
    path: str
    model: str
    description: str
    notes: tuple[str, ...]
    parameters: dict[str, Parameter] = field(default_factory=dict)
    # effects switched on by the file ([[effects]] tables: name, where, params): (name, where, {short: value})
    effects: tuple = ()

    def value(self, name: str) -> float:
        return self[name].value

    def __getitem__(self, name: str) -> Parameter:
        try:
            return self.parameters[name]
        except KeyError:
            raise ParameterError(f"{self.path}: missing parameter {name!r} "
                                 f"(needed by model {self.model!r})") from None

    def values(self) -> dict[str, float]:
        return {k: p.value for k, p in self.parameters.items()}

    def with_overrides(self, overrides: Mapping[str, float], origin: str = "override") -> "ParamFile":
        """A copy with some values replaced; an unknown name or a non-number is an error."""
        new = dict(self.parameters)
        for k, v in overrides.items():
            if k not in new:
                raise ParameterError(f"{origin}: unknown parameter {k!r} for model {self.model!r} "
                                     f"(file {self.path}); known: {', '.join(new)}")
            new[k] = replace(new[k], value=_number(v, f"{origin}: parameter {k!r}"))
            _check_bounds(new[k], origin)
        return ParamFile(self.path, self.model, self.description, self.notes, new, self.effects)


def default_path(model: str) -> Path:
    return PARAMS_DIR / f"{model}.toml"


def load_params(path: str | Path) -> ParamFile:
    """Read and validate a parameter file. Raises ParameterError naming the file and key."""
    path = Path(path)
    try:
        doc = tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ParameterError(f"parameter file not found: {path}") from None
    except tomllib.TOMLDecodeError as e:
        raise ParameterError(f"{path}: not valid TOML: {e}") from None
    model = doc.get("model", {})
    if not isinstance(model, dict) or "name" not in model:
        raise ParameterError(f"{path}: missing [model] table with a 'name' key")
    unknown_top = set(doc) - {"model", "parameters", "effects"}
    if unknown_top:
        raise ParameterError(f"{path}: unknown top-level key(s) {sorted(unknown_top)}; "
                             f"expected [model], [parameters.<name>] and [[effects]] tables")
    effects = _effects(doc.get("effects", []), path)
    table = doc.get("parameters")
    if not isinstance(table, dict) or not table:
        raise ParameterError(f"{path}: no [parameters.<name>] tables")
    params: dict[str, Parameter] = {}
    for name, entry in table.items():
        where = f"{path}: parameter {name!r}"
        if not isinstance(entry, dict):
            raise ParameterError(f"{where}: must be a table with value/unit/source-or-why")
        unknown = set(entry) - _FIELDS
        if unknown:
            raise ParameterError(f"{where}: unknown key(s) {sorted(unknown)}; allowed: {sorted(_FIELDS)}")
        for req in ("value", "unit"):
            if req not in entry:
                raise ParameterError(f"{where}: missing key {req!r}")
        if ("source" in entry) == ("why" in entry):
            raise ParameterError(f"{where}: needs exactly one of 'source' (the paper's place) "
                                 f"or 'why' (reasoning for an assumed value)")
        variability = entry.get("variability", "fixed")
        if variability not in ("fixed", "tunable", "constant"):
            raise ParameterError(f"{where}: variability must be 'fixed', 'tunable' or 'constant', "
                                 f"got {variability!r}")
        prov = f"Paper: {entry['source']}" if "source" in entry else f"Assumed: {entry['why']}"
        p = Parameter(
            name=name,
            value=_number(entry["value"], f"{where}: key 'value'"),
            unit=str(entry["unit"]),
            description=str(entry.get("description", "")),
            source=prov,
            min=_bound(entry, "min", where),
            max=_bound(entry, "max", where),
            variability=variability,
        )
        _check_bounds(p, str(path))
        params[name] = p
    return ParamFile(str(path), str(model["name"]), str(model.get("description", "")),
                     tuple(str(n) for n in model.get("notes", ())), params, effects)


def _effects(entries, path) -> tuple:
    """``[[effects]]`` tables: ``name``, ``where`` (a place or a list), optional ``params`` (short
    name -> number) and ``source``/``why`` (e.g. written by ``m03 ident --write-params``)."""
    if not isinstance(entries, list):
        raise ParameterError(f"{path}: 'effects' must be an array of tables ([[effects]])")
    out = []
    for k, e in enumerate(entries):
        where = f"{path}: effects[{k}]"
        if not isinstance(e, dict) or "name" not in e or "where" not in e:
            raise ParameterError(f"{where}: needs 'name' and 'where'")
        unknown = set(e) - {"name", "where", "params", "source", "why"}
        if unknown:
            raise ParameterError(f"{where}: unknown key(s) {sorted(unknown)}")
        w = e["where"] if isinstance(e["where"], str) else tuple(e["where"])
        pv = {str(n): _number(v, f"{where}: params.{n}") for n, v in dict(e.get("params", {})).items()}
        out.append((str(e["name"]), w, pv))
    return tuple(out)


def resolve_params(model: str, params: None | str | Path | Mapping[str, float] = None) -> ParamFile:
    """The parameter set for ``model``: None → the packaged default file; a path → that file
    (it must be written for ``model``); a mapping → the default file with those values replaced."""
    if params is None:
        return load_params(default_path(model))
    if isinstance(params, (str, Path)):
        pf = load_params(params)
        if pf.model != model:
            raise ParameterError(f"{params}: file is for model {pf.model!r}, not {model!r}")
        return pf
    if isinstance(params, Mapping):
        return load_params(default_path(model)).with_overrides(params)
    raise ParameterError(f"params must be None, a path or a mapping, got {type(params).__name__}")


def _number(v, where: str) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise ParameterError(f"{where}: must be a number, got {v!r} ({type(v).__name__})")
    v = float(v)
    if not math.isfinite(v):
        raise ParameterError(f"{where}: must be finite, got {v!r}")
    return v


def _bound(entry: dict, key: str, where: str) -> float | None:
    """A ``min``/``max`` key: a finite number, or -inf (min) / inf (max) = stated unbounded (None)."""
    if key not in entry:
        return None
    v = entry[key]
    unbounded = -math.inf if key == "min" else math.inf
    if isinstance(v, float) and v == unbounded:
        return None
    return _number(v, f"{where}: key {key!r}")


def _check_bounds(p: Parameter, origin: str) -> None:
    if p.min is not None and p.max is not None and p.min > p.max:
        raise ParameterError(f"{origin}: parameter {p.name!r} has min {p.min} > max {p.max}")
    if p.min is not None and p.value < p.min:
        raise ParameterError(f"{origin}: parameter {p.name!r} = {p.value} is below its minimum {p.min}")
    if p.max is not None and p.value > p.max:
        raise ParameterError(f"{origin}: parameter {p.name!r} = {p.value} is above its maximum {p.max}")
