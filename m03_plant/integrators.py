"""Fixed-step integrators over a PlantModel's ode: ``make_step_function``.

The returned casadi.Function ``step(x, u, p, h) -> x_next`` advances the state by one
communication step ``h`` with ``substeps`` equal internal steps of the chosen explicit scheme,
holding ``u`` constant (zero-order hold, as an FMU's doStep does). It is SX-based, so it can be
code-generated and used with ``mapaccum``.

Schemes (classical Butcher tableaus): ``euler`` (order 1), ``midpoint`` (order 2),
``rk4`` (order 4). The FMU's scheme is chosen by an accuracy test (see the FMU notes).
"""
from __future__ import annotations

import casadi as ca

from .framework import PlantModel

METHODS = ("euler", "midpoint", "rk4")


def _one_step(f, x, u, p, h, method):
    if method == "euler":
        return x + h * f(x, u, p)
    if method == "midpoint":
        k1 = f(x, u, p)
        return x + h * f(x + 0.5 * h * k1, u, p)
    if method == "rk4":
        k1 = f(x, u, p)
        k2 = f(x + 0.5 * h * k1, u, p)
        k3 = f(x + 0.5 * h * k2, u, p)
        k4 = f(x + h * k3, u, p)
        return x + (h / 6.0) * (k1 + 2 * k2 + 2 * k3 + k4)
    raise ValueError(f"unknown integration method {method!r}; known: {', '.join(METHODS)}")


def make_step_function(model: PlantModel, method: str = "rk4", substeps: int = 1) -> ca.Function:
    """casadi.Function (x, u, p, h) -> x_next: ``substeps`` steps of ``method`` of size h/substeps."""
    if method not in METHODS:
        raise ValueError(f"unknown integration method {method!r}; known: {', '.join(METHODS)}")
    if int(substeps) != substeps or substeps < 1:
        raise ValueError(f"substeps must be a positive integer, got {substeps!r}")
    x = ca.SX.sym("x", model.nx)
    u = ca.SX.sym("u", model.nu)
    p = ca.SX.sym("p", model.np)
    h = ca.SX.sym("h")
    # one internal step as its own Function keeps the graph small for many substeps
    hs = ca.SX.sym("hs")
    inner = ca.Function("substep", [x, u, p, hs], [_one_step(model.ode, x, u, p, hs, method)])
    xn = x
    for _ in range(int(substeps)):
        xn = inner(xn, u, p, h / substeps)
    return ca.Function(f"{model.name}_step_{method}", [x, u, p, h], [xn],
                       ["x", "u", "p", "h"], ["x_next"])
