"""Event location and failure reporting, on systems with closed-form solutions."""

from importlib import import_module

import casadi as ca
import numpy as np
import pytest

from hybridstab.hybrid import (
    FallError,
    HybridSystem,
    IntegrationError,
    NoImpactError,
    simulate,
)

G = 9.81


def bouncing_ball(restitution=0.8, max_step_time=10.0):
    x = ca.SX.sym("x", 2)  # height, vertical velocity
    return HybridSystem.from_expressions(
        x,
        f=ca.vertcat(x[1], -G),
        Delta=ca.vertcat(0, -restitution * x[1]),
        s=x[0],
        sigma=x[1],
        name="ball",
        max_step_time=max_step_time,
    )


def test_impact_times_match_closed_form():
    e, h0 = 0.8, 1.3
    steps = simulate(bouncing_ball(e), np.array([h0, 0.0]), 6)
    v = np.sqrt(2 * G * h0)  # speed at the first impact
    t = np.sqrt(2 * h0 / G)
    expected = [t]
    for _ in range(5):
        v *= e
        t += 2 * v / G
        expected.append(t)
    impacts = [s.t[-1] for s in steps]
    np.testing.assert_allclose(impacts, expected, rtol=0, atol=1e-12)
    for s in steps:
        assert abs(s.x_minus[0]) < 1e-12 and s.x_minus[1] < 0
        np.testing.assert_allclose(s.x_plus, [0.0, -e * s.x_minus[1]], atol=1e-15)
        assert s.t[0] <= s.t[-1] and s.x.shape == (len(s.t), 2)


def test_no_impact_within_bound_is_named():
    with pytest.raises(NoImpactError, match=r"step 0.*no impact within max_step_time = 0.1") as exc:
        simulate(bouncing_ball(max_step_time=0.1), np.array([1.0, 0.0]), 3)
    assert exc.value.step == 0 and exc.value.x.shape == (2,)


def test_guard_crossing_with_infeasible_sigma_is_not_an_impact():
    # Thrown upward from the ground: s = 0 at the start with σ = v > 0 is not an impact.
    steps = simulate(bouncing_ball(), np.array([0.0, 3.0]), 1)
    assert steps[0].duration == pytest.approx(2 * 3.0 / G, abs=1e-12)


def test_fall_condition_reports_step_and_state():
    x = ca.SX.sym("x", 2)
    sys = HybridSystem.from_expressions(
        x,
        f=ca.vertcat(x[1], -G),
        Delta=ca.vertcat(1.0, 0.0),
        s=x[0] + 5,  # the guard is far below ...
        sigma=x[1],
        fall=-x[0] - 1,  # ... but below -1 counts as a fall
    )
    with pytest.raises(FallError) as exc:
        simulate(sys, np.array([1.0, 0.0]), 2)
    assert exc.value.step == 0 and exc.value.x[0] < -1


def test_integrator_failure_is_named():
    x = ca.SX.sym("x", 1)
    sys = HybridSystem.from_expressions(
        x, f=x**2, Delta=x, s=2.0 - 0 * x, sigma=-1.0 + 0 * x, max_step_time=5.0
    )  # ẋ = x² blows up at t = 1 and never reaches the guard
    with pytest.raises(IntegrationError, match="integrator DOP853 failed") as exc:
        simulate(sys, np.array([1.0]), 1)
    assert exc.value.step == 0 and exc.value.t == pytest.approx(1.0, abs=1e-6)


def test_non_finite_vector_field_stops_instead_of_hanging():
    x = ca.SX.sym("x", 1)
    sys = HybridSystem.from_expressions(x, f=ca.sqrt(x - 2), Delta=x, s=1 - x, sigma=-1 + 0 * x)
    with pytest.raises(IntegrationError, match="non-finite vector field") as exc:
        simulate(sys, np.array([1.0]), 1)
    assert exc.value.step == 0


def test_infeasible_crossing_is_skipped_and_timing_is_exact_on_a_non_polynomial_flow():
    # Harmonic oscillator x = cos t with a clock c = t: s = x crosses zero from above at
    # t = π/2 (σ = 4 − c > 0: ignored) and again at t = 5π/2 (σ < 0: the impact).
    x = ca.SX.sym("x", 3)
    sys = HybridSystem.from_expressions(
        x,
        f=ca.vertcat(x[1], -x[0], 1.0),
        Delta=ca.vertcat(1.0, 0.0, 0.0),
        s=x[0],
        sigma=4.0 - x[2],
    )
    steps = simulate(sys, np.array([1.0, 0.0, 0.0]), 3)
    for k, step in enumerate(steps):
        assert step.duration == pytest.approx(2.5 * np.pi, abs=1e-11)
        assert step.t[-1] == pytest.approx(2.5 * np.pi * (k + 1), abs=1e-11)


def test_breaks_are_stepped_onto_not_across():
    """A vector field with kinks at w·x = b_k: declaring them keeps the solution (closed
    form below) and saves most of the steps the solver spends shrinking onto each kink."""
    import dataclasses

    from hybridstab.hybrid import Breaks, HybridSystemError, numeric
    from hybridstab.hybrid.simulate import flow_to_guard

    x = ca.SX.sym("x", 2)  # x0 runs at unit speed; x1 integrates a piecewise-linear ramp
    knots = np.linspace(0.1, 1.9, 13)
    kink = sum(ca.fmax(0, x[0] - k) for k in knots)  # piecewise linear in x0
    smooth = HybridSystem.from_expressions(
        x, f=ca.vertcat(1.0, kink), Delta=x, s=2.0 - x[0], sigma=-1.0, name="kinks"
    )
    broken = dataclasses.replace(smooth, breaks=Breaks(np.array([1.0, 0.0]), knots))
    exact = sum((2.0 - k) ** 2 / 2 for k in knots)
    plain, stepped = (simulate(s, np.zeros(2), 1)[0] for s in (smooth, broken))
    for run, rel in ((plain, 1e-10), (stepped, 1e-13)):
        assert run.x_minus[1] == pytest.approx(exact, rel=rel)
        assert run.duration == pytest.approx(2.0, abs=1e-12)
    assert len(stepped.t) < 0.5 * len(plain.t)
    # Far from t = 0 the predicted break times fall below the resolution of t; the segment
    # logic must still make progress (it used to fail there or restart forever).
    num = numeric(broken)
    late = flow_to_guard(num, np.zeros(2), lambda _t, y, sys: sys.F(y), t0=1e9)
    assert late.y_minus[1] == pytest.approx(exact, rel=1e-6)
    with pytest.raises(HybridSystemError, match="breaks: weights: expected 2 entries"):
        dataclasses.replace(smooth, breaks=Breaks(np.ones(3), knots))
    with pytest.raises(HybridSystemError, match="strictly increasing"):
        Breaks(np.ones(2), knots[::-1])


class _Ballistic:
    """θ̈ = −1 from θ = 0, θ̇ = 1 (apex θ = 1/2 at t = 1, guard θ = −1 at t = 1 + √3),
    stretchable, with breaks near and on the apex: the phase turns back across them."""

    n, max_step_time, can_stretch = 2, 10.0, True

    def __init__(self, values):
        from hybridstab.hybrid import Breaks

        self.breaks = Breaks(np.array([1.0, 0.0]), np.asarray(values))
        self.stretches = []

    def stretch(self, lo, hi):
        self.stretches.append((lo, hi))
        return self

    def F(self, x):
        return np.array([x[1], -1.0])

    def s(self, x):
        return float(x[0] + 1.0)

    def s_sigma(self, x):
        return self.s(x), -1.0

    def fallen(self, x):
        return False


def test_stretches_survive_a_phase_that_turns_back_on_a_break():
    """Breaks at the start, below the apex, on it and above it: after a cut on a break just
    below the apex the next step turns back across it; the simulator must keep or cut each
    step, never restart in place (it used to loop forever there, or raise from brentq), and
    reach the guard at the exact time."""
    from hybridstab.hybrid.simulate import flow_to_guard

    for top in [*np.linspace(0.37, 0.43, 25), 0.5 - 1e-9, 0.5]:
        num = _Ballistic([-0.5, 0.0, 0.25, top, 0.9])
        calls = []

        def rhs(_t, y, system, calls=calls, top=top):
            calls.append(1)
            if len(calls) > 20_000:
                raise RuntimeError(f"no progress with a break at {top}")
            return system.F(y)

        hit = flow_to_guard(num, np.array([0.0, 1.0]), rhs)
        duration = hit.T
        assert duration == pytest.approx(1 + np.sqrt(3), abs=1e-10)
        np.testing.assert_allclose(hit.y_minus, [-1.0, -np.sqrt(3)], atol=1e-10)
        assert np.all(np.diff(hit.t) > 0)
        # The breaks crossed once are cuts: θ lands on them to rounding.
        for value in (-0.5, 0.25):
            assert np.abs(hit.y[:, 0] - value).min() < 1e-12


def fast_oscillator(omega=300.0):
    """p̈ = −ω² p with a clock c: the guard is c = 1, after ~50 periods (~20 000 DOP853
    evaluations at the default tolerances)."""
    x = ca.SX.sym("x", 3)
    return HybridSystem.from_expressions(
        x,
        f=ca.vertcat(x[1], -(omega**2) * x[0], 1.0),
        Delta=ca.vertcat(1.0, 0.0, 0.0),
        s=1.0 - x[2],
        sigma=-1.0 + 0 * x[0],
        name="oscillator",
    )


def test_a_phase_stops_after_its_evaluation_budget():
    from hybridstab.hybrid import numeric
    from hybridstab.hybrid.simulate import MAX_EVALUATIONS, flow_to_guard

    num = numeric(fast_oscillator())
    calls = []

    def rhs(_t, y, system):
        calls.append(1)
        return system.F(y)

    y0 = np.array([1.0, 0.0, 0.0])
    hit = flow_to_guard(num, y0, rhs)  # within the default budget
    assert abs(hit.T - 1.0) < 1e-12
    assert 5_000 < len(calls) < MAX_EVALUATIONS
    with pytest.raises(IntegrationError, match=r"2000 vector-field evaluations in one phase "):
        flow_to_guard(num, y0, rhs, step=3, max_evaluations=2000)


def test_stuck_integration_is_bounded_and_named(monkeypatch, capsys):
    """`orbit compass-gait --set a=1e10` ran for more than 300 s: after the impact of such
    legs the solver's steps shrink to ~1e-19 s without ever failing. The cap (lowered here
    to keep the test short) ends the phase with a one-line error and exit status 1."""
    from hybridstab.cli import main

    monkeypatch.setattr(import_module("hybridstab.hybrid.simulate"), "MAX_EVALUATIONS", 20_000)
    assert main(["orbit", "compass-gait", "--set", "a=1e4"]) == 1
    err = capsys.readouterr().err
    assert "integrator DOP853 gave up: 20000 vector-field evaluations in one phase" in err
    assert err.count("\n") == 1


def test_the_budget_is_generous_for_real_phases(monkeypatch):
    """A RABBIT gait's Poincaré map, plain and variational, takes a few thousand
    evaluations: at least 25 times fewer than the cap."""
    from hybridstab.gait.files import reference_gait
    from hybridstab.hybrid import poincare_map
    from hybridstab.hybrid.simulate import MAX_EVALUATIONS, flow_to_guard

    calls = []

    def counting(num, y0, rhs, **options):
        def counted(t, y, system):
            calls.append(1)
            return rhs(t, y, system)

        return flow_to_guard(num, y0, counted, **options)

    monkeypatch.setattr(import_module("hybridstab.hybrid.poincare"), "flow_to_guard", counting)
    gait = reference_gait("rabbit")
    for variational in (False, True):
        calls.clear()
        poincare_map(gait.controller.system, gait.x_star, variational=variational)
        assert 1_000 < len(calls) <= MAX_EVALUATIONS / 25
