"""Minimal sensor sets (issue 19): the detectability test, the sensors study and a run
folder's own sensor sets.

The detectability test runs on the shipped humanoid gait (its set without yaw channels
must be refused, the full one not); the study runs on a RABBIT quick folder, every one of
its 31 IMU subsets, with the observer design cut to 0 iterations (each candidate's η0 is
evaluated, the full set's already meets the target) and 25-step walks (enough for
ρ(A11)ᵏ to bring the section error below 1% of its start); the greedy elimination's first
round runs the same way (none of RABBIT's 4-channel sets walks from its η0, which ends
it). A folder's ``sensor_sets.toml`` is then used by ``reproduce --sensors`` and the stage
commands alike. The slow test runs the greedy elimination with the real design settings
on a folder designed from the paper's ω 20 with the transient refinement.
"""

import dataclasses
import json
import shutil
import tomllib

import numpy as np
import pytest

from hybridstab.cli import main as hybridstab_main
from hybridstab.control import NominalOrbit
from hybridstab.design.sensitivity import OrbitLinearization
from hybridstab.design.sensors import DETECT_TOL, detectability
from hybridstab.gait.files import REFERENCE_DIR, SENSOR_SETS, load_gait
from hybridstab.study.engine import StudyError
from hybridstab.study.sensors import (
    RESULTS,
    Candidate,
    channel_candidates,
    choose,
    imu_candidates,
    physical_imus,
    run_sensor_study,
    toml_block,
)

QUICK = {"max_iter_observer": 0, "max_iter_transient": 0, "steps": 25}


def _linearization(gait, name, channels):
    robot = gait.robot.with_sensor_set(name, channels)
    nominal = NominalOrbit.from_gait(dataclasses.replace(gait, robot=robot), name)
    return OrbitLinearization(nominal)


def test_the_humanoid_without_yaw_sensors_is_refused_and_with_them_is_not():
    gait = load_gait(REFERENCE_DIR / "humanoid3d")
    desc = gait.robot.desc
    every = desc.imu_channels(desc.sensor_links(gait.robot.sensor_sets[0]))
    full = detectability(_linearization(gait, "test:all", every))
    assert full.detectable and not full.unobservable and full.reason() == ""
    assert full.margin > 1e3 * DETECT_TOL
    no_yaw = tuple(c for c in every if not c.endswith(".yaw"))
    refused = detectability(_linearization(gait, "test:no-yaw", no_yaw))
    assert not refused.detectable
    worst = max(refused.unobservable, key=lambda m: abs(m.eigenvalue))
    # The torso's yaw error turns with the step's relabelling and nothing sees it.
    assert abs(worst.eigenvalue - (-1)) < 1e-6 and worst.margin < 1e-12
    assert "torso_yaw" in worst.names(refused.state_names)
    assert refused.reason().startswith("undetectable: the error mode λ = -1 in torso_yaw")
    # Every other mode is seen as well as the full set's are (a gap of orders of magnitude).
    others = [m for m in refused.modes if m is not worst]
    assert min(m.margin for m in others) > 1e3 * DETECT_TOL


def test_candidates_blocks_and_physical_imus():
    gait = load_gait(REFERENCE_DIR / "rabbit")
    desc = gait.robot.desc
    sets = imu_candidates(desc, gait.robot.sensor_sets[0])
    assert len(sets) == 31 and len({c.name for c in sets}) == 31
    assert [len(c.links) for c in sets] == sorted((len(c.links) for c in sets), reverse=True)
    assert len(imu_candidates(desc, gait.robot.sensor_sets[0], max_size=2)) == 15
    assert physical_imus(desc, ("torso", "stance_femur")) == (
        "stance_femur",
        "swing_femur",
        "torso",
    )
    block = toml_block(Candidate("torso+stance_femur", ("torso", "stance_femur"), ()))
    assert tomllib.loads(block) == {
        "sensors": {"torso_stance_femur": {"links": ["torso", "stance_femur"]}}
    }
    # The block is a sensor set the robot file accepts.
    assert desc.with_sensors("torso_stance_femur", desc.imu_channels(("torso", "stance_femur")))


def test_the_greedy_rounds_drop_one_channel_each_and_continue_from_the_least_kick():
    gait = load_gait(REFERENCE_DIR / "humanoid3d")
    desc = gait.robot.desc
    links = desc.sensor_links(gait.robot.sensor_sets[0])
    full = Candidate("+".join(links), links, desc.imu_channels(links))
    first = channel_candidates(full)
    assert len(first) == 15 and first[0].name == "-torso.yaw" and first[0].key == "greedy14"
    second = channel_candidates(first[4])  # the set without stance_femur.roll
    assert second[0].name == "-stance_femur.roll-torso.yaw" and len(second) == 14
    assert all("stance_femur.roll" not in c.channels for c in second)
    block = tomllib.loads(toml_block(second[0]))["sensors"]["greedy13"]
    assert tuple(block["channels"]) == second[0].channels
    records = [
        {"name": "a", "walks": True, "kick_final": 0.3, "rho_final": 1e-4},
        {"name": "b", "walks": True, "kick_final": 0.2, "rho_final": 4e-3},
        {"name": "c", "walks": False, "kick_final": 0.1, "rho_final": 1e-5},
        {"name": "d", "walks": True, "kick_final": 0.2, "rho_final": 1e-3},
    ]
    assert choose(records)["name"] == "d"
    assert choose([r | {"walks": False} for r in records]) is None


@pytest.fixture(scope="module")
def folder(tmp_path_factory, _isolated_cache):
    out = tmp_path_factory.mktemp("sensors") / "rabbit"
    assert hybridstab_main(["reproduce", "--model", "rabbit", "--quick", "--out", str(out)]) == 0
    return out


@pytest.fixture(scope="module")
def study(folder):
    return run_sensor_study(folder, workers=2, show_progress=False, **QUICK)


def test_the_study_tries_every_subset_and_finds_the_walking_ones(study, folder):
    records = {r["name"]: r for r in study.records}
    assert len(records) == 31 and not study.summary["errors"]
    full = records["torso+stance_femur+swing_femur+stance_tibia+swing_tibia"]
    assert full["detectable"] and full["reached"] and full["walks"]
    assert full["walk_steps"] == 25 and full["status"] == "designed"
    assert len(full["eta"]) == 10 * 5 + 1  # (vec L0, ε) of the 10-state, 5-channel observer
    assert {r["status"] for r in records.values()} <= {"designed", "refused"}
    fewest = min(r["imus"] for r in records.values() if r.get("walks"))
    assert {s["name"] for s in study.summary["smallest"]} == {
        name for name, r in records.items() if r.get("walks") and r["imus"] == fewest
    }
    assert study.summary["walking"] == sum(bool(r.get("walks")) for r in records.values()) >= 1
    walking = {name for name, r in records.items() if r.get("walks")}
    assert {f["name"] for f in study.summary["found"]} == walking - {full["name"]}
    smallest = study.summary["smallest"]
    assert smallest and all(tomllib.loads(s["toml"]) for s in smallest)
    lines = (folder / RESULTS).read_text().splitlines()
    assert len(lines) == 32 and json.loads(lines[0])["settings"]["steps"] == 25
    assert (folder / "sensors.json").is_file() and (folder / "sensors.png").is_file()


def test_resume_walks_nothing_again_and_other_settings_are_refused(study, folder):
    again = run_sensor_study(folder, resume=True, show_progress=False, **QUICK)
    assert [r["name"] for r in again.records] == [r["name"] for r in study.records]
    assert again.summary["evaluated_now"] == 0 and study.summary["evaluated_now"] == 31
    with pytest.raises(StudyError, match="holds 31 results"):
        run_sensor_study(folder, show_progress=False, **QUICK)
    with pytest.raises(StudyError, match="made with other settings"):
        run_sensor_study(folder, resume=True, show_progress=False, **{**QUICK, "steps": 26})


def test_bad_input_is_one_line_and_exit_2(tmp_path, folder, capsys):
    assert hybridstab_main(["sensors", str(tmp_path)]) == 2
    assert "no design (design.npz)" in capsys.readouterr().err
    assert hybridstab_main(["sensors", str(folder), "--max-size", "0"]) == 2
    assert "max-size: expected a count ≥ 1" in capsys.readouterr().err
    assert hybridstab_main(["sensors", str(folder), "--resume", "--restart"]) == 2
    assert "expected one of them" in capsys.readouterr().err


def test_the_report_shows_the_study(study, folder):
    assert hybridstab_main(["report", str(folder)]) == 0
    page = (folder / "report.html").read_text()
    assert "<h2>Sensor sets</h2>" in page and 'id="sensors"' in page
    summary = json.loads((folder / "summary.json").read_text())["sensors"]
    assert summary["candidates"] == 31 and summary["walking"] == study.summary["walking"]


def test_a_greedy_round_with_no_walking_set_ends_the_elimination(folder, tmp_path):
    copy = _copy(folder, tmp_path / "greedy")
    result = run_sensor_study(copy, candidates="channels", workers=2, show_progress=False,
                              **QUICK)  # fmt: skip
    names = [r["name"] for r in result.records]
    assert names == [
        f"-{link}.pitch"
        for link in ("torso", "stance_femur", "swing_femur", "stance_tibia", "swing_tibia")
    ]
    assert all(r["size"] == 4 and not r.get("walks") for r in result.records)
    assert result.summary["chain"] == [] and result.summary["found"] == []
    assert not (copy / SENSOR_SETS).exists()
    assert hybridstab_main(["sensors", str(copy), "--candidates", "channels",
                            "--max-size", "2"]) == 2  # fmt: skip


def _copy(folder, to):
    shutil.copytree(folder, to, ignore=shutil.ignore_patterns("sensors*", "*.lock"))
    return to


REVERSED = ["swing_tibia.pitch", "stance_tibia.pitch", "swing_femur.pitch",
            "stance_femur.pitch", "torso.pitch"]  # fmt: skip


def test_a_folder_set_is_used_by_reproduce_and_by_the_stages_alike(folder, tmp_path, capsys):
    main_job, stages = tmp_path / "main", tmp_path / "stages"
    for out in (main_job, stages):
        out.mkdir()
        (out / SENSOR_SETS).write_text(f"[sensors.reversed]\nchannels = {json.dumps(REVERSED)}\n")
    assert hybridstab_main(["reproduce", "--model", "rabbit", "--quick", "--out",
                            str(main_job), "--sensors", "reversed"]) == 0  # fmt: skip
    design = json.loads((main_job / "design.json").read_text())
    assert design["sensors"] == "reversed"
    eta = np.load(main_job / "design.npz")["eta"]
    assert eta.size == 10 * 5 + 1
    # The same stages one by one give the same design and walk.
    shutil.copy(main_job / "gait.json", stages)
    shutil.copy(main_job / "gait.npz", stages)
    assert hybridstab_main(["analyze", str(stages), "--sensors", "reversed", "--no-fd",
                            "--no-sensitivities"]) == 0  # fmt: skip
    # reproduce --quick: 2 iterations per part.
    assert hybridstab_main(["design", str(stages), "--sensors", "reversed", "--max-iter", "2"]) == 0
    capsys.readouterr()
    assert np.array_equal(np.load(stages / "design.npz")["eta"], eta)
    assert hybridstab_main(["simulate", str(stages), "--steps", "4", "--json"]) == 0
    walked = json.loads(capsys.readouterr().out)["simulation"]
    reproduced = json.loads((main_job / "simulation.json").read_text())["simulation"]
    assert walked["section_error"] == reproduced["section_error"]
    # A set the folder does not have is one line, before any work.
    assert hybridstab_main(["reproduce", "--model", "rabbit", "--out", str(tmp_path / "x"),
                            "--sensors", "nope"]) == 2  # fmt: skip
    err = capsys.readouterr().err
    assert "no sensor set 'nope'" in err and SENSOR_SETS in err and not (tmp_path / "x").exists()
    # The walk refuses sensors other than the design's; a broken folder file is one line.
    assert hybridstab_main(["simulate", str(stages), "--sensors", "imu5"]) == 2
    assert "was designed for sensor set 'reversed'" in capsys.readouterr().err
    (stages / SENSOR_SETS).write_text("[sensors.reversed]\nchannels = ['torso.yaw']\n")
    assert hybridstab_main(["simulate", str(stages)]) == 2
    assert "sensor_sets.toml: sensors.reversed.channels[0]: expected" in capsys.readouterr().err


@pytest.mark.slow
def test_the_greedy_elimination_finds_rabbit_a_four_channel_set_that_walks(tmp_path):
    # From the default fast observer's η0 (ω 200) the four-channel sets peak too hard to
    # walk the paper's experiment (docs/sensors.md); from the paper's ω 20 one does.
    copy = tmp_path / "greedy"
    assert hybridstab_main(["reproduce", "--model", "rabbit", "--quick", "--omega", "20",
                            "--transient", "--out", str(copy)]) == 0  # fmt: skip
    result = run_sensor_study(copy, candidates="channels", workers=2, show_progress=False,
                              steps=20)  # fmt: skip
    chain = result.summary["chain"]
    walking = {r["name"]: r for r in result.records if r["size"] == 4 and r.get("walks")}
    assert chain and chain[0] == min(walking, key=lambda name: walking[name]["kick_final"])
    dropped = chain[0].removeprefix("-")
    sets = tomllib.loads((copy / SENSOR_SETS).read_text())["sensors"]
    greedy4 = sets["greedy4"]["channels"]
    assert set(greedy4) == set(walking[chain[0]]["channels"]) and dropped not in greedy4
    # The main job with the set, designed as the folder was (RABBIT's ξ0 meets the target).
    assert hybridstab_main(["reproduce", "--model", "rabbit", "--out", str(copy),
                            "--sensors", "greedy4", "--steps", "20",
                            "--omega", "20", "--transient"]) == 0  # fmt: skip
    walk = json.loads((copy / "summary.json").read_text())["simulation"]
    assert walk["steps"] == 20 and not walk["fell"] and walk["estimation_error_ratio"] < 1e-6
