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

``semi_implicit_verlet`` (order 2 where the forces are smooth; the FMU's default) is Stormer-Verlet
in drift-kick-drift form with a linearly implicit kick, for plants that also provide
``functions["mass_matrix"]`` (q, p) -> M, ``["generalized_force"]`` (x, u, p) -> Q and
``["bias"]`` (q, dq, p) -> h (so that the ode's acceleration is M^-1 (Q - h), as every
``PlantBuilder`` plant), and optionally ``["contact_force"]`` (x, u, p) -> Q_c, the ground
contacts' part of Q:

    q_m = q + h/2 dq                                       (drift)
    (M - h (D_c + D_o / 2)) (dq+ - dq) = h (Q - h_bias)    (kick; everything at q_m, dq)
    q+ = q_m + h/2 dq+                                     (drift)
    z+ = z + (I - h dzdot/dz)^-1 h zdot                    (effect states, at q_m, dq)

with D_c = dQ_c/d(dq) and D_o = d(Q - Q_c)/d(dq). The contacts' damping and regularised friction
(the stiffest forces: real eigenvalues to -2.5e4/s in an M03 fall) get backward Euler (L-stable:
such modes are damped, not rung at the step rate); the motors', cables' and end stops' damping
the trapezoidal rule (second order, A-stable); Coriolis/centrifugal forces and all springs stay
explicit, in the symplectic Verlet frame (stable for h * omega < 2). Without a contact function
all of D is treated by backward Euler. No inverse mass matrix and no Jacobian through it: the
13x13 system is solved by sparse elimination without pivoting (``sparse_solve``: M is positive
definite and dissipative forces only add to K's symmetric part), so one M03 step costs about two
ode evaluations. A model with only an ode gets the kick from its acceleration a and
(I - h da/d(dq)), all backward Euler, solved densely.

Discrete states (``PlantModel.discrete``, e.g. the MIT motors' firmware t_ff filters, far
stiffer than any sub-step) are never integrated by a scheme: every scheme's sub-step of size h
first takes ``functions["discrete_update"](x, u, p, h)`` -> (d_next, d_held), advances the
continuous states with d held at d_held (for the scheme they are extra inputs, held like u), and
ends with d = d_next. The update is the exact one over the sub-step, so the result does not
depend on the scheme's stability for them.
"""
from __future__ import annotations

import dataclasses

import casadi as ca

from .framework import PlantModel, Variable

METHODS = ("euler", "midpoint", "rk4", "semi_implicit_euler", "semi_implicit_verlet")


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


#: The kick's weight on each part of the velocity Jacobian (see the module docstring): backward
#: Euler on the ground contacts (L-stable for their stiff damping and regularised friction), the
#: trapezoidal rule on every other velocity-dependent generalised force (second order).
THETA_CONTACT = 1.0
THETA_OTHER = 0.5


def sparse_solve(A: ca.SX, b: ca.SX) -> ca.SX:
    """x = A^-1 b for a square SX matrix with structural zeros, by Gaussian elimination without
    pivoting, last row/column first (a tree's children before its parents, so that a tree-shaped
    or block-arrow matrix fills in nothing outside its pattern); only structurally non-zero
    entries are touched. For matrices whose symmetric part is positive definite (a mass matrix
    plus h times dissipative terms) every pivot is positive; a zero pivot gives inf/NaN, which
    the FMU's divergence check reports."""
    n = A.size1()
    if A.size2() != n or b.numel() != n:
        raise ValueError(f"sparse_solve: need a square matrix and a matching vector, got "
                         f"{A.size1()}x{A.size2()} and {b.numel()}")
    rows: dict[int, dict[int, ca.SX]] = {i: {} for i in range(n)}
    for r, c in zip(*A.sparsity().get_triplet()):
        rows[r][c] = A[r, c]
    rhs = [b[i] for i in range(n)]
    inv_pivot: dict[int, ca.SX] = {}
    for k in range(n - 1, -1, -1):
        if k not in rows[k]:
            raise ValueError(f"sparse_solve: structurally zero pivot at row {k}")
        inv = 1.0 / rows[k][k]
        inv_pivot[k] = inv
        tail = {j: v for j, v in rows[k].items() if j < k}
        for i in range(k - 1, -1, -1):
            if k not in rows[i]:
                continue
            f = rows[i].pop(k) * inv
            for j, v in tail.items():
                rows[i][j] = rows[i][j] - f * v if j in rows[i] else -f * v
            rhs[i] = rhs[i] - f * rhs[k]
    x: list[ca.SX | None] = [None] * n
    for k in range(n):                     # rows[k] now holds only columns j <= k
        acc = rhs[k]
        for j, v in rows[k].items():
            if j != k:
                acc = acc - v * x[j]
        x[k] = acc * inv_pivot[k]
    return ca.vertcat(*x)


def _semi_implicit_verlet(model, x, u, p, h):
    nq = mechanical_layout(model)
    fns = model.functions
    q, dq, z = x[:nq], x[nq:2 * nq], x[2 * nq:]
    # the kick is evaluated at (q_m, dq): symbols first, so that D is the velocity Jacobian at
    # fixed position (not through q_m = q + h/2 dq), then substituted
    qs, vs = ca.SX.sym("q_m", nq), ca.SX.sym("v", nq)
    xs = ca.vertcat(qs, vs, z)
    if all(k in fns for k in ("mass_matrix", "generalized_force", "bias")):
        M = ca.SX(fns["mass_matrix"](qs, p))
        Q = ca.SX(fns["generalized_force"](xs, u, p))
        r = Q - ca.SX(fns["bias"](qs, vs, p))
        if "contact_force" in fns:
            Qc = ca.SX(fns["contact_force"](xs, u, p))
            D = THETA_CONTACT * ca.jacobian(Qc, vs) + THETA_OTHER * ca.jacobian(Q - Qc, vs)
        else:
            D = THETA_CONTACT * ca.jacobian(Q, vs)
        dv = sparse_solve(M - h * D, h * r)
    else:   # only an ode: its acceleration and velocity Jacobian, backward Euler, dense solve
        a = model.ode(xs, u, p)[nq:2 * nq]
        dv = ca.solve(ca.SX.eye(nq) - h * THETA_CONTACT * ca.jacobian(a, vs), h * a)
    nz = z.numel()
    if nz:   # effect states: linearly implicit Euler, as in semi_implicit_euler
        zdot = model.ode(xs, u, p)[2 * nq:]
        dz = ca.solve(ca.SX.eye(nz) - h * ca.jacobian(zdot, z), h * zdot)
        dv, dz = ca.substitute([dv, dz], [ca.vertcat(qs, vs)], [ca.vertcat(q + 0.5 * h * dq, dq)])
    else:
        dv = ca.substitute(dv, ca.vertcat(qs, vs), ca.vertcat(q + 0.5 * h * dq, dq))
        dz = z
    dq_next = dq + dv
    return ca.vertcat(q + 0.5 * h * (dq + dq_next), dq_next, z + dz if nz else z)


def n_discrete(model: PlantModel) -> int:
    """Number of discrete states (the last entries of x); ValueError naming the model if
    ``discrete`` does not name the last states or ``functions["discrete_update"]`` is missing."""
    nd = len(model.discrete)
    if nd == 0:
        return 0
    last = tuple(v.name for v in model.states[model.nx - nd:])
    if last != tuple(model.discrete):
        raise ValueError(f"{model.name}: discrete states {list(model.discrete)} must be the last "
                         f"states; the last {nd} are {list(last)}")
    if "discrete_update" not in model.functions:
        raise ValueError(f"{model.name}: discrete states need functions['discrete_update']")
    return nd


def continuous_view(model: PlantModel) -> PlantModel:
    """The model's continuous part, for a scheme's sub-step: states x[:nc] (without the discrete
    ones), inputs [u; d_held] (the discrete states' held values after the model's inputs), the
    ode's rows and the state-dependent functions (``generalized_force``, ``contact_force``)
    evaluated with d = d_held. The model itself when it has no discrete states."""
    nd = n_discrete(model)
    if nd == 0:
        return model
    nc, nu = model.nx - nd, model.nu
    xc, ue, p = ca.SX.sym("xc", nc), ca.SX.sym("ue", nu + nd), ca.SX.sym("p", model.np)
    x, u = ca.vertcat(xc, ue[nu:]), ue[:nu]
    fns = dict(model.functions)
    for k in ("generalized_force", "contact_force"):
        if k in fns:
            fns[k] = ca.Function(k, [xc, ue, p], [fns[k](x, u, p)])
    fns.pop("discrete_update")
    ode = ca.Function("ode", [xc, ue, p], [model.ode(x, u, p)[:nc]], ["x", "u", "p"], ["xdot"])
    held = tuple(Variable(f"{v.name}.held", v.unit, f"held value of {v.name}")
                 for v in model.states[nc:])
    return dataclasses.replace(model, states=model.states[:nc], inputs=model.inputs + held,
                               ode=ode, functions=fns, discrete=())


def _scheme_step(model, x, u, p, h, method):
    if method == "semi_implicit_euler":
        return _semi_implicit_euler(model, x, u, p, h)
    if method == "semi_implicit_verlet":
        return _semi_implicit_verlet(model, x, u, p, h)
    return _one_step(model.ode, x, u, p, h, method)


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
    nd = n_discrete(model)
    if nd:
        nc = model.nx - nd
        d_next, d_held = model.functions["discrete_update"](x, u, p, hs)
        xc_next = _scheme_step(continuous_view(model), x[:nc], ca.vertcat(u, d_held), p, hs,
                               method)
        xn1 = ca.vertcat(xc_next, d_next)
    else:
        xn1 = _scheme_step(model, x, u, p, hs, method)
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
