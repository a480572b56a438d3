"""Can an observer work with these sensors? Detectability of the estimation error (issue 19).

Before an observer is designed for a sensor set, the linearized estimation error with no
output injection (L = 0) answers whether any gain can. Over one step the error moves by
e(0⁺) ↦ D Φ(T*) e(0⁺) and the sensors see y − ŷ ≈ C(t) Φ(t, 0) e(0⁺). A mode (λ, v) of that
map gives no output at all, for any gain (the injection L (y − ŷ) stays 0 along it), when
C Φ(t, 0) v ≡ 0; then λ is an eigenvalue of A22(L) for every L. So the set is

* **undetectable** where such a mode has |λ| ≥ 1 (no observer converges), and
* **short of a target** ρ(A22) ≤ b where one has |λ| > b (no design can reach b).

The test is the Popov–Belevitch–Hautus one, on the step cut into N stretches
(:meth:`~hybridstab.design.sensitivity.OrbitLinearization.error_segments`): unknowns
e_0 … e_{N−1} (the error at each stretch's start) with e_{k+1} = Φ_k e_k, the cycle closed by
λ e_0 = D Φ_{N−1} e_{N−1}, and the outputs R_k e_k (R_k the triangular factor of the
stretch's output rows O_k, so ‖R_k e‖ = ‖O_k e‖). The pencil's finite eigenvalues are the
step map's; a mode is unobservable when [P(λ); c R] (R block-diagonal, c = ‖P‖/‖R‖ so that
both weigh alike) loses rank, i.e. its smallest singular value σ(λ) is at most ``tol`` ‖P‖.
Unlike the one-step Gramian, no matrix here carries the whole step's growth (over 1e6 on
the humanoid with L = 0, where a PBH margin relative to it would fall below 1e-9 for every
mode, observable or not).

The margin σ(λ)/‖P‖ is reported per mode, so a weakly observable set shows as such.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg

from ..control.observer import ObserverGain
from .sensitivity import ERROR_SEGMENTS, OrbitLinearization

#: Relative PBH tolerance: a mode with σ(λ) ≤ DETECT_TOL ‖P‖ is unobservable.
DETECT_TOL = 1e-8
#: State components named in a mode's description: those above this share of its norm.
NAMED_SHARE = 0.2
#: Eigenvalues of the pencil beyond this modulus are its infinite ones.
INFINITE = 1e10


@dataclass(frozen=True)
class Mode:
    """An eigenvalue λ of the error's step map, its PBH margin σ(λ)/‖P‖ and its direction
    v = e(0⁺) (unit)."""

    eigenvalue: complex
    margin: float
    direction: np.ndarray

    def names(self, state_names: tuple[str, ...]) -> list[str]:
        """The states carrying the mode (|v_i|² ≥ NAMED_SHARE), largest first."""
        share = np.abs(self.direction) ** 2
        order = np.argsort(-share, kind="stable")
        return [state_names[i] for i in order if share[i] >= NAMED_SHARE] or [state_names[order[0]]]


@dataclass(frozen=True)
class Detectability:
    """The test's result for one sensor set: every mode with its margin, the unobservable
    ones (margin ≤ ``tol``), and the state names to describe them."""

    modes: tuple[Mode, ...]
    tol: float
    state_names: tuple[str, ...]

    @property
    def unobservable(self) -> tuple[Mode, ...]:
        return tuple(m for m in self.modes if m.margin <= self.tol)

    @property
    def detectable(self) -> bool:
        return all(abs(m.eigenvalue) < 1 for m in self.unobservable)

    @property
    def rho_floor(self) -> float:
        """The largest |λ| of an unobservable mode: ρ(A22(L)) ≥ this for every gain L."""
        return max((abs(m.eigenvalue) for m in self.unobservable), default=0.0)

    @property
    def margin(self) -> float:
        """The smallest PBH margin over the modes with |λ| ≥ 1 (inf without any)."""
        return min((m.margin for m in self.modes if abs(m.eigenvalue) >= 1), default=np.inf)

    def reason(self, target: float = 1.0) -> str:
        """Why no observer reaches ρ(A22) ≤ ``target`` with these sensors ("" if nothing
        rules it out): the unobservable mode of the largest |λ| and the states it moves."""
        worst = max(self.unobservable, key=lambda m: abs(m.eigenvalue), default=None)
        if worst is None or abs(worst.eigenvalue) <= target:
            return ""
        lam = worst.eigenvalue
        value = f"{lam.real:.4g}" if abs(lam.imag) < 1e-9 else f"{lam:.4g}"
        what = "undetectable" if abs(lam) >= 1 else f"ρ(A22) ≥ {abs(lam):.3g} > {target:g}"
        return (
            f"{what}: the error mode λ = {value} in {', '.join(worst.names(self.state_names))} "
            f"gives no output over a step (PBH margin {worst.margin:.1e} ≤ {self.tol:g})"
        )


def detectability(
    lin: OrbitLinearization, tol: float = DETECT_TOL, segments: int = ERROR_SEGMENTS
) -> Detectability:
    """The detectability test of ``lin``'s sensor set (see the module docstring)."""
    n = lin.n
    Phi, rows = lin.error_segments(ObserverGain(np.zeros((n, lin.nu)), 1.0), segments)
    N = len(Phi)
    A = np.zeros((n * N, n * N))
    B = np.zeros_like(A)
    for k in range(N - 1):
        A[k * n : (k + 1) * n, k * n : (k + 1) * n] = -Phi[k]
        A[k * n : (k + 1) * n, (k + 1) * n : (k + 2) * n] = np.eye(n)
    A[-n:, -n:] = -lin.D @ Phi[-1]
    B[-n:, :n] = np.eye(n)
    R = scipy.linalg.block_diag(*(np.linalg.qr(o, mode="r") for o in rows))
    scale = float(np.linalg.norm(A, 2))
    weight = scale / max(float(np.linalg.norm(R, 2)), 1e-300)
    # (A + λB) e = 0: the cycle's eigenvalues, those of D Φ(T*) (and of A22 = Φ(T*) D).
    eigenvalues = scipy.linalg.eig(A, -B, right=False)
    modes = []
    for lam in eigenvalues:
        if not np.isfinite(lam) or abs(lam) > INFINITE or lam.imag < -1e-12:
            continue  # infinite, or the conjugate of a pair kept once
        stacked = np.vstack((A + lam * B, weight * R))
        _, sigma, Vh = np.linalg.svd(stacked, full_matrices=False)
        v = Vh[-1].conj()[:n]
        modes.append(Mode(complex(lam), float(sigma[-1] / scale), v / np.linalg.norm(v)))
    names = tuple(lin.nominal.robot.coordinates)
    return Detectability(tuple(modes), tol, names + tuple(f"d{c}" for c in names))
