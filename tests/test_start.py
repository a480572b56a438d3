"""The controller's start refinement: the first instant's contact excess and its design.

At t = 0⁺ the plant is on its orbit and the torque comes from the estimate alone
(``control.start``); the refinement shrinks the excess over random velocity errors with
ρ(A11) kept ≤ 0.76 (``stabilize.design_controller_start``). RABBIT runs in seconds, but its
controller family is degenerate (every H gives its loop the same torques), so the
sensitivities and the design are checked on the humanoid.
"""

import json
import shutil

import numpy as np
import pytest

from hybridstab.cli import main
from hybridstab.control import NominalOrbit, default_gain, selector, unvec, vec
from hybridstab.control.start import contact_excess
from hybridstab.control.walk import walk
from hybridstab.design.stabilize import start_errors, start_excess
from hybridstab.gait.files import REFERENCE_DIR, reference_gait
from hybridstab.hybrid import numeric


@pytest.fixture(scope="module")
def humanoid():
    nominal = NominalOrbit.from_gait(reference_gait("humanoid3d"))
    loop = numeric(nominal.closed_loop(selector(nominal.robot)))
    return nominal, loop, loop.Delta(nominal.x_star)


@pytest.fixture(scope="module")
def rabbit():
    nominal = NominalOrbit.from_gait(reference_gait("rabbit"))
    loop = numeric(nominal.closed_loop(selector(nominal.robot)))
    return nominal, loop, loop.Delta(nominal.x_star)


def test_the_excess_is_positive_exactly_where_the_walk_falls_at_t_0(rabbit):
    """g(e) > 0 ⟺ the walk from x̂0 = x0 − e fails its contact check at its first point
    (fall_time 0.0); the errors span both sides (norms up to 4 × E90)."""
    nominal, loop, x0 = rabbit
    errors = 4.0 * start_errors(x0, count=40, seed=1)
    g, _ = contact_excess(loop, nominal.robot, x0, errors, 0.6)
    assert (g > 0).any() and (g < 0).any()
    H, gain = selector(nominal.robot), default_gain(nominal, omega=48)
    for e, excess in zip(errors[:12], g[:12], strict=True):
        w = walk(nominal, H, gain, steps=1, keep=0, tol=1e-8, x_hat0=x0 - e)
        at_start = w.fell and w.cause in ("foot-lifts", "friction") and w.fall_time == 0.0
        assert at_start == (excess > 0), (excess, w.fall)


def test_the_excess_has_exact_sensitivities(humanoid):
    """∂g/∂ξ (one LU of the constrained system per error) against central differences in
    ξ = vec H, and the smooth excess k and ∂k by the chain rule."""
    nominal, loop, x0 = humanoid
    robot = nominal.robot
    errors = 2.0 * start_errors(x0, count=6, seed=2)
    rng = np.random.default_rng(3)
    H = selector(robot) + 0.1 * rng.normal(size=selector(robot).shape)
    p = vec(H)
    g, dg = contact_excess(loop.with_constraints(H=H), robot, x0, errors, 0.6, derivative=True)
    h = 1e-6
    fd = np.empty_like(dg)
    for j in range(p.size):
        step = np.zeros(p.size)
        step[j] = h
        up = contact_excess(
            loop.with_constraints(H=unvec(p + step, robot.m)), robot, x0, errors, 0.6
        )
        down = contact_excess(
            loop.with_constraints(H=unvec(p - step, robot.m)), robot, x0, errors, 0.6
        )
        fd[:, j] = (up[0] - down[0]) / (2 * h)
    assert np.abs(dg).max() > 1e-3
    assert np.abs(fd - dg).max() <= 1e-6 * np.abs(dg).max()
    k, dk = start_excess(g, dg)
    k_up, _ = start_excess(g + 1e-7)
    np.testing.assert_allclose((k_up - k) / 1e-7, (dk / dg)[:, 0], rtol=1e-5)
    assert np.all(k > 0) and np.all(k >= g + 0.03 - 1e-12)  # softplus lies above its kink


def test_design_cli_refines_the_start_and_keeps_it_in_the_design(tmp_path, capsys):
    """``hybridstab design --start``: design.json's ``start`` after the controller, its
    κ not above its start and ρ(A11) ≤ 0.76 (the true Jacobian in design.npz), ξ in
    design.npz the refined one; a fresh controller design drops it."""
    folder = tmp_path / "humanoid3d"
    shutil.copytree(REFERENCE_DIR / "humanoid3d", folder)
    # The controller to its target first (how many iterations depends on the CPU's rounding).
    assert main(["design", str(folder), "--no-observer", "--no-h2"]) == 0
    args = ["design", str(folder), "--no-observer", "--no-h2", "--start", "--resume",
            "--max-iter", "4"]  # fmt: skip
    assert main(args) == 0, capsys.readouterr().err
    out = capsys.readouterr().out
    assert "start      κ (first-instant contact excess, 300 velocity errors)" in out
    record = json.loads((folder / "design.json").read_text())
    start = record["start"]
    assert start["method"] == "start" and len(start["iterations"]) <= 4
    assert start["kick_final"] < 0.8 * start["kick_initial"] and start["rho_final"] <= 0.76
    with np.load(folder / "design.npz") as d:
        np.testing.assert_array_equal(d["xi"], start["state"]["p"])
        assert np.abs(np.linalg.eigvals(d["A11"])).max() == pytest.approx(start["rho_final"])
    again = [
        "design",
        str(folder),
        "--no-observer",
        "--no-transient",
        "--no-start",
        "--no-h2",
        "--max-iter",
        "1",
    ]
    assert main(again) == 0
    assert "dropping the finished start refinement" in capsys.readouterr().err
    assert "start" not in json.loads((folder / "design.json").read_text())
