"""Minimal sensor sets (issue 19): the detectability test and the sensors study.

The detectability test runs on the shipped humanoid gait (its set without yaw channels
must be refused, the full one not); the study runs on a RABBIT quick folder, every one of
its 31 IMU subsets, with the observer design cut to 0 iterations (each candidate's η0 is
evaluated, the full set's already meets the target) and 25-step walks (enough for
ρ(A11)ᵏ to bring the section error below 1% of its start).
"""

import dataclasses
import json
import tomllib

import pytest

from hybridstab.cli import main as hybridstab_main
from hybridstab.control import NominalOrbit
from hybridstab.design.sensitivity import OrbitLinearization
from hybridstab.design.sensors import DETECT_TOL, detectability
from hybridstab.gait.files import REFERENCE_DIR, load_gait
from hybridstab.study.engine import StudyError
from hybridstab.study.sensors import (
    RESULTS,
    Candidate,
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
