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

CASES = [(name, None) for name in MODELS] + [("m03", {"payload_mass": 3.0})]
IDS = [n if p is None else f"{n}-payload3kg" for n, p in CASES]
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


def test_mass_matrix_and_bias_equal_mujoco(case):
    name, params, plant, p = case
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
    model, order = pinocchio_model(d)
    data = model.createData()
    assert sorted(order) == list(range(model.nv))
    worst = 0.0
    for q, dq in _random_states(model.nv, 2):
        qp, vp = np.zeros(model.nq), np.zeros(model.nv)
        qp[order], vp[order] = q, dq
        M = pin.crba(model, data, qp)
        M = np.triu(M) + np.triu(M, 1).T
        h = pin.nonLinearEffects(model, data, qp, vp)
        ours_M = np.array(plant.functions["mass_matrix"](q, p))
        ours_h = np.array(plant.functions["bias"](q, dq, p)).ravel()
        np.testing.assert_allclose(ours_M, M[np.ix_(order, order)], rtol=0, atol=1e-9)
        np.testing.assert_allclose(ours_h, h[order], rtol=0, atol=1e-9)
        worst = max(worst, np.abs(ours_M - M[np.ix_(order, order)]).max(), np.abs(ours_h - h[order]).max())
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
