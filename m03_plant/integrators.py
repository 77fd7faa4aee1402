"""Fixed-step integrators over a PlantModel's ode: ``make_step_function``.

The returned casadi.Function ``step(x, u, p, h) -> x_next`` advances the state by one
communication step ``h`` with ``substeps`` equal internal steps of the chosen explicit scheme,
holding ``u`` constant (zero-order hold, as an FMU's doStep does). It is SX-based, so it can be
code-generated and used with ``mapaccum``.

Schemes (classical Butcher tableaus): ``euler`` (order 1), ``midpoint`` (order 2),
``rk4`` (order 4). The FMU's scheme is chosen by an accuracy test (see the FMU notes).

``semi_implicit_euler`` (order 1) is for mechanical plants whose states are ``q.*`` then ``dq.*``
(same coordinates, same order; further effect states after them): the velocities take a
linearly implicit step, the positions use the new velocities, effect states (Pade delays,
hysteresis, filters) a linearly implicit step of their own,

    dq+ = dq + h (I - h da/d(dq))^-1 a(q, dq),   q+ = q + h dq+,
    z+ = z + h (I - h dzdot/dz)^-1 zdot,

(the idea behind MuJoCo's ``implicit`` integrators). Velocity-proportional forces — damping,
regularised friction, contact damping — are what make these plants stiff (real eigenvalues of
order -1e3..-1e4/s), and the implicit velocity update is stable for them at any step, while the
symplectic position update keeps stiff springs (contact, cables) stable up to h*omega < 2.
Its Jacobian is only da/d(dq) (and dzdot/dz), so one M03 step costs about four ode evaluations.
"""
from __future__ import annotations

import casadi as ca

from .framework import PlantModel

METHODS = ("euler", "midpoint", "rk4", "semi_implicit_euler")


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


def mechanical_layout(model: PlantModel) -> int:
    """nq for a model whose states are q.<c> (nq of them), then dq.<c> in the same order, then
    any others; ValueError naming the model otherwise."""
    names = [v.name for v in model.states]
    nq = sum(1 for n in names if n.startswith("q."))
    ok = nq > 0 and 2 * nq <= len(names) and all(
        names[i] == "q." + names[nq + i][3:] and names[nq + i].startswith("dq.")
        for i in range(nq))
    if not ok:
        raise ValueError(f"{model.name}: semi_implicit_euler needs states q.<c> then dq.<c> in the "
                         f"same order; got {names[:4]}...")
    return nq


def _semi_implicit_euler(model, x, u, p, h):
    nq = mechanical_layout(model)
    q, dq, z = x[:nq], x[nq:2 * nq], x[2 * nq:]
    f = model.ode(x, u, p)
    a, zdot = f[nq:2 * nq], f[2 * nq:]
    dq_next = dq + ca.solve(ca.SX.eye(nq) - h * ca.jacobian(a, dq), h * a)
    nz = z.numel()
    if nz:   # effect states (filters, Pade delays) can be fast too: linearly implicit as well
        z_next = z + ca.solve(ca.SX.eye(nz) - h * ca.jacobian(zdot, z), h * zdot)
    else:
        z_next = z
    return ca.vertcat(q + h * dq_next, dq_next, z_next)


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
    if method == "semi_implicit_euler":
        xn1 = _semi_implicit_euler(model, x, u, p, hs)
    else:
        xn1 = _one_step(model.ode, x, u, p, hs, method)
    inner = ca.Function("substep", [x, u, p, hs], [xn1])
    xn = x
    for _ in range(int(substeps)):
        xn = inner(xn, u, p, h / substeps)
    return ca.Function(f"{model.name}_step_{method}", [x, u, p, h], [xn],
                       ["x", "u", "p", "h"], ["x_next"])


def jit_step_function(model: PlantModel, method: str = "rk4", substeps: int = 1,
                      flags: tuple[str, ...] = ("-O2",)) -> ca.Function:
    """``make_step_function`` compiled to machine code by CasADi's JIT (the system C compiler):
    same signature and results, ~10x faster than the CasADi VM for long simulations
    (``simulate(..., step_function=jit_step_function(model))``); compiling M03 takes ~10 s."""
    step = make_step_function(model, method, substeps).expand()
    x, u, p, h = (ca.SX.sym(n, s) for n, s in (("x", model.nx), ("u", model.nu), ("p", model.np), ("h", 1)))
    return ca.Function(f"{model.name}_step_{method}_jit", [x, u, p, h], [step(x, u, p, h)],
                       ["x", "u", "p", "h"], ["x_next"],
                       {"jit": True, "compiler": "shell", "jit_options": {"compiler_flags": list(flags)}})
