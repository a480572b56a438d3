"""Poincaré map on the guard S, its Jacobian, and period-one orbits by Newton shooting.

With the section taken as S itself (paper §IV-B), P(x) = φ(T(Δ(x)), Δ(x)) maps a
pre-impact state to the next pre-impact state. Its Jacobian is (paper eq. 16)

    ∂P/∂x = Π Φ(T) D,

with D = ∂Δ/∂x at x, Φ(T) the solution of the variational equation Φ̇ = J(φ(t)) Φ,
Φ(0) = I, along the flow from Δ(x), and Π the saltation matrix of paper eq. (17) at the
next impact. Because s∘P ≡ 0, its range is the tangent space T_x*S; the restricted
(n−1)×(n−1) Jacobian is π_proj ∂P/∂x π_lift (IJRR'16 §3) with π_lift an orthonormal basis
of ker ∂s/∂x(x*) and π_proj = π_liftᵀ, so π_proj π_lift = I and ∂s/∂x π_lift = 0.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
import scipy.linalg

from .errors import ShootingError
from .numeric import HybridFlow, numeric
from .simulate import ATOL, RTOL, flow_to_guard
from .system import HybridSystem

#: Relative and absolute tolerance of the variational matrix Φ (the state keeps rtol, atol).
VARIATIONAL_TOL = 1e-9


@dataclass(frozen=True)
class MapValue:
    """P(x), the time to the next impact and, with the variational equation, ∂P/∂x."""

    P: np.ndarray
    T: float
    jacobian: np.ndarray | None = None
    Pi: np.ndarray | None = None
    Phi: np.ndarray | None = None
    D: np.ndarray | None = None

    @property
    def dP(self) -> np.ndarray:
        """∂P/∂x (a map evaluated with the variational equation)."""
        if self.jacobian is None:
            raise ValueError("∂P/∂x: the map was evaluated without the variational equation")
        return self.jacobian


def poincare_map(
    system: HybridSystem | HybridFlow,
    x: np.ndarray,
    *,
    variational: bool = False,
    rtol: float = RTOL,
    atol: float = ATOL,
    variational_tol: float = VARIATIONAL_TOL,
) -> MapValue:
    """Evaluate P at a pre-impact state ``x`` (on or near S); optionally with ∂P/∂x."""
    num = numeric(system)
    n = num.n
    x = np.asarray(x, dtype=float).reshape(n)
    x_plus = num.Delta(x)
    if not variational:
        hit = flow_to_guard(num, x_plus, lambda _t, y, sys: sys.F(y), rtol=rtol, atol=atol)
        return MapValue(hit.y_minus.copy(), hit.T)

    def rhs(_t: float, y: np.ndarray, system: HybridFlow) -> np.ndarray:
        F, J = system.FJ(y[:n])
        return np.concatenate((F, (J @ y[n:].reshape(n, n)).reshape(-1)))

    y0 = np.concatenate((x_plus, np.eye(n).reshape(-1)))
    # The state keeps the tight tolerances; Φ needs less and costs the most steps, so it
    # integrates at ``variational_tol``. The solver's error norm is one RMS over all n + n²
    # entries, though, so the state's P is less accurate than the plain map's: where P
    # itself matters (Newton shooting's residuals), take it from the plain map.
    tol_phi = max(variational_tol, rtol)
    hit = flow_to_guard(
        num,
        y0,
        rhs,
        rtol=np.r_[np.full(n, rtol), np.full(n * n, tol_phi)],
        atol=np.r_[np.full(n, atol), np.full(n * n, max(variational_tol, atol))],
    )
    x_minus = hit.y_minus[:n].copy()
    Phi = hit.y_minus[n:].reshape(n, n)
    Pi = num.saltation(x_minus)
    D = num.D(x)
    return MapValue(x_minus, hit.T, Pi @ Phi @ D, Pi, Phi, D)


@dataclass(frozen=True)
class PoincareJacobian:
    """∂P/∂x at a fixed point, full (n×n) and restricted to T_x*S ((n−1)×(n−1))."""

    full: np.ndarray
    restricted: np.ndarray
    lift: np.ndarray
    method: str
    Pi: np.ndarray | None = None
    Phi: np.ndarray | None = None
    D: np.ndarray | None = None

    @property
    def eigenvalues(self) -> np.ndarray:
        """Eigenvalues of the restricted Jacobian, largest modulus first."""
        ev = np.linalg.eigvals(self.restricted)
        return ev[np.argsort(-np.abs(ev), kind="stable")]

    @property
    def spectral_radius(self) -> float:
        return float(np.max(np.abs(self.eigenvalues)))


def tangent_lift(num: HybridFlow, x: np.ndarray) -> np.ndarray:
    """π_lift: an orthonormal basis (n×(n−1)) of ker ∂s/∂x(x)."""
    return scipy.linalg.null_space(num.ds(x)[None, :])


def poincare_jacobian(
    system: HybridSystem | HybridFlow,
    x_star: np.ndarray,
    *,
    method: Literal["variational", "finite-difference"] = "variational",
    h: float = 1e-6,
    rtol: float = RTOL,
    atol: float = ATOL,
) -> PoincareJacobian:
    """∂P/∂x at ``x_star`` by the variational equation or by central finite differences.

    The finite-difference method perturbs each state of the full nonlinear map by ±h and is
    an independent check of the variational one (cost 2n map evaluations).
    """
    num = numeric(system)
    x_star = np.asarray(x_star, dtype=float).reshape(num.n)
    lift = tangent_lift(num, x_star)
    if method == "variational":
        mv = poincare_map(system, x_star, variational=True, rtol=rtol, atol=atol)
        full = mv.dP
        extra = {"Pi": mv.Pi, "Phi": mv.Phi, "D": mv.D}
    elif method == "finite-difference":
        full = np.empty((num.n, num.n))
        for i in range(num.n):
            e = np.zeros(num.n)
            e[i] = h
            plus = poincare_map(system, x_star + e, rtol=rtol, atol=atol).P
            minus = poincare_map(system, x_star - e, rtol=rtol, atol=atol).P
            full[:, i] = (plus - minus) / (2 * h)
        extra = {}
    else:
        raise ValueError(f"method: expected 'variational' or 'finite-difference', got {method!r}")
    return PoincareJacobian(full, lift.T @ full @ lift, lift, method, **extra)


@dataclass(frozen=True)
class PeriodicOrbit:
    """A period-one orbit: fixed point x* ∈ S of P (pre-impact), x0 = Δ(x*), period T*.

    ``residual`` is ‖P(x*) − x*‖ and ``iterations`` the number of Newton steps taken.
    """

    x_star: np.ndarray
    x0: np.ndarray
    period: float
    residual: float
    iterations: int


#: How far above the tolerance scale rtol·‖x‖ + atol·√n the noise of the computed P may
#: reach before a residual that no Newton step decreases counts as a failure rather than as
#: the integration's accuracy floor. Step-size choices make P̃ a piecewise-smooth,
#: slightly jumpy function of x; on the long-legged compass gait (a = 2) those jumps reach
#: 9× that scale, on the robots' loops they stay below it.
NOISE_ALLOWANCE = 100.0


def accuracy_floor(x: np.ndarray, P: np.ndarray, rtol: float, atol: float) -> float:
    """The smallest ‖P(x) − x‖ the integration at (rtol, atol) can be trusted to resolve:
    :data:`NOISE_ALLOWANCE` × (rtol·max(‖x‖, ‖P‖) + atol·√n)."""
    scale = rtol * max(np.linalg.norm(x), np.linalg.norm(P)) + atol * np.sqrt(x.size)
    return float(NOISE_ALLOWANCE * scale)


def find_periodic_orbit(
    system: HybridSystem | HybridFlow,
    x_guess: np.ndarray,
    *,
    tol: float = 1e-12,
    max_iter: int = 40,
    rtol: float = RTOL,
    atol: float = ATOL,
) -> PeriodicOrbit:
    """Newton shooting for P(x) = x with unknown period, from a pre-impact guess.

    Solves (∂P/∂x − I) dx = −(P(x) − x) with a backtracking line search on ‖P(x) − x‖.
    Residuals (and the period) always come from the plain map at (rtol, atol); the
    variational equation supplies only ∂P/∂x. It is computed at the guess and then kept up
    to date by Broyden's rank-one updates from the plain map evaluations; it is recomputed
    wherever the updated one fails to give a decrease, or gives a weak one (the residual
    falls by less than half). ``∂P/∂x − I`` is invertible unless the orbit has a Floquet
    multiplier at 1 (its range lies in T S, so the extra direction maps to −1).

    Returns once ‖P(x) − x‖ ≤ ``tol``, or, when no step along the exact Newton direction
    decreases it (or ``max_iter`` steps are spent), once it is within the integration's
    accuracy floor (:func:`accuracy_floor`); otherwise raises :class:`ShootingError` with the
    residual reached, ``tol`` and the floor.
    """
    num = numeric(system)
    x = np.asarray(x_guess, dtype=float).reshape(num.n)
    shooting = _Shooting(system, num, tol, rtol, atol)
    mv = shooting.plain(x)
    r = mv.P - x
    res = float(np.linalg.norm(r))
    steps = 0
    if res <= tol:
        return shooting.orbit(x, mv, res, steps)
    A = shooting.newton_matrix(x)
    exact = True  # whether A is the variational Jacobian at x (not a Broyden update)
    while res > tol:
        if steps == max_iter:
            return shooting.settle(x, mv, res, steps, f"after {max_iter} iterations")
        try:
            dx = np.linalg.solve(A, -r)
        except np.linalg.LinAlgError as exc:
            raise ShootingError(f"Newton shooting: singular ∂P/∂x − I at step {steps}") from exc
        found = shooting.line_search(x, dx, res, exact)
        if found is None:
            if not exact:  # the Broyden Jacobian misled: recompute it here
                A, exact = shooting.newton_matrix(x), True
                continue
            where = f"at step {steps} does not decrease along the Newton direction"
            return shooting.settle(x, mv, res, steps, where)
        lam, trial, trial_r, trial_res = found
        step_x = lam * dx
        x = x + step_x
        if not exact and trial_res > 0.5 * res:  # weak: the update drifted, recompute it
            A, exact = shooting.newton_matrix(x), True
        else:
            _broyden_update(A, step_x, trial_r - r)
            exact = False
        mv, r, res = trial, trial_r, trial_res
        steps += 1
    return shooting.orbit(x, mv, res, steps)


@dataclass(frozen=True)
class _Shooting:
    """What :func:`find_periodic_orbit` evaluates of ``system``'s P at (rtol, atol), and
    how it ends."""

    system: HybridSystem | HybridFlow
    num: HybridFlow
    tol: float
    rtol: float
    atol: float

    def plain(self, x: np.ndarray) -> MapValue:
        """P(x) by the plain map: residuals and periods come from it alone."""
        # The variational run's own P is less accurate (see poincare_map), and Newton steps
        # chasing that difference would stall above the plain map's accuracy.
        return poincare_map(self.system, x, rtol=self.rtol, atol=self.atol)

    def newton_matrix(self, x: np.ndarray) -> np.ndarray:
        """∂P/∂x − I at x, ∂P/∂x by the variational equation (paper eq. 16)."""
        mv = poincare_map(self.system, x, variational=True, rtol=self.rtol, atol=self.atol)
        return mv.dP - np.eye(self.num.n)

    def line_search(
        self, x: np.ndarray, dx: np.ndarray, res: float, exact: bool
    ) -> tuple[float, MapValue, np.ndarray, float] | None:
        """Backtracking along the Newton direction ``dx`` from ``x`` (residual ``res``): the
        first of λ = 1, 1/2, 1/4, … whose plain map decreases ‖P(x) − x‖, as (λ, P there,
        P(x + λ dx) − (x + λ dx), its norm); None where none down to λ = 1e-4 does (to 0.1
        along a Broyden direction, ``exact`` False: a fresh Jacobian is then cheaper than
        more halvings). A trial point that falls or misses the guard is no decrease."""
        lam = 1.0
        while True:
            try:
                trial = self.plain(x + lam * dx)
                trial_r = trial.P - (x + lam * dx)
                trial_res = float(np.linalg.norm(trial_r))
            except RuntimeError:  # the trial state fell or missed the guard
                trial_res = np.inf  # (trial is only used after a decrease)
            if trial_res < res:
                break
            lam /= 2
            if lam < 1e-4 or (not exact and lam < 0.1):
                break
        if trial_res >= res:
            return None
        return lam, trial, trial_r, trial_res

    def orbit(self, x: np.ndarray, mv: MapValue, res: float, steps: int) -> PeriodicOrbit:
        """The orbit through the fixed point ``x`` (``mv`` = P(x), ``res`` its residual)."""
        return PeriodicOrbit(x.copy(), self.num.Delta(x), mv.T, res, steps)

    def settle(
        self, x: np.ndarray, mv: MapValue, res: float, steps: int, where: str
    ) -> PeriodicOrbit:
        """The orbit through ``x`` where no Newton step helps (``where`` says why): accepted
        if its residual ``res`` is within the integration's accuracy floor, else
        :class:`ShootingError` with the residual, ``tol`` and the floor."""
        if res <= accuracy_floor(x, mv.P, self.rtol, self.atol):
            return self.orbit(x, mv, res, steps)
        raise ShootingError(
            f"Newton shooting: ‖P(x) − x‖ = {res:.3e} {where}; asked ≤ {self.tol:g}; the "
            "integration's accuracy floor is ≈ "
            f"{accuracy_floor(x, mv.P, self.rtol, self.atol):.1e} "
            f"(rtol = {self.rtol:g}, atol = {self.atol:g})"
        )


def _broyden_update(A: np.ndarray, step_x: np.ndarray, dr: np.ndarray) -> None:
    """Broyden's rank-one update, in place, of the Newton matrix A ≈ ∂P/∂x − I by a step s =
    ``step_x`` that changed the residual P(x) − x by ``dr``: A += (dr − A s) sᵀ / (sᵀ s)."""
    A += np.outer(dr - A @ step_x, step_x) / (step_x @ step_x)
