"""The robustness study (issue 17): scenarios, walks, results file, resume, Dask clusters.

One RABBIT quick folder is made per module; the studies walk 4 steps, 2 scenarios per
family and magnitude (12 scenarios in all), on a local cluster of 2 single-threaded
workers and on a real ``dask scheduler`` + ``dask worker`` started here.
"""

import json
import math
import os
import shutil
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from hybridstab.cli import main as hybridstab_main
from hybridstab.control.walk import initial_estimate, walk
from hybridstab.study import (
    FAMILIES,
    Outcome,
    StudyError,
    generate_scenarios,
    load_context,
    run_scenario,
    run_study,
    wilson_interval,
)
from hybridstab.study.cli import main as robustness_main
from hybridstab.study.cli import robustness
from hybridstab.study.robustness import DEFAULT_MARGIN, RESULTS, mismatched_robot

STEPS = 4
TOL = 1e-8
MAGNITUDES = {"estimation": [1.0, 2.0], "offset": [0.05], "mismatch": [0.1], "noise": [1.0]}
STUDY = {"families": list(MAGNITUDES), "scenarios": 2, "steps": STEPS, "magnitudes": MAGNITUDES,
         "seed": 3, "tol": TOL}  # fmt: skip
DASK = Path(sys.executable).with_name("dask")


@pytest.fixture(autouse=True)
def _no_scheduler_from_the_environment(monkeypatch):
    monkeypatch.delenv("DASK_SCHEDULER_ADDRESS", raising=False)


@pytest.fixture(scope="module")
def folder(tmp_path_factory, _isolated_cache):
    out = tmp_path_factory.mktemp("robustness") / "rabbit"
    # The paper's kind of observer (ω 20, refined): the fast default observer is stiff enough that
    # DOP853 at the tests' 1e-8 leaves a 2e-4 estimation error, and 1° of noise fells it.
    args = ["reproduce", "--model", "rabbit", "--quick", "--omega", "20", "--transient"]
    assert hybridstab_main([*args, "--out", str(out)]) == 0
    return out


@pytest.fixture(scope="module")
def context(folder):
    return load_context(folder)


@pytest.fixture(scope="module")
def local(folder, tmp_path_factory):
    """The reference study: a LocalCluster of 2 workers, results in their own folder."""
    out = tmp_path_factory.mktemp("local")
    seen = []
    result = run_study(folder, workers=2, out=out, show_progress=False, progress=seen.append,
                       **STUDY)  # fmt: skip
    return result, seen


def _essentials(path: Path) -> dict[str, dict]:
    lines = path.read_text().splitlines()
    return {o.key: o.essentials() for o in (Outcome.from_json(json.loads(x)) for x in lines[1:])}


# -- statistics ------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("successes", "trials", "lo", "hi"),
    [  # Wilson score intervals at 95% (Newcombe 1998; statsmodels' proportion_confint)
        (8, 10, 0.4901625, 0.9433178),
        (5, 10, 0.2365931, 0.7634069),
        (0, 10, 0.0, 0.2775328),
        (10, 10, 0.7224672, 1.0),
        (1, 20, 0.0088814, 0.2361312),
        (95, 100, 0.8882495, 0.9784563),
    ],
)
def test_wilson_interval_matches_known_values(successes, trials, lo, hi):
    got = wilson_interval(successes, trials)
    assert got == pytest.approx((lo, hi), abs=5e-7)
    assert 0.0 <= got[0] <= successes / trials <= got[1] <= 1.0


def test_wilson_interval_rejects_bad_counts():
    with pytest.raises(ValueError):
        wilson_interval(1, 0)
    with pytest.raises(ValueError):
        wilson_interval(3, 2)


# -- scenarios -------------------------------------------------------------------------------
def test_same_seed_same_scenarios_and_each_family_as_specified(context):
    assert set(MAGNITUDES) < set(FAMILIES)
    a = generate_scenarios(context, list(MAGNITUDES), MAGNITUDES, 5, seed=7)
    b = generate_scenarios(context, list(MAGNITUDES), MAGNITUDES, 5, seed=7)
    assert [s.to_json() for s in a] == [s.to_json() for s in b]
    other = generate_scenarios(context, list(MAGNITUDES), MAGNITUDES, 5, seed=8)
    assert [s.parameters for s in a] != [s.parameters for s in other]
    # A family's rows do not depend on which other families or magnitudes a study has.
    alone = generate_scenarios(context, ["offset"], {"offset": [0.05]}, 5, seed=7)
    assert [s.to_json() for s in alone] == [s.to_json() for s in a if s.family == "offset"]
    assert len({s.key for s in a}) == len(a) == 2 * 6 + 5 + 5 + 5
    robot, x0, e90 = context.robot, context.x0, context.reference_norm
    nq = robot.nq
    assert e90 == pytest.approx(0.9 * np.linalg.norm(x0[nq:]))
    for s in a:
        p = s.parameters
        if s.family == "estimation" and s.index < 0:  # the paper's direction
            assert p["velocity_error"] == pytest.approx(0.9 * s.magnitude)
        elif s.family == "estimation":
            e = np.array(p["error"])
            assert np.linalg.norm(e) == pytest.approx(s.magnitude * e90)
            assert not e[:nq].any()  # the velocity subspace
        elif s.family == "offset":
            delta = np.array(p["offset"])
            height, slope = context.guard(x0 + delta)
            assert abs(height) < 1e-12  # the swing foot starts on the ground
            assert np.linalg.norm(delta) == pytest.approx(s.magnitude, rel=0.05)
            assert p["liftoff_rate"] >= 0
        elif s.family == "noise":
            assert p["sigma_deg"] == s.magnitude and p["rate"] == 1000.0
        else:
            factors = np.array(p["mass_factors"] + p["inertia_factors"])
            assert factors.size == 2 * len(robot.desc.links)
            assert np.all(np.abs(factors - 1) <= s.magnitude)
    whole = generate_scenarios(context, ["estimation"], {"estimation": [1.0]}, 3, 0, "state")
    assert all(np.array(s.parameters["error"])[:nq].any() for s in whole if s.index >= 0)


def test_walk_options_keep_the_walk_and_a_plant_equal_to_the_model_changes_nothing(context):
    nominal, H, gain = context.nominal, context.H, context.gain
    paper = walk(nominal, H, gain, steps=2, keep=0, tol=TOL)
    # The paper-direction row at magnitude 1 is walk(velocity_error=0.9) itself.
    row = next(s for s in generate_scenarios(context, ["estimation"], {"estimation": [1.0]}, 1, 0)
               if s.index < 0)  # fmt: skip
    outcome = run_scenario(str(context.folder), context.digest, row.to_json(), 2, TOL, dt=0.0)
    assert outcome["final_section_error"] == paper.section_error[-1]
    assert outcome["final_estimation_error"] == paper.estimation_error[-1]
    # The same error through x_hat0 walks the same.
    x_hat0 = initial_estimate(context.x0, 0.9)
    same = walk(nominal, H, gain, steps=2, keep=0, tol=TOL, x_hat0=x_hat0)
    assert same.section_error == paper.section_error
    # A plant built from an unchanged description walks as the nominal model does.
    ones = [1.0] * len(context.robot.desc.links)
    plant = mismatched_robot(context.robot, ones, ones)
    mirror = walk(nominal, H, gain, steps=2, keep=0, tol=TOL, plant=plant)
    assert mirror.steps == paper.steps == 2 and not mirror.fell
    np.testing.assert_allclose(mirror.section_error, paper.section_error, rtol=1e-9)
    np.testing.assert_allclose(mirror.max_friction_ratio, paper.max_friction_ratio, rtol=1e-9)
    heavier = mismatched_robot(context.robot, [1.2] * len(ones), ones)
    other = walk(nominal, H, gain, steps=2, keep=0, tol=TOL, plant=heavier)
    assert abs(other.section_error[-1] - paper.section_error[-1]) > 1e-6
    with pytest.raises(ValueError, match="tol"):
        walk(nominal, H, gain, steps=1, tol=0.0)


def test_falls_at_the_initial_state_are_counted_at_t_0(context):
    """A contact check that fails at the walk's first point has ``fall_time`` 0.0 (the
    initial torque broke it), one later in the step its time; the summary counts the
    first kind as ``falls_at_start`` and the printed line says so."""
    from hybridstab.study.robustness import result_line, summarize

    nominal, H, gain = context.nominal, context.H, context.gain
    at_start = walk(nominal, H, gain, steps=1, keep=0, tol=TOL, velocity_error=0.0, mu=1e-9)
    assert at_start.fell and at_start.cause == "friction" and at_start.fall_time == 0.0
    friction = walk(nominal, H, gain, steps=1, keep=0, tol=TOL, velocity_error=0.0)
    peak = friction.max_friction_ratio[0]
    later = walk(nominal, H, gain, steps=1, keep=0, tol=TOL, velocity_error=0.0, mu=0.99 * peak)
    assert (
        later.fell and later.cause == "friction" and 0.0 < later.fall_time <= later.impact_times[0]
    )

    def outcome(i, cause, fall_time):
        return Outcome(f"e{i}", "estimation", 1.0, i, 0, {}, "fell", 1, True, 1, cause, "",
                       fall_time)  # fmt: skip

    rows = summarize(
        [outcome(0, "friction", 0.0), outcome(1, "foot-lifts", 0.0),
         outcome(2, "friction", 0.05), outcome(3, "integration", 0.0)],
        {"families": ["estimation"], "magnitudes": {"estimation": [1.0]}, "scenarios": 4},
    )  # fmt: skip
    assert rows[0]["falls_at_start"] == 2
    assert result_line(rows[0]).endswith("(foot-lifts 1, friction 2, integration 1), 2 at t = 0⁺")


def test_a_scenario_that_raises_is_an_error_outcome(context):
    bad = {"key": "x", "family": "estimation", "magnitude": 1.0, "index": 0, "seed": 0,
           "parameters": {"error": [1.0, 2.0]}}  # fmt: skip
    outcome = run_scenario(str(context.folder), context.digest, bad, 2, TOL)
    assert outcome["status"] == "error" and not outcome["fell"]
    assert outcome["error"].startswith("ValueError: ") and "\n" not in outcome["error"]
    json.dumps(outcome, allow_nan=False)


def test_a_fixed_step_walk_that_blows_up_is_walked_again_adaptively(context, monkeypatch):
    """The RK4 walk's non-finite state ("integration") is the integrator's failure: the
    scenario is walked again by DOP853 at the study's tol, and that outcome is recorded
    with ``integrator`` saying so; the other falls of the fixed step stand."""
    import hybridstab.control.walk as walk_module

    calls = []
    real = walk_module.walk

    def walk_once_blowing_up(*args, **options):
        calls.append(options)
        result = real(*args, **options)
        if len(calls) == 1:
            result.fell, result.cause, result.fall = True, "integration", "non-finite state"
        return result

    monkeypatch.setattr(walk_module, "walk", walk_once_blowing_up)
    scenario = {"key": "x", "family": "estimation", "magnitude": 0.0, "index": 0, "seed": 0,
                "parameters": {"velocity_error": 0.0}}  # fmt: skip
    outcome = run_scenario(str(context.folder), context.digest, scenario, 2, TOL, dt=0.002)
    assert [("dt" in c, c.get("tol")) for c in calls] == [(True, None), (False, TOL)]
    assert outcome["status"] == "walked" and outcome["integrator"] == "dop853 after rk4"
    calls.clear()  # noise walks need the fixed step: their blow-up stands
    noise = {"key": "n", "family": "noise", "magnitude": 0.01, "index": 0, "seed": 0,
             "parameters": {"sigma_deg": 0.01, "rate": 1000.0, "draw": 3}}  # fmt: skip
    outcome = run_scenario(str(context.folder), context.digest, noise, 2, TOL, dt=0.002)
    assert len(calls) == 1 and outcome["cause"] == "integration"
    assert outcome["integrator"] == "rk4"
    monkeypatch.setattr(walk_module, "walk", real)
    assert run_scenario(str(context.folder), context.digest, scenario, 2, TOL,
                        dt=0.002)["integrator"] == "rk4"  # fmt: skip


# -- the study -------------------------------------------------------------------------------
def test_local_study_records_summarizes_and_draws(folder, local, context):
    result, seen = local
    lines = result.results_path.read_text().splitlines()
    header = json.loads(lines[0])
    assert header["format"] == "hybridstab-robustness/1"
    assert header["settings"]["steps"] == STEPS and header["settings"]["tol"] == TOL
    assert header["settings"]["saturation"] == DEFAULT_MARGIN  # the walks' input clip
    assert len(lines) == 1 + 12 == 1 + len(result.outcomes)
    assert [p.done for p in seen] == list(range(1, 13)) and seen[-1].total == 12
    assert all(o.status != "error" for o in result.outcomes), [o.error for o in result.outcomes]
    summary = json.loads(result.summary_path.read_text())
    assert summary == json.loads(json.dumps(result.summary))
    rows = summary["results"]
    assert [(r["family"], r["magnitude"]) for r in rows] == [
        ("estimation", 1.0), ("estimation", 2.0), ("offset", 0.05), ("mismatch", 0.1),
        ("noise", 1.0),
    ]  # fmt: skip
    # The noise family records its RMS estimation error and torques; the walks were fixed-step.
    noise = [o for o in result.outcomes if o.family == "noise"]
    assert all(o.rms_estimation_error > 0 and o.rms_torque > 0 for o in noise)
    assert header["settings"]["dt"] == 0.002 and rows[-1]["median_rms_torque"] > 0
    for row in rows:
        assert row["walked"] == row["recorded"] == 2
        assert row["success_rate"] == row["successes"] / 2
        assert row["wilson_95"] == pytest.approx(list(wilson_interval(row["successes"], 2)))
    # Each worker loaded the folder once, in its first task, and reused it.
    loads: dict[str, int] = {}
    for o in result.outcomes:
        loads[o.worker] = loads.get(o.worker, 0) + (o.load_seconds > 0)
    assert 1 <= len(loads) <= 2 and set(loads.values()) == {1}
    # The paper's own 90% error walks (the rabbit's design keeps walking).
    assert rows[0]["paper_direction"]["status"] == "walked"
    assert all((result.results_path.parent / f"robustness.{e}").stat().st_size > 1000
               for e in ("png", "svg"))  # fmt: skip
    # Same seed, same outcomes: two scenarios walked here, in this process.
    for o in result.outcomes[:2]:
        sc = {k: getattr(o, k) for k in ("family", "magnitude", "index", "seed", "parameters")}
        again = Outcome.from_json(run_scenario(str(folder), context.digest, sc, STEPS, TOL))
        assert again.essentials() == o.essentials()


def test_resume_after_a_killed_study_loses_nothing_and_redoes_nothing(folder, local, tmp_path):
    result, _ = local
    lines = result.results_path.read_text().splitlines(keepends=True)
    kept = "".join(lines[:5])  # the header and 4 outcomes
    (tmp_path / RESULTS).write_text(kept + lines[5][:40])  # and a line cut short
    seen = []
    resumed = run_study(folder, workers=1, out=tmp_path, resume=True, show_progress=False,
                        progress=seen.append, figures=False, **STUDY)  # fmt: skip
    done_before = {json.loads(x)["key"] for x in lines[1:5]}
    walked = [p.outcome.key for p in seen]
    assert sorted(walked) == sorted(set(_essentials(result.results_path)) - done_before)
    text = (tmp_path / RESULTS).read_text()
    assert text.startswith(kept)
    assert _essentials(tmp_path / RESULTS) == _essentials(result.results_path)
    assert resumed.summary["results"] == result.summary["results"]
    assert resumed.summary["scenarios"]["walked_now"] == 8
    # Nothing left to do: no cluster, nothing walked, nothing appended.
    again = run_study(folder, out=tmp_path, resume=True, show_progress=False, figures=False,
                      workers=1, **STUDY)  # fmt: skip
    assert again.summary["scenarios"]["walked_now"] == 0
    assert (tmp_path / RESULTS).read_text() == text
    # Another study's settings, or no --resume, are refused (one line).
    with pytest.raises(StudyError, match=r"other settings \(steps 4 ≠ 3\)"):
        run_study(folder, out=tmp_path, resume=True, **{**STUDY, "steps": 3})
    with pytest.raises(StudyError, match="pass --resume to continue it or --restart"):
        run_study(folder, out=tmp_path, **STUDY)


@pytest.mark.parametrize(
    ("options", "message"),
    [
        ({"families": ["walking"]}, "family: expected one of estimation, offset, mismatch"),
        ({"families": ["noise"], "dt": 0.0}, "noise: sampled measurements need the fixed-step"),
        ({"dt": 0.5}, "dt: expected 0 (adaptive) or a step in (0, 0.05] s, got 0.5"),
        ({"noise_rate": 0.0}, "noise rate: expected a positive number of Hz, got 0.0"),
        (
            {"families": ["offset"], "magnitudes": {"estimation": [1.0]}},
            "magnitudes of estimation: estimation is not among the study's families (offset)",
        ),
        ({"magnitudes": {"estimation": [0.0]}}, "expected finite numbers > 0, got 0.0"),
        ({"magnitudes": {"offset": [-1.0]}}, "expected finite numbers > 0, got -1.0"),
        ({"magnitudes": {"offset": [math.nan]}}, "expected finite numbers > 0, got nan"),
        ({"magnitudes": {"estimation": [math.inf]}}, "expected finite numbers > 0, got inf"),
        ({"magnitudes": {"mismatch": [1.0]}}, "mismatch: expected numbers below 1"),
        ({"magnitudes": {"gravity": [1.0]}}, "magnitudes: expected a family of"),
        ({"scenarios": 0}, "scenarios: expected a positive integer, got 0"),
        ({"scenarios": -3}, "scenarios: expected a positive integer, got -3"),
        ({"steps": 0}, "steps: expected a positive integer, got 0"),
        ({"tol": 0.0}, "tol: expected a number in (0, 1), got 0.0"),
        ({"workers": 0}, "workers: expected a positive integer, got 0"),
    ],
)
def test_bad_inputs_are_one_line_errors(folder, options, message):
    with pytest.raises(StudyError) as info:
        run_study(folder, **options)
    assert isinstance(info.value, ValueError)
    assert message in str(info.value) and "\n" not in str(info.value)


def test_a_folder_without_a_design_and_an_unreachable_scheduler_fail_fast(folder, tmp_path):
    bare = tmp_path / "bare"
    bare.mkdir()
    for name in ("gait.json", "gait.npz"):
        shutil.copyfile(folder / name, bare / name)
    with pytest.raises(StudyError, match=r"no design \(design.npz\): run `hybridstab design"):
        run_study(bare)
    port = _free_port()  # nothing listens there
    start = time.perf_counter()
    with pytest.raises(StudyError) as info:
        run_study(folder, scheduler=f"tcp://127.0.0.1:{port}", out=tmp_path)
    assert time.perf_counter() - start < 15
    assert f"scheduler tcp://127.0.0.1:{port}: unreachable within 5 s" in str(info.value)
    assert "\n" not in str(info.value)
    assert not (tmp_path / RESULTS).exists()
    # The command: exit status 2 and one line.
    runner = CliRunner()
    run = runner.invoke(robustness, [str(folder), "--magnitudes", "estimation=1,zero"])
    assert run.exit_code == 2 and "expected finite numbers > 0" in run.output
    assert robustness_main([str(bare), "--quiet"]) == 2


# -- a real Dask cluster ---------------------------------------------------------------------
def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _stop(process: subprocess.Popen) -> None:
    if process.poll() is None:
        process.terminate()
        try:
            process.wait(timeout=15)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait(timeout=15)


@pytest.fixture
def cluster(tmp_path, request):
    """``dask scheduler`` and one ``dask worker`` (1 process, 1 thread) on 127.0.0.1, with
    this process's environment (HYBRIDSTAB_CACHE_DIR included); always stopped."""
    port = _free_port()
    address = f"tcp://127.0.0.1:{port}"
    env = dict(os.environ)
    logs = tmp_path / "dask-logs"
    logs.mkdir()
    started, files = [], []

    def start(*args: str, log: str) -> subprocess.Popen:
        files.append(open(logs / log, "wb"))  # noqa: SIM115 — closed by the finalizer
        process = subprocess.Popen(
            [str(DASK), *args], env=env, cwd=tmp_path, stdin=subprocess.DEVNULL,
            stdout=files[-1], stderr=subprocess.STDOUT,
        )  # fmt: skip
        started.append(process)
        return process

    def stop_all() -> None:
        for process in reversed(started):
            _stop(process)
        for fh in files:
            fh.close()

    request.addfinalizer(stop_all)
    scheduler = start("scheduler", "--host", "127.0.0.1", "--port", str(port),
                      "--no-dashboard", "--no-show", log="scheduler.log")  # fmt: skip
    deadline = time.monotonic() + 60
    while True:
        try:
            socket.create_connection(("127.0.0.1", port), timeout=1).close()
            break
        except OSError:
            if scheduler.poll() is not None or time.monotonic() > deadline:
                pytest.fail(f"dask scheduler did not start: {(logs / 'scheduler.log').read_text()}")
            time.sleep(0.2)
    start("worker", address, "--nworkers", "1", "--nthreads", "1", "--no-dashboard",
          "--local-directory", str(tmp_path / "dask-worker"), log="worker.log")  # fmt: skip
    return address


def test_a_study_on_a_running_dask_cluster_equals_the_local_one(folder, local, cluster, tmp_path):
    result, _ = local
    copy = tmp_path / "copy"
    shutil.copytree(folder, copy, ignore=shutil.ignore_patterns("robustness*", ".lock"))
    args = [str(copy), "--scheduler", cluster, "--scenarios", "2", "--steps", str(STEPS),
            "--seed", "3", "--tol", str(TOL), "--quiet", "--magnitudes", "estimation=1,2",
            "--magnitudes", "offset=0.05", "--magnitudes", "mismatch=0.1", "--magnitudes",
            "noise=1", "--out", str(tmp_path / "out"),
            *[a for f in MAGNITUDES for a in ("--family", f)]]  # fmt: skip
    run = CliRunner().invoke(robustness, args)
    assert run.exit_code == 0, run.output
    lines = [x for x in run.stdout.splitlines() if x.strip()]
    assert len(lines) == 5 and lines[0].startswith("estimation 1 ")
    assert not (copy / RESULTS).exists()  # --out: the results went there
    assert _essentials(tmp_path / "out" / RESULTS) == _essentials(result.results_path)
    lines = (tmp_path / "out" / RESULTS).read_text().splitlines()
    workers = {json.loads(x)["worker"] for x in lines[1:]}
    assert len(workers) == 1  # the one worker process of the cluster


def test_reproduce_robustness_reports_a_small_study_and_marks_a_stale_one(tmp_path, capsys):
    from hybridstab.cli import main

    folder = tmp_path / "rr"
    args = ["reproduce", "--model", "rabbit", "--quick", "--robustness", "--out", str(folder)]
    assert main(args) == 0, capsys.readouterr().err
    out = capsys.readouterr().out
    assert "robustness estimation 0.5: " in out
    summary = json.loads((folder / "summary.json").read_text())
    (row,) = summary["robustness"]["results"]
    assert row["family"] == "estimation" and row["walked"] == 2
    assert row["falls_at_start"] >= 0
    page = (folder / "report.html").read_text()
    assert "<h2>Robustness</h2>" in page and 'id="robustness"' in page
    assert "robustness" in summary["timings"]
    # A new design makes the study stale: the report says so instead of showing it.
    assert main(["design", str(folder), "--no-controller", "--omega", "24", "--max-iter", "1"]) == 0
    assert main(["report", str(folder)]) == 2  # the walk, too, is the old design's
    assert main(["simulate", str(folder), "--steps", "2"]) == 0
    assert main(["report", str(folder)]) == 0
    capsys.readouterr()
    page = (folder / "report.html").read_text()
    assert "was made for another gait or design" in page and 'id="robustness"' not in page


def test_terrain_walks_on_level_ground_like_the_nominal_walk_and_falls_on_steep_steps(
    folder, tmp_path
):
    from hybridstab.control.walk import walk
    from hybridstab.study.robustness import load_context, run_study

    context = load_context(str(folder), None)
    level = walk(context.nominal, context.H, context.gain, steps=3, velocity_error=0.0,
                 keep=0, ground=np.zeros(3))  # fmt: skip
    plain = walk(context.nominal, context.H, context.gain, steps=3, velocity_error=0.0, keep=0)
    assert level.section_error == plain.section_error and not level.fell
    with pytest.raises(ValueError, match="ground: expected 3 finite heights"):
        walk(context.nominal, context.H, context.gain, steps=3, ground=np.zeros(2))
    out = tmp_path / "study"
    result = run_study(folder, families=["terrain"], scenarios=3,
                       magnitudes={"terrain": [1e-6, 0.08]}, steps=3, seed=1, out=out,
                       workers=1, show_progress=False, figures=False)  # fmt: skip
    rows = {row["magnitude"]: row for row in result.summary["results"]}
    assert rows[1e-6]["successes"] == 3 and rows[1e-6]["mean_steps"] == 3
    assert rows[0.08]["successes"] == 0 and rows[0.08]["mean_steps"] < 3
    again = run_study(
        folder,
        families=["terrain"],
        scenarios=3,
        magnitudes={"terrain": [1e-6, 0.08]},
        steps=3,
        seed=1,
        out=tmp_path / "again",
        workers=1,
        show_progress=False,
        figures=False,
    )
    assert [o.essentials() for o in again.outcomes] == [o.essentials() for o in result.outcomes]
