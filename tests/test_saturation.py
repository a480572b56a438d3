"""Input saturation of the observer-based loop (control/saturation.py).

RABBIT's shipped gait with ξ0 and the default observer: the clip's branches and slope, the
saturated loop's compiled vector field against its composition from the open-loop flows,
its Jacobian against central differences, and a box wide enough never to act leaving the
walk exactly as it was.
"""

import casadi as ca
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hybridstab.control import NominalOrbit, selector
from hybridstab.control.constraints import ControlError
from hybridstab.control.fixed_step import FixedStepLoop
from hybridstab.control.observer import AugmentedLoop, default_gain
from hybridstab.control.saturation import ORBIT_SAMPLES, Saturation, clip
from hybridstab.control.walk import initial_estimate, walk
from hybridstab.gait.files import REFERENCE_DIR, load_gait
from hybridstab.hybrid import numeric
from hybridstab.hybrid.numeric import NO_LIMIT, smooth_clip

LO, HI, WIDTH = -3.0, 5.0, 1.5


@pytest.fixture(scope="module")
def rabbit(_isolated_cache):
    gait = load_gait(REFERENCE_DIR / "rabbit")
    nominal = NominalOrbit.from_gait(gait)
    return nominal, selector(gait.robot), default_gain(nominal)


def _symbolic_clip():
    u = ca.SX.sym("u")
    return ca.Function("clip", [u], [smooth_clip(u, LO, HI, WIDTH)])


@settings(max_examples=200, deadline=None)
@given(st.floats(-10.0, 12.0))
def test_the_clip_is_c1_and_the_same_in_numpy_and_casadi(u):
    value, slope = clip(np.array([u]), LO, HI, WIDTH)
    assert float(_symbolic_clip()(u)) == pytest.approx(value[0], abs=1e-12)
    assert LO <= value[0] <= HI
    if LO + WIDTH <= u <= HI - WIDTH:
        assert value[0] == u and slope[0] == 1.0
    h = 1e-6
    fd = clip(np.array([u + h]), LO, HI, WIDTH)[0] - clip(np.array([u - h]), LO, HI, WIDTH)[0]
    assert slope[0] == pytest.approx(fd[0] / (2 * h), abs=1e-5)


def test_the_clip_is_continuous_with_its_slope_at_every_branch_point():
    for point in (LO - WIDTH, LO + WIDTH, HI - WIDTH, HI + WIDTH):
        below, above = clip(np.array([point - 1e-9, point + 1e-9]), LO, HI, WIDTH)[1]
        assert below == pytest.approx(above, abs=1e-8)
    assert clip(np.array([HI + WIDTH]), LO, HI, WIDTH)[0][0] == pytest.approx(HI)
    assert clip(np.array([LO - WIDTH]), LO, HI, WIDTH)[0][0] == pytest.approx(LO)


def test_without_limits_the_symbolic_clip_is_the_identity_to_the_bit():
    u = ca.SX.sym("u")
    fn = ca.Function("clip", [u], [smooth_clip(u, -NO_LIMIT, NO_LIMIT, 1.0)])
    for value in (-1234.5678, -1e-300, 0.0, 3.141592653589793, 9.87e12):
        assert float(fn(value)) == value


@pytest.mark.parametrize(
    ("lo", "hi", "width", "message"),
    [
        ([0.0, 1.0], [2.0], [0.5], "hi: expected 2 numbers, got 1"),
        ([0.0], [2.0], [0.0], "width: expected positive numbers"),
        ([0.0], [1.0], [0.6], "hi − lo ≥ 2 width"),
        ([np.nan], [1.0], [0.1], "lo: expected finite numbers"),
    ],
)
def test_a_bad_box_is_refused_with_what_is_wrong(lo, hi, width, message):
    with pytest.raises(ControlError, match=message):
        Saturation(np.array(lo), np.array(hi), np.array(width))


def test_the_box_from_the_orbit_is_the_identity_along_the_orbit(rabbit):
    nominal, H, _ = rabbit
    box = Saturation.from_orbit(nominal, H, margin=0.5)
    loop = numeric(nominal.closed_loop(H))
    _, X = nominal.samples(ORBIT_SAMPLES)
    U = np.array([loop.control(x) for x in X])
    peak = np.abs(U).max()
    np.testing.assert_allclose(box.hi, U.max(axis=0) + 0.5 * peak, rtol=1e-12)
    np.testing.assert_allclose(box.lo, U.min(axis=0) - 0.5 * peak, rtol=1e-12)
    np.testing.assert_allclose(box.width, 0.25 * peak, rtol=1e-12)
    value, slope = box(U)
    np.testing.assert_array_equal(value, U)
    assert np.all(slope == 1.0)
    with pytest.raises(ControlError, match="saturation margin: expected a positive number"):
        Saturation.from_orbit(nominal, H, margin=0.0)


def _saturated_state(nominal, H, box):
    """A start whose estimate makes Γ(x̂) leave the box (the clip acts)."""
    loop = numeric(nominal.closed_loop(H))
    x0 = loop.Delta(nominal.x_star)
    y = np.concatenate((x0, initial_estimate(x0, 3.0)))
    u = loop.control(y[len(x0) :])
    assert np.any((u > box.hi - box.width) | (u < box.lo + box.width))
    return loop, y


def test_the_saturated_loop_is_the_plant_and_observer_at_the_clipped_input(rabbit):
    nominal, H, gain = rabbit
    box = Saturation.from_orbit(nominal, H, margin=0.2)
    loop, y = _saturated_state(nominal, H, box)
    aug = AugmentedLoop(loop, gain, saturation=box)
    n = loop.n
    x, xh = y[:n], y[n:]
    u = box(loop.control(xh))[0]
    expected = np.concatenate((
        loop.plant(x, u),
        loop.plant(xh, u) + gain.L @ (loop.output(x)[0] - loop.output(xh)[0]),
    ))  # fmt: skip
    np.testing.assert_allclose(aug.F(y), expected, rtol=1e-10, atol=1e-10)
    np.testing.assert_allclose(aug.control(y), u, rtol=1e-14)
    F, J = aug.FJ(y)
    np.testing.assert_allclose(F, expected, rtol=1e-10, atol=1e-10)
    h = 1e-6
    fd = np.column_stack([(aug.F(y + h * e) - aug.F(y - h * e)) / (2 * h) for e in np.eye(2 * n)])
    np.testing.assert_allclose(J, fd, rtol=1e-5, atol=1e-5 * np.abs(fd).max())


def test_the_fixed_step_applies_the_clipped_input(rabbit):
    nominal, H, gain = rabbit
    box = Saturation.from_orbit(nominal, H, margin=0.2)
    loop, y = _saturated_state(nominal, H, box)
    aug = AugmentedLoop(loop, gain, saturation=box)
    stepper = FixedStepLoop(aug, nominal.robot, 0.002)
    np.testing.assert_allclose(stepper.probe(y).u[:, 0], aug.control(y), rtol=1e-10)
    h = 1e-7
    y1, _ = stepper.step(y, h)
    F = aug.F(y)
    np.testing.assert_allclose((y1 - y) / h, F, rtol=1e-5, atol=1e-5 * np.abs(F).max())
    # Along the steps the peaking estimate demands more: the input stays in the box.
    _, probe = stepper.advance(y, 0.002)
    unclipped = aug.loop.control(y[aug.nx :])
    assert np.all(probe.u <= box.hi[:, None]) and np.all(probe.u >= box.lo[:, None])
    assert np.abs(unclipped).max() > np.abs(probe.u[:, 0]).max()


@pytest.mark.parametrize("dt", [None, 0.002])
def test_a_box_that_never_acts_leaves_the_walk_as_it_was(rabbit, dt):
    nominal, H, gain = rabbit
    wide = Saturation.from_orbit(nominal, H, margin=100.0)
    plain = walk(nominal, H, gain, steps=2, velocity_error=0.5, keep=0, dt=dt)
    clipped = walk(nominal, H, gain, steps=2, velocity_error=0.5, keep=0, dt=dt, saturation=wide)
    assert max(plain.peak_torque) < np.min(wide.hi - wide.width)
    np.testing.assert_array_equal(clipped.section_error, plain.section_error)
    np.testing.assert_array_equal(clipped.estimation_error, plain.estimation_error)


def test_simulate_records_its_saturation_and_refuses_a_negative_margin(tmp_path, capsys):
    import json
    import shutil

    from hybridstab.cli import main
    from hybridstab.control.saturation import DEFAULT_MARGIN, DEFAULT_SATURATED_STEPS

    folder = tmp_path / "rabbit"
    shutil.copytree(REFERENCE_DIR / "rabbit", folder)
    assert main(["simulate", str(folder), "--initial", "--steps", "1"]) == 0
    saved = json.loads((folder / "simulation.json").read_text())["saturation"]
    assert saved["margin"] == DEFAULT_MARGIN and len(saved["lo"]) == len(saved["hi"]) == 4
    assert saved["steps"] == DEFAULT_SATURATED_STEPS
    args = ["simulate", str(folder), "--initial", "--steps", "1", "--saturated-steps"]
    assert main([*args, "all"]) == 0
    assert json.loads((folder / "simulation.json").read_text())["saturation"]["steps"] is None
    capsys.readouterr()
    assert main([*args, "first"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "--saturated-steps" in err and "'all'" in err
    assert main(["simulate", str(folder), "--initial", "--steps", "1", "--saturation", "0"]) == 0
    assert json.loads((folder / "simulation.json").read_text())["saturation"] is None
    capsys.readouterr()
    assert main(["simulate", str(folder), "--initial", "--steps", "1", "--saturation", "-1"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "--saturation" in err


@pytest.mark.parametrize("dt", [None, 0.002])
def test_the_saturation_acts_in_the_first_steps_asked_for(rabbit, dt):
    nominal, H, gain = rabbit
    box = Saturation.from_orbit(nominal, H, margin=0.2)
    common = dict(steps=2, velocity_error=0.5, keep=0, dt=dt)
    plain = walk(nominal, H, gain, **common)
    always = walk(nominal, H, gain, saturation=box, **common)
    first = walk(nominal, H, gain, saturation=box, saturated_steps=1, **common)
    never = walk(nominal, H, gain, saturation=box, saturated_steps=0, **common)
    assert always.section_error[0] != plain.section_error[0]  # the clip acts in step 1
    np.testing.assert_array_equal(never.section_error, plain.section_error)
    assert first.section_error[0] == always.section_error[0]
    assert not first.fell and first.steps == 2
