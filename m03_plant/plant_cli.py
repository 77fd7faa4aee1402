"""``m03 plant``: look at a plant model from the command line.

    m03 plant info  <model> [--params FILE] [--set NAME=VALUE ...] [--effect NAME@WHERE[:K=V,...]]
    m03 plant mjcf  <model> --out FILE [--set ...] [--kp 40 --kd 1 --timestep 0.001]
    m03 plant stiffness <model> [--set ...] [--kp 40 --kd 1]

``info`` lists states, inputs, outputs, parameters (value, unit, variability, provenance), effect
hook points and the model's notes. ``mjcf`` writes the MuJoCo model of the same parameters.
``stiffness`` linearises the plant at its initial state held by its motors and prints the
fastest eigenvalues and the largest step for which each explicit scheme is linearly stable.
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

# stability polynomials R(z) of the explicit schemes (z = h * lambda); stable where |R| <= 1
STABILITY = {
    "euler": lambda z: 1 + z,
    "midpoint": lambda z: 1 + z + z ** 2 / 2,
    "rk4": lambda z: 1 + z + z ** 2 / 2 + z ** 3 / 6 + z ** 4 / 24,
}


def largest_stable_step(eigenvalues, scheme: str, h_max: float = 1.0) -> float:
    """Largest h with |R(h lambda)| <= 1 for every damped eigenvalue (Re lambda < 0): scan the
    step upward on a log grid for the first unstable one, then bisect."""
    lam = np.asarray([e for e in eigenvalues if e.real < -1e-9])
    if lam.size == 0:
        return h_max
    R = STABILITY[scheme]
    ok = lambda h: bool(np.all(np.abs(R(h * lam)) <= 1 + 1e-12))  # noqa: E731
    grid = np.geomspace(1e-7, h_max, 400)
    bad = next((h for h in grid if not ok(h)), None)
    if bad is None:
        return h_max
    lo = grid[max(0, np.searchsorted(grid, bad) - 1)]
    hi = bad
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if ok(mid) else (lo, mid)
    return lo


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
    nc = m.nx - len(m.discrete)       # the discrete states (t_ff filters): no scheme integrates them
    ev = np.linalg.eigvals(A[:nc, :nc])
    ev = ev[np.argsort(-np.abs(ev))]
    print(f"{m.name}: eigenvalues of d(xdot)/dx at the initial state, motors holding "
          f"(kp={args.kp}, kd={args.kd}); largest |lambda| first"
          + (f" (continuous states only: the {len(m.discrete)} discrete ones are updated exactly "
             "per sub-step)" if m.discrete else "") + ":")
    for e in ev[:8]:
        print(f"  {e.real:12.1f} {e.imag:+12.1f}j")
    for scheme in STABILITY:
        h = largest_stable_step(ev, scheme)
        print(f"  {scheme:9s} linearly stable for h <= {h * 1e3:.3f} ms (|R(h lambda)| <= 1 for all damped modes)")
    print(f"  most unstable: {max(ev, key=lambda e: e.real).real:.4g} 1/s")
    return 0


def main(argv: list[str] | None = None) -> int:
    """``m03 plant``: look at a plant model: variables and parameters (info), its MuJoCo model (mjcf), stiffness."""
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
