"""The augmented Poincaré Jacobian, the separation principle and the exact sensitivities.

RABBIT (planar, 5 DOF, one degree of underactuation) runs in seconds; one humanoid check
covers the controller sensitivities, which vanish identically on RABBIT (see below).
"""

import json
import shutil

import numpy as np
import pytest

from hybridstab.cli import main
from hybridstab.control import NominalOrbit, ObserverGain, default_gain, selector, vec
from hybridstab.control.walk import walk
from hybridstab.design import OrbitLinearization
from hybridstab.design.analysis import augmented_jacobian, relative_error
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
