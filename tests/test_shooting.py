"""Newton shooting stops where the integration's accuracy ends, and says so when it fails."""

import copy
import hashlib

import numpy as np
import pytest

from hybridstab import models
from hybridstab.gait.files import reference_gait
from hybridstab.hybrid import ShootingError, find_periodic_orbit, numeric, poincare_map
from hybridstab.hybrid.poincare import accuracy_floor


def jittered(system, eps):
    """The system with Δ(x) off by up to ``eps`` per state, a deterministic but non-smooth
    function of x's bits: a map whose noise, like an integrator's step-size choices, no
    Newton step can resolve below ~eps."""
    base = numeric(system)
    noisy = copy.copy(base)

    def Delta(x):
        digest = hashlib.blake2b(np.asarray(x, dtype=float).tobytes(), digest_size=8).digest()
        rng = np.random.default_rng(int.from_bytes(digest, "little"))
        return base.Delta(x) + eps * rng.uniform(-1.0, 1.0, base.n)

    noisy.Delta = Delta
    return noisy


@pytest.fixture(scope="module")
def compass():
    walker = models.load("compass-gait")
    return walker, find_periodic_orbit(walker.system, walker.fixed_point_guess)


def test_a_residual_at_the_maps_noise_is_accepted(compass):
    """Noise of 1e-11 (the integration's own order) stops the line search above tol = 1e-12
    but inside the accuracy floor: that point is the fixed point, to that accuracy."""
    walker, accurate = compass
    found = find_periodic_orbit(jittered(walker.system, 1e-11), walker.fixed_point_guess)
    floor = accuracy_floor(found.x_star, found.x_star, 1e-12, 1e-12)
    assert 1e-12 < found.residual <= floor
    assert np.linalg.norm(found.x_star - accurate.x_star) < 1e-9


def test_a_failure_says_what_was_reached_and_asked(compass):
    walker, _ = compass
    noisy = jittered(walker.system, 1e-6)  # far above the floor (≈ 4.4e-10 here)
    with pytest.raises(ShootingError) as exc:
        find_periodic_orbit(noisy, walker.fixed_point_guess)
    message = str(exc.value)
    assert "does not decrease along the Newton direction" in message
    assert "asked ≤ 1e-12; the integration's accuracy floor is ≈ 4.4e-10" in message
    with pytest.raises(ShootingError, match=r"after 1 iterations; asked ≤ 1e-12; the integ"):
        find_periodic_orbit(walker.system, walker.fixed_point_guess, max_iter=1)


def test_long_legged_compass_gait_converges():
    """`hybridstab orbit compass-gait --set a=2` stopped with "no decrease of ‖P(x) − x‖ =
    2.458e-12": the residuals came from two maps (plain and variational) of different
    accuracy."""
    walker = models.load("compass-gait", a=2.0)
    found = find_periodic_orbit(walker.system, walker.fixed_point_guess)
    assert found.residual <= 1e-11
    again = poincare_map(walker.system, found.x_star)
    assert np.linalg.norm(again.P - found.x_star) == found.residual


def test_residuals_come_from_the_plain_map():
    """The variational run's P carries the state under one error norm with Φ's n² entries
    and is less accurate (2e-10 off on the humanoid, where the plain map is within 1e-11): a
    point the plain map calls periodic to tol is returned as it is, not moved by the other
    map's error (a fresh humanoid gait then failed `analyze` with "no decrease … =
    1.034e-10")."""
    gait = reference_gait("humanoid3d")
    system, x_star = gait.controller.system, gait.x_star
    residual = float(np.linalg.norm(poincare_map(system, x_star).P - x_star))
    assert residual <= 1e-10
    found = find_periodic_orbit(system, x_star, tol=1e-10)
    assert found.iterations == 0 and found.residual == residual
    np.testing.assert_array_equal(found.x_star, x_star)


@pytest.mark.slow
def test_fresh_humanoid_gait_analyzes(tmp_path):
    """The issue's run: `gait humanoid3d --speed 0.6`, then `analyze --no-fd
    --no-sensitivities` on it (it failed in the shooting from the saved x*)."""
    from hybridstab.cli import main

    assert main(["gait", "humanoid3d", "--speed", "0.6", "--out", str(tmp_path)]) == 0
    assert main(["analyze", str(tmp_path), "--no-fd", "--no-sensitivities"]) == 0
    assert (tmp_path / "analysis.json").is_file()
