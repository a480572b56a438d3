"""The iterative BMI algorithm of paper §V, with open-source convex solvers.

At iteration ℓ, with A = A(p^ℓ) and its sensitivities ∂A/∂p_r (``sensitivity``), the
Taylor model Â(Δp) = A + Σ_r Δp_r ∂A/∂p_r replaces A in the stability NMI (27)

    I(Â, W, γ) = [[W, Â W], [⋆, (1 − γ) W]] ≻ 0,

and the BMI (28)–(30), min −wγ + δ with ‖Δp‖² ≤ δ, is solved locally by sequential
convex programming. Around W0 = R Rᵀ, the Lyapunov matrix of a reference A_r at a decay
rate β slightly above ρ(A_r) ((A_r/β) W0 (A_r/β)ᵀ − W0 = −I), write W = R (I + X) Rᵀ:
the congruence diag(R⁻¹, R⁻¹) turns (27) into
[[I + X, (Ã + D̃)(I + X)], [⋆, (1 − γ)(I + X)]] ≻ 0 with Ã = R⁻¹AR, D̃ = R⁻¹ΔA R, which is
well scaled whatever cond(W) (the direct form failed with SCS and Clarabel in a prototype,
cond(A22) ≈ 1e20). Dropping the products D̃X and ΔγX leaves an LMI in (Δp, X, γ), solved
with Clarabel (SCS as fallback); A_r starts at A and is replaced by the Taylor model's
prediction for a few rounds per iteration, keeping the best predicted ρ. ``joint``
chooses between moving X inside each LMI and X = 0 (W only alternated between rounds).
Measured: on a random affine family (tests) X = 0 stalled at ρ = 1.53 from 3.0 where the
joint form reached 0.5; on the humanoid's observer X = 0 went from 18.6 to 0.0015 in 8
iterations where the joint form, its moves of W and γ bounded to keep the linearization
honest, took ~3× smaller steps; on the humanoid's controller both were slow (10.8 → 4.8
in 10 iterations jointly), and the spectral steps below did better.
Then:

* steps live in a scaled, reduced coordinate Δp = S B Δc: S scales the parameters so that
  ‖Δc‖ means something (ε enters L as 1/ε and is moved through log ε), and B is an
  orthonormal basis of the directions the sensitivities actually move A in (for the
  controller the 54 entries of H move A11 in only 12 directions on the humanoid: S H for
  any invertible S, and H + a cᵀ, give the same loop); the trust region ‖Δc‖ ≤ r bounds
  the step;
* w = w0/ρ(A)², so the trade-off between γ and ‖Δc‖² follows the spectral radius down
  (a fixed w stalled near ρ ≈ 0.01 in a prototype);
* every step is checked on the TRUE A(p + Δp) from the nonlinear model: accepted only if
  the spectral radius falls (and ``admissible(p)`` holds, e.g. the decoupling matrix stays
  well conditioned); otherwise the step is re-solved on the same Taylor model in a trust
  region half as large, up to ``BACKTRACKS`` times within the iteration (no new
  sensitivities); the trust region grows when the Taylor model predicted the fall well;
* every accepted step is certified: the block matrix of (27) with the Lyapunov W of the
  new A (at β = 1 once ρ < 1) is positive definite, checked by its smallest eigenvalue.

:func:`bmi_design` checkpoints its full state after every iteration through
``checkpoint(state)``; passing that state back as ``resume`` continues to the same result.
"""

from __future__ import annotations

import time
import warnings
from collections.abc import Callable
from dataclasses import asdict, dataclass, field

import cvxpy as cp
import numpy as np
import scipy.linalg
import scipy.optimize


@dataclass
class Iteration:
    """One iteration of the algorithm (times in seconds)."""

    index: int
    rho: float
    rho_predicted: float
    rho_trial: float
    accepted: bool
    step_norm: float
    radius: float
    gamma: float
    weight: float
    solver_status: str
    dominant: list
    certificate_min_eig: float | None
    transient_growth: float | None = None
    seconds: dict = field(default_factory=dict)
    note: str = ""
    trials: list = field(default_factory=list)  # [radius, predicted ρ, true ρ] per attempt


@dataclass
class DesignState:
    """Everything needed to continue a design (JSON-able but for the arrays)."""

    p: np.ndarray
    rho: float
    radius: float
    iterations: list = field(default_factory=list)
    finished: str = ""
    rho_initial: float = float("nan")

    def __post_init__(self) -> None:
        if not np.isfinite(self.rho_initial):
            self.rho_initial = self.rho

    def to_json(self) -> dict:
        return {
            "p": self.p.tolist(),
            "rho": self.rho,
            "rho_initial": self.rho_initial,
            "radius": self.radius,
            "iterations": [i if isinstance(i, dict) else asdict(i) for i in self.iterations],
            "finished": self.finished,
        }

    @classmethod
    def from_json(cls, data: dict) -> DesignState:
        return cls(
            np.array(data["p"], dtype=float),
            float(data["rho"]),
            float(data["radius"]),
            list(data["iterations"]),
            data.get("finished", ""),
            float(data.get("rho_initial", data["rho"])),
        )


#: SDP solves per step, alternating W and Δc on the Taylor model. On the humanoid's
#: observer design (ω = 20) 6, 3 and 2 gave the same first six iterates; 6 and 3 reached
#: ρ(A22) 0.00176 and 0.00198 in 8 iterations (70 s and 52 s), 2 reached 0.00455 in 7.
INNER_ITERATIONS = 3
#: Smaller steps tried within one iteration when the true ρ does not fall.
BACKTRACKS = 3


def spectral_radius(A: np.ndarray) -> float:
    return float(np.max(np.abs(np.linalg.eigvals(A))))


def transient_growth(A: np.ndarray, steps: int = 50) -> float:
    """max over k ≤ ``steps`` of ‖Aᵏ‖₂: how much a stable but non-normal A amplifies a
    perturbation before it decays (1 for a normal contraction)."""
    worst, power = 1.0, np.eye(len(A))
    for _ in range(steps):
        power = power @ A
        worst = max(worst, float(np.linalg.norm(power, 2)))
    return worst


def lyapunov_factor(A: np.ndarray, beta: float) -> np.ndarray:
    """R with W = R Rᵀ solving (A/β) W (A/β)ᵀ − W = −I (needs ρ(A) < β)."""
    W = scipy.linalg.solve_discrete_lyapunov(A / beta, np.eye(len(A)))
    W = (W + W.T) / 2
    return np.linalg.cholesky(W / np.linalg.norm(W, 2))


def certificate(A: np.ndarray) -> tuple[np.ndarray | None, float | None]:
    """Lyapunov certificate of ρ(A) < 1: (W, smallest eigenvalue of I(A, W, γ)) (paper eq.
    27, in its congruent form [[I, R⁻¹AR], [⋆, (1 − γ)I]] with W = R Rᵀ), for W the
    Lyapunov matrix of A at (ρ + β)/2, β = (1 + ρ)/2, and 1 − γ = β². Positive certifies
    V = xᵀW⁻¹x decreasing by the factor β² per step; (None, None) when ρ(A) ≥ 1."""
    rho = spectral_radius(A)
    if rho >= 1:
        return None, None
    beta = (1 + rho) / 2
    R = lyapunov_factor(A, (rho + beta) / 2)  # ‖R⁻¹AR‖ < (ρ + β)/2 < β: a margin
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


def _solve(problem: cp.Problem, solver: str) -> tuple[str, float]:
    """Solve with ``solver``, SCS as the fallback when the interior point fails: (status,
    seconds)."""
    start = time.perf_counter()
    status = ""
    for name in (solver, "SCS"):
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", UserWarning)  # the status says it
                problem.solve(solver=name)
            status = str(problem.status)
            break
        except cp.SolverError as exc:
            status = f"solver error ({name}): {str(exc)[:60]}"
    return status, time.perf_counter() - start


def _finished(state: DesignState, target: float, max_iter: int, min_radius: float, what: str):
    """Why a design stops before its next iteration ("" to go on); ``what`` names the
    objective (ρ, κ)."""
    if state.rho <= target:
        return f"target {what} ≤ {target:g} reached"
    if len(state.iterations) >= max_iter:
        return f"iteration cap {max_iter} reached"
    if state.radius < min_radius:
        return f"stalled: trust region below {min_radius:g}"
    return ""


def bmi_step(
    A: np.ndarray,
    dA: np.ndarray,
    radius: float,
    weight: float,
    metric: np.ndarray | None = None,
    solver: str = "CLARABEL",
    joint: bool = False,
) -> tuple[np.ndarray, float, str, float]:
    """One convex subproblem with W fixed to the Lyapunov matrix of ``metric`` (default A)
    at β = 1.02 ρ(metric): Δc, γ, solver status and the solver's time."""
    metric = A if metric is None else metric
    R = lyapunov_factor(metric, 1.02 * spectral_radius(metric))
    k, r = len(A), len(dA)
    Rinv = np.linalg.inv(R)
    M0 = Rinv @ A @ R
    Mk = np.einsum("ab,jbc,cd->jad", Rinv, dA, R).reshape(r, k * k)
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
    status, seconds = _solve(problem, solver)
    if status.startswith("solver error"):
        return np.zeros(r), 0.0, status, seconds
    if dc.value is None:
        return np.zeros(r), 0.0, status, seconds
    return np.asarray(dc.value).ravel(), float(gamma.value), status, seconds


def spectral_step(A: np.ndarray, dA: np.ndarray, radius: float) -> tuple[np.ndarray, str, float]:
    """The comparison method: minimize a smooth maximum of the eigenvalue moduli of the
    Taylor model A + Σ Δc_j ∂A_j over ‖Δc‖ ≤ radius (SLSQP), with the eigenvalue gradient
    d|λ| = Re(λ̄/|λ| · yᴴ dA x / yᴴx) from left and right eigenvectors. The smooth maximum
    (1/s) log Σ exp(s |λ_i|), s = 30/ρ, sidesteps the nonsmoothness where eigenvalues
    coalesce (it broke an L-BFGS line search in a prototype)."""
    rho0 = spectral_radius(A)
    sharp = 30.0 / max(rho0, 1e-12)
    flat = dA.reshape(len(dA), -1)

    def value_and_gradient(dc: np.ndarray) -> tuple[float, np.ndarray]:
        M = A + (dc @ flat).reshape(A.shape)
        lam, yl, xr = scipy.linalg.eig(M, left=True, right=True)
        mod = np.abs(lam)
        w = np.exp(sharp * (mod - mod.max()))
        value = mod.max() + np.log(w.sum()) / sharp
        w /= w.sum()
        # yᴴ dA_j x / yᴴx for every j and eigenvalue, weighted.
        num = np.einsum("ai,jab,bi->ji", yl.conj(), dA, xr)
        den = np.einsum("ai,ai->i", yl.conj(), xr)
        phase = np.where(mod > 0, lam.conj() / np.where(mod > 0, mod, 1.0), 0.0)
        grad = np.real(num / den * phase) @ w
        return float(value), grad

    start = time.perf_counter()
    result = scipy.optimize.minimize(
        value_and_gradient,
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


def _step(
    A: np.ndarray, dA: np.ndarray, radius: float, weight: float, method: str, joint: bool
) -> tuple[np.ndarray, float, str, float, float]:
    """One step on the Taylor model within ``radius``: (Δc, γ, status, predicted ρ, solver
    seconds). ``bmi`` alternates W (from the latest prediction) and Δc for up to
    ``INNER_ITERATIONS`` SDPs, keeping the smallest predicted ρ."""
    rho = spectral_radius(A)
    if method == "spectral":
        dc, status, seconds = spectral_step(A, dA, radius)
        return dc, 0.0, status, spectral_radius(A + np.einsum("r,rab->ab", dc, dA)), seconds
    dc, gamma, status, seconds = np.zeros(len(dA)), 0.0, "not run", 0.0
    rho_pred, metric, previous = np.inf, A, None
    for _ in range(INNER_ITERATIONS):
        dc_new, gamma_new, status_new, sdp = bmi_step(
            A, dA, radius, weight, metric=metric, joint=joint
        )
        seconds += sdp
        if status_new not in ("optimal", "optimal_inaccurate"):
            status = status if previous is not None else status_new
            break
        metric = A + np.einsum("r,rab->ab", dc_new, dA)
        rho_new = spectral_radius(metric)
        if rho_new < rho_pred:
            dc, gamma, status, rho_pred = dc_new, gamma_new, status_new, rho_new
        if previous is not None and np.linalg.norm(dc_new - previous) < 1e-6:
            break
        previous = dc_new
    return dc, gamma, status, (rho_pred if np.isfinite(rho_pred) else rho), seconds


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
    resume: DesignState | None = None,
    checkpoint: Callable[[DesignState], None] = lambda state: None,
    progress: Callable[[Iteration], None] = lambda it: None,
    min_radius: float = 1e-4,
    method: str = "bmi",
    joint: bool = False,
    max_growth: float | None = None,
) -> DesignState:
    """Run the algorithm (see the module docstring) until ρ ≤ ``target``, ``max_iter``
    iterations, or a trust region below ``min_radius``.

    ``evaluate(p)`` → the true A(p); ``sensitivity(p)`` → (A(p), ∂A/∂p stack (P, k, k));
    ``scale(p)`` → per-parameter scales S (P,); ``admissible(p)`` → "" or why p is not.
    ``max_growth`` rejects stable steps whose A amplifies perturbations more than that
    (:func:`transient_growth`) before they decay.
    """
    if resume is not None:
        state = resume
    else:
        state = DesignState(np.asarray(p0, dtype=float), spectral_radius(evaluate(p0)), radius)
    kept = None
    while not state.finished:
        index = len(state.iterations)
        state.finished = _finished(state, target, max_iter, min_radius, "ρ")
        if state.finished:
            break
        seconds = {}
        t0 = time.perf_counter()
        if kept is None or kept[0] != state.p.tobytes():  # after a rejection, p is the same
            kept = (state.p.tobytes(), *sensitivity(state.p))
        A, dA = kept[1], kept[2]
        seconds["sensitivities"] = time.perf_counter() - t0
        rho = spectral_radius(A)
        S = scale(state.p)
        B = reduced_basis(dA, S)
        dA_red = np.einsum("pr,pab->rab", B * S[:, None], dA)
        weight = weight0 / rho**2
        if method not in ("bmi", "spectral"):
            raise ValueError(f"method: expected 'bmi' or 'spectral', got {method!r}")
        seconds["sdp"] = seconds["true_rho"] = 0.0
        trials: list[list[float]] = []
        radius = state.radius
        # Backtracking within the iteration: the Taylor model (and so the sensitivities)
        # stays; only the step is re-solved in a smaller trust region.
        size = radius
        for attempt in range(BACKTRACKS + 1):
            if attempt:
                radius = 0.5 * min(radius, size)
            dc, gamma, status, rho_pred, sdp = _step(A, dA_red, radius, weight, method, joint)
            size = float(np.linalg.norm(dc))
            seconds["sdp"] += sdp
            step = S * (B @ dc)
            t0 = time.perf_counter()
            trial = state.p + step
            why = admissible(trial)
            rho_trial, A_trial = np.inf, None
            if not why and np.linalg.norm(dc) > 0:
                A_trial = evaluate(trial)
                rho_trial = spectral_radius(A_trial)
            seconds["true_rho"] += time.perf_counter() - t0
            accepted = rho_trial < rho
            if accepted and max_growth is not None and rho_trial < 1:
                growth = transient_growth(A_trial)
                if growth > max_growth:
                    accepted = False
                    why = f"transient growth {growth:.3g} > {max_growth:g}"
            trials.append([radius, float(rho_pred), float(rho_trial)])
            if accepted or size == 0 or radius / 2 < min_radius:
                break
        cert = growth = None
        if accepted:
            predicted, actual = rho - rho_pred, rho - rho_trial
            full_step = np.linalg.norm(dc) > 0.9 * radius
            if predicted > 0 and actual >= 0.75 * predicted and full_step:
                new_radius = 2.0 * radius
            elif predicted > 0 and actual < 0.25 * predicted:
                new_radius = 0.5 * radius
            else:
                new_radius = radius
            cert = certificate(A_trial)[1]
            growth = transient_growth(A_trial) if rho_trial < 1 else None
            state.p, state.rho = trial, rho_trial
        else:
            size = np.linalg.norm(dc)
            new_radius = 0.5 * (min(radius, size) if size > 0 else radius)
        ev = np.linalg.eigvals(A_trial if accepted else A)
        ev = ev[np.argsort(-np.abs(ev), kind="stable")][:4]
        it = Iteration(
            index=index,
            rho=state.rho,
            rho_predicted=rho_pred,
            rho_trial=float(rho_trial),
            accepted=bool(accepted),
            step_norm=float(np.linalg.norm(dc)),
            radius=radius,
            gamma=gamma,
            weight=weight,
            solver_status=status,
            dominant=[[float(v.real), float(v.imag)] for v in ev],
            certificate_min_eig=cert,
            transient_growth=growth,
            seconds=seconds,
            note=why,
            trials=trials,
        )
        state.radius = new_radius
        state.iterations.append(it)
        checkpoint(state)
        progress(it)
    checkpoint(state)
    return state


#: The smallest fraction of ``rho_max`` the Taylor model of A is held below in
#: :func:`kick_design` (before any trial has measured the model's error, and at most).
KICK_MARGIN = 0.5


@dataclass
class KickIteration:
    """One iteration of :func:`kick_design` (times in seconds); ``rho`` is ρ(A22) after
    the iteration, ``kick`` the true κ after it."""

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
    seconds: dict = field(default_factory=dict)
    note: str = ""
    # [radius, predicted κ, true κ, true ρ, the Taylor model's ρ]
    trials: list = field(default_factory=list)


def kick_step(
    A: np.ndarray,
    dA: np.ndarray,
    k: np.ndarray,
    dk: np.ndarray,
    radius: float,
    bound: float,
    solver: str = "CLARABEL",
) -> tuple[np.ndarray, str, float]:
    """min ‖k + Σ Δc_j dk_j‖ over ‖Δc‖ ≤ ``radius`` while the Taylor model of A keeps
    ‖R⁻¹ Â R‖₂ ≤ b (so ρ(Â) ≤ b), W = R Rᵀ the Lyapunov matrix of A at β = max(b,
    1.02 ρ(A)) (paper eq. 27 with the decay rate fixed): Δc, status, seconds.

    b = ``bound``; where ρ(A) is above it the step must also pull the model back below b,
    and only where that is infeasible within the radius is b = 1.02 ρ(A) (the least
    bound the unchanged A meets)."""
    floor = 1.02 * spectral_radius(A)
    R = lyapunov_factor(A, max(bound, floor))
    n, r = len(A), len(dA)
    Rinv = np.linalg.inv(R)
    M0 = Rinv @ A @ R
    Mk = np.einsum("ab,jbc,cd->jad", Rinv, dA, R).reshape(r, n * n)
    seconds = 0.0
    for b in [bound] + ([floor] if floor > bound else []):
        dc = cp.Variable(r)
        M = M0 + cp.reshape(Mk.T @ dc, (n, n), order="C")
        lmi = cp.bmat([[b * np.eye(n), M], [M.T, b * np.eye(n)]])
        problem = cp.Problem(
            cp.Minimize(cp.norm(k + dk.T @ dc)),
            [(lmi + lmi.T) / 2 >> 0, cp.norm(dc) <= radius],
        )
        status, sec = _solve(problem, solver)
        seconds += sec
        if dc.value is not None and status in ("optimal", "optimal_inaccurate"):
            return np.asarray(dc.value).ravel(), status, seconds
    return np.zeros(r), status, seconds


def model_bound(rho_max: float, trials: list[list[float]]) -> float:
    """The bound on the Taylor model's ρ in :func:`kick_step`: ``rho_max`` divided by the
    largest ratio of true to modelled ρ the trials so far have met (at least 1.02, at
    most 1/``KICK_MARGIN``, which is also the ratio assumed before the first trial).

    The eigenvalues of a near-nilpotent A22 move much faster than its Taylor model says:
    on the humanoid, steps the model kept at 0.0053 gave true ρ up to 0.0136. A bound
    that follows 1.02 ρ(A) instead lets accepted steps ratchet ρ up to ``rho_max``, where
    every longer step fails: there that refinement crept from κ 2.257 to 1.314 in 13
    iterations with ρ(A22) at 0.0052–0.0053 (0.636 after 16), against 0.1515 in 8 with
    the model held below rho_max / 2 (measured ratios above 2). Where the model is exact
    (an affine family) the ratio is 1 and the bound is nearly rho_max."""
    ratios = [t[3] / t[4] for t in trials if len(t) > 4 and np.isfinite(t[3]) and t[4] > 0]
    safety = max(ratios) if ratios else 1 / KICK_MARGIN
    return rho_max / min(max(safety, 1.02), 1 / KICK_MARGIN)


def _trials(it: KickIteration | dict) -> list:
    """An iteration's trials, whether it was run now or read back from JSON (resume)."""
    return it["trials"] if isinstance(it, dict) else it.trials


def kick_design(
    evaluate: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]],
    sensitivity: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]],
    p0: np.ndarray,
    scale: Callable[[np.ndarray], np.ndarray],
    *,
    rho_max: float,
    target: float,
    max_iter: int = 16,
    radius: float = 0.3,
    resume: DesignState | None = None,
    checkpoint: Callable[[DesignState], None] = lambda state: None,
    progress: Callable[[KickIteration], None] = lambda it: None,
    min_radius: float = 1e-3,
) -> DesignState:
    """Shrink a stable observer's first-step kick κ = ‖k(p)‖ while ρ(A(p)) ≤ ``rho_max``,
    until κ ≤ ``target``, ``max_iter`` iterations or a trust region below ``min_radius``.

    The same sequential convex scheme as :func:`bmi_design` (scaled reduced coordinates,
    trust region, backtracking, every step checked on the TRUE κ and ρ), with
    :func:`kick_step` as the subproblem. ``evaluate(p)`` → (A(p), k(p)), where k may be
    None when ρ(A(p)) > ``rho_max`` already rejects p (it is the costlier part);
    ``sensitivity(p)`` → (A, ∂A/∂p (P, n, n), k, ∂k/∂p (P, K)). The state's ``rho`` and
    ``rho_initial`` hold κ here (the objective of this design)."""
    if resume is not None:
        state = resume
    else:
        A, k = evaluate(p0)
        if spectral_radius(A) > rho_max:
            raise ValueError(
                f"kick design: ρ(A) = {spectral_radius(A):.4g} at the start is above "
                f"rho_max = {rho_max:g}; stabilize first"
            )
        state = DesignState(np.asarray(p0, dtype=float), float(np.linalg.norm(k)), radius)
    kept = None
    while not state.finished:
        index = len(state.iterations)
        state.finished = _finished(state, target, max_iter, min_radius, "κ")
        if state.finished:
            break
        seconds = {}
        t0 = time.perf_counter()
        if kept is None or kept[0] != state.p.tobytes():
            kept = (state.p.tobytes(), *sensitivity(state.p))
        A, dA, k, dk = kept[1:]
        seconds["sensitivities"] = time.perf_counter() - t0
        kick, rho = float(np.linalg.norm(k)), spectral_radius(A)
        S = scale(state.p)
        stacked = np.concatenate((dA.reshape(len(dA), -1), dk), axis=1)
        B = reduced_basis(stacked[:, :, None], S)
        BS = B * S[:, None]
        dA_red = np.einsum("pr,pab->rab", BS, dA)
        dk_red = BS.T @ dk
        seconds["sdp"] = seconds["true"] = 0.0
        trials: list[list[float]] = []
        radius = size = state.radius
        accepted, why = False, ""
        for attempt in range(BACKTRACKS + 1):
            if attempt:
                radius = 0.5 * min(radius, size)
            seen = [t for it in state.iterations for t in _trials(it)] + trials
            dc, status, sdp = kick_step(A, dA_red, k, dk_red, radius, model_bound(rho_max, seen))
            seconds["sdp"] += sdp
            size = float(np.linalg.norm(dc))
            predicted = float(np.linalg.norm(k + dk_red.T @ dc))
            modelled = spectral_radius(A + np.einsum("r,rab->ab", dc, dA_red))
            trial = state.p + S * (B @ dc)
            kick_trial = rho_trial = np.inf
            t0 = time.perf_counter()
            if size > 0:
                A_trial, k_trial = evaluate(trial)
                rho_trial = spectral_radius(A_trial)
                kick_trial = np.inf if k_trial is None else float(np.linalg.norm(k_trial))
            seconds["true"] += time.perf_counter() - t0
            accepted = kick_trial < kick and rho_trial <= rho_max
            why = "" if accepted or size == 0 else (
                f"ρ(A22) {rho_trial:.3g} > {rho_max:g}" if rho_trial > rho_max
                else f"κ did not fall ({kick_trial:.4g})"
            )  # fmt: skip
            trials.append([radius, predicted, kick_trial, rho_trial, modelled])
            if accepted or size == 0 or radius / 2 < min_radius:
                break
        if accepted:
            gain_ratio = (kick - kick_trial) / max(kick - predicted, 1e-300)
            full_step = size > 0.9 * radius
            new_radius = 2 * radius if gain_ratio >= 0.75 and full_step else (
                0.5 * radius if gain_ratio < 0.25 else radius
            )  # fmt: skip
            state.p, state.rho = trial, kick_trial
            rho = rho_trial
        else:
            new_radius = 0.5 * (min(radius, size) if size > 0 else radius)
        it = KickIteration(
            index=index,
            kick=state.rho,
            kick_predicted=predicted,
            kick_trial=float(kick_trial),
            rho=float(rho),
            rho_trial=float(rho_trial),
            accepted=bool(accepted),
            step_norm=size,
            radius=radius,
            solver_status=status,
            seconds=seconds,
            note=why,
            trials=trials,
        )
        state.radius = new_radius
        state.iterations.append(it)
        checkpoint(state)
        progress(it)
    checkpoint(state)
    return state
