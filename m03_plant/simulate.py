"""Python-side simulation of a PlantModel at a fixed communication step.

``simulate(model, t_end, dt, inputs=..., ...) -> SimResult`` steps the CasADi step function
(``integrators.make_step_function``) with ``mapaccum``: inputs are sampled at each communication
instant and held for the step (as a co-simulation master does). Outputs are evaluated at every
sample instant with the input of that instant.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Mapping

import casadi as ca
import numpy as np

from .framework import PlantModel
from .integrators import make_step_function


@dataclass
class SimResult:
    """time [n+1]; states [n+1, nx]; outputs [n+1, ny]; inputs [n+1, nu] (held values; the last
    row repeats the last input); names in model order. ``y(name)``, ``x(name)``, ``u(name)``
    give one column."""
    model: PlantModel
    time: np.ndarray
    states: np.ndarray
    outputs: np.ndarray
    inputs: np.ndarray
    parameters: np.ndarray

    def y(self, name: str) -> np.ndarray:
        return self.outputs[:, self.model.index("outputs", name)]

    def x(self, name: str) -> np.ndarray:
        return self.states[:, self.model.index("states", name)]

    def u(self, name: str) -> np.ndarray:
        return self.inputs[:, self.model.index("inputs", name)]

    def as_dict(self) -> dict[str, np.ndarray]:
        d = {"time": self.time}
        d.update({v.name: self.outputs[:, i] for i, v in enumerate(self.model.outputs)})
        return d


def parameter_vector(model: PlantModel, params: Mapping[str, float] | None = None) -> np.ndarray:
    """The model's parameter values with some replaced by name (KeyError for an unknown name)."""
    p = np.array(model.parameter_values(), dtype=float)
    for k, v in (params or {}).items():
        p[model.index("parameters", k)] = float(v)
    return p


def hold_inputs(model: PlantModel, x, p=None, kp: float = 40.0, kd: float = 1.0,
                gains: Mapping[str, tuple[float, float]] | None = None) -> np.ndarray:
    """Input vector that holds every motor where state ``x`` has it: MIT motors get p_des = their
    coordinate, v_des = 0, the gains (``gains[motor]`` or kp/kd), tau_ff = the static torque
    ``functions["hold_torque"]`` and enable = 1; torque motors get tau_cmd = that torque.
    At a static state (e.g. ``initial_state``) the plant then stays at rest."""
    p = np.array(model.parameter_values() if p is None else p, dtype=float)
    x = np.asarray(x, dtype=float).reshape(-1)
    hold = np.array(model.functions["hold_torque"](x, p)).ravel()
    u = np.array([v.start for v in model.inputs], dtype=float)
    for motor, (kind, coord) in model.motors.items():
        i = model.coordinates.index(coord)
        if kind == "torque":
            u[model.index("inputs", f"{motor}.tau_cmd")] = hold[i]
            continue
        g_kp, g_kd = (gains or {}).get(motor, (kp, kd))
        for k, v in (("p_des", x[i]), ("v_des", 0.0), ("kp", g_kp), ("kd", g_kd),
                     ("tau_ff", hold[i]), ("enable", 1.0)):
            u[model.index("inputs", f"{motor}.{k}")] = v
    return u


def settle_discrete(model: PlantModel, x, u, p=None, hold: float = 1.0) -> np.ndarray:
    """``x`` with its discrete states (``PlantModel.discrete``) where ``hold`` seconds of the
    held input ``u`` leave them (``functions["discrete_update"]``), the rest unchanged. For the
    MIT motors' t_ff filters that is exactly the commanded feed-forward (0.9^40000 = 0): the
    state of a motor that has been running that command for a while, e.g. to evaluate the law
    at ``x`` with ``u``'s tau_ff, or to start a hold at rest (``initial_state`` has the filters at
    0: motors just enabled)."""
    x = np.array(x, dtype=float).reshape(-1)
    nd = len(model.discrete)
    if nd:
        p = np.array(model.parameter_values() if p is None else p, dtype=float)
        d_next, _ = model.functions["discrete_update"](x, np.asarray(u, float).reshape(-1), p, hold)
        x[model.nx - nd:] = np.array(d_next).ravel()
    return x


def _input_matrix(model, t, inputs) -> np.ndarray:
    n = len(t)
    if inputs is None:
        return np.tile([v.start for v in model.inputs], (n, 1))
    if callable(inputs):
        rows = [np.asarray(inputs(float(ti)), dtype=float).reshape(-1) for ti in t]
        U = np.array(rows)
    elif isinstance(inputs, Mapping):
        U = np.tile([v.start for v in model.inputs], (n, 1)).astype(float)
        for k, v in inputs.items():
            j = model.index("inputs", k)
            U[:, j] = [float(v(float(ti))) for ti in t] if callable(v) else np.broadcast_to(v, n)
    else:
        U = np.asarray(inputs, dtype=float)
        if U.ndim == 1 and U.shape[0] == model.nu and model.nu != n:   # one constant input vector
            U = np.tile(U, (n, 1))
        elif U.ndim == 1 and model.nu == 1:
            U = U[:, None]
        if U.shape[0] == n - 1:                       # one row per step: repeat the last
            U = np.vstack([U, U[-1:]])
    if U.shape != (n, model.nu):
        raise ValueError(f"{model.name}: inputs must give {model.nu} values per sample "
                         f"({n} samples), got shape {U.shape}")
    if not np.all(np.isfinite(U)):
        raise ValueError(f"{model.name}: inputs contain NaN or Inf")
    return U


def simulate(model: PlantModel, t_end: float, dt: float,
             inputs: None | Callable | Mapping | np.ndarray = None,
             x0: np.ndarray | None = None, params: Mapping[str, float] | np.ndarray | None = None,
             method: str = "rk4", substeps: int = 1, step_function: ca.Function | None = None) -> SimResult:
    """Simulate ``model`` from ``x0`` (default: ``model.initial_state(p)``) for ``t_end`` seconds
    at communication step ``dt``.

    ``inputs``: None (every input at its start value), a function t -> u vector, a dict
    input name -> constant or function of t (others at start value), one constant u vector
    [nu], or an array [n(+1), nu] (one row per sample, or per step).
    ``params``: dict of overrides by name, or a full parameter vector.
    ``step_function``: reuse a prebuilt ``make_step_function`` result (tests build it once)."""
    if not (dt > 0 and np.isfinite(dt)):
        raise ValueError(f"dt must be a positive finite number, got {dt!r}")
    n = int(round(t_end / dt))
    if n < 1:
        raise ValueError(f"t_end={t_end} gives no step at dt={dt}")
    t = np.arange(n + 1) * dt
    p = (np.asarray(params, dtype=float) if isinstance(params, np.ndarray)
         else parameter_vector(model, params))
    if p.shape != (model.np,):
        raise ValueError(f"{model.name}: parameter vector must have {model.np} entries, got {p.shape}")
    U = _input_matrix(model, t, inputs)
    x0 = np.asarray(model.initial_state(p)).reshape(-1) if x0 is None else np.asarray(x0, float).reshape(-1)
    if x0.shape != (model.nx,):
        raise ValueError(f"{model.name}: x0 must have {model.nx} entries, got {x0.shape}")
    step = step_function or make_step_function(model, method, substeps)
    xs = ca.MX.sym("x", model.nx)
    us = ca.MX.sym("u", model.nu)
    ps = ca.MX.sym("p", model.np)
    f = ca.Function("f", [xs, us, ps], [step(xs, us, ps, dt)])
    X = np.asarray(f.mapaccum(n)(x0, U[:-1].T, ca.repmat(p, 1, n))).T
    X = np.vstack([x0, X])
    Y = np.asarray(model.output_fn.map(n + 1)(X.T, U.T, ca.repmat(p, 1, n + 1))).T
    return SimResult(model, t, X, Y, U, p)
