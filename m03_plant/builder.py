"""PlantBuilder: assembles a PlantModel from a planar tree and the shared building blocks.

Every model (m03, joint_bench, simple_pendulum, double_pendulum) is a short script on this class:
1. declare bodies and their coordinates (``floating_base``, ``link``);
2. ``start_dynamics()``; then add drives (``mit_motor``, ``torque_motor``, ``cable_drive``), end
   stops (``joint_stop``),
   contacts (``contact_point``) and outputs (``output``), all as SX in ``q``, ``dq``, inputs and
   (for accelerometers) ``ddq``;
3. ``build(...)`` → PlantModel with ode / output_fn / initial_state and the test functions.

State vector x = [q; dq; z; d]: q the generalised coordinates (names ``q.<coord>``), dq their rates
(``dq.<coord>``), z the effect states (``z.<site>.<effect>.<state>``), d the discrete states
(``d.<motor>.tau_ff_filtered``: each MIT motor's firmware t_ff filter, updated exactly per
sub-step by the integrators; see ``PlantModel.discrete``).
Dynamics: M(q) ddq = Q - h(q, dq), Q = drives + cables + contacts + effect forces.
"""
from __future__ import annotations

import casadi as ca

from . import blocks
from .effects import EffectSet, HOOKS
from .framework import DerivedQuantity, PlantModel, Variable
from .multibody import PlanarTree
from .params import ParamFile, ParameterError


class PlantBuilder:
    def __init__(self, name: str, description: str, pf: ParamFile, effects=()):
        self.name, self.description, self.pf = name, description, pf
        self._psym = {k: ca.SX.sym(k) for k in pf.parameters}
        self._used: set[str] = set()
        self.effects = EffectSet(list(effects), None, model=name)
        self.tree = PlanarTree(gravity=self.p("gravity"))
        self.hook_points: dict[str, list[str]] = {h: [] for h in HOOKS}
        self.notes: list[str] = list(pf.notes)
        self.inputs: list[tuple[Variable, ca.SX]] = []
        self.outputs: list[tuple[Variable, ca.SX]] = []
        self._Q: ca.SX | None = None
        self._Q_contact: ca.SX | None = None   # the ground contacts' share of _Q
        self._tau_drive: dict[str, ca.SX] = {}
        self.q = self.dq = self.ddq = None
        self._elastic = ca.SX(0)   # nominal cable and end-stop spring energy (effects not included)
        # structure records (SX in the parameters) for generators such as m03_plant.mjcf
        self.motors: list[dict] = []
        self.cables: list[dict] = []
        self.contacts: list[dict] = []
        self.stops: list[dict] = []
        self.derived: list[tuple[DerivedQuantity, ca.SX]] = []
        # discrete states: (variable, symbol, value after a span h, value held over it, the
        # continuous limit of its rate); h is this symbol
        self._h_discrete = ca.SX.sym("h_discrete")
        self._discrete: list[tuple[Variable, ca.SX, ca.SX, ca.SX, ca.SX]] = []

    # --- parameters ----------------------------------------------------------------------
    def p(self, name: str) -> ca.SX:
        """The SX symbol of a file parameter (ParameterError naming the file if absent)."""
        if name not in self._psym:
            raise ParameterError(f"{self.pf.path}: missing parameter {name!r} (needed by model {self.name!r})")
        self._used.add(name)
        return self._psym[name]

    def value(self, name: str) -> float:
        """Numeric value of a file parameter (only for structural choices made at build time)."""
        self.p(name)
        return self.pf[name].value

    def derived_quantity(self, name: str, expr, unit: str, description: str, min: float = 0.0,
                         strict: bool = True) -> ca.SX:
        """Declare a physical quantity computed from parameters that must stay above ``min``
        (e.g. the torso mass total - legs) and return ``expr`` for use in the model, so the checked
        expression is the one the model uses. ``build`` refuses default/overridden values that
        violate it (ParameterError naming it); the FMU checks it at initialisation."""
        if any(d.name == name for d, _ in self.derived):
            raise ValueError(f"{self.name}: derived quantity {name!r} declared twice")
        self.derived.append((DerivedQuantity(name, unit, description, float(min), strict), ca.SX(expr)))
        return expr

    # --- structure -------------------------------------------------------------------------
    def _inertial(self, where, kind, mass, cx, cz, inertia):
        self.hook_points["inertia"].append(where)
        ctx = self.effects.inertia(where, kind, mass, cx, cz, inertia)
        return ctx.mass, ctx.com_x, ctx.com_z, ctx.inertia

    def coordinate_hooks(self, coord: str, armature=0.0):
        self.hook_points["generalized_force"].append(coord)
        return self._inertial(coord, "coordinate", 0, 0, 0, armature)[3]

    def floating_base(self, body: str, mass, com, inertia):
        m, cx, cz, i = self._inertial(body, "link", mass, com[0], com[1], inertia)
        self.tree.add_floating_base(body, m, (cx, cz), i)
        for c in ("base.x", "base.z", "base.pitch"):
            self.coordinate_hooks(c)

    def link(self, name, parent, joint, joint_pos, mass, com, inertia, armature=0.0, rotor=None):
        """A body on a revolute joint (coordinate ``joint``) or welded (``joint=None``).

        ``armature``: reflected rotor inertia J*GR^2 on the joint's diagonal. ``rotor`` =
        (J, signed ratio, kappa): the driving rotor sits on ``parent`` and its coupling to the
        parent's rotation is added (see PlanarTree.add_rotor_coupling; kappa 0 = armature only)."""
        m, cx, cz, i = self._inertial(name, "link", mass, com[0], com[1], inertia)
        arm = self.coordinate_hooks(joint, armature) if joint is not None else 0.0
        self.tree.add_body(name, parent, joint, joint_pos, m, (cx, cz), i, armature=arm)
        if rotor is not None and joint is not None:
            self.tree.add_rotor_coupling(joint, parent, *rotor)

    # --- dynamics --------------------------------------------------------------------------
    def start_dynamics(self):
        n = self.tree.nq
        self.q = ca.SX.sym("q", n)
        self.dq = ca.SX.sym("dq", n)
        self.ddq = ca.SX.sym("ddq", n)
        self._Q = ca.SX(n, 1)
        self._Q_contact = ca.SX(n, 1)
        self.M, self.h = self.tree.mass_matrix_and_bias(self.q, self.dq)
        self.poses = self.tree.kinematics(self.q)

    def idx(self, coord: str) -> int:
        return self.tree.coordinates.index(coord)

    def qc(self, coord):
        return self.q[self.idx(coord)]

    def dqc(self, coord):
        return self.dq[self.idx(coord)]

    def ddqc(self, coord):
        return self.ddq[self.idx(coord)]

    def add_force(self, coord: str, f):
        self._Q[self.idx(coord)] += f

    def add_point_force(self, body: str, offset, fx, fz):
        """Apply a world-frame force at a point of a body: Q += J^T F."""
        pt = self.tree.point(self.q, body, offset)
        J = ca.jacobian(pt, self.q)
        self._Q += J.T @ ca.vertcat(fx, fz)

    def input(self, name, unit="", description="", start=0.0, min=None, max=None) -> ca.SX:
        s = ca.SX.sym(name)
        self.inputs.append((Variable(name, unit, description, start, min, max), s))
        return s

    def output(self, name, expr, unit="", description=""):
        if any(v.name == name for v, _ in self.outputs):
            raise ValueError(f"{self.name}: output {name!r} defined twice")
        self.outputs.append((Variable(name, unit, description), ca.SX(expr)))

    def point(self, body, offset):
        return self.tree.point(self.q, body, offset)

    def point_velocity(self, body, offset):
        pt = self.point(body, offset)
        return ca.jacobian(pt, self.q) @ self.dq

    def point_acceleration(self, body, offset):
        pt = self.point(body, offset)
        J = ca.jacobian(pt, self.q)
        return J @ self.ddq + ca.jacobian(J @ self.dq, self.q) @ self.dq

    # --- drives ----------------------------------------------------------------------------
    def actuator(self, name: str, coord: str, tau_cmd, tau_peak=None, kind: str = "user") -> ca.SX:
        """A user's own drive: the torque expression ``tau_cmd`` (SX in the builder's inputs,
        parameters and states — e.g. ``Kt*GR*i`` for a current-driven motor) delivered to
        coordinate ``coord`` through the ``actuator`` effect hook at ``name`` (so the actuator
        effects — time delay, torque-constant saturation — and the load-dependent friction of
        ``coord`` apply to it, and ``m03 ident`` lists ``name`` as a candidate place). Returns the
        delivered torque (after the hook's effects); its outputs are the caller's to define
        (``output``). The framework's ``mit_motor`` and ``torque_motor`` are built on it."""
        if self._Q is None:
            raise ValueError(f"{self.name}: actuator {name!r} before start_dynamics()")
        if name in self.hook_points["actuator"]:
            raise ValueError(f"{self.name}: actuator {name!r} defined twice")
        tau = self._deliver(name, coord, tau_cmd)
        if kind == "user":
            self.motors.append(dict(name=name, coordinate=coord, kind=kind, tau_peak=tau_peak))
        return tau

    def _deliver(self, motor: str, coord: str, tau_cmd):
        self.hook_points["actuator"].append(motor)
        q, dq = self.qc(coord), self.dqc(coord)
        tau = self.effects.actuator(motor, tau_cmd, q, dq)
        self._tau_drive[coord] = self._tau_drive.get(coord, 0) + tau
        self.add_force(coord, tau)
        return tau

    def mit_motor(self, motor: str, coord: str, tau_peak, speed_no_load, speed_full_torque,
                  describe: str = "", protocol: str | None = None) -> ca.SX:
        """An AK-series motor in MIT mode driving coordinate ``coord`` (its output shaft).

        Inputs ``motor.{p_des,v_des,kp,kd,tau_ff,enable}``; outputs ``motor.{q,dq,tau}`` (output
        shaft angle, rate, and the torque the motor reports = commanded torque after limits).
        The law uses the feed-forward as BK's firmware filters it (every 25 us cycle
        f <- 0.9 f + 0.1 t_ff, ``blocks.tff_filter_update``): f is the discrete state
        ``d.<motor>.tau_ff_filtered``, 0 at the start and reset to 0 while the motor is disabled;
        over a sub-step the law takes the mean of f over the sub-step's cycles, and the reported
        torque ``motor.tau`` uses f's current value.
        ``protocol``: prefix of the file parameters ``<protocol>_mit_{p,v,kp,kd,t}_max`` giving the
        command ranges of the motor's MIT protocol (p_des, v_des, tau_ff in +-max, kp and kd in
        0..max); they become the inputs' min/max, so an FMU refuses a command the motor could
        not even encode. Read at build time (structural). None: p/v/tau_ff unbounded, kp/kd >= 0.
        Returns the reported torque."""
        if protocol is None:
            rng = dict(p=None, v=None, kp=None, kd=None, t=None)
        else:
            rng = {k: self.value(f"{protocol}_mit_{k}_max") for k in ("p", "v", "kp", "kd", "t")}
        sym = lambda r: (None if r is None else -r, r)                          # noqa: E731
        spec = (("p_des", "rad", *sym(rng["p"]), "position target"),
                ("v_des", "rad/s", *sym(rng["v"]), "velocity target"),
                ("kp", "N*m/rad", 0.0, rng["kp"], "position gain"),
                ("kd", "N*m*s/rad", 0.0, rng["kd"], "velocity gain"),
                ("tau_ff", "N*m", *sym(rng["t"]), "feed-forward torque"),
                ("enable", "1", 0.0, 1.0,
                 "enable: on (the motor drives) when enable > 0.5, off (zero torque) otherwise; "
                 "an FMI Boolean in the FMU (true 1, false 0)"))
        where = f" ({protocol}_mit_* parameters)" if protocol is not None else ""
        u = {k: self.input(f"{motor}.{k}", unit, f"{describe} MIT {text}"
                           + (f", range [{lo:g}, {hi:g}] of the motor's MIT protocol{where}"
                              if k != "enable" and hi is not None else ""), 0.0, lo, hi)
             for k, unit, lo, hi, text in spec}
        if protocol is not None:
            key = f"{protocol}_envelope_span"
            if not any(d.name == key for d, _ in self.derived):
                self.derived_quantity(key, speed_no_load - speed_full_torque, "rad/s",
                                      f"{protocol}_no_load_speed - {protocol}_full_torque_speed: "
                                      "the torque-speed envelope falls from peak torque to 0 "
                                      "between them", strict=False)
        q, dq = self.qc(coord), self.dqc(coord)
        f = self.discrete_state(
            f"d.{motor}.tau_ff_filtered", "N*m",
            f"{describe} feed-forward torque as the motor's firmware filters it (f <- 0.9 f + 0.1 "
            "tau_ff every 25 us cycle; 0 while disabled), what its MIT law uses",
            lambda f, h: blocks.tff_filter_update(f, u["tau_ff"], u["enable"], h),
            lambda f: blocks.tff_filter_rate(f, u["tau_ff"], u["enable"]))
        tau = blocks.motor_torque(u["p_des"], u["v_des"], u["kp"], u["kd"], f,
                                  u["enable"], q, dq, tau_peak, speed_no_load, speed_full_torque)
        self._deliver(motor, coord, tau)
        self.motors.append(dict(name=motor, coordinate=coord, kind="mit", tau_peak=tau_peak))
        self.output(f"{motor}.q", q, "rad", f"{describe} motor output-shaft angle")
        self.output(f"{motor}.dq", dq, "rad/s", f"{describe} motor output-shaft speed")
        self.output(f"{motor}.tau", tau, "N*m", f"{describe} torque the motor reports (commanded, limited)")
        return tau

    def discrete_state(self, name: str, unit: str, description: str, update, rate) -> ca.SX:
        """A state updated per sub-step rather than continuously (``PlantModel.discrete``):
        returns its symbol for use in the model. ``update(d, h)`` -> (d after a span of h s with
        the inputs held, the value the continuous dynamics see over that span), SX in the
        builder's inputs, parameters and states; ``rate(d)`` -> the continuous limit of dd/dt
        (the ode's row, for consumers of the ode alone). It starts at 0."""
        if any(v.name == name for v, *_ in self._discrete):
            raise ValueError(f"{self.name}: discrete state {name!r} defined twice")
        d = ca.SX.sym(name)
        d_next, d_held = update(d, self._h_discrete)
        self._discrete.append((Variable(name, unit, description), d, ca.SX(d_next),
                               ca.SX(d_held), ca.SX(rate(d))))
        return d

    def torque_motor(self, motor: str, coord: str, tau_peak, describe: str = "") -> ca.SX:
        """A torque-driven motor (input ``motor.tau_cmd``), clamped to +-tau_peak.
        Outputs ``motor.{q,dq,tau}``; tau is the commanded torque after the clamp (reported)."""
        cmd = self.input(f"{motor}.tau_cmd", "N*m", f"{describe} commanded torque")
        tau = ca.fmin(tau_peak, ca.fmax(-tau_peak, cmd))
        self._deliver(motor, coord, tau)
        self.motors.append(dict(name=motor, coordinate=coord, kind="torque", tau_peak=tau_peak))
        self.output(f"{motor}.q", self.qc(coord), "rad", f"{describe} angle")
        self.output(f"{motor}.dq", self.dqc(coord), "rad/s", f"{describe} speed")
        self.output(f"{motor}.tau", tau, "N*m", f"{describe} torque the motor reports")
        return tau

    def cable_drive(self, name: str, motor_coord: str, motor_radius, joint_terms, pretension,
                    stiffness, damping):
        """A closed cable loop of two strands between a motor pulley and joint pulley(s).

        Strand stretch (m), zero at pretension: s = motor_radius*q_motor - sum(r_i * q_i) for the
        ``pos`` strand (it pulls the joint in the + direction) and -s for the ``neg`` strand.
        ``joint_terms``: [(coordinate, effective radius)], e.g. the joint pulley and, for the
        ankle, the knee idler's term (radius = coupling * ankle pulley radius).
        Tension T = max(0, T0 + k*s + c*ds) per strand (transmission effects act before the max);
        generalised forces Q = -T * ds/dq. Returns (T_pos, T_neg)."""
        self.hook_points["transmission"].append(name)
        self.cables.append(dict(name=name, terms=[(motor_coord, motor_radius)]
                                + [(c, -r) for c, r in joint_terms],
                                pretension=pretension, stiffness=stiffness, damping=damping))
        s = motor_radius * self.qc(motor_coord) - sum(r * self.qc(c) for c, r in joint_terms)
        ds = ca.jacobian(s, self.q) @ self.dq
        a = ca.jacobian(s, self.q).T
        tensions = []
        for strand, sign in (("pos", 1.0), ("neg", -1.0)):
            t = blocks.strand_tension(self.effects.transmission(
                name, strand, sign * s, sign * ds, pretension, stiffness, damping))
            self._Q += -t * sign * a
            tensions.append(t)
            # nominal strand potential (T0 + k s)^2 / 2k while taut: for the energy function
            t_nom = pretension + stiffness * sign * s
            self._elastic += ca.if_else(t_nom > 0, t_nom ** 2 / (2 * ca.fmax(stiffness, 1e-12)), 0)
            self.output(f"{name}.cable.tension_{strand}", t, "N",
                        f"tension of the {strand} strand of the {name} cable loop")
        return tuple(tensions)

    def joint_stop(self, coord: str, lower, upper, stiffness, damping):
        """End stops of coordinate ``coord`` outside [lower, upper] (blocks.joint_stop_torque)."""
        self.stops.append(dict(coordinate=coord, lower=lower, upper=upper))
        q = self.qc(coord)
        self.add_force(coord, blocks.joint_stop_torque(q, self.dqc(coord), lower, upper,
                                                       stiffness, damping))
        # its spring's potential, for the energy function
        self._elastic += 0.5 * stiffness * (ca.fmax(0, lower - q) ** 2 + ca.fmax(0, q - upper) ** 2)

    def contact_point(self, name: str, body: str, offset, stiffness, damping, friction, v_slip,
                      outward=(0.0, -1.0)):
        """Ground contact at a point of ``body``; outputs ``name.x``, ``name.z`` (its position) and
        ``name.fn``, ``name.ft`` (normal = world z and tangential = world x force on the robot).

        ``outward``: direction (body frame, need not be unit) in which the body's surface faces
        at the point - (0, -1) for a sole, diagonal for a corner. The contact law ignores it; the
        MJCF generator places its collision sphere inside the body along it."""
        self.contacts.append(dict(name=name, body=body, offset=offset, stiffness=stiffness,
                                  damping=damping, friction=friction, v_slip=v_slip,
                                  outward=outward))
        pt = self.point(body, offset)
        v = self.point_velocity(body, offset)
        fn, ft = blocks.contact_point_force(pt[1], v[0], v[1], stiffness, damping, friction, v_slip)
        J = ca.jacobian(pt, self.q)
        self._Q += J.T @ ca.vertcat(ft, fn)
        self._Q_contact += J.T @ ca.vertcat(ft, fn)
        self.output(f"{name}.x", pt[0], "m", f"world x of contact point {name}")
        self.output(f"{name}.z", pt[1], "m", f"height of contact point {name} above the ground")
        self.output(f"{name}.fn", fn, "N", f"normal ground force at {name}")
        self.output(f"{name}.ft", ft, "N", f"tangential (x) ground force at {name}")
        return fn, ft

    # --- numbers -------------------------------------------------------------------------
    def parameter_symbols(self) -> ca.SX:
        """SX vector of all parameters in PlantModel order (file parameters, then effects')."""
        return ca.vertcat(*[self._psym[k] for k in self.pf.parameters], *self.effects.p_syms)

    def parameter_values(self) -> list[float]:
        return [self.pf.parameters[k].value for k in self.pf.parameters] + \
            [p.value for p in self.effects.parameters]

    def numeric(self, expr, p=None) -> float:
        """Evaluate an SX expression of the parameters (default values unless ``p`` given)."""
        f = ca.Function("num", [self.parameter_symbols()], [ca.SX(expr)])
        return float(f(self.parameter_values() if p is None else p))

    # --- assembly --------------------------------------------------------------------------
    def build(self, initial_pose: dict | None = None, solve_for=(), balance=(), guess: dict | None = None,
              newton_iterations: int = 20, newton_step_limit: float = 0.01) -> PlantModel:
        """Finish the model.

        ``initial_pose``: coordinate → SX (in parameters) of the initial state (others 0).
        ``solve_for`` / ``balance``: coordinates whose initial values are found by Newton's method
        (``newton_iterations`` unrolled steps with each component's step clipped to
        ``newton_step_limit``; code-generatable) so that the generalised-force
        residual Q - h at the ``balance`` coordinates vanishes at rest with all inputs zero;
        ``guess`` gives their starting values (default: the pose)."""
        for c in self.tree.coordinates:
            i = self.idx(c)
            self._Q[i] += self.effects.generalized_force(c, self.q[i], self.dq[i],
                                                         self._tau_drive.get(c, 0.0))
        unused = set(self.pf.parameters) - self._used
        if unused:
            raise ParameterError(f"{self.pf.path}: unknown parameter(s) {sorted(unused)} "
                                 f"(not used by model {self.name!r})")
        self._check_effect_places()
        derived_fn = ca.Function("derived", [self.parameter_symbols()],
                                 [ca.vertcat(*[e for _, e in self.derived]) if self.derived
                                  else ca.SX(0, 1)])
        self._check_derived(derived_fn)
        n = self.tree.nq
        z = ca.vertcat(*self.effects.x_syms) if self.effects.x_syms else ca.SX(0, 1)
        zdot = ca.vertcat(*self.effects.xdot) if self.effects.xdot else ca.SX(0, 1)
        disc = self._discrete
        d = ca.vertcat(*[e[1] for e in disc]) if disc else ca.SX(0, 1)
        nd = d.numel()
        u = ca.vertcat(*[s for _, s in self.inputs]) if self.inputs else ca.SX(0, 1)
        params = [self.pf.parameters[k] for k in self.pf.parameters] + list(self.effects.parameters)
        p = ca.vertcat(*[self._psym[k] for k in self.pf.parameters], *self.effects.p_syms)
        x = ca.vertcat(self.q, self.dq, z, d)
        ddq = self.tree.solve_mass_matrix(self.M, self._Q - self.h)
        xdot = ca.vertcat(self.dq, ddq, zdot, *[e[4] for e in disc])
        ode = ca.Function("ode", [x, u, p], [xdot], ["x", "u", "p"], ["xdot"])
        y = ca.vertcat(*[e for _, e in self.outputs]) if self.outputs else ca.SX(0, 1)
        y = ca.substitute(y, self.ddq, ddq)
        output_fn = ca.Function("outputs", [x, u, p], [y], ["x", "u", "p"], ["y"])

        # initial state: pose, then Newton on the static residual at rest, inputs zero
        pose = dict(initial_pose or {})
        q0 = ca.vertcat(*[ca.SX(pose.get(c, 0.0)) for c in self.tree.coordinates])
        z0 = ca.DM([s.start for s in self.effects.states]) if self.effects.states else ca.DM(0, 1)
        residual_all = ca.substitute(self._Q - self.h, ca.vertcat(self.dq, u, z, d),
                                     ca.vertcat(ca.DM.zeros(n), ca.DM.zeros(u.numel()), z0,
                                                ca.DM.zeros(nd)))
        if len(solve_for) != len(balance):
            raise ValueError(f"{self.name}: solve_for and balance must have the same length")
        if solve_for:
            ui = [self.idx(c) for c in solve_for]
            bi = [self.idx(c) for c in balance]
            yv = ca.SX.sym("y", len(ui))
            qy = ca.SX(q0)
            for k, i in enumerate(ui):
                qy[i] = yv[k]
            r = ca.substitute(residual_all[bi], self.q, qy)
            rf = ca.Function("r", [yv, p], [r, ca.jacobian(r, yv)])
            g = dict(guess or {})
            yk = ca.vertcat(*[ca.SX(g.get(c, pose.get(c, 0.0))) for c in solve_for])
            y_guess = yk
            for _ in range(newton_iterations):
                rk, jk = rf(yk, p)
                # Newton step, each component clipped to +-newton_step_limit (m or rad): keeps
                # the iteration finite where the residual is flat (slack strand, backlash band)
                step = ca.solve(jk, rk)
                yk = yk - ca.fmin(newton_step_limit, ca.fmax(-newton_step_limit, step))
            # not converged (no static solution, e.g. contact switched off; NaN compares false):
            # fall back to the guessed pose rather than hand out NaN
            r_end = ca.mmax(ca.fabs(rf(yk, p)[0]))
            init_residual = ca.if_else(r_end < 1e-6, r_end, ca.inf)
            yk = ca.if_else(r_end < 1e-6, yk, y_guess)
            for k, i in enumerate(ui):
                q0[i] = yk[k]
        x0 = ca.vertcat(q0, ca.DM.zeros(n), z0, ca.DM.zeros(nd))
        initial_state = ca.Function("initial_state", [p], [x0], ["p"], ["x0"])
        if not solve_for:
            init_residual = ca.SX(0)

        kin, pot = self.tree.energy(self.q, self.dq)
        functions = {
            "mass_matrix": ca.Function("mass_matrix", [self.q, p], [self.M]),
            "bias": ca.Function("bias", [self.q, self.dq, p], [self.h]),
            # [kinetic, gravity + nominal cable and end-stop springs]; contact and effects not included
            "energy": ca.Function("energy", [x, p], [kin, pot + self._elastic]),
            "hold_torque": ca.Function("hold_torque", [x, p],
                                       [-ca.substitute(self._Q - self.h, ca.vertcat(self.dq, u, z),
                                                       ca.vertcat(ca.DM.zeros(n), ca.DM.zeros(u.numel()), z))]),
            "generalized_force": ca.Function("generalized_force", [x, u, p], [self._Q]),
            # the ground contacts' part of it (J^T [Ft; Fn] summed over the contact points): the
            # integrator treats its velocity Jacobian (contact damping, regularised friction, the
            # stiffest dissipative forces) by backward Euler (m03_plant.integrators)
            "contact_force": ca.Function("contact_force", [x, u, p], [self._Q_contact]),
            # max |static residual| of initial_state(p); inf when no static solution was found
            # (initial_state then returns the guessed pose)
            "initial_residual": ca.Function("initial_residual", [p], [init_residual]),
            "derived": derived_fn,
        }
        if disc:
            functions["discrete_update"] = ca.Function(
                "discrete_update", [x, u, p, self._h_discrete],
                [ca.vertcat(*[e[2] for e in disc]), ca.vertcat(*[e[3] for e in disc])],
                ["x", "u", "p", "h"], ["d_next", "d_held"])
        states = tuple([Variable(f"q.{c}", self.tree.coordinate_unit(c), self._coordinate_text(c))
                        for c in self.tree.coordinates]
                       + [Variable(f"dq.{c}", self.tree.coordinate_unit(c) + "/s",
                                   f"rate of {self._coordinate_text(c)}") for c in self.tree.coordinates]
                       + self.effects.states + [e[0] for e in disc])
        return PlantModel(
            name=self.name, description=self.description, states=states,
            inputs=tuple(v for v, _ in self.inputs), parameters=tuple(params),
            outputs=tuple(v for v, _ in self.outputs), ode=ode, output_fn=output_fn,
            initial_state=initial_state, notes=tuple(self.notes),
            coordinates=tuple(self.tree.coordinates),
            hook_points={h: tuple(dict.fromkeys(v)) for h, v in self.hook_points.items()},
            functions=functions,
            motors={m["name"]: (m["kind"], m["coordinate"]) for m in self.motors},
            derived=tuple(q for q, _ in self.derived),
            discrete=tuple(e[0].name for e in disc))

    def _check_derived(self, derived_fn: ca.Function) -> None:
        values = [float(v) for v in ca.DM(derived_fn(self.parameter_values())).full().ravel()]
        bad = [d.message(v) for (d, _), v in zip(self.derived, values) if d.violated(v)]
        if bad:
            raise ParameterError(f"{self.pf.path}: model {self.name!r}: " + "; ".join(bad))

    def _coordinate_text(self, c: str) -> str:
        """What a generalised coordinate is, for the state descriptions."""
        if c in ("base.x", "base.z") and self.tree.floating_base is not None:
            return f"{c}: {'horizontal' if c == 'base.x' else 'vertical'} position of the floating base " \
                   f"({self.tree.floating_base}) frame origin in the world"
        if c == "base.pitch" and self.tree.floating_base is not None:
            return f"{c}: pitch angle of the floating base ({self.tree.floating_base})"
        body = next(b for b in self.tree.bodies if b.joint == c)
        motor = next((m["name"] for m in self.motors if m["coordinate"] == c), None)
        if motor is not None and body.name.endswith(".pulley"):
            return f"{c}: output-shaft angle of motor {motor} relative to {body.parent or 'the world'}"
        driven = f", driven directly by motor {motor}" if motor is not None else ""
        return f"{c}: angle of joint {body.parent or 'world'} -> {body.name}{driven}"

    def _check_effect_places(self):
        for hook, insts in self.effects._by_hook.items():
            valid = tuple(dict.fromkeys(self.hook_points[hook]))
            for inst in insts:
                if inst.where not in valid:
                    raise KeyError(f"{self.name}: effect {inst.effect.name!r} ({hook} hook) cannot apply "
                                   f"at {inst.where!r}; valid places: {', '.join(valid) or 'none'}")
