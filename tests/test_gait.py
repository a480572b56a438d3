"""Gait design: the collocation NLP converges and cannot create energy."""

import itertools
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hybridstab import models
from hybridstab.gait import GaitSpec, design_step
from hybridstab.gait.orbit import PiecewisePolynomial, exact_orbit, orbit_figures


@pytest.fixture(scope="module")
def rabbit_step():
    robot = models.load("rabbit")
    return robot, design_step(robot, GaitSpec(speed=0.6, intervals=10))


def test_collocation_converges_with_consistent_energy(rabbit_step):
    robot, res = rabbit_step
    assert res.stats["status"] == "Solve_Succeeded"
    assert (res.spec.touchdown_speed, res.spec.liftoff_speed) == (0.0, 0.0)  # resolved
    act = [robot.coordinates.index(a) for a in robot.desc.actuated]
    N = res.spec.intervals
    h = res.T / N
    w = np.where(np.arange(2 * N + 1) % 2 == 1, 4.0, 2.0) / 6  # composite Simpson
    w[0] = w[-1] = 1.0 / 6
    work = h * w @ (res.u * res.dq[:, act]).sum(axis=1)
    e_before = robot.energy(np.concatenate((res.q[-1], res.dq[-1])))
    e_after = robot.energy(np.concatenate((res.q[0], res.dq[0])))
    # Level ground, one periodic step: actuator work = kinetic energy lost at impact.
    assert e_before - e_after > 0
    assert work == pytest.approx(e_before - e_after, rel=1e-6)
    assert res.estimates["step_length"] == pytest.approx(0.6 * res.T, rel=1e-9)
    np.testing.assert_allclose(
        robot.impact(res.x_minus), np.concatenate((res.q[0], res.dq[0])), atol=1e-7
    )


def test_exact_orbit_reproduces_the_optimized_gait(rabbit_step):
    """Reduced end-to-end run: optimizer → virtual-constraint controller → Newton shooting;
    the figures are computed on the exact orbit and meet the gait requirements."""
    robot, res = rabbit_step
    exact = exact_orbit(robot, res)
    fig = orbit_figures(robot, exact)
    assert fig["fixed_point_residual"] <= 1e-10
    assert fig["speed"] == pytest.approx(0.6, rel=0.01)
    assert fig["energy_balance_error"] <= 0.01
    assert fig["min_normal_force_per_weight"] > 0 and fig["peak_normal_force_per_weight"] <= 2
    assert fig["max_friction_ratio"] < res.spec.mu and fig["impact_friction_ratio"] < res.spec.mu
    assert fig["impact_normal_impulse"] > 0 and fig["liftoff_velocity"] >= 0
    assert fig["min_theta_rate"] > 0


def test_piecewise_quintic_is_exact_on_quintics_and_matches_its_symbolic_form():
    import casadi as ca

    x = np.array([-0.3, -0.1, 0.0, 0.25, 0.4])
    coeffs = np.array([[0.3, -1.0, 0.5, 2.0, -3.0, 1.5], [1.0, 0.2, -0.7, 0.0, 4.0, -2.0]])
    poly = [np.polynomial.Polynomial(c) for c in coeffs]
    values = [np.column_stack([p.deriv(k)(x) if k else p(x) for p in poly]) for k in range(3)]
    pq = PiecewisePolynomial.hermite(x, *values)
    probe = np.linspace(-0.35, 0.45, 41)
    for k in range(3):
        want = np.column_stack([p.deriv(k)(probe) if k else p(probe) for p in poly])
        np.testing.assert_allclose(pq.derivative(k)(probe), want, atol=1e-11)
    th = ca.SX.sym("th")
    f = ca.Function("f", [th], [pq.symbolic(th)])
    np.testing.assert_allclose(
        np.array([np.array(f(p)).ravel() for p in probe]), pq(probe), atol=1e-13
    )
    np.testing.assert_allclose(pq.select([1])(probe)[:, 0], poly[1](probe), atol=1e-11)


@settings(max_examples=40, deadline=None)
@given(st.floats(-0.3, 2.3), st.integers(0, 3), st.integers(0, 2**31))
def test_jet_is_the_pieces_derivatives(theta, order, seed):
    """jet(θ)[j] = the j-th derivative of θ's piece (the end pieces outside the knots), by
    NumPy's own polynomial derivative."""
    from numpy.polynomial import polynomial

    knots = np.array([0.0, 0.4, 1.1, 1.5, 2.0])
    pq = PiecewisePolynomial(knots, np.random.default_rng(seed).normal(size=(4, 6, 3)))
    k = int(np.clip(np.searchsorted(knots, theta, side="right") - 1, 0, 3))
    d = theta - knots[k]
    a = pq.coefficients[k]
    want = [polynomial.polyval(d, polynomial.polyder(a, j)) for j in range(order + 1)]
    np.testing.assert_allclose(pq.jet(theta, order), np.array(want), rtol=1e-12, atol=1e-12)


def test_between_keeps_the_pieces_and_extrapolates_them_past_the_ends():
    knots = np.array([0.0, 0.5, 1.0, 1.5, 2.0])
    rng = np.random.default_rng(3)
    pq = PiecewisePolynomial(knots, rng.normal(size=(4, 4, 2)))
    part = pq.between(0.5, 1.5)  # the two middle pieces
    np.testing.assert_array_equal(part.knots, knots[1:4])
    inside = np.linspace(0.5, 1.5, 11)[1:-1]
    np.testing.assert_allclose(part(inside), pq(inside), rtol=0, atol=0)
    # Past its ends it continues its own end pieces, not the neighbours.
    for theta, piece in ((1.5 + 1e-3, 2), (0.5 - 1e-3, 1)):
        d = theta - knots[piece]
        want = sum(pq.coefficients[piece, i] * d**i for i in range(4))
        np.testing.assert_allclose(part.jet(theta, 0)[0], want, rtol=1e-14)
        assert np.abs(part.jet(theta, 0)[0] - pq.jet(theta, 0)[0]).max() > 0
    # A rounding error inside an end does not add its neighbour; ±inf keeps all the ends.
    assert len(pq.between(0.5 - 1e-14, 1.0 + 1e-14).knots) == 2
    np.testing.assert_array_equal(pq.between(-np.inf, 0.5).knots, knots[:2])
    np.testing.assert_array_equal(pq.between(1.0, np.inf).knots, knots[2:])
    with pytest.raises(ValueError, match="lo < hi"):
        pq.between(1.0, 1.0)


def test_controller_reproduces_the_optimizer_vector_field(rabbit_step):
    """On every collocation point the closed loop's accelerations are the optimizer's."""
    from hybridstab.gait import gait_controller
    from hybridstab.hybrid import numeric

    robot, res = rabbit_step
    num = numeric(gait_controller(robot, res).system)
    nq = robot.nq
    for q, dq, ddq in zip(res.q, res.dq, res.ddq, strict=True):
        np.testing.assert_allclose(num.F(np.concatenate((q, dq)))[nq:], ddq, atol=1e-8)


def test_gait_folder_round_trip(rabbit_step, tmp_path):
    from hybridstab.gait.files import GaitFileError, load_gait, save_gait
    from hybridstab.hybrid import poincare_map

    robot, res = rabbit_step
    exact = exact_orbit(robot, res)
    save_gait(tmp_path, robot, res, exact, orbit_figures(robot, exact, samples=201))
    gait = load_gait(tmp_path)
    assert gait.meta["model"] == "rabbit" and gait.meta["optimizer"]["status"] == "Solve_Succeeded"
    assert set(gait.meta["theta"]) == {"torso_pitch", "stance_hip_pitch", "stance_knee"}
    again = poincare_map(gait.controller.system, gait.x_star).P
    before = poincare_map(exact.controller.system, gait.x_star).P
    np.testing.assert_allclose(again, before, atol=1e-13)
    assert np.linalg.norm(again - gait.x_star) <= 1e-9  # the fixed point, to integration accuracy
    (tmp_path / "gait.json").write_text('{"format": "other"}')
    with pytest.raises(GaitFileError, match=r"gait.json: format: expected 'hybridstab-gait/1'"):
        load_gait(tmp_path)
    with pytest.raises(GaitFileError, match="no such file"):
        load_gait(tmp_path / "nowhere")


def test_gait_cli_errors(capsys):
    from hybridstab.cli import main

    assert main(["gait", "compass-gait", "--out", "x"]) == 2
    assert "passive walker" in capsys.readouterr().err
    assert main(["gait", "rabbit", "--out", "x", "--speed", "-1"]) == 2
    assert "'--speed': -1.0 is not in the range 0<x<=10" in capsys.readouterr().err
    assert main(["gait", "rabbit", "--out", "x", "--regularization", "-1"]) == 2
    assert "'--regularization': -1.0 is not in the range" in capsys.readouterr().err
    assert main(["gait", "rabbit", "--out", "x", "--speed", "0.01"]) == 2
    assert "speed = 0.01 m/s is infeasible for rabbit" in capsys.readouterr().err
    assert not Path("x").exists()


def test_touchdown_margins_default_per_robot():
    """None takes the robot's margins (five_link_3d's land transversally), explicit values
    stay; the result's spec records them."""
    from hybridstab.gait.collocation import ROBOT_DEFAULTS, resolve_spec

    five = resolve_spec(models.load("five_link_3d"), GaitSpec())
    assert (five.touchdown_speed, five.liftoff_speed) == (0.2, 0.02)
    assert ROBOT_DEFAULTS["five_link_3d"] == {"touchdown_speed": 0.2, "liftoff_speed": 0.02}
    rabbit = models.load("rabbit")
    assert resolve_spec(rabbit, GaitSpec()).touchdown_speed == 0.0
    assert resolve_spec(rabbit, GaitSpec(touchdown_speed=0.1)).touchdown_speed == 0.1
    with pytest.raises(ValueError, match="invalid touchdown_speed"):
        GaitSpec(touchdown_speed=-0.1)


def test_orbit_reference_is_accurate_between_samples(rabbit_step):
    """q_d(θ) and its θ-derivatives match a re-integration of the exact orbit by the
    simulator, at its solver's steps (its own cuts at the kinks, not the dense orbit's
    solve_ivp events)."""
    from hybridstab.gait import orbit_reference
    from hybridstab.hybrid import numeric, simulate

    robot, res = rabbit_step
    exact = exact_orbit(robot, res)
    ref = orbit_reference(exact)
    num = numeric(exact.controller.system)
    X = simulate(exact.controller.system, exact.orbit.x0, 1, rtol=1e-13, atol=1e-13)[0].x
    nq = robot.nq
    c = exact.controller.c
    theta = X[:, :nq] @ c
    ddq = np.array([num.F(x)[nq:] for x in X])
    rate, accel = X[:, nq:] @ c, ddq @ c
    d1 = X[:, nq:] / rate[:, None]
    d2 = (ddq - accel[:, None] * d1) / rate[:, None] ** 2
    assert np.abs(ref(theta) - X[:, :nq]).max() < 1e-11
    assert np.abs(ref.derivative(1)(theta) - d1).max() < 1e-9
    assert np.abs(ref.derivative(2)(theta) - d2).max() < 1e-6


def test_mesh_refinement_stops_when_the_cmt_settles():
    from hybridstab.gait import design_refined

    robot = models.load("rabbit")
    seen = []
    step, levels = design_refined(
        robot, GaitSpec(speed=0.6, intervals=8), cmt_tol=0.01, progress=seen.append
    )
    assert seen == levels and [lv.intervals for lv in levels][:2] == [8, 12]
    assert step.spec.intervals == levels[-1].intervals
    change = [abs(b.cmt_estimate / a.cmt_estimate - 1) for a, b in itertools.pairwise(levels)]
    assert change[-1] < 0.01 and all(c >= 0.01 for c in change[:-1])
    with pytest.raises(RuntimeError, match="mesh refinement: .* raise max_intervals"):
        design_refined(robot, GaitSpec(speed=0.6, intervals=8), cmt_tol=1e-9, max_intervals=12)


@pytest.mark.slow
def test_humanoid_gait_from_scratch(tmp_path):
    """The full `hybridstab gait humanoid3d --speed 0.6` run meets the acceptance figures."""
    import json

    from hybridstab.cli import main

    assert main(["gait", "humanoid3d", "--speed", "0.6", "--out", str(tmp_path)]) == 0
    fig = json.loads((tmp_path / "gait.json").read_text())
    assert fig["speed"] == pytest.approx(0.6, rel=0.01) and fig["cmt"] <= 0.07
    assert fig["fixed_point_residual"] <= 1e-10 and fig["energy_balance_error"] <= 0.01
    assert fig["min_normal_force_per_weight"] > 0 and fig["peak_normal_force_per_weight"] <= 2
    assert fig["max_friction_ratio"] < 0.6 and fig["min_theta_rate"] > 0


def test_when_finds_values_on_a_step_end_whichever_way_rounding_goes():
    """On a kink dense_orbit's events end a solver step, and there its state and its dense
    output may disagree by rounding, either way round (RABBIT: θ 1e-17 below the knot in y,
    3e-18 above it in sol, and brentq got no sign change)."""
    from scipy.integrate import solve_ivp

    from hybridstab.gait.orbit import DenseOrbit

    sol = solve_ivp(lambda _t, y: [y[1], 0.5], (0.0, 2.0), [0.0, 1.0], dense_output=True)
    c = np.array([1.0])
    k = len(sol.t) // 2
    for end in (k, len(sol.t) - 1):
        y = sol.y.copy()
        dense = sol.sol(sol.t[end])[0]
        # The dense θ one ulp above the value (mid-orbit) or below it (last step), the
        # solver's θ one ulp on the other side.
        value = np.nextafter(dense, -np.inf) if end == k else np.nextafter(dense, np.inf)
        y[0, end] = np.nextafter(value, -np.inf) if end == k else value
        orbit = DenseOrbit(sol.t, y, sol.sol)
        assert orbit.when(c, value) == pytest.approx(sol.t[end], abs=1e-12)
    inner = 0.5 * (sol.y[0, k] + sol.y[0, k + 1])  # an ordinary value: the root itself
    t = DenseOrbit(sol.t, sol.y, sol.sol).when(c, inner)
    assert sol.sol(t)[0] == pytest.approx(inner, abs=1e-14)


def test_fresh_default_rabbit_gait_gives_its_orbit_reference():
    """`gait rabbit --speed 0.6` then `analyze`: orbit_reference raised "f(a) and f(b)
    must have different signs" locating the orbit at a controller knot."""
    from hybridstab.gait import design_refined, orbit_reference

    robot = models.load("rabbit")
    step, _ = design_refined(robot, GaitSpec(speed=0.6))
    exact = exact_orbit(robot, step)
    ref = orbit_reference(exact)
    nq = robot.nq
    theta = exact.x[:, :nq] @ exact.controller.c
    assert np.abs(ref(theta) - exact.x[:, :nq]).max() < 1e-9


def test_infeasible_or_non_finite_specs_are_refused_before_solving(capsys, tmp_path):
    from hybridstab.cli import main
    from hybridstab.gait.collocation import InfeasibleSpecError

    rabbit = models.load("rabbit")
    # Steps last at most 3 s and are at least 0.2 × 0.36 m long: speed ≥ 0.024 m/s.
    with pytest.raises(InfeasibleSpecError, match=r"speed = 0.01 m/s is infeasible for rabbit"):
        design_step(rabbit, GaitSpec(speed=0.01))
    with pytest.raises(ValueError, match=r"speed must be ≥ 0.024 m/s"):
        GaitSpec(speed=0.01, step_length_guess=0.36)
    GaitSpec(speed=0.03, step_length_guess=0.36)
    for bad in (np.inf, np.nan):
        with pytest.raises(ValueError, match="invalid speed"):
            GaitSpec(speed=bad)
    with pytest.raises(ValueError, match="invalid mu"):
        GaitSpec(mu=np.inf)
    assert main(["gait", "rabbit", "--out", str(tmp_path), "--speed", "0.01"]) == 2
    err = capsys.readouterr().err
    assert "speed must be ≥ 0.024 m/s" in err and "Opti" not in err


def test_ipopt_failures_give_their_status_in_one_line():
    rabbit = models.load("rabbit")
    with pytest.raises(RuntimeError) as exc:  # too weak to walk at all
        design_step(rabbit, GaitSpec(intervals=4, torque_limit=0.5))
    message = str(exc.value)
    assert message.startswith("IPOPT failed: Infeasible_Problem_Detected after ")
    assert "most violated at its last iterate: " in message
    assert "\n" not in message and "Opti" not in message
    with pytest.raises(RuntimeError, match=r"^IPOPT did not run: .*Invalid options") as exc:
        design_step(rabbit, GaitSpec(intervals=4), ipopt={"max_iter": -1})
    assert "\n" not in str(exc.value)
