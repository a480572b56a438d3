"""Rigid-body dynamics of a description's kinematic tree, symbolically in CasADi SX.

Extended coordinates q_e = (base coordinates, joints): the base is a chain of 1-DOF
virtual joints from the world to the base link (prismatic x, y, z then revolute yaw (z),
roll (x), pitch (y) for ``floating``; x, z, pitch for ``planar``), so the base orientation
is R = Rz(yaw) Rx(roll) Ry(pitch). The generalized forces are computed by the recursive
Newton–Euler algorithm in world-frame vectors,

    τ_e = RNEA(q_e, q̇_e, q̈_e) = D_e(q_e) q̈_e + H_e(q_e, q̇_e),

with D_e = ∂τ_e/∂q̈_e (exact: τ_e is affine in q̈_e) and H_e = RNEA(q_e, q̇_e, 0).
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np

from .description import BASES, Description


def _rotation(axis: np.ndarray, angle: ca.SX) -> ca.SX:
    """Rodrigues' rotation about a unit ``axis``."""
    k = ca.SX(axis.reshape(3, 1))
    K = ca.skew(k)
    return ca.SX.eye(3) + ca.sin(angle) * K + (1 - ca.cos(angle)) * ca.mtimes(K, K)


@dataclass(frozen=True)
class _TreeJoint:
    name: str
    type: str
    parent: int  # index of the parent body (-1: world)
    origin: np.ndarray
    axis: np.ndarray


class RigidTree:
    """The tree of a :class:`Description` with its base chain, as symbolic functions."""

    def __init__(self, desc: Description) -> None:
        self.desc = desc
        joints: list[_TreeJoint] = []
        bodies: list[str | None] = []  # body i is moved by joint i; None = virtual (massless)
        base = BASES[desc.base]
        for k, (name, kind, axis) in enumerate(base):
            joints.append(_TreeJoint(name, kind, k - 1, np.zeros(3), np.array(axis, float)))
            bodies.append(desc.base_link if k == len(base) - 1 else None)
        index = {desc.base_link: len(base) - 1}
        for j in desc.joints:
            joints.append(_TreeJoint(j.name, j.type, index[j.parent], j.origin, j.axis))
            index[j.child] = len(joints) - 1
            bodies.append(j.child)
        self.joints = tuple(joints)
        self.bodies = tuple(bodies)
        self.body_index = index
        self.ne = len(joints)
        self.nbase = len(base)
        self.names = tuple(j.name for j in joints)

    # -- kinematics --------------------------------------------------------------------------
    def _forward(
        self, q: ca.SX, dq: ca.SX, ddq: ca.SX, gravity: float
    ) -> tuple[list[ca.SX], list[ca.SX], list[ca.SX], list[ca.SX], list[ca.SX], list[ca.SX]]:
        """World-frame pose, velocity and acceleration of every body (origin and rotation)."""
        R: list[ca.SX] = []
        o: list[ca.SX] = []
        w: list[ca.SX] = []
        v: list[ca.SX] = []
        al: list[ca.SX] = []
        a: list[ca.SX] = []
        g_up = ca.SX(np.array([[0.0], [0.0], [gravity]]))  # base acceleration trick for gravity
        for i, j in enumerate(self.joints):
            if j.parent < 0:
                Rp, op = ca.SX.eye(3), ca.SX.zeros(3)
                wp, vp, alp, ap = ca.SX.zeros(3), ca.SX.zeros(3), ca.SX.zeros(3), g_up
            else:
                Rp, op, wp, vp, alp, ap = (x[j.parent] for x in (R, o, w, v, al, a))
            axis = ca.mtimes(Rp, ca.SX(j.axis.reshape(3, 1)))
            if j.type == "revolute":
                Ri = ca.mtimes(Rp, _rotation(j.axis, q[i]))
                oi = op + ca.mtimes(Rp, ca.SX(j.origin.reshape(3, 1)))
                r = oi - op
                wi = wp + axis * dq[i]
                ali = alp + ca.cross(wp, axis * dq[i]) + axis * ddq[i]
                vi = vp + ca.cross(wp, r)
                ai = ap + ca.cross(alp, r) + ca.cross(wp, ca.cross(wp, r))
            else:
                Ri = Rp
                oi = op + ca.mtimes(
                    Rp, ca.SX(j.origin.reshape(3, 1)) + ca.SX(j.axis.reshape(3, 1)) * q[i]
                )
                r = oi - op
                wi, ali = wp, alp
                vi = vp + ca.cross(wp, r) + axis * dq[i]
                ai = (
                    ap
                    + ca.cross(alp, r)
                    + ca.cross(wp, ca.cross(wp, r))
                    + 2 * ca.cross(wp, axis * dq[i])
                    + axis * ddq[i]
                )
            for lst, val in ((R, Ri), (o, oi), (w, wi), (v, vi), (al, ali), (a, ai)):
                lst.append(val)
        return R, o, w, v, al, a

    def rnea(self, q: ca.SX, dq: ca.SX, ddq: ca.SX, gravity: float | None = None) -> ca.SX:
        """Generalized forces τ_e = D_e q̈_e + H_e (with gravity ``desc.gravity``)."""
        g = self.desc.gravity if gravity is None else gravity
        R, o, w, _, al, a = self._forward(q, dq, ddq, g)
        f = [ca.SX.zeros(3) for _ in self.joints]  # force on body i from its parent
        n = [ca.SX.zeros(3) for _ in self.joints]  # moment about o_i on body i from its parent
        for i, body in enumerate(self.bodies):
            if body is None:
                continue
            link = self.desc.link(body)
            c = ca.mtimes(R[i], ca.SX(link.com.reshape(3, 1)))  # COM offset from o_i
            a_c = a[i] + ca.cross(al[i], c) + ca.cross(w[i], ca.cross(w[i], c))
            Iw = ca.mtimes([R[i], ca.SX(link.inertia), R[i].T])
            F = link.mass * a_c
            f[i] = F
            n[i] = ca.mtimes(Iw, al[i]) + ca.cross(w[i], ca.mtimes(Iw, w[i])) + ca.cross(c, F)
        tau = [ca.SX(0.0)] * self.ne  # every entry is set below
        for i in reversed(range(self.ne)):
            j = self.joints[i]
            axis = ca.mtimes(R[i], ca.SX(j.axis.reshape(3, 1)))
            tau[i] = ca.dot(axis, n[i] if j.type == "revolute" else f[i])
            if j.parent >= 0:
                p = j.parent
                f[p] = f[p] + f[i]
                n[p] = n[p] + n[i] + ca.cross(o[i] - o[p], f[i])
        return ca.vertcat(*tau)

    def point(self, q: ca.SX, link: str, local: np.ndarray) -> ca.SX:
        """World position of a point fixed in ``link``."""
        R, o = self.poses(q)
        i = self.body_index[link]
        return o[i] + ca.mtimes(R[i], ca.SX(np.asarray(local, float).reshape(3, 1)))

    def poses(self, q: ca.SX) -> tuple[list[ca.SX], list[ca.SX]]:
        z = ca.SX.zeros(self.ne)
        R, o, *_ = self._forward(q, z, z, 0.0)
        return R, o

    def rotation(self, q: ca.SX, link: str) -> ca.SX:
        return self.poses(q)[0][self.body_index[link]]

    def energy(self, q: ca.SX, dq: ca.SX) -> tuple[ca.SX, ca.SX]:
        """Kinetic and potential energy."""
        R, o, w, v, _, _ = self._forward(q, dq, ca.SX.zeros(self.ne), 0.0)
        kin, pot = ca.SX(0.0), ca.SX(0.0)
        for i, body in enumerate(self.bodies):
            if body is None:
                continue
            link = self.desc.link(body)
            c = ca.mtimes(R[i], ca.SX(link.com.reshape(3, 1)))
            vc = v[i] + ca.cross(w[i], c)
            Iw = ca.mtimes([R[i], ca.SX(link.inertia), R[i].T])
            kin += 0.5 * link.mass * ca.dot(vc, vc) + 0.5 * ca.dot(w[i], ca.mtimes(Iw, w[i]))
            pot += link.mass * self.desc.gravity * (o[i][2] + c[2])
        return kin, pot

    def center_of_mass(self, q: ca.SX) -> ca.SX:
        R, o = self.poses(q)
        total = ca.SX(0.0)
        for i, body in enumerate(self.bodies):
            if body is not None:
                link = self.desc.link(body)
                total += link.mass * (o[i] + ca.mtimes(R[i], ca.SX(link.com.reshape(3, 1))))
        return total / self.desc.total_mass
