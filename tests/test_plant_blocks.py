"""Building blocks inside the plants: the AK80-9 MIT law and its limits, enable, reflected
rotor inertia, contact laws, the accelerometer and Newton's law for the centre of mass.

References: the MIT law and torque-speed envelope written out by hand from their definitions
(../shared/docs/ak_series_can.md, Table 1); the IMU against Pinocchio's frame acceleration;
the COM acceleration against the sum of external forces (momentum balance)."""
from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest
from plant_reference import pinocchio_model, to_pinocchio

from m03_plant.mjcf import describe
from m03_plant.models import build
from m03_plant.simulate import settle_discrete, simulate


@pytest.fixture(scope="module")
def bench():
    plant = build("joint_bench")
    return plant, np.array(plant.parameter_values()), {k.name: k.value for k in plant.parameters}


def _u(plant, **kw):
    u = np.zeros(plant.nu)
    for k, v in kw.items():
        u[plant.index("inputs", f"knee.{k}")] = v
    return u


def _envelope(tau, w, peak, w0, wf):
    up = peak * min(1.0, max(0.0, (w0 - w) / (w0 - wf)))
    lo = -peak * min(1.0, max(0.0, (w0 + w) / (w0 - wf)))
    return min(up, max(lo, tau))


def test_mit_law_limits_and_enable(bench):
    plant, p, pv = bench
    i_tau = plant.index("outputs", "knee.tau")
    rng = np.random.default_rng(5)
    for _ in range(200):
        th, w = rng.uniform(-2, 2), rng.uniform(-35, 35)
        cmd = dict(p_des=rng.uniform(-2, 2), v_des=rng.uniform(-10, 10), kp=rng.uniform(0, 500),
                   kd=rng.uniform(0, 5), tau_ff=rng.uniform(-20, 20))
        law = cmd["kp"] * (cmd["p_des"] - th) + cmd["kd"] * (cmd["v_des"] - w) + cmd["tau_ff"]
        expected = _envelope(law, w, 18.0, pv["ak80_no_load_speed"], pv["ak80_full_torque_speed"])
        x = [th / 3, th, 0.0, w, cmd["tau_ff"]]   # joint, motor, rates, the settled t_ff filter
        y_on = np.array(plant.output_fn(x, _u(plant, enable=1, **cmd), p)).ravel()
        y_off = np.array(plant.output_fn(x, _u(plant, enable=0, **cmd), p)).ravel()
        assert y_on[i_tau] == pytest.approx(expected, abs=1e-12)
        assert abs(y_on[i_tau]) <= 18.0 + 1e-12
        assert y_off[i_tau] == 0.0


def test_torque_speed_envelope_shape(bench):
    plant, p, pv = bench
    i_tau = plant.index("outputs", "knee.tau")
    w0, wf = pv["ak80_no_load_speed"], pv["ak80_full_torque_speed"]
    tau = lambda w, ff: float(np.array(plant.output_fn([0, 0, 0, w, ff], _u(plant, enable=1, tau_ff=ff), p)).ravel()[i_tau])  # noqa: E731
    assert tau(0.0, 100) == 18.0 and tau(wf, 100) == 18.0
    assert tau((w0 + wf) / 2, 100) == pytest.approx(9.0)          # halfway down the voltage line
    assert tau(w0, 100) == 0.0 and tau(w0 + 5, 100) == 0.0         # no motoring beyond no-load speed
    assert tau(w0 + 5, -100) == -18.0                              # braking always available
    assert tau(-w0, -100) == 0.0 and tau(-w0, 100) == 18.0


def test_hip_motor_uses_table1_limits():
    plant = build("m03")
    p = np.array(plant.parameter_values())
    x = np.array(plant.initial_state(p)).ravel()
    u = np.zeros(plant.nu)
    u[plant.index("inputs", "hip_l.tau_ff")] = 500.0
    u[plant.index("inputs", "hip_l.enable")] = 1.0
    x = settle_discrete(plant, x, u, p)                   # the t_ff filter at the command
    y = np.array(plant.output_fn(x, u, p)).ravel()
    assert y[plant.index("outputs", "hip_l.tau")] == 83.0
    x[len(plant.coordinates) + plant.coordinates.index("hip_l")] = 67 * 2 * np.pi / 60   # 67 rpm
    y = np.array(plant.output_fn(x, u, p)).ravel()
    assert y[plant.index("outputs", "hip_l.tau")] == pytest.approx(0.0, abs=1e-9)


def test_reflected_rotor_inertia_on_motor_coordinate(bench):
    plant, p, pv = bench
    M = np.array(plant.functions["mass_matrix"]([0.3, 0.9], p))
    i = plant.coordinates.index("knee.motor")
    expected = pv["ak80_rotor_inertia"] * pv["ak80_gear_ratio"] ** 2 + pv["motor_pulley_inertia"]
    assert M[i, i] == pytest.approx(expected, rel=1e-14)


def test_contact_never_pulls_and_friction_opposes_slip():
    plant = build("m03")
    p = np.array(plant.parameter_values())
    x0 = np.array(plant.initial_state(p)).ravel()
    n = len(plant.coordinates)
    iz, ix = plant.coordinates.index("base.z"), plant.coordinates.index("base.x")
    names = [v.name for v in plant.outputs]
    for dz, vz, vx in ((0.0, 2.0, 0.0), (0.01, 0.0, 0.0), (0.0, 0.0, 0.3), (0.0, 0.0, -0.3)):
        x = x0.copy()
        x[iz] += dz
        x[n + iz], x[n + ix] = vz, vx
        y = dict(zip(names, np.array(plant.output_fn(x, np.zeros(plant.nu), p)).ravel()))
        for s in "lr":
            for pt in ("heel", "toe"):
                fn, ft = y[f"foot_{s}.{pt}.fn"], y[f"foot_{s}.{pt}.ft"]
                assert fn >= 0.0
                if dz > 0 or vz > 0.5:                            # lifted / separating fast: no force
                    assert fn == 0.0
                assert abs(ft) <= 0.8 * fn + 1e-12
                if vx != 0 and fn > 0:
                    assert np.sign(ft) == -np.sign(vx)


def test_imu_equals_pinocchio_frame_acceleration_and_com_obeys_newton():
    plant = build("m03")
    p = np.array(plant.parameter_values())
    pv = {k.name: k.value for k in plant.parameters}
    x0 = np.array(plant.initial_state(p)).ravel()
    n = len(plant.coordinates)
    rng = np.random.default_rng(7)
    x = x0.copy()
    x[n:2 * n] = rng.uniform(-1, 1, n)
    u = np.zeros(plant.nu)
    for m in ("hip_l", "knee_r"):
        u[plant.index("inputs", f"{m}.tau_ff")] = 5.0
        u[plant.index("inputs", f"{m}.enable")] = 1.0
    xdot = np.array(plant.ode(x, u, p)).ravel()
    y = dict(zip([v.name for v in plant.outputs], np.array(plant.output_fn(x, u, p)).ravel()))

    d = describe("m03")
    model, order = pinocchio_model(d)
    torso_joint = model.getJointId("base.pitch")
    fid = model.addFrame(pin.Frame("imu", torso_joint, pin.SE3(np.eye(3), np.array([pv["imu_x"], 0, pv["imu_z"]])),
                                   pin.FrameType.OP_FRAME))
    data = model.createData()
    q, v, a = (to_pinocchio(order, z) for z in (x[:n], x[n:2 * n], xdot[n:2 * n]))
    pin.forwardKinematics(model, data, q, v, a)
    pin.updateFramePlacements(model, data)
    acc = pin.getFrameClassicalAcceleration(model, data, fid, pin.LOCAL).linear
    R = data.oMf[fid].rotation
    specific = acc - R.T @ np.array([0, 0, -9.81])
    assert y["imu.ax"] == pytest.approx(specific[0], abs=1e-9)
    assert y["imu.az"] == pytest.approx(specific[2], abs=1e-9)

    # momentum balance: m * a_com = sum of contact forces + m g, with a_com from Pinocchio
    pin.centerOfMass(model, data, q, v, a)
    fx = sum(y[f"foot_{s}.{pt}.ft"] for s in "lr" for pt in ("heel", "toe"))
    fz = sum(y[f"foot_{s}.{pt}.fn"] for s in "lr" for pt in ("heel", "toe"))
    m = y["mass.total"]
    assert m * data.acom[0][0] == pytest.approx(fx, abs=1e-8)
    assert m * data.acom[0][2] == pytest.approx(fz - m * 9.81, abs=1e-8)
    assert y["com.x"] == pytest.approx(data.com[0][0], abs=1e-12)
    assert y["com.dz"] == pytest.approx(data.vcom[0][2], abs=1e-12)


def test_m03_io_names_follow_the_issue():
    plant = build("m03")
    inputs = {v.name for v in plant.inputs}
    outputs = {v.name for v in plant.outputs}
    for m in ("hip_l", "knee_l", "ankle_l", "hip_r", "knee_r", "ankle_r"):
        assert {f"{m}.{k}" for k in ("p_des", "v_des", "kp", "kd", "tau_ff", "enable")} <= inputs
        assert {f"{m}.{k}" for k in ("q", "dq", "tau")} <= outputs
    for j in ("knee_l", "ankle_l", "knee_r", "ankle_r"):
        assert {f"{j}.q_joint", f"{j}.cable.tension_pos", f"{j}.cable.tension_neg"} <= outputs
    assert {"base.x", "base.z", "base.pitch", "base.dx", "base.dz", "base.dpitch", "imu.pitch",
            "imu.pitch_rate", "imu.ax", "imu.az", "com.x", "com.z"} <= outputs
    assert {f"foot_{s}.{pt}.{f}" for s in "lr" for pt in ("heel", "toe") for f in ("fn", "ft", "x", "z")} <= outputs
    assert plant.nu == 36 and len(plant.coordinates) == 13
    assert any("LOCKED" in n for n in plant.notes)
    tunable = {p.name for p in plant.parameters if p.variability == "tunable"}
    assert {"cable_pretension", "contact_stiffness"} <= tunable
    assert "payload_mass" in {p.name for p in plant.parameters}


def test_paper_error_decomposition_from_outputs_sums_to_joint_error():
    """e_k = j_kt - j_kc = e_k1 + e_k2 (Sec. 3) with e_k1 = m_kc/3 - j_kc, e_k2 = (m_kt - m_kc)/3."""
    plant = build("joint_bench", {"initial_joint_angle": 0.8})
    res = simulate(plant, 0.5, 1e-3, inputs={"knee.p_des": 2.4, "knee.kp": 15.0, "knee.kd": 0.3,
                                             "knee.enable": 1.0}, substeps=4)
    m_kc, j_kc = res.y("knee.q"), res.y("knee.q_joint")
    e1, e2 = m_kc / 3 - j_kc, (2.4 - m_kc) / 3
    np.testing.assert_allclose(e1 + e2, 0.8 - j_kc, atol=1e-14)
    assert np.all(e1[-10:] > 0) and np.all(e2[-10:] > 0)            # gravity pulls the link down


def test_joint_stops_act_only_beyond_table1_ranges_and_never_pull():
    plant = build("m03")
    p = np.array(plant.parameter_values())
    pv = {k.name: k.value for k in plant.parameters}
    k, d = pv["joint_stop_stiffness"], pv["joint_stop_damping"]
    assert pv["knee_range_min"] == pytest.approx(np.radians(-120)) and pv["hip_range_max"] == pytest.approx(np.radians(90))
    n = len(plant.coordinates)
    i = plant.coordinates.index("knee_r")
    x0 = np.zeros(plant.nx)
    x0[plant.coordinates.index("base.z")] = 2.0                    # in the air, cables slack-free
    Q = lambda x: np.array(plant.functions["generalized_force"](x, np.zeros(plant.nu), p)).ravel()[i]  # noqa: E731

    def at(q, dq):
        x = x0.copy()
        x[i], x[n + i] = q, dq
        x[plant.coordinates.index("knee_r.motor")] = 3 * q          # cables at pretension: no cable torque
        x[plant.coordinates.index("ankle_r.motor")] = 3 * pv["ankle_knee_coupling"] * q
        x[n + plant.coordinates.index("knee_r.motor")] = 3 * dq     # and not stretching: no damping
        x[n + plant.coordinates.index("ankle_r.motor")] = 3 * pv["ankle_knee_coupling"] * dq
        return Q(x)

    assert abs(at(-1.0, 0.0)) < 1e-10 and abs(at(0.0, 2.0)) < 1e-10  # inside the range
    over = pv["knee_range_max"] + 0.02
    assert at(over, 0.0) == pytest.approx(-k * 0.02)                 # pushes back into the range
    assert abs(at(over, -50.0)) < 1e-10                              # leaving fast: never pulls
    under = pv["knee_range_min"] - 0.01
    assert at(under, -0.3) == pytest.approx(k * 0.01 + d * 0.3)
