"""M03 falls onto the floor, not through it.

Standing at ``initial_state``, the motors are disabled (enable = 0: zero torque) and the robot
collapses - on its own backwards, or forwards after a push (initial pitch rate). Over 3 s every
contact point (heel, toe, front of each knee, pelvis and torso corners) stays within a few mm of
the floor, and once the robot has come to rest its contacts carry its weight (momentum balance,
independent of which points touch) on the points the fall direction says: the torso's back
corners after a backward fall, the knee fronts and torso front corners after a forward one.
Checked on the Python-side simulation (the FMU's scheme and sub-step) and on MuJoCo with the
MJCF generated from the same parameters (MuJoCo's own contact solver).

The fall contact points are far above the floor while standing, where the contact law is exactly
zero: standing with them switched off (zero stiffness and damping) is bit-for-bit the same.
"""
from __future__ import annotations

import casadi as ca
import mujoco
import numpy as np
import pytest

from m03_plant import blocks, codegen
from m03_plant.integrators import make_step_function
from m03_plant.mjcf import generate
from m03_plant.models import build
from m03_plant.simulate import hold_inputs, simulate

MOTORS = ("hip_l", "knee_l", "ankle_l", "hip_r", "knee_r", "ankle_r")
PENETRATION = 5e-3          # m: "a few mm" (the soft soles alone sink ~4.5 mm on impact)
T_FALL = 3.0
DT = 1e-3
FALL_POINTS = ("shank_l.knee", "shank_r.knee", "torso.pelvis_front", "torso.pelvis_back",
               "torso.top_front", "torso.top_back")
# fall direction -> initial base pitch rate (+ = leaning back) and the points it must land on
FALLS = {"backward": (0.0, ("torso.top_back", "torso.pelvis_back")),
         "forward": (-3.0, ("torso.top_front", "torso.pelvis_front", "shank_l.knee", "shank_r.knee"))}


@pytest.fixture(scope="module")
def m03():
    plant = build("m03")
    substeps = int(round(DT / codegen.DEFAULT_SUBSTEP))
    step = make_step_function(plant, codegen.DEFAULT_SCHEME, substeps)
    p = np.array(plant.parameter_values())
    x0 = np.array(plant.initial_state(p)).ravel()
    points = [v.name[:-3] for v in plant.outputs if v.name.endswith(".fn")]
    return plant, step, p, x0, points


def _disabled(plant, x0, p):
    u = hold_inputs(plant, x0, p)
    for m in MOTORS:
        u[plant.index("inputs", f"{m}.enable")] = 0.0
    return u


def test_every_body_part_has_a_contact_point(m03):
    plant, _, _, _, points = m03
    assert set(FALL_POINTS) | {f"foot_{s}.{e}" for s in "lr" for e in ("heel", "toe")} == set(points)
    for pt in points:                       # same output naming as the feet
        for q in ("x", "z", "fn", "ft"):
            plant.index("outputs", f"{pt}.{q}")


def test_contact_law_is_exactly_zero_above_the_floor():
    z, vx, vz = ca.SX.sym("z"), ca.SX.sym("vx"), ca.SX.sym("vz")
    fn, ft = blocks.contact_point_force(z, vx, vz, 2e6, 3e3, 0.5, 0.05)
    f = ca.Function("f", [z, vx, vz], [fn, ft, ca.jacobian(ca.vertcat(fn, ft), ca.vertcat(z, vx, vz))])
    for args in ((1e-9, 3.0, -5.0), (0.3, -2.0, 7.0), (5.0, 0.0, 0.0)):
        a, b, jac = (np.array(v) for v in f(*args))
        assert a == 0.0 and b == 0.0 and not np.any(jac)
    assert float(f(-1e-3, 0.0, 0.0)[0]) == pytest.approx(2e3)   # k * pen below it


def test_fall_points_do_not_change_standing_bit_for_bit(m03):
    plant, step, p, x0, _ = m03
    u = hold_inputs(plant, x0, p)
    u[plant.index("inputs", "knee_l.p_des")] += 0.05            # move, so the dynamics act
    off = p.copy()
    for k in ("body_contact_stiffness", "body_contact_damping"):
        off[plant.index("parameters", k)] = 0.0
    a = simulate(plant, 0.5, DT, u, x0=x0, params=p, step_function=step)
    b = simulate(plant, 0.5, DT, u, x0=x0, params=off, step_function=step)
    assert np.array_equal(a.states, b.states) and np.array_equal(a.outputs, b.outputs)
    for pt in FALL_POINTS:
        assert a.y(f"{pt}.z").min() > 0.05 and not np.any(a.y(f"{pt}.fn"))


@pytest.mark.parametrize("direction", sorted(FALLS))
def test_python_fall_lands_on_the_floor(m03, direction):
    plant, step, p, x0, points = m03
    pitch_rate, landing = FALLS[direction]
    x = x0.copy()
    x[len(plant.coordinates) + plant.coordinates.index("base.pitch")] = pitch_rate
    r = simulate(plant, T_FALL, DT, _disabled(plant, x0, p), x0=x, params=p, step_function=step)
    assert np.all(np.isfinite(r.states))
    lowest = {pt: r.y(f"{pt}.z").min() for pt in points}
    assert min(lowest.values()) > -PENETRATION, lowest
    assert r.y("base.z").min() > 0.0                            # the hip axis stays above the floor
    # lying still in the last second (the free motor rotors still ring on their cables): the
    # contacts carry the weight - on average, by momentum balance - and it landed as expected
    last = r.time >= T_FALL - 1.0
    weight = float(r.y("mass.total")[-1]) * p[plant.index("parameters", "gravity")]
    assert np.abs(r.y("com.dx")[last]).max() < 0.05 and np.abs(r.y("com.dz")[last]).max() < 0.05
    fn_sum = sum(r.y(f"{pt}.fn") for pt in points)
    assert fn_sum[last].mean() == pytest.approx(weight, rel=0.02)
    for pt in landing:
        assert r.y(f"{pt}.fn").max() > 0.0, pt
    assert abs(abs(r.y("base.pitch")[-1]) - np.pi / 2) < 0.3   # lying on its back / front


@pytest.mark.parametrize("direction", sorted(FALLS))
def test_mujoco_fall_lands_on_the_floor(m03, direction):
    plant, _, p, x0, points = m03
    pitch_rate, landing = FALLS[direction]
    mm = mujoco.MjModel.from_xml_string(generate("m03", timestep=DT, kp=0.0, kd=0.0))  # motors off
    md = mujoco.MjData(mm)
    md.qpos[:] = x0[:mm.nq]
    md.qvel[plant.coordinates.index("base.pitch")] = pitch_rate
    spheres = {pt: mm.geom(pt).id for pt in points}
    assert all(mm.geom_contype[g] == 1 for g in spheres.values())
    lowest = dict.fromkeys(points, np.inf)
    touched = set()
    for _ in range(int(round(T_FALL / DT))):
        mujoco.mj_step(mm, md)
        for pt, g in spheres.items():                           # lowest point of each sphere
            lowest[pt] = min(lowest[pt], md.geom_xpos[g][2] - mm.geom_size[g][0])
        touched |= {mm.geom(int(md.contact[k].geom[i])).name for k in range(md.ncon) for i in (0, 1)}
    assert min(lowest.values()) > -PENETRATION, lowest
    assert set(landing) & touched, touched
    f6 = np.zeros(6)
    fz = 0.0
    for i in range(md.ncon):
        mujoco.mj_contactForce(mm, md, i, f6)
        fz += f6[0] * md.contact[i].frame[2]
    assert fz == pytest.approx(15.6 * 9.81, rel=0.02)          # at rest on MuJoCo's contacts
