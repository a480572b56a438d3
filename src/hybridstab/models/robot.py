"""A walking robot from a description: stance dynamics, impact with relabelling, IMU outputs.

State x = (q, q̇) in the minimal coordinates of the description (base rotations, then joints);
u = torques of the actuated joints, in file order.

* **Stance** (single support): the contact ``stance_foot`` is pinned at the world origin, so
  the base position is p(q) = −ρ(q), ρ the foot position with the base at the origin.
  With q_e(q) = (p(q), q), T = ∂q_e/∂q and c = (∂(T q̇)/∂q) q̇, the extended dynamics
  M_e q̈_e + bias_e = S u + J_stᵀ λ reduce to M(q) q̈ + bias(q, q̇) = B u with
  M = Tᵀ M_e T, bias = Tᵀ (M_e c + bias_e), B = Tᵀ S (the actuated-joint selector). (M, not
  the paper's D: D is the reset Jacobian here, and H the virtual constraints' matrix.)
* **Impact** of ``swing_foot``: rigid, plastic, instantaneous, in extended coordinates:
  M_e (q̇_e⁺ − q̇_e⁻) = J_swᵀ Λ, J_sw q̇_e⁺ = 0; Λ is the ground-reaction impulse. Then the
  legs are relabelled with the description's signed permutation (for 3D models a mirror
  about the sagittal plane: roll and yaw signs flip), so walking is a single-phase system.
* **Guard**: s = swing-foot height; σ < 0 when the swing foot is in front of the stance foot
  (along the torso's heading) and descending.
* **Fall**: the base-link origin below 40% of its height when standing straight (q = 0).
* **Outputs**: the channels of a sensor set, each one world-frame angle (yaw, roll or
  pitch, R = Rz(yaw) Rx(roll) Ry(pitch)) of an IMU fixed to a link; pitch only for planar
  models.

Limits: point feet, no foot rotation or slipping in the model itself (friction and
unilateral contact are checked by the gait layer); the impact assumes the old stance foot
lifts off without interaction.
"""

from __future__ import annotations

import copy
from functools import cached_property
from typing import TypedDict

import casadi as ca
import numpy as np

from ..hybrid import HybridSystem
from ..hybrid.mechanics import Mechanics
from .description import ANGLES, BASES, Description, DescriptionError
from .rigid import RigidTree


class _Impact(TypedDict):
    """The impact's symbolic pieces (SX) and its constant maps x⁺ = E_q q + E_z z."""

    x_plus: ca.SX
    impulse: ca.SX
    kkt: ca.SX
    rhs: ca.SX
    Eq: np.ndarray
    Ez: np.ndarray


def euler_zxy(R: ca.SX) -> ca.SX:
    """(yaw, roll, pitch) with R = Rz(yaw) Rx(roll) Ry(pitch)."""
    roll = ca.asin(R[2, 1])
    pitch = ca.atan2(-R[2, 0], R[2, 2])
    yaw = ca.atan2(-R[0, 1], R[1, 1])
    return ca.vertcat(yaw, roll, pitch)


class Robot:
    """A walking robot built from a :class:`Description` (see the module docstring)."""

    def __init__(self, desc: Description) -> None:
        for needed in ("stance_foot", "swing_foot"):
            desc.contact(needed)
        if not desc.relabel:
            raise DescriptionError(
                f"{desc.path}: relabel: expected a [relabel] table (walking models need one)"
            )
        self.desc = desc
        self.tree = RigidTree(desc)
        self.coordinates = desc.coordinates
        self.nq = len(self.coordinates)
        self.n = 2 * self.nq
        self.m = len(desc.actuated)
        self.planar = desc.base == "planar"
        self._pos_axes = [
            k for k, (_, kind, _) in enumerate(BASES[desc.base]) if kind == "prismatic"
        ]
        self.npos = len(self._pos_axes)
        # Symbols shared by every expression below.
        self.q = ca.SX.sym("q", self.nq)
        self.dq = ca.SX.sym("dq", self.nq)
        self.u = ca.SX.sym("u", self.m)
        self.x = ca.vertcat(self.q, self.dq)
        self._outputs: dict[str | None, ca.Function] = {}
        self._systems: dict[str | None, HybridSystem] = {}

    # -- extended coordinates ----------------------------------------------------------------
    def _world_axes(self) -> list[int]:
        """World axes (0 = x, 1 = y, 2 = z) moved by the base's prismatic coordinates."""
        return [int(np.argmax(BASES[self.desc.base][k][2])) for k in self._pos_axes]

    def _contact_local(self, qe: ca.SX, name: str) -> ca.SX:
        c = self.desc.contact(name)
        return self.tree.point(qe, c.link, c.point)

    @cached_property
    def _stance(self) -> dict[str, ca.SX]:
        q, dq = self.q, self.dq
        qe0 = ca.vertcat(ca.SX.zeros(self.npos), q)
        rho = self._contact_local(qe0, "stance_foot")[self._world_axes()]
        qe = ca.vertcat(-rho, q)
        T = ca.jacobian(qe, q)
        dqe = ca.mtimes(T, dq)
        c = ca.densify(ca.mtimes(ca.jacobian(dqe, q), dq))
        ae = ca.SX.sym("ae", self.tree.ne)
        tau = self.tree.rnea(qe, dqe, ae)
        Me = ca.jacobian(tau, ae)
        bias_e = ca.substitute(tau, ae, ca.SX.zeros(self.tree.ne))
        M = ca.mtimes([T.T, Me, T])
        bias = ca.mtimes(T.T, ca.substitute(tau, ae, c))
        S = np.zeros((self.tree.ne, self.m))
        for k, name in enumerate(self.desc.actuated):
            S[self.tree.names.index(name), k] = 1.0
        B = ca.mtimes(T.T, ca.SX(S))
        qdd = ca.SX.sym("qdd", self.nq)
        tau_qdd = ca.substitute(tau, ae, ca.mtimes(T, qdd) + c)
        tau_reduced = ca.mtimes(T.T, tau_qdd)
        return {
            # The base-position rows of τ_e are the stance-foot reaction force (J_st = [I, ·]).
            "grf": tau_qdd[: self.npos],
            "qe": qe,
            "T": T,
            "dqe": dqe,
            "Me": Me,
            "bias_e": bias_e,
            "M": M,
            "bias": bias,
            "B": B,
            "qdd": qdd,
            "tau": tau_reduced,
        }

    @property
    def world_axes(self) -> tuple[str, ...]:
        """Names of the world axes of contact forces and impulses (x, y, z or x, z)."""
        return tuple("xyz"[a] for a in self._world_axes())

    @cached_property
    def contact_axes(self) -> tuple[int, list[int]]:
        """(the vertical component, the tangential ones) of a contact force or impulse in
        :attr:`world_axes`."""
        axes = list(self.world_axes)
        iz = axes.index("z")
        return iz, [k for k in range(len(axes)) if k != iz]

    def contact_split(self, force: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(normal component, tangential magnitude) of contact forces whose last axis is
        :attr:`world_axes` (one force, or a k × axes array of them)."""
        iz, tangential = self.contact_axes
        force = np.asarray(force, dtype=float)
        return force[..., iz], np.linalg.norm(force[..., tangential], axis=-1)

    @cached_property
    def trajectory_functions(self) -> dict[str, ca.Function]:
        """Symbolic pieces for trajectory optimization (stance foot at the origin):

        ``inverse_dynamics(q, dq, qdd)`` → (M q̈ + bias, stance-foot reaction force);
        ``swing_foot(q, dq)`` → (position, velocity); ``kkt(x)`` → (K, r) of the impact,
        whose solution z = (q̇_e⁺, Λ) gives x⁺ = E_q q + E_z z.
        """
        st = self._stance
        swing = self._contact_local(st["qe"], "swing_foot")
        return {
            "inverse_dynamics": ca.Function(
                "inverse_dynamics", [self.q, self.dq, st["qdd"]], [st["tau"], st["grf"]]
            ),
            "swing_foot": ca.Function(
                "swing_foot", [self.q, self.dq], [swing, ca.jtimes(swing, self.q, self.dq)]
            ),
            "kkt": self.functions["kkt"],
        }

    @property
    def impact_maps(self) -> tuple[np.ndarray, np.ndarray]:
        """(E_q, E_z) with x⁺ = E_q q + E_z z, z = (q̇_e⁺, Λ)."""
        return self._impact["Eq"], self._impact["Ez"]

    @cached_property
    def _relabel_matrix(self) -> np.ndarray:
        P = np.zeros((self.nq, self.nq))
        for i, name in enumerate(self.coordinates):
            sign, src = self.desc.relabel[name]
            P[i, self.coordinates.index(src)] = sign
        return P

    @cached_property
    def _impact(self) -> _Impact:
        st = self._stance
        qe_sym = ca.SX.sym("qe", self.tree.ne)
        J_sym = ca.jacobian(self._contact_local(qe_sym, "swing_foot")[self._world_axes()], qe_sym)
        J = ca.substitute(J_sym, qe_sym, st["qe"])
        k = J.size1()
        kkt = ca.blockcat([[st["Me"], -J.T], [J, ca.SX.zeros(k, k)]])
        rhs = ca.vertcat(ca.mtimes(st["Me"], st["dqe"]), ca.SX.zeros(k))
        sol = ca.solve(kkt, rhs)
        # x⁺ = E_q q + E_z z with z = (q̇_e⁺, Λ): relabel positions and joint-space velocities.
        P = self._relabel_matrix
        Eq = np.vstack((P, np.zeros((self.nq, self.nq))))
        Ez = np.zeros((self.n, self.tree.ne + k))
        Ez[self.nq :, self.npos : self.tree.ne] = P
        x_plus = ca.mtimes(ca.SX(Eq), self.q) + ca.mtimes(ca.SX(Ez), sol)
        return {
            "x_plus": x_plus,
            "impulse": sol[self.tree.ne :],
            "kkt": kkt,
            "rhs": rhs,
            "Eq": Eq,
            "Ez": Ez,
        }

    # -- functions of the state ---------------------------------------------------------------
    def _function(
        self, name: str, expr: ca.SX, inputs: tuple[str, ...] = ("q", "dq")
    ) -> ca.Function:
        args = [getattr(self, a) for a in inputs]
        return ca.Function(name, args, [expr], list(inputs), [name])

    @cached_property
    def functions(self) -> dict[str, ca.Function]:
        st, im = self._stance, self._impact
        q, dq = self.q, self.dq
        qe, dqe = st["qe"], st["dqe"]
        kin, pot = self.tree.energy(qe, dqe)
        swing = self._contact_local(qe, "swing_foot")
        return {
            "M": self._function("M", st["M"], ("q",)),
            "bias": self._function("bias", st["bias"]),
            "B": self._function("B", st["B"], ("q",)),
            "qe": self._function("qe", qe, ("q",)),
            "dqe": self._function("dqe", dqe),
            "kkt": ca.Function("kkt", [self.x], [im["kkt"], im["rhs"]], ["x"], ["K", "r"]),
            "energy": self._function("energy", kin + pot),
            "swing_foot": self._function("swing_foot", swing, ("q",)),
            "swing_foot_velocity": self._function("swing_foot_velocity", ca.jtimes(swing, q, dq)),
        }

    @cached_property
    def skeleton(self) -> tuple[ca.Function, tuple[tuple[int, int], ...], tuple[str, ...]]:
        """A stick figure for drawing: (points(q) → 3×P world positions with the stance foot
        at the origin, segments as index pairs, point names). Points: the base origin, the
        base link's centre of mass doubled (the torso's top), every joint origin and every
        contact point; segments join each joint to its parent body's joint (or the base) and
        each contact to its link's joint."""
        R, o = self.tree.poses(self._stance["qe"])
        base = self.tree.nbase - 1
        top = o[base] + ca.mtimes(R[base], ca.SX(2 * self.desc.link(self.desc.base_link).com))
        names, points, segments = ["base", "top"], [o[base], top], [(0, 1)]
        at = {base: 0}  # tree body index → point index of the joint that moves it
        for i, joint in enumerate(self.tree.joints[self.tree.nbase :], start=self.tree.nbase):
            at[i] = len(points)
            names.append(joint.name)
            points.append(o[i])
            segments.append((at[joint.parent], at[i]))
        for c in self.desc.contacts:
            names.append(c.name)
            points.append(self._contact_local(self._stance["qe"], c.name))
            segments.append((at[self.tree.body_index[c.link]], len(points) - 1))
        fn = ca.Function("skeleton", [self.q], [ca.horzcat(*points)], ["q"], ["points"])
        return fn, tuple(segments), tuple(names)

    @property
    def mirrored(self) -> bool:
        """Whether relabelling mirrors the world about the sagittal plane (3D walkers): the
        states of every other step are then in the mirrored frame y → −y."""
        return not self.planar and any(
            sign < 0 for name, (sign, _) in self.desc.relabel.items()
            if name in self.desc.base_coordinates
        )  # fmt: skip

    def mass_matrix(self, q: np.ndarray) -> np.ndarray:
        """M(q) of the stance dynamics M(q) q̈ + bias(q, q̇) = B u (nq×nq)."""
        return np.array(self.functions["M"](q))

    def bias(self, q: np.ndarray, dq: np.ndarray) -> np.ndarray:
        """bias(q, q̇): Coriolis, centrifugal and gravity terms of the stance dynamics."""
        return np.array(self.functions["bias"](q, dq)).ravel()

    def input_matrix(self, q: np.ndarray) -> np.ndarray:
        """B (nq×m): the actuated-joint selector."""
        return np.array(self.functions["B"](q))

    def _impact_solution(self, x_minus: np.ndarray) -> np.ndarray:
        """z = (q̇_e⁺, Λ) from the impact's KKT system, by LAPACK (the symbolic solve in Δ
        is exact in exact arithmetic but loses digits on ill-conditioned models)."""
        K, r = (np.array(v) for v in self.functions["kkt"](np.asarray(x_minus, float)))
        return np.linalg.solve(K, r.ravel())

    def impact(self, x_minus: np.ndarray) -> np.ndarray:
        """Δ(x⁻): impact of the swing foot, then relabelling."""
        im = self._impact
        z = self._impact_solution(x_minus)
        return im["Eq"] @ np.asarray(x_minus, float)[: self.nq] + im["Ez"] @ z

    def impact_impulse(self, x_minus: np.ndarray) -> np.ndarray:
        """Ground-reaction impulse Λ on the swing foot at the impact (world frame)."""
        return self._impact_solution(x_minus)[self.tree.ne :]

    def energy(self, x: np.ndarray) -> float:
        q, dq = np.split(np.asarray(x, float), 2)
        return float(self.functions["energy"](q, dq))

    def extended_state(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(q_e, q̇_e) with the stance foot at the origin."""
        q, dq = np.split(np.asarray(x, float), 2)
        return (
            np.array(self.functions["qe"](q)).ravel(),
            np.array(self.functions["dqe"](q, dq)).ravel(),
        )

    @property
    def sensor_sets(self) -> tuple[str, ...]:
        return tuple(self.desc.sensors)

    def output_expression(self, sensors: str | None = None) -> ca.SX:
        if not self.desc.sensors:
            return ca.SX(0, 1)
        name = sensors or next(iter(self.desc.sensors))
        if name not in self.desc.sensors:
            raise DescriptionError(
                f"{self.desc.path}: sensors: no sensor set {name!r} "
                f"(sets: {', '.join(self.desc.sensors)})"
            )
        qe = self._stance["qe"]
        angles = {}
        for link in self.desc.sensor_links(name):
            angles[link] = euler_zxy(self.tree.rotation(qe, link))
        parts = []
        for channel in self.desc.sensors[name]:
            link, _, angle = channel.partition(".")
            parts.append(angles[link][ANGLES.index(angle)])
        return ca.vertcat(*parts)

    def with_sensor_set(self, name: str, channels: tuple[str, ...] | list[str]) -> Robot:
        """This robot with sensor set ``name`` of ``channels`` ("LINK.ANGLE") added or
        replaced; the symbolic model and the other sets' systems are shared, so only the
        new outputs are built."""
        other = copy.copy(self)
        other.desc = self.desc.with_sensors(name, channels)
        other._outputs = {k: v for k, v in self._outputs.items() if k != name}
        other._systems = {k: v for k, v in self._systems.items() if k != name}
        return other

    def output(self, x: np.ndarray, sensors: str | None = None) -> np.ndarray:
        """y = h(x): IMU angles of the sensor set (default: the first in the file)."""
        fn = self._outputs.get(sensors)
        if fn is None:
            fn = self._outputs[sensors] = ca.Function(
                "h", [self.x], [self.output_expression(sensors)]
            )
        return np.array(fn(x)).ravel()

    def to_urdf(self) -> str:
        from .urdf import to_urdf

        return to_urdf(self.desc)

    def hybrid_system(self, sensors: str | None = None) -> HybridSystem:
        """Σ of paper eq. (1) for this robot: stance flow, impact reset, swing-foot guard.

        Built once per sensor set (the same object each call, so closed loops built on it
        share its compiled code).

        f and g solve M q̈ = B u − bias symbolically (exact, for AD by later layers); the
        attached :class:`~hybridstab.hybrid.mechanics.Mechanics` lets the simulator and the
        Poincaré code evaluate the same flow and reset, and their Jacobians, by compiled
        inverse dynamics and LAPACK solves (compiling the symbolic f with its Jacobian took
        230 s for a 9-DOF biped; the mechanical pieces compile in seconds).
        """
        if sensors not in self._systems:
            self._systems[sensors] = self._hybrid_system(sensors)
        return self._systems[sensors]

    def _hybrid_system(self, sensors: str | None) -> HybridSystem:
        st = self._stance
        M, bias, B = st["M"], st["bias"], st["B"]
        f = ca.vertcat(self.dq, ca.solve(M, -bias))
        g = ca.vertcat(ca.SX.zeros(self.nq, self.m), ca.solve(M, B))
        swing = self._contact_local(st["qe"], "swing_foot")
        v_swing = ca.jtimes(swing, self.q, self.dq)
        yaw = 0 if self.planar else self.q[self.coordinates.index("torso_yaw")]
        ahead = ca.cos(yaw) * swing[0] + ca.sin(yaw) * swing[1]
        base_z = st["qe"][self._world_axes().index(2)]
        standing = float(ca.Function("z0", [self.q], [base_z])(np.zeros(self.nq)))
        im = self._impact
        mechanics = Mechanics(
            tau=ca.Function("tau", [self.q, self.dq, st["qdd"]], [st["tau"]]),
            B=ca.Function("B", [self.q], [ca.densify(B)]),
            K=ca.Function("K", [self.q], [ca.densify(im["kkt"])]),
            r=ca.Function("r", [self.q, self.dq], [ca.densify(im["rhs"])]),
            Eq=im["Eq"],
            Ez=im["Ez"],
        )
        return HybridSystem.from_expressions(
            self.x,
            mechanics=mechanics,
            f=f,
            g=g,
            h=self.output_expression(sensors),
            Delta=self._impact["x_plus"],
            s=swing[2],
            sigma=ca.fmax(-ahead, v_swing[2]),
            fall=0.4 * standing - base_z,
            state_names=tuple(self.coordinates) + tuple(f"d{c}" for c in self.coordinates),
            name=self.desc.name,
            max_step_time=3.0,
        )
