"""The compiled fixed-step walk (control/fixed_step.py) against the adaptive DOP853 walk.

RABBIT's shipped gait with ξ0 = selector and the default observer (ρ(A22) ≈ 0.0035): the
compiled vector field must be the augmented loop's, its probes the walk's checks, and its
walks the reference walks to RK4's accuracy.
"""

import casadi as ca
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hybridstab.control import NominalOrbit, selector
from hybridstab.control.fixed_step import FixedStepLoop
from hybridstab.control.observer import AugmentedLoop, default_gain
from hybridstab.control.walk import Noise, initial_estimate, walk
from hybridstab.gait.files import REFERENCE_DIR, load_gait
from hybridstab.hybrid import numeric
from hybridstab.hybrid.mechanics import window_jet

DT = 0.002


@pytest.fixture(scope="module")
def rabbit(_isolated_cache):
    gait = load_gait(REFERENCE_DIR / "rabbit")
    nominal = NominalOrbit.from_gait(gait)
    return nominal, selector(gait.robot), default_gain(nominal)


@pytest.fixture(scope="module")
def stepper(rabbit):
    nominal, H, gain = rabbit
    aug = AugmentedLoop(numeric(nominal.closed_loop(H)), gain)
    return FixedStepLoop(aug, nominal.robot, DT)


def _start(nominal, velocity_error=0.5):
    x0 = numeric(nominal.closed_loop(selector(nominal.robot))).Delta(nominal.x_star)
    return np.concatenate((x0, initial_estimate(x0, velocity_error)))


def test_the_compiled_step_follows_the_augmented_vector_field(rabbit, stepper):
    nominal = rabbit[0]
    y = _start(nominal)
    h = 1e-7
    y1, _ = stepper.step(y, h)
    F = stepper.aug.F(y)
    np.testing.assert_allclose((y1 - y) / h, F, rtol=1e-5, atol=1e-5 * np.abs(F).max())
    # Its probe is the walk's: u = Γ(x̂), the guard, θ(x̂), the plant's measurements.
    here = stepper.probe(y)
    n = nominal.robot.n
    np.testing.assert_allclose(here.u[:, 0], stepper.aug.loop.feedback(y[n:])[1], rtol=1e-10)
    assert here.s[0, 0] == pytest.approx(stepper.aug.plant.s(y[:n]), abs=1e-12)
    np.testing.assert_allclose(here.y[:, 0], stepper.aug.plant.output(y[:n])[0], atol=1e-12)
    assert here.theta[0, 0] == pytest.approx(nominal.c @ y[n : n + nominal.robot.nq])


@settings(max_examples=40, deadline=None)
@given(st.floats(-0.3, 1.3))
def test_the_window_jet_is_the_piecewise_polynomials(rabbit, fraction):
    """q_d and its first two derivatives from the symbolic window equal the polynomial's,
    inside its pieces and extrapolated past its ends."""
    reference = rabbit[0].reference
    knots, coefficients = reference.knots, reference.coefficients
    nq = coefficients.shape[2]
    first = 1
    w = min(6, len(knots) - 1 - first)
    k, c = ca.SX.sym("k", w + 1), ca.SX.sym("c", coefficients.shape[1] * nq, w)
    theta = ca.SX.sym("theta")
    fn = ca.Function("jet", [theta, k, c], [window_jet(theta, k, c, nq)])
    span = knots[first + w] - knots[first]
    at = knots[first] + fraction * span
    coef = np.stack([p.reshape(-1) for p in coefficients[first : first + w]], axis=1)
    got = np.array(fn(at, knots[first : first + w + 1], coef))
    window = type(reference)(knots[first : first + w + 1], coefficients[first : first + w])
    np.testing.assert_allclose(got, window.jet(at, 2), rtol=1e-12, atol=1e-12)


def test_the_fixed_step_walk_agrees_with_the_adaptive_one(rabbit):
    nominal, H, gain = rabbit
    exact = walk(nominal, H, gain, steps=3, velocity_error=0.5, keep=0)
    fixed = walk(nominal, H, gain, steps=3, velocity_error=0.5, keep=0, dt=DT)
    assert not exact.fell and not fixed.fell
    np.testing.assert_allclose(fixed.impact_times, exact.impact_times, atol=1e-5)
    np.testing.assert_allclose(fixed.section_error, exact.section_error, rtol=1e-3)
    np.testing.assert_allclose(fixed.peak_torque, exact.peak_torque, rtol=1e-3)
    np.testing.assert_allclose(fixed.max_friction_ratio, exact.max_friction_ratio, rtol=1e-3)
    np.testing.assert_allclose(fixed.rms_torque, exact.rms_torque, rtol=1e-3)
    # The estimate locks on in both (the default observer's ρ(A22) ≈ 0.0035).
    assert fixed.estimation_error[-1] < 1e-6 * fixed.initial_estimation_error


def test_noise_is_sampled_held_and_seeded(rabbit):
    nominal, H, gain = rabbit
    clean = walk(nominal, H, gain, steps=2, velocity_error=0.0, keep=0, dt=DT)
    # Sampled at every RK4 step without noise: only the hold's lag of dt/2 changes the walk.
    held = walk(nominal, H, gain, steps=2, velocity_error=0.0, keep=0, dt=DT,
                noise=Noise(1 / DT, 0.0))  # fmt: skip
    assert not held.fell
    np.testing.assert_allclose(held.impact_times, clean.impact_times, atol=5e-3)
    noisy = [walk(nominal, H, gain, steps=2, velocity_error=0.0, keep=0, dt=DT,
                  noise=Noise(500.0, np.radians(0.5), seed)) for seed in (1, 1, 2)]  # fmt: skip
    assert noisy[0].rms_estimation_error == noisy[1].rms_estimation_error
    assert noisy[0].rms_estimation_error != noisy[2].rms_estimation_error
    assert noisy[0].rms_estimation_error[0] > 10 * max(clean.rms_estimation_error[0], 1e-9)
    with pytest.raises(ValueError, match="noise: sampled measurements need"):
        walk(nominal, H, gain, steps=1, noise=Noise(500.0, 0.01))
    with pytest.raises(ValueError, match="rate"):
        Noise(0.0, 0.01)


def test_a_step_too_long_is_refused(rabbit, stepper):
    with pytest.raises(ValueError, match="dt: expected a step in"):
        FixedStepLoop(stepper.aug, rabbit[0].robot, 1.0)
