"""The observer's transient refinement (beyond the paper) on the trust-region loop.

From a stable η, shrink the first step's kick κ(η) = ‖K E‖ (k = vec(K E), see
``stabilize.design_observer_transient``) while ρ(A22(η)) ≤ ``rho_max``: the objective
:class:`Kick`, the subproblem :class:`KickStep` (:func:`kick_step`: the smallest κ of the
Taylor model with the model of A22 held inside the stability NMI (27) at a fixed decay
rate b), both on the loop of :mod:`~hybridstab.design.trust_region`. The bound b comes
from the trials so far (:func:`model_bound`), because the eigenvalues of a near-nilpotent
A22 move faster than its Taylor model says.

The norm (:class:`KickNorm`) is the Frobenius norm ‖K E‖_F (the RMS kick over the columns
of E, an H2-like objective) or the spectral norm ‖K E‖₂ (the worst kick over the unit ball
of combinations E a, ‖a‖ ≤ 1). Either is convex in the Taylor model of K E, so the
subproblem stays one SDP. The controller's refinements (``stabilize``) run on the same
objective with :class:`RadiusStep`, where :class:`PeakNorm` (the H∞ refinement's peak over
frequencies) is minimized in epigraph form.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Literal

import cvxpy as cp
import numpy as np
import scipy.optimize

from .bmi import lyapunov_factor, reduced_basis, smooth_radius
from .conic import SOLVERS, solve
from .sensitivity import PassError, spectral_radius
from .trust_region import (
    Attempt,
    DesignState,
    Fit,
    Proposal,
    Record,
    TaylorModel,
    Trial,
    trust_region_design,
)

#: The smallest fraction of ``rho_max`` the Taylor model of A is held below in
#: :func:`kick_design` (before any trial has measured the model's error, and at most).
KICK_MARGIN = 0.5

#: The norms κ of K E: Frobenius (RMS over E's columns) or spectral (worst case).
KickNormName = Literal["frobenius", "spectral"]
KICK_NORMS: tuple[KickNormName, ...] = ("frobenius", "spectral")


@dataclass(frozen=True)
class KickNorm:
    """κ(k) for k = vec(K E), the row-major vector of the matrix K E of ``columns``
    columns: ``kind`` "frobenius" (‖k‖) or "spectral" (the largest singular value of K E).
    """

    kind: KickNormName = "frobenius"
    columns: int = 1

    def __post_init__(self) -> None:
        if self.kind not in KICK_NORMS:
            raise ValueError(f"kick norm: expected one of {KICK_NORMS}, got {self.kind!r}")
        if self.columns < 1:
            raise ValueError(f"kick norm: expected ≥ 1 columns, got {self.columns}")

    def matrix(self, k: np.ndarray) -> np.ndarray:
        """K E from its vector k."""
        return np.asarray(k).reshape(-1, self.columns)

    def __call__(self, k: np.ndarray) -> float:
        if self.kind == "frobenius":
            return float(np.linalg.norm(k))
        return float(np.linalg.norm(self.matrix(k), 2))

    def gradient(self, k: np.ndarray, dk: np.ndarray) -> np.ndarray:
        """∂κ/∂c_j for k(c) with ∂k/∂c_j = dk[j] (dk: (r, len k)): kᵀ dk_j / κ, or for the
        spectral norm u₁ᵀ ∂(K E)/∂c_j v₁ from the top singular pair (exact where σ₁ is
        simple, see :meth:`gap`; one subgradient otherwise)."""
        if self.kind == "frobenius":
            return dk @ k / max(float(np.linalg.norm(k)), 1e-300)
        U, _, Vt = np.linalg.svd(self.matrix(k))
        dM = dk.reshape(len(dk), -1, self.columns)
        return np.einsum("a,rab,b->r", U[:, 0], dM, Vt[0])

    def gap(self, k: np.ndarray) -> float:
        """(σ₁ − σ₂)/σ₁ of K E: where it is 0 the spectral norm is not differentiable (inf
        for the Frobenius norm, which is smooth away from k = 0)."""
        if self.kind == "frobenius":
            return float("inf")
        s = np.linalg.svd(self.matrix(k), compute_uv=False)
        return float((s[0] - s[1]) / s[0]) if len(s) > 1 and s[0] > 0 else float("inf")

    def model_expression(self, k: np.ndarray, dk: np.ndarray, dc: cp.Variable) -> cp.Expression:
        """κ(k + dkᵀ Δc) as a convex cvxpy expression of Δc. The Frobenius norm takes the
        thin QR factors dkᵀ = Q R: ‖k + Q R Δc‖² = ‖Qᵀk + R Δc‖² + ‖k − Q Qᵀk‖², the same
        function with a cone of r + 1 entries instead of len k (3222 for the humanoid's
        20-step kick, r ≈ 130): a smaller problem for the interior point."""
        if self.kind == "frobenius":
            Q, R = np.linalg.qr(dk.T)
            inside = Q.T @ k
            outside = float(np.linalg.norm(k - Q @ inside))
            return cp.norm(cp.hstack([inside + R @ dc, outside]))
        K = cp.reshape(k + dk.T @ dc, (len(k) // self.columns, self.columns), order="C")
        return cp.sigma_max(K)


@dataclass(frozen=True)
class PeakNorm:
    """κ(k) = the largest row norm of k as a matrix of ``rows`` rows (row-major): the peak
    of a transfer function over a frequency grid, one row [Re G, Im G] per frequency
    (``stabilize.hinf_responses``). Not smooth where two rows tie: :class:`RadiusStep`
    minimizes it in epigraph form, :func:`kick_step` as a max of norms."""

    rows: int

    def __post_init__(self) -> None:
        if self.rows < 1:
            raise ValueError(f"peak norm: expected ≥ 1 rows, got {self.rows}")

    def matrix(self, k: np.ndarray) -> np.ndarray:
        """k as its ``rows`` rows; a ValueError where its length is not a multiple."""
        if np.size(k) % self.rows:
            raise ValueError(f"peak norm: {np.size(k)} entries do not make {self.rows} rows")
        return np.asarray(k).reshape(self.rows, -1)

    def __call__(self, k: np.ndarray) -> float:
        return float(np.linalg.norm(self.matrix(k), axis=1).max())

    def model_expression(self, k: np.ndarray, dk: np.ndarray, dc: cp.Variable) -> cp.Expression:
        """κ(k + dkᵀ Δc) as a convex cvxpy expression of Δc: the largest of the rows'
        Euclidean norms (one second-order cone per row)."""
        M = cp.reshape(k + dk.T @ dc, self.matrix(k).shape, order="C")
        return cp.max(cp.norm(M, 2, axis=1))


@dataclass
class KickIteration(Record):
    """One iteration of :func:`kick_design` (a record of design.json's transient
    ``iterations``): the true κ after it, and ρ(A22) after it; of its last step the
    predicted and true κ, the true ρ(A22), whether it was accepted, ‖Δc‖, the trust
    radius and the solver's status; seconds by part, and why the last step was rejected.
    Its trials carry the true and the modelled ρ(A22)."""

    index: int
    kick: float
    kick_predicted: float
    kick_trial: float
    rho: float
    rho_trial: float
    accepted: bool
    step_norm: float
    radius: float
    solver_status: str
    seconds: dict[str, float] = field(default_factory=dict)
    note: str = ""


@dataclass(frozen=True)
class KickModel(TaylorModel):
    """The Taylor model of A and of the kick: k(p + S B Δc) ≈ k + dkᵀ Δc."""

    k: np.ndarray
    dk: np.ndarray  # (r, K)

    def k_model(self, dc: np.ndarray) -> np.ndarray:
        return self.k + self.dk.T @ dc


def kick_step(
    A: np.ndarray,
    dA: np.ndarray,
    k: np.ndarray,
    dk: np.ndarray,
    radius: float,
    bound: float,
    solvers: tuple[str, ...] = SOLVERS,
    norm: KickNorm | PeakNorm = KickNorm(),
) -> tuple[np.ndarray, str, float]:
    """min κ(k + Σ Δc_j dk_j) (κ = ``norm``) over ‖Δc‖ ≤ ``radius`` while the Taylor model
    of A keeps ‖R⁻¹ Â R‖₂ ≤ b (so ρ(Â) ≤ b), W = R Rᵀ the Lyapunov matrix of A at β =
    max(b, 1.02 ρ(A)) (paper eq. 27 with the decay rate fixed): Δc, status, seconds.

    b = ``bound``; where ρ(A) is above it the step must also pull the model back below b,
    and only where that is infeasible within the radius is b = 1.02 ρ(A) (the least
    bound the unchanged A meets)."""
    floor = 1.02 * spectral_radius(A)
    R = lyapunov_factor(A, max(bound, floor))
    n, r = len(A), len(dA)
    Rinv = np.linalg.inv(R)
    M0 = Rinv @ A @ R
    Mk = (Rinv @ dA @ R).reshape(r, n * n)
    seconds = 0.0
    for b in [bound] + ([floor] if floor > bound else []):
        dc = cp.Variable(r)
        M = M0 + cp.reshape(Mk.T @ dc, (n, n), order="C")
        lmi = cp.bmat([[b * np.eye(n), M], [M.T, b * np.eye(n)]])
        problem = cp.Problem(
            cp.Minimize(norm.model_expression(k, dk, dc)),
            [(lmi + lmi.T) / 2 >> 0, cp.norm(dc) <= radius],
        )
        status, sec = solve(problem, solvers)
        seconds += sec
        if dc.value is not None and status in ("optimal", "optimal_inaccurate"):
            return np.asarray(dc.value).ravel(), status, seconds
    return np.zeros(r), status, seconds


def model_bound(rho_max: float, trials: list[Trial]) -> float:
    """The bound on the Taylor model's ρ in :func:`kick_step`: ``rho_max`` divided by the
    largest ratio of true to modelled ρ the trials so far have met (at least 1.02, at
    most 1/``KICK_MARGIN``, which is also the ratio assumed before the first trial).

    Why: the eigenvalues of a near-nilpotent A22 move much faster than its Taylor model
    says. A bound that follows 1.02 ρ(A) instead lets accepted steps ratchet ρ up to
    ``rho_max``, where every longer step fails and κ stalls. Where the model is exact (an
    affine family) the ratio is 1 and the bound is nearly rho_max."""
    ratios = [
        t.rho / t.rho_model
        for t in trials
        if t.rho is not None and t.rho_model is not None and np.isfinite(t.rho)
        and t.rho_model > 0
    ]  # fmt: skip
    safety = max(ratios) if ratios else 1 / KICK_MARGIN
    return rho_max / min(max(safety, 1.02), 1 / KICK_MARGIN)


@dataclass(frozen=True)
class KickStep:
    """The kick subproblem: :func:`kick_step` with b = :func:`model_bound` of every trial
    so far; it predicts κ (in ``norm``) and the model's ρ after the step."""

    rho_max: float
    norm: KickNorm | PeakNorm = KickNorm()

    def __call__(self, model: KickModel, radius: float, seen: list[Trial]) -> Proposal:
        bound = model_bound(self.rho_max, seen)
        dc, status, seconds = kick_step(
            model.A, model.dA, model.k, model.dk, radius, bound, norm=self.norm
        )
        predicted = self.norm(model.k_model(dc))
        rho_model = spectral_radius(model.A_model(dc))
        return Proposal(dc, predicted, status, seconds, rho_model=rho_model)


@dataclass(frozen=True)
class RadiusStep:
    """A kick subproblem for a well-modelled A (a controller's A11, whose Taylor model
    holds over the trust region where a near-nilpotent A22's does not): min κ(k + dkᵀ Δc)
    over ‖Δc‖ ≤ radius with the Taylor model's smooth spectral radius
    (:func:`~.bmi.smooth_radius`) ≤ ``margin`` · ``rho_max``, by SLSQP. Where A sits just
    below ``rho_max``, :class:`KickStep`'s fixed-rate LMI leaves almost no room to move;
    here the true ρ of every trial is still checked by the loop. Where A's own smooth
    radius is above the bound already (ρ(A) just below ``rho_max``), the bound is that
    radius: the step may not raise it, and the zero step stays feasible. It minimizes ‖k‖²
    (the Frobenius κ², the H2 refinement's) or, for a :class:`PeakNorm`, t² subject to
    every row's ‖·‖² ≤ t² (the epigraph form of the peak, smooth where rows tie); both
    scaled to their start."""

    rho_max: float
    norm: KickNorm | PeakNorm = KickNorm()
    margin: float = 0.97

    def __call__(self, model: KickModel, radius: float, seen: list[Trial]) -> Proposal:
        start = time.perf_counter()
        radius_of = smooth_radius(model.A, model.dA)
        bound = max(self.margin * self.rho_max, radius_of(np.zeros(len(model.dA)))[0])

        r = len(model.dA)
        # x = Δc, or (Δc, t) for a peak norm: min t² subject to every row's ‖·‖² ≤ t²
        # (the epigraph form; the max of rows is not smooth where two tie).
        peak = isinstance(self.norm, PeakNorm)
        rows0 = self.norm.matrix(model.k)
        kick2 = self.norm(model.k) ** 2 if peak else float(model.k @ model.k)
        scale = 1.0 / max(kick2, 1e-300)  # κ² relative to its start

        def objective(x: np.ndarray) -> tuple[float, np.ndarray]:
            if peak:
                return float(x[r] ** 2), np.r_[np.zeros(r), 2 * x[r]]
            k = model.k_model(x)
            return float(k @ k) * scale, 2 * scale * (model.dk @ k)

        d_rows = model.dk.reshape(r, *rows0.shape)

        def rows_at(x: np.ndarray) -> np.ndarray:
            return rows0 + np.tensordot(x[:r], d_rows, axes=1)

        def under_peak(x: np.ndarray) -> np.ndarray:  # t² − ‖row_f‖² (scaled), per row
            rows = rows_at(x)
            return x[r] ** 2 - scale * np.einsum("fa,fa->f", rows, rows)

        def under_peak_jac(x: np.ndarray) -> np.ndarray:
            jac = -2 * scale * np.einsum("jfa,fa->fj", d_rows, rows_at(x))
            return np.hstack((jac, np.full((len(jac), 1), 2 * x[r])))

        def pad(g: np.ndarray) -> np.ndarray:
            return np.r_[g, 0.0] if peak else g

        constraints = [
            {"type": "ineq", "fun": lambda x: bound - radius_of(x[:r])[0],
             "jac": lambda x: pad(-radius_of(x[:r])[1])},
            {"type": "ineq", "fun": lambda x: radius**2 - x[:r] @ x[:r],
             "jac": lambda x: pad(-2 * x[:r])},
        ]  # fmt: skip
        if peak:
            constraints.append({"type": "ineq", "fun": under_peak, "jac": under_peak_jac})
        x0 = np.r_[np.zeros(r), 1.0] if peak else np.zeros(r)
        result = scipy.optimize.minimize(
            objective, x0, jac=True, method="SLSQP", constraints=constraints,
            options={"maxiter": 200, "ftol": 1e-12},
        )  # fmt: skip
        dc = result.x[:r]
        if dc @ dc > radius**2:
            dc *= radius / np.linalg.norm(dc)
        status = "optimal" if result.success else f"slsqp: {result.message}"
        rho_model = spectral_radius(model.A_model(dc))
        return Proposal(dc, self.norm(model.k_model(dc)), status, time.perf_counter() - start,
                        rho_model=rho_model)  # fmt: skip


@dataclass(frozen=True)
class Kick:
    """The objective κ(p) = ``norm``(k(p)) with ρ(A(p)) ≤ ``rho_max``: ``evaluate(p)`` →
    (A(p), k(p)), where k may be None when ρ(A(p)) > ``rho_max`` already rejects p (it is
    the costlier part); ``sensitivity(p)`` → (A, ∂A/∂p (P, n, n), k, ∂k/∂p (P, K));
    ``scale(p)`` → the scales S (P,)."""

    evaluate: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray | None]]
    sensitivity: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]]
    scale: Callable[[np.ndarray], np.ndarray]
    rho_max: float
    norm: KickNorm | PeakNorm = KickNorm()
    admissible: Callable[[np.ndarray], str] | None = None
    name = "κ"
    seconds_key = "true"

    def model(self, p: np.ndarray) -> KickModel:
        """B spans the scaled directions that move A or k."""
        A, dA, k, dk = self.sensitivity(p)
        S = self.scale(p)
        stacked = np.concatenate((dA.reshape(len(dA), -1), dk), axis=1)
        B = reduced_basis(stacked[:, :, None], S)
        BS = B * S[:, None]
        dA_red = np.tensordot(BS, dA, axes=(0, 0))
        kick, rho = self.norm(k), spectral_radius(A)
        return KickModel(p, kick, rho, A, dA_red, S, B, k, BS.T @ dk)

    def attempt(self, model: KickModel, proposal: Proposal, radius: float) -> Attempt:
        """Accepted when the true κ falls, the true ρ(A) stays ≤ ``rho_max`` and
        ``admissible(p)`` (when given) says nothing against p."""
        start = time.perf_counter()
        p = model.point(proposal.dc)
        kick = rho = np.inf
        A = None
        why = self.admissible(p) if self.admissible is not None and proposal.size > 0 else ""
        if proposal.size > 0 and not why:
            try:
                A, k = self.evaluate(p)
                rho = spectral_radius(A)
                kick = np.inf if k is None else self.norm(k)
            except PassError as exc:  # a trial the integrator cannot follow is rejected
                why = f"not integrable: {exc}"
        seconds = time.perf_counter() - start
        accepted = kick < model.value and rho <= self.rho_max
        note = "" if accepted or proposal.size == 0 else why or (
            f"ρ(A) {rho:.3g} > {self.rho_max:g}" if rho > self.rho_max
            else f"κ did not fall ({kick:.4g})"
        )  # fmt: skip
        trial = Trial(radius, proposal.predicted, kick, rho, proposal.rho_model)
        return Attempt(proposal, p, trial, bool(accepted), note, seconds, rho, A)

    def fit(self, model: KickModel, trial: Trial) -> Fit:
        """By the ratio of the true to the predicted fall of κ: "good" from 3/4, "poor"
        under 1/4 (a fall where none was predicted counts as good)."""
        ratio = (model.value - trial.true) / max(model.value - trial.predicted, 1e-300)
        return "good" if ratio >= 0.75 else ("poor" if ratio < 0.25 else "fair")

    def record(
        self, index: int, model: KickModel, attempts: list[Attempt], value: float,
        seconds: dict,
    ) -> KickIteration:  # fmt: skip
        last = attempts[-1]
        return KickIteration(
            index=index,
            kick=value,
            kick_predicted=last.proposal.predicted,
            kick_trial=last.trial.true,
            rho=last.rho if last.accepted else model.rho,
            rho_trial=last.rho,
            accepted=last.accepted,
            step_norm=last.proposal.size,
            radius=last.trial.radius,
            solver_status=last.proposal.status,
            seconds=seconds,
            note=last.note,
            trials=[a.trial for a in attempts],
        )


def kick_design(
    evaluate: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray | None]],
    sensitivity: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]],
    p0: np.ndarray,
    scale: Callable[[np.ndarray], np.ndarray],
    *,
    rho_max: float,
    target: float,
    max_iter: int = 16,
    radius: float = 0.3,
    resume: DesignState[KickIteration] | None = None,
    checkpoint: Callable[[DesignState[KickIteration]], None] = lambda state: None,
    progress: Callable[[KickIteration], None] = lambda it: None,
    min_radius: float = 1e-3,
    norm: KickNorm | PeakNorm = KickNorm(),
    step: KickStep | RadiusStep | None = None,
    admissible: Callable[[np.ndarray], str] | None = None,
) -> DesignState[KickIteration]:
    """Shrink a stable observer's first-step kick κ = ``norm``(k(p)) from p0 (or from
    ``resume``) while ρ(A(p)) ≤ ``rho_max``, until κ ≤ ``target``, ``max_iter`` iterations
    or a trust region below ``min_radius`` (first trust radius ``radius``); the arguments as
    for :class:`Kick` and :func:`~hybridstab.design.trust_region.trust_region_design`;
    ``step`` the subproblem (default :class:`KickStep`). The state's ``value`` is κ.
    Raises ValueError when ρ(A(p0)) > ``rho_max``."""
    if resume is None:
        p0 = np.asarray(p0, dtype=float)
        A, k = evaluate(p0)
        if spectral_radius(A) > rho_max:
            raise ValueError(
                f"kick design: ρ(A) = {spectral_radius(A):.4g} at the start is above "
                f"rho_max = {rho_max:g}; stabilize first"
            )
        if k is None:
            raise ValueError("kick design: evaluate(p0) gave no kick where ρ(A) ≤ rho_max")
        resume = DesignState(p0, norm(k), radius)
    return trust_region_design(
        Kick(evaluate, sensitivity, scale, rho_max, norm, admissible),
        KickStep(rho_max, norm) if step is None else step, resume,
        target=target, max_iter=max_iter, min_radius=min_radius, checkpoint=checkpoint,
        progress=progress,
    )  # fmt: skip
