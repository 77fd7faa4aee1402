"""Reading a measured log through a column map into model signals.

The column map (MAP.toml) says which log column is which model signal and in what unit::

    [time]
    column = "time"          # the time column (non-uniform sampling allowed, strictly increasing)
    unit = "s"

    [signals]                # model signal name (a state, input or output of the plant) -> column
    "joint.q"   = { column = "position", unit = "rad" }
    "joint.tau" = { column = "torque",   unit = "N*m" }
    "joint.tau_cmd" = { column = "command", unit = "N*m", hold = "zoh" }   # see below

    [constants]              # inputs that the log does not hold, at a constant value (model units)
    "joint.enable" = 1.0

    [fit]                    # optional: what to fit and how (see m03_plant.ident.loop)
    free = ["link_mass"]     # parameters to fit; default: the identifiable ones
    derive = ["joint.dq"]    # states taken as the derivative of their position, not from a column
    [fit.prior]              # optional: declared knowledge, Gaussian (m03_plant.ident.prior)
    link_mass = { value = 0.8, std = 0.02, source = "weighed" }   # or rel_std = 0.025

    [filter]                 # optional: preprocessing (see m03_plant.ident.preprocess)
    window_s = 0.05
    polyorder = 3

    [can]                    # only for python-can logs: the DBC that decodes the frames
    dbc = "../../../can_emulator/m03.dbc"   # relative to the map file

    [reference]              # optional: published values the report sets next to the fit
    source = "..."
    law = "..."
    parameters = { J = { value = 0.0626, unit = "kg*m^2" } }

**Sample timing** (``hold``, per signal): ``"sample"`` (default) — the value at its time stamp, as
a sensor reading or a reported quantity is. ``"zoh"`` — a value the rig *holds* from its time
stamp until the next one (a command the motor driver applies until the next command arrives):
taken at its own time stamps it lags the states by half a sample interval (1 ms at 500 Hz), which
the loop would otherwise see as a ``time_delay``. Its time stamps are moved to the middle of each
hold interval (the next stamp; the median interval for the last), where the held value is the
interval's mean. The map must say it: whether a column is held is a property of the rig, not
visible in the data.

Logs: CSV with a header row (``.csv``; ``,`` or ``;`` separated), or a python-can log
(``.log`` candump, ``.asc``, ``.blf``, ``.csv`` written by python-can is not supported: use the
other formats) read with ``can.LogReader`` and decoded with the DBC via cantools. A decoded CAN
column is named ``Message.Signal``; for a multiplexed message ``Message[mux].Signal``, where
``mux`` is the multiplexer value; ``Message[selector=value].Signal`` keeps only the frames whose
signal ``selector`` has that value (the project's ``MIT_REPLY[motor_id=1].position``: every AK
motor replies on one ID with its id in the payload). Each CAN column keeps its own timestamps; all are put on one
time base by :mod:`m03_plant.ident.preprocess`.
"""
from __future__ import annotations

import csv
import warnings
import math
import re
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from . import units
from .errors import DataError, DataWarning, MapError

CAN_SUFFIXES = (".log", ".asc", ".blf", ".trc", ".mf4")


@dataclass(frozen=True)
class SignalMap:
    """One model signal fed by one log column."""
    signal: str
    column: str
    unit: str
    hold: str = "sample"   # "sample" or "zoh" (see the module docstring)


@dataclass(frozen=True)
class ColumnMap:
    """A parsed MAP.toml (see the module docstring)."""
    path: str
    time_column: str
    time_unit: str
    signals: tuple[SignalMap, ...]
    constants: dict[str, float] = field(default_factory=dict)
    fit: dict = field(default_factory=dict)
    filter: dict = field(default_factory=dict)
    can: dict = field(default_factory=dict)
    reference: dict = field(default_factory=dict)


@dataclass
class Log:
    """Model signals read from a log, in model units, each on its own time base (seconds).

    ``series[signal] = (t, values)``; for a CSV all share one time vector.
    """
    path: str
    series: dict[str, tuple[np.ndarray, np.ndarray]]
    notes: list[str] = field(default_factory=list)


HOLDS = ("sample", "zoh")
_MAP_KEYS = {"time", "signals", "constants", "fit", "filter", "can", "reference", "description"}


def load_map(path: str | Path) -> ColumnMap:
    """Parse MAP.toml; MapError naming the file and the problem (missing table, bad entry, unit)."""
    path = Path(path)
    try:
        raw = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise MapError(f"column map {path} not found") from None
    except tomllib.TOMLDecodeError as e:
        raise MapError(f"column map {path}: not valid TOML: {e}") from None
    unknown = set(raw) - _MAP_KEYS
    if unknown:
        raise MapError(f"column map {path}: unknown table(s) {sorted(unknown)}; known: {sorted(_MAP_KEYS)}")
    if "time" not in raw or "column" not in raw.get("time", {}):
        raise MapError(f"column map {path}: needs [time] with 'column' (and 'unit', default s)")
    time_unit = raw["time"].get("unit", "s")
    try:
        time_dim = units.dimension(time_unit)
    except MapError as e:
        raise MapError(f"column map {path}: [time]: {e}") from None
    if time_dim != "time":
        raise MapError(f"column map {path}: time unit {time_unit!r} is not a unit of time")
    sigs = []
    for name, entry in raw.get("signals", {}).items():
        if isinstance(entry, str):
            entry = {"column": entry}
        if not isinstance(entry, dict) or "column" not in entry:
            raise MapError(f"column map {path}: signal {name!r} needs a 'column' (and a 'unit')")
        if "unit" not in entry:
            raise MapError(f"column map {path}: signal {name!r} has no 'unit'")
        try:
            units.canonical(entry["unit"])
        except MapError as e:   # (the unit module names the unit; the map and signal are said here)
            raise MapError(f"column map {path}: signal {name!r}: {e}") from None
        hold = entry.get("hold", "sample")
        if hold not in HOLDS:
            raise MapError(f"column map {path}: signal {name!r}: hold = {hold!r}; known: "
                           f"{', '.join(repr(h) for h in HOLDS)}")
        sigs.append(SignalMap(name, str(entry["column"]), entry["unit"], hold))
    if not sigs:
        raise MapError(f"column map {path}: [signals] is empty")
    consts = {}
    for k, v in raw.get("constants", {}).items():
        if not isinstance(v, (int, float)) or not math.isfinite(v):
            raise MapError(f"column map {path}: constant {k!r} must be a finite number, got {v!r}")
        consts[k] = float(v)
    return ColumnMap(str(path), str(raw["time"]["column"]), time_unit, tuple(sigs), consts,
                     dict(raw.get("fit", {})), dict(raw.get("filter", {})), dict(raw.get("can", {})),
                     dict(raw.get("reference", {})))


def check_signals(cmap: ColumnMap, known: dict[str, str]) -> None:
    """MapError if the map names a signal the plant does not have. ``known``: name -> model unit."""
    for s in cmap.signals:
        if s.signal not in known:
            raise MapError(f"column map {cmap.path}: unknown signal {s.signal!r} (column {s.column!r}); "
                           f"the plant's signals are: {', '.join(sorted(known))}")
        units.to_model(s.unit, known[s.signal], what=f"column map {cmap.path}: signal {s.signal!r}")
    for k in cmap.constants:
        if k not in known:
            raise MapError(f"column map {cmap.path}: [constants] names unknown signal {k!r}; "
                           f"the plant's signals are: {', '.join(sorted(known))}")


def read_log(path: str | Path, cmap: ColumnMap, model_units: dict[str, str]) -> Log:
    """Read the mapped columns of a log into model units; DataError naming file, column and row."""
    path = Path(path)
    if not path.exists():
        raise DataError(f"log {path} not found")
    notes: list[str] = []
    if path.suffix.lower() in CAN_SUFFIXES:
        table, all_columns = _read_can(path, cmap)
    else:
        table, all_columns = _read_csv(path, cmap, notes)
    series = {}
    missing = [s for s in cmap.signals if s.column not in table]
    if missing:
        raise DataError(f"log {path}: column{'s' if len(missing) > 1 else ''} " + ", ".join(f"{s.column!r} (for signal {s.signal!r})"
                                                              for s in missing)
                        + f" not found; the file's {len(all_columns)} columns: {', '.join(all_columns)}")
    for s in cmap.signals:
        t, v = table[s.column]
        k = units.to_model(s.unit, model_units[s.signal], what=f"signal {s.signal!r}")
        if s.hold == "zoh":
            t = hold_centres(t)
        series[s.signal] = (t, v * k)
    return Log(str(path), series, notes)


def hold_centres(t: np.ndarray) -> np.ndarray:
    """Time stamps of values held from each stamp to the next, moved to the middle of their
    hold interval (the last one by half the median interval)."""
    t = np.asarray(t, float)
    if t.size < 2:
        return t.copy()
    dt = np.diff(t)
    return t + 0.5 * np.append(dt, np.median(dt))


def _check_time(path: Path, name: str, t: np.ndarray) -> None:
    bad = np.flatnonzero(~np.isfinite(t))
    if bad.size:
        raise DataError(f"log {path}: time column {name!r} has NaN/Inf at data row {bad[0] + 1}")
    d = np.diff(t)
    bad = np.flatnonzero(d <= 0)
    if bad.size:
        i = bad[0]
        raise DataError(f"log {path}: time column {name!r} is not strictly increasing at data row "
                        f"{i + 2} ({float(t[i])!r} -> {float(t[i + 1])!r}); {bad.size} such place(s)")


def _read_csv(path: Path, cmap: ColumnMap, notes: list[str]
              ) -> tuple[dict[str, tuple[np.ndarray, np.ndarray]], list[str]]:
    """The mapped columns {name: (t, v)} and every column name of the file. A trailing unnamed
    field (rows ending in a delimiter, or an empty last header name) is read with a warning (also
    in ``notes``), not refused. The file is UTF-8, with or without the byte-order mark that
    spreadsheet programs write ("CSV UTF-8"): read as plain UTF-8 the mark would be part of the
    first column's name, which then matches nothing."""
    raw = path.read_bytes()
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError as e:
        line = raw[:e.start].count(b"\n") + 1
        raise DataError(f"log {path}: not UTF-8 text (byte 0x{raw[e.start]:02x} on line {line}); "
                        f"save it as UTF-8") from None
    lines = text.splitlines()
    if len(lines) < 2:
        raise DataError(f"log {path}: no data rows")
    dialect = csv.Sniffer().sniff(lines[0], delimiters=",;\t")
    header = [h.strip() for h in next(csv.reader([lines[0]], dialect))]
    rows = list(csv.reader(lines[1:], dialect))
    width = len(header)
    if header and header[-1] == "":
        header = header[:-1]
        notes.append(f"log {path.name}: its header ends with an unnamed column; that column is ignored")
    extra = sum(1 for row in rows if len(row) == len(header) + 1)
    if extra:
        # rows with one field more than the named columns (a trailing delimiter, or an unnamed
        # last column): the extra field is not read
        for k, row in enumerate(rows):
            if len(row) == len(header) + 1:
                rows[k] = row[:-1]
        notes.append(f"log {path.name}: {extra} data row(s) have one trailing field more than the "
                     f"{len(header)} named columns (an unnamed last column); that field is ignored")
    if len(header) != width or extra:
        warnings.warn(notes[-1], DataWarning, stacklevel=3)
    if cmap.time_column not in header:
        raise DataError(f"log {path}: time column {cmap.time_column!r} not found; the file's "
                        f"{len(header)} columns: {', '.join(header)}")
    wanted = {cmap.time_column} | {s.column for s in cmap.signals}
    idx = {h: i for i, h in enumerate(header) if h in wanted}
    data = _columns_fast(rows, len(header), idx)
    if data is None:
        data = _columns_checked(path, rows, header, idx)
    tf = units.factor(cmap.time_unit, "s", what="time")
    t = data.pop(cmap.time_column) * tf
    _check_time(path, cmap.time_column, t)
    for h, v in data.items():
        bad = np.flatnonzero(~np.isfinite(v))
        if bad.size:
            raise DataError(f"log {path}: column {h!r} has NaN/Inf at data row {bad[0] + 1} "
                            f"({bad.size} value(s)); clean or cut the log")
    return {h: (t, v) for h, v in data.items()}, header


def _columns_fast(rows: list[list[str]], width: int, idx: dict[str, int]) -> dict[str, np.ndarray] | None:
    """The wanted columns parsed by numpy (C speed); None if any row is malformed, so that the
    checked parser can name the problem."""
    if not rows or any(len(row) != width for row in rows):
        return None
    try:
        return {h: np.array([row[i] for row in rows], dtype=float) for h, i in idx.items()}
    except ValueError:
        return None


def _columns_checked(path: Path, rows: list[list[str]], header: list[str], idx: dict[str, int]
                     ) -> dict[str, np.ndarray]:
    """The wanted columns parsed cell by cell; DataError naming the first bad row or cell."""
    data = {h: np.empty(len(rows)) for h in idx}
    for r, row in enumerate(rows):
        if len(row) != len(header):
            if not row or all(not c.strip() for c in row):
                raise DataError(f"log {path}: empty data row {r + 1}")
            raise DataError(f"log {path}: data row {r + 1} has {len(row)} fields, header has {len(header)}")
        for h, i in idx.items():
            try:
                data[h][r] = float(row[i])
            except ValueError:
                raise DataError(f"log {path}: column {h!r}, data row {r + 1}: not a number: {row[i]!r}") from None
    return data


def _read_can(path: Path, cmap: ColumnMap) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Decode a python-can log with the map's DBC: one column per decoded signal."""
    import can
    import cantools

    dbc = cmap.can.get("dbc")
    if not dbc:
        raise MapError(f"column map {cmap.path}: a CAN log needs [can] dbc = 'path/to.dbc'")
    dbc_path = Path(dbc)
    if not dbc_path.is_absolute():
        dbc_path = Path(cmap.path).parent / dbc_path
    if not dbc_path.exists():
        raise MapError(f"column map {cmap.path}: DBC {dbc_path} not found")
    db = cantools.database.load_file(str(dbc_path))
    wanted = {s.column for s in cmap.signals}
    # "Message[selector=value].Signal": frames of Message whose signal `selector` equals value
    # (e.g. MIT_REPLY[motor_id=2].position: all AK motors reply on one ID with their id inside)
    selected: dict[str, list[tuple[str, float, str, str]]] = {}
    for col in wanted:
        mm = re.fullmatch(r"([^.\[\]]+)\[([^=\]]+)=([^\]]+)\]\.(.+)", col)
        if mm:
            try:
                value = float(mm.group(3))
            except ValueError:
                raise MapError(f"column map {cmap.path}: column {col!r}: selector value "
                               f"{mm.group(3)!r} is not a number") from None
            selected.setdefault(mm.group(1), []).append((mm.group(2), value, mm.group(4), col))
    cols: dict[str, tuple[list, list]] = {}
    n_frames = 0
    seen: set[str] = set()
    try:
        reader = can.LogReader(str(path))
        for msg in reader:
            n_frames += 1
            if msg.is_error_frame or msg.is_remote_frame:
                continue
            try:
                m = db.get_message_by_frame_id(msg.arbitration_id)
            except KeyError:
                continue
            try:
                dec = m.decode(bytes(msg.data), decode_choices=False, scaling=True)
            except Exception:  # a malformed frame is skipped (counted below), not fatal
                continue
            prefix = m.name
            if m.is_multiplexed():
                muxes = [s.name for s in m.signals if s.is_multiplexer]
                prefix = f"{m.name}[{','.join(str(int(dec[k])) for k in muxes)}]"
            for sig, val in dec.items():
                key = f"{prefix}.{sig}"
                seen.add(key)
                if key in wanted:
                    tl, vl = cols.setdefault(key, ([], []))
                    tl.append(float(msg.timestamp))
                    vl.append(float(val))
            for sel, value, sig, key in selected.get(m.name, ()):
                if sel in dec and sig in dec and float(dec[sel]) == value:
                    tl, vl = cols.setdefault(key, ([], []))
                    tl.append(float(msg.timestamp))
                    vl.append(float(dec[sig]))
    except (ValueError, OSError) as e:
        raise DataError(f"log {path}: cannot read as a python-can log: {e}") from None
    if n_frames == 0:
        raise DataError(f"log {path}: no CAN frames")
    tf = units.factor(cmap.time_unit, "s", what="time")
    out = {}
    for key, (tl, vl) in cols.items():
        t = np.asarray(tl) * tf
        v = np.asarray(vl)
        bad = np.flatnonzero(np.diff(t) < 0)
        if bad.size:
            raise DataError(f"log {path}: frame timestamps of {key!r} go backwards at frame {bad[0] + 2} "
                            f"({float(t[bad[0]])!r} -> {float(t[bad[0] + 1])!r})")
        # python-can logs may repeat a timestamp (same-tick frames): keep the last value per time
        t, last = np.unique(t[::-1], return_index=True)
        v = v[::-1][last]
        _check_time(path, key, t)
        out[key] = (t, v)
    return out, sorted(seen)
