"""Planar rigid-body trees in CasADi SX: mass matrix, bias forces and point kinematics.

One formulation, used by every plant: Featherstone's **recursive Newton-Euler (bias forces)
and composite-rigid-body (mass matrix) algorithms** in planar spatial algebra, written in world
coordinates about the world origin (motion vectors (omega, vx, vz), force vectors (n, fx, fz);
Rigid Body Dynamics Algorithms, Ch. 2-6). With S_i the motion subspace of coordinate i,

    M(q)      : M_ij = S_j^T Ic_i S_i  (Ic_i = composite inertia of the bodies coordinate i moves)
    h(q, dq)  : RNEA with ddq = 0 and the base accelerating upward at g (Coriolis + gravity)

so that the equations of motion read M(q) ddq + h(q, dq) = Q (generalised forces), and
``solve_mass_matrix`` gives ddq by the tree's sparse L^T D L factorisation. ``armature`` is a
reflected rotor inertia on a coordinate's diagonal (J_rotor * GR^2, MuJoCo's ``armature``,
Pinocchio's ``model.armature``): the usual approximation that ignores the rotor's coupling to
the carrier's rotation. Point positions, velocities and Jacobians (contacts, IMU, COM) use CasADi
AD on the shared kinematic expressions. Checked against MuJoCo and Pinocchio in
tests/test_plant_dynamics.py.

Conventions (the whole project's): world x forward, z up, gravity -z. Every angle - base pitch
and every joint - is counter-clockwise in the x-z plane seen from the robot's right side, i.e.
right-handed about the world -y axis (y = robot's left). A rotation by phi maps a body-frame
vector (x, z) to (x cos phi - z sin phi, x sin phi + z cos phi). With links hanging along -z at
zero angle, a positive hip angle swings the thigh forward (flexion) and a positive knee angle
stretches the shank forward past straight (so knee flexion is negative, as in Table 1's
knee range -120 deg ... 5 deg).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import casadi as ca



def rot(phi: ca.SX) -> ca.SX:
    """2x2 rotation matrix of a planar angle (counter-clockwise in the x-z plane)."""
    c, s = ca.cos(phi), ca.sin(phi)
    return ca.vertcat(ca.horzcat(c, -s), ca.horzcat(s, c))


@dataclass
class Body:
    """A rigid body of the tree. Positions are in the parent body's frame (``joint_pos``) or in
    this body's frame (``com``); ``inertia`` is about the centre of mass."""
    name: str
    parent: str | None          # None: attached to the world (fixed base) or the floating base
    joint: str | None           # coordinate name of the revolute joint to the parent; None: welded
    joint_pos: ca.SX            # 2-vector, joint axis position in the parent frame
    mass: ca.SX
    com: ca.SX                  # 2-vector in this body's frame
    inertia: ca.SX              # about the COM, around the pitch axis
    angle_offset: ca.SX | float = 0.0   # body angle relative to parent at zero joint angle


@dataclass
class PlanarTree:
    """A planar kinematic tree, optionally on a floating base (x, z, pitch).

    Build it with ``add_coordinate`` / ``add_floating_base`` / ``add_body``; then ``kinematics``
    gives every body's pose as SX in the coordinate vector ``q`` (order of ``coordinates``).
    """
    gravity: ca.SX | float = 9.81
    coordinates: list[str] = field(default_factory=list)
    armature: dict[str, ca.SX] = field(default_factory=dict)
    bodies: list[Body] = field(default_factory=list)
    floating_base: str | None = None      # name of the base body when floating
    # exact rotor-carrier coupling terms: (coordinate, carrier body, J_rotor, signed ratio, kappa)
    rotor_couplings: list[tuple] = field(default_factory=list)

    # --- building -------------------------------------------------------------------------
    def add_coordinate(self, name: str, armature: ca.SX | float = 0.0) -> str:
        if name in self.coordinates:
            raise ValueError(f"coordinate {name!r} defined twice")
        self.coordinates.append(name)
        self.armature[name] = armature
        return name

    def add_floating_base(self, body: str, mass, com, inertia) -> None:
        """A base body moving freely in the plane: coordinates base.x, base.z, base.pitch
        (position of the base frame origin in the world and its angle)."""
        if self.bodies:
            raise ValueError("the floating base must be the first body")
        for c in ("x", "z", "pitch"):
            self.add_coordinate(f"base.{c}")
        self.floating_base = body
        self.bodies.append(Body(body, None, None, ca.SX.zeros(2), mass, _vec(com), inertia))

    def coordinate_unit(self, name: str) -> str:
        """SI unit of a coordinate: "m" for the floating base's translations base.x/base.z,
        "rad" for base.pitch and every revolute joint."""
        if name not in self.coordinates:
            raise KeyError(f"unknown coordinate {name!r}")
        return "m" if self.floating_base is not None and name in ("base.x", "base.z") else "rad"

    def add_body(self, name: str, parent: str | None, joint: str | None, joint_pos, mass, com,
                 inertia, armature: ca.SX | float = 0.0, angle_offset=0.0) -> Body:
        """Attach a body by a revolute joint (a new coordinate named ``joint``) or, with
        ``joint=None``, weld it to its parent. ``parent=None`` attaches it to the world."""
        if parent is not None and parent not in {b.name for b in self.bodies}:
            raise ValueError(f"body {name!r}: unknown parent {parent!r}")
        if joint is not None:
            self.add_coordinate(joint, armature)
        b = Body(name, parent, joint, _vec(joint_pos), mass, _vec(com), inertia, angle_offset)
        self.bodies.append(b)
        return b

    def add_rotor_coupling(self, coordinate: str, carrier: str | None, rotor_inertia, signed_ratio,
                           kappa) -> None:
        """Make a geared rotor's kinetic energy exact: a rotor of inertia J on ``carrier`` spinning
        at omega_carrier + signed_ratio * dq_coordinate has energy J/2 (omega_c + n dq_c)^2. Its
        n^2 J part is the coordinate's armature (added separately); this adds, scaled by
        ``kappa`` (0 = armature only, as MuJoCo/Pinocchio model rotors; 1 = exact),
        J (kappa^2 a a^T + kappa n (a e_c^T + e_c a^T)) with a = d(phi_carrier)/dq. Planar
        carriers turn linearly in q, so the bias forces get nothing."""
        if carrier is not None:
            self.rotor_couplings.append((coordinate, carrier, rotor_inertia, signed_ratio, kappa))

    @property
    def nq(self) -> int:
        return len(self.coordinates)

    # --- kinematics ------------------------------------------------------------------------
    def kinematics(self, q: ca.SX) -> dict[str, tuple[ca.SX, ca.SX]]:
        """World (origin position 2-vector, angle) of every body frame, as SX in ``q``.

        Cached per ``q`` object (and tree size), so that every point, Jacobian and the dynamics
        share one set of expressions (one sin/cos per body angle in the generated code)."""
        return self._cached(q)[0]

    def rotation(self, q: ca.SX, body: str) -> ca.SX:
        """World rotation matrix of ``body`` (shared expressions, see ``kinematics``)."""
        return self._cached(q)[1][body]

    def _cached(self, q: ca.SX):
        key = (id(q), len(self.bodies))
        cache = self.__dict__.setdefault("_kin_cache", {})
        if key not in cache or cache[key][0] is not q:
            cache[key] = (q, self._kinematics(q))
        return cache[key][1]

    def _kinematics(self, q: ca.SX):
        idx = {c: i for i, c in enumerate(self.coordinates)}
        poses: dict[str, tuple[ca.SX, ca.SX]] = {}
        rots: dict[str, ca.SX] = {}
        for b in self.bodies:
            if b.parent is None and b.name == self.floating_base:
                pos = ca.vertcat(q[idx["base.x"]], q[idx["base.z"]])
                phi = q[idx["base.pitch"]]
            else:
                if b.parent is None:
                    pos = b.joint_pos
                    pphi = ca.SX(0)
                else:
                    ppos, pphi = poses[b.parent]
                    pos = ppos + rots[b.parent] @ b.joint_pos
                phi = pphi + b.angle_offset + (q[idx[b.joint]] if b.joint is not None else 0)
            poses[b.name] = (pos, phi)
            same = b.parent is not None and b.joint is None and isinstance(b.angle_offset, float) \
                and b.angle_offset == 0.0
            rots[b.name] = rots[b.parent] if same else rot(phi)
        return poses, rots

    def point(self, q: ca.SX, body: str, offset) -> ca.SX:
        """World position (2-vector) of a point fixed in ``body`` at ``offset`` (body frame)."""
        pos = self.kinematics(q)[body][0]
        return pos + self.rotation(q, body) @ _vec(offset)

    def body_angle(self, q: ca.SX, body: str) -> ca.SX:
        return self.kinematics(q)[body][1]

    def com(self, q: ca.SX) -> tuple[ca.SX, ca.SX]:
        """(total mass, world centre of mass 2-vector)."""
        poses = self.kinematics(q)
        mtot = sum(b.mass for b in self.bodies)
        mc = sum(b.mass * (poses[b.name][0] + self.rotation(q, b.name) @ b.com) for b in self.bodies)
        return mtot, mc / mtot

    # --- dynamics --------------------------------------------------------------------------
    def mass_matrix_and_bias(self, q: ca.SX, dq: ca.SX) -> tuple[ca.SX, ca.SX]:
        """M(q) and h(q, dq) = Coriolis/centrifugal + gravity, so that M ddq + h = Q.

        Planar spatial algebra in world coordinates about the world origin (Featherstone, RBDA
        Ch. 2-6): motion (omega, vx, vz), force (n, fx, fz). h by the recursive Newton-Euler
        algorithm with ddq = 0 and the base accelerating upward at g; M by the composite-rigid-
        body algorithm, M_ij = S_j^T Ic_i S_i; plus the armature on the diagonal."""
        n = self.nq
        idx = {c: i for i, c in enumerate(self.coordinates)}
        poses = self.kinematics(q)
        zero = ca.SX.zeros(3)
        vel, acc, inertia, subspaces = {}, {}, {}, {}
        for b in self.bodies:                                   # forward pass
            pos = poses[b.name][0]
            if b.name == self.floating_base:
                v, a = zero, ca.vertcat(0, 0, self.gravity)
                joints = [("base.x", ca.vertcat(0, 1, 0)), ("base.z", ca.vertcat(0, 0, 1)),
                          ("base.pitch", _revolute_subspace(pos))]
            else:
                v = vel[b.parent] if b.parent is not None else zero
                a = acc[b.parent] if b.parent is not None else ca.vertcat(0, 0, self.gravity)
                joints = [(b.joint, _revolute_subspace(pos))] if b.joint is not None else []
            for c, S in joints:
                v = v + S * dq[idx[c]]
                a = a + _crm(v, S) * dq[idx[c]]
            subspaces[b.name] = joints
            vel[b.name], acc[b.name] = v, a
            com = pos + self.rotation(q, b.name) @ b.com
            inertia[b.name] = _spatial_inertia(b.mass, com, b.inertia)
        force = {b.name: inertia[b.name] @ acc[b.name] + _crf(vel[b.name], inertia[b.name] @ vel[b.name])
                 for b in self.bodies}
        composite = dict(inertia)
        h = ca.SX(n, 1)
        M = ca.SX(n, n)          # structurally zero: M keeps the tree's sparsity
        parent = {b.name: b.parent for b in self.bodies}
        for b in reversed(self.bodies):                          # backward pass
            for c, S in subspaces[b.name]:
                i = idx[c]
                h[i] = ca.dot(S, force[b.name])
                F = composite[b.name] @ S
                # M_ij for every coordinate j at this body or above it (j's subtree holds i's)
                up = b.name
                while up is not None:
                    for c2, S2 in subspaces[up]:
                        j = idx[c2]
                        if j <= i:
                            M[i, j] = M[j, i] = ca.dot(S2, F)
                    up = parent[up]
            if b.parent is not None:
                force[b.parent] = force[b.parent] + force[b.name]
                composite[b.parent] = composite[b.parent] + composite[b.name]
        for i, c in enumerate(self.coordinates):
            M[i, i] += self.armature[c]
        for coord, carrier, J, ratio, kappa in self.rotor_couplings:
            a = ca.jacobian(poses[carrier][1], q)                 # constant: carrier's angle rate
            e = ca.SX(1, n)
            e[0, idx[coord]] = 1
            M += J * (kappa ** 2 * (a.T @ a) + kappa * ratio * (a.T @ e + e.T @ a))
        return M, h

    def coordinate_parents(self) -> list[int]:
        """For each coordinate, the index of its nearest ancestor coordinate in the tree (-1 at
        the root). Coordinates are numbered parents-first, so parent < child."""
        owner: dict[str, int] = {}          # body -> index of the coordinate that moves it last
        parents = [-1] * self.nq
        idx = {c: i for i, c in enumerate(self.coordinates)}
        for b in self.bodies:
            up = owner.get(b.parent, -1) if b.parent is not None else -1
            if b.name == self.floating_base:
                ix, iz, ip = idx["base.x"], idx["base.z"], idx["base.pitch"]
                parents[ix], parents[iz], parents[ip] = -1, ix, iz
                owner[b.name] = ip
            elif b.joint is not None:
                parents[idx[b.joint]] = up
                owner[b.name] = idx[b.joint]
            else:
                owner[b.name] = up
        return parents

    def solve_mass_matrix(self, M: ca.SX, b: ca.SX) -> ca.SX:
        """x = M^-1 b by the sparse L^T D L factorisation of a tree's mass matrix (Featherstone,
        Rigid Body Dynamics Algorithms, Sec. 6.5): no fill-in when parents precede children, so
        it costs far fewer operations than a dense symbolic solve."""
        lam = self.coordinate_parents()
        n = self.nq
        H = [[M[i, j] for j in range(n)] for i in range(n)]
        for k in range(n - 1, -1, -1):
            i = lam[k]
            while i != -1:
                a = H[k][i] / H[k][k]
                j = i
                while j != -1:
                    H[i][j] = H[i][j] - a * H[k][j]
                    j = lam[j]
                H[k][i] = a
                i = lam[i]
        z = [b[i] for i in range(n)]
        for k in range(n - 1, -1, -1):       # L^T z = b
            i = lam[k]
            while i != -1:
                z[i] = z[i] - H[k][i] * z[k]
                i = lam[i]
        x = [z[k] / H[k][k] for k in range(n)]  # D
        for k in range(n):                    # L x = w
            i = lam[k]
            while i != -1:
                x[k] = x[k] - H[k][i] * x[i]
                i = lam[i]
        return ca.vertcat(*x)

    def energy(self, q: ca.SX, dq: ca.SX) -> tuple[ca.SX, ca.SX]:
        """(kinetic, potential) energy of the rigid part, armature included."""
        M, _ = self.mass_matrix_and_bias(q, dq)
        _, com = self.com(q)
        mtot = sum(b.mass for b in self.bodies)
        return 0.5 * ca.dot(dq, M @ dq), mtot * self.gravity * com[1]


def _revolute_subspace(o: ca.SX) -> ca.SX:
    """Motion subspace of a revolute joint at world point o, about the world origin: a unit
    rotation about o moves the body point at the origin with -J o = (o_z, -o_x)."""
    return ca.vertcat(1, o[1], -o[0])


def _crm(v: ca.SX, m: ca.SX) -> ca.SX:
    """Planar spatial motion cross product v x m (omega J m_lin - omega_m J v_lin, J = 90° CCW)."""
    return ca.vertcat(0, -v[0] * m[2] + m[0] * v[2], v[0] * m[1] - m[0] * v[1])


def _crf(v: ca.SX, f: ca.SX) -> ca.SX:
    """Planar spatial force cross product v x* f = (v_lin x f_lin, omega J f_lin)."""
    return ca.vertcat(v[1] * f[2] - v[2] * f[1], -v[0] * f[2], v[0] * f[1])


def _spatial_inertia(m, c: ca.SX, inertia) -> ca.SX:
    """Planar spatial inertia about the world origin of a body of mass m, COM c (world), and
    rotational inertia ``inertia`` about the COM."""
    return ca.vertcat(
        ca.horzcat(inertia + m * (c[0] ** 2 + c[1] ** 2), -m * c[1], m * c[0]),
        ca.horzcat(-m * c[1], m, 0),
        ca.horzcat(m * c[0], 0, m))


def _vec(v) -> ca.SX:
    if isinstance(v, ca.SX):
        return ca.reshape(v, 2, 1)
    return ca.vertcat(*v)
