"""`m03 ident --plant PLANT --data LOG --columns MAP.toml [--params P.toml] --out DIR`."""
from __future__ import annotations

import argparse
import json
import sys

from .errors import IdentError
from .loop import MAX_STEPS


def main(argv: list[str] | None = None) -> int:
    """``m03 ident``: fit a plant to a measured log and trace the residual to the effect the model lacks."""
    ap = argparse.ArgumentParser(
        prog="m03 ident",
        description="Fit a plant to a measured log, trace the held-out residual to the effect(s) of the "
                    "effect library the model lacks, add what pays, and report the error before/after.")
    ap.add_argument("--plant", required=True,
                    help="framework plant (joint_bench, simple_pendulum, double_pendulum, m03) or a model "
                         "file (.py defining build(params=None, effects=()) -> PlantModel)")
    ap.add_argument("--data", required=True, help="log: CSV with a time column, or a python-can log "
                                                  "(.log/.asc/.blf) decoded with the map's DBC")
    ap.add_argument("--columns", required=True, help="column map (TOML): which column is which model signal, unit")
    ap.add_argument("--params", help="plant parameter file (known or starting values)")
    ap.add_argument("--out", required=True, help="output folder (report.json, report.md, figures)")
    ap.add_argument("--write-params", help="write the final model (parameters and added effects) to this "
                                           "parameter file, from which the plant/FMU can be rebuilt")
    ap.add_argument("--max-steps", type=int, default=None,
                    help=f"at most this many effects added (default: the map's [fit] max_steps, else "
                         f"{MAX_STEPS}); when the cap ends the loop the report says so")
    ap.add_argument("--no-figures", action="store_true", help="skip the matplotlib figures")
    ap.add_argument("-q", "--quiet", action="store_true")
    a = ap.parse_args(argv)
    from .run import run

    log = (lambda s: None) if a.quiet else (lambda s: print(s, file=sys.stderr))
    try:
        rep = run(a.plant, a.data, a.columns, params=a.params, out=a.out, write_params=a.write_params,
                  max_steps=a.max_steps, figures=not a.no_figures, log=log)
    except IdentError as e:
        print(f"m03 ident: error: {type(e).__name__}: {e}", file=sys.stderr)
        return 2
    summary = {"effects_added": [f"{s['effect']}@{s['where']}" for s in rep["steps"]],
               "baseline_holdout_rms": rep["baseline"]["holdout_rms"],
               "final_holdout_rms": rep["final"]["holdout_rms"], "unexplained": rep["unexplained"],
               "unexplained_because": rep["unexplained_because"], "report": f"{a.out}/report.md"}
    if rep.get("implausible_error"):
        from .report import implausible_note
        summary["warning"] = implausible_note(rep["implausible_error"])
        print(f"m03 ident: warning: {summary['warning']}", file=sys.stderr)
    print(json.dumps(summary, indent=2))
    return 0
