"""The stage-by-stage tour (`gait` → `analyze` → `design` → `simulate` → `report`) as a user
runs it: from the shipped reference gait it gives the main job's result, and from a gait
the tool has just designed it goes through every stage."""

import json
from pathlib import Path

import numpy as np
import pytest

from hybridstab.cli import main


def _stage(args: list[str], capsys) -> str:
    status = main(args)
    captured = capsys.readouterr()
    assert status == 0, captured.err
    return captured.out


def _tour(folder: Path, capsys, *, design: tuple[str, ...] = (), steps: int = 4,
          analyze: tuple[str, ...] = ("--no-fd", "--no-sensitivities")) -> dict:  # fmt: skip
    _stage(["analyze", str(folder), *analyze], capsys)
    _stage(["design", str(folder), *design], capsys)
    _stage(["simulate", str(folder), "--steps", str(steps)], capsys)
    _stage(["report", str(folder)], capsys)
    return json.loads((folder / "summary.json").read_text())


def test_the_stage_commands_give_the_main_jobs_result(tmp_path, capsys):
    main_job = tmp_path / "reproduce"
    _stage(["reproduce", "--out", str(main_job), "--model", "rabbit", "--quick"], capsys)
    tour = tmp_path / "tour"
    _stage(["gait", "rabbit", "--reference", "--out", str(tour)], capsys)
    summary = _tour(tour, capsys)
    for name in ("gait.json", "gait.npz"):
        assert (tour / name).read_bytes() == (main_job / name).read_bytes()
    with np.load(tour / "design.npz") as a, np.load(main_job / "design.npz") as b:
        assert set(a.files) == set(b.files)
        for key in a.files:
            assert np.array_equal(a[key], b[key]), key
    with np.load(tour / "analysis.npz") as a, np.load(main_job / "analysis.npz") as b:
        assert all(np.array_equal(a[k], b[k]) for k in ("A11", "A22", "A"))
    expected = json.loads((main_job / "summary.json").read_text())
    names = ("controller", "observer", "start", "transient")
    parts = [p for p in names if expected.get(p)]
    assert [p for p in names if summary.get(p)] == parts
    for part in parts:
        for key in ("iterations", "met", "rho_final"):
            assert summary[part][key] == expected[part][key], (part, key)
    assert summary["simulation"]["section_error"] == expected["simulation"]["section_error"]


def test_a_freshly_designed_rabbit_gait_goes_through_every_stage(tmp_path, capsys):
    folder = tmp_path / "fresh"
    _stage(["gait", "rabbit", "--speed", "0.55", "--out", str(folder)], capsys)
    summary = _tour(folder, capsys, design=("--max-iter", "2"))
    sim = summary["simulation"]
    assert sim["steps"] == 4 and not sim["fell"]
    assert sim["estimation_error"][-1] < 1e-3 * sim["initial_estimation_error"]
    assert summary["gait"]["fixed_point_residual"] < 1e-9


@pytest.mark.slow
def test_a_freshly_designed_humanoid_gait_walks_the_papers_experiment(tmp_path, capsys):
    folder = tmp_path / "humanoid"
    _stage(["gait", "humanoid3d", "--speed", "0.6", "--out", str(folder)], capsys)
    summary = _tour(folder, capsys, steps=100, analyze=("--no-fd",))
    assert summary["controller"]["met"] and summary["observer"]["met"]
    sim = summary["simulation"]
    assert sim["steps"] == 100 and not sim["fell"]
    assert sim["section_error_ratio"] <= 1e-6 and sim["estimation_error_ratio"] <= 1e-8
