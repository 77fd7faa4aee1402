"""Run an experiment list (the sweep spec format of ``m03 sweep``) one run after another, without
Dask: ``python -m m03_ctrl.experiments.run m03_ctrl/experiments/squat.toml --out results/squat
[--only NAME ...] [--fmu FILE] [--duration S]``.

Each run is an ``m03 cosim`` subprocess (the master, the nodes and the FMU in it, the controller
in its own process) into ``OUT/<name>/`` (``--flat``: OUT itself); its wiring is the spec's base
wiring with the run's ``start`` values added to ``[fmu.start]`` and its ``args`` appended to the
controller command (``--NAME VALUE``). After the run the folder gets that wiring
(``experiment_wiring.toml``) and ``experiment.json``: the run's name and parameters
(``start.*``, ``args.*``: the ``params`` of ``m03 sweep``'s ``sweep_run.json``), which
``m03 report`` reads. A failed run is recorded and the others go on (exit status 1 at the end). Only the parts of the spec
format this list uses are read: ``[base] wiring / duration / seed / args / start``, ``[[run]]
name / args / start``; anything else is refused with its key named. ``m03 sweep SPEC --out DIR``
runs the same spec in parallel on dask.distributed.

This script imports neither the emulator nor the plant (it only starts ``m03 cosim``): the
controller package keeps its rooms.
"""
from __future__ import annotations

import argparse
import importlib.util
import json
import subprocess
import tempfile
import sys
import tomllib
from pathlib import Path

BASE_KEYS = {"wiring", "duration", "seed", "args", "start"}
RUN_KEYS = {"name", "args", "start"}


class SpecError(ValueError):
    pass


def _wirings_dir() -> Path:
    spec = importlib.util.find_spec("can_emulator")          # located, not imported
    return Path(next(iter(spec.submodule_search_locations))) / "wirings"


def load(path: Path) -> tuple[dict, list[dict]]:
    try:
        raw = tomllib.loads(path.read_text())
    except (OSError, tomllib.TOMLDecodeError) as exc:
        raise SpecError(f"{path}: {exc}") from None
    unknown = set(raw) - {"sweep", "base", "run"}
    if unknown:
        raise SpecError(f"{path}: {', '.join(sorted(unknown))}: not read by this runner (use m03 sweep)")
    base = raw.get("base", {})
    bad = set(base) - BASE_KEYS
    if bad:
        raise SpecError(f"{path}: base.{sorted(bad)[0]}: not read by this runner (use m03 sweep)")
    runs = raw.get("run", [])
    names = set()
    for i, r in enumerate(runs):
        bad = set(r) - RUN_KEYS
        if bad:
            raise SpecError(f"{path}: run[{i}].{sorted(bad)[0]}: not read by this runner")
        if "name" not in r:
            raise SpecError(f"{path}: run[{i}].name is missing")
        if r["name"] in names:
            raise SpecError(f"{path}: run[{i}].name {r['name']!r} given twice")
        names.add(r["name"])
    return base, runs


def wiring_path(ref: str, spec_path: Path) -> Path:
    p = (spec_path.parent / ref)
    if p.is_file():
        return p
    shipped = _wirings_dir() / f"{ref}.toml"
    if shipped.is_file():
        return shipped
    raise SpecError(f"{spec_path}: base.wiring {ref!r}: no such file or shipped wiring")


def render_args(args: dict) -> list[str]:
    out = []
    for k, v in args.items():
        for x in (v if isinstance(v, list) else [v]):
            out += [f"--{k}", str(x)]
    return out


def derived_wiring(src: Path, start: dict, args: dict) -> str:
    import tomli_w
    data = tomllib.loads(src.read_text())
    fmu = data.setdefault("fmu", {})
    fmu["start"] = {**fmu.get("start", {}), **start}
    if args:
        ctrl = data.setdefault("controller", {})
        if "command" not in ctrl:
            raise SpecError(f"{src}: the wiring has no [controller] command to append arguments to")
        cmd = ctrl["command"]
        cmd = cmd.split() if isinstance(cmd, str) else list(cmd)
        ctrl["command"] = cmd + render_args(args)
        ctrl.pop("cwd", None)
    return (f"# derived from {src} by m03_ctrl.experiments.run: start values and controller "
            f"arguments of the run\n" + tomli_w.dumps(data))


def run_parameters(base: dict, run: dict) -> tuple[dict, dict]:
    """A run's start values and controller arguments: the base's, the run's over them."""
    return ({**base.get("start", {}), **run.get("start", {})},
            {**base.get("args", {}), **run.get("args", {})})


def run_wiring(spec: Path, name: str) -> str:
    """The wiring the run ``name`` of ``spec`` is made with (the text main writes for it)."""
    base, runs = load(spec)
    run = next((r for r in runs if r["name"] == name), None)
    if run is None:
        raise SpecError(f"{spec}: no run named {name!r}")
    return derived_wiring(wiring_path(base.get("wiring", "m03"), spec), *run_parameters(base, run))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m m03_ctrl.experiments.run", description=__doc__.split("\n\n")[0])
    ap.add_argument("spec", type=Path)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--only", nargs="*", default=None, help="run only these names")
    ap.add_argument("--fmu", default=None, help="the FMU (default: the wiring's model, built by m03 cosim)")
    ap.add_argument("--duration", type=float, default=None, help="override the base duration")
    ap.add_argument("--flat", action="store_true",
                    help="with one run (--only NAME): OUT is its run folder (make demo)")
    ap.add_argument("--cpu", default=None, metavar="N|auto",
                    help="m03 cosim --cpu: the master and the controller on that one CPU")
    ap.add_argument("--m03", default=str(Path(sys.executable).with_name("m03")),
                    help="the m03 command (default: next to this interpreter)")
    a = ap.parse_args(argv)
    try:
        base, runs = load(a.spec)
        src = wiring_path(base.get("wiring", "m03"), a.spec)
    except SpecError as exc:
        print(f"m03_ctrl.experiments.run: {exc}", file=sys.stderr)
        return 2
    if a.only is not None:
        unknown = set(a.only) - {r["name"] for r in runs}
        if unknown:
            print(f"m03_ctrl.experiments.run: --only {sorted(unknown)}: not in {a.spec}", file=sys.stderr)
            return 2
        runs = [r for r in runs if r["name"] in a.only]
    if a.flat and len(runs) != 1:
        print("m03_ctrl.experiments.run: --flat needs exactly one run (--only NAME)", file=sys.stderr)
        return 2
    a.out.mkdir(parents=True, exist_ok=True)
    failed = []
    for r in runs:
        start, args = run_parameters(base, r)
        run_dir = a.out if a.flat else a.out / r["name"]
        with tempfile.TemporaryDirectory(prefix="m03_experiment_") as tmp:
            w = Path(tmp) / f"{r['name']}.toml"
            text = derived_wiring(src, start, args)
            w.write_text(text)
            cmd = [a.m03, "cosim", "--wiring", str(w), "--out", str(run_dir),
                   "--duration", str(a.duration or base.get("duration", 6.0)), "--no-progress"]
            if "seed" in base:
                cmd += ["--seed", str(base["seed"])]
            if a.fmu:
                cmd += ["--fmu", a.fmu]
            if a.cpu is not None:
                cmd += ["--cpu", a.cpu]
            print(f"== {r['name']}: {' '.join(cmd)}", flush=True)
            rc = subprocess.call(cmd)
        params = {**{f"start.{k}": v for k, v in start.items()},
                  **{f"args.{k}": v for k, v in args.items()}}
        if run_dir.is_dir() and (run_dir / "summary.json").exists():
            # what the run was given, beside what it recorded
            (run_dir / "experiment.json").write_text(json.dumps(
                {"name": r["name"], "spec": str(a.spec), "params": params, "returncode": rc}, indent=1))
            (run_dir / "experiment_wiring.toml").write_text(text)
        if rc != 0:
            failed.append(r["name"])
            print(f"== {r['name']}: m03 cosim exit {rc} (recorded; the others go on)", flush=True)
    if failed:
        print(f"m03_ctrl.experiments.run: {len(failed)} of {len(runs)} runs failed: {', '.join(failed)}",
              file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
