"""``m03 plant``: look at a plant model from the command line.

    m03 plant info  <model> [--params FILE] [--set NAME=VALUE ...] [--effect NAME@WHERE[:K=V,...]]
    m03 plant mjcf  <model> --out FILE [--set ...] [--kp 40 --kd 1 --timestep 0.001]
    m03 plant stiffness <model> [--set ...] [--kp 40 --kd 1]

``info`` lists states, inputs, outputs, parameters (value, unit, variability, provenance), effect
hook points and the model's notes. ``mjcf`` writes the MuJoCo model of the same parameters.
``stiffness`` linearises the plant at its initial state held by its motors and prints the
fastest eigenvalues with the largest stable step of each explicit scheme (real-axis bounds).
"""
from __future__ import annotations

import argparse
import sys

import casadi as ca
import numpy as np

from .effects import EffectSpec
from .models import MODELS, build
from .params import ParameterError
from .simulate import hold_inputs

# stability interval of each explicit scheme on the negative real axis
REAL_AXIS_BOUND = {"euler": 2.0, "midpoint": 2.0, "rk4": 2.785}


def _overrides(items) -> dict[str, float]:
    out = {}
    for it in items or ():
        if "=" not in it:
            raise ValueError(f"--set expects NAME=VALUE, got {it!r}")
        k, v = it.split("=", 1)
        try:
            out[k.strip()] = float(v)
        except ValueError:
            raise ValueError(f"--set {k}: {v!r} is not a number") from None
    return out


def _effects(items) -> list[EffectSpec]:
    specs = []
    for it in items or ():
        head, _, tail = it.partition(":")
        if "@" not in head:
            raise ValueError(f"--effect expects NAME@WHERE[:K=V,...], got {it!r}")
        name, where = head.split("@", 1)
        params = _overrides(tail.split(",")) if tail else {}
        specs.append(EffectSpec(name, where, params))
    return specs


def _model(args):
    params = args.params if args.params else (_overrides(args.set) or None)
    if args.params and args.set:
        raise ValueError("give either --params FILE or --set overrides, not both")
    return build(args.model, params, _effects(getattr(args, "effect", None)))


def _info(args) -> int:
    m = _model(args)
    print(f"{m.name}: {m.description}")
    for n in m.notes:
        print(f"  note: {n}")
    for kind in ("states", "inputs", "outputs"):
        vs = getattr(m, kind)
        print(f"\n{kind} ({len(vs)}):")
        for v in vs:
            print(f"  {v.name:34s} [{v.unit}] {v.description}")
    print(f"\nparameters ({m.np}):")
    for p in m.parameters:
        print(f"  {p.name:34s} = {p.value:<12.6g} [{p.unit}] {p.variability:7s} {p.description}")
        print(f"  {'':34s}   {p.source}")
    print("\neffect hook points:")
    for hook, wheres in m.hook_points.items():
        print(f"  {hook}: {', '.join(wheres)}")
    return 0


def _mjcf(args) -> int:
    from .mjcf import generate
    params = args.params if args.params else (_overrides(args.set) or None)
    xml = generate(args.model, params, timestep=args.timestep, kp=args.kp, kd=args.kd)
    with open(args.out, "w", encoding="utf-8") as f:
        f.write(xml)
    print(f"{args.out}: MJCF of {args.model}")
    return 0


def _stiffness(args) -> int:
    m = _model(args)
    p = np.array(m.parameter_values())
    x0 = np.array(m.initial_state(p)).ravel()
    u = hold_inputs(m, x0, p, kp=args.kp, kd=args.kd)
    x = ca.SX.sym("x", m.nx)
    A = np.array(ca.Function("A", [x], [ca.jacobian(m.ode(x, u, p), x)])(x0))
    ev = np.linalg.eigvals(A)
    ev = ev[np.argsort(-np.abs(ev))]
    print(f"{m.name}: eigenvalues of d(xdot)/dx at the initial state, motors holding "
          f"(kp={args.kp}, kd={args.kd}); largest |lambda| first:")
    for e in ev[:8]:
        print(f"  {e.real:12.1f} {e.imag:+12.1f}j")
    lam = np.abs(ev[0])
    for scheme, bound in REAL_AXIS_BOUND.items():
        print(f"  {scheme:9s} stable for h < ~{bound / lam * 1e3:.3f} ms (real-axis bound {bound}/|lambda|)")
    print(f"  most unstable: {max(ev, key=lambda e: e.real).real:.4g} 1/s")
    return 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="m03 plant", description=__doc__.split("\n\n")[0])
    sub = ap.add_subparsers(dest="cmd", required=True)

    def common(sp):
        sp.add_argument("model", choices=MODELS)
        sp.add_argument("--params", help="a parameter TOML file for the model")
        sp.add_argument("--set", action="append", metavar="NAME=VALUE", help="override a parameter")

    sp = sub.add_parser("info", help="states, inputs, outputs, parameters, hook points")
    common(sp)
    sp.add_argument("--effect", action="append", metavar="NAME@WHERE[:K=V,...]")
    sp.set_defaults(run=_info)
    sp = sub.add_parser("mjcf", help="write the MuJoCo model")
    common(sp)
    sp.add_argument("--out", required=True)
    sp.add_argument("--timestep", type=float, default=0.001)
    sp.add_argument("--kp", type=float, default=40.0)
    sp.add_argument("--kd", type=float, default=1.0)
    sp.set_defaults(run=_mjcf)
    sp = sub.add_parser("stiffness", help="fastest eigenvalues and stable explicit step sizes")
    common(sp)
    sp.add_argument("--effect", action="append", metavar="NAME@WHERE[:K=V,...]")
    sp.add_argument("--kp", type=float, default=40.0)
    sp.add_argument("--kd", type=float, default=1.0)
    sp.set_defaults(run=_stiffness)
    args = ap.parse_args(argv)
    try:
        return args.run(args)
    except (ParameterError, KeyError, ValueError) as e:
        msg = e.args[0] if isinstance(e, KeyError) and e.args else e
        print(f"m03 plant: {msg}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
