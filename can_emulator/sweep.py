"""Experiment sweeps: a set of independent co-simulations on dask.distributed (``m03 sweep``).

A sweep spec (TOML, ``can_emulator/SWEEP.md``) names a base run (wiring, FMU, duration, clock,
seed, controller command and arguments, FMU start values, bus faults) and the runs: an explicit
list of named runs and/or a grid (cartesian product) over parameters. :func:`load_spec` checks
the whole spec — every run's wiring bound against its FMU — before anything starts;
:func:`run_sweep` runs each co-simulation as an ``m03 cosim`` subprocess inside a Dask worker (a
``LocalCluster`` by default, or an existing cluster's scheduler), each in its own run folder
``OUT/runs/<name>/``, and writes one table across the runs (``OUT/summary.csv``,
``OUT/summary.md``) and figures across the runs (``OUT/figures/``).

Why a subprocess per run and not the Python API in the worker: a fresh process per run carries
nothing from one run to the next (an FMU's shared library and its static state, python-can and
logging state), so a run's result cannot depend on which worker ran it or in which order; an FMU
that crashes takes down only its run, not the worker; and a run that overstays its time can be
stopped (SIGINT, then SIGKILL) from the worker. The cost is the interpreter's start (measured in
SWEEP.md). Spawning from a Dask worker works: the worker is a daemonic *multiprocessing* process,
which forbids only multiprocessing children, not ``subprocess``.

This module knows FMUs only through :mod:`can_emulator.wiring` (fmpy's model description) and
never imports ``m03_plant``.
"""
from __future__ import annotations

import copy
import csv
import difflib
import hashlib
import itertools
import json
import math
import os
import re
import shlex
import sys
import time
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

SPEC_VERSION = 1
MARKER = "sweep_run.json"        # the run's completion marker, written last into its run folder

_TOP_KEYS = ("sweep", "base", "run", "grid", "figure")
_SWEEP_KEYS = ("name", "workers", "run_timeout", "metric")
# run parameters: what a base, a [[run]] or the [grid] may set
_SCALAR_PARAMS = ("wiring", "fmu", "duration", "clock", "seed", "figures", "command")
_GROUP_PARAMS = ("args", "start", "faults")
_BASE_KEYS = _SCALAR_PARAMS + _GROUP_PARAMS + ("build_dir",)
_RUN_KEYS = ("name",) + _SCALAR_PARAMS + _GROUP_PARAMS
_FIGURE_KEYS = ("file", "x", "y", "group", "title", "xlabel", "ylabel", "logx", "logy")
_CLOCKS = ("lockstep", "realtime")
_NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._=+-]*$")
DEFAULT_METRIC = "tracking_rms_mean_rad"
DEFAULT_WORKERS = 2
DEFAULT_DURATION = 5.0


class SpecError(ValueError):
    """A problem with a sweep spec: ``str(e)`` is one line ``FILE: KEY: PROBLEM``."""

    def __init__(self, source, key: str, problem: str):
        self.source, self.key, self.problem = str(source), key, problem
        super().__init__(f"{self.source}: {key}: {problem}" if key else f"{self.source}: {problem}")


def _suggest(name: str, candidates) -> str:
    close = difflib.get_close_matches(str(name), [str(c) for c in candidates], n=3, cutoff=0.6)
    return f"; did you mean {' or '.join(repr(c) for c in close)}?" if close else ""


# --------------------------------------------------------------------------------------------
# the spec
# --------------------------------------------------------------------------------------------

@dataclass
class RunSpec:
    """One run of a sweep, fully resolved: everything ``m03 cosim`` is given."""
    name: str
    params: dict                 # parameter path -> value: what this run sets beyond the base
    origins: dict                # parameter path -> where in the spec it was set
    wiring: Path                 # the wiring file the run's wiring is derived from
    fmu: Path                    # the FMU file (built once before the runs for a [fmu] model)
    duration: float
    clock: str
    seed: int | None
    figures: bool
    command: list | None         # the controller's command, arguments appended (placeholders
                                 # as m03 cosim fills them)
    start: dict                  # [fmu.start] as the run's wiring has it
    faults: dict                 # [bus] faults as the run's wiring has it
    wiring_text: str = ""        # the run's wiring (TOML), written to OUT/wirings/<name>.toml
    fmu_sha256: str = ""
    spec_hash: str = ""          # decides whether a run folder is this run's, complete
    motors: list = field(default_factory=list)   # the wiring's motor names
    base: dict = field(default_factory=dict)     # the spec's [base] parameters

    def cosim_args(self, wiring_file: Path, out: Path) -> list[str]:
        """The ``m03 cosim`` arguments of this run."""
        a = ["--wiring", str(wiring_file), "--fmu", str(self.fmu), "--out", str(out),
             "--duration", repr(float(self.duration)), "--clock", self.clock, "--no-progress"]
        if self.seed is not None:
            a += ["--seed", str(int(self.seed))]
        if not self.figures:
            a.append("--no-figures")
        return a


@dataclass
class FigureSpec:
    file: str
    x: str
    y: str
    group: str | None = None
    title: str = ""
    xlabel: str = ""
    ylabel: str = ""
    logx: bool = False
    logy: bool = False


@dataclass
class Sweep:
    """A checked sweep spec: its runs in order, the figures across them."""
    source: Path
    name: str
    runs: list
    figures: list = field(default_factory=list)
    workers: int = DEFAULT_WORKERS
    run_timeout: float | None = None
    metric: str = DEFAULT_METRIC
    swept: list = field(default_factory=list)   # parameter paths set by any run, in order
    text_sha256: str = ""

    def run(self, name: str) -> RunSpec:
        for r in self.runs:
            if r.name == name:
                return r
        raise KeyError(name)


def load_spec(path, check_fmu: bool = True) -> Sweep:
    """Parse and check a sweep spec (TOML). Every run is resolved and its wiring bound against its
    FMU (``check_fmu=False``: the schema only, no FMU read or built). Raises :class:`SpecError`
    (one line naming the file, the key and the problem)."""
    source = Path(path)
    if not source.is_file():
        raise SpecError(path, "", "sweep spec not found")
    source = source.resolve()
    try:
        raw = source.read_bytes()
        data = tomllib.loads(raw.decode("utf-8"))
    except tomllib.TOMLDecodeError as e:
        raise SpecError(source, "", f"not valid TOML: {e}") from None
    except (OSError, UnicodeDecodeError) as e:
        raise SpecError(source, "", f"cannot read: {e}") from None
    sweep = _SpecParser(source, data).parse(check_fmu)
    sweep.text_sha256 = hashlib.sha256(raw).hexdigest()
    return sweep


class _SpecParser:
    def __init__(self, source: Path, data: dict):
        self.source, self.data = source, data
        self.dir = source.parent

    def err(self, key, problem) -> SpecError:
        return SpecError(self.source, key, problem)

    def keys(self, table, allowed, where: str) -> None:
        if not isinstance(table, dict):
            raise self.err(where, f"must be a table, got {type(table).__name__}")
        for k in table:
            if k not in allowed:
                raise self.err(f"{where}.{k}" if where else k,
                               f"unknown key{_suggest(k, allowed)} (valid: {', '.join(allowed)})")

    # -- the pieces ---------------------------------------------------------------------------
    def parse(self, check_fmu: bool) -> Sweep:
        d = self.data
        self.keys(d, _TOP_KEYS, "")
        sw = d.get("sweep", {})
        self.keys(sw, _SWEEP_KEYS, "sweep")
        name = sw.get("name", self.source.stem)
        if not isinstance(name, str) or not name:
            raise self.err("sweep.name", f"must be a non-empty string, got {name!r}")
        workers = sw.get("workers", DEFAULT_WORKERS)
        if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
            raise self.err("sweep.workers", f"must be an integer >= 1, got {workers!r}")
        timeout = sw.get("run_timeout")
        if timeout is not None and (isinstance(timeout, bool) or not isinstance(timeout, (int, float))
                                    or not timeout > 0):
            raise self.err("sweep.run_timeout", f"must be a positive number of seconds, "
                                                f"got {timeout!r}")
        metric = sw.get("metric", DEFAULT_METRIC)
        if not isinstance(metric, str) or not metric:
            raise self.err("sweep.metric", f"must be a column name, got {metric!r}")

        if "base" not in d:
            raise self.err("base", "missing section [base] (at least: wiring = \"...\")")
        base = d["base"]
        self.keys(base, _BASE_KEYS, "base")
        if "wiring" not in base:
            raise self.err("base.wiring", "missing (required): a wiring file or a shipped "
                                          "wiring's name")
        base_params = self.params(base, "base", exclude=("build_dir",))
        build_dir = base.get("build_dir")
        if build_dir is not None:
            if not isinstance(build_dir, str) or not build_dir:
                raise self.err("base.build_dir", f"must be a folder, got {build_dir!r}")
            build_dir = str(self.path(build_dir))

        runs_raw = d.get("run", [])
        if isinstance(runs_raw, dict):
            raise self.err("run", "must be an array of tables: write [[run]], not [run]")
        if not isinstance(runs_raw, list) or not all(isinstance(r, dict) for r in runs_raw):
            raise self.err("run", "must be an array of tables [[run]]")
        explicit = []
        for i, r in enumerate(runs_raw):
            where = f"run[{i}]"
            self.keys(r, _RUN_KEYS, where)
            rname = r.get("name")
            if rname is not None:
                self.check_name(rname, f"{where}.name")
            p = self.params(r, where, exclude=("name",))
            explicit.append((rname, p, {k: f"{where}.{k}" for k in p}, where))
        grid = self.grid(d.get("grid", {}))

        # expand: every explicit run (or the base alone) times the grid
        seeds = explicit or [(None, {}, {}, "grid" if grid else "base")]
        keys = list(grid)
        combos = list(itertools.product(*(grid[k] for k in keys))) if keys else [()]
        slug_keys = self.slug_keys(keys)
        expanded = []
        name_from = []
        for rname, p, orig, where in seeds:
            for combo in combos:
                params = dict(p)
                origins = dict(orig)
                for k, (i, v) in zip(keys, combo):
                    params[k] = v
                    origins[k] = f"grid.{k}[{i}]"
                slug = "_".join(self.slug(slug_keys[k], i, v) for k, (i, v) in zip(keys, combo))
                if rname is None:
                    if not p and not slug:
                        run_name = "base"
                    elif p:
                        run_name = "_".join(x for x in (self.slug_params(p), slug) if x)
                    else:
                        run_name = slug
                else:
                    run_name = f"{rname}_{slug}" if slug else rname
                expanded.append((run_name, params, origins))
                name_from.append(f"{where}.name" if rname is not None else where)
        names = [n for n, _, _ in expanded]
        for i, n in enumerate(names):
            if n in names[:i]:
                first = names.index(n)
                raise self.err(name_from[i], f"run name {n!r} given twice (also by "
                                             f"{name_from[first]}): give the runs distinct names")
        swept = []
        for _, params, _ in expanded:
            for k in params:
                if k not in swept:
                    swept.append(k)

        resolver = _Resolver(self, build_dir, check_fmu)
        runs = [resolver.run(n, base_params, params, origins) for n, params, origins in expanded]
        known = known_columns(runs)
        if check_fmu and metric not in known and not metric.startswith(("controller.",
                                                                        "participants.")):
            raise self.err("sweep.metric", f"{metric!r} is not a column of the summary table"
                                           f"{_suggest(metric, known)}")
        figures = [self.figure(f, i, swept, runs) for i, f in enumerate(self.array(d, "figure"))]
        files = [f.file for f in figures]
        for i, f in enumerate(files):
            if f in files[:i]:
                raise self.err(f"figure[{i}].file", f"{f!r} is written by figure[{files.index(f)}] too")
        return Sweep(self.source, name, runs, figures, workers,
                     float(timeout) if timeout is not None else None, metric, swept)

    def path(self, p: str) -> Path:
        q = Path(p).expanduser()
        return q if q.is_absolute() else (self.dir / q).resolve()

    def array(self, d, key) -> list:
        from .wiring import table_array
        return table_array(d, key, self.err)

    def check_name(self, name, where) -> None:
        if not isinstance(name, str) or not _NAME_RE.match(name):
            raise self.err(where, f"run name {name!r}: letters, digits and . _ = + - only, "
                                  f"starting with a letter or digit (it names a folder)")

    def params(self, table: dict, where: str, exclude=()) -> dict:
        """A base or [[run]] table -> {parameter path: value} (groups one level deep)."""
        out = {}
        for k, v in table.items():
            if k in exclude:
                continue
            if k in _GROUP_PARAMS:
                if not isinstance(v, dict):
                    raise self.err(f"{where}.{k}", f"must be a table NAME = value, got {v!r}")
                for sub, sv in v.items():
                    out[f"{k}.{sub}"] = self.value(f"{k}.{sub}", sv, f"{where}.{k}.{sub}")
            else:
                out[k] = self.value(k, v, f"{where}.{k}")
        return out

    def grid(self, g) -> dict:
        """[grid] -> {parameter path: [(index, value), ...]}: quoted dotted keys
        (``"start.payload_mass" = [...]``) and tables (``[grid.start] payload_mass = [...]``)."""
        self.keys(g, tuple(g) if isinstance(g, dict) else (), "grid")
        out = {}

        def add(path, v, where):
            if not isinstance(v, list) or not v:
                raise self.err(where, f"a grid parameter takes a non-empty list of values, got {v!r}")
            if path in out:
                raise self.err(where, f"parameter {path!r} given twice in the grid")
            out[path] = [(i, self.value(path, x, f"{where}[{i}]")) for i, x in enumerate(v)]

        for k, v in g.items():
            if k in _GROUP_PARAMS and isinstance(v, dict):
                for sub, sv in v.items():
                    add(f"{k}.{sub}", sv, f"grid.{k}.{sub}")
            else:
                self.param_path(k, f"grid.{k}")
                add(k, v, f"grid.{k}")
        return out

    def param_path(self, path: str, where: str) -> tuple[str, str | None]:
        head, _, sub = path.partition(".")
        if head in _GROUP_PARAMS:
            if not sub:
                raise self.err(where, f"{head!r} needs a name: {head}.NAME")
            return head, sub
        if head in _SCALAR_PARAMS and not sub:
            return head, None
        valid = _SCALAR_PARAMS + tuple(f"{g}.NAME" for g in _GROUP_PARAMS)
        raise self.err(where, f"unknown parameter {path!r}{_suggest(head, _SCALAR_PARAMS + _GROUP_PARAMS)}"
                              f" (valid: {', '.join(valid)})")

    def value(self, path: str, v, where: str):
        """Type checks of one parameter value (the wiring and the FMU check the rest)."""
        head, sub = self.param_path(path, where)
        if head in ("wiring", "fmu"):
            if not isinstance(v, str) or not v:
                raise self.err(where, f"must be a file name, got {v!r}")
        elif head == "duration":
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
                raise self.err(where, f"must be a positive number of seconds, got {v!r}")
            v = float(v)
        elif head == "clock":
            if v not in _CLOCKS:
                raise self.err(where, f"must be one of {', '.join(_CLOCKS)}, got {v!r}")
        elif head == "seed":
            if isinstance(v, bool) or not isinstance(v, int) or v < 0:
                raise self.err(where, f"must be an integer >= 0, got {v!r}")
        elif head == "figures":
            if not isinstance(v, bool):
                raise self.err(where, f"must be true or false, got {v!r}")
        elif head == "command":
            if isinstance(v, str):
                v = shlex.split(v)
            if not isinstance(v, list) or not v or not all(isinstance(c, str) and c for c in v):
                raise self.err(where, "must be a non-empty list of strings (or one string)")
        elif head == "args":
            if not re.match(r"^[A-Za-z0-9][A-Za-z0-9_-]*$", sub):
                raise self.err(where, f"argument name {sub!r}: letters, digits, _ and - "
                                      f"(it becomes --{sub})")
            ok = (lambda x: isinstance(x, (str, int, float)) and not (
                isinstance(x, float) and not math.isfinite(x)))
            if isinstance(v, list):
                if not all(ok(x) and not isinstance(x, bool) for x in v):
                    raise self.err(where, f"a list argument (repeated --{sub}) takes strings "
                                          f"and numbers, got {v!r}")
            elif not ok(v):
                raise self.err(where, f"must be a string, number, boolean or list, got {v!r}")
        elif head == "start":
            if isinstance(v, dict):
                extra = set(v) - {"value", "unit"}
                if extra or "value" not in v:
                    raise self.err(where, "a start value table is { value = ..., unit = \"...\" }")
            elif not isinstance(v, (bool, int, float, str)) or (
                    isinstance(v, float) and not math.isfinite(v)):
                raise self.err(where, f"must be a number, boolean, string or "
                                      f"{{ value, unit }}, got {v!r}")
        elif head == "faults":
            pass   # checked by the bus (BusConfig) with the run's wiring
        return v

    # -- names --------------------------------------------------------------------------------
    @staticmethod
    def slug_keys(keys) -> dict:
        """Grid parameter -> its short name in run names: the last part of the path where that
        is unambiguous, else the whole path."""
        short = {k: k.rpartition(".")[2] for k in keys}
        vals = list(short.values())
        return {k: (s if vals.count(s) == 1 else k) for k, s in short.items()}

    @staticmethod
    def slug(key: str, index: int, v) -> str:
        if isinstance(v, bool):
            text = "true" if v else "false"
        elif isinstance(v, (int, float)):
            text = f"{v:g}"
        elif isinstance(v, str) and len(v) <= 24:
            text = v
        else:
            text = f"v{index}"    # a table or list value: its index in the grid
        text = re.sub(r"[^A-Za-z0-9.+-]+", "-", text).strip("-") or f"v{index}"
        return f"{key}-{text}"

    def slug_params(self, p: dict) -> str:
        keys = list(p)
        short = self.slug_keys(keys)
        return "_".join(self.slug(short[k], 0, p[k]) for k in keys)

    # -- figures ------------------------------------------------------------------------------
    def figure(self, f: dict, i: int, swept: list, runs: list) -> FigureSpec:
        where = f"figure[{i}]"
        self.keys(f, _FIGURE_KEYS, where)
        for k in ("file", "x", "y"):
            if k not in f:
                raise self.err(f"{where}.{k}", "missing (required)")
        for k in ("file", "x", "y", "group", "title", "xlabel", "ylabel"):
            if k in f and (not isinstance(f[k], str) or (k in ("file", "x", "y", "group")
                                                         and not f[k])):
                raise self.err(f"{where}.{k}", f"must be a string, got {f[k]!r}")
        for k in ("logx", "logy"):
            if k in f and not isinstance(f[k], bool):
                raise self.err(f"{where}.{k}", f"must be true or false, got {f[k]!r}")
        name = f["file"]
        if not name.endswith(".png") or name != Path(name).name or name.startswith("."):
            raise self.err(f"{where}.file", f"{name!r}: a plain file name ending .png (it is "
                                            f"written into OUT/figures/)")
        axes = ["name", *swept]
        for k in ("x", "group"):
            if k in f and f[k] not in axes:
                raise self.err(f"{where}.{k}", f"{f[k]!r} is not a parameter of the runs"
                                               f"{_suggest(f[k], axes)} (parameters: "
                                               f"{', '.join(axes)})")
        known = known_columns(runs)
        y = f["y"]
        if y not in known and y not in swept and not y.startswith(("controller.", "participants.")):
            raise self.err(f"{where}.y", f"{y!r} is not a column of the summary table"
                                         f"{_suggest(y, known)} (e.g. {', '.join(known[:8])}, ...)")
        return FigureSpec(name, f["x"], y, f.get("group"), f.get("title", ""),
                          f.get("xlabel", ""), f.get("ylabel", ""), f.get("logx", False),
                          f.get("logy", False))


class _Resolver:
    """Turns a run's parameters into a :class:`RunSpec`: loads and derives its wiring, finds (or
    builds, once) its FMU and binds the wiring against it."""

    def __init__(self, parser: _SpecParser, build_dir: str | None, check_fmu: bool):
        self.p = parser
        self.build_dir = build_dir
        self.check_fmu = check_fmu
        self._wirings = {}
        self._fmus = {}
        self._mds = {}
        self._sha = {}

    def wiring(self, ref: str, where: str):
        from .wiring import WiringError, find_wiring, load_wiring
        try:
            path = find_wiring(ref, base=self.p.dir)   # (a path relative to the spec's folder)
        except WiringError as e:
            raise self.p.err(where, str(e)) from None
        if path not in self._wirings:
            try:
                self._wirings[path] = load_wiring(path)
            except WiringError as e:
                raise self.p.err(where, str(e)) from None
        return self._wirings[path]

    def fmu(self, w, ref: str | None, where: str) -> Path:
        from .wiring import WiringError
        if ref is not None:
            path = self.p.path(ref)
            if not path.is_file():
                raise self.p.err(where, f"FMU file not found: {path}")
            return path
        key = (w.source, self.build_dir)
        if key not in self._fmus:
            if not self.check_fmu and w.fmu_file is None:
                self._fmus[key] = Path(self.build_dir or os.environ.get("M03_FMU_DIR", "build/fmu")
                                       ).resolve() / f"{w.model}_fmi{w.fmi or 3}.fmu"
            else:
                try:
                    self._fmus[key] = Path(w.fmu_path(self.build_dir)).resolve()
                except WiringError as e:
                    raise self.p.err(where, str(e)) from None
        return self._fmus[key]

    def run(self, name: str, base: dict, params: dict, origins: dict) -> RunSpec:
        from .wiring import WiringError, _Parser as _WiringParser
        eff = dict(base)
        eff.update(params)
        orig = {k: f"base.{k}" for k in base}
        orig.update(origins)
        w = self.wiring(eff["wiring"], orig["wiring"])
        fmu = self.fmu(w, eff.get("fmu"), orig.get("fmu", "base.fmu"))
        group = {g: {k.partition(".")[2]: v for k, v in eff.items() if k.startswith(g + ".")}
                 for g in _GROUP_PARAMS}
        data = copy.deepcopy(w.data)
        fmu_t = data.setdefault("fmu", {})
        if "path" in fmu_t:
            fmu_t["path"] = str(w.fmu_file)
        fmu_t.pop("stop_time", None)
        start = dict(fmu_t.get("start", {}))
        start.update(group["start"])
        if start:
            fmu_t["start"] = start
        bus_t = data.setdefault("bus", {})
        faults = dict(bus_t.get("faults", {}))
        faults.update(group["faults"])
        bus_t["faults"] = faults
        command = eff.get("command")
        ctrl = dict(data.get("controller", {}))
        if command is None:
            command = (w.controller or {}).get("command")
        if command is None and group["args"]:
            raise self.p.err(orig[next(iter(group["args"]))],
                             f"controller arguments need a command: the wiring {w.source.name} "
                             f"has no [controller] command and the spec gives none")
        if command is not None:
            command = [_fill_wiring(part, w.source) for part in command] + _render_args(group["args"])
            ctrl["command"] = command
            if (w.controller or {}).get("cwd"):
                ctrl["cwd"] = w.controller["cwd"]
            data["controller"] = ctrl
        else:
            data.pop("controller", None)
        # the derived wiring, checked as m03 cosim will read it
        try:
            dw = _WiringParser(w.source, data).parse()
        except WiringError as e:
            raise self.p.err(self.where(e, orig, name), str(e)) from None
        duration = eff.get("duration", w.stop_time or DEFAULT_DURATION)
        clock = eff.get("clock", dw.bus.get("clock") or "lockstep")
        seed = eff.get("seed", dw.bus.get("seed"))    # given to m03 cosim either way
        run = RunSpec(name=name, params=params, origins=origins, wiring=w.source, fmu=fmu,
                      duration=float(duration), clock=clock, seed=seed,
                      figures=eff.get("figures", True), command=command, start=start,
                      faults=faults, base=dict(base))
        if self.check_fmu:
            from fmpy import read_model_description
            if fmu not in self._mds:
                try:
                    self._mds[fmu] = read_model_description(str(fmu))
                except Exception as e:   # noqa: BLE001 - fmpy raises several kinds
                    raise self.p.err(orig.get("fmu", "base.wiring"),
                                     f"cannot read the model description of {fmu}: {e}") from None
                self._sha[fmu] = _file_sha256(fmu)
            try:
                bound = dw.bind(model_description=self._mds[fmu])
            except WiringError as e:
                raise self.p.err(self.where(e, orig, name), str(e)) from None
            run.motors = [m.name for m in bound.motors]
            run.fmu_sha256 = self._sha[fmu]
        else:
            run.motors = [m.name for m in dw.motors]
        import tomli_w
        header = (f"# The wiring of sweep run {name!r} ({self.p.source.name}), derived from\n"
                  f"# {w.source}: start values, bus faults and the controller command of the "
                  f"run.\n")
        body = tomli_w.dumps(_plain(data))
        run.wiring_text = header + body
        run.spec_hash = _run_hash(run, body)
        return run

    @staticmethod
    def where(e, orig: dict, name: str) -> str:
        """The spec key behind a wiring error on a derived wiring."""
        key = getattr(e, "key", "") or ""
        m = re.match(r"^fmu\.start\.(.+)$", key)
        if m and f"start.{m.group(1)}" in orig:
            return orig[f"start.{m.group(1)}"]
        if key.startswith("bus"):
            fk = [k for k in orig if k.startswith("faults.")]
            if fk:
                return orig[fk[-1]]
        if key.startswith("controller"):
            for k in ("command", *[k for k in orig if k.startswith("args.")]):
                if k in orig:
                    return orig[k]
        return f"run {name!r}"


def _fill_wiring(part: str, source: Path) -> str:
    """``{wiring}`` and ``{wiring_dir}`` of a controller command: the original wiring's (the
    run's derived wiring lives elsewhere); the other placeholders are left to m03 cosim."""
    esc = lambda s: str(s).replace("{", "{{").replace("}", "}}")   # noqa: E731
    return part.replace("{wiring_dir}", esc(source.parent)).replace("{wiring}", esc(source))


def _render_args(args: dict) -> list[str]:
    """Controller arguments -> ``--NAME VALUE`` (true: ``--NAME`` alone; false: left out; a
    list: the option repeated), in the order given."""
    out = []

    def text(v):
        s = str(v)
        return s.replace("{", "{{").replace("}", "}}")   # m03 cosim formats the command

    for k, v in args.items():
        if v is True:
            out.append(f"--{k}")
        elif v is False:
            continue
        elif isinstance(v, list):
            for x in v:
                out += [f"--{k}", text(x)]
        else:
            out += [f"--{k}", text(v)]
    return out


def _plain(x):
    if isinstance(x, dict):
        return {str(k): _plain(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_plain(v) for v in x]
    return x


def _file_sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _run_hash(run: RunSpec, wiring_body: str) -> str:
    """What decides a run's result: its derived wiring, the FMU's content, duration, clock,
    seed, figures — not the spec's file name nor the run's name. (The controller's and the
    package's code are not in it: ``--force``.)"""
    body = {"version": SPEC_VERSION, "wiring": wiring_body, "fmu_sha256": run.fmu_sha256,
            "duration": run.duration, "clock": run.clock, "seed": run.seed,
            "figures": run.figures}
    return hashlib.sha256(json.dumps(body, sort_keys=True).encode()).hexdigest()[:16]


# --------------------------------------------------------------------------------------------
# the summary table's columns
# --------------------------------------------------------------------------------------------

STATIC_COLUMNS = ("status", "error", "simulated_time_s", "wall_time_s", "real_time_factor",
                  "master_cpu_time_s", "startup_wall_time_s", "frames", "bus_load",
                  "latency_command_to_reply_s.p50", "latency_command_to_reply_s.p99",
                  "latency_command_to_reply_s.max", DEFAULT_METRIC)
TAIL_COLUMNS = ("participants.controller.exit", "run_wall_s", "worker")


def known_columns(runs) -> list[str]:
    cols = list(STATIC_COLUMNS) + list(TAIL_COLUMNS)
    for r in runs:
        for m in getattr(r, "motors", []):
            for k in ("rms_rad", "max_abs_rad", "samples"):
                c = f"tracking.{m}.{k}"
                if c not in cols:
                    cols.append(c)
    return cols


# --------------------------------------------------------------------------------------------
# one run, in a Dask worker
# --------------------------------------------------------------------------------------------

# m03 cosim; SIGINT (run_timeout, the worker's death) raises KeyboardInterrupt in it even where
# the worker was started with SIGINT ignored (a background job of a non-interactive shell); it
# ends as `m03 cosim` does (cosim.end_process: an FMU's exit code cannot fail a finished run)
_COSIM_MAIN = ("import signal, sys; signal.signal(signal.SIGINT, signal.default_int_handler); "
               "from can_emulator.cosim import end_process, main; "
               "end_process(main(sys.argv[1:]))")
# the run's environment beyond the worker's: one BLAS/OpenMP thread (numpy's reductions then do
# not depend on the worker's thread settings) and a fixed hash seed
RUN_ENV = {"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1",
           "PYTHONHASHSEED": "0", "PYTHONUNBUFFERED": "1"}
STOP_GRACE = 30.0   # wall s between SIGINT and SIGKILL when a run overstays run_timeout


def _prctl():
    """libc's prctl, looked up in the parent (the child between fork and exec only calls it)."""
    try:
        import ctypes
        return ctypes.CDLL(None, use_errno=True).prctl
    except (OSError, AttributeError):
        return None


_PRCTL = _prctl() if sys.platform.startswith("linux") else None
if _PRCTL is not None:   # prctl(PR_SET_PDEATHSIG = 1, SIGINT = 2): unsigned long arguments
    import ctypes as _ct
    _PDEATHSIG_ARGS = (_ct.c_int(1), *(_ct.c_ulong(v) for v in (2, 0, 0, 0)))


def _die_with_parent() -> None:
    """In the run's process before exec: SIGINT when the worker dies (Linux prctl
    PR_SET_PDEATHSIG = 1), so a dead worker leaves no run behind; elsewhere nothing (the run
    then outlives a killed worker; the run lock still keeps a second attempt waiting)."""
    if _PRCTL is not None:
        _PRCTL(*_PDEATHSIG_ARGS)


def _write_json_atomic(path: Path, obj) -> None:
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(json.dumps(obj, indent=1, allow_nan=True, default=str))
    os.replace(tmp, path)


def _lock(out: Path, name: str):
    """An exclusive lock on ``OUT/runs/.NAME.lock`` (blocks while another attempt of the run,
    e.g. one whose worker died, still runs: its process holds the lock too)."""
    import fcntl
    runs = out / "runs"
    runs.mkdir(parents=True, exist_ok=True)
    fd = os.open(runs / f".{name}.lock", os.O_RDWR | os.O_CREAT, 0o644)
    fcntl.flock(fd, fcntl.LOCK_EX)
    return fd


def _clear_run_folder(run_dir: Path) -> str | None:
    """Remove a previous attempt's run folder; refuse a folder that is not one."""
    import shutil
    if not run_dir.exists():
        return None
    if not run_dir.is_dir():
        return f"{run_dir} exists and is not a folder"
    names = {p.name for p in run_dir.iterdir()}
    if names and not names & {MARKER, "summary.json", "signals.columns.json"}:
        return f"{run_dir}: a non-empty folder that is not a run folder; not touched"
    shutil.rmtree(run_dir)
    return None


def execute_run(task: dict) -> dict:
    """Run one co-simulation (``m03 cosim`` as a subprocess) and write its completion marker
    ``OUT/runs/NAME/sweep_run.json`` last. Runs in a Dask worker (or anywhere); never raises for
    a failed run: the marker (also returned) has ``status`` ``ok`` / ``ended_early`` / ``failed``
    and the ``error``."""
    import socket
    import subprocess
    out = Path(task["out"])
    name = task["name"]
    run_dir = out / "runs" / name
    t0 = time.time()
    marker = {"name": name, "spec_hash": task["spec_hash"], "params": task["params"],
              "token": task.get("token"), "status": "failed", "error": None, "returncode": None,
              "worker": task.get("worker") or _worker_address(), "host": socket.gethostname(),
              "started_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(t0))}
    for f in task["needs"]:
        if not Path(f).exists():
            marker["error"] = (f"{f} not found on worker {marker['worker']} ({marker['host']}): "
                               f"the workers need the sweep's files at the same paths "
                               f"(a shared filesystem; SWEEP.md)")
            return _record_failure(run_dir, marker, t0)
    fd = _lock(out, name)
    try:
        prev = read_marker(run_dir)
        if prev and (prev.get("token") == task.get("token") or (
                not task.get("force") and prev.get("spec_hash") == task["spec_hash"]
                and prev.get("status") == "ok")):
            return prev     # another attempt of this task (Dask recomputes a result it lost
                            # with a dead worker) or of this run already finished it
        problem = _clear_run_folder(run_dir)
        if problem:
            marker["error"] = problem
            marker["run_wall_s"] = time.time() - t0
            return marker        # a foreign folder: nothing written into it
        wiring_file = out / "wirings" / f"{name}.toml"
        wiring_file.parent.mkdir(parents=True, exist_ok=True)
        wiring_file.write_text(task["wiring_text"])
        argv = [sys.executable, "-c", _COSIM_MAIN,
                *task["cosim_args_head"], "--wiring", str(wiring_file), "--out", str(run_dir)]
        marker["cosim_command"] = ["m03", "cosim", *argv[3:]]
        env = dict(os.environ, **RUN_ENV)
        env.pop("M03_CAN_DIR", None)
        timeout = task.get("run_timeout")
        try:
            proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                    cwd=task["cwd"], env=env, pass_fds=(fd,),
                                    preexec_fn=_die_with_parent if _PRCTL else None, text=True)
        except OSError as e:
            marker["error"] = f"cannot start m03 cosim: {e}"
            return _record_failure(run_dir, marker, t0)
        timed_out = False
        try:
            text, _ = proc.communicate(timeout=timeout)
        except subprocess.TimeoutExpired:
            import signal
            timed_out = True
            proc.send_signal(signal.SIGINT)       # m03 cosim then writes what it has
            try:
                text, _ = proc.communicate(timeout=STOP_GRACE)
            except subprocess.TimeoutExpired:
                proc.kill()
                text, _ = proc.communicate()
        rc = proc.returncode
        marker["returncode"] = rc
        run_dir.mkdir(parents=True, exist_ok=True)
        (run_dir / "cosim.out").write_text(text or "")
        summary = _read_summary(run_dir)
        tail = [ln for ln in (text or "").strip().splitlines() if ln.strip()]
        if timed_out:
            marker["error"] = (f"stopped after run_timeout = {timeout:g} wall s"
                               + (f" ({summary.get('reason')})" if summary.get("reason") else ""))
        elif rc in (0, 1) and summary:
            marker["status"] = summary.get("status", "failed")
            if marker["status"] != "ok":
                marker["error"] = summary.get("reason") or f"m03 cosim exit {rc}"
        elif rc == 2:
            marker["error"] = next((ln for ln in tail if ln.startswith("m03 cosim:")),
                                   tail[-1] if tail else "m03 cosim could not start (exit 2)")
        else:
            import signal
            how = (f"killed by signal {signal.Signals(-rc).name}" if rc < 0
                   else f"exited with code {rc}")
            marker["error"] = f"m03 cosim {how}" + (f": {tail[-1]}" if tail else "")
        import shutil
        shutil.copyfile(wiring_file, run_dir / "sweep_wiring.toml")
        marker["run_wall_s"] = time.time() - t0
        _write_json_atomic(run_dir / MARKER, marker)     # last: the run is complete
        return marker
    finally:
        os.close(fd)


def _worker_address() -> str | None:
    try:
        from distributed import get_worker
        return get_worker().address
    except (ImportError, ValueError):
        return None


def _record_failure(run_dir: Path, marker: dict, t0: float) -> dict:
    """A run that did not get as far as m03 cosim: its folder gets the marker with the error."""
    marker["run_wall_s"] = time.time() - t0
    try:
        run_dir.mkdir(parents=True, exist_ok=True)
        _write_json_atomic(run_dir / MARKER, marker)
    except OSError as e:
        marker["error"] += f" (and its run folder could not be written: {e})"
    return marker


def _read_summary(run_dir: Path) -> dict:
    try:
        return json.loads((run_dir / "summary.json").read_text())
    except (OSError, ValueError):
        return {}


def read_marker(run_dir: Path) -> dict | None:
    try:
        m = json.loads((Path(run_dir) / MARKER).read_text())
        return m if isinstance(m, dict) else None
    except (OSError, ValueError):
        return None


def is_complete(run: RunSpec, out: Path) -> bool:
    """The run's folder holds this very run (same spec hash), ended ``ok``."""
    m = read_marker(Path(out) / "runs" / run.name)
    return bool(m) and m.get("spec_hash") == run.spec_hash and m.get("status") == "ok"


def make_task(sweep: Sweep, run: RunSpec, out: Path, force: bool = False) -> dict:
    """What a worker needs for one run (plain data: it travels to the worker). ``token`` names
    this submission: an attempt that finds its own token in the marker does not run again."""
    head = run.cosim_args(Path("-"), Path("-"))
    # --wiring and --out are the worker's to add
    head = [a for i, a in enumerate(head) if a not in ("--wiring", "--out") and
            (i == 0 or head[i - 1] not in ("--wiring", "--out"))]
    needs = [str(run.fmu), str(run.wiring), str(sweep.source.parent)]
    return {"name": run.name, "out": str(Path(out).resolve()), "spec_hash": run.spec_hash,
            "params": run.params, "wiring_text": run.wiring_text, "cosim_args_head": head,
            "cwd": str(sweep.source.parent), "run_timeout": sweep.run_timeout, "needs": needs,
            "force": force, "token": os.urandom(8).hex()}


# --------------------------------------------------------------------------------------------
# the sweep, from the client
# --------------------------------------------------------------------------------------------

@dataclass
class SweepResult:
    out: Path
    rows: list                   # one per run, in the spec's order (summary.csv)
    ran: list                    # names run this time
    skipped: list                # names already complete (not run again)

    @property
    def failed(self) -> list:
        return [r["name"] for r in self.rows if r.get("status") != "ok"]


def _cluster(scheduler: str | None, workers: int):
    """A Client: to ``scheduler`` when given, else on a new LocalCluster of ``workers`` worker
    processes with one thread each (one co-simulation at a time per worker)."""
    import dask
    from distributed import Client, LocalCluster
    if scheduler:
        try:
            return Client(scheduler, timeout="20s"), None
        except (OSError, TimeoutError) as e:
            raise SpecError(scheduler, "", f"cannot reach the Dask scheduler: {e}") from None
    with dask.config.set({"distributed.scheduler.allowed-failures": 1,
                          "distributed.worker.daemon": True}):
        cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                               dashboard_address=None, silence_logs=40)
        return Client(cluster), cluster


def run_sweep(sweep: Sweep, out, scheduler: str | None = None, workers: int | None = None,
              progress: bool = True, force: bool = False, only=None, client=None,
              log=None) -> SweepResult:
    """Run every run of ``sweep`` not already complete in ``out`` (``force``: all; ``only``: the
    named ones) on Dask, then write the table and the figures across all runs."""
    out = Path(out).resolve()
    if out.exists() and not out.is_dir():
        raise SpecError(out, "--out", "exists and is not a folder")
    if out.is_dir() and any(out.iterdir()) and not (out / "sweep.json").exists():
        raise SpecError(out, "--out", "a non-empty folder that is not a sweep folder (no "
                                      "sweep.json); give a new or empty folder")
    out.mkdir(parents=True, exist_ok=True)
    log = log or (lambda s: print(s, file=sys.stderr, flush=True))
    if only:
        unknown = [n for n in only if n not in {r.name for r in sweep.runs}]
        if unknown:
            raise SpecError(sweep.source, "", f"--only: no run named {unknown[0]!r}"
                                              f"{_suggest(unknown[0], [r.name for r in sweep.runs])}")
    _write_json_atomic(out / "sweep.json", {
        "spec": str(sweep.source), "spec_sha256": sweep.text_sha256, "name": sweep.name,
        "swept": sweep.swept,
        "runs": [{"name": r.name, "params": r.params, "spec_hash": r.spec_hash,
                  "fmu": str(r.fmu), "wiring": str(r.wiring)} for r in sweep.runs]})
    todo, skipped = [], []
    for r in sweep.runs:
        if only and r.name not in only:
            continue
        (skipped if (not force and is_complete(r, out)) else todo).append(r)
    if skipped:
        log(f"m03 sweep: {len(skipped)} run(s) already complete in {out}, not run again: "
            f"{', '.join(r.name for r in skipped[:8])}{' ...' if len(skipped) > 8 else ''}")
    results = {}
    if todo:
        results = _dispatch(sweep, todo, out, scheduler, workers or sweep.workers, progress,
                            client, log, force)
    rows = [summary_row(r, out, results.get(r.name), sweep.swept) for r in sweep.runs]
    write_table(sweep, rows, out)
    try:
        write_sweep_figures(sweep, rows, out)
    except Exception as e:   # noqa: BLE001 - figures must not lose the table
        log(f"m03 sweep: figures: {type(e).__name__}: {e}")
    return SweepResult(out, rows, [r.name for r in todo], [r.name for r in skipped])


def _dispatch(sweep, todo, out, scheduler, workers, progress, client, log, force) -> dict:
    """Submit the runs, follow them as they complete; {name: marker} of every run."""
    from distributed import as_completed
    results = {}
    own = client is None
    cluster = None
    if own:
        client, cluster = _cluster(scheduler, min(workers, len(todo)))
    bar = None
    try:
        where = scheduler or f"LocalCluster, {min(workers, len(todo))} worker(s)"
        log(f"m03 sweep: {len(todo)} run(s) on {where} (dask {_dask_version()})")
        futures = {}
        for r in todo:
            f = client.submit(execute_run, make_task(sweep, r, out, force), pure=False,
                              key=f"m03-run-{r.name}-{os.urandom(4).hex()}")
            futures[f] = r
        if progress:
            from tqdm import tqdm
            bar = tqdm(total=len(futures), unit="run", disable=None, file=sys.stderr,
                       desc="m03 sweep")
        done, total = 0, len(futures)
        for f in as_completed(list(futures)):
            r = futures.pop(f)
            try:
                m = f.result()
            except Exception as e:   # noqa: BLE001 - e.g. KilledWorker: the worker died
                m = _client_failure(r, out, _task_error(e))
            f.release()   # done: a worker dying later must not make Dask recompute it
            results[r.name] = m
            done += 1
            line = (f"[{done}/{total}] {r.name}: {m.get('status')}"
                    + (f" ({m['error']})" if m.get("error") else "")
                    + (f", {m['run_wall_s']:.1f} s" if m.get("run_wall_s") else ""))
            if bar is not None and not bar.disable:
                bar.write(line, file=sys.stderr)
                bar.update(1)
            else:
                log(line)
    finally:
        if bar is not None:
            bar.close()
        if own:
            client.close()
            if cluster is not None:
                cluster.close()
    return results


def _task_error(e: BaseException) -> str:
    """A Dask task's exception as one line (KilledWorker's text runs over several)."""
    text = " ".join(str(e).split())
    first = text.split(". ")[0]
    if type(e).__name__ == "KilledWorker":
        m = re.search(r"last worker that attempt\w* to run the task was (\S+)", text)
        first += f" (the last one: {m.group(1).rstrip('.')})" if m else ""
    return f"{type(e).__name__}: {first}"


def _client_failure(run: RunSpec, out: Path, error: str) -> dict:
    """A run whose task failed in Dask (its worker died, it could not be sent...): the marker
    with the error is written from here, once no attempt of it runs any more (the lock)."""
    run_dir = out / "runs" / run.name
    marker = {"name": run.name, "spec_hash": run.spec_hash, "params": run.params,
              "status": "failed", "error": error, "returncode": None, "worker": None}
    try:
        fd = _lock(out, run.name)
    except OSError as e:
        marker["error"] += f" (its run folder could not be written: {e})"
        return marker
    try:
        prev = read_marker(run_dir)
        if prev and prev.get("spec_hash") == run.spec_hash and prev.get("status") == "ok":
            return prev       # an attempt finished after all
        run_dir.mkdir(parents=True, exist_ok=True)
        _write_json_atomic(run_dir / MARKER, marker)
    except OSError as e:
        marker["error"] += f" (its run folder could not be written: {e})"
    finally:
        os.close(fd)
    return marker


def _dask_version() -> str:
    try:
        import dask
        import distributed
        return f"{dask.__version__}, distributed {distributed.__version__}"
    except ImportError:
        return "?"


# --------------------------------------------------------------------------------------------
# the table across runs
# --------------------------------------------------------------------------------------------

def _flatten(d: dict, prefix: str, out: dict, skip=()) -> None:
    for k, v in d.items():
        key = f"{prefix}{k}"
        if key in skip:
            continue
        if isinstance(v, dict):
            _flatten(v, key + ".", out, skip)
        elif isinstance(v, (int, float, str, bool)) or v is None:
            out[key] = v


def effective_param(run: RunSpec, path: str):
    """The value a run has for a parameter, set by it or not: its own, the base's, or the
    wiring's (start values, faults); None where only the FMU or the program knows it."""
    if path in run.params:
        return run.params[path]
    head, _, sub = path.partition(".")
    if head == "start":
        return run.start.get(sub)
    if head == "faults":
        return run.faults.get(sub)
    if head in ("wiring", "fmu"):
        return str(getattr(run, head))
    if head in ("duration", "clock", "seed", "figures", "command"):
        return getattr(run, head)
    return run.base.get(path)


def summary_row(run: RunSpec, out: Path, result: dict | None = None, swept=None) -> dict:
    """One run's row: name, parameters (``swept``: these, each with the value the run has,
    set by it or not; default: the run's own), status, error and the scalars of its
    summary.json (``tracking.<motor>.rms_rad`` ..., the mean of the motors' RMS as
    ``tracking_rms_mean_rad``). ``result``: the marker its task returned, for a run that could
    write none (its folder was not a run folder)."""
    run_dir = Path(out) / "runs" / run.name
    row = {"name": run.name}
    for k in (swept if swept is not None else run.params):
        v = effective_param(run, k)
        row[k] = v if isinstance(v, (int, float, str, bool)) or v is None else \
            json.dumps(v, sort_keys=True)
    m = read_marker(run_dir) or result
    if m is None:
        row.update(status="not run", error=None)
        return row
    if m.get("spec_hash") != run.spec_hash:
        row.update(status="stale", error=f"the run folder holds another spec of this run "
                                         f"(hash {m.get('spec_hash')}, now {run.spec_hash})")
        return row
    row["status"] = m.get("status")
    row["error"] = m.get("error")
    s = _read_summary(run_dir) if (run_dir / "summary.json").exists() else {}
    metrics = {}
    _flatten({k: v for k, v in s.items() if k not in ("status", "ended_early", "reason", "fmu",
                                                      "files", "problems", "participants")},
             "", metrics)
    ctrl = (s.get("participants") or {}).get("controller") or {}
    if "exit" in ctrl:
        metrics["participants.controller.exit"] = ctrl["exit"]
    rms = [t["rms_rad"] for t in (s.get("tracking") or {}).values()
           if isinstance(t, dict) and t.get("samples")]
    if rms:
        metrics[DEFAULT_METRIC] = float(sum(rms) / len(rms))
    metrics["run_wall_s"] = m.get("run_wall_s")
    metrics["worker"] = m.get("worker")
    row.update(metrics)
    return row


def _columns(sweep: Sweep, rows: list) -> list[str]:
    cols = ["name", *sweep.swept, "status"]
    order = [c for c in STATIC_COLUMNS if c not in ("status", "error")]
    seen = set(cols) | {"error"} | set(order) | set(TAIL_COLUMNS)
    rest = []
    for r in rows:
        for k in r:
            if k not in seen:
                rest.append(k)
                seen.add(k)
    present = {k for r in rows for k in r}
    cols += [c for c in order if c in present]
    tracking = sorted(c for c in rest if c.startswith("tracking."))
    cols += tracking + [c for c in rest if c not in tracking]
    cols += [c for c in TAIL_COLUMNS if c in present] + ["error"]
    return cols


def _cell(v) -> str:
    if v is None:
        return ""
    if isinstance(v, float):
        return f"{v:.6g}"
    return str(v)


def write_table(sweep: Sweep, rows: list, out: Path) -> list[str]:
    """``OUT/summary.csv`` (every column) and ``OUT/summary.md`` (the main columns, one row per
    run, a failed run's error below the table)."""
    cols = _columns(sweep, rows)
    with open(out / "summary.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(cols)
        for r in rows:
            w.writerow([_cell(r.get(c)) for c in cols])
    motors_rms = [c for c in cols if c.startswith("tracking.") and c.endswith(".rms_rad")]
    md_cols = ["name", *sweep.swept, "status", "simulated_time_s", "wall_time_s",
               "real_time_factor", DEFAULT_METRIC, *motors_rms]
    if sweep.metric not in md_cols:
        md_cols.append(sweep.metric)
    md_cols = [c for c in md_cols if c in cols]
    n_ok = sum(r.get("status") == "ok" for r in rows)
    lines = [f"# Sweep {sweep.name}", "",
             f"Spec `{sweep.source}` (sha256 {sweep.text_sha256[:12]}): {len(rows)} runs, "
             f"{n_ok} ok, {len(rows) - n_ok} not ok. Every column: `summary.csv`; each run's "
             f"folder: `runs/<name>/`.", "",
             "| " + " | ".join(md_cols) + " |", "|" + "---|" * len(md_cols)]
    esc = lambda s: s.replace("|", "\\|").replace("\n", " ")   # noqa: E731
    for r in rows:
        lines.append("| " + " | ".join(esc(_cell(r.get(c))) for c in md_cols) + " |")
    bad = [r for r in rows if r.get("status") != "ok"]
    if bad:
        lines += ["", "## Runs not ok", ""]
        lines += [f"- `{r['name']}` ({r.get('status')}): {esc(_cell(r.get('error')))}" for r in bad]
    (out / "summary.md").write_text("\n".join(lines) + "\n")
    return cols


# --------------------------------------------------------------------------------------------
# figures across runs
# --------------------------------------------------------------------------------------------

def _num(v):
    if isinstance(v, bool) or v is None:
        return None
    if isinstance(v, (int, float)) and math.isfinite(v):
        return float(v)
    return None


def default_figures(sweep: Sweep, rows: list) -> list[FigureSpec]:
    """Without ``[[figure]]`` tables: the sweep's metric against each parameter that takes two or
    more values."""
    figs = []
    for p in sweep.swept:
        vals = {json.dumps(r.get(p), sort_keys=True, default=str) for r in rows}
        if len(vals) >= 2:
            slug = re.sub(r"[^A-Za-z0-9._-]+", "-", p)
            figs.append(FigureSpec(file=f"{sweep.metric}_vs_{slug}.png", x=p, y=sweep.metric))
    return figs


def write_sweep_figures(sweep: Sweep, rows: list, out: Path) -> list[str]:
    figs = sweep.figures or default_figures(sweep, rows)
    if not figs:
        return []
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fdir = out / "figures"
    fdir.mkdir(exist_ok=True)
    written = []
    ok = [r for r in rows if r.get("status") == "ok"]
    for fs in figs:
        fig, ax = plt.subplots(figsize=(6.4, 4.2))
        groups = {}
        for r in ok:
            groups.setdefault(_cell(r.get(fs.group)) if fs.group else "", []).append(r)
        xs_all = [r.get(fs.x) for r in ok]
        categorical = any(_num(x) is None for x in xs_all)
        cats = list(dict.fromkeys(_cell(x) for x in xs_all))
        # lines only where nothing else varies within a group
        others = [p for p in sweep.swept if p not in (fs.x, fs.group)]
        for g, rs in groups.items():
            pts = []
            for r in rs:
                y = _num(r.get(fs.y))
                if y is None:
                    continue
                x = cats.index(_cell(r.get(fs.x))) if categorical else _num(r.get(fs.x))
                pts.append((x, y))
            pts.sort()
            if not pts:
                continue
            varies = any(len({_cell(r.get(p)) for r in rs}) > 1 for p in others)
            ax.plot([p[0] for p in pts], [p[1] for p in pts], "o" if varies else "o-",
                    label=(f"{fs.group} = {g}" if fs.group else None))
        if categorical:
            labels = [c if len(c) <= 24 else c[:21] + "..." for c in cats]
            ax.set_xticks(range(len(cats)), labels, rotation=30, ha="right")
        ax.set_xlabel(fs.xlabel or fs.x)
        ax.set_ylabel(fs.ylabel or fs.y)
        if fs.logx and not categorical:
            ax.set_xscale("log")
        if fs.logy:
            ax.set_yscale("log")
        n_bad = len(rows) - len(ok)
        ax.set_title((fs.title or f"{fs.y} vs {fs.x}") + (f" ({n_bad} run(s) not ok left out)"
                                                           if n_bad else ""), fontsize=10)
        if fs.group:
            ax.legend(fontsize=8)
        ax.grid(alpha=0.3)
        fig.tight_layout()
        fig.savefig(fdir / fs.file, dpi=110)
        plt.close(fig)
        written.append(f"figures/{fs.file}")
    return written


# --------------------------------------------------------------------------------------------
# command line: m03 sweep
# --------------------------------------------------------------------------------------------

def _parser():
    import argparse
    p = argparse.ArgumentParser(
        prog="m03 sweep",
        description="Run a set of independent co-simulations (a sweep spec, TOML: "
                    "can_emulator/SWEEP.md) on dask.distributed: a LocalCluster on this machine, "
                    "or an existing cluster. Each run gets its own run folder OUT/runs/NAME; "
                    "OUT/summary.csv, OUT/summary.md and OUT/figures/ go across the runs. Runs "
                    "already complete in OUT (same run spec, status ok) are not run again.")
    p.add_argument("spec", help="the sweep spec (TOML)")
    p.add_argument("--out", required=True, type=Path, help="the sweep's folder")
    p.add_argument("--scheduler", default=None, metavar="ADDRESS",
                   help="an existing Dask scheduler (tcp://host:8786); default: a LocalCluster")
    p.add_argument("--workers", type=int, default=None,
                   help="LocalCluster worker processes (default: the spec's [sweep] workers, "
                        f"else {DEFAULT_WORKERS})")
    p.add_argument("--force", action="store_true", help="run every run again, complete or not")
    p.add_argument("--only", action="append", default=None, metavar="NAME",
                   help="run only this run (repeatable); the table still lists all")
    p.add_argument("--list", action="store_true",
                   help="check the spec, print the runs (name, parameters, complete or not) "
                        "and exit")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    return p


def main(argv: list[str] | None = None) -> int:
    """``m03 sweep``: independent co-simulations from a sweep spec on Dask, one table across the runs.

    Exit 0 when every run is ok, 1 when some are not (the table says why), 2 when the spec is
    bad (one line on stderr; nothing run), 130 when interrupted."""
    args = _parser().parse_args(argv)
    if args.workers is not None and args.workers < 1:
        print(f"m03 sweep: --workers {args.workers}: must be >= 1", file=sys.stderr)
        return 2
    try:
        sweep = load_spec(args.spec)
    except SpecError as e:
        print(f"m03 sweep: {e}", file=sys.stderr)
        return 2
    if args.list:
        for r in sweep.runs:
            done = "complete" if is_complete(r, args.out) else "to run"
            ps = ", ".join(f"{k}={v!r}" for k, v in r.params.items())
            print(f"{r.name}\t{done}\t{ps}")
        return 0
    try:
        res = run_sweep(sweep, args.out, scheduler=args.scheduler, workers=args.workers,
                        progress=not args.no_progress, force=args.force, only=args.only)
    except SpecError as e:
        print(f"m03 sweep: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"m03 sweep: interrupted; the finished runs' folders in {args.out} are kept "
              f"(the same command runs the rest and writes the table)", file=sys.stderr)
        return 130
    n = len(res.rows)
    print(f"m03 sweep: {n - len(res.failed)}/{n} runs ok ({len(res.ran)} run now, "
          f"{len(res.skipped)} already complete); table {res.out / 'summary.md'}")
    for r in res.rows:
        if r.get("status") != "ok":
            print(f"  {r['name']}: {r.get('status')}: {r.get('error')}")
    return 0 if not res.failed else 1


if __name__ == "__main__":
    sys.exit(main())
