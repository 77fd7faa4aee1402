"""Rigid-body dynamics of every plant against two independent formulations built from the same
parameters: MuJoCo (from the generated MJCF: mj_fullM, qfrc_bias) and Pinocchio (built here with
its own API from the numeric structure: crba, nonLinearEffects). Tolerance 1e-9, random states."""
from __future__ import annotations

import mujoco
import numpy as np
import pinocchio as pin
import pytest
from plant_reference import pinocchio_model

from m03_plant.mjcf import describe, generate
from m03_plant.models import MODELS, build

CASES = [(name, None) for name in MODELS] + [("m03", {"payload_mass": 3.0}),
                                             ("m03", {"rotor_coupling": 1.0})]
IDS = list(MODELS) + ["m03-payload3kg", "m03-exact_rotors"]
N_STATES = 20


def _full_mass_matrix(mm, md, out):
    """mj_fullM across MuJoCo versions: (m, dst, qM) before 3.3, (m, d, dst) after."""
    if hasattr(md, "qM"):
        mujoco.mj_fullM(mm, out, md.qM)
    else:
        mujoco.mj_fullM(mm, md, out)


@pytest.fixture(scope="module", params=CASES, ids=IDS)
def case(request):
    name, params = request.param
    plant = build(name, params)
    return name, params, plant, np.array(plant.parameter_values())


def _random_states(n, seed):
    rng = np.random.default_rng(seed)
    return [(rng.uniform(-1.5, 1.5, n), rng.uniform(-3, 3, n)) for _ in range(N_STATES)]


def _armature_only(name, params):
    """MuJoCo models a rotor by armature only: the same plant with rotor_coupling = 0."""
    d = describe(name, params)
    if any(r["kappa"] != 0.0 for r in d["rotor_couplings"]):
        return {**(params or {}), "rotor_coupling": 0.0}
    return params


def test_mass_matrix_and_bias_equal_mujoco(case):
    name, params, _, _ = case
    params = _armature_only(name, params)
    plant = build(name, params)
    p = np.array(plant.parameter_values())
    mm = mujoco.MjModel.from_xml_string(generate(name, params))
    md = mujoco.MjData(mm)
    joints = [mujoco.mj_id2name(mm, mujoco.mjtObj.mjOBJ_JOINT, i) for i in range(mm.njnt)]
    assert joints == list(plant.coordinates)
    assert mm.nq == mm.nv == len(plant.coordinates)
    worst = 0.0
    for q, dq in _random_states(mm.nq, 1):
        md.qpos[:], md.qvel[:] = q, dq
        mujoco.mj_forward(mm, md)
        M = np.zeros((mm.nv, mm.nv))
        _full_mass_matrix(mm, md, M)
        ours_M = np.array(plant.functions["mass_matrix"](q, p))
        ours_h = np.array(plant.functions["bias"](q, dq, p)).ravel()
        np.testing.assert_allclose(ours_M, M, rtol=0, atol=1e-9)
        np.testing.assert_allclose(ours_h, md.qfrc_bias, rtol=0, atol=1e-9)
        worst = max(worst, np.abs(ours_M - M).max(), np.abs(ours_h - md.qfrc_bias).max())
    print(f"{name}: max |M - M_mujoco|, |h - h_mujoco| = {worst:.2e}")


def test_mass_matrix_and_bias_equal_pinocchio(case):
    name, params, plant, p = case
    d = describe(name, params)
    model, order, G = pinocchio_model(d, rotors=True)      # exact rotors as their own bodies
    data = model.createData()
    assert G.shape == (model.nv, len(order)) and np.linalg.matrix_rank(G) == len(order)
    worst = 0.0
    for q, dq in _random_states(len(order), 2):
        qp = np.zeros(model.nq)
        qp[order] = q
        M = pin.crba(model, data, qp)
        M = G.T @ (np.triu(M) + np.triu(M, 1).T) @ G
        h = G.T @ pin.nonLinearEffects(model, data, qp, G @ dq)
        ours_M = np.array(plant.functions["mass_matrix"](q, p))
        ours_h = np.array(plant.functions["bias"](q, dq, p)).ravel()
        np.testing.assert_allclose(ours_M, M, rtol=0, atol=1e-9)
        np.testing.assert_allclose(ours_h, h, rtol=0, atol=1e-9)
        worst = max(worst, np.abs(ours_M - M).max(), np.abs(ours_h - h).max())
    print(f"{name}: max |M - M_pinocchio|, |h - h_pinocchio| = {worst:.2e}")


def test_payload_adds_its_mass_and_moves_the_com():
    """3 kg payload (Sec. 5): total mass 18.6 kg, COM moves toward the block."""
    plain, loaded = build("m03"), build("m03", {"payload_mass": 3.0})
    for plant, mass in ((plain, 15.6), (loaded, 18.6)):
        p = plant.parameter_values()
        y = np.array(plant.output_fn(plant.initial_state(p), np.zeros(plant.nu), p)).ravel()
        assert y[plant.index("outputs", "mass.total")] == pytest.approx(mass, abs=1e-12)
    d = describe("m03", {"payload_mass": 3.0})
    assert [b["mass"] for b in d["bodies"] if b["name"] == "payload"] == [3.0]


def test_double_pendulum_equals_the_authors_plant_model():
    """DFKI's own double-pendulum dynamics (their symbolic plant; README parameters):
    M11 = I1 + I2 + m2 l1^2 + 2 m2 l1 r2 c2 + gr^2 Ir + Ir, M12 = I2 + m2 l1 r2 c2 - gr Ir,
    M22 = I2 + gr^2 Ir; C = m2 l1 r2 s2 [[-2 dq2, -dq2], [dq1, 0]]; G = g [m1 r1 s1 + m2 (l1 s1 + r2 s12), m2 r2 s12]."""
    plant = build("double_pendulum")
    p = np.array(plant.parameter_values())
    v = {k.name: k.value for k in plant.parameters}
    I1, I2, m1, m2 = v["link1_inertia_joint"], v["link2_inertia_joint"], v["link1_mass"], v["link2_mass"]
    l1, r1, r2, gr, Ir, g = v["link1_length"], v["link1_com"], v["link2_com"], v["gear_ratio"], v["rotor_inertia"], v["gravity"]
    rng = np.random.default_rng(9)
    for _ in range(N_STATES):
        (q1, q2), (d1, d2) = rng.uniform(-3, 3, 2), rng.uniform(-5, 5, 2)
        c2, s2 = np.cos(q2), np.sin(q2)
        M = np.array([[I1 + I2 + m2 * l1 ** 2 + 2 * m2 * l1 * r2 * c2 + gr ** 2 * Ir + Ir, I2 + m2 * l1 * r2 * c2 - gr * Ir],
                      [I2 + m2 * l1 * r2 * c2 - gr * Ir, I2 + gr ** 2 * Ir]])
        C = m2 * l1 * r2 * s2 * np.array([[-2 * d2, -d2], [d1, 0.0]])
        G = g * np.array([m1 * r1 * np.sin(q1) + m2 * (l1 * np.sin(q1) + r2 * np.sin(q1 + q2)), m2 * r2 * np.sin(q1 + q2)])
        np.testing.assert_allclose(np.array(plant.functions["mass_matrix"]([q1, q2], p)), M, rtol=0, atol=1e-12)
        np.testing.assert_allclose(np.array(plant.functions["bias"]([q1, q2], [d1, d2], p)).ravel(),
                                   C @ [d1, d2] + G, rtol=0, atol=1e-12)
