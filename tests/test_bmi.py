"""The iterative BMI algorithm: pieces on synthetic problems, and a killed design resumed."""

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import cvxpy as cp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hybridstab.design.bmi import (
    CRAWL,
    BMIStep,
    Iteration,
    bmi_design,
    bmi_step,
    certificate,
    lyapunov_factor,
    reduced_basis,
    spectral_radius,
)
from hybridstab.design.kick import (
    KICK_MARGIN,
    KickIteration,
    KickModel,
    KickNorm,
    PeakNorm,
    RadiusStep,
    kick_design,
    model_bound,
)
from hybridstab.design.sensitivity import PassError
from hybridstab.design.trust_region import DesignState, Trial
from hybridstab.gait.files import REFERENCE_DIR


def test_certificate_is_positive_exactly_for_stable_matrices():
    rng = np.random.default_rng(0)
    A = rng.normal(size=(6, 6))
    A *= 0.9 / spectral_radius(A)
    W, margin = certificate(A)
    assert margin > 0
    # The original form of seed eq. (27) with that W and 1 − γ = β² is positive definite.
    beta = (1 + 0.9) / 2
    block = np.block([[W, A @ W], [W @ A.T, beta**2 * W]])
    assert np.linalg.eigvalsh((block + block.T) / 2).min() > 0
    assert certificate(A * 1.2 / 0.9) == (None, None)


def test_lyapunov_factor_bounds_the_scaled_norm():
    rng = np.random.default_rng(1)
    A = rng.normal(size=(8, 8)) * 3
    rho = spectral_radius(A)
    R = lyapunov_factor(A, 1.02 * rho)
    assert np.linalg.norm(np.linalg.solve(R, A @ R), 2) < 1.02 * rho


def test_reduced_basis_drops_directions_that_do_not_move_A():
    rng = np.random.default_rng(2)
    base = rng.normal(size=(3, 4, 4))
    mix = rng.normal(size=(7, 3))  # 7 parameters moving A in 3 directions
    B = reduced_basis(np.einsum("pk,kab->pab", mix, base), np.ones(7))
    assert B.shape == (7, 3)
    np.testing.assert_allclose(B.T @ B, np.eye(3), atol=1e-12)


@pytest.mark.parametrize("method", ["bmi", "spectral"])
def test_design_stabilizes_an_affine_family(method):
    """A(p) = A0 + Σ p_k A_k: the Taylor model is exact, so every step is as predicted.

    (With W only alternated, not moved inside each subproblem, the BMI steps stalled at
    1.53 from 3.0 on this problem; the joint linearization reaches the target.)"""
    rng = np.random.default_rng(3)
    A0 = rng.normal(size=(5, 5))
    A0 *= 3.0 / spectral_radius(A0)
    Ak = rng.normal(size=(10, 5, 5))

    def evaluate(p):
        return A0 + np.einsum("k,kab->ab", p, Ak)

    checkpoints = []
    state = bmi_design(
        evaluate,
        lambda p: (evaluate(p), Ak),
        np.zeros(10),
        lambda p: np.ones_like(p),
        target=0.5,
        max_iter=25,
        weight0=100.0,
        method=method,
        joint=True,
        checkpoint=lambda s: checkpoints.append(s.value),
    )
    assert state.finished.startswith("target"), state.finished
    assert state.value <= 0.5
    assert spectral_radius(evaluate(state.p)) == pytest.approx(state.value)
    # Equal up to rounding, amplified where minimizing ρ makes eigenvalues coalesce: a
    # defective eigenvalue of multiplicity k moves like the k-th root of a perturbation, so
    # a rounding of A by n ε ‖A‖ can move ρ by up to (n ε ‖A‖)^(1/n) (n = 5 here: 1e-3).
    coalesced = (5 * np.finfo(float).eps * np.linalg.norm(A0, 2)) ** (1 / 5)
    for it in state.iterations:
        assert it.rho_trial == pytest.approx(it.rho_predicted, rel=5e-3, abs=coalesced)
    rhos = [it.rho for it in state.iterations]
    assert all(b <= a for a, b in zip(rhos, rhos[1:], strict=False))
    assert len(checkpoints) >= len(state.iterations)
    accepted = [it for it in state.iterations if it.accepted and it.rho < 1]
    assert all(it.certificate_min_eig > 0 for it in accepted)


def test_kick_design_shrinks_the_kick_and_keeps_rho_bounded():
    """An affine A(p) and an affine kick k(p): κ falls to the target while every accepted
    point keeps ρ(A) ≤ rho_max, on the true functions."""
    rng = np.random.default_rng(5)
    A0 = rng.normal(size=(4, 4))
    A0 *= 0.3 / spectral_radius(A0)
    Ak = 0.2 * rng.normal(size=(12, 4, 4))
    k0, G = rng.normal(size=6), rng.normal(size=(12, 6))

    def evaluate(p):
        return A0 + np.einsum("k,kab->ab", p, Ak), k0 + G.T @ p

    state = kick_design(
        evaluate,
        lambda p: (*evaluate(p)[:1], Ak, evaluate(p)[1], G),
        np.zeros(12),
        lambda p: np.ones_like(p),
        rho_max=0.5,
        target=0.05 * np.linalg.norm(k0),
        max_iter=30,  # measured: 25 (the model is held at half the ρ bound)
        radius=0.2,
    )
    assert state.finished.startswith("target"), state.finished
    A, k = evaluate(state.p)
    assert np.linalg.norm(k) == pytest.approx(state.value) and state.value < state.value_initial
    kicks = [it.kick for it in state.iterations]
    assert all(b <= a for a, b in zip(kicks, kicks[1:], strict=False))
    for it in state.iterations:
        assert it.rho <= 0.5
        if it.accepted:  # exact Taylor model: the true kick is the predicted one
            assert it.kick_trial == pytest.approx(it.kick_predicted, rel=1e-5, abs=1e-8)
    assert spectral_radius(A) <= 0.5
    # Resumed from its JSON after two iterations it retraces the same iterates.
    options = dict(rho_max=0.5, target=0.05 * np.linalg.norm(k0), radius=0.2)
    sensitivity = lambda p: (*evaluate(p)[:1], Ak, evaluate(p)[1], G)  # noqa: E731
    head = kick_design(evaluate, sensitivity, np.zeros(12), np.ones_like, max_iter=2, **options)
    saved = DesignState.from_json(json.loads(json.dumps(head.to_json())), KickIteration.from_json)
    assert saved.iterations == head.iterations  # the records themselves, trials and all
    saved.finished = ""
    resumed = kick_design(
        evaluate, sensitivity, np.zeros(12), np.ones_like, max_iter=30, resume=saved, **options
    )
    assert resumed.value == pytest.approx(state.value, rel=1e-9)
    assert len(resumed.iterations) == len(state.iterations)
    with pytest.raises(ValueError, match="stabilize first"):
        kick_design(
            evaluate, None, np.zeros(12), lambda p: np.ones_like(p), rho_max=0.1, target=0.1
        )


def test_kick_norms_and_their_gradients():
    """κ of k = vec(K E) (row-major, ``columns`` columns): Frobenius ‖k‖ and spectral σ₁,
    with gradients against central differences of κ along k(c) = k + Σ c_j dk_j; where σ₁
    is double the spectral norm has no gradient and :meth:`KickNorm.gap` says so."""
    rng = np.random.default_rng(2)
    M = rng.normal(size=(6, 4))
    k, dk = M.reshape(-1), rng.normal(size=(5, 24))
    for kind, value in (("frobenius", np.linalg.norm(M)), ("spectral", np.linalg.norm(M, 2))):
        norm = KickNorm(kind, 4)
        assert norm(k) == pytest.approx(value, rel=1e-14)
        gradient = norm.gradient(k, dk)
        h = 1e-6
        fd = [(norm(k + h * d) - norm(k - h * d)) / (2 * h) for d in dk]
        assert np.allclose(fd, gradient, rtol=1e-7, atol=1e-9)
    assert KickNorm("spectral", 4).gap(k) > 0.05 and KickNorm("frobenius", 4).gap(k) == np.inf
    double = np.zeros((6, 4))
    double[0, 0] = double[1, 1] = 2.0
    assert KickNorm("spectral", 4).gap(double.reshape(-1)) == 0.0
    with pytest.raises(ValueError, match="kick norm"):
        KickNorm("nuclear", 4)  # type: ignore[arg-type]


@settings(max_examples=30, deadline=None)
@given(
    rows=st.integers(1, 8), r=st.integers(1, 30), seed=st.integers(0, 2**31 - 1),
    kind=st.sampled_from(["frobenius", "spectral"]),
)  # fmt: skip
def test_the_subproblems_kick_expression_is_the_norm_at_every_step(rows, r, seed, kind):
    """The convex model of κ(k + dkᵀ Δc) (the Frobenius norm through dkᵀ's QR factors,
    with fewer or more directions r than entries) is κ itself at any Δc."""
    rng = np.random.default_rng(seed)
    norm = KickNorm(kind, 3)
    k, dk = rng.normal(size=3 * rows), rng.normal(size=(r, 3 * rows))
    dc = cp.Variable(r)
    expression = norm.model_expression(k, dk, dc)
    for step in (np.zeros(r), rng.normal(size=r), 1e3 * rng.normal(size=r)):
        dc.value = step
        assert expression.value == pytest.approx(norm(k + dk.T @ step), rel=1e-10, abs=1e-10)


def test_spectral_kick_design_shrinks_the_worst_kick():
    """The worst-case kick σ₁(K E) of an affine K E(p): its subproblem is the SDP of the
    spectral norm of the affine model (exact here), so κ falls to the target with accepted
    steps as predicted and ρ(A) ≤ rho_max throughout."""
    rng = np.random.default_rng(7)
    A0 = rng.normal(size=(4, 4))
    A0 *= 0.3 / spectral_radius(A0)
    Ak = 0.2 * rng.normal(size=(12, 4, 4))
    k0, G = rng.normal(size=6), rng.normal(size=(12, 6))  # K E: 3 × 2

    def evaluate(p):
        return A0 + np.einsum("k,kab->ab", p, Ak), k0 + G.T @ p

    def sensitivity(p):
        return (*evaluate(p)[:1], Ak, evaluate(p)[1], G)

    norm = KickNorm("spectral", 2)
    target = 0.05 * norm(k0)
    state = kick_design(evaluate, sensitivity, np.zeros(12), np.ones_like, rho_max=0.5,
                        target=target, max_iter=30, radius=0.2, norm=norm)  # fmt: skip
    assert state.finished.startswith("target"), state.finished
    A, k = evaluate(state.p)
    assert state.value == pytest.approx(norm(k)) and state.value_initial == norm(k0)
    assert spectral_radius(A) <= 0.5
    for it in state.iterations:
        assert it.rho <= 0.5
        if it.accepted:
            assert it.kick_trial == pytest.approx(it.kick_predicted, rel=1e-5, abs=1e-8)
    kicks = [it.kick for it in state.iterations]
    assert all(b <= a for a, b in zip(kicks, kicks[1:], strict=False))


def test_a_rejected_step_backtracks_within_the_iteration():
    """A(p) = (1 + 30‖p‖²) (A0 + Σ p_k A_k): the Taylor model is too optimistic for long
    steps, so some first tries fail on the true ρ; the iteration retries smaller steps on
    the same sensitivities instead of spending a new iteration on them."""
    rng = np.random.default_rng(5)
    A0 = rng.normal(size=(5, 5))
    A0 *= 2.0 / spectral_radius(A0)
    Ak = rng.normal(size=(6, 5, 5))
    calls = []

    def evaluate(p):
        return (1 + 30 * p @ p) * (A0 + np.einsum("k,kab->ab", p, Ak))

    def sensitivity(p):
        calls.append(p.copy())
        lin = A0 + np.einsum("k,kab->ab", p, Ak)
        return evaluate(p), (1 + 30 * p @ p) * Ak + 60 * p[:, None, None] * lin

    state = bmi_design(evaluate, sensitivity, np.zeros(6), lambda p: np.ones_like(p),
                       target=0.9, max_iter=12, radius=1.0, method="spectral")  # fmt: skip
    backtracked = [it for it in state.iterations if len(it.trials) > 1]
    assert backtracked, [it.trials for it in state.iterations]
    for it in backtracked:
        radii = [t.radius for t in it.trials]
        assert all(b < a for a, b in zip(radii, radii[1:], strict=False))
        assert all(t.true >= it.rho for t in it.trials[:-1])  # the failed tries
        assert it.radius == radii[-1]
    # One sensitivity evaluation per point visited, however many tries.
    distinct = {c.tobytes() for c in calls}
    assert len(calls) == len(distinct)
    rhos = [state.value_initial] + [it.rho for it in state.iterations]
    assert all(b <= a for a, b in zip(rhos, rhos[1:], strict=False))
    assert state.value < state.value_initial


def test_trials_the_integrator_cannot_follow_are_rejected_not_fatal():
    """A trial point whose along-orbit pass fails (PassError) is a rejected try with its
    reason, for the ρ and the kick objectives alike: the trust region shrinks and the
    design goes on from the accepted points."""
    rng = np.random.default_rng(3)
    A0 = rng.normal(size=(5, 5))
    A0 *= 3.0 / spectral_radius(A0)
    Ak = rng.normal(size=(10, 5, 5))

    def evaluate(p):
        if np.linalg.norm(p) > 0.2:  # far trials "diverge"
            raise PassError("variational equation along the orbit: step size too small")
        return A0 + np.einsum("k,kab->ab", p, Ak)

    state = bmi_design(evaluate, lambda p: (evaluate(p), Ak), np.zeros(10), np.ones_like,
                       target=0.5, max_iter=4, radius=1.0, method="spectral")  # fmt: skip
    notes = [it.note for it in state.iterations]
    assert any("not integrable" in note for note in notes), notes
    assert state.value < state.value_initial and np.linalg.norm(state.p) <= 0.2

    k0, G = rng.normal(size=6), rng.normal(size=(12, 6))
    B0 = 0.3 * A0 / spectral_radius(A0)
    Bk = 0.2 * rng.normal(size=(12, 5, 5))

    def evaluate_kick(p):
        if np.linalg.norm(p) > 0.05:
            raise PassError("kick along the orbit: step size too small")
        return B0 + np.einsum("k,kab->ab", p, Bk), k0 + G.T @ p

    state = kick_design(evaluate_kick, lambda p: (*evaluate_kick(p)[:1], Bk,
                                                  evaluate_kick(p)[1], G),
                        np.zeros(12), np.ones_like, rho_max=0.5, target=1e-3, max_iter=3,
                        radius=0.2)  # fmt: skip
    assert any("not integrable" in it.note for it in state.iterations)
    assert state.value < state.value_initial


def test_records_round_trip_through_json():
    """A state read back from its JSON is the same objects: iteration records and their
    trials, each trial the list [radius, predicted, true] (a kick trial also with the true
    and the modelled ρ; older transient records have the true ρ only)."""
    rng = np.random.default_rng(3)
    A0 = rng.normal(size=(5, 5))
    Ak = rng.normal(size=(10, 5, 5))

    def evaluate(p):
        return A0 + np.einsum("k,kab->ab", p, Ak)

    state = bmi_design(evaluate, lambda p: (evaluate(p), Ak), np.zeros(10), np.ones_like,
                       target=0.5, max_iter=3)  # fmt: skip
    data = json.loads(json.dumps(state.to_json()))
    assert data["iterations"][0]["trials"][0] == state.iterations[0].trials[0].to_json()
    assert len(data["iterations"][0]["trials"][0]) == 3
    back = DesignState.from_json(data, Iteration.from_json)
    assert back.iterations == state.iterations and isinstance(back.iterations[0], Iteration)
    assert (back.value, back.value_initial, back.radius) == (
        state.value, state.value_initial, state.radius,
    )  # fmt: skip
    assert np.array_equal(back.p, state.p)
    older = Trial.from_json([0.3, 1.2, float("inf"), 0.01])
    assert older.rho == 0.01 and older.rho_model is None
    assert older.to_json() == [0.3, 1.2, float("inf"), 0.01]
    assert model_bound(0.01, [older]) == 0.01 * KICK_MARGIN  # no model ρ: no ratio
    assert model_bound(0.01, [Trial(0.3, 1.2, 1.1, 0.006, 0.004)]) == pytest.approx(0.01 / 1.5)
    with pytest.raises(ValueError, match="3 to 5 numbers"):
        Trial.from_json([0.3, 1.2])


def _run(args, **kwargs):
    return subprocess.Popen(
        [sys.executable, "-m", "hybridstab.cli", *args],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        **kwargs,
    )


def test_a_killed_design_resumes_to_the_same_result(tmp_path):
    args = ["--no-controller", "--omega", "8", "--max-iter", "5"]
    straight, killed = tmp_path / "straight", tmp_path / "killed"
    for folder in (straight, killed):
        shutil.copytree(REFERENCE_DIR / "rabbit", folder)
    env = dict(os.environ)
    assert _run(["design", str(straight), *args], env=env).wait(timeout=600) == 0

    proc = _run(["design", str(killed), *args], env=env)
    deadline = time.time() + 600
    while time.time() < deadline:
        path = killed / "design.json"
        if path.is_file():
            done = json.loads(path.read_text()).get("observer", {}).get("iterations", [])
            if len(done) >= 2:
                break
        time.sleep(0.2)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    partial = json.loads((killed / "design.json").read_text())["observer"]
    assert not partial["finished"] and 2 <= len(partial["iterations"]) < 5
    assert _run(["design", str(killed), *args, "--resume"], env=env).wait(timeout=600) == 0

    a = json.loads((straight / "design.json").read_text())["observer"]
    b = json.loads((killed / "design.json").read_text())["observer"]
    assert a["finished"] == b["finished"]
    assert [it["rho"] for it in a["iterations"]] == pytest.approx(
        [it["rho"] for it in b["iterations"]], rel=1e-9
    )
    with np.load(straight / "design.npz") as x, np.load(killed / "design.npz") as y:
        np.testing.assert_allclose(x["eta"], y["eta"], rtol=1e-9, atol=1e-12)
    assert b["rho_final"] < b["rho_initial"]


def test_a_step_whose_lyapunov_matrix_is_lost_to_rounding_is_a_failed_step():
    # An A of a rabbit observer design with four IMUs (ρ 1.15, β 1.17) where the
    # Lyapunov solve returns a W that is not positive definite: the BMI step reports it
    # as its status (the design goes on) instead of raising.
    data = np.load(Path(__file__).parent / "data" / "lyapunov_nonnormal.npz")
    A, beta = data["A"], float(data["beta"])
    with pytest.raises(np.linalg.LinAlgError):
        lyapunov_factor(A, beta)
    dA = np.stack([np.eye(len(A)), np.ones_like(A)])
    assert np.isclose(beta, 1.02 * spectral_radius(A))  # the step's own β for this A
    dc, gamma, status, _ = bmi_step(A, dA, 0.1, 1.0)
    assert status.startswith("metric error") and not dc.any() and gamma == 0.0


def test_bmi_rounds_stop_at_the_first_that_predicts_no_better(monkeypatch):
    """BMIStep re-solves with W from its last prediction only while that lowers the
    predicted ρ, and keeps the best step."""
    import hybridstab.design.bmi as bmi
    from hybridstab.design.trust_region import TaylorModel

    A = np.diag([0.9, 0.5])
    dA = np.stack([np.diag([1.0, 0.0]), np.diag([0.0, 1.0])])
    steps = iter([np.array([-0.4, 0.0]), np.array([-0.2, 0.0]), np.array([-0.8, 0.0])])
    calls = []

    def fake_step(A, dA, radius, weight, metric=None, joint=False):
        calls.append(metric)
        return next(steps), 0.1, "optimal", 0.0

    monkeypatch.setattr(bmi, "bmi_step", fake_step)
    model = TaylorModel(np.zeros(2), 0.9, 0.9, A, dA, np.ones(2), np.eye(2))
    proposal = bmi.BMIStep()(model, 1.0, [])
    # Round 1 predicts 0.5, round 2 0.7: no third round (which would have predicted 0.5).
    assert len(calls) == 2
    np.testing.assert_array_equal(proposal.dc, [-0.4, 0.0])
    assert proposal.predicted == pytest.approx(0.5)


def test_the_bmi_step_moves_w_jointly_once_an_accepted_step_crawled():
    """The accepted trials are those below the design's initial ρ and every earlier one;
    rejected ones, however they compare with each other, do not count."""
    step = BMIStep(rho0=1.0)
    trial = lambda true: Trial(0.1, 0.0, true)  # noqa: E731
    assert not step.crawled([trial(1.2), trial(1.1)])  # two rejected trials
    assert step.crawled([trial(0.99)])  # accepted, and kept 99% of ρ0
    assert not step.crawled([trial(0.5), trial(0.7), trial(0.4)])  # 0.7 rejected
    assert step.crawled([trial(0.5), trial(0.7), trial(0.5 * CRAWL + 1e-9)])
    assert not BMIStep().crawled([trial(0.99)])  # no ρ0: the first accepted sets the base


@settings(max_examples=10, deadline=None)
@given(st.integers(0, 2**31 - 1))
def test_the_radius_step_minimizes_the_peak_norm_as_the_convex_model_does(seed):
    """For a peak norm the radius step's epigraph form (SLSQP) reaches the optimum of
    PeakNorm.model_expression (cvxpy) over the trust region, where the spectral-radius
    bound does not bind, and the model expression is the norm at any step."""
    rng = np.random.default_rng(seed)
    rows, width, r, n = 6, 4, 5, 3
    norm = PeakNorm(rows)
    k, dk = rng.normal(size=rows * width), 0.3 * rng.normal(size=(r, rows * width))
    A = 0.1 * rng.normal(size=(n, n))
    model = KickModel(np.zeros(r), norm(k), spectral_radius(A), A,
                      1e-3 * rng.normal(size=(r, n, n)), np.ones(r), np.eye(r), k, dk)  # fmt: skip
    radius = 0.5
    proposal = RadiusStep(0.76, norm)(model, radius, [])
    dc = cp.Variable(r)
    expression = norm.model_expression(k, dk, dc)
    best = cp.Problem(cp.Minimize(expression), [cp.norm(dc) <= radius]).solve()
    assert proposal.predicted == pytest.approx(best, rel=1e-5)
    assert np.linalg.norm(proposal.dc) <= radius * (1 + 1e-9)
    dc.value = proposal.dc
    assert expression.value == pytest.approx(norm(k + dk.T @ proposal.dc), rel=1e-10)
