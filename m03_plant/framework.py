"""The model framework's public contract: what a plant is, as every consumer sees it.

A plant is an immutable description (cf. MuJoCo's mjModel): named states, inputs, parameters and
outputs, plus CasADi functions for its continuous dynamics and outputs. Code generation and FMU
packaging (m03_plant.codegen / fmu_build), the Python-side simulation and the residual loop all
take a ``PlantModel`` and nothing else, so one model definition feeds them all.

Contract (kept stable; extend, do not break):
- ``ode``:           casadi.Function  (x[nx], u[nu], p[np]) -> xdot[nx]
- ``output_fn``:     casadi.Function  (x[nx], u[nu], p[np]) -> y[ny]
- ``initial_state``: casadi.Function  (p[np]) -> x0[nx]   (a consistent start, e.g. standing)
All three are SX-based and code-generatable; the order of entries in x, u, p, y is the order of
``states``, ``inputs``, ``parameters``, ``outputs``.

Discrete states (optional): ``discrete`` names the last states of x that the plant updates per
sub-step, not continuously (a firmware's filter running on its own clock, far faster and stiffer
than any sub-step). ``functions["discrete_update"]`` (x[nx], u[nu], p[np], h) -> (d_next[nd],
d_held[nd]) gives their exact update over a span h with u held, and the value the continuous
dynamics see during that span (e.g. the filter's mean over its cycles). The integrators
(``m03_plant.integrators``) advance the continuous states with d_held in place of d and then
set d to d_next; the ``ode``'s rows for them are a continuous limit, for consumers of the ode
alone (they are never integrated by a scheme).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal, Mapping

import casadi as ca


@dataclass(frozen=True)
class Variable:
    """A named signal (state, input or output). ``name`` uses FMI structured naming (``knee_l.q``)."""
    name: str
    unit: str = ""
    description: str = ""
    start: float = 0.0
    min: float | None = None
    max: float | None = None


@dataclass(frozen=True)
class Parameter:
    """A named model parameter with its provenance.

    ``source`` cites the paper's place for a value taken from it, or says why an assumed value was
    chosen. ``variability`` follows FMI: ``fixed`` (settable before initialisation only),
    ``tunable`` (settable between steps, where that is physically safe) or ``constant`` (read
    when the model is built, e.g. the MIT protocol ranges that become the inputs' min/max: a
    structural choice, so the FMU exposes it as a constant an importer cannot change; another
    value means building the model again).
    """
    name: str
    value: float
    unit: str = ""
    description: str = ""
    source: str = ""
    min: float | None = None
    max: float | None = None
    variability: Literal["fixed", "tunable", "constant"] = "fixed"


@dataclass(frozen=True)
class DerivedQuantity:
    """A physical quantity the model computes from several parameters (e.g. the torso mass =
    total_mass - the legs' masses) that must stay above ``min`` (``strict``: > min, else >= min)
    for the model to be physical; no single parameter's range can guarantee it.
    ``description`` says what it is and from which parameters. Evaluated by
    ``PlantModel.functions["derived"]`` (p) -> values in this order; the builder refuses
    parameters violating one, and the FMU refuses them at exitInitializationMode."""
    name: str
    unit: str
    description: str
    min: float = 0.0
    strict: bool = True

    def violated(self, value: float) -> bool:
        return not (value > self.min if self.strict else value >= self.min)

    def message(self, value: float) -> str:
        return (f"derived parameter {self.name} = {value:.6g} {self.unit} must be "
                f"{'>' if self.strict else '>='} {self.min:g}: {self.description}")


@dataclass(frozen=True)
class PlantModel:
    name: str                       # also the FMU model identifier: a C identifier
    description: str
    states: tuple[Variable, ...]
    inputs: tuple[Variable, ...]
    parameters: tuple[Parameter, ...]
    outputs: tuple[Variable, ...]
    ode: ca.Function
    output_fn: ca.Function
    initial_state: ca.Function
    notes: tuple[str, ...] = field(default_factory=tuple)  # stated simplifications, e.g. locked joints
    # Extensions (optional for consumers):
    # generalised coordinates of the rigid part, in the order of the q block of x (x = [q; dq; z])
    coordinates: tuple[str, ...] = field(default_factory=tuple)
    # effect hook points: hook name -> valid where-names (see m03_plant.effects)
    hook_points: Mapping[str, tuple[str, ...]] = field(default_factory=dict)
    # further SX functions, e.g. "mass_matrix" (q, p) -> M, "bias" (q, dq, p) -> h,
    # "energy" (x, p) -> [kinetic, potential], "hold_torque" (x, p) -> Q the drives must supply
    functions: Mapping[str, ca.Function] = field(default_factory=dict)
    # motor name -> (kind "mit" | "torque", coordinate it drives), e.g. knee_l -> ("mit", "knee_l.motor")
    motors: Mapping[str, tuple[str, str]] = field(default_factory=dict)
    # derived quantities that must stay positive (functions["derived"] evaluates them)
    derived: tuple[DerivedQuantity, ...] = field(default_factory=tuple)
    # names of the discrete states: the last len(discrete) of ``states`` (see the module docstring)
    discrete: tuple[str, ...] = field(default_factory=tuple)

    @property
    def nx(self) -> int:
        return len(self.states)

    @property
    def nu(self) -> int:
        return len(self.inputs)

    @property
    def np(self) -> int:
        return len(self.parameters)

    @property
    def ny(self) -> int:
        return len(self.outputs)

    def parameter_values(self) -> list[float]:
        return [p.value for p in self.parameters]

    def index(self, kind: Literal["states", "inputs", "parameters", "outputs"], name: str) -> int:
        """Position of the named entry in x, u, p or y; KeyError naming the kind if absent."""
        for i, v in enumerate(getattr(self, kind)):
            if v.name == name:
                return i
        raise KeyError(f"{self.name}: no {kind[:-1]} named {name!r}")
