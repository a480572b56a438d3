"""The observer-based walk: plant and observer from a 90% velocity-estimation error."""

import json
import shutil

import numpy as np

from hybridstab.cli import main
from hybridstab.control.walk import initial_estimate
from hybridstab.gait.files import REFERENCE_DIR


def test_initial_estimate_misses_the_velocities_by_the_fraction():
    x = np.arange(1.0, 7.0)
    x_hat = initial_estimate(x, 0.9)
    np.testing.assert_array_equal(x_hat[:3], x[:3])
    np.testing.assert_allclose(x[3:] - x_hat[3:], 0.9 * x[3:])


def test_simulate_cli_walks_and_the_estimate_converges(tmp_path, capsys):
    folder = tmp_path / "rabbit"
    shutil.copytree(REFERENCE_DIR / "rabbit", folder)
    assert main(["simulate", str(folder), "--initial", "--steps", "4", "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary == json.loads((folder / "simulation.json").read_text())
    sim = summary["simulation"]
    assert sim["steps"] == 4 and not sim["fell"]
    est, sec = sim["estimation_error"], sim["section_error"]
    # η0 at the design's ω (400) on RABBIT: the estimate locks on within the first step.
    assert est[-1] < 1e-6 * sim["initial_estimation_error"]
    assert sec[-1] < sec[0]
    assert min(sim["min_normal_force_per_weight"]) > 0
    assert max(sim["max_friction_ratio"]) < 0.6
    with np.load(folder / "simulation.npz") as data:
        assert data["x"].shape[1] == 10 and data["x_hat"].shape == data["x"].shape


def test_simulate_without_a_design_says_what_to_run(tmp_path, capsys):
    folder = tmp_path / "rabbit"
    shutil.copytree(REFERENCE_DIR / "rabbit", folder)
    assert main(["simulate", str(folder), "--steps", "2"]) == 2
    err = capsys.readouterr().err
    assert "design.npz: no such file" in err and "hybridstab design" in err
