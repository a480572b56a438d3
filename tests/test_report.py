"""`hybridstab reproduce`: stages, reuse, summary.json, figures, animation and report.html.

One quick RABBIT run (module fixture) is shared; the humanoid's full run is the README's
main job. The browser check needs Debian's chromium: `.ci/run` installs it and sets
HYBRIDSTAB_REQUIRE_CHROMIUM=1, so there a missing browser fails instead of skipping.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess

import numpy as np
import pytest
from PIL import Image

from hybridstab import models
from hybridstab.cli import main
from hybridstab.report.animation import world_points
from hybridstab.report.results import ResultsError, load_stage

FIGURES = ("gait", "eigenvalues", "design_history", "estimation_errors", "phase_portraits")


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    folder = tmp_path_factory.mktemp("reproduce") / "rabbit"
    args = ["reproduce", "--out", str(folder), "--model", "rabbit", "--quick"]
    assert main([*args, "--omega", "20", "--transient"]) == 0
    return folder


def test_reproduce_writes_every_stage_and_the_summary(run):
    for name in ("gait", "analysis", "design", "simulation"):
        assert (run / f"{name}.json").is_file() and (run / f"{name}.npz").is_file()
    summary = json.loads((run / "summary.json").read_text())
    assert summary["format"] == "hybridstab-summary/2"
    assert summary["model"]["name"] == "rabbit"
    sim = summary["simulation"]
    assert sim["steps"] == 4 and sim["fell"] is False
    assert len(sim["section_error"]) == len(sim["estimation_error"]) == 4
    # The observer converges: 8 orders of magnitude below the initial error within 4 steps.
    assert sim["initial_estimation_error"] > 0.1
    assert sim["estimation_error"][-1] < 1e-8 * sim["initial_estimation_error"]
    assert sim["estimation_error_ratio"] < 1e-8
    assert sim["converged"] is False  # a 4-step walk is not the 100-step acceptance
    design = json.loads((run / "design.json").read_text())
    for part in ("controller", "observer"):
        assert summary[part]["rho_final"] == design[part]["rho_final"]
        assert summary[part]["rho_final"] <= summary[part]["target"]
    # The observer's transient refinement ran from the designed η and kept ρ(A22) bounded;
    # its η is the design's.
    tr = summary["transient"]
    assert tr["iterations"] <= 1 and tr["kick_final"] <= tr["kick_initial"]
    assert tr["rho_final"] <= tr["rho_max"] == 0.0053
    eta = np.load(run / "design.npz")["eta"]
    p = np.array(design["transient"]["state"]["p"])
    assert np.allclose(eta, np.append(p[:-1], np.exp(p[-1])), rtol=1e-14, atol=0)
    # The analysis is at the design's starting point η0 (reproduce's ω).
    assert summary["analysis"]["rho_A22"] == pytest.approx(design["observer"]["rho_initial"])
    assert summary["separation"]["A21_relative_norm"] < 1e-8
    assert set(summary["timings"]) == {"gait", "analysis", "design", "simulation", "report"}
    assert summary["versions"]["numpy"] == np.__version__
    # Figures as PNG and SVG, and the animation as a GIF with one frame per 1/20 s.
    for stem in FIGURES:
        assert (run / f"{stem}.png").stat().st_size > 10_000
        assert (run / f"{stem}.svg").read_text().lstrip().startswith("<?xml")
    sim_npz = load_stage(run, "simulation").arrays
    with Image.open(run / "walk.gif") as gif:
        frames = gif.n_frames
    duration = sim_npz["path_t"][-1] - sim_npz["path_t"][0]
    assert abs(frames - 20 * duration) <= 1


def test_reproduce_reuses_unchanged_stages_and_reruns_what_changed(run, capsys):
    def stamps() -> dict[str, int]:  # the lock file records each command's PID
        return {p.name: p.stat().st_mtime_ns for p in run.iterdir() if p.name != ".lock"}

    before = stamps()
    args = ["reproduce", "--out", str(run), "--model", "rabbit", "--quick"]
    assert main([*args, "--omega", "20", "--transient"]) == 0
    err = capsys.readouterr().err
    assert err.count("reused (inputs and outputs unchanged)") == 5
    assert stamps() == before
    other = run.parent / "changed"
    shutil.copytree(run, other)
    assert main(["reproduce", "--out", str(other), "--model", "rabbit", "--quick",
                 "--omega", "20", "--transient", "--steps", "2"]) == 0  # fmt: skip
    err = capsys.readouterr().err
    reused = set(re.findall(r"\] (\w+): reused", err))
    assert reused == {"gait", "analysis", "design"}
    assert json.loads((other / "summary.json").read_text())["simulation"]["steps"] == 2


def test_report_html_loads_every_figure_in_headless_chromium(run, tmp_path):
    browser = shutil.which("chromium") or shutil.which("chromium-browser")
    if browser is None:
        if os.environ.get("HYBRIDSTAB_REQUIRE_CHROMIUM"):
            pytest.fail("chromium is required (HYBRIDSTAB_REQUIRE_CHROMIUM) but not installed")
        pytest.skip("chromium not installed (Debian package chromium)")
    page = (run / "report.html").resolve()
    dom = subprocess.run(
        [browser, "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic",
         "--no-first-run", "--disable-background-networking", "--disable-component-update",
         "--disable-sync", f"--user-data-dir={tmp_path / 'profile'}",
         "--virtual-time-budget=10000", "--dump-dom", page.as_uri()],
        capture_output=True, text=True, timeout=120, check=True,
    ).stdout  # fmt: skip
    expected = re.search(r'data-figures-expected="(\d+)"', dom)
    loaded = re.search(r'data-figures-loaded="(\d+)"', dom)
    assert expected and loaded, "the page's load script did not run"
    assert int(expected.group(1)) == len(FIGURES) + 1  # and the animation
    assert loaded.group(1) == expected.group(1)
    for stem in (*FIGURES, "walk"):
        assert f'id="{stem}"' in dom


def test_animation_keeps_the_stance_foot_still_and_steps_onto_the_swing_foot(run):
    robot = models.load("rabbit")
    a = load_stage(run, "simulation").arrays
    stance = robot.skeleton[2].index("stance_foot")
    times, pts, steps = world_points(robot, a["path_t"], a["path_x"], a["path_step"], fps=50)
    assert len(times) == len(pts) == len(steps)
    for k in np.unique(steps):
        feet = pts[steps == k][:, :, stance]
        assert np.ptp(feet, axis=0).max() < 1e-12  # pinned during its step
    # Each new stance foot is where the previous swing foot landed (ahead, on the ground).
    first = [pts[steps == k][0, :, stance] for k in np.unique(steps)]
    assert np.all(np.diff(np.array(first)[:, 0]) > 0.1)
    assert np.allclose(np.array(first)[:, 2], 0.0, atol=1e-9)


def test_reproduce_bad_input_is_one_line(tmp_path, capsys):
    assert main(["reproduce", "--out", str(tmp_path / "x"), "--model", "compass-gait"]) == 2
    err = capsys.readouterr().err.strip()
    assert "no reference gait for 'compass-gait'" in err and "\n" not in err
    assert main(["reproduce", "--out", str(tmp_path / "y"), "--steps", "0"]) == 2
    assert "'--steps': 0 is not in the range 1<=x<=100000" in capsys.readouterr().err
    assert main(["reproduce", "--out", str(tmp_path / "z"), "--omega", "-1"]) == 2
    assert "'--omega': -1.0 is not in the range 0<x<=1000" in capsys.readouterr().err
    assert not (tmp_path / "z").exists()  # refused before anything was made
    (tmp_path / "design.json").write_text("{not json")
    with pytest.raises(ResultsError, match="design.json: not valid JSON"):
        load_stage(tmp_path, "design")


def test_summary_ratios_without_an_initial_estimation_error():
    from hybridstab.report.html import _simulation

    meta = {"velocity_error": 0.0, "seconds": 1.0, "simulation": {
        "steps": 2, "fell": False, "fall": "", "initial_estimation_error": 0.0,
        "section_error": [1e-3, 1e-4], "estimation_error": [0.0, 0.0]}}  # fmt: skip
    sim = _simulation(meta)
    assert sim["estimation_error_ratio"] is None and sim["converged"] is False
    assert sim["section_error_ratio"] == pytest.approx(0.1)


@pytest.mark.parametrize("pool_works", [True, False])
def test_the_walk_gif_renders_beside_the_other_figures(tmp_path, monkeypatch, pool_works):
    """render_beside renders the GIF in a spawned process; where that process breaks, the
    wait renders it here instead, the same file either way."""
    from concurrent.futures.process import BrokenProcessPool

    from hybridstab.report import html
    from hybridstab.report.animation import WalkFrames

    times = np.linspace(0.0, 0.4, 9)
    points = np.zeros((9, 3, 3))
    points[:, 0, 1] = times  # the hip walks forward, the feet stay
    points[:, 2, 1] = 1.0
    points[:, 0, 2] = 0.3
    frames = WalkFrames([(0, 1), (1, 2)], ["stance_foot", "hip", "swing_foot"], times,
                        points, np.zeros(9, dtype=int))  # fmt: skip
    if not pool_works:

        class Broken:
            def __init__(self, *args, **kwargs):
                pass

            def submit(self, *args, **kwargs):
                class Failed:
                    def result(self):
                        raise BrokenProcessPool("no process")

                return Failed()

            def shutdown(self):
                pass

        monkeypatch.setattr(html, "ProcessPoolExecutor", Broken)
    else:  # the spawned process renders it: this process's renderer must not be called

        def here(*args, **kwargs):
            raise AssertionError("rendered in this process")

        monkeypatch.setattr(html, "render_walk", here)
    out = tmp_path / "walk.gif"
    assert html.render_beside(frames, out, "test")() == 9
    with Image.open(out) as gif:
        assert gif.n_frames >= 2


def test_the_report_of_a_walk_that_fails_in_its_first_step(run, tmp_path, capsys):
    """A simulator error in the first step leaves no dense records (simulation.npz holds no
    array): the report is still written, without the walk's figures, and says it fell; a
    file with half of a group is refused in one line."""
    from hybridstab.storage import write_results

    folder = tmp_path / "fell"
    shutil.copytree(run, folder)
    meta = json.loads((folder / "simulation.json").read_text())
    meta.pop("npz_sha256", None)
    fall = "step 1, t = 0.2137 s: integrator DOP853 gave up"
    meta["simulation"] = {k: ([] if isinstance(v, list) else v)
                          for k, v in meta["simulation"].items()}  # fmt: skip
    meta["simulation"].update(steps=0, fell=True, fall=fall, fall_time=0.2137)
    write_results(folder, "simulation", meta, {})
    for name in ("walk.gif", "estimation_errors.png", "phase_portraits.png"):
        (folder / name).unlink(missing_ok=True)
    assert main(["report", str(folder)]) == 0, capsys.readouterr().err
    summary = json.loads((folder / "summary.json").read_text())
    assert summary["simulation"]["fell"] and summary["simulation"]["steps"] == 0
    assert not (folder / "walk.gif").exists() and (folder / "report.html").is_file()
    with np.load(run / "simulation.npz") as d:
        write_results(folder, "simulation", meta, {"t": d["t"]})
    assert main(["report", str(folder)]) == 2
    err = capsys.readouterr().err.strip()
    assert "simulation.npz: x: missing array (the file has t)" in err and "\n" not in err
