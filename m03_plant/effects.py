"""Effect hooks: named, optional model terms with parameters, all off by default.

A plant builder takes ``effects=[EffectSpec(name, where, params), ...]``. Each spec switches on the
registered effect ``name`` at the hook point(s) ``where`` and overrides some of its parameter
defaults. Nothing is applied unless asked for, so a plant without effects is the nominal model.

THE HOOK API (a contract between the plant builders and the effect library)
============================================================================
An effect is an ``EffectDef`` registered with ``register``. Its ``apply`` function is called by
the builder, symbolically (CasADi SX), once per *site* (see below)::

    value, zdot = apply(ctx, p, z)

- ``ctx``  - a context dataclass of the effect's hook (below), SX expressions of the plant;
- ``p``    - dict: parameter short name → SX symbol. The plant parameter's full name is
             ``f"{where}.{effect}.{short}"`` (e.g. ``knee_l.motor.coulomb_friction.fc``); it is
             an ordinary model parameter (FMU parameter, tunable per the EffectParam);
- ``z``    - SX column of this site's effect states (``EffectDef.states``, possibly 0 rows);
- returns ``value`` (an SX scalar whose meaning depends on the hook) and ``zdot`` (SX column of
  the states' time derivatives, same length as ``z``; return ``None`` when there are no states).
  States get the names ``z.{site}.{effect}.{state}`` and start at ``EffectState.start``.

Hooks, their context and the meaning of ``value``:

``"generalized_force"`` - ctx ``ForceContext(where, q, dq, tau_drive)`` at one coordinate:
    q, dq of the coordinate; tau_drive = the delivered actuator torque acting on this coordinate
    (0 where there is none). ``value`` is a generalised force ADDED to the coordinate (friction
    returns a force opposing dq). Site = the coordinate. Where-names: coordinates (e.g.
    ``knee_l.motor``, ``knee_l``, ``hip_l``, ``joint1``).
``"actuator"`` - ctx ``ActuatorContext(where, tau_cmd, q, dq)`` for one motor: tau_cmd = the torque
    the motor commands and reports (MIT law, limited, times enable; output-shaft side). ``value``
    is the torque REPLACING tau_cmd as the one delivered to the shaft. Several actuator effects
    on one motor chain in list order (each sees the previous one's result as tau_cmd). Delay
    effects (Pade states) and torque-constant maps live here. Site = the motor. Where-names:
    motor names (``knee_l``, ``hip_r``, ``joint1``, ``knee``).
``"transmission"`` - ctx ``TransmissionContext(where, strand, stretch, stretch_rate, pretension,
    stiffness, damping, tension)`` for one cable strand: stretch [m] (0 = at pretension),
    its rate [m/s], the nominal law's pieces, and ``tension`` = the tension computed so far
    BEFORE the no-push clamp (nominal: pretension + stiffness*stretch + damping*stretch_rate).
    ``value`` REPLACES that unclamped tension; the builder then applies max(0, .) - a strand never
    pushes, whatever the effect returns. Chains in list order. Site = ``{where}.{strand}``, so an
    effect with states gets one set per strand. Where-names: cable drives (``knee_l``, ``knee``).
``"inertia"`` - ctx ``InertiaContext(where, kind, mass, com_x, com_z, inertia)``: kind ``"link"``
    (mass [kg], COM in the link frame [m], inertia about the COM [kg m^2]) or ``"coordinate"``
    (``inertia`` = the coordinate's armature, mass/com = 0). ``value`` is a NEW InertiaContext
    (use ``dataclasses.replace``); ``zdot`` must be None (no states). Where-names: link names
    (``thigh_l``, ``link1``) and coordinate names.

Each plant lists its where-names per hook in ``PlantModel.hook_points``; an unknown effect name,
where-name or parameter name is a KeyError listing the known ones.

Effects in this file: ``coulomb_friction``, ``viscous_friction`` (generalized_force). The
effect library (``stribeck_friction``, ``load_dependent_friction``, ``torque_offset``,
``backlash``, ``time_delay``, ``torque_constant_saturation``, ``cable_stiffness_nonlinearity``,
``cable_hysteresis``, ``inertia_error``, ``position_ripple``) registers here too.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable, Literal, Mapping

import casadi as ca

from .framework import Parameter, Variable

Hook = Literal["generalized_force", "actuator", "transmission", "inertia"]
HOOKS: tuple[str, ...] = ("generalized_force", "actuator", "transmission", "inertia")


# --- contexts handed to effects ------------------------------------------------------------
@dataclass(frozen=True)
class ForceContext:
    where: str
    q: ca.SX
    dq: ca.SX
    tau_drive: ca.SX


@dataclass(frozen=True)
class ActuatorContext:
    where: str
    tau_cmd: ca.SX
    q: ca.SX
    dq: ca.SX


@dataclass(frozen=True)
class TransmissionContext:
    where: str
    strand: str
    stretch: ca.SX
    stretch_rate: ca.SX
    pretension: ca.SX
    stiffness: ca.SX
    damping: ca.SX
    tension: ca.SX


@dataclass(frozen=True)
class InertiaContext:
    where: str
    kind: Literal["link", "coordinate"]
    mass: ca.SX
    com_x: ca.SX
    com_z: ca.SX
    inertia: ca.SX


# --- definitions and specs -----------------------------------------------------------------
@dataclass(frozen=True)
class EffectParam:
    name: str
    default: float
    unit: str = ""
    description: str = ""
    min: float | None = None
    max: float | None = None
    variability: Literal["fixed", "tunable"] = "tunable"


@dataclass(frozen=True)
class EffectState:
    name: str
    start: float = 0.0
    unit: str = ""
    description: str = ""


@dataclass(frozen=True)
class EffectDef:
    name: str
    hook: Hook
    apply: Callable
    params: tuple[EffectParam, ...] = ()
    states: tuple[EffectState, ...] = ()
    description: str = ""


@dataclass(frozen=True)
class EffectSpec:
    """Switch on effect ``name`` at ``where`` (one where-name or several), overriding parameter
    defaults with ``params`` (short names, e.g. ``{"fc": 0.2}``)."""
    name: str
    where: str | tuple[str, ...]
    params: Mapping[str, float] = field(default_factory=dict)


_REGISTRY: dict[str, EffectDef] = {}


def register(effect: EffectDef) -> EffectDef:
    """Add an effect to the registry (a name may be registered once)."""
    if effect.hook not in HOOKS:
        raise ValueError(f"effect {effect.name!r}: unknown hook {effect.hook!r}; hooks: {HOOKS}")
    if effect.name in _REGISTRY:
        raise ValueError(f"effect {effect.name!r} is already registered")
    _REGISTRY[effect.name] = effect
    return effect


def known_effects() -> tuple[str, ...]:
    return tuple(sorted(_REGISTRY))


def get_effect(name: str) -> EffectDef:
    try:
        return _REGISTRY[name]
    except KeyError:
        raise KeyError(f"unknown effect {name!r}; known effects: {', '.join(known_effects())}") from None


# --- what a builder uses --------------------------------------------------------------------
@dataclass
class _Instance:
    spec_index: int
    effect: EffectDef
    where: str
    p: dict[str, ca.SX]


class EffectSet:
    """The effects of one plant build: validates specs against the plant's hook points, owns the
    effect parameters and the effect states, and applies the effects at the builder's hooks."""

    def __init__(self, specs, hook_points: Mapping[str, tuple[str, ...]] | None, model: str = "plant"):
        """``hook_points`` None defers the where-check to the builder (which learns its hook
        points while it assembles the plant and checks them before finishing)."""
        self.model = model
        self.parameters: list[Parameter] = []
        self.p_syms: list[ca.SX] = []
        self.states: list[Variable] = []
        self.x_syms: list[ca.SX] = []
        self.xdot: list[ca.SX] = []
        self._sites: set[str] = set()
        self._by_hook: dict[str, list[_Instance]] = {h: [] for h in HOOKS}
        for i, spec in enumerate(specs):
            if not isinstance(spec, EffectSpec):
                raise TypeError(f"effects[{i}] must be an EffectSpec, got {type(spec).__name__}")
            eff = get_effect(spec.name)
            known_short = {ep.name for ep in eff.params}
            for k in spec.params:
                if k not in known_short:
                    raise KeyError(f"effect {spec.name!r}: unknown parameter {k!r}; "
                                   f"known: {', '.join(sorted(known_short)) or 'none'}")
            wheres = (spec.where,) if isinstance(spec.where, str) else tuple(spec.where)
            valid = None if hook_points is None else tuple(hook_points.get(eff.hook, ()))
            for w in wheres:
                if valid is not None and w not in valid:
                    raise KeyError(f"{model}: effect {spec.name!r} ({eff.hook} hook) cannot apply at "
                                   f"{w!r}; valid places: {', '.join(valid) or 'none'}")
                psyms = {}
                for ep in eff.params:
                    full = f"{w}.{spec.name}.{ep.name}"
                    if any(p.name == full for p in self.parameters):
                        raise ValueError(f"{model}: effect {spec.name!r} switched on twice at {w!r}")
                    value = float(spec.params.get(ep.name, ep.default))
                    if not math.isfinite(value):
                        raise ValueError(f"effect {spec.name!r}: parameter {ep.name!r} = {value} is not finite")
                    if (ep.min is not None and value < ep.min) or (ep.max is not None and value > ep.max):
                        raise ValueError(f"effect {spec.name!r}: parameter {ep.name!r} = {value} "
                                         f"outside [{ep.min}, {ep.max}]")
                    sym = ca.SX.sym(full)
                    psyms[ep.name] = sym
                    self.parameters.append(Parameter(full, value, ep.unit, ep.description,
                                                     f"Effect {spec.name!r} at {w!r}",
                                                     ep.min, ep.max, ep.variability))
                    self.p_syms.append(sym)
                self._by_hook[eff.hook].append(_Instance(i, eff, w, psyms))

    # states are created when an effect is applied at a site
    def _states_for(self, inst: _Instance, site: str) -> ca.SX:
        eff = inst.effect
        if not eff.states:
            return ca.SX(0, 1)
        key = f"{site}|{eff.name}"
        if key in self._sites:
            raise ValueError(f"{self.model}: effect {eff.name!r} applied twice at site {site!r}")
        self._sites.add(key)
        zs = []
        for st in eff.states:
            name = f"z.{site}.{eff.name}.{st.name}"
            s = ca.SX.sym(name)
            zs.append(s)
            self.states.append(Variable(name, st.unit, st.description, st.start))
            self.x_syms.append(s)
        return ca.vertcat(*zs)

    def _call(self, inst: _Instance, ctx, site: str):
        z = self._states_for(inst, site)
        value, zdot = inst.effect.apply(ctx, inst.p, z)
        if z.numel() > 0:
            if zdot is None or ca.SX(zdot).numel() != z.numel():
                raise ValueError(f"effect {inst.effect.name!r} must return {z.numel()} state derivative(s)")
            self.xdot.append(ca.reshape(ca.SX(zdot), -1, 1))
        return value

    def active(self, hook: str, where: str) -> bool:
        return any(i.where == where for i in self._by_hook[hook])

    def generalized_force(self, where: str, q, dq, tau_drive=0.0) -> ca.SX:
        """Sum of the generalised forces added at coordinate ``where``."""
        total = ca.SX(0)
        for inst in self._by_hook["generalized_force"]:
            if inst.where == where:
                total = total + self._call(inst, ForceContext(where, q, dq, ca.SX(tau_drive)), where)
        return total

    def actuator(self, where: str, tau_cmd, q, dq) -> ca.SX:
        """The torque delivered by motor ``where`` given the commanded torque."""
        tau = ca.SX(tau_cmd)
        for inst in self._by_hook["actuator"]:
            if inst.where == where:
                tau = self._call(inst, ActuatorContext(where, tau, q, dq), where)
        return tau

    def transmission(self, where: str, strand: str, stretch, stretch_rate, pretension, stiffness,
                     damping) -> ca.SX:
        """Unclamped strand tension: the nominal law, then the transmission effects in order."""
        tension = pretension + stiffness * stretch + damping * stretch_rate
        for inst in self._by_hook["transmission"]:
            if inst.where == where:
                ctx = TransmissionContext(where, strand, stretch, stretch_rate, pretension,
                                          stiffness, damping, tension)
                tension = self._call(inst, ctx, f"{where}.{strand}")
        return tension

    def inertia(self, where: str, kind: str, mass, com_x, com_z, inertia) -> InertiaContext:
        ctx = InertiaContext(where, kind, mass, com_x, com_z, inertia)
        for inst in self._by_hook["inertia"]:
            if inst.where == where:
                new = inst.effect.apply(ctx, inst.p, ca.SX(0, 1))
                ctx = new[0] if isinstance(new, tuple) else new
        return ctx


# --- the two effects implemented here -----------------------------------------------------------
def _coulomb(ctx: ForceContext, p, z):
    # Regularised Coulomb friction: -fc * (2/pi) * atan(dq / v_eps). The atan form makes the DFKI
    # rigs' published law cf*atan(100*qd) exactly representable (fc = cf*pi/2, v_eps = 0.01).
    return -p["fc"] * (2.0 / math.pi) * ca.atan(ctx.dq / p["v_eps"]), None


def _viscous(ctx: ForceContext, p, z):
    return -p["b"] * ctx.dq, None


register(EffectDef(
    "coulomb_friction", "generalized_force", _coulomb,
    params=(EffectParam("fc", 0.0, "N*m", "Coulomb friction level (|force| as dq → ±inf); N for "
                        "prismatic coordinates", min=0.0),
            EffectParam("v_eps", 0.01, "rad/s", "regularisation velocity: at dq = v_eps the "
                        "friction is half its level", min=1e-9)),
    description="Regularised Coulomb friction Q = -fc*(2/pi)*atan(dq/v_eps) at a coordinate."))

register(EffectDef(
    "viscous_friction", "generalized_force", _viscous,
    params=(EffectParam("b", 0.0, "N*m*s/rad", "viscous coefficient", min=0.0),),
    description="Viscous friction Q = -b*dq at a coordinate."))
