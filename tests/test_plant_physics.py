"""Physics sanity of the plants against independent computations.

- Energy: with damping, friction, contact and motors off, total energy (kinetic + gravity +
  cable strain) is conserved to the integrator's order: the error falls as h^1 (euler), h^2
  (midpoint), h^4 (rk4) - double pendulum for all three, M03 in flight (13 DOF, elastic cables)
  for rk4.
- Standing: at M03's initial state the joint torques (hip motors, cable tensions at knee/ankle)
  equal the gravity load computed by Pinocchio (computeGeneralizedGravity) minus the contact
  forces mapped by Pinocchio's frame Jacobians; the robot stays put when its joints are held.
- Hooke: the steady cable error e_k1 = m_kc/3 - j_kc equals F/K in joint units (K = 2 k r_j for
  the two taut strands, k = EA/L; k r_j once one strand is slack), with and without the 3 kg
  payload (M03, equilibrium under the paper's uncompensated PD), and in a simulated bench run;
  the execution error e_k2 = (m_kt - m_kc)/3 equals tau/(3 kp).
"""
from __future__ import annotations

import casadi as ca
import numpy as np
import pinocchio as pin
import pytest
from plant_reference import pinocchio_model, to_pinocchio

from m03_plant.integrators import make_step_function
from m03_plant.mjcf import describe
from m03_plant.models import build
from m03_plant.simulate import settle_discrete, simulate

SIDES = ("l", "r")


def _order(errors, steps):
    e, h = np.asarray(errors), np.asarray(steps)
    return np.log(e[:-1] / e[1:]) / np.log(h[:-1] / h[1:])


# --- energy -----------------------------------------------------------------------------------
@pytest.mark.parametrize("method,order", [("euler", 1), ("midpoint", 2), ("rk4", 4)])
def test_energy_error_falls_at_the_integrator_order_double_pendulum(method, order):
    plant = build("double_pendulum")
    p = np.array(plant.parameter_values())
    E = plant.functions["energy"]
    total = lambda x: float(sum(E(x, p)))                     # noqa: E731
    x0 = np.array([2.0, -1.0, 0.0, 3.0])                      # large swings, chaotic regime
    steps = (4e-3, 2e-3, 1e-3)
    errors = [abs(total(simulate(plant, 1.0, h, x0=x0, method=method).states[-1]) - total(x0))
              for h in steps]
    observed = _order(errors, steps)
    print(f"double_pendulum {method}: energy errors {errors}, observed orders {observed}")
    assert np.all(observed > order - 0.2) and np.all(observed < order + 1.0)


def test_energy_conserved_m03_in_flight_rk4_order_4():
    """13 DOF with elastic cables (strain energy counted), contact/damping/motors off."""
    free = build("m03", {"contact_stiffness": 0.0, "contact_damping": 0.0, "cable_damping": 0.0})
    std = build("m03")
    p = np.array(free.parameter_values())
    x0 = np.array(std.initial_state(std.parameter_values())).ravel()
    n = len(free.coordinates)
    x0[free.coordinates.index("base.z")] += 0.5
    x0[n:2 * n] = np.random.default_rng(3).uniform(-1, 1, n)  # tumbling, cables working
    E = free.functions["energy"]
    total = lambda x: float(sum(E(x, p)))                     # noqa: E731
    steps = (1e-3, 5e-4, 2.5e-4)
    errors = []
    for h in steps:
        res = simulate(free, 0.2, h, x0=x0, params=p)
        errors.append(max(abs(total(x) - total(x0)) for x in res.states))
    observed = _order(errors, steps)
    print(f"m03 flight rk4: max energy errors {errors} J (of {total(x0):.1f} J), orders {observed}")
    assert np.all(observed > 3.8)
    assert errors[-1] < 1e-5 * abs(total(x0))


# --- standing ------------------------------------------------------------------------------------
def _hold_inputs(plant, x, p, kp=40.0, kd=1.0, hip_kp=200.0, hip_kd=5.0):
    """MIT inputs holding every motor at its current angle with the static torque as feed-forward."""
    hold = np.array(plant.functions["hold_torque"](x, p)).ravel()
    u = np.zeros(plant.nu)
    for s in SIDES:
        for m, coord, g in ((f"hip_{s}", f"hip_{s}", (hip_kp, hip_kd)),
                            (f"knee_{s}", f"knee_{s}.motor", (kp, kd)),
                            (f"ankle_{s}", f"ankle_{s}.motor", (kp, kd))):
            i = plant.coordinates.index(coord)
            for k, v in (("p_des", x[i]), ("kp", g[0]), ("kd", g[1]), ("tau_ff", hold[i]), ("enable", 1.0)):
                u[plant.index("inputs", f"{m}.{k}")] = v
    return u


@pytest.fixture(scope="module", params=[0.0, 3.0], ids=["no_payload", "payload_3kg"])
def standing(request):
    params = {"payload_mass": request.param}
    plant = build("m03", params)
    p = np.array(plant.parameter_values())
    x0 = np.array(plant.initial_state(p)).ravel()
    return params, plant, p, x0


def test_initial_state_is_static_on_flat_feet(standing):
    params, plant, p, x0 = standing
    u = _hold_inputs(plant, x0, p)
    x0 = settle_discrete(plant, x0, u, p)          # the t_ff filters at the hold feed-forward
    assert np.abs(np.array(plant.ode(x0, u, p))).max() < 1e-8
    y = dict(zip([v.name for v in plant.outputs], np.array(plant.output_fn(x0, u, p)).ravel()))
    weight = (15.6 + params["payload_mass"]) * 9.81
    fn = sum(y[f"foot_{s}.{pt}.fn"] for s in SIDES for pt in ("heel", "toe"))
    assert fn == pytest.approx(weight, rel=1e-9)
    assert all(y[f"foot_{s}.{pt}.fn"] > 0 for s in SIDES for pt in ("heel", "toe"))  # flat feet
    for s in SIDES:                                            # penetration = Fn / k at rest
        for pt in ("heel", "toe"):
            assert -y[f"foot_{s}.{pt}.z"] == pytest.approx(y[f"foot_{s}.{pt}.fn"] / 1e5, rel=1e-9)
        assert y[f"foot_{s}.toe.x"] - y[f"foot_{s}.heel.x"] == pytest.approx(0.2, abs=1e-4)
    for s in SIDES:                                           # cables at (loaded) pretension, taut
        for j in ("knee", "ankle"):
            assert min(y[f"{j}_{s}.cable.tension_pos"], y[f"{j}_{s}.cable.tension_neg"]) > 100
    assert y["imu.az"] == pytest.approx(9.81 * np.cos(y["imu.pitch"]), abs=1e-9)


def test_initial_state_reports_its_residual_and_never_nan():
    plant = build("m03")
    assert float(plant.functions["initial_residual"](plant.parameter_values())) < 1e-9
    floating = build("m03", {"contact_stiffness": 0.0})        # no static solution exists
    p = floating.parameter_values()
    x0 = np.array(floating.initial_state(p)).ravel()
    assert np.all(np.isfinite(x0))
    assert float(floating.functions["initial_residual"](p)) == np.inf
    assert x0[floating.coordinates.index("knee_l.motor")] == pytest.approx(3 * -0.5)  # guessed pose


def test_joint_torques_equal_gravity_load_from_pinocchio(standing):
    params, plant, p, x0 = standing
    d = describe("m03", params)
    model, order = pinocchio_model(d)
    data = model.createData()
    n = len(plant.coordinates)
    q = to_pinocchio(order, x0[:n])
    g = pin.computeGeneralizedGravity(model, data, q)
    pin.computeJointJacobians(model, data, q)
    pin.updateFramePlacements(model, data)
    u = _hold_inputs(plant, x0, p)
    x0 = settle_discrete(plant, x0, u, p)          # the t_ff filters at the hold feed-forward
    y = dict(zip([v.name for v in plant.outputs], np.array(plant.output_fn(x0, u, p)).ravel()))
    tau_load = g.copy()                                        # torque the drives must supply
    for c in d["contacts"]:
        J = pin.getFrameJacobian(model, data, model.getFrameId(c["name"]), pin.LOCAL_WORLD_ALIGNED)
        f = np.array([y[f"{c['name']}.ft"], 0.0, y[f"{c['name']}.fn"], 0, 0, 0])
        tau_load -= J.T @ f
    load = dict(zip(plant.coordinates, tau_load[order]))
    pv = {k.name: k.value for k in plant.parameters}
    r_m = pv["motor_pulley_radius"]
    r_k, r_a = pv["knee_cable_ratio"] * r_m, pv["ankle_cable_ratio"] * r_m
    c_ak = pv["ankle_knee_coupling"]
    for c in ("base.x", "base.z", "base.pitch"):              # the base is in equilibrium
        assert abs(load[c]) < 1e-8
    for s in SIDES:
        dT_k = y[f"knee_{s}.cable.tension_pos"] - y[f"knee_{s}.cable.tension_neg"]
        dT_a = y[f"ankle_{s}.cable.tension_pos"] - y[f"ankle_{s}.cable.tension_neg"]
        assert y[f"hip_{s}.tau"] == pytest.approx(load[f"hip_{s}"], abs=1e-8)
        assert r_a * dT_a == pytest.approx(load[f"ankle_{s}"], abs=1e-8)
        assert r_k * dT_k + c_ak * r_a * dT_a == pytest.approx(load[f"knee_{s}"], abs=1e-8)
        # the motors react the cable forces; their pulleys carry no gravity torque
        assert y[f"knee_{s}.tau"] == pytest.approx(r_m * dT_k, abs=1e-8)
        assert y[f"ankle_{s}.tau"] == pytest.approx(r_m * dT_a, abs=1e-8)
        assert abs(load[f"knee_{s}.motor"]) < 1e-10
    print(f"payload {params['payload_mass']} kg: knee load {load['knee_l']:.4f} N*m, "
          f"ankle {load['ankle_l']:.4f}, hip {load['hip_l']:.4f}")


def test_robot_stays_put_with_joints_held():
    plant = build("m03")
    p = np.array(plant.parameter_values())
    x0 = np.array(plant.initial_state(p)).ravel()
    u = _hold_inputs(plant, x0, p)
    x0 = settle_discrete(plant, x0, u, p)          # motors holding already: filters settled
    res = simulate(plant, 0.3, 1e-3, inputs=u[None, :].repeat(301, 0), x0=x0, params=p,
                   substeps=4)
    assert np.abs(res.states - x0).max() < 1e-7


# --- Hooke's law -----------------------------------------------------------------------------------
def _equilibrium(plant, p, u, x_guess):
    """Rest state under constant inputs: generalised-force balance at every coordinate but
    base.x (free: nothing acts horizontally at rest), solved by Newton (casadi rootfinder)."""
    n = len(plant.coordinates)
    ix = plant.coordinates.index("base.x")
    free = [i for i in range(n) if i != ix]
    y = ca.SX.sym("y", len(free))
    q = ca.SX(x_guess[:n])
    for k, i in enumerate(free):
        q[i] = y[k]
    x_guess = settle_discrete(plant, x_guess, u, p)     # the t_ff filters at the command
    tail = np.array(x_guess[n:])
    tail[:n] = 0.0                                      # at rest
    x = ca.vertcat(q, ca.DM(tail))
    res = plant.functions["generalized_force"](x, u, p) - plant.functions["bias"](q, ca.DM.zeros(n), p)
    solver = ca.rootfinder("eq", "newton", ca.Function("r", [y], [res[free]]), {"abstol": 1e-12})
    sol = np.array(solver(x_guess[free])).ravel()
    xe = np.array(x_guess, dtype=float)
    xe[free] = sol
    xe[n:] = tail
    return xe


@pytest.mark.parametrize("payload,choice", [(0.0, {}), (3.0, {}),
                                            (3.0, {"ankle_cable_ratio": 2.0, "ankle_knee_coupling": 0.0})],
                         ids=["no_payload", "payload_3kg", "payload_3kg-table1_ankle_2to1-no_coupling"])
def test_cable_steady_error_is_hookes_law_m03(payload, choice):
    """The paper's uncompensated PD (Sec. 3, eq. 1-2): motor targets m_t = ratio * j_t, no
    feed-forward; also with Table 1's 2:1 ankle and the paper's uncoupled ankle formula."""
    plant = build("m03", {"payload_mass": payload, **choice})
    p = np.array(plant.parameter_values())
    pv = {k.name: k.value for k in plant.parameters}
    x0 = np.array(plant.initial_state(p)).ravel()
    kp = 40.0
    u = _hold_inputs(plant, x0, p, kp=kp)
    targets = {}
    for s in SIDES:
        j_k = pv["stand_knee_angle"]
        j_a = -(pv["stand_hip_angle"] + j_k)
        targets[f"knee_{s}"] = pv["knee_cable_ratio"] * j_k
        targets[f"ankle_{s}"] = pv["ankle_cable_ratio"] * (j_a + pv["ankle_knee_coupling"] * j_k)
        for m in (f"knee_{s}", f"ankle_{s}"):
            u[plant.index("inputs", f"{m}.p_des")] = targets[m]
            u[plant.index("inputs", f"{m}.tau_ff")] = 0.0
    xe = _equilibrium(plant, p, u, x0)
    assert np.abs(np.array(plant.ode(xe, u, p))).max() < 1e-8    # truly steady
    y = dict(zip([v.name for v in plant.outputs], np.array(plant.output_fn(xe, u, p)).ravel()))
    r_m = pv["motor_pulley_radius"]
    for s in SIDES:
        for j, L, ratio, extra in (("knee", pv["knee_cable_length"], pv["knee_cable_ratio"], 0.0),
                                   ("ankle", pv["ankle_cable_length"], pv["ankle_cable_ratio"],
                                    pv["ankle_knee_coupling"] * y[f"knee_{s}.q_joint"])):
            m = f"{j}_{s}"
            F = y[f"{m}.cable.tension_pos"] - y[f"{m}.cable.tension_neg"]
            K = 2 * pv["cable_EA"] / L * ratio * r_m              # loop stiffness, joint units [N/rad]
            e1 = y[f"{m}.q"] / ratio - (y[f"{m}.q_joint"] + extra)
            e2 = (targets[m] - y[f"{m}.q"]) / ratio
            assert abs(F) > 20                                     # loaded
            assert e1 == pytest.approx(F / K, rel=1e-9, abs=1e-13)
            assert y[f"{m}.cable.elastic_error"] == pytest.approx(e1, rel=1e-12, abs=1e-15)
            assert e2 == pytest.approx(y[f"{m}.tau"] / (ratio * kp), rel=1e-9)
            if m == "knee_l":
                print(f"payload {payload} kg: knee F = {F:.2f} N, e_k1 = {e1:.6e} rad, F/K = {F / K:.6e}, "
                      f"e_k2 = {e2:.6e} rad")


@pytest.fixture(scope="module")
def bench_step():
    bench = build("joint_bench", {"initial_joint_angle": 1.0})
    return bench, make_step_function(bench, "rk4", 4)


@pytest.mark.parametrize("link_mass", [0.5, 2.0])
def test_cable_steady_error_is_hookes_law_bench_simulated(bench_step, link_mass):
    bench, step = bench_step
    pv = {k.name: k.value for k in bench.parameters}
    pv["link_mass"] = link_mass
    p = np.array([pv[k.name] for k in bench.parameters])
    kp = 20.0
    u = {"knee.p_des": 3.0 * 1.0, "knee.kp": kp, "knee.kd": 0.3, "knee.enable": 1.0}
    res = simulate(bench, 1.5, 1e-3, inputs=u, params=p, step_function=step)
    assert np.abs(res.states[-1, 2:]).max() < 1e-6                # at rest
    F = res.y("knee.cable.tension_pos")[-1] - res.y("knee.cable.tension_neg")[-1]
    tau_gravity = link_mass * pv["gravity"] * pv["link_com"] * np.sin(res.y("knee.q_joint")[-1])
    r_j = pv["knee_cable_ratio"] * pv["motor_pulley_radius"]
    assert F * r_j == pytest.approx(tau_gravity, rel=1e-6)          # the cable carries the load
    K = 2 * pv["cable_EA"] / pv["knee_cable_length"] * r_j
    e1 = res.y("knee.q")[-1] / 3 - res.y("knee.q_joint")[-1]
    assert e1 == pytest.approx(F / K, rel=1e-6)
    e2 = (3.0 - res.y("knee.q")[-1]) / 3
    assert e2 == pytest.approx(res.y("knee.tau")[-1] / (3 * kp), rel=1e-6)


def test_slack_strand_carries_nothing_and_halves_the_stiffness():
    """Without pretension one strand goes slack (exact max): K = k r_j, not 2 k r_j."""
    bench = build("joint_bench", {"initial_joint_angle": 1.0, "cable_pretension": 0.0})
    p = np.array(bench.parameter_values())
    pv = {k.name: k.value for k in bench.parameters}
    x0 = np.array(bench.initial_state(p)).ravel()
    y = dict(zip([v.name for v in bench.outputs], np.array(bench.output_fn(x0, np.zeros(bench.nu), p)).ravel()))
    assert y["knee.cable.tension_neg"] == 0.0 and y["knee.cable.tension_pos"] > 0
    r_j = 3 * pv["motor_pulley_radius"]
    e1 = y["knee.q"] / 3 - y["knee.q_joint"]
    assert e1 == pytest.approx(y["knee.cable.tension_pos"] / (pv["cable_EA"] / pv["knee_cable_length"] * r_j), rel=1e-9)


def test_initial_state_solves_statics_with_library_effects_on():
    """The static solve runs through the effect hooks: with backlash (a flat dead band in the
    strand law) and cable hysteresis (extra states) it still finds the resting state."""
    from m03_plant import effects as fx
    specs = [fx.EffectSpec(n, "knee_l") for n in ("backlash",) if n in fx.known_effects()]
    specs += [fx.EffectSpec(n, "ankle_r") for n in ("cable_hysteresis",) if n in fx.known_effects()]
    specs += [fx.EffectSpec("coulomb_friction", "knee_l", {"fc": 0.5})]
    plant = build("m03", effects=specs)
    p = np.array(plant.parameter_values())
    assert float(plant.functions["initial_residual"](p)) < 1e-8
    x0 = np.array(plant.initial_state(p)).ravel()
    u = _hold_inputs(plant, x0, p)
    x0 = settle_discrete(plant, x0, u, p)          # the t_ff filters at the hold feed-forward
    n = len(plant.coordinates)
    assert np.abs(np.array(plant.ode(x0, u, p)).ravel()[n:2 * n]).max() < 1e-7
