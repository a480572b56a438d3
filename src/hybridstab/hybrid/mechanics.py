"""Structure of a mechanical hybrid system, for fast exact numerics.

For x = (q, q̇) with M(q) q̈ + bias(q, q̇) = B(q) u, forming f = (q̇, M⁻¹(Bu − bias)) symbolically
and differentiating it makes expressions that take minutes to compile for 9 DOF. The
structure below keeps the pieces separate, so the numeric layer solves the linear systems
with LAPACK and gets the exact Jacobians by implicit differentiation:

* flow: with τ(q, q̇, q̈) = M q̈ + bias (inverse dynamics), M = ∂τ/∂q̈ and
  ∂q̈/∂x = M⁻¹ (∂(B u)/∂x − ∂τ/∂x) with u = Γ(x), all at the current q̈;
* reset: the post-impact state is x⁺ = E_q q + E_z z, where z solves K(q) z = r(q, q̇)
  (e.g. the impact's KKT system for velocities and impulse), so
  ∂z/∂x = K⁻¹ (∂r/∂x − ∂(K z)/∂x) at fixed z;
* input–output linearization of outputs y(q) (relative degree 2, paper eq. 6): q̈ and u
  solve one linear system, [M, −B; ∂y/∂q, 0] (q̈, u) = (−bias, −(∂(ẏ)/∂q) q̇ − k1 ẏ − k0 y),
  so ÿ + k1 ẏ + k0 y = 0, and the same implicit differentiation gives ∂(q̈, u)/∂x;
* phase constraints z = H (q − q_d(θ)), θ = c·q (paper eq. 31, :class:`PhaseConstraints`):
  the same linear system, assembled numerically from the robot's compiled M, bias, B and
  the reference's jet (q_d, q_d′, q_d″, q_d‴)(θ), so the compiled code depends on the robot
  only: one library serves every gait, every H and every observer.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property
from typing import Protocol, runtime_checkable

import casadi as ca
import numpy as np

from .errors import HybridSystemError


class PhaseReference(Protocol):
    """q_d(θ) for all coordinates (e.g. ``gait.PiecewisePolynomial``)."""

    def jet(self, theta: float, order: int = 3) -> np.ndarray:
        """(q_d, q_d′, …, q_d⁽ᵒʳᵈᵉʳ⁾) at θ, shape (order + 1, nq)."""
        ...

    def symbolic(self, theta: ca.SX) -> ca.SX:
        """q_d(θ) as an expression (for the symbolic f)."""
        ...


@runtime_checkable
class PiecewiseReference(PhaseReference, Protocol):
    """A q_d(θ) of polynomial pieces between knots (``gait.PiecewisePolynomial``): what
    integrating stretch by stretch, and the compiled fixed-step walk, need of it."""

    knots: np.ndarray
    coefficients: np.ndarray  # (pieces, degree + 1, nq) in powers of θ − knots[k]

    def between(self, lo: float, hi: float) -> PiecewiseReference:
        """The pieces overlapping (lo, hi), extrapolated beyond them."""
        ...


@dataclass(frozen=True, eq=False)
class PhaseConstraints:
    """Virtual constraints z = H (q − q_d(θ)) with θ = c·q (paper eq. 31), enforced by
    input–output linearization z̈ + k1 ż + k0 z = 0 (paper eq. 6, relative degree 2).

    With ν(x, q̈) = (q̈ − q_d′ θ̈ − q_d″ θ̇²) + k1 (q̇ − q_d′ θ̇) + k0 (q − q_d) (the
    full-coordinate error dynamics), the feedback solves H ν = 0 together with the
    dynamics: ν is affine in q̈ with ∂ν/∂q̈ = N = I − q_d′ cᵀ, and the decoupling matrix
    is H N M⁻¹ B. ν = 0 along the reference, whatever H.
    """

    c: np.ndarray
    H: np.ndarray
    reference: PhaseReference
    k0: float
    k1: float

    def __post_init__(self) -> None:
        c = np.asarray(self.c, dtype=float)
        H = np.atleast_2d(np.asarray(self.H, dtype=float))
        if c.ndim != 1 or H.shape[1] != c.size:
            raise HybridSystemError(
                f"phase constraints: expected c of shape (nq,) and H of shape (m, nq), "
                f"got {c.shape} and {H.shape}"
            )
        if not (np.all(np.isfinite(c)) and np.all(np.isfinite(H))):
            raise HybridSystemError("phase constraints: c and H must be finite")
        object.__setattr__(self, "c", c)
        object.__setattr__(self, "H", H)

    @property
    def gains(self) -> np.ndarray:
        return np.array([self.k0, self.k1])

    def outputs(self, q: ca.SX) -> ca.SX:
        """z(q) = H (q − q_d(c·q)) as an expression."""
        return ca.mtimes(ca.DM(self.H), q - self.reference.symbolic(ca.dot(ca.DM(self.c), q)))


def phase_error_value(q, dq, qdd, jet, c, gains):
    """ν(x, q̈) of :class:`PhaseConstraints`, with the jet (rows q_d, q_d′, q_d″ at θ = c·q,
    more rows ignored) as data."""
    rate, accel = ca.dot(c, dq), ca.dot(c, qdd)
    psi = [jet[j, :].T for j in range(3)]
    return (
        qdd
        - psi[1] * accel
        - psi[2] * rate**2
        + gains[1] * (dq - psi[1] * rate)
        + gains[0] * (q - psi[0])
    )


def phase_error(q, dq, qdd, jet, c, gains):
    """ν(x, q̈) of :class:`PhaseConstraints` with the jet (4×nq: q_d … q_d‴ at θ = c·q) as
    data, and its total ∂ν/∂x at fixed q̈ (the jet moves with θ: ∂q_d⁽ʲ⁾/∂q = q_d⁽ʲ⁺¹⁾ cᵀ)."""
    nu = phase_error_value(q, dq, qdd, jet, c, gains)
    psi = [jet[j, :].T for j in range(4)]
    x = ca.vertcat(q, dq)
    dtheta = ca.vertcat(c, ca.SX.zeros(c.size1())).T
    nu_x = ca.jacobian(nu, x)
    for j in range(3):
        nu_x += ca.mtimes(ca.jacobian(nu, psi[j]), ca.mtimes(psi[j + 1], dtheta))
    return nu, nu_x


def window_jet(theta, knots, coefficients, nq: int, order: int = 2):
    """(q_d, q_d′, …, q_d⁽ᵒʳᵈᵉʳ⁾)(θ) as an SX expression ((order + 1)×nq) of a piecewise
    polynomial whose numbers are symbols: ``knots`` (W + 1) and ``coefficients``
    ((d + 1)·nq × W; column k is the piece on [knots[k], knots[k + 1]] in powers of
    θ − knots[k], its entry i·nq + j the power i of coordinate j). The end pieces
    extrapolate, as ``gait.PiecewisePolynomial``'s do. SX has no branches, so every piece is
    evaluated: W is meant to be a window of the pieces near θ."""
    degree = coefficients.size1() // nq - 1
    value = None
    for k in reversed(range(knots.numel() - 1)):
        d = theta - knots[k]
        C = ca.reshape(coefficients[:, k], nq, degree + 1).T
        rows = []
        for j in range(order + 1):
            row = ca.SX.zeros(1, nq)
            for i in range(degree, j - 1, -1):
                row = row * d + math.perm(i, j) * C[i, :]
            rows.append(row)
        piece = ca.vertcat(*rows)
        value = piece if value is None else ca.if_else(theta < knots[k + 1], piece, value)
    return value


@dataclass(frozen=True, eq=False)
class Mechanics:
    """τ(q, q̇, q̈), B(q), the linear impact K(q) z = r(q, q̇), x⁺ = E_q q + E_z z, and Γ."""

    tau: ca.Function
    B: ca.Function
    K: ca.Function
    r: ca.Function
    Eq: np.ndarray
    Ez: np.ndarray
    feedback: ca.Function | None = None
    outputs: ca.Function | None = None
    gains: tuple[float, float] = (0.0, 0.0)
    constraints: PhaseConstraints | None = None

    def __post_init__(self) -> None:
        nq = self.tau.size_in(0)[0]
        nz = self.K.size_out(0)[0]
        m = self.B.size_out(0)[1]
        checks = [
            ("tau", [tuple(self.tau.size_in(i)) for i in range(3)], [(nq, 1)] * 3),
            ("tau", [tuple(self.tau.size_out(0))], [(nq, 1)]),
            ("B", [tuple(self.B.size_in(0)), tuple(self.B.size_out(0))], [(nq, 1), (nq, m)]),
            ("K", [tuple(self.K.size_in(0)), tuple(self.K.size_out(0))], [(nq, 1), (nz, nz)]),
            ("r", [tuple(self.r.size_out(0))], [(nz, 1)]),
            ("Eq", [np.shape(self.Eq)], [(2 * nq, nq)]),
            ("Ez", [np.shape(self.Ez)], [(2 * nq, nz)]),
        ]
        if self.feedback is not None:
            checks.append(("feedback", [tuple(self.feedback.size_out(0))], [(m, 1)]))
        if self.outputs is not None:
            checks.append(("outputs", [tuple(self.outputs.size_out(0))], [(m, 1)]))
        if sum(v is not None for v in (self.feedback, self.outputs, self.constraints)) > 1:
            raise HybridSystemError(
                "mechanics: give at most one of feedback, outputs and constraints"
            )
        if self.constraints is not None:
            checks.append(("constraints.H", [self.constraints.H.shape], [(m, nq)]))
        for name, got, expected in checks:
            if got != expected:
                raise HybridSystemError(f"mechanics.{name}: expected shapes {expected}, got {got}")

    @cached_property
    def nq(self) -> int:
        return int(self.tau.size_in(0)[0])

    def with_feedback(self, feedback: ca.Function) -> Mechanics:
        return Mechanics(self.tau, self.B, self.K, self.r, self.Eq, self.Ez, feedback)

    def with_outputs(self, outputs: ca.Function, k0: float, k1: float) -> Mechanics:
        """Input–output linearization of y = outputs(q) with ÿ + k1 ẏ + k0 y = 0."""
        return Mechanics(
            self.tau, self.B, self.K, self.r, self.Eq, self.Ez, outputs=outputs, gains=(k0, k1)
        )

    def with_constraints(self, constraints: PhaseConstraints) -> Mechanics:
        """Input–output linearization of phase constraints (numeric, see the module doc)."""
        return Mechanics(
            self.tau, self.B, self.K, self.r, self.Eq, self.Ez, constraints=constraints
        )

    @property
    def open_loop(self) -> Mechanics:
        """The same mechanics without any feedback."""
        return Mechanics(self.tau, self.B, self.K, self.r, self.Eq, self.Ez)

    def io_linearization(self, q, dq, qdd, u):
        """(A, b, residual b − A (q̈, u)) of the input–output linearizing loop."""
        if self.outputs is None:
            raise HybridSystemError("mechanics: input–output linearization needs outputs")
        nq = self.nq
        m = self.B.size_out(0)[1]
        tau = self.tau(q, dq, qdd)
        bias = ca.substitute(tau, qdd, ca.SX.zeros(nq))
        y = self.outputs(q)
        Jy = ca.jacobian(y, q)
        ydot = ca.mtimes(Jy, dq)
        drift = ca.mtimes(ca.jacobian(ydot, q), dq)
        k0, k1 = self.gains
        M = ca.jacobian(tau, qdd)
        A = ca.blockcat([[M, -self.B(q)], [Jy, ca.SX.zeros(m, m)]])
        b = ca.vertcat(-bias, -drift - k1 * ydot - k0 * y)
        residual = ca.vertcat(
            ca.mtimes(self.B(q), u) - tau, -drift - k1 * ydot - k0 * y - ca.mtimes(Jy, qdd)
        )
        return A, b, residual

    def dynamics(self, q, dq):
        """(M, bias, B) of M(q) q̈ + bias(q, q̇) = B(q) u as expressions of q and q̇."""
        qdd = ca.SX.sym("qdd", self.nq)
        tau = self.tau(q, dq, qdd)
        return ca.jacobian(tau, qdd), ca.substitute(tau, qdd, ca.SX.zeros(self.nq)), self.B(q)

    def constrained_system(self, q, dq, jet, H, c, gains):
        """(A, b) of the phase-constrained flow: A (q̈, u) = b with A = [M, −B; H N, 0] and
        b = (−bias, −H ν(x, 0)) (see :class:`PhaseConstraints`), the jet and the
        constraints' numbers as given (symbols or data)."""
        nq = self.nq
        m = self.B.size_out(0)[1]
        M, bias, B = self.dynamics(q, dq)
        qdd = ca.SX.sym("qdd", nq)
        nu = phase_error_value(q, dq, qdd, jet, c, gains)
        N = ca.jacobian(nu, qdd)
        A = ca.blockcat([[M, -B], [ca.mtimes(H, N), ca.SX.zeros(m, m)]])
        b = ca.vertcat(-bias, -ca.mtimes(H, ca.substitute(nu, qdd, ca.SX.zeros(nq))))
        return A, b

    def functions(self) -> list[ca.Function]:
        """The SX functions the numeric layer compiles (names prefixed ``hs_``).

        ``hs_flow(x)`` → (M, bias, B u) with u = Γ(x) (zero without feedback);
        ``hs_flow_x(x, q̈)`` → ∂(τ − B u)/∂x at fixed q̈, so ∂q̈/∂x = −M⁻¹ hs_flow_x;
        with outputs instead: ``hs_vc(x)`` → (A, b), ``hs_vc_x(x, w)`` → ∂(b − A w)/∂x;
        with constraints: ``hs_pc(x, jet, H, c, k)`` → (A, b) of [M, −B; H N, 0] (q̈, u) =
        (−bias, −H ν(x, 0)), ``hs_pc_x(x, w, jet, H, c, k)`` → (∂(τ − B u)/∂x at fixed
        (q̈, u), total ∂ν/∂x at fixed q̈) — the constraints' numbers are inputs;
        always (for observers and open-loop inputs): ``hs_dyn(x)`` → (M, bias, B) and
        ``hs_dyn_x(x, q̈, u)`` → ∂(τ − B u)/∂x at fixed (q̈, u);
        ``hs_K(q, q̇)`` → (K, r); ``hs_K_x(q, q̇, z)`` → ∂(r − K z)/∂x at fixed z.
        """
        nq = self.nq
        q, dq, qdd = (ca.SX.sym(s, nq) for s in ("q", "dq", "qdd"))
        x = ca.vertcat(q, dq)
        z = ca.SX.sym("z", self.K.size_out(0)[0])
        tau = self.tau(q, dq, qdd)
        Bu = ca.SX.zeros(nq) if self.feedback is None else ca.mtimes(self.B(q), self.feedback(x))
        bias = ca.substitute(tau, qdd, ca.SX.zeros(nq))
        r = self.r(q, dq)
        if self.outputs is not None:
            u = ca.SX.sym("u", self.B.size_out(0)[1])
            A, b, residual = self.io_linearization(q, dq, qdd, u)
            flow = [
                ca.Function("hs_vc", [x], [A, b]),
                ca.Function("hs_vc_x", [x, ca.vertcat(qdd, u)], [ca.jacobian(residual, x)]),
            ]
        elif self.constraints is None:
            flow = [
                ca.Function("hs_flow", [x], [ca.jacobian(tau, qdd), bias, Bu]),
                ca.Function("hs_flow_x", [x, qdd], [ca.jacobian(tau - Bu, x)]),
            ]
        else:
            m = self.B.size_out(0)[1]
            u = ca.SX.sym("u", m)
            jet, H, c, k = (
                ca.SX.sym("jet", 4, nq),
                ca.SX.sym("H", m, nq),
                ca.SX.sym("c", nq),
                ca.SX.sym("k", 2),
            )
            nu_x = phase_error(q, dq, qdd, jet, c, k)[1]
            A, b = self.constrained_system(q, dq, jet, H, c, k)
            dyn_x = ca.jacobian(tau - ca.mtimes(self.B(q), u), x)
            flow = [
                ca.Function("hs_pc", [x, jet, H, c, k], [A, b]),
                ca.Function("hs_pc_x", [x, ca.vertcat(qdd, u), jet, H, c, k], [dyn_x, nu_x]),
            ]
        u = ca.SX.sym("u", self.B.size_out(0)[1])
        Bq = self.B(q)
        return [
            *flow,
            ca.Function("hs_dyn", [x], [ca.jacobian(tau, qdd), bias, Bq]),
            ca.Function("hs_dyn_x", [x, qdd, u], [ca.jacobian(tau - ca.mtimes(Bq, u), x)]),
            ca.Function("hs_K", [q, dq], [self.K(q), r]),
            ca.Function("hs_K_x", [q, dq, z], [ca.jacobian(r - ca.mtimes(self.K(q), z), x)]),
        ]
