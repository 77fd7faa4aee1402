"""MJCF (MuJoCo XML) generated from the same parameters and structure as the CasADi plants.

``describe(name, params)`` evaluates a model's structure numerically (bodies, coordinates,
armature, drives, cables, contacts); ``generate(name, params)`` writes MJCF from it, so that
MuJoCo simulates the same rigid bodies. Mapping:

- every coordinate is a MuJoCo joint of the same name: ``base.x``/``base.z`` slides along world
  x/z and ``base.pitch`` and revolute joints hinge about axis (0, -1, 0) (the project's
  counter-clockwise convention), so MuJoCo's ``qpos``/``qvel`` equal our q/dq entry by entry;
- armature (reflected rotor inertia) is MuJoCo's joint ``armature``; the optional exact
  rotor-carrier coupling (parameter ``rotor_coupling`` > 0) has no MuJoCo equivalent and is left
  out with a comment in the XML (set rotor_coupling = 0 for an identical model);
- each body's planar inertia I is given as ``diaginertia="I I I"`` at its COM (only Iyy enters);
- a cable loop becomes a fixed tendon over its coordinates (coefficients = the strand's radii)
  with stiffness 2k and damping 2c: exactly our two strands while both are taut (the usual
  operating range; MuJoCo's linear tendon spring cannot go slack);
- every contact point (heel/toe, and M03's fall points: knee fronts, pelvis and torso corners)
  becomes a small sphere inside its body whose surface passes through the point along the
  point's ``outward`` direction (the sole's: down), touching a floor plane with MuJoCo's soft
  contact (``solref``/``solimp``, pyramidal friction = the point's coefficient) - MuJoCo's own
  contact model, not a copy of ours (``contact_timeconst`` is the soles' time constant; a point
  k times stiffer gets it / sqrt(k), at least 2 timesteps); every contact sphere, soles included,
  has priority over the floor, so that its own solref and friction hold (without it MuJoCo
  averages solref with the floor's default 0.02 s - 0.015 s for the soles - and takes the
  larger friction, the floor's 1.0 instead of the soles' 0.8); a corner's sphere meets the floor within
  r(1 - cos 45 deg) = 1.5 mm of the point when the body lies flat on one side;
- joint end stops (Table 1 ranges) become MuJoCo joint ranges (its own soft limit constraints);
- visual capsules (no collision, no mass) show the links in MuJoCo's viewer;
- MIT motors become ``position`` actuators (kp, kv = the MIT gains, force range = peak torque);
  torque motors become ``motor`` actuators.
"""
from __future__ import annotations

import math
from xml.sax.saxutils import quoteattr

from .models import assemble

CONTACT_SPHERE_RADIUS = 0.005


def describe(name: str, params=None, effects=()) -> dict:
    """Numeric structure of model ``name`` with ``params`` (None | path | dict of overrides)."""
    b, kwargs = assemble(name, params, effects)
    pv = b.parameter_values()
    num = lambda e: b.numeric(e, pv)  # noqa: E731
    tree = b.tree
    bodies = []
    for body in tree.bodies:
        bodies.append(dict(
            name=body.name, parent=body.parent, joint=body.joint,
            joint_pos=(num(body.joint_pos[0]), num(body.joint_pos[1])),
            mass=num(body.mass), com=(num(body.com[0]), num(body.com[1])),
            inertia=num(body.inertia), angle_offset=num(body.angle_offset)))
    return dict(
        name=name, gravity=num(tree.gravity), floating_base=tree.floating_base,
        coordinates=list(tree.coordinates),
        armature={c: num(a) for c, a in tree.armature.items()},
        bodies=bodies,
        motors=[dict(name=m["name"], coordinate=m["coordinate"], kind=m["kind"],
                     tau_peak=num(m["tau_peak"])) for m in b.motors],
        cables=[dict(name=c["name"], terms=[(k, num(r)) for k, r in c["terms"]],
                     pretension=num(c["pretension"]), stiffness=num(c["stiffness"]),
                     damping=num(c["damping"])) for c in b.cables],
        rotor_couplings=[dict(coordinate=c, carrier=carrier, inertia=num(J), ratio=num(r), kappa=num(k))
                         for c, carrier, J, r, k in tree.rotor_couplings],
        stops={st["coordinate"]: (num(st["lower"]), num(st["upper"])) for st in b.stops},
        contacts=[dict(name=c["name"], body=c["body"],
                       offset=(num(c["offset"][0]), num(c["offset"][1])),
                       stiffness=num(c["stiffness"]), damping=num(c["damping"]),
                       friction=num(c["friction"]),
                       outward=(num(c["outward"][0]), num(c["outward"][1]))) for c in b.contacts],
        parameter_values=pv)


def _f(*v) -> str:
    return " ".join(repr(float(x)) for x in v)


def generate(name: str, params=None, timestep: float = 0.001, kp: float = 50.0, kd: float = 1.0,
             integrator: str = "Euler", contact_timeconst: float = 0.01,
             contact_dampratio: float = 0.7) -> str:
    """MJCF text of model ``name``. ``kp``/``kd``: gains of the position actuators standing in
    for the MIT motors (change at run time via ``model.actuator_gainprm``/``biasprm``)."""
    d = describe(name, params)
    children: dict[str | None, list[dict]] = {}
    for body in d["bodies"]:
        children.setdefault(body["parent"], []).append(body)
    contacts_by_body: dict[str, list[dict]] = {}
    for c in d["contacts"]:
        contacts_by_body.setdefault(c["body"], []).append(c)
    # contact_timeconst is the softest (sole) points'; stiffer points get a time constant shorter
    # by sqrt(k_sole / k) (the time constant of a spring-mass goes as 1/sqrt(k)), at least
    # 2 timesteps (MuJoCo's stability limit for solref)
    k_positive = [c["stiffness"] for c in d["contacts"] if c["stiffness"] > 0]
    k_ref = min(k_positive) if k_positive else 0.0

    def timeconst(c):
        if c["stiffness"] <= 0 or c["stiffness"] == k_ref:
            return contact_timeconst
        return max(contact_timeconst * math.sqrt(k_ref / c["stiffness"]), 2 * timestep)

    def priority(c):
        # MuJoCo averages solref with the floor's (default 0.02 s) and takes the larger friction;
        # a point's own time constant and friction (the parameters') hold only with priority
        # over the floor - for the soles as for the stiffer fall points.
        return "" if c["stiffness"] <= 0 else ' priority="1"'
    out: list[str] = []
    w = out.append

    def emit(body: dict, indent: str):
        if body["mass"] <= 0 and body["joint"] is None and body["name"] != d["floating_base"]:
            return  # a massless welded body (e.g. payload of mass 0) adds nothing
        jx, jz = body["joint_pos"]
        w(f'{indent}<body name={quoteattr(body["name"])} pos="{_f(jx, 0, jz)}">')
        ii = indent + "  "
        if body["name"] == d["floating_base"]:
            w(f'{ii}<joint name="base.x" type="slide" axis="1 0 0"/>')
            w(f'{ii}<joint name="base.z" type="slide" axis="0 0 1"/>')
            w(f'{ii}<joint name="base.pitch" type="hinge" axis="0 -1 0"/>')
        elif body["joint"] is not None:
            arm = d["armature"][body["joint"]]
            rng = d["stops"].get(body["joint"])
            lim = f' range="{_f(*rng)}"' if rng else ""
            w(f'{ii}<joint name={quoteattr(body["joint"])} type="hinge" axis="0 -1 0" '
              f'armature="{_f(arm)}"{lim}/>')
        inertia = max(body["inertia"], 1e-12)
        w(f'{ii}<inertial pos="{_f(body["com"][0], 0, body["com"][1])}" mass="{_f(max(body["mass"], 1e-12))}" '
          f'diaginertia="{_f(inertia, inertia, inertia)}"/>')
        # visual geometry only (contype 0, and explicit <inertial> keeps it out of the masses):
        # a capsule to every child joint and contact point, else a sphere at the COM
        ends = [ch["joint_pos"] for ch in children.get(body["name"], [])
                if any(ch["joint_pos"]) and (ch["mass"] > 0 or ch["joint"] is not None)]
        ends += [c["offset"] for c in contacts_by_body.get(body["name"], [])]
        for ex, ez in ends or [body["com"]]:
            if abs(ex) + abs(ez) > 1e-9:
                w(f'{ii}<geom type="capsule" size="0.01" fromto="{_f(0, 0, 0, ex, 0, ez)}" rgba="0.6 0.6 0.7 1"/>')
            else:
                w(f'{ii}<geom type="sphere" size="0.02" rgba="0.6 0.6 0.7 1"/>')
        for c in contacts_by_body.get(body["name"], []):
            # sphere inside the body along the surface's outward direction, touching the point
            ox, oz = c["offset"]
            nx, nz = c["outward"]
            r = CONTACT_SPHERE_RADIUS / math.hypot(nx, nz)
            w(f'{ii}<geom name={quoteattr(c["name"])} type="sphere" size="{_f(CONTACT_SPHERE_RADIUS)}" '
              f'pos="{_f(ox - r * nx, 0, oz - r * nz)}" contype="1" conaffinity="0" condim="3" '
              f'friction="{_f(c["friction"], 0.005, 0.0001)}" '
              f'solref="{_f(timeconst(c), contact_dampratio)}"{priority(c)}/>')
        for ch in children.get(body["name"], []):
            emit(ch, ii)
        w(f"{indent}</body>")

    w(f'<mujoco model={quoteattr(name)}>')
    coupled = [r for r in d["rotor_couplings"] if r["kappa"] != 0.0]
    if coupled:
        w('  <!-- NOTE: rotor-carrier coupling (rotor_coupling > 0) is not representable with joint '
          'armature and is left out here: ' + ", ".join(r["coordinate"] for r in coupled) + ' -->')
    w('  <compiler angle="radian" autolimits="true"/>')
    w(f'  <option timestep="{_f(timestep)}" gravity="{_f(0, 0, -d["gravity"])}" integrator="{integrator}"/>')
    w('  <default><geom contype="0" conaffinity="0"/></default>')
    w('  <worldbody>')
    if d["contacts"]:
        w('    <geom name="floor" type="plane" size="0 0 1" contype="0" conaffinity="1"/>')
    for body in children.get(None, []):
        emit(body, "    ")
    w('  </worldbody>')
    if d["cables"]:
        w('  <tendon>')
        for c in d["cables"]:
            w(f'    <fixed name={quoteattr(c["name"] + ".cable")} stiffness="{_f(2 * c["stiffness"])}" '
              f'damping="{_f(2 * c["damping"])}" springlength="0 0">')
            for coord, coef in c["terms"]:
                w(f'      <joint joint={quoteattr(coord)} coef="{_f(coef)}"/>')
            w('    </fixed>')
        w('  </tendon>')
    if d["motors"]:
        w('  <actuator>')
        for m in d["motors"]:
            rng = f'forcerange="{_f(-m["tau_peak"], m["tau_peak"])}"'
            if m["kind"] == "mit":
                w(f'    <position name={quoteattr(m["name"])} joint={quoteattr(m["coordinate"])} '
                  f'kp="{_f(kp)}" kv="{_f(kd)}" {rng}/>')
            else:
                w(f'    <motor name={quoteattr(m["name"])} joint={quoteattr(m["coordinate"])} '
                  f'ctrlrange="{_f(-m["tau_peak"], m["tau_peak"])}" {rng}/>')
        w('  </actuator>')
    w('</mujoco>')
    return "\n".join(out) + "\n"
