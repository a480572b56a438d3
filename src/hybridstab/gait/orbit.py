"""From an optimized step to the exact periodic orbit of a virtual-constraint controller.

The phasing variable is θ(q) = c·q (see :func:`phase_coefficients`), strictly
increasing over the optimized step. The actuated joints are asked to follow the optimized
motion as functions of θ: y = q_a − q_{a,d}(θ), with q_{a,d} the C² piecewise quintic that
matches, at every collocation node and midpoint, the optimizer's positions and its first and
second θ-derivatives (from its velocities and accelerations). The controller is the
input–output linearizing feedback of paper eq. (6), ÿ + k1 ẏ + k0 y = 0. Newton shooting then
finds the exact fixed point of the closed loop, next to the optimizer's, and every gait
figure is computed on it.

Why matching accelerations matters: on the collocation points the closed-loop vector field
then equals the optimizer's (y = ẏ = 0 and q̈_a is the optimizer's, so the torques are too).
A cubic spline through the positions alone was off by up to 175 rad/s² there, and on the
humanoid (unstable zero dynamics) that moved the exact orbit 4–6% off the target speed; with
the quintic it is within 0.4%. Why not a low-degree Bezier polynomial: the optimizer's motion
is not one, and a degree-6 least-squares fit (0.01 rad error on RABBIT) moved the closed-loop
orbit so far that Newton shooting from the optimum diverged.
"""

from __future__ import annotations

import bisect
import dataclasses
import itertools
from dataclasses import dataclass
from functools import cached_property
from math import factorial

import casadi as ca
import numpy as np
from scipy.integrate import OdeSolution, solve_ivp
from scipy.optimize import brentq

from ..hybrid import (
    Breaks,
    HybridSystem,
    PeriodicOrbit,
    PhaseConstraints,
    find_periodic_orbit,
    numeric,
    simulate,
)
from ..models.robot import Robot
from .collocation import CollocationResult


def phase_coefficients(robot: Robot) -> np.ndarray:
    """c with θ(q) = c·q: the sagittal angle of the virtual stance leg (hip to foot),
    torso pitch + stance hip pitch + half the stance knee. It grows as the body passes over
    the stance foot (positive pitch swings a foot backwards)."""
    c = np.zeros(robot.nq)
    names = robot.coordinates
    c[names.index("torso_pitch")] = 1.0
    c[names.index("stance_hip_pitch")] = 1.0
    c[names.index("stance_knee")] = 0.5
    return c


def falling(k: int, j: int) -> int:
    """k!/(k − j)!: the factor of the j-th derivative of s^k (0 for j > k)."""
    return factorial(k) // factorial(k - j) if j <= k else 0


@dataclass(frozen=True)
class PiecewisePolynomial:
    """q(θ) on knots θ_0 < … < θ_K; coefficients (K, d + 1, n) in powers of (θ − θ_k).

    Outside [θ_0, θ_K] the end pieces extrapolate.
    """

    knots: np.ndarray
    coefficients: np.ndarray

    @classmethod
    def hermite(cls, theta: np.ndarray, *derivatives: np.ndarray) -> PiecewisePolynomial:
        """The piecewise polynomial of degree 2r + 1 that matches the values and the first r
        derivatives (``derivatives`` = (q, q', …, q⁽ʳ⁾), each (K + 1, n)) at every knot:
        C^r, e.g. the C² quintic for r = 2."""
        return cls.hermite_pieces(
            theta, [d[:-1] for d in derivatives], [d[1:] for d in derivatives]
        )

    @classmethod
    def hermite_pieces(
        cls, theta: np.ndarray, start: list[np.ndarray], end: list[np.ndarray]
    ) -> PiecewisePolynomial:
        """Like :meth:`hermite` with each piece's own end data (each (K, n)): ``start[j]``
        the j-th derivative at its left knot, ``end[j]`` at its right one — for data with
        one-sided derivatives at some knots.

        Each piece is solved in the scaled variable s = (θ − θ_k)/h ∈ [0, 1], so the small
        linear system is the same well-conditioned one for every piece.
        """
        theta = np.asarray(theta, dtype=float)
        r = len(start) - 1
        h = np.diff(theta)[:, None]
        # Scaled data (d/ds = h d/dθ); a_j = q⁽ʲ⁾(0) hʲ/j! for j ≤ r.
        low = [start[j] * h**j / factorial(j) for j in range(r + 1)]
        right = [end[j] * h**j for j in range(r + 1)]
        # Conditions at s = 1: Σ_k a_k k!/(k − j)! = right_j, unknowns a_{r+1..2r+1}.
        ks = range(r + 1, 2 * r + 2)
        M = np.array([[falling(k, j) for k in ks] for j in range(r + 1)], dtype=float)
        rhs = np.stack(
            [right[j] - sum(low[k] * falling(k, j) for k in range(j, r + 1)) for j in range(r + 1)]
        )  # (r + 1, K, n)
        high = np.linalg.solve(M, rhs.reshape(r + 1, -1)).reshape(rhs.shape)
        a = np.concatenate((np.stack(low), high))  # (2r + 2, K, n) in powers of s
        powers = np.arange(2 * r + 2)[:, None, None]
        coefficients = a / h[None] ** powers  # back to powers of (θ − θ_k)
        return cls(theta, np.transpose(coefficients, (1, 0, 2)))

    def jet(self, theta: float, order: int = 3) -> np.ndarray:
        """(q, q′, …, q⁽ᵒʳᵈᵉʳ⁾) at one θ, shape (order + 1, n): Σ_m (θ − θ_k)^m D_j[m] with
        D_j[m] = (m + j)!/m! a_{m+j} the piece's j-th derivative's coefficients, so one
        power and one product per call (a right-hand side along the orbit calls this every
        evaluation)."""
        k = min(max(bisect.bisect_right(self._knot_list, theta) - 1, 0), len(self.knots) - 2)
        derivatives = self._derivative_coefficients(order)
        return (theta - self._knot_list[k]) ** self._exponents @ derivatives[k]

    @cached_property
    def _knot_list(self) -> list[float]:
        return [float(v) for v in self.knots]

    @cached_property
    def _exponents(self) -> np.ndarray:
        return np.arange(self.coefficients.shape[1], dtype=float)

    def _derivative_coefficients(self, order: int) -> np.ndarray:
        """(K, order + 1, d + 1, n): [k, j, m] = (m + j)!/m! a_{k, m+j} (0 past the degree)."""
        tables = self.__dict__.setdefault("_jet_cache", {})
        if order not in tables:
            K, D, n = self.coefficients.shape
            out = np.zeros((K, order + 1, D, n))
            for j in range(order + 1):
                for m in range(D - j):
                    out[:, j, m] = falling(m + j, j) * self.coefficients[:, m + j]
            tables[order] = out
        return tables[order]

    def between(self, lo: float, hi: float) -> PiecewisePolynomial:
        """The pieces that overlap (lo, hi) (either may be ±inf), extrapolated beyond them:
        for integrating up to knots lo and hi, so that a stage a rounding error past one
        stays on the smooth piece instead of jumping to its neighbour."""
        if not lo < hi:
            raise ValueError(f"between: expected lo < hi, got {lo} and {hi}")
        knots = self.knots
        slack = 1e-9 * float(np.diff(knots).min())
        first = max(int(np.searchsorted(knots, lo + slack, side="right")) - 1, 0)
        last = int(np.searchsorted(knots, hi - slack, side="left"))
        last = min(max(last, first + 1), len(knots) - 1)
        return PiecewisePolynomial(knots[first : last + 1], self.coefficients[first:last])

    def select(self, columns: list[int]) -> PiecewisePolynomial:
        """The polynomial of some of the output columns."""
        return PiecewisePolynomial(self.knots, self.coefficients[:, :, columns])

    def derivative(self, order: int = 1) -> PiecewisePolynomial:
        c = self.coefficients
        for _ in range(order):
            powers = np.arange(1, c.shape[1])[None, :, None]
            c = c[:, 1:] * powers if c.shape[1] > 1 else np.zeros_like(c)
        return PiecewisePolynomial(self.knots, c)

    def symbolic(self, theta: ca.SX) -> ca.SX:
        """The polynomial as an SX expression."""
        value: ca.SX | ca.DM | None = None
        for k in reversed(range(len(self.knots) - 1)):
            d = theta - self.knots[k]
            piece = ca.DM(self.coefficients[k, -1])
            for coeff in self.coefficients[k, -2::-1]:
                piece = ca.DM(coeff) + d * piece
            value = piece if value is None else ca.if_else(theta < self.knots[k + 1], piece, value)
        if value is None:
            raise ValueError("PiecewisePolynomial.symbolic: no pieces (fewer than two knots)")
        return value if isinstance(value, ca.SX) else ca.SX(value)  # DM: one piece, degree 0

    def __call__(self, theta: np.ndarray) -> np.ndarray:
        theta = np.atleast_1d(theta)
        k = np.clip(np.searchsorted(self.knots, theta, side="right") - 1, 0, len(self.knots) - 2)
        d = (theta - self.knots[k])[:, None]
        c = self.coefficients[k]
        out = c[:, -1]
        for j in range(c.shape[1] - 2, -1, -1):
            out = c[:, j] + d * out
        return out


@dataclass(frozen=True)
class GaitController:
    """y = q_a − q_{a,d}(θ) with gains (k0, k1), and its closed-loop hybrid system."""

    c: np.ndarray
    desired: PiecewisePolynomial
    k0: float
    k1: float
    system: HybridSystem


def gait_controller(
    robot: Robot, step: CollocationResult, k0: float = 100.0, k1: float = 20.0
) -> GaitController:
    """The virtual-constraint controller that reproduces ``step`` (see module docstring)."""
    c = phase_coefficients(robot)
    act = [robot.coordinates.index(a) for a in robot.desc.actuated]
    desired = phase_polynomial(c, step.q, step.dq, step.ddq, "the optimized step")
    return build_controller(robot, c, desired.select(act), k0, k1)


def phase_polynomial(
    c: np.ndarray,
    q: np.ndarray,
    dq: np.ndarray,
    ddq: np.ndarray,
    what: str,
    jerk: tuple[np.ndarray, np.ndarray] | None = None,
) -> PiecewisePolynomial:
    """q(θ) through samples of (q, q̇, q̈) along a motion, θ = c·q: the C² quintic; or, with
    the jerk q⃛ from below and from above each sample (it may jump there), the septic.

    By the chain rule, with p = dq/dθ: q̇ = p θ̇, q̈ = p′ θ̇² + p θ̈ and
    q⃛ = p″ θ̇³ + 3 p′ θ̇ θ̈ + p θ⃛."""
    theta, rate, accel = q @ c, dq @ c, ddq @ c
    if not (np.all(np.diff(theta) > 0) and np.all(rate > 0)):
        raise ValueError(f"gait: θ = c·q is not strictly increasing over {what}")
    rate_, accel_ = rate[:, None], accel[:, None]
    d1 = dq / rate_
    d2 = (ddq - accel_ * d1) / rate_**2
    if jerk is None:
        return PiecewisePolynomial.hermite(theta, q, d1, d2)
    below, above = ((j - 3 * d2 * rate_ * accel_ - d1 * (j @ c)[:, None]) / rate_**3 for j in jerk)
    return PiecewisePolynomial.hermite_pieces(
        theta, [q[:-1], d1[:-1], d2[:-1], above[:-1]], [q[1:], d1[1:], d2[1:], below[1:]]
    )


def actuated_selector(robot: Robot) -> np.ndarray:
    """The m×nq matrix H0 with H0 q = the actuated coordinates."""
    act = [robot.coordinates.index(a) for a in robot.desc.actuated]
    H = np.zeros((len(act), robot.nq))
    H[np.arange(len(act)), act] = 1.0
    return H


def build_controller(
    robot: Robot, c: np.ndarray, desired: PiecewisePolynomial, k0: float, k1: float
) -> GaitController:
    """y = q_a − desired(c·q) under input–output linearization with gains (k0, k1): the
    phase constraints z = H (q − q_d(θ)) with H the actuated-coordinate selector and q_d
    the desired motion (zero in the unactuated rows, which H ignores)."""
    act = [robot.coordinates.index(a) for a in robot.desc.actuated]
    H = actuated_selector(robot)
    full = np.zeros(desired.coefficients.shape[:2] + (robot.nq,))
    full[:, :, act] = desired.coefficients
    constraints = PhaseConstraints(c, H, PiecewisePolynomial(desired.knots, full), k0, k1)
    loop = robot.hybrid_system().phase_constrained(constraints, name=f"{robot.desc.name}-vc")
    # The closed loop is smooth between the inner knots of q_{a,d}(θ), θ = c·q (the end
    # pieces extrapolate smoothly).
    breaks = Breaks(np.concatenate((c, np.zeros_like(c))), desired.knots[1:-1])
    return GaitController(c, desired, k0, k1, dataclasses.replace(loop, breaks=breaks))


@dataclass(frozen=True)
class ExactOrbit:
    """The closed loop's period-one orbit, densely sampled (t, x, u along one step; None
    where only the controller and the orbit are needed, as for :func:`orbit_profile`)."""

    controller: GaitController
    orbit: PeriodicOrbit
    t: np.ndarray | None = None
    x: np.ndarray | None = None
    u: np.ndarray | None = None


def exact_orbit(robot: Robot, step: CollocationResult, tol: float = 1e-11) -> ExactOrbit:
    """Newton shooting of the gait controller's closed loop from the optimizer's x(T)."""
    ctrl = gait_controller(robot, step)
    found = find_periodic_orbit(ctrl.system, step.x_minus, tol=tol)
    num = numeric(ctrl.system)
    phase = simulate(ctrl.system, found.x0, 1)[0]
    u = np.array([num.control(x) for x in phase.x])
    return ExactOrbit(ctrl, found, phase.t, phase.x, u)


@dataclass(frozen=True)
class DenseOrbit:
    """One step of an orbit: the solver's times ``t``, states ``y`` (n × len(t)) and the
    dense solution ``sol(t)``, as ``solve_ivp`` returns them."""

    t: np.ndarray
    y: np.ndarray
    sol: OdeSolution

    def when(self, c: np.ndarray, value: float) -> float:
        """The time at which θ = c·q (increasing along the orbit) equals ``value``; t[0] or
        t[-1] when ``value`` is within rounding of θ there."""
        nq = len(c)
        theta = self.y[:nq].T @ c
        if not theta[0] < value <= theta[-1]:
            raise ValueError(f"θ = {value} is outside the orbit's ({theta[0]}, {theta[-1]}]")

        def gap(t: float) -> float:
            return self.sol(t)[:nq] @ c - value

        k = int(np.searchsorted(theta, value))  # theta[k - 1] < value <= theta[k]
        # A value on a kink is a solver step's end, where dense_orbit's events cut; there
        # the dense output and the solver's state differ by rounding, either way (on RABBIT
        # θ was 1e-17 below the knot in y and 3e-18 above it in sol): bracket one step wider
        # on both sides.
        lo, hi = self.t[max(k - 2, 0)], self.t[min(k + 1, len(self.t) - 1)]
        gap_lo, gap_hi = gap(lo), gap(hi)
        if gap_lo > 0.0:  # value within rounding of θ(t[0])
            return float(lo)
        if gap_hi < 0.0:  # value within rounding of θ(t[-1])
            return float(hi)
        return brentq(gap, lo, hi, xtol=1e-15, rtol=1e-15)


@dataclass(frozen=True)
class _Rising:
    """``solve_ivp``'s terminal event: θ = weights · y rising through ``hi``."""

    weights: np.ndarray
    hi: float
    terminal: bool = True
    direction: int = 1

    def __call__(self, _t: float, y: np.ndarray) -> float:
        return self.weights @ y - self.hi


def dense_orbit(exact: ExactOrbit, tol: float = 1e-13) -> DenseOrbit:
    """One step of the exact orbit re-integrated with dense output (DOP853, rtol = atol =
    tol): stretch by stretch between the controller's kinks, each stretch of the loop
    extended smoothly past its ends (``NumericSystem.stretch``) and stopped where θ reaches
    the next kink, so no step straddles one (as in the simulator)."""
    num = numeric(exact.controller.system)
    breaks, T = num.breaks, exact.orbit.period
    t, x = 0.0, np.asarray(exact.orbit.x0, dtype=float)
    times, states, cuts, pieces = [np.zeros(1)], [x[:, None]], [0.0], []
    while t < T:
        system, event = num, None
        if breaks is not None and num.can_stretch:
            lo, hi = breaks.stretch(breaks.weights @ x)
            system = num.stretch(lo, hi)
            if np.isfinite(hi):
                event = _Rising(breaks.weights, hi)
        sol = solve_ivp(
            lambda _t, y, system=system: system.F(y), (t, T), x, method="DOP853",
            rtol=tol, atol=tol, dense_output=True, events=event,
        )  # fmt: skip
        if sol.status < 0:
            raise RuntimeError(f"dense orbit: {sol.message}")
        times.append(sol.t[1:])
        states.append(sol.y[:, 1:])
        cuts.extend(sol.sol.ts[1:])
        pieces.extend(sol.sol.interpolants)
        t, x = float(sol.t[-1]), sol.y[:, -1]
    return DenseOrbit(np.concatenate(times), np.hstack(states), OdeSolution(cuts, pieces))


def orbit_reference(exact: ExactOrbit, per_interval: int = 2) -> PiecewisePolynomial:
    """q_d(θ) for all coordinates along the exact orbit (paper eq. 2 with θ for time).

    A C² septic Hermite in θ through q and its first three θ-derivatives (from q̇, q̈ and
    the one-sided jerks ∂F/∂x F, see :func:`phase_polynomial`), so its first and second
    θ-derivatives are available (``.derivative(1)``, ``.derivative(2)``)
    for controllers built on the orbit. Its knots are the controller's knots (where the
    orbit's third θ-derivative jumps), each interval split into ``per_interval`` equal
    pieces, with the orbit located at each by root finding on its dense output. Knots as
    close as the simulator's steps would not do: on pieces of 1e-7 rad, rounding in the
    quintic's coefficients alone gave 4e-4 errors in d²q/dθ².
    """
    if per_interval < 1:
        raise ValueError(f"orbit_reference: per_interval: expected ≥ 1, got {per_interval}")
    num = numeric(exact.controller.system)
    c = exact.controller.c
    nq = len(c)
    sol = dense_orbit(exact)
    theta_t = sol.y[:nq].T @ c
    if not np.all(np.diff(theta_t) > 0):
        raise ValueError("gait: θ = c·q is not strictly increasing over the exact orbit")
    lo, hi = theta_t[0], theta_t[-1]
    knots = exact.controller.desired.knots
    # Controller knots next to the orbit's ends would make slivers of pieces, where rounding
    # in the coefficients dominates; a kink that close to an end costs nothing.
    gap = 1e-3 * (hi - lo) / len(knots)
    inner = knots[(knots > lo + gap) & (knots < hi - gap)]
    edges = np.concatenate(([lo], inner, [hi]))
    targets = np.concatenate(
        [np.linspace(a, b, per_interval, endpoint=False) for a, b in itertools.pairwise(edges)]
        + [[hi]]
    )
    times = np.empty(len(targets))
    times[0], times[-1] = sol.t[0], sol.t[-1]
    for i, target in enumerate(targets[1:-1], start=1):
        times[i] = sol.when(c, target)
    X = sol.sol(times).T
    F = np.array([num.F(x) for x in X])
    # d/dt q̈ = (∂F/∂x F)_q̈, with ∂F/∂x taken just before and just after each sample: on
    # the controller's knots it jumps.
    dt = 1e-9 * exact.orbit.period
    below, above = (
        np.array([(num.FJ(x + sign * dt * f)[1] @ f)[nq:] for x, f in zip(X, F, strict=True)])
        for sign in (-1, 1)
    )
    return phase_polynomial(c, X[:, :nq], X[:, nq:], F[:, nq:], "the exact orbit", (below, above))


def simpson(values: np.ndarray, T: float) -> float:
    """Composite Simpson rule of uniformly sampled values (odd count) over [0, T]."""
    n = len(values) - 1
    if n % 2:
        raise ValueError("simpson: expected an odd number of samples")
    w = np.where(np.arange(n + 1) % 2 == 1, 4.0, 2.0)
    w[0] = w[-1] = 1.0
    return float(T / n / 3 * (w @ values))


@dataclass(frozen=True)
class OrbitProfile:
    """One step of the exact orbit sampled at equal times: states, inputs, θ, the stance
    foot's normal force per body weight and its friction ratio |tangential| / normal."""

    t: np.ndarray
    x: np.ndarray
    u: np.ndarray
    theta: np.ndarray
    normal_per_weight: np.ndarray
    friction_ratio: np.ndarray


def orbit_profile(robot: Robot, exact: ExactOrbit, samples: int = 2001) -> OrbitProfile:
    """Sample the exact orbit (dense re-integration of one step at 1e-12)."""
    num = numeric(exact.controller.system)
    nq = robot.nq
    sol = dense_orbit(exact, tol=1e-12)
    t = np.linspace(0.0, exact.orbit.period, samples)
    X = sol.sol(t).T
    U = np.array([num.control(x) for x in X])
    fns = robot.trajectory_functions
    grf = np.array(
        [np.array(fns["inverse_dynamics"](x[:nq], x[nq:], num.F(x)[nq:])[1]).ravel() for x in X]
    )
    normal, tangential = robot.contact_split(grf)
    friction = tangential / np.maximum(normal, 1e-12)
    weight = robot.desc.total_mass * robot.desc.gravity
    return OrbitProfile(t, X, U, X[:, :nq] @ exact.controller.c, normal / weight, friction)


def orbit_figures(robot: Robot, exact: ExactOrbit, samples: int = 2001) -> dict[str, float]:
    """Gait figures computed on the exact orbit (dense re-integration of one step)."""
    orbit = exact.orbit
    T, nq = orbit.period, robot.nq
    profile = orbit_profile(robot, exact, samples)
    X, U = profile.x, profile.u
    act = [robot.coordinates.index(a) for a in robot.desc.actuated]
    power = U * X[:, nq:][:, act]
    mass, g = robot.desc.total_mass, robot.desc.gravity
    fns = robot.trajectory_functions
    swing_end = np.array(fns["swing_foot"](orbit.x_star[:nq], orbit.x_star[nq:])[0]).ravel()
    step_length = float(swing_end[0])
    impulse_normal, impulse_tangential = robot.contact_split(robot.impact_impulse(orbit.x_star))
    work = simpson(power.sum(axis=1), T)
    loss = robot.energy(orbit.x_star) - robot.energy(orbit.x0)
    theta_rate = X[:, nq:] @ exact.controller.c
    lift = np.array(fns["swing_foot"](orbit.x0[:nq], orbit.x0[nq:])[1]).ravel()[2]
    return {
        "period": T,
        "step_length": step_length,
        "speed": step_length / T,
        "cmt": simpson(np.abs(power).sum(axis=1), T) / (mass * g * step_length),
        "net_work": work,
        "impact_loss": loss,
        "energy_balance_error": abs(work - loss) / abs(loss),
        "fixed_point_residual": orbit.residual,
        "peak_torque": float(np.abs(U).max()),
        "min_normal_force_per_weight": float(profile.normal_per_weight.min()),
        "peak_normal_force_per_weight": float(profile.normal_per_weight.max()),
        "max_friction_ratio": float(profile.friction_ratio.max()),
        "impact_normal_impulse": float(impulse_normal),
        "impact_friction_ratio": float(impulse_tangential / max(impulse_normal, 1e-12)),
        "liftoff_velocity": float(lift),
        "min_theta_rate": float(theta_rate.min()),
    }
