"""The augmented Poincaré Jacobian, the separation principle and the exact sensitivities.

RABBIT (planar, 5 DOF, one degree of underactuation) runs in seconds; one humanoid check
covers the controller sensitivities, which vanish identically on RABBIT (see below).
"""

import json
import shutil
from dataclasses import asdict

import numpy as np
import pytest

from hybridstab.cli import main
from hybridstab.control import NominalOrbit, ObserverGain, default_gain, selector, vec
from hybridstab.control.walk import initial_estimate, walk
from hybridstab.design import OrbitLinearization
from hybridstab.design.analysis import augmented_jacobian, relative_error
from hybridstab.design.kick import KICK_NORMS, KickNorm
from hybridstab.design.runs import DesignPlan
from hybridstab.design.stabilize import (
    kick_directions,
    kick_measures,
    paper_error_norm,
    walk_propagator,
)
from hybridstab.gait.files import REFERENCE_DIR, reference_gait


@pytest.fixture(scope="module")
def rabbit():
    nominal = NominalOrbit.from_gait(reference_gait("rabbit"))
    return nominal, OrbitLinearization(nominal)


@pytest.fixture(scope="module")
def rabbit_augmented(rabbit):
    nominal, _ = rabbit
    return augmented_jacobian(nominal, selector(nominal.robot), default_gain(nominal))


def test_separation_principle_holds_on_the_nonlinear_loop(rabbit, rabbit_augmented):
    """Theorem 1, from the 2n-state variational equation (nothing assumed about structure)."""
    nominal, lin = rabbit
    aug = rabbit_augmented
    assert aug.A.shape == (19, 19)
    assert aug.A21_relative_norm <= 1e-8
    assert aug.eig_union_error <= 1e-8
    # Its blocks are the along-orbit A11(ξ) and A22(η) of seed eqs. (22) and (24).
    A11 = lin.controller(selector(nominal.robot), sensitivities=False).A11
    A22 = lin.observer(default_gain(nominal), sensitivities=False).A22
    assert relative_error(A11, aug.A11) <= 1e-6
    assert relative_error(A22, aug.A22) <= 1e-6


def test_variational_jacobian_matches_finite_differences_of_the_map(rabbit, rabbit_augmented):
    nominal, _ = rabbit
    fd = augmented_jacobian(
        nominal, selector(nominal.robot), default_gain(nominal), method="finite-difference"
    )
    assert relative_error(fd.A, rabbit_augmented.A) <= 1e-5


def test_observer_sensitivities_match_central_differences(rabbit):
    nominal, lin = rabbit
    gain = default_gain(nominal, omega=8.0)  # an unstable observer: ρ(A22) ≫ 1
    exact = lin.observer(gain)
    assert exact.dA22.shape == (51, 10, 10)
    eta = gain.eta
    indices = [0, 17, 49, 50]  # two entries of L0, the last one, and ε
    fine = OrbitLinearization(nominal, tol=1e-12)
    cd = fine.central_differences("observer", eta, indices)
    for k, r in enumerate(indices):
        scale = np.abs(exact.dA22[r]).max()
        assert scale > 0
        assert np.abs(cd[k] - exact.dA22[r]).max() <= 1e-6 * scale


def test_a_kept_forward_pass_gives_the_same_sensitivities(rabbit):
    nominal, lin = rabbit
    gain = default_gain(nominal, omega=8.0)
    lin.forget()
    fresh = lin.observer(gain)
    assert fresh.timings["forward"] > 0
    lin.observer(gain, sensitivities=False)  # the design's true-ρ check, then ...
    again = lin.observer(gain)  # ... the next iteration's sensitivities at the same point
    assert again.timings["forward"] == 0.0  # reused
    assert np.array_equal(again.A22, fresh.A22) and np.array_equal(again.dA22, fresh.dA22)
    other = lin.observer(default_gain(nominal, omega=9.0), sensitivities=False)
    assert not np.allclose(other.A22, fresh.A22)  # another gain is a new pass


def test_kick_is_A12_predicts_the_first_step_and_has_exact_sensitivities(rabbit, rabbit_augmented):
    """K = Π Φ12(T*, 0) against three independent references: the 2n-state variational
    equation's A12 block (A12 = liftᵀ K D), the nonlinear first step of a walk from a
    0.1% velocity error, and central differences of K in η (measured on the humanoid:
    ≤ 1.4e-3 of the largest entry at step 1e-4, limited by the integration tolerance)."""
    nominal, lin = rabbit
    H, gain = selector(nominal.robot), default_gain(nominal)
    kick = lin.kick(H, gain)
    assert relative_error(lin.lift.T @ kick.K @ lin.D, rabbit_augmented.A12) <= 1e-6
    assert relative_error(kick.A22, lin.observer(gain, sensitivities=False).A22) <= 1e-8
    nq = nominal.robot.nq
    e0 = np.zeros(2 * nq)
    e0[nq:] = 1e-3 * lin.x0[nq:]
    first = walk(nominal, H, gain, steps=1, velocity_error=1e-3).section_error[0]
    assert first == pytest.approx(np.linalg.norm(kick.K @ e0), rel=0.02)
    eta = gain.eta
    r = 3  # an entry of L0 (ε's derivative is their weighted sum, as for A22)
    h = 1e-4 * max(1.0, abs(eta[r]))
    step = np.zeros_like(eta)
    step[r] = h
    plus, minus = (
        lin.kick(H, ObserverGain.from_eta(eta + s * step, 2 * nq), sensitivities=False).K
        for s in (1, -1)
    )
    scale = np.abs(kick.dK[r]).max()
    assert scale > 0
    assert np.abs((plus - minus) / (2 * h) - kick.dK[r]).max() <= 1e-4 * scale


def test_the_study_kick_has_exact_sensitivities_in_both_norms(rabbit):
    """κ over the robustness study's own errors (E_W = E90 [0; I], E90 the paper's error
    norm): ‖K E_W‖_F²/nq is the mean squared kick of errors uniform on that sphere and
    ‖K E_W‖₂ the largest; the gradients of both norms from the exact ∂K/∂η (the spectral
    one from the top singular pair, simple here) against central differences of the true
    κ, K re-integrated at η ± h e_r (measured: ≤ 1e-8 of the largest entry of ∇κ)."""
    nominal, lin = rabbit
    H, gain = selector(nominal.robot), default_gain(nominal, omega=20.0)  # ρ(A22) 0.0035
    nq = nominal.robot.nq
    E = kick_directions(lin, "velocity")
    e0 = lin.x0 - initial_estimate(lin.x0, 0.9)  # the paper's walk's error
    assert np.linalg.norm(E, axis=0) == pytest.approx(np.linalg.norm(e0), rel=1e-12)
    assert paper_error_norm(lin) == pytest.approx(np.linalg.norm(e0), rel=1e-12)
    assert not E[:nq].any() and np.allclose(E[nq:], paper_error_norm(lin) * np.eye(nq))
    kick = lin.kick(H, gain)
    KE = kick.K @ E
    # Errors uniform on the sphere of norm E90 in the velocity subspace.
    d = np.random.default_rng(0).standard_normal((nq, 20_000))
    errors = np.zeros((2 * nq, d.shape[1]))
    errors[nq:] = paper_error_norm(lin) * d / np.linalg.norm(d, axis=0)
    kicks = np.linalg.norm(kick.K @ errors, axis=0)
    assert np.mean(kicks**2) == pytest.approx(np.linalg.norm(KE) ** 2 / nq, rel=0.03)
    assert kicks.max() <= np.linalg.norm(KE, 2) * (1 + 1e-12)
    measures = kick_measures(lin, H, gain)
    assert measures["velocity_frobenius"] == pytest.approx(np.linalg.norm(KE), rel=1e-12)
    assert measures["velocity_spectral"] == pytest.approx(np.linalg.norm(KE, 2), rel=1e-12)
    assert measures["paper_direction"] == pytest.approx(np.linalg.norm(kick.K @ e0), rel=1e-12)
    k = KE.reshape(-1)
    dk = np.einsum("rab,bc->rac", kick.dK, E).reshape(len(kick.dK), -1)
    eta = gain.eta
    indices = [3, len(eta) - 1]  # an entry of L0, and ε
    steps = [1e-4 * max(1.0, abs(eta[r])) for r in indices]
    shifted = {}
    for r, h in zip(indices, steps, strict=True):
        for s in (1, -1):
            step = np.zeros_like(eta)
            step[r] = s * h
            gain_s = ObserverGain.from_eta(eta + step, 2 * nq)
            shifted[r, s] = (lin.kick(H, gain_s, sensitivities=False).K @ E).reshape(-1)
    for kind in KICK_NORMS:
        norm = KickNorm(kind, nq)
        assert norm(k) == pytest.approx(np.linalg.norm(KE, "fro" if kind == "frobenius" else 2))
        assert norm.gap(k) > 1e-2  # σ₁ simple: the spectral norm is differentiable
        gradient = norm.gradient(k, dk)
        scale = np.abs(gradient).max()
        for r, h in zip(indices, steps, strict=True):
            fd = (norm(shifted[r, 1]) - norm(shifted[r, -1])) / (2 * h)
            assert abs(fd - gradient[r]) <= 1e-6 * scale, (kind, r, fd, gradient[r])


def test_design_cli_refines_the_study_kick_and_records_it(tmp_path, capsys):
    """``hybridstab design --kick-directions velocity --kick-norm spectral``: design.json's
    transient says which κ it refined and holds the kicks of the final (ξ, η); κ falls,
    ρ(A22) stays ≤ 0.0053 at the final η (the true Jacobian); an unfinished refinement
    resumes only with its own κ."""
    folder = tmp_path / "rabbit"
    shutil.copytree(REFERENCE_DIR / "rabbit", folder)
    args = ["design", str(folder), "--no-controller", "--omega", "20", "--max-iter", "1",
            "--transient", "--kick-directions", "velocity", "--kick-norm", "spectral"]  # fmt: skip
    assert main(args) == 0, capsys.readouterr().err
    assert "transient  κ (velocity directions, spectral) over 20 steps " in capsys.readouterr().out
    record = json.loads((folder / "design.json").read_text())
    tr = record["transient"]
    assert (tr["directions"], tr["norm"]) == ("velocity", "spectral")
    assert tr["kick_final"] < tr["kick_initial"] and tr["rho_final"] <= 0.0053
    assert tr["horizon"] == 20
    assert tr["kicks"]["velocity_walk_spectral"] == pytest.approx(tr["kick_final"], rel=1e-9)
    assert tr["kicks"]["velocity_spectral"] <= tr["kicks"]["velocity_frobenius"]
    with np.load(folder / "design.npz") as d:
        assert np.abs(np.linalg.eigvals(d["A22"])).max() == pytest.approx(tr["rho_final"])
    tr["finished"] = ""
    (folder / "design.json").write_text(json.dumps(record))
    resume = ["design", str(folder), "--no-controller", "--no-observer", "--transient", "--resume"]
    assert main([*resume, "--kick-norm", "frobenius", "--kick-directions", "velocity"]) != 0
    assert "the unfinished refinement is of κ over velocity directions in the spectral norm" in (
        capsys.readouterr().err
    )


def test_the_first_step_kick_keeps_the_design_plans_fingerprint():
    """``reproduce`` keys its design stage by ``DesignPlan.key()``: the kick the design had
    before its options existed (paper directions, Frobenius, the first step alone) adds
    nothing to it (such run folders stay valid); another κ, the default's horizon included,
    does."""
    plan = DesignPlan(kick_horizon=0, start=True, h2=False)
    assert plan.key() == {k: v for k, v in asdict(plan).items()
                          if k not in ("kick_directions", "kick_norm", "kick_horizon", "h2",
                                       "h2_inputs", "h2_norm", "h2_starts",
                                       "max_iter_h2")}  # fmt: skip
    assert DesignPlan().key()["kick_horizon"] == 20
    robust = DesignPlan(kick_directions="velocity", kick_norm="spectral").key()
    assert (robust["kick_directions"], robust["kick_norm"]) == ("velocity", "spectral")
    with pytest.raises(ValueError, match="kick_directions"):
        DesignPlan(kick_directions="state")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="kick_horizon"):
        DesignPlan(kick_horizon=-1)


def test_the_walk_kick_predicts_the_walks_section_errors(rabbit):
    """κ over a horizon: G K e stacks the first-order section errors of the walk's first
    N + 1 steps. K e lies in T_x*S (so liftᵀ keeps its norm), the blocks match a nonlinear
    walk from a 0.1% velocity error step by step, and κ's gradient from the exact ∂K/∂η
    matches central differences of the true κ_N (K re-integrated at η ± h e_r)."""
    nominal, lin = rabbit
    H, gain = selector(nominal.robot), default_gain(nominal, omega=20.0)
    nq, horizon = nominal.robot.nq, 3
    G = walk_propagator(lin, H, horizon)
    assert G.shape == (2 * nq + horizon * (2 * nq - 1), 2 * nq)
    assert np.array_equal(walk_propagator(lin, H, 0), np.eye(2 * nq))
    kick = lin.kick(H, gain)
    e0 = lin.x0 - initial_estimate(lin.x0, 1e-3)
    Ke = kick.K @ e0
    assert np.linalg.norm(lin.lift.T @ Ke) == pytest.approx(np.linalg.norm(Ke), rel=1e-6)
    predicted = [np.linalg.norm(Ke)] + list(
        np.linalg.norm((G @ Ke)[2 * nq :].reshape(horizon, -1), axis=1)
    )
    walked = walk(nominal, H, gain, steps=horizon + 1, velocity_error=1e-3).section_error
    np.testing.assert_allclose(walked, predicted, rtol=0.03)
    E = kick_directions(lin, "paper")
    dk = np.einsum("ab,rbc,cd->rad", G, kick.dK, E).reshape(len(kick.dK), -1)
    norm = KickNorm("frobenius", nq)
    gradient = norm.gradient((G @ kick.K @ E).reshape(-1), dk)
    eta, r = gain.eta, 3
    h = 1e-4 * max(1.0, abs(eta[r]))
    step = np.zeros_like(eta)
    step[r] = h
    plus, minus = (
        norm((G @ lin.kick(H, ObserverGain.from_eta(eta + s * step, 2 * nq),
                           sensitivities=False).K @ E).reshape(-1))
        for s in (1, -1)
    )  # fmt: skip
    assert abs((plus - minus) / (2 * h) - gradient[r]) <= 1e-6 * np.abs(gradient).max()
    measures = kick_measures(lin, H, gain, horizon)
    assert measures["paper_walk"] == pytest.approx(norm((G @ kick.K @ E).reshape(-1)))


def test_rabbit_controller_family_is_degenerate(rabbit):
    """With one degree of underactuation, c·(q − q_d(θ)) ≡ 0, so H ν = 0 forces ν = 0 for
    every H with ker H ∩ c⊥ = {0}: the closed loop, hence A11, does not depend on H, and
    the exact sensitivities vanish."""
    nominal, lin = rabbit
    H0 = selector(nominal.robot)
    base = lin.controller(H0)
    assert np.abs(base.dA11).max() <= 1e-10 * np.abs(base.A11).max()
    other = lin.controller(H0 + 0.3 * np.random.default_rng(0).normal(size=H0.shape), False)
    assert relative_error(other.A11, base.A11) <= 1e-6


def test_humanoid_controller_sensitivity_matches_central_differences():
    nominal = NominalOrbit.from_gait(reference_gait("humanoid3d"))
    lin = OrbitLinearization(nominal)
    H0 = selector(nominal.robot)
    exact = lin.controller(H0)
    assert exact.A11.shape == (17, 17)
    ev = np.linalg.eigvals(exact.A11)
    assert np.min(np.abs(ev + 1.0)) < 1e-6  # the yaw eigenvalue at −1 (seed §VI-B)
    r = 1  # H[1, 0]: the torso-yaw column of the second output
    cd = OrbitLinearization(nominal, tol=1e-12).central_differences("controller", vec(H0), [r])
    scale = np.abs(exact.dA11[r]).max()
    assert scale > 1.0
    assert np.abs(cd[0] - exact.dA11[r]).max() <= 1e-6 * scale
    # Actuated columns of H do not move A11 to first order at H0 (H0 ν = 0 there).
    act = [nominal.robot.coordinates.index(a) for a in nominal.robot.desc.actuated]
    for j in act:
        assert np.abs(exact.dA11[nominal.m * j : nominal.m * (j + 1)]).max() <= 1e-9 * scale


def test_analyze_cli_writes_the_report(tmp_path, capsys):
    folder = tmp_path / "rabbit"
    shutil.copytree(REFERENCE_DIR / "rabbit", folder)
    assert main(["analyze", str(folder), "--no-fd", "--no-sensitivities", "--json"]) == 0
    printed = json.loads(capsys.readouterr().out)
    saved = json.loads((folder / "analysis.json").read_text())
    assert printed == saved
    assert saved["A11"]["shape"] == [9, 9] and saved["A22"]["shape"] == [10, 10]
    assert saved["A"]["shape"] == [19, 19]
    assert saved["A21_relative_norm"] <= 1e-8 and saved["eig_union_error"] <= 1e-8
    assert len(saved["A11"]["dominant_eigenvalues"][0]) == 2
    with np.load(folder / "analysis.npz") as data:
        assert data["A"].shape == (19, 19)


def test_analyze_cli_rejects_a_folder_without_a_gait(tmp_path, capsys):
    assert main(["analyze", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "gait.json: no such file" in err and err.count("\n") == 1
