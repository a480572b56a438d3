"""The augmented Poincaré map's Jacobian A(ξ, η) and the separation principle, checked.

A is computed on the full nonlinear plant-plus-observer loop (``control.AugmentedLoop``,
2n states) at its fixed point (x*, x̂ = x*): by the variational equation of the whole
2n-state loop (seed eqs. 15–16, nothing assumed about its structure), or by central
differences of the nonlinear augmented map. It is reported in the paper's (x, e)
coordinates, restricted to the section S_a = S × ℝⁿ: (2n − 1)×(2n − 1), 35×35 for the
humanoid, with the blocks A11, A12, A21, A22 of seed eq. (14). Theorem 1 says A21 = 0 and
eig A = eig A11 ∪ eig A22; :func:`augmented_jacobian` measures both, every time.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import scipy.linalg
from scipy.optimize import linear_sum_assignment

from ..control.constraints import NominalOrbit
from ..control.observer import AugmentedLoop, ObserverGain, to_error
from ..hybrid import numeric, poincare_map
from ..hybrid.poincare import tangent_lift


@dataclass(frozen=True)
class AugmentedJacobian:
    """A restricted to S_a in (x, e) coordinates, its blocks and the separation checks."""

    A: np.ndarray
    n: int
    method: str
    seconds: float

    @property
    def A11(self) -> np.ndarray:
        return self.A[: self.n - 1, : self.n - 1]

    @property
    def A12(self) -> np.ndarray:
        return self.A[: self.n - 1, self.n - 1 :]

    @property
    def A21(self) -> np.ndarray:
        return self.A[self.n - 1 :, : self.n - 1]

    @property
    def A22(self) -> np.ndarray:
        return self.A[self.n - 1 :, self.n - 1 :]

    @property
    def A21_relative_norm(self) -> float:
        """‖A21‖/‖A‖ (2-norms); Theorem 1: 0."""
        return float(np.linalg.norm(self.A21, 2) / np.linalg.norm(self.A, 2))

    @property
    def eig_union_error(self) -> float:
        """Largest distance between eig A and eig A11 ∪ eig A22, matched one to one,
        relative to max(1, ρ(A))."""
        ev = np.linalg.eigvals(self.A)
        union = np.concatenate((np.linalg.eigvals(self.A11), np.linalg.eigvals(self.A22)))
        cost = np.abs(ev[:, None] - union[None, :])
        rows, cols = linear_sum_assignment(cost)
        return float(cost[rows, cols].max() / max(1.0, np.abs(ev).max()))


def augmented_loop(nominal: NominalOrbit, H: np.ndarray, gain: ObserverGain) -> AugmentedLoop:
    return AugmentedLoop(numeric(nominal.closed_loop(H)), gain)


def augmented_jacobian(
    nominal: NominalOrbit,
    H: np.ndarray,
    gain: ObserverGain,
    method: str = "variational",
    h: float = 1e-6,
) -> AugmentedJacobian:
    """A(ξ, η) on the nonlinear augmented loop (see the module docstring)."""
    loop = augmented_loop(nominal, H, gain)
    n = loop.nx
    x_star = nominal.x_star
    y_star = np.concatenate((x_star, x_star))
    T = to_error(n)
    lift = scipy.linalg.block_diag(tangent_lift(loop.loop, x_star), np.eye(n))
    start = time.perf_counter()
    if method == "variational":
        full = T @ poincare_map(loop, y_star, variational=True).jacobian @ T
        A = lift.T @ full @ lift
    elif method == "finite-difference":
        y_xe = T @ y_star
        A = np.empty((2 * n - 1, 2 * n - 1))
        for i, v in enumerate(lift.T):
            plus = T @ poincare_map(loop, T @ (y_xe + h * v)).P
            minus = T @ poincare_map(loop, T @ (y_xe - h * v)).P
            A[:, i] = lift.T @ (plus - minus) / (2 * h)
    else:
        raise ValueError(f"method: expected 'variational' or 'finite-difference', got {method!r}")
    return AugmentedJacobian(A, n, method, time.perf_counter() - start)
