"""The generated MJCF is a usable MuJoCo model of the same walker (the FMU benchmark's peer):
it loads, its joints are our coordinates, the robot stands from our initial state with the
position actuators holding, and MuJoCo's own contact solver then carries the same weight."""
from __future__ import annotations

import mujoco
import numpy as np
import pytest

from m03_plant.mjcf import generate
from m03_plant.models import build


@pytest.mark.parametrize("payload", [0.0, 3.0])
def test_mujoco_m03_stands_and_carries_the_weight(payload):
    plant = build("m03", {"payload_mass": payload})
    p = np.array(plant.parameter_values())
    x0 = np.array(plant.initial_state(p)).ravel()
    mm = mujoco.MjModel.from_xml_string(generate("m03", {"payload_mass": payload}, kp=40.0, kd=1.0))
    md = mujoco.MjData(mm)
    md.qpos[:] = x0[:mm.nq]
    for i in range(mm.nu):                                     # hold every motor where it is
        md.ctrl[i] = x0[mm.jnt_qposadr[mm.actuator_trnid[i, 0]]]
    for _ in range(1500):
        mujoco.mj_step(mm, md)
    assert md.qpos[plant.coordinates.index("base.z")] == pytest.approx(x0[1], abs=0.01)
    assert abs(md.qpos[plant.coordinates.index("base.pitch")]) < 0.05
    f6 = np.zeros(6)
    fz = 0.0
    for i in range(md.ncon):
        mujoco.mj_contactForce(mm, md, i, f6)
        fz += f6[0] * md.contact[i].frame[2]                   # normal component along world z
    weight = (15.6 + payload) * 9.81
    assert md.ncon == 4
    assert fz == pytest.approx(weight, rel=0.02)               # MuJoCo's contacts carry the robot
    assert mm.body_subtreemass[mm.body("torso").id] == pytest.approx(15.6 + payload, rel=1e-12)


def test_mjcf_names_and_actuators():
    mm = mujoco.MjModel.from_xml_string(generate("m03"))
    plant = build("m03")
    assert [mm.joint(i).name for i in range(mm.njnt)] == list(plant.coordinates)
    assert [mm.actuator(i).name for i in range(mm.nu)] == ["hip_l", "knee_l", "ankle_l",
                                                          "hip_r", "knee_r", "ankle_r"]
    assert mm.actuator("hip_l").forcerange[1] == 83.0 and mm.actuator("knee_l").forcerange[1] == 18.0
    assert mm.ntendon == 4
    dp = mujoco.MjModel.from_xml_string(generate("double_pendulum"))
    assert dp.nu == 2 and all(dp.geom_contype == 0) and all(dp.geom_conaffinity == 0)
