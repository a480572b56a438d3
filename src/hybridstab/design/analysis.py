"""The augmented Poincaré map's Jacobian A(ξ, η) and the separation principle, checked.

A is computed on the full nonlinear plant-plus-observer loop (``control.AugmentedLoop``,
2n states) at its fixed point (x*, x̂ = x*): by the variational equation of the whole
2n-state loop (paper eqs. 15–16, nothing assumed about its structure), or by central
differences of the nonlinear augmented map. It is reported in the paper's (x, e)
coordinates, restricted to the section S_a = S × ℝⁿ: (2n − 1)×(2n − 1), 35×35 for the
humanoid, with the blocks A11, A12, A21, A22 of paper eq. (14). Theorem 1 says A21 = 0 and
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
    h: tuple[float, float] = (1e-6, 1e-7),
) -> AugmentedJacobian:
    """A(ξ, η) on the nonlinear augmented loop (see the module docstring).

    Finite differences step ``h[0]`` in x and ``h[1]`` in e: the error dynamics are the
    more nonlinear (the high-gain observer's), so their central differences, whose error
    falls like h², need the smaller step."""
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
            step = h[0] if i < n - 1 else h[1]
            plus = T @ poincare_map(loop, T @ (y_xe + step * v)).P
            minus = T @ poincare_map(loop, T @ (y_xe - step * v)).P
            A[:, i] = lift.T @ (plus - minus) / (2 * step)
    else:
        raise ValueError(f"method: expected 'variational' or 'finite-difference', got {method!r}")
    return AugmentedJacobian(A, n, method, time.perf_counter() - start)


def eig_summary(A: np.ndarray, count: int = 4) -> dict:
    """shape, spectral radius and the ``count`` largest-modulus eigenvalues as [re, im]."""
    ev = np.linalg.eigvals(A)
    ev = ev[np.argsort(-np.abs(ev), kind="stable")]
    return {
        "shape": list(A.shape),
        "spectral_radius": float(np.abs(ev[0])),
        "dominant_eigenvalues": [[float(v.real), float(v.imag)] for v in ev[:count]],
    }


def numerical_rank(stack: np.ndarray, A: np.ndarray, rtol: float = 1e-8) -> int:
    """Rank of the sensitivity stack (p matrices, flattened) counting singular values above
    ``rtol`` · ‖A‖₂: how many independent directions the parameters move A in."""
    sv = np.linalg.svd(stack.reshape(len(stack), -1), compute_uv=False)
    return int(np.sum(sv > rtol * np.linalg.norm(A, 2)))


def relative_error(A: np.ndarray, reference: np.ndarray) -> float:
    """‖A − reference‖₂ / ‖reference‖₂."""
    return float(np.linalg.norm(A - reference, 2) / np.linalg.norm(reference, 2))


def analyze(
    nominal: NominalOrbit,
    H: np.ndarray,
    gain: ObserverGain,
    *,
    fd: bool = True,
    sensitivities: bool = True,
    progress=lambda message: None,
) -> tuple[dict, dict[str, np.ndarray]]:
    """Everything ``hybridstab analyze`` reports for one (ξ, η): a JSON-able summary and the
    arrays (A11, A22, the restricted A and, with ``sensitivities``, dA11 and dA22)."""
    from .sensitivity import OrbitLinearization, computed

    timings: dict[str, float] = {}
    start = time.perf_counter()
    progress("decoupling matrix along the orbit")
    decoupling = nominal.check_decoupling(H)
    invariance = nominal.invariance_error(H)
    timings["checks"] = time.perf_counter() - start

    lin = OrbitLinearization(nominal)
    progress("A11 along the orbit" + (" and its sensitivities" if sensitivities else ""))
    ctrl = lin.controller(H, sensitivities=sensitivities)
    progress("A22 along the orbit" + (" and its sensitivities" if sensitivities else ""))
    obs = lin.observer(gain, sensitivities=sensitivities)
    timings["controller"] = sum(ctrl.timings.values())
    timings["observer"] = sum(obs.timings.values())

    progress("augmented Poincaré map: variational equation (2n states)")
    aug = augmented_jacobian(nominal, H, gain)
    timings["augmented_variational"] = aug.seconds
    summary = {
        "format": "hybridstab-analysis/1",
        "model": nominal.robot.desc.name,
        "x_star_residual": nominal.orbit.residual,
        "controller": {
            "parameters": int(H.size),
            "xi": H.reshape(-1, order="F").tolist(),
            "k0": nominal.k0,
            "k1": nominal.k1,
            "decoupling_condition_max": decoupling,
            "invariance_error": invariance,
        },
        "observer": {
            "parameters": int(gain.eta.size),
            "sensors": nominal.sensors or nominal.robot.sensor_sets[0],
            "measurements": int(gain.L0.shape[1]),
            "eps": gain.eps,
        },
        "A11": eig_summary(ctrl.A11),
        "A22": eig_summary(obs.A22),
        "A": eig_summary(aug.A),
        "A21_relative_norm": aug.A21_relative_norm,
        "eig_union_error": aug.eig_union_error,
        "along_orbit_vs_augmented": {
            "A11": relative_error(ctrl.A11, aug.A11),
            "A22": relative_error(obs.A22, aug.A22),
        },
    }
    arrays = {"A11": ctrl.A11, "A22": obs.A22, "A": aug.A}
    if sensitivities:
        m = nominal.m
        dA11, dA22 = computed(ctrl.dA11, "dA11"), computed(obs.dA22, "dA22")
        summary["sensitivities"] = {
            "controller": {
                "count": int(dA11.shape[0]),
                "rank": numerical_rank(dA11, ctrl.A11),
                "seconds": ctrl.timings,
            },
            "observer": {"count": int(dA22.shape[0]), "seconds": obs.timings},
            "note": f"ξ = vec H ({m} rows, columns stacked); η = (vec L0, ε)",
        }
        arrays |= {"dA11": dA11, "dA22": dA22}
    if fd:
        progress("augmented Poincaré map: central differences of the nonlinear map")
        fdj = augmented_jacobian(nominal, H, gain, method="finite-difference")
        timings["augmented_finite_difference"] = fdj.seconds
        summary["fd_check"] = {
            "relative_error": relative_error(fdj.A, aug.A),
            "max_entry_error_relative": float(np.abs(fdj.A - aug.A).max() / np.abs(aug.A).max()),
            "A21_relative_norm_fd": fdj.A21_relative_norm,
            "steps": {"x": 1e-6, "e": 1e-7},
        }
    summary["timings"] = timings
    return summary, arrays
