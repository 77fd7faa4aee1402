"""Independent reference models for the plant tests: Pinocchio built with its own API from the
numeric structure of a plant (m03_plant.mjcf.describe): planar tree as PX, PZ and
RevoluteUnaligned(0, -1, 0) joints, contact points as operational frames."""
from __future__ import annotations

import numpy as np
import pinocchio as pin

AXIS = (0.0, -1.0, 0.0)


def pinocchio_model(d: dict, rotors: bool = False):
    """(model, order): ``order[i]`` is the Pinocchio velocity index of our coordinate i.

    ``rotors=True``: every geared rotor with an exact carrier coupling (kappa = 1) becomes its own
    body on its own revolute joint on the carrier; returns (model, order, G) with G mapping our
    velocities to Pinocchio's (rotor rate = ratio * coordinate rate), so that our M = G^T M_pin G
    and h = G^T h_pin."""
    model = pin.Model()
    model.gravity.linear = np.array([0.0, 0.0, -d["gravity"]])
    frame_of: dict[str, tuple[int, pin.SE3]] = {}   # body -> (joint id, body placement in joint)
    rotor_joints = []
    for b in d["bodies"]:
        if b["name"] == d["floating_base"]:
            jx = model.addJoint(0, pin.JointModelPX(), pin.SE3.Identity(), "base.x")
            jz = model.addJoint(jx, pin.JointModelPZ(), pin.SE3.Identity(), "base.z")
            jid = model.addJoint(jz, pin.JointModelRevoluteUnaligned(*AXIS), pin.SE3.Identity(), "base.pitch")
            placement = pin.SE3.Identity()
        else:
            pj, pplace = frame_of[b["parent"]] if b["parent"] is not None else (0, pin.SE3.Identity())
            offset = pplace * pin.SE3(np.eye(3), np.array([b["joint_pos"][0], 0.0, b["joint_pos"][1]]))
            assert b["angle_offset"] == 0.0
            if b["joint"] is None:
                jid, placement = pj, offset
            else:
                jid = model.addJoint(pj, pin.JointModelRevoluteUnaligned(*AXIS), offset, b["joint"])
                placement = pin.SE3.Identity()
        frame_of[b["name"]] = (jid, placement)
        inertia = pin.Inertia(b["mass"], np.array([b["com"][0], 0.0, b["com"][1]]), np.eye(3) * b["inertia"])
        model.appendBodyToJoint(jid, inertia, placement)
        # rotors riding on this body: added right here so that every subtree keeps contiguous
        # velocity indices (Pinocchio's CRBA relies on depth-first joint order)
        for r in d["rotor_couplings"] if rotors else ():
            if r["carrier"] != b["name"] or r["kappa"] == 0.0:
                continue                                   # kappa 0: armature only, nothing to add
            assert r["kappa"] == 1.0, "the Pinocchio reference models armature-only or exact rotors"
            jr = model.addJoint(jid, pin.JointModelRevoluteUnaligned(*AXIS), placement, f"rotor.{r['coordinate']}")
            model.appendBodyToJoint(jr, pin.Inertia(0.0, np.zeros(3), np.eye(3) * r["inertia"]), pin.SE3.Identity())
            rotor_joints.append((jr, r))
    for c, arm in d["armature"].items():
        reflected = sum(r["inertia"] * r["ratio"] ** 2 for _, r in rotor_joints if r["coordinate"] == c)
        model.armature[model.joints[model.getJointId(c)].idx_v] = arm - reflected
    for c in d["contacts"]:
        jid, placement = frame_of[c["body"]]
        pt = placement * pin.SE3(np.eye(3), np.array([c["offset"][0], 0.0, c["offset"][1]]))
        model.addFrame(pin.Frame(c["name"], jid, pt, pin.FrameType.OP_FRAME))
    order = [model.joints[model.getJointId(c)].idx_v for c in d["coordinates"]]
    if not rotors:
        return model, order
    G = np.zeros((model.nv, len(order)))
    for i, vi in enumerate(order):
        G[vi, i] = 1.0
    for jr, r in rotor_joints:
        G[model.joints[jr].idx_v, d["coordinates"].index(r["coordinate"])] = r["ratio"]
    return model, order, G


def to_pinocchio(order, q):
    out = np.zeros(len(order))
    out[order] = q
    return out
