"""Small plants built directly on the PlantModel contract, for FMU tests that must not depend on
the M03 model: they show the FMU glue and packaging are generic.

``mit_pendulum()``: a damped pendulum driven by one AK-style motor running the MIT law
tau = clip(enable * (kp (p_des - q) + kd (v_des - dq) + tau_ff), -tau_max, tau_max)
inside the continuous dynamics — the same input naming as an M03 motor.
"""
from __future__ import annotations

import casadi as ca

from m03_plant.framework import Parameter, PlantModel, Variable

MOTOR = "joint"


def mit_pendulum(name: str = "mit_pendulum") -> PlantModel:
    x = ca.SX.sym("x", 2)
    u = ca.SX.sym("u", 6)
    p = ca.SX.sym("p", 5)
    q, dq = x[0], x[1]
    p_des, v_des, kp, kd, tau_ff, enable = (u[i] for i in range(6))
    mass, length, damping, tau_max, g = (p[i] for i in range(5))
    tau_cmd = enable * (kp * (p_des - q) + kd * (v_des - dq) + tau_ff)
    tau = ca.fmin(ca.fmax(tau_cmd, -tau_max), tau_max)
    inertia = mass * length ** 2
    ddq = (tau - damping * dq - mass * g * length * ca.sin(q)) / inertia
    ode = ca.Function("ode", [x, u, p], [ca.vertcat(dq, ddq)])
    out = ca.Function("out", [x, u, p], [ca.vertcat(q, dq, tau)])
    pp = ca.SX.sym("p", 5)
    init = ca.Function("init", [pp], [ca.vertcat(0.3, 0.0)])
    m = MOTOR
    return PlantModel(
        name=name,
        description="damped pendulum behind one MIT-law motor (FMU test plant)",
        states=(Variable("q.joint", "rad"), Variable("dq.joint", "rad/s")),
        inputs=(Variable(f"{m}.p_des", "rad", "position setpoint", 0.0, -12.5, 12.5),
                Variable(f"{m}.v_des", "rad/s", "velocity setpoint", 0.0, -50.0, 50.0),
                Variable(f"{m}.kp", "N.m/rad", "position gain", 0.0, 0.0, 500.0),
                Variable(f"{m}.kd", "N.m.s/rad", "velocity gain", 0.0, 0.0, 5.0),
                Variable(f"{m}.tau_ff", "N.m", "feed-forward torque", 0.0, -18.0, 18.0),
                Variable(f"{m}.enable", "1", "1 = motor on, 0 = zero torque", 1.0, 0.0, 1.0)),
        parameters=(Parameter("mass", 0.5, "kg", "bob mass", "test value", 1e-6, 1e3),
                    Parameter("length", 0.25, "m", "rod length", "test value", 1e-4, 10.0),
                    Parameter("damping", 0.01, "N.m.s/rad", "viscous damping", "test value",
                              0.0, 10.0, "tunable"),
                    Parameter("tau_max", 18.0, "N.m", "torque limit", "AK80-9 peak", 0.0,
                              100.0, "tunable"),
                    Parameter("gravity", 9.81, "m/s2", "gravity", "standard", 0.0, 100.0)),
        outputs=(Variable(f"{m}.q", "rad", "motor position"),
                 Variable(f"{m}.dq", "rad/s", "motor velocity"),
                 Variable(f"{m}.tau", "N.m", "motor torque")),
        ode=ode, output_fn=out, initial_state=init,
        notes=("test plant",),
    )


def casadi_rk4_step(model: PlantModel) -> ca.Function:
    """One classical RK4 step (x, u, p, h) -> x_next made by CasADi's own fixed-step integrator
    (``integrator('rk', simplify=True)``), so the test plant needs no hand-written scheme."""
    x = ca.SX.sym("x", model.nx)
    u = ca.SX.sym("u", model.nu)
    p = ca.SX.sym("p", model.np)
    h = ca.SX.sym("h")
    dae = {"x": x, "p": ca.vertcat(u, p, h), "ode": h * model.ode(x, u, p)}
    rk = ca.integrator("rk", "rk", dae, 0.0, 1.0,
                       {"simplify": True, "number_of_finite_elements": 1})
    return ca.Function("step", [x, u, p, h], [rk(x0=x, p=ca.vertcat(u, p, h))["xf"]])
