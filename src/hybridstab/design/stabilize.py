"""Controller and observer designs of paper §VI-B and §VI-C as instances of the BMI loop.

* Controller: p = ξ = vec H (54 for the humanoid), from ξ0 = the actuated-coordinate
  selector; the true A11(ξ) and its exact sensitivities come from
  :class:`~hybridstab.design.sensitivity.OrbitLinearization`; a step is admissible only if
  the decoupling matrix stays invertible with condition number ≤ ``decoupling_limit``
  along the orbit (the torques u = Γ(x) grow with that condition number).
* Observer: p = (vec L0, log ε) (271), from η0 = ``control.default_gain``; ε moves through
  log ε (∂/∂log ε = ε ∂/∂ε), and the L0 entries are scaled by their RMS, so that a trust
  region on ‖Δc‖ is a relative change of the gain.
* Observer transient (beyond the paper): from a stable η, shrink the first step's kick
  κ(η) = ‖K(ξ, η) E‖ (``OrbitLinearization.kick``) while ρ(A22) stays ≤ its target. Why:
  ρ(A22) says how fast e dies step to step, not how hard it pushes the plant while dying,
  and a large first push can make a walk slip before the error has died; ‖K e‖ is the
  first-order first-step section error of the nonlinear loop (``OrbitLinearization.kick``).
  The directions E (:func:`kick_directions`):

  - "paper": the velocity errors in proportion to the orbit's post-impact velocities
    (E = [0; diag q̇*(0⁺)]), so the paper's 90% error e0 = 0.9 E 1 is among the directions
    weighed;
  - "velocity": the robustness study's own errors, E_W = E90 [0; I] with E90 = ‖e0‖ the
    paper's error norm: for e uniform on the sphere of radius E90 in the velocity
    subspace, E[e eᵀ] = E_W E_Wᵀ / nq, so E‖K e‖² = ‖K E_W‖_F² / nq (the Frobenius norm is
    √nq times the RMS first-step kick) and max ‖K e‖ = ‖K E_W‖₂ (the spectral norm is the
    worst one).

  The norm is Frobenius or spectral (``kick.KickNorm``). With a ``horizon`` N > 0 the kick
  is followed through the controller's next N steps: κ_N = ‖G K E‖ with G K e = (K e,
  A11 K e, …, A11ᴺ K e) (:func:`walk_propagator`), the first-order section errors of the
  walk's first N + 1 steps, a finite-horizon H2 norm from the estimation error to the
  plant's section deviation. Why: A11 is non-normal (max‖A11ᵏ‖ in the hundreds for
  ρ(A11) < 0.76), so a small first kick in a direction that A11 amplifies still grows
  for several steps before it dies, and a walk can fall in that growth.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Literal

import numpy as np

from ..control.constraints import ControlError, NominalOrbit, unvec, vec
from ..control.observer import ObserverGain
from ..control.start import contact_excess
from ..hybrid import numeric
from .bmi import Iteration, bmi_design
from .kick import KickIteration, KickNorm, KickNormName, PeakNorm, RadiusStep, kick_design
from .sensitivity import OrbitLinearization, computed, spectral_radius
from .trust_region import DesignState

#: The observer designs' bound on ρ(A22): the paper's designed value (§VI-C).
OBSERVER_TARGET = 0.0053
#: The controller designs' bound on ρ(A11): the paper's designed value (§VI-B).
CONTROLLER_TARGET = 0.76
#: The largest condition number of the decoupling matrix along the orbit a design admits.
DECOUPLING_LIMIT = 2e3


def decoupling_check(nominal: NominalOrbit, limit: float) -> Callable[[np.ndarray], str]:
    """ξ ↦ why H(ξ) is not admissible ("" if it is): the decoupling matrix must stay
    invertible along the orbit with condition number ≤ ``limit``."""

    def admissible(p: np.ndarray) -> str:
        try:
            nominal.check_decoupling(unvec(p, nominal.m), count=51, limit=limit)
        except ControlError as exc:
            return str(exc)
        return ""

    return admissible


def design_controller(
    lin: OrbitLinearization,
    H0: np.ndarray,
    *,
    target: float = CONTROLLER_TARGET,
    max_iter: int = 10,
    decoupling_limit: float = DECOUPLING_LIMIT,
    weight0: float = 500.0,
    radius: float = 0.6,
    **options,
) -> DesignState[Iteration]:
    """Stabilize A11 from H0; the state's ``p`` is ξ = vec H.

    The first trust region ``radius`` is in ξ, whose entries are O(1): large enough to
    reach the target in few iterations, small enough that the first steps stay where the
    Taylor model of A11 holds."""
    nominal: NominalOrbit = lin.nominal
    m = nominal.m

    admissible = decoupling_check(nominal, decoupling_limit)

    def sensitivity(p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        result = lin.controller(unvec(p, m))
        return result.A11, computed(result.dA11, "dA11")

    return bmi_design(
        lambda p: lin.controller(unvec(p, m), sensitivities=False).A11,
        sensitivity,
        vec(H0),
        lambda p: np.ones_like(p),
        target=target,
        max_iter=max_iter,
        admissible=admissible,
        weight0=weight0,
        radius=radius,
        **options,
    )


def observer_parameters(gain: ObserverGain) -> np.ndarray:
    """The design coordinates (vec L0, log ε) of a gain."""
    return np.append(gain.L0.reshape(-1, order="F"), np.log(gain.eps))


def observer_scale(p: np.ndarray) -> np.ndarray:
    """Step scales of (vec L0, log ε): the RMS of L0's entries, and 1 for log ε."""
    S = np.full(p.size, float(np.sqrt(np.mean(p[:-1] ** 2))) or 1.0)
    S[-1] = 1.0
    return S


def observer_gain(p: np.ndarray, n: int) -> ObserverGain:
    return ObserverGain.from_eta(np.append(p[:-1], np.exp(p[-1])), n)


def design_observer(
    lin: OrbitLinearization,
    gain0: ObserverGain,
    *,
    target: float = OBSERVER_TARGET,
    max_iter: int = 25,
    **options,
) -> DesignState[Iteration]:
    """Stabilize A22 from gain0; the state's ``p`` is (vec L0, log ε)."""
    n = lin.n

    def sensitivity(p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        gain = observer_gain(p, n)
        result = lin.observer(gain)
        dA = computed(result.dA22, "dA22").copy()
        dA[-1] *= gain.eps  # ∂/∂log ε
        return result.A22, dA

    return bmi_design(
        lambda p: lin.observer(observer_gain(p, n), sensitivities=False).A22,
        sensitivity,
        observer_parameters(gain0),
        observer_scale,
        target=target,
        max_iter=max_iter,
        **options,
    )


#: The kick's directions E (see the module docstring).
KickDirections = Literal["paper", "velocity"]
KICK_DIRECTIONS: tuple[KickDirections, ...] = ("paper", "velocity")

#: The paper's initial velocity estimation error (every velocity estimate 90% low).
PAPER_VELOCITY_ERROR = 0.9


def paper_error_norm(lin: OrbitLinearization) -> float:
    """E90 = ‖e0‖ of the paper's walk, e0 = 0.9 (0, q̇*(0⁺))."""
    return PAPER_VELOCITY_ERROR * float(np.linalg.norm(lin.x0[lin.nq :]))


def kick_directions(lin: OrbitLinearization, which: KickDirections = "paper") -> np.ndarray:
    """E (n × nq): for "paper" [0; diag q̇*(0⁺)], the velocity errors in proportion to the
    post-impact velocities of the orbit; for "velocity" E90 [0; I], the velocity subspace's
    unit directions at the paper's error norm."""
    if which not in KICK_DIRECTIONS:
        raise ValueError(f"kick directions: expected one of {KICK_DIRECTIONS}, got {which!r}")
    E = np.zeros((lin.n, lin.nq))
    if which == "paper":
        E[lin.nq :] = np.diag(lin.x0[lin.nq :])
    else:
        E[lin.nq :] = paper_error_norm(lin) * np.eye(lin.nq)
    return E


#: The steps of A11 the default transient refinement follows the kick through.
KICK_HORIZON = 20


def walk_propagator(lin: OrbitLinearization, H: np.ndarray, horizon: int) -> np.ndarray:
    """G with G K e = (K e, A11 K e, …, A11ᴺ K e) stacked, N = ``horizon`` (A11 of H on
    T_x*S acts on the tangent coordinates liftᵀ K e, which keep the norm because K e lies
    in T_x*S): the first-order section errors of the walk's first N + 1 steps from an
    estimation error e. ``horizon`` 0: G = I."""
    blocks = [np.eye(lin.n)]
    if horizon > 0:
        A11 = lin.controller(H, sensitivities=False).A11
        P = lin.lift.T
        for _ in range(horizon):
            P = A11 @ P
            blocks.append(P)
    return np.vstack(blocks)


def kick_measures(
    lin: OrbitLinearization, H: np.ndarray, gain: ObserverGain, horizon: int = KICK_HORIZON
) -> dict[str, float]:
    """The kicks of (ξ, η), each from the one K: ``paper`` ‖K E‖_F of the paper's E,
    ``paper_direction`` ‖K e0‖ (the paper's walk's own first-order first-step section
    error), over the study's velocity errors of norm E90 ``velocity_frobenius`` ‖K E_W‖_F,
    ``velocity_rms`` ‖K E_W‖_F/√nq (the RMS kick) and ``velocity_spectral`` ‖K E_W‖₂ (the
    worst kick); followed through ``horizon`` steps of A11 (:func:`walk_propagator`):
    ``paper_walk`` ‖G K E‖_F, ``paper_direction_peak`` the largest first-order section error
    of the paper's walk, maxⱼ ‖A11ʲ K e0‖, and ``velocity_walk_spectral`` ‖G K E_W‖₂."""
    K = lin.kick(H, gain, sensitivities=False).K
    Ep, Ew = kick_directions(lin, "paper"), kick_directions(lin, "velocity")
    G = walk_propagator(lin, H, horizon)
    e0 = Ep @ np.full(lin.nq, PAPER_VELOCITY_ERROR)
    sections = (G @ K @ e0)[lin.n :].reshape(horizon, lin.n - 1)
    frobenius = float(np.linalg.norm(K @ Ew))
    return {
        "paper": float(np.linalg.norm(K @ Ep)),
        "paper_direction": float(np.linalg.norm(K @ e0)),
        "velocity_frobenius": frobenius,
        "velocity_rms": frobenius / np.sqrt(lin.nq),
        "velocity_spectral": float(np.linalg.norm(K @ Ew, 2)),
        "paper_walk": float(np.linalg.norm(G @ K @ Ep)),
        "paper_direction_peak": max(
            float(np.linalg.norm(K @ e0)), *np.linalg.norm(sections, axis=1).tolist()
        ),
        "velocity_walk_spectral": float(np.linalg.norm(G @ K @ Ew, 2)),
    }


def design_observer_transient(
    lin: OrbitLinearization,
    H: np.ndarray,
    gain0: ObserverGain,
    *,
    rho_max: float = OBSERVER_TARGET,
    target: float = 0.2,
    max_iter: int = 16,
    directions: KickDirections = "paper",
    norm: KickNormName = "frobenius",
    horizon: int = 0,
    **options,
) -> DesignState[KickIteration]:
    """Shrink κ(η) = ‖G K E‖ (E of ``directions``, the ``norm`` Frobenius or spectral, G of
    :func:`walk_propagator` for ``horizon`` steps of H's A11) from a stable gain0 keeping
    ρ(A22) ≤ ``rho_max`` (see the module docstring); the state's ``p`` is (vec L0, log ε)
    and its ``value`` is κ. H stays fixed, so G does too and κ is G applied to K."""
    n = lin.n
    E = kick_directions(lin, directions)
    G = walk_propagator(lin, H, horizon)

    def evaluate(p: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        # The observer's own pass (one block of Φ where the kick's has two) screens ρ(A22)
        # first: most rejected trials fail on ρ.
        gain = observer_gain(p, n)
        A22 = lin.observer(gain, sensitivities=False).A22
        if spectral_radius(A22) > rho_max:
            return A22, None
        return A22, (G @ lin.kick(H, gain, sensitivities=False).K @ E).reshape(-1)

    def sensitivity(p: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        gain = observer_gain(p, n)
        kick = lin.kick(H, gain)
        dA, dK = computed(kick.dA22, "dA22").copy(), computed(kick.dK, "dK").copy()
        dA[-1] *= gain.eps  # ∂/∂log ε
        dK[-1] *= gain.eps
        dk = (G @ (dK @ E)).reshape(len(dK), -1)
        return kick.A22, dA, (G @ kick.K @ E).reshape(-1), dk

    return kick_design(
        evaluate,
        sensitivity,
        observer_parameters(gain0),
        observer_scale,
        rho_max=rho_max,
        target=target,
        max_iter=max_iter,
        norm=KickNorm(norm, E.shape[1]),
        **options,
    )


#: The controller's start refinement: how many velocity errors it weighs, their seed (not
#: a robustness study's default, so that a study tests errors the design never saw), the
#: friction coefficient of the walks' contact check, and the smooth excess's margin and
#: width (in units of the robot's weight).
START_ERRORS = 300
START_SEED = 20261222
START_MU = 0.6
START_MARGIN = 0.03
START_WIDTH = 0.02
#: κ at which the start refinement stops early (in practice its iteration cap ends it).
START_TARGET = 0.05


def start_errors(x0: np.ndarray, count: int = START_ERRORS, seed: int = START_SEED) -> np.ndarray:
    """Velocity estimation errors e (count × n) for the start refinement from x0 = Δ(x*):
    uniform random directions of the velocity subspace, norms uniform in [0.3, 1] × E90
    (E90 = ‖e0‖ of the paper's 90% error at x0), so that the refinement weighs the errors
    of the robustness study's half and whole paper norm and those between."""
    rng = np.random.default_rng(seed)
    n = len(x0)
    nq = n // 2
    e90 = PAPER_VELOCITY_ERROR * float(np.linalg.norm(x0[nq:]))
    errors = np.zeros((count, n))
    errors[:, nq:] = rng.standard_normal((count, nq))
    errors /= np.linalg.norm(errors, axis=1)[:, None]
    return errors * e90 * rng.uniform(0.3, 1.0, (count, 1))


def start_excess(g: np.ndarray, dg: np.ndarray | None = None):
    """k = w softplus((g + margin)/w) per error (and ∂k = σ((g + margin)/w) ∂g): ≈ 0 where
    the first instant's contact excess g (``control.start.contact_excess``) is well below
    −margin, ≈ g + margin where the contact breaks; ‖k‖ is the start refinement's κ."""
    z = (g + START_MARGIN) / START_WIDTH
    k = START_WIDTH * np.logaddexp(0.0, z)
    if dg is None:
        return k, None
    return k, dg * (0.5 * (1.0 + np.tanh(0.5 * z)))[:, None]


def design_controller_start(
    lin: OrbitLinearization,
    H0: np.ndarray,
    *,
    rho_max: float = CONTROLLER_TARGET,
    target: float = START_TARGET,
    max_iter: int = 12,
    radius: float = 0.15,
    decoupling_limit: float = DECOUPLING_LIMIT,
    errors: np.ndarray | None = None,
    **options,
) -> DesignState[KickIteration]:
    """The controller's start refinement (beyond the paper): from a stable H0, shrink κ =
    ‖k(ξ)‖ of :func:`start_excess` over the velocity errors ``errors`` (default
    :func:`start_errors`) while ρ(A11) stays ≤ ``rho_max`` and the decoupling matrix
    admissible; the state's ``p`` is ξ = vec H and its ``value`` κ. Why: whatever the
    observer, the first torque Γ(x̂0) comes from the controller alone (see
    ``control.start``), and on the main job's design it breaks the stance foot's contact
    for most of the robustness study's falls. Subproblem: :class:`~.kick.RadiusStep` (A11's
    Taylor model holds over the trust region)."""
    nominal: NominalOrbit = lin.nominal
    m, robot, x0 = nominal.m, nominal.robot, lin.x0
    E = start_errors(x0) if errors is None else np.asarray(errors, dtype=float)
    base = numeric(nominal.closed_loop(H0))  # its numbers change with H per evaluation

    admissible = decoupling_check(nominal, decoupling_limit)

    def excess(p: np.ndarray, derivative: bool):
        loop = base.with_constraints(H=unvec(p, m))
        return start_excess(*contact_excess(loop, robot, x0, E, START_MU, derivative))

    def evaluate(p: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        A11 = lin.controller(unvec(p, m), sensitivities=False).A11
        return A11, excess(p, False)[0]

    def sensitivity(p: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        result = lin.controller(unvec(p, m))
        k, dk = excess(p, True)
        return result.A11, computed(result.dA11, "dA11"), k, dk.T

    return kick_design(
        evaluate, sensitivity, vec(H0), lambda p: np.ones_like(p), rho_max=rho_max,
        target=target, max_iter=max_iter, radius=radius, step=RadiusStep(rho_max),
        admissible=admissible, **options,
    )  # fmt: skip


#: The steps of A11 the H2 refinement follows each input through (ρ(A11) ≤ 0.76 leaves
#: 0.76⁶⁰ ≈ 7e-8 of a unit input after them, times the transient growth).
H2_HORIZON = 60
#: The H2 refinement's inputs: the next foothold's height ("ground", per metre) and a
#: pre-impact deviation in every tangent direction of the section ("state", scaled by
#: ``STATE_SCALE`` = s; its section outputs sum to s² Σₖ₌₁ᴺ⁺¹ ‖A11ᵏ‖_F², which bounds
#: s² maxₖ ‖A11ᵏ‖²: a transient-growth certificate).
H2Input = Literal["ground", "state"]
H2_INPUTS: tuple[H2Input, ...] = ("ground", "state")
#: The "state" input's scale: 0.01 of a unit deviation per tangent direction, the size of
#: the ground input's response at the study's 0.01 m heights.
STATE_SCALE = 0.01
#: The weight of the first-instant reaction (per the robot's weight) beside the section
#: deviation in the H2 refinement's output: a tangential force of ~0.3 weights leaves the
#: friction cone at μ 0.6 where a section deviation of ~1 is still walked.
REACTION_WEIGHT = 3.0
#: κ at which the H2 refinement stops early: none, its iteration cap ends it.
H2_TARGET = 0.0
#: The refinement's norm of its transfer function: "h2" (:func:`h2_responses`) or "hinf"
#: (:func:`hinf_responses`, the peak over frequencies; the ground input only).
H2Norm = Literal["h2", "hinf"]
H2_NORMS: tuple[H2Norm, ...] = ("h2", "hinf")
#: The H2 refinement keeps the decoupling matrix's largest condition number along the orbit
#: within this factor of its start's: five_link_3d's refinement drove it from 1126 to 1854
#: under the absolute limit 2e3, and off the orbit the paper's walk then met a near-singular
#: one (joint speeds of 3.8e6 rad/s in step 3); held at 1200 it walks from the paper's error.
DECOUPLING_GROWTH = 1.1
#: Frequencies θ_f = π f/(F − 1) on [0, π] the "hinf" norm peaks over ([0, π] is enough:
#: G has real coefficients, G(z̄) = conj G(z)). A11's poles sit at |z| ≤ ρ(A11) ≤ 0.76, at
#: least 0.24 inside the unit circle, so |G| varies over ≳ 0.24 rad: on the humanoid's
#: designs the 129 points find the peak of 4097 to 2e-5.
HINF_FREQUENCIES = 129
#: The entries' scale of the H2 refinement's further starts (:func:`perturbed_selector`).
H2_START_SCALE = 0.05


def perturbed_selector(H0: np.ndarray, seed: int, scale: float = H2_START_SCALE) -> np.ndarray:
    """H0 plus ``scale`` × N(0, 1) entries from NumPy's default generator seeded ``seed``:
    the start of one of the H2 refinement's further controller designs. Why: which local
    design the controller's steps reach from H0 is decided by rounding (a reassociated
    product, another CPU), and the refinement from some of them stalls with ρ(A11) at its
    bound far above the κ the others reach; starting over from a few nearby H0 and keeping
    the least verified κ takes that lottery out (docs/method.md, "Several starts")."""
    return H0 + scale * np.random.default_rng(seed).standard_normal(H0.shape)


def h2_responses(A, B, first, C, horizon: int, dA=None, dB=None, dfirst=None, dC=None):
    """k = vec(first, B, C B, A B, C A B, …, C Aᴺ⁻¹ B, Aᴺ B) (N = ``horizon``): for unit
    inputs in the columns of B, the outputs of the step they act in (``first``), then per
    step the section deviation Aʲ B and the output C Aʲ B of the next step's start, so ‖k‖
    is the H2 norm of δx_{k+1} = A δx_k + B w_k with those outputs, truncated at N steps.
    With dA (r, n, n), dB (r, n, c), dfirst (r, ·, c) and dC (r, ·, n) also ∂k (r, len k),
    by the product rule along the recursion."""
    derivative = dA is not None
    P, dP = B, dB
    blocks, dblocks = [first], [dfirst]
    for j in range(horizon + 1):
        blocks.append(P)
        if derivative:
            dblocks.append(dP)
        if j == horizon:
            break
        blocks.append(C @ P)
        if derivative:
            dblocks.append(np.einsum("rab,bc->rac", dC, P) + np.einsum("ab,rbc->rac", C, dP))
            dP = np.einsum("rab,bc->rac", dA, P) + np.einsum("ab,rbc->rac", A, dP)
        P = A @ P
    k = np.concatenate([b.reshape(-1) for b in blocks])
    if not derivative:
        return k, None
    return k, np.concatenate([d.reshape(len(d), -1) for d in dblocks], axis=1)


def hinf_responses(A, B, first, C, frequencies: int = HINF_FREQUENCIES, dA=None, dB=None,
                   dfirst=None, dC=None):  # fmt: skip
    """k = the rows [Re G(z_f), Im G(z_f)], z_f = exp(iπ f/(F − 1)), f = 0 … F − 1
    (F = ``frequencies``), of the transfer function of :func:`h2_responses`' system and
    outputs for one input (B: n × 1): G(z) = [X(z); C X(z) + first], X(z) = (zI − A)⁻¹ B.
    The largest row norm is its H∞ norm on the grid (the worst gain over sinusoidal
    inputs; θ = π is a ground that alternates up and down); by Parseval, (1/π)∫₀^π ‖G‖² dθ
    is the untruncated H2 norm squared. With dA, dB, dfirst, dC (as for
    :func:`h2_responses`) also ∂k (r, len k): ∂X = (zI − A)⁻¹ (∂A X + ∂B)."""
    if B.shape[1] != 1:
        raise ValueError(f"hinf_responses: expected one input column, got {B.shape[1]}")
    n = len(A)
    z = np.exp(1j * np.pi * np.arange(frequencies) / (frequencies - 1))
    Z = z[:, None, None] * np.eye(n) - A  # (F, n, n)
    X = np.linalg.solve(Z, np.broadcast_to(B, (frequencies, *B.shape)))[..., 0]  # (F, n)
    G = np.concatenate((X, X @ C.T + first[:, 0]), axis=1)  # (F, p)
    k = np.concatenate((G.real, G.imag), axis=1).reshape(-1)
    if dA is None:
        return k, None
    rhs = np.einsum("rab,fb->fra", dA, X) + dB[:, :, 0]  # (F, r, n)
    dX = np.linalg.solve(Z[:, None], rhs[..., None])[..., 0]  # (F, r, n)
    dR = (np.einsum("rqb,fb->frq", dC, X) + np.einsum("qb,frb->frq", C, dX)
          + dfirst[:, :, 0][None])  # fmt: skip
    dG = np.concatenate((dX, dR), axis=2)  # (F, r, p)
    dk = np.concatenate((dG.real, dG.imag), axis=2).transpose(1, 0, 2)
    return k, dk.reshape(len(dA), -1)


def check_h2_norm(norm: str, inputs: tuple[str, ...]) -> H2Norm:
    """``norm`` when it is one of :data:`H2_NORMS` and fits ``inputs``; else a ValueError."""
    if norm not in H2_NORMS:
        raise ValueError(f"h2_norm: expected one of {', '.join(H2_NORMS)}, got {norm!r}")
    if norm == "hinf" and tuple(inputs) != ("ground",):
        raise ValueError(f"h2_norm: hinf takes the one input ground, got "
                         f"{','.join(inputs)} (the h2 norm takes any)")
    return norm


def check_h2_inputs(inputs: tuple[str, ...]) -> tuple[H2Input, ...]:
    """``inputs`` when they are distinct ones of :data:`H2_INPUTS`; else a ValueError."""
    if not inputs or any(i not in H2_INPUTS for i in inputs) or len(set(inputs)) < len(inputs):
        raise ValueError(f"h2_inputs: expected distinct ones of {', '.join(H2_INPUTS)}, "
                         f"got {','.join(inputs) or 'none'}")  # fmt: skip
    return inputs  # type: ignore[return-value]


def h2_inputs(lin: OrbitLinearization, inputs: tuple[H2Input, ...]) -> np.ndarray:
    """V (n × c): the pre-impact deviations of :data:`H2_INPUTS` ``inputs``, in that order
    (ground: :meth:`OrbitLinearization.ground_input`; state: ``STATE_SCALE`` × the tangent
    lift of the section)."""
    check_h2_inputs(inputs)
    columns = {"ground": lambda: lin.ground_input()[:, None],
               "state": lambda: STATE_SCALE * lin.lift}  # fmt: skip
    return np.hstack([columns[i]() for i in inputs])


def _responses(J, R: np.ndarray, lin: OrbitLinearization, V: np.ndarray, weight: float,
               norm: H2Norm, horizon: int, *derivatives):  # fmt: skip
    """k (and ∂k with ``derivatives``) of the linearization J (``lin.controller`` with
    ``inputs=V``) and first reaction R, as ``norm`` takes it."""
    first, C = weight * R @ V, weight * R @ lin.lift
    if norm == "hinf":
        return hinf_responses(J.A11, J.B, first, C, HINF_FREQUENCIES, *derivatives)
    return h2_responses(J.A11, J.B, first, C, horizon, *derivatives)


def _h2_point(lin: OrbitLinearization, H: np.ndarray, V: np.ndarray, horizon: int,
              weight: float, sensitivities: bool = False, norm: H2Norm = "h2"):  # fmt: skip
    """(A11, ∂A11, k, ∂k) of the H2 refinement at ξ = vec H for the inputs V (the
    derivatives None without ``sensitivities``); k as ``norm`` takes it
    (:func:`h2_responses` or :func:`hinf_responses`)."""
    J = lin.controller(H, sensitivities=sensitivities, inputs=V)
    R, dR = lin.first_reaction(H, sensitivities=sensitivities)
    if not sensitivities:
        return J.A11, None, _responses(J, R, lin, V, weight, norm, horizon)[0], None
    dR = weight * computed(dR, "dR")
    dA = computed(J.dA11, "dA11")
    k, dk = _responses(J, R, lin, V, weight, norm, horizon,
                       dA, computed(J.dB, "dB"), dR @ V, dR @ lin.lift)  # fmt: skip
    return J.A11, dA, k, dk


def _norm_of(norm: H2Norm) -> KickNorm | PeakNorm:
    """The refinement's κ of its k: ‖k‖, or for "hinf" the largest of the
    :data:`HINF_FREQUENCIES` rows of :func:`hinf_responses`."""
    return KickNorm() if norm == "h2" else PeakNorm(HINF_FREQUENCIES)


def h2_norm(lin: OrbitLinearization, H: np.ndarray, inputs: tuple[H2Input, ...] = ("ground",),
            horizon: int = H2_HORIZON, weight: float = REACTION_WEIGHT,
            norm: H2Norm = "h2") -> float:  # fmt: skip
    """The H2 refinement's κ at ξ = vec H in ``norm`` (see :func:`design_controller_h2`)."""
    check_h2_norm(norm, inputs)
    k = _h2_point(lin, H, h2_inputs(lin, inputs), horizon, weight, norm=norm)[2]
    return _norm_of(norm)(k)


def h2_norms(lin: OrbitLinearization, H: np.ndarray,
             inputs: tuple[H2Input, ...] = ("ground",)) -> dict[str, float]:  # fmt: skip
    """From one pass at ξ = vec H, the refinement's norms as :func:`h2_norm` gives them:
    ``h2`` (κ of the H2 form), ``section`` (its H2 norm to the section deviation alone, the
    reaction's weight 0) and, for the ground input alone, ``hinf`` (κ of the H∞ form)."""
    V = h2_inputs(lin, inputs)
    J = lin.controller(H, sensitivities=False, inputs=V)
    R = lin.first_reaction(H, sensitivities=False)[0]
    kinds: list[tuple[str, float, H2Norm]] = [("h2", REACTION_WEIGHT, "h2"),
                                             ("section", 0.0, "h2")]  # fmt: skip
    if tuple(inputs) == ("ground",):
        kinds.append(("hinf", REACTION_WEIGHT, "hinf"))
    return {name: _norm_of(norm)(_responses(J, R, lin, V, weight, norm, H2_HORIZON)[0])
            for name, weight, norm in kinds}  # fmt: skip


def design_controller_h2(
    lin: OrbitLinearization,
    H0: np.ndarray,
    *,
    inputs: tuple[H2Input, ...] = ("ground",),
    norm: H2Norm = "h2",
    weight: float = REACTION_WEIGHT,
    rho_max: float = CONTROLLER_TARGET,
    target: float = H2_TARGET,
    horizon: int = H2_HORIZON,
    max_iter: int = 8,
    radius: float = 0.15,
    decoupling_limit: float = DECOUPLING_LIMIT,
    decoupling_reference: float | None = None,
    **options,
) -> DesignState[KickIteration]:
    """The controller's H2 refinement (beyond the paper; its future work): from a stable
    H0, shrink κ = the H2 norm (:func:`h2_responses`) of the step-to-step linearization
    δx_{k+1} = A11 δx_k + B w_k from the ``inputs`` w (:func:`h2_inputs`) to the plant's
    section deviation and the stance foot's first-instant reaction of every step (per
    weight, × ``weight``: :meth:`OrbitLinearization.first_reaction`), while ρ(A11) stays
    ≤ ``rho_max`` and the decoupling matrix admissible (its condition number ≤
    ``decoupling_limit`` and within :data:`DECOUPLING_GROWTH` of ``decoupling_reference``,
    by default H0's; ``runs.DesignRun.design_h2`` holds a further start's refinement to
    the designed controller's); the state's ``p``
    is ξ = vec H and its ``value`` κ. B, the reaction and their sensitivities come with A11's
    (``OrbitLinearization.controller`` with ``inputs``). Why: ρ(A11) says how fast a
    deviation dies, not how far a stream of disturbances (a foothold height every step)
    drives the walk, nor how hard the constraints push the foot while they correct it:
    shrinking the section deviations alone doubles the reactions on the humanoid and
    fells its walks on 0.0125 m terrain. For i.i.d. inputs of variance σ², σ² κ² is the
    steady-state mean of the squared outputs. ``norm`` "hinf" takes instead the peak over
    frequencies of the same transfer function (:func:`hinf_responses`; the ground input
    only): the worst gain over periodic grounds rather than the mean over random ones.
    Subproblem: :class:`~.kick.RadiusStep`."""
    nominal: NominalOrbit = lin.nominal
    m = nominal.m
    check_h2_norm(norm, inputs)
    V = h2_inputs(lin, inputs)
    start = nominal.check_decoupling(H0, count=51, limit=decoupling_limit)
    reference = start if decoupling_reference is None else decoupling_reference
    admissible = decoupling_check(nominal, min(decoupling_limit, DECOUPLING_GROWTH * reference))

    def evaluate(p: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        A, _, k, _ = _h2_point(lin, unvec(p, m), V, horizon, weight, norm=norm)
        return A, k

    def sensitivity(p: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        return _h2_point(lin, unvec(p, m), V, horizon, weight, sensitivities=True, norm=norm)

    kick = _norm_of(norm)
    return kick_design(
        evaluate, sensitivity, vec(H0), lambda p: np.ones_like(p), rho_max=rho_max,
        target=target, max_iter=max_iter, radius=radius, step=RadiusStep(rho_max, kick),
        admissible=admissible, norm=kick, **options,
    )  # fmt: skip
