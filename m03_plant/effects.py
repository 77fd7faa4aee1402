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
from dataclasses import dataclass, field, replace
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
    # False for a numerical setting (a regularisation width) that identification keeps fixed
    identify: bool = True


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
    # identification hints (m03_plant.ident): effects this one contains as a special case at the
    # same place (tried as a replacement, not on top), and extra starting values for the fit
    generalises: tuple[str, ...] = ()
    starts: tuple[Mapping[str, float], ...] = ()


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
                        "friction is half its level", min=1e-9, identify=False)),
    description="Regularised Coulomb friction Q = -fc*(2/pi)*atan(dq/v_eps) at a coordinate "
                "(Olsson, Astrom, Canudas de Wit et al. 1998, 'Friction models and friction "
                "compensation', Eur. J. Control 4(3); the DFKI rigs' law cf*atan(100*qd)).",
    starts=({"fc": 0.05}, {"fc": 0.5})))

register(EffectDef(
    "viscous_friction", "generalized_force", _viscous,
    params=(EffectParam("b", 0.0, "N*m*s/rad", "viscous coefficient", min=0.0),),
    description="Viscous friction Q = -b*dq at a coordinate (Olsson et al. 1998, Eur. J. "
                "Control 4(3): the linear, lubricated part of the Stribeck curve).",
    starts=({"b": 0.01}, {"b": 0.1})))


# --- the effect library (m03_plant.ident identifies these) ---------------------------------------
# Each effect below is a physical term on one hook, with named parameters (units, bounds) and its
# law and a reference in its description. Regularisations (v_eps, eps) are numerical settings,
# not identified (EffectParam.identify = False).
def _sabs(x, eps):
    """Smooth |x| (sqrt(x^2 + eps^2)), differentiable at 0 for the solvers and the fit."""
    return ca.sqrt(x * x + eps * eps)


def _sign(dq, v_eps):
    """Regularised sign: (2/pi)*atan(dq/v_eps), the same regularisation as coulomb_friction."""
    return (2.0 / math.pi) * ca.atan(dq / v_eps)


def _stribeck(ctx: ForceContext, p, z):
    level = p["fc"] + (p["fs"] - p["fc"]) * ca.exp(-(ctx.dq / p["vs"]) ** 2)
    return -level * _sign(ctx.dq, p["v_eps"]), None


register(EffectDef(
    "stribeck_friction", "generalized_force", _stribeck,
    params=(EffectParam("fc", 0.05, "N*m", "Coulomb (sliding) friction level", min=0.0, max=100.0),
            EffectParam("fs", 0.1, "N*m", "static (breakaway) friction level", min=0.0, max=100.0),
            EffectParam("vs", 0.1, "rad/s", "Stribeck velocity: width of the low-speed hump",
                        min=1e-3, max=100.0),
            EffectParam("v_eps", 0.01, "rad/s", "sign regularisation velocity", min=1e-9,
                        identify=False)),
    description="Stribeck friction Q = -(fc + (fs - fc)*exp(-(dq/vs)^2)) * (2/pi)*atan(dq/v_eps): "
                "static friction fs at rest falling to the sliding level fc above |dq| ~ vs "
                "(Armstrong-Helouvry, Dupont, Canudas de Wit 1994, Automatica 30(7), eq. for the "
                "'Stribeck curve'). Contains coulomb_friction (fs = fc).",
    generalises=("coulomb_friction",),
    starts=({"fc": 0.05, "fs": 0.2, "vs": 0.05}, {"fc": 0.1, "fs": 0.3, "vs": 0.3})))


def _load_dependent(ctx: ForceContext, p, z):
    level = p["mu"] * _sabs(ctx.tau_drive, p["tau_eps"])
    return -level * _sign(ctx.dq, p["v_eps"]), None


register(EffectDef(
    "load_dependent_friction", "generalized_force", _load_dependent,
    params=(EffectParam("mu", 0.05, "1", "friction level per unit of transmitted drive torque "
                        "(1 - gearbox efficiency, roughly)", min=0.0, max=1.0),
            EffectParam("tau_eps", 1e-3, "N*m", "regularisation of |tau_drive|", min=1e-9,
                        identify=False),
            EffectParam("v_eps", 0.01, "rad/s", "sign regularisation velocity", min=1e-9,
                        identify=False)),
    description="Load-dependent (gear) friction Q = -mu*|tau_drive| * (2/pi)*atan(dq/v_eps): dry "
                "friction proportional to the torque the drive transmits, as in gearboxes "
                "(Hamon, Gautier, Garrec 2010, 'Dynamic identification of robots with a dry "
                "friction model depending on load and velocity', IROS; the a4*|i| term of the "
                "AK80-9 dynamometer model in docs/ak_series_can.md).",
    starts=({"mu": 0.2},)))


def _torque_offset(ctx: ForceContext, p, z):
    return p["tau0"], None


register(EffectDef(
    "torque_offset", "generalized_force", _torque_offset,
    params=(EffectParam("tau0", 0.0, "N*m", "constant generalised force (N for a prismatic "
                        "coordinate); positive drives the coordinate positive", min=-100.0, max=100.0),),
    description="Constant offset Q = tau0 at a coordinate: a current-sensor zero offset of the "
                "motor (the delivered torque differs from the reported one by a constant), or an "
                "unmodelled constant load (cable-routing spring preload, harness). The DFKI "
                "pendulum fit has such a term ('offset', data/real/README.md).",
    starts=({"tau0": 0.1}, {"tau0": -0.1})))


def _ripple(ctx: ForceContext, p, z):
    a = p["n"] * ctx.q
    return p["a_sin"] * ca.sin(a) + p["a_cos"] * ca.cos(a), None


register(EffectDef(
    "position_ripple", "generalized_force", _ripple,
    params=(EffectParam("a_sin", 0.0, "N*m", "sine amplitude", min=-100.0, max=100.0),
            EffectParam("a_cos", 0.0, "N*m", "cosine amplitude", min=-100.0, max=100.0),
            EffectParam("n", 1.0, "1/rad", "spatial frequency in periods per radian of the "
                        "coordinate (n = 1: once per turn; motor cogging: a multiple of the pole "
                        "pairs x the internal gear ratio)", min=0.1, max=500.0)),
    description="Position-dependent torque ripple Q = a_sin*sin(n*q) + a_cos*cos(n*q): cogging and "
                "torque ripple of the motor seen at the output shaft, or a once-per-turn "
                "eccentricity (n = 1) (Holtz & Springob 1996, 'Identification and compensation "
                "of torque ripple in high-precision permanent magnet motor drives', IEEE TIE 43(2)).",
    starts=tuple({"n": n, "a_sin": 0.05, "a_cos": 0.05} for n in (1.0, 2.0, 3.0, 4.0, 6.0, 8.0, 12.0))))


def _time_delay(ctx: ActuatorContext, p, z):
    # 2nd-order Pade approximant of exp(-s*T): (1 - aT s + bT^2 s^2)/(1 + aT s + bT^2 s^2),
    # a = 1/2, b = 1/12, realised as y = u - 2a*T*w2 with w1' = w2, b*T^2*w2' = u - w1 - a*T*w2.
    T = p["T"]
    w1, w2 = z[0], z[1]
    u = ctx.tau_cmd
    dw1 = w2
    dw2 = (u - w1 - 0.5 * T * w2) / (T * T / 12.0)
    return u - T * w2, ca.vertcat(dw1, dw2)


register(EffectDef(
    "time_delay", "actuator", _time_delay,
    params=(EffectParam("T", 0.005, "s", "dead time between commanded and delivered torque",
                        min=1e-3, max=0.2),),
    states=(EffectState("w1", 0.0, "N*m", "Pade state: filtered torque"),
            EffectState("w2", 0.0, "N*m/s", "Pade state: its rate")),
    description="Input dead time tau_delivered(t) = tau_cmd(t - T), realised by the 2nd-order Pade "
                "approximant of exp(-sT) (Franklin, Powell, Emami-Naeini, Feedback Control of "
                "Dynamic Systems, 'Pade approximation'): exact in phase to ~ 1/(2T) rad/s. Bus, "
                "firmware and current-loop latency of the motor.",
    starts=({"T": 0.002}, {"T": 0.02})))


def _torque_saturation(ctx: ActuatorContext, p, z):
    return p["tau_sat"] * ca.tanh(ctx.tau_cmd / p["tau_sat"]), None


register(EffectDef(
    "torque_constant_saturation", "actuator", _torque_saturation,
    params=(EffectParam("tau_sat", 20.0, "N*m", "saturation torque: the delivered torque tends to "
                        "it; at tau_cmd = tau_sat it is 24 % below the command", min=0.05, max=1e4),),
    description="Magnetic saturation of the torque constant: tau_delivered = tau_sat*tanh(tau_cmd/"
                "tau_sat) ~ tau_cmd*(1 - tau_cmd^2/(3 tau_sat^2)): the reported (current-derived) "
                "torque overstates the delivered one at high current (cf. the measured AK80-9 model "
                "gr*(a1*kt - a2*|i|)*i in docs/ak_series_can.md; Lee et al. 2019 on proprioceptive "
                "actuators).",
    starts=({"tau_sat": 2.0}, {"tau_sat": 8.0})))


def _backlash(ctx: TransmissionContext, p, z):
    h = 0.5 * p["gap"]
    s = ctx.stretch
    e = p["eps"]
    # smooth dead zone: 0 for |s| < h, s - h*sign(s) outside
    dz = s + 0.5 * (ca.sqrt((s - h) ** 2 + e * e) - ca.sqrt((s + h) ** 2 + e * e))
    return ctx.pretension + ctx.stiffness * dz + ctx.damping * ctx.stretch_rate, None


register(EffectDef(
    "backlash", "transmission", _backlash,
    params=(EffectParam("gap", 2e-4, "m", "total play of the loop in cable travel (= backlash angle "
                        "at the motor output shaft x motor pulley radius)", min=1e-7, max=0.05),
            EffectParam("eps", 1e-6, "m", "smoothing of the dead-zone corners", min=1e-12,
                        identify=False)),
    description="Backlash as a dead zone in the strand stretch: no elastic force change while the "
                "loop crosses its play gap, T = T0 + k*dz(s) + c*ds with dz(s) = 0 for |s| < gap/2, "
                "s - sign(s)*gap/2 outside (Nordin & Gutman 2002, 'Controlling mechanical systems "
                "with backlash - a survey', Automatica 38, dead-zone model). Motor gearbox play seen "
                "through the cable (paper, Section 2.2: the cable divides it by 3 at the joint).",
    starts=({"gap": 5e-5}, {"gap": 1e-3})))


def _cable_nonlinear(ctx: TransmissionContext, p, z):
    s = ctx.stretch
    return ctx.tension + ctx.stiffness * p["c"] * s * _sabs(s, p["eps"]), None


register(EffectDef(
    "cable_stiffness_nonlinearity", "transmission", _cable_nonlinear,
    params=(EffectParam("c", 500.0, "1/m", "relative stiffening per metre of stretch: the tangent "
                        "stiffness is k*(1 + 2c|s|); negative softens", min=-1e4, max=1e6),
            EffectParam("eps", 1e-7, "m", "regularisation of |s|", min=1e-12, identify=False)),
    description="Progressive (hardening) wire-rope elasticity T = T0 + k*s*(1 + c*|s|) + c_d*ds: "
                "strands and wires seat under load, so the rope's modulus rises with tension "
                "(Feyrer, Wire Ropes, Springer 2007, Ch. 2 'modulus of elasticity'; Costello, Theory "
                "of Wire Rope, 1997).",
    starts=({"c": 5000.0}, {"c": -200.0})))


def _cable_hysteresis(ctx: TransmissionContext, p, z):
    # Dahl model of the hysteretic (frictional) part of the strand force: z' = sigma*ds*(1 -
    # sign(ds)*z/F_h); z saturates at +-F_h with initial slope sigma.
    ds = ctx.stretch_rate
    sgn = ca.tanh(ds / p["v_eps"])
    zdot = p["sigma"] * ds * (1.0 - sgn * z[0] / p["f_h"])
    return ctx.tension + z[0], zdot


register(EffectDef(
    "cable_hysteresis", "transmission", _cable_hysteresis,
    params=(EffectParam("f_h", 5.0, "N", "half height of the tension hysteresis loop (friction "
                        "between wires and over the pulleys)", min=1e-3, max=1e4),
            EffectParam("sigma", 2e5, "N/m", "initial slope of the hysteretic force after a "
                        "reversal of the stretch rate", min=1.0, max=1e8),
            EffectParam("v_eps", 1e-4, "m/s", "sign regularisation of the stretch rate", min=1e-9,
                        identify=False)),
    states=(EffectState("f", 0.0, "N", "hysteretic force of the strand"),),
    description="Cable hysteresis by the Dahl model: T = T_elastic + z, z' = sigma*ds*(1 - "
                "sgn(ds)*z/f_h) (Dahl 1976, 'Solid friction damping of mechanical vibrations', "
                "AIAA J. 14(12); used for tendon-sheath and wire-rope drives, e.g. Do et al. 2014, "
                "Mechatronics 24). Friction of the cable over the knee pulley (paper, Fig. 4) makes "
                "tension and stretch depend on the direction of motion.",
    starts=({"f_h": 20.0, "sigma": 1e6}, {"f_h": 2.0, "sigma": 5e4})))


def _inertia_error(ctx: InertiaContext, p, z):
    return replace(ctx, inertia=ctx.inertia * (1.0 + p["rel"])), None


register(EffectDef(
    "inertia_error", "inertia", _inertia_error,
    params=(EffectParam("rel", 0.0, "1", "relative error of the inertia (about the COM for a "
                        "link; the armature for a coordinate)", min=-0.95, max=20.0),),
    description="Inertia error I' = I*(1 + rel): the CAD/assumed inertia of a link (about its "
                "COM) or of a coordinate's armature (rotor inertia x gear ratio^2) is off. Gautier & "
                "Khalil 1990 (base inertial parameters) for what is identifiable.",
    starts=({"rel": 0.5}, {"rel": -0.5})))
