"""Virtual constraints H(ξ)(q − q_d(θ)) on a gait's exact orbit, and the observer loop."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hybridstab.control import (
    AugmentedLoop,
    ControlError,
    NominalOrbit,
    ObserverGain,
    default_gain,
    selector,
    to_error,
    unvec,
    vec,
)
from hybridstab.control.constraints import _content_key
from hybridstab.gait.files import reference_gait
from hybridstab.hybrid import numeric


@pytest.fixture(scope="module")
def nominal():
    return NominalOrbit.from_gait(reference_gait("rabbit"))


def test_nominal_orbits_are_kept_by_content(nominal):
    """A second load of the same gait gets the same nominal orbit; other content, not."""
    import dataclasses

    gait = reference_gait("rabbit")
    assert NominalOrbit.from_gait(gait) is nominal
    moved = dict(gait.arrays, x_star=gait.arrays["x_star"] * (1 + 1e-15))
    assert _content_key(dataclasses.replace(gait, arrays=moved), None) != _content_key(gait, None)
    assert _content_key(gait, "imu") != _content_key(gait, None)


def perturbed_H(nominal, seed=0, size=0.2):
    rng = np.random.default_rng(seed)
    H0 = selector(nominal.robot)
    return H0 + size * rng.normal(size=H0.shape)


def test_numeric_feedback_matches_the_symbolic_loop(nominal):
    loop = nominal.closed_loop(perturbed_H(nominal))
    num = numeric(loop)
    rng = np.random.default_rng(1)
    _, X = nominal.samples(7)
    for x in X:
        x = x + 1e-3 * rng.normal(size=x.size)
        F, J = num.FJ(x)
        np.testing.assert_allclose(F, np.array(loop.f(x)).ravel(), rtol=1e-10, atol=1e-10)
        h = 1e-6
        fd = np.column_stack(
            [(num.F(x + h * e) - num.F(x - h * e)) / (2 * h) for e in np.eye(x.size)]
        )
        assert np.abs(fd - J).max() <= 1e-6 * np.abs(J).max()


def test_one_call_linearization_matches_its_pieces(nominal):
    """``linearization`` (one compiled call): F and u as ``feedback``, ∂u/∂x and the
    plant's Jacobian Jp at the fixed u by central differences; and the one-call flow of the
    observer loop as the loop's pieces composed."""
    num = numeric(nominal.closed_loop(perturbed_H(nominal)))
    gain = default_gain(nominal)
    rng = np.random.default_rng(4)
    _, X = nominal.samples(5)
    h = 1e-6
    for x in X:
        x = x + 1e-3 * rng.normal(size=x.size)
        F, J, u, u_x, Jp = num.linearization(x)
        F_ref, u_ref = num.feedback(x)
        np.testing.assert_allclose(F, F_ref, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(u, u_ref, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(J, num.FJ(x)[1], rtol=1e-12, atol=1e-10)
        steps = h * np.eye(x.size)
        fd_u = np.column_stack(
            [(num.feedback(x + e)[1] - num.feedback(x - e)[1]) / (2 * h) for e in steps]
        )
        assert np.abs(fd_u - u_x).max() <= 1e-6 * np.abs(u_x).max()
        fd_p = np.column_stack(
            [(num.plant(x + e, u) - num.plant(x - e, u)) / (2 * h) for e in steps]
        )
        assert np.abs(fd_p - Jp).max() <= 1e-6 * np.abs(Jp).max()
        x_hat = x + 1e-2 * rng.normal(size=x.size)
        F_hat, u_hat = num.feedback(x_hat)
        composed = np.concatenate((
            num.plant(x, u_hat),
            F_hat + gain.L @ (num.output(x)[0] - num.output(x_hat)[0]),
        ))  # fmt: skip
        loop = AugmentedLoop(num, gain)
        y = np.concatenate((x, x_hat))
        np.testing.assert_allclose(loop.F(y), composed, rtol=1e-12, atol=1e-10)
        _, Jh, _, uh_x = num.feedback_jacobian(x_hat)
        _, Jp_hat, g = num.plant(x, u_hat, jacobian=True)
        J_composed = np.block([
            [Jp_hat, g @ uh_x],
            [gain.L @ num.output(x)[1], Jh - gain.L @ num.output(x_hat)[1]],
        ])  # fmt: skip
        F_fused, J_fused = loop.FJ(y)
        np.testing.assert_allclose(F_fused, composed, rtol=1e-12, atol=1e-10)
        assert np.abs(J_fused - J_composed).max() <= 1e-11 * np.abs(J_composed).max()


def test_the_orbit_is_invariant_under_every_H(nominal):
    """Assumption 3: on the orbit the feedback applies u*(t) whatever H."""
    H = perturbed_H(nominal, seed=2)
    assert nominal.invariance_error(H) < 1e-8
    base, other = (
        numeric(nominal.closed_loop(selector(nominal.robot))),
        numeric(nominal.closed_loop(H)),
    )
    _, X = nominal.samples(11)
    for x in X:
        np.testing.assert_allclose(other.control(x), base.control(x), atol=1e-7)


def test_a_singular_decoupling_matrix_is_reported_with_where(nominal):
    H = selector(nominal.robot)
    H[1] = H[0]
    with pytest.raises(ControlError, match=r"singular on the orbit .* at t = "):
        nominal.check_decoupling(H, count=5)
    assert nominal.check_decoupling(selector(nominal.robot), count=5) < 1e3


def test_bad_shapes_are_one_line_errors(nominal):
    with pytest.raises(ControlError, match=r"H: expected shape \(4, 5\)"):
        nominal.closed_loop(np.eye(3))
    with pytest.raises(ControlError, match="ε: expected a positive number"):
        ObserverGain(np.zeros((10, 5)), 0.0)
    loop = numeric(nominal.closed_loop(selector(nominal.robot)))
    with pytest.raises(ControlError, match=r"L0: expected shape \(10, 5\)"):
        AugmentedLoop(loop, ObserverGain(np.zeros((10, 4)), 1.0))


@settings(max_examples=25, deadline=None)
@given(st.integers(1, 6), st.integers(1, 6), st.integers(0, 2**31))
def test_parameter_vectors_round_trip(m, nq, seed):
    rng = np.random.default_rng(seed)
    H = rng.normal(size=(m, nq))
    xi = vec(H)
    assert xi[1 % m + m * (1 % nq)] == H[1 % m, 1 % nq]
    np.testing.assert_array_equal(unvec(xi, m), H)
    gain = ObserverGain(rng.normal(size=(2 * nq, m)), float(rng.uniform(0.1, 2)))
    back = ObserverGain.from_eta(gain.eta, 2 * nq)
    np.testing.assert_array_equal(back.L0, gain.L0)
    assert back.eps == gain.eps


@pytest.fixture(scope="module")
def augmented(nominal):
    loop = numeric(nominal.closed_loop(selector(nominal.robot)))
    return AugmentedLoop(loop, default_gain(nominal))


@settings(max_examples=20, deadline=None)
@given(st.integers(0, 2**31))
def test_zero_estimation_error_stays_zero(nominal, augmented, seed):
    """Lemma 1: v(x, 0) = 0, so with x̂ = x both halves move alike (to rounding: the plant
    and the observer solve different linear systems); and the Jacobian."""
    rng = np.random.default_rng(seed)
    _, X = nominal.samples(9)
    x = X[rng.integers(len(X))] + 1e-3 * rng.normal(size=X.shape[1])
    n = x.size
    F = augmented.F(np.concatenate((x, x)))
    np.testing.assert_allclose(F[:n], F[n:], rtol=1e-12, atol=1e-11)
    y = np.concatenate((x, x + 1e-3 * rng.normal(size=n)))
    F, J = augmented.FJ(y)
    np.testing.assert_allclose(F, augmented.F(y), rtol=1e-12, atol=1e-12)
    h = 1e-6
    fd = np.column_stack(
        [(augmented.F(y + h * e) - augmented.F(y - h * e)) / (2 * h) for e in np.eye(2 * n)]
    )
    assert np.abs(fd - J).max() <= 1e-6 * np.abs(J).max()


def test_pinned_stretches_match_predicted_breaks_with_fewer_steps(nominal, augmented):
    """The simulator integrates a phase-constrained loop one stretch of q_d at a time (cut
    where θ reaches a kink, no stage past it); the older way, stepping onto predicted
    break crossings, must give the same step and cost more solver steps."""
    from hybridstab.hybrid import simulate

    x0 = augmented.loop.Delta(nominal.x_star)
    y0 = np.concatenate((x0, x0 + 0.05 * np.r_[np.zeros(x0.size // 2), x0[x0.size // 2 :]]))

    class Predicted(AugmentedLoop):
        can_stretch = False

    assert augmented.can_stretch
    pinned = simulate(augmented, y0, 1)[0]
    predicted = simulate(Predicted(augmented.loop, augmented.gain), y0, 1)[0]
    np.testing.assert_allclose(pinned.x_minus, predicted.x_minus, rtol=0, atol=1e-10)
    assert pinned.duration == pytest.approx(predicted.duration, abs=1e-12)
    assert len(pinned.t) < 0.8 * len(predicted.t)
    # Every kink the step passes is a solver-step end: θ(x̂) is on it to rounding.
    theta = pinned.x[:, x0.size :][:, : x0.size // 2] @ nominal.c
    kinks = nominal.kinks[(nominal.kinks > theta[0]) & (nominal.kinks < theta[-1])]
    assert len(kinks) and all(np.abs(theta - k).min() < 1e-12 for k in kinks)


def test_compiled_solver_step_is_scipys_dop853_step(nominal, augmented):
    """One compiled DOP853 step of a stretch (``solver_step``) gives SciPy's twelve stages
    of the loop's own flow, and the walk's simulator steps by it: the same solver steps,
    impact and pre-impact state as SciPy's DOP853 stepping from Python."""
    from scipy.integrate._ivp import dop853_coefficients as dop
    from scipy.integrate._ivp.rk import rk_step

    from hybridstab.hybrid import simulate

    x0 = augmented.loop.Delta(nominal.x_star)
    nq = x0.size // 2
    y0 = np.concatenate((x0, x0 + 0.05 * np.r_[np.zeros(nq), x0[nq:]]))
    theta = nominal.c @ y0[x0.size :][:nq]
    lo, hi = augmented.breaks.stretch(theta, ahead=True)
    stretch = augmented.stretch(lo, hi)
    step = stretch.solver_step()
    assert step is not None
    f, h = stretch.F(y0), 2e-3
    K = np.empty((dop.N_STAGES + 1, y0.size))
    S = dop.N_STAGES
    y_ref, _ = rk_step(lambda t, y: stretch.F(y), 0.0, y0, f, h, dop.A[:S, :S], dop.B, dop.C[:S], K)
    y_new, stages = step(y0, f, h)
    np.testing.assert_allclose(y_new, y_ref, rtol=1e-13, atol=1e-13)
    np.testing.assert_allclose(stages, K, rtol=1e-11, atol=1e-11 * np.abs(K).max())

    class FromPython(AugmentedLoop):
        def solver_step(self):
            return None

    # The step sizes follow the error estimate, a difference of stages that rounding
    # moves in its third digit: the steps' ends move by ~1e-9 s, not the solution.
    compiled = simulate(augmented, y0, 1)[0]
    python = simulate(FromPython(augmented.loop, augmented.gain), y0, 1)[0]
    assert abs(len(compiled.t) - len(python.t)) <= 2
    assert compiled.duration == pytest.approx(python.duration, abs=1e-11)
    np.testing.assert_allclose(compiled.x_minus, python.x_minus, rtol=0, atol=1e-10)


def test_compiled_solver_step_failures_are_integration_errors(nominal, augmented):
    """A compiled step that fails or returns non-finite stages ends the phase with an
    :class:`IntegrationError`, as a failing right-hand side does."""
    from hybridstab.hybrid import IntegrationError, simulate

    x0 = augmented.loop.Delta(nominal.x_star)
    y0 = np.concatenate((x0, x0))

    class Failing(AugmentedLoop):
        calls = 0

        def stretch(self, lo, hi):
            other = super().stretch(lo, hi)
            other.__class__ = type(self)
            return other

        def solver_step(self):
            step = super().solver_step()

            def broken(y, f, h):
                type(self).calls += 1
                if type(self).calls > 3:
                    raise FloatingPointError("compiled function hs_aug_rk reported an error")
                return step(y, f, h)

            return broken

    with pytest.raises(IntegrationError, match="hs_aug_rk reported an error"):
        simulate(Failing(augmented.loop, augmented.gain), y0, 1)

    class NonFinite(Failing):
        def solver_step(self):
            step = AugmentedLoop.solver_step(self)
            return lambda y, f, h: (lambda out: (out[0], out[1] * np.nan))(step(y, f, h))

    with pytest.raises(IntegrationError, match="non-finite"):
        simulate(NonFinite(augmented.loop, augmented.gain), y0, 1)


def test_error_coordinates_are_an_involution():
    T = to_error(3)
    np.testing.assert_array_equal(T @ T, np.eye(6))
    xa = np.arange(6.0)
    np.testing.assert_array_equal((T @ xa)[3:], xa[:3] - xa[3:])
