"""The iterative BMI algorithm of paper §V, with open-source convex solvers.

At iteration ℓ, with A = A(p^ℓ) and its sensitivities ∂A/∂p_r (``sensitivity``), the
Taylor model Â(Δp) = A + Σ_r Δp_r ∂A/∂p_r replaces A in the stability NMI (27)

    I(Â, W, γ) = [[W, Â W], [⋆, (1 − γ) W]] ≻ 0,

and the BMI (28)–(30), min −wγ + δ with ‖Δp‖² ≤ δ, is solved locally by sequential
convex programming. Around W0 = R Rᵀ, the Lyapunov matrix of a reference A_r at a decay
rate β slightly above ρ(A_r) ((A_r/β) W0 (A_r/β)ᵀ − W0 = −I), write W = R (I + X) Rᵀ:
the congruence diag(R⁻¹, R⁻¹) turns (27) into
[[I + X, (Ã + D̃)(I + X)], [⋆, (1 − γ)(I + X)]] ≻ 0 with Ã = R⁻¹AR, D̃ = R⁻¹ΔA R, which is
well scaled whatever cond(W) (the direct form is not: W of a near-nilpotent A22 is
ill conditioned enough for the conic solvers to fail on it). Dropping the products D̃X
and ΔγX leaves an LMI in (Δp, X, γ), solved by :func:`~hybridstab.design.conic.solve`
(QICS; Clarabel and SCS as fallbacks); A_r starts at A and is replaced by the Taylor
model's prediction for a few rounds per iteration,
keeping the best predicted ρ (:class:`BMIStep`). ``joint`` moves X inside each LMI, its
moves of W and γ bounded to keep the linearization honest; by default X = 0 and W is only
alternated between rounds, which takes longer steps where the Taylor model holds.
:class:`SpectralStep` is the comparison subproblem: the smallest ρ of the Taylor model
itself. Then (:mod:`~hybridstab.design.trust_region`, the loop):

* steps live in a scaled, reduced coordinate Δp = S B Δc: S scales the parameters so that
  ‖Δc‖ means something (ε enters L as 1/ε and is moved through log ε), and B is an
  orthonormal basis of the directions the sensitivities actually move A in (S H for any
  invertible S, and H + a cᵀ, give the same loop, so most directions of H do not); the
  trust region ‖Δc‖ ≤ r bounds the step;
* w = w0/ρ(A)², so the trade-off between γ and ‖Δc‖² follows the spectral radius down
  (with a fixed w the weight of ‖Δc‖² takes over as ρ falls);
* every step is checked on the TRUE A(p + Δp) from the nonlinear model: accepted only if
  the spectral radius falls (and ``admissible(p)`` holds, e.g. the decoupling matrix stays
  well conditioned, and with ``max_growth`` the transient growth stays below it);
  otherwise the step is re-solved on the same Taylor model in a smaller trust region;
* every accepted step is certified: the block matrix of (27) with the Lyapunov W of the
  new A (:func:`certificate`) is positive definite, checked by its smallest eigenvalue.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field

import cvxpy as cp
import numpy as np
import scipy.linalg
import scipy.optimize

from .conic import SOLVERS, solve
from .sensitivity import PassError, dominant_eigenvalues, spectral_radius
from .trust_region import (
    Attempt,
    DesignState,
    Fit,
    Proposal,
    Record,
    Subproblem,
    TaylorModel,
    Trial,
    trust_region_design,
)

#: The most SDP solves per BMI step, alternating W and Δc on the Taylor model: each
#: round's W is the Lyapunov matrix of the previous round's prediction.
INNER_ITERATIONS = 3

#: :class:`BMIStep` moves W jointly once an accepted step has kept more than this share of
#: ρ: the alternation's fixed W crawls there (RABBIT's observer without the swing femur's
#: pitch fell 0.00944 → 0.00534 in iterations 6–25, 3% each; with the switch it reached
#: 0.00524 in 11 iterations in all).
CRAWL = 0.9


def transient_growth(A: np.ndarray, steps: int = 50) -> float:
    """max over k ≤ ``steps`` of ‖Aᵏ‖₂: how much a stable but non-normal A amplifies a
    perturbation before it decays (1 for a normal contraction)."""
    worst, power = 1.0, np.eye(len(A))
    for _ in range(steps):
        power = power @ A
        worst = max(worst, float(np.linalg.norm(power, 2)))
    return worst


def lyapunov_factor(A: np.ndarray, beta: float) -> np.ndarray:
    """R with W = R Rᵀ solving (A/β) W (A/β)ᵀ − W = −I (needs ρ(A) < β). Raises
    ``numpy.linalg.LinAlgError`` where the computed W is not positive definite: W ≥ I in
    exact arithmetic, but for a strongly non-normal A with ρ(A)/β near 1 the solve loses
    all its digits."""
    W = scipy.linalg.solve_discrete_lyapunov(A / beta, np.eye(len(A)))
    W = (W + W.T) / 2
    return np.linalg.cholesky(W / np.linalg.norm(W, 2))


def certificate(A: np.ndarray) -> tuple[np.ndarray | None, float | None]:
    """Lyapunov certificate of ρ(A) < 1: (W, smallest eigenvalue of I(A, W, γ)) (paper eq.
    27, in its congruent form [[I, R⁻¹AR], [⋆, (1 − γ)I]] with W = R Rᵀ), for W the
    Lyapunov matrix of A at (ρ + β)/2, β = (1 + ρ)/2, and 1 − γ = β². Positive certifies
    V = xᵀW⁻¹x decreasing by the factor β² per step; (None, None) when ρ(A) ≥ 1 or W
    cannot be computed (:func:`lyapunov_factor`)."""
    rho = spectral_radius(A)
    if rho >= 1:
        return None, None
    beta = (1 + rho) / 2
    try:
        R = lyapunov_factor(A, (rho + beta) / 2)  # ‖R⁻¹AR‖ < (ρ + β)/2 < β: a margin
    except np.linalg.LinAlgError:
        return None, None  # stable, but no certificate computable in floating point
    M = np.linalg.solve(R, A @ R)
    n = len(A)
    block = np.block([[np.eye(n), M], [M.T, beta**2 * np.eye(n)]])
    return R @ R.T, float(np.linalg.eigvalsh(block).min())


def reduced_basis(dA: np.ndarray, scale: np.ndarray, rtol: float = 1e-6) -> np.ndarray:
    """Orthonormal B (P×r) spanning the scaled parameter directions that move A."""
    M = (dA * scale[:, None, None]).reshape(len(dA), -1)
    _, s, Vt = np.linalg.svd(M.T, full_matrices=False)
    keep = s > rtol * s[0]
    return Vt[keep].T


def bmi_step(
    A: np.ndarray,
    dA: np.ndarray,
    radius: float,
    weight: float,
    metric: np.ndarray | None = None,
    solvers: tuple[str, ...] = SOLVERS,
    joint: bool = False,
) -> tuple[np.ndarray, float, str, float]:
    """One convex subproblem with W fixed to the Lyapunov matrix of ``metric`` (default A)
    at β = 1.02 ρ(metric): Δc, γ, solver status and the solver's time (a zero step and
    a "metric error" status where that W is not numerically positive definite)."""
    metric = A if metric is None else metric
    k, r = len(A), len(dA)
    try:
        R = lyapunov_factor(metric, 1.02 * spectral_radius(metric))
    except np.linalg.LinAlgError:
        return np.zeros(r), 0.0, "metric error: W not positive definite", 0.0
    Rinv = np.linalg.inv(R)
    M0 = Rinv @ A @ R
    Mk = (Rinv @ dA @ R).reshape(r, k * k)
    dc = cp.Variable(r)
    gamma = cp.Variable()
    delta = cp.Variable()
    M = M0 + cp.reshape(Mk.T @ dc, (k, k), order="C")
    if joint:
        # W = R (I + X) Rᵀ moves too: (Ã + D̃)(I + X) ≈ Ã + ÃX + D̃ and
        # (1 − γ)(I + X) ≈ (1 − γ) I + t0 X, linearized at X = 0, t0 = ‖Ã‖² (dropping the
        # products D̃X and ΔγX); ‖X‖ ≤ 1/2 keeps W positive definite.
        X = cp.Variable((k, k), symmetric=True)
        t0 = float(np.linalg.norm(M0, 2) ** 2)
        lmi = cp.bmat(
            [[np.eye(k) + X, M + M0 @ X], [(M + M0 @ X).T, (1 - gamma) * np.eye(k) + t0 * X]]
        )
        # The dropped ΔγX is small only while 1 − γ stays near t0: bound both.
        extra = [cp.norm(X, 2) <= 0.5, 1 - gamma >= 0.25 * t0, 1 - gamma <= 2 * t0]
    else:
        lmi = cp.bmat([[np.eye(k), M], [M.T, (1 - gamma) * np.eye(k)]])
        extra = []
    constraints = [
        *extra,
        (lmi + lmi.T) / 2 >> 0,
        cp.sum_squares(dc) <= delta,
        cp.norm(dc) <= radius,
    ]
    problem = cp.Problem(cp.Minimize(-weight * gamma + delta), constraints)
    status, seconds = solve(problem, solvers)
    if status.startswith("solver error") or dc.value is None or gamma.value is None:
        return np.zeros(r), 0.0, status, seconds
    return np.asarray(dc.value).ravel(), float(gamma.value), status, seconds


def smooth_radius(
    A: np.ndarray, dA: np.ndarray
) -> Callable[[np.ndarray], tuple[float, np.ndarray]]:
    """Δc ↦ (a smooth maximum of the eigenvalue moduli of the Taylor model A + Σ Δc_j ∂A_j,
    its gradient): (1/s) log Σ exp(s |λ_i|), s = 30/ρ(A), which is smooth where
    eigenvalues coalesce (the maximum itself is not), with d|λ| = Re(λ̄/|λ| · yᴴ dA x / yᴴx)
    from left and right eigenvectors. It lies between ρ and ρ + log(k)/s."""
    sharp = 30.0 / max(spectral_radius(A), 1e-12)
    flat = dA.reshape(len(dA), -1)

    def value_and_gradient(dc: np.ndarray) -> tuple[float, np.ndarray]:
        M = A + (dc @ flat).reshape(A.shape)
        lam, yl, xr = scipy.linalg.eig(M, left=True, right=True)
        mod = np.abs(lam)
        w = np.exp(sharp * (mod - mod.max()))
        value = mod.max() + np.log(w.sum()) / sharp
        w /= w.sum()
        # yᴴ dA_j x / yᴴx for every j and eigenvalue, weighted.
        num = np.einsum("ai,jai->ji", yl.conj(), dA @ xr)
        den = np.einsum("ai,ai->i", yl.conj(), xr)
        phase = np.where(mod > 0, lam.conj() / np.where(mod > 0, mod, 1.0), 0.0)
        grad = np.real(num / den * phase) @ w
        return float(value), grad

    return value_and_gradient


def spectral_step(A: np.ndarray, dA: np.ndarray, radius: float) -> tuple[np.ndarray, str, float]:
    """The comparison method: minimize :func:`smooth_radius` of the Taylor model over
    ‖Δc‖ ≤ radius (SLSQP)."""
    start = time.perf_counter()
    result = scipy.optimize.minimize(
        smooth_radius(A, dA),
        np.zeros(len(dA)),
        jac=True,
        method="SLSQP",
        constraints=[{"type": "ineq", "fun": lambda c: radius**2 - c @ c, "jac": lambda c: -2 * c}],
        options={"maxiter": 200, "ftol": 1e-10},
    )
    dc = result.x
    if dc @ dc > radius**2:
        dc *= radius / np.linalg.norm(dc)
    return (
        dc,
        "optimal" if result.success else f"slsqp: {result.message}",
        time.perf_counter() - start,
    )


@dataclass
class Iteration(Record):
    """One iteration of :func:`bmi_design` (a record of design.json's ``iterations``): the
    true ρ after it; of its last step the true and predicted ρ, whether it was accepted,
    ‖Δc‖, the trust radius, the BMI step's γ and w (None for spectral steps) and the
    solver's status; the four largest eigenvalues [re, im] of A after it; for an accepted
    step the smallest eigenvalue of its certificate (None when ρ ≥ 1) and its transient
    growth (stable steps); seconds by part, and why the last step was rejected."""

    index: int
    rho: float
    rho_predicted: float
    rho_trial: float
    accepted: bool
    step_norm: float
    radius: float
    gamma: float | None
    weight: float | None
    solver_status: str
    dominant: list[list[float]]
    certificate_min_eig: float | None
    transient_growth: float | None = None
    seconds: dict[str, float] = field(default_factory=dict)
    note: str = ""


@dataclass(frozen=True)
class BMIStep:
    """The BMI subproblem: up to ``INNER_ITERATIONS`` solves of :func:`bmi_step` with w =
    ``weight0``/ρ(A)², each after the first with W from the previous prediction, keeping
    the step of smallest predicted ρ (ρ(A) itself when none solved). The rounds stop at
    the first one that does not lower the predicted ρ: a W that made the prediction worse
    is one the alternation has moved away from, and each round is a whole SDP solve.

    ``joint``: W moves inside each LMI (``bmi_step(joint=True)``) from the first step;
    otherwise from the first step after one that crawled (:data:`CRAWL`, read from the
    design's initial ρ ``rho0`` and the trials ``seen``, so a resumed design switches where
    the uninterrupted one did)."""

    weight0: float = 1.0
    joint: bool = False
    rho0: float = float("inf")

    def crawled(self, seen: list[Trial]) -> bool:
        """Whether an accepted step among ``seen`` kept more than :data:`CRAWL` of ρ,
        taking as accepted each trial whose true ρ is below ``rho0`` and every earlier
        one's (with ``max_growth`` a trial rejected for its growth counts too)."""
        best = self.rho0
        for trial in seen:
            if trial.true < best:
                if np.isfinite(best) and trial.true > CRAWL * best:
                    return True
                best = trial.true
        return False

    def __call__(self, model: TaylorModel, radius: float, seen: list[Trial]) -> Proposal:
        weight = self.weight0 / model.rho**2
        dc, gamma, status, seconds = np.zeros(len(model.dA)), 0.0, "not run", 0.0
        rho_pred, metric, previous = np.inf, model.A, None
        joint = self.joint or self.crawled(seen)
        for _ in range(INNER_ITERATIONS):
            dc_new, gamma_new, status_new, sdp = bmi_step(
                model.A, model.dA, radius, weight, metric=metric, joint=joint
            )
            seconds += sdp
            if status_new not in ("optimal", "optimal_inaccurate"):
                status = status if previous is not None else status_new
                break
            metric = model.A_model(dc_new)
            rho_new = spectral_radius(metric)
            if not rho_new < rho_pred:  # also a NaN prediction
                break
            dc, gamma, status, rho_pred = dc_new, gamma_new, status_new, rho_new
            if previous is not None and np.linalg.norm(dc_new - previous) < 1e-6:
                break
            previous = dc_new
        predicted = rho_pred if np.isfinite(rho_pred) else model.rho
        return Proposal(dc, predicted, status, seconds, gamma=gamma, weight=weight)


class SpectralStep:
    """The spectral subproblem: :func:`spectral_step`, its prediction the ρ of the Taylor
    model after the step."""

    def __call__(self, model: TaylorModel, radius: float, seen: list[Trial]) -> Proposal:
        dc, status, seconds = spectral_step(model.A, model.dA, radius)
        return Proposal(dc, spectral_radius(model.A_model(dc)), status, seconds)


@dataclass(frozen=True)
class SpectralRadius:
    """The objective ρ(A(p)) (see the module docstring): ``evaluate(p)`` → the true A(p),
    ``sensitivity(p)`` → (A(p), ∂A/∂p stack (P, k, k)), ``scale(p)`` → the scales S (P,),
    ``admissible(p)`` → "" or why p is not; ``max_growth`` rejects stable steps whose A
    amplifies perturbations more than that (:func:`transient_growth`) before they decay."""

    evaluate: Callable[[np.ndarray], np.ndarray]
    sensitivity: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]]
    scale: Callable[[np.ndarray], np.ndarray]
    admissible: Callable[[np.ndarray], str]
    max_growth: float | None = None
    name = "ρ"
    seconds_key = "true_rho"

    def model(self, p: np.ndarray) -> TaylorModel:
        A, dA = self.sensitivity(p)
        rho, S = spectral_radius(A), self.scale(p)
        B = reduced_basis(dA, S)
        return TaylorModel(p, rho, rho, A, np.tensordot(B * S[:, None], dA, axes=(0, 0)), S, B)

    def attempt(self, model: TaylorModel, proposal: Proposal, radius: float) -> Attempt:
        """Accepted when the true ρ falls below the model's point's, the point is
        admissible and (with ``max_growth``) a stable A's growth stays at most that."""
        start = time.perf_counter()
        p = model.point(proposal.dc)
        note = self.admissible(p)
        rho, A = np.inf, None
        if not note and proposal.size > 0:
            try:
                A = self.evaluate(p)
                rho = spectral_radius(A)
            except PassError as exc:  # a trial the integrator cannot follow is rejected
                note = f"not integrable: {exc}"
        accepted = rho < model.value
        if A is not None and accepted and self.max_growth is not None and rho < 1:
            growth = transient_growth(A)
            if growth > self.max_growth:
                accepted, note = False, f"transient growth {growth:.3g} > {self.max_growth:g}"
        trial = Trial(radius, float(proposal.predicted), float(rho))
        return Attempt(proposal, p, trial, bool(accepted), note, time.perf_counter() - start,
                       float(rho), A)  # fmt: skip

    def fit(self, model: TaylorModel, trial: Trial) -> Fit:
        """By the true fall of ρ against a predicted fall: "good" from 3/4 of it, "poor"
        under 1/4 of it, "fair" otherwise and where no fall was predicted."""
        predicted, actual = model.value - trial.predicted, model.value - trial.true
        if predicted > 0 and actual >= 0.75 * predicted:
            return "good"
        if predicted > 0 and actual < 0.25 * predicted:
            return "poor"
        return "fair"

    def record(
        self, index: int, model: TaylorModel, attempts: list[Attempt], value: float,
        seconds: dict,
    ) -> Iteration:  # fmt: skip
        last = attempts[-1]
        A = model.A
        cert = growth = None
        if last.accepted:
            if last.A is None:
                raise ValueError("an accepted step without its true A")
            A = last.A
            cert = certificate(A)[1]
            growth = transient_growth(A) if last.rho < 1 else None
        return Iteration(
            index=index,
            rho=value,
            rho_predicted=last.proposal.predicted,
            rho_trial=last.trial.true,
            accepted=last.accepted,
            step_norm=last.proposal.size,
            radius=last.trial.radius,
            gamma=last.proposal.gamma,
            weight=last.proposal.weight,
            solver_status=last.proposal.status,
            dominant=[[float(v.real), float(v.imag)] for v in dominant_eigenvalues(A)],
            certificate_min_eig=cert,
            transient_growth=growth,
            seconds=seconds,
            note=last.note,
            trials=[a.trial for a in attempts],
        )


def bmi_design(
    evaluate: Callable[[np.ndarray], np.ndarray],
    sensitivity: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]],
    p0: np.ndarray,
    scale: Callable[[np.ndarray], np.ndarray],
    *,
    target: float,
    max_iter: int = 20,
    radius: float = 0.3,
    weight0: float = 1.0,
    admissible: Callable[[np.ndarray], str] = lambda p: "",
    resume: DesignState[Iteration] | None = None,
    checkpoint: Callable[[DesignState[Iteration]], None] = lambda state: None,
    progress: Callable[[Iteration], None] = lambda it: None,
    min_radius: float = 1e-4,
    method: str = "bmi",
    joint: bool = False,
    max_growth: float | None = None,
) -> DesignState[Iteration]:
    """Minimize ρ(A(p)) from p0 (or from ``resume``) with :class:`BMIStep` (``method``
    "bmi") or :class:`SpectralStep` ("spectral") steps until ρ ≤ ``target``, ``max_iter``
    iterations, or a trust region below ``min_radius`` (first trust radius ``radius``);
    the arguments as for :class:`SpectralRadius` and
    :func:`~hybridstab.design.trust_region.trust_region_design`."""
    if method not in ("bmi", "spectral"):
        raise ValueError(f"method: expected 'bmi' or 'spectral', got {method!r}")
    objective = SpectralRadius(evaluate, sensitivity, scale, admissible, max_growth)
    if resume is None:
        p0 = np.asarray(p0, dtype=float)
        resume = DesignState(p0, spectral_radius(evaluate(p0)), radius)
    steps: dict[str, Subproblem[TaylorModel]] = {
        "bmi": BMIStep(weight0, joint, rho0=resume.value_initial),
        "spectral": SpectralStep(),
    }
    return trust_region_design(
        objective, steps[method], resume, target=target, max_iter=max_iter,
        min_radius=min_radius, checkpoint=checkpoint, progress=progress,
    )  # fmt: skip
