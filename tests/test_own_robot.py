"""A user's own robot through the CLI: a URDF imported to a robot file, the robot file
wherever a model name is accepted, and run folders that carry their robot."""

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from hybridstab import models
from hybridstab.cli import main
from hybridstab.models.description import to_data

DATA = Path(__file__).parent / "data"


def _ok(args: list[str], capsys) -> str:
    status = main([str(a) for a in args])
    captured = capsys.readouterr()
    assert status == 0, captured.err
    return captured.out


@pytest.fixture(scope="module")
def rabbit_file(tmp_path_factory) -> Path:
    """RABBIT exported to URDF and imported back, under another name."""
    folder = tmp_path_factory.mktemp("own")
    assert main(["model", "export-urdf", "rabbit", str(folder / "rabbit.urdf")]) == 0
    args = ["model", "import", str(folder / "rabbit.urdf"), "--name", "my_rabbit",
            "--out", str(folder / "my_rabbit.toml")]  # fmt: skip
    assert main(args) == 0
    return folder / "my_rabbit.toml"


def test_import_of_an_export_is_the_shipped_robot(rabbit_file):
    mine = models.load(str(rabbit_file))
    shipped = models.load("rabbit")
    a, b = to_data(mine.desc), to_data(shipped.desc)
    for key in ("link", "joint", "contact", "relabel", "sensors"):
        assert a[key] == b[key], key
    rng = np.random.default_rng(1)
    for _ in range(3):
        q, dq = rng.uniform(-0.4, 0.4, mine.nq), rng.normal(size=mine.nq)
        np.testing.assert_allclose(mine.mass_matrix(q), shipped.mass_matrix(q), rtol=1e-12)
        np.testing.assert_allclose(mine.bias(q, dq), shipped.bias(q, dq), rtol=1e-12)


def test_a_robot_file_is_accepted_where_a_model_name_is(rabbit_file, tmp_path, capsys):
    info = json.loads(_ok(["model", "show", rabbit_file, "--json"], capsys))
    assert info["model"] == "my_rabbit" and info["dof"] == 5
    urdf = rabbit_file.parent / "rabbit.urdf"
    info = json.loads(_ok(["model", "show", urdf, "--json"], capsys))  # feet found by name
    assert info["actuators"] == 4
    err = main(["model", "show", str(tmp_path / "nothing.toml")])
    assert err == 2 and "nothing.toml: no such file" in capsys.readouterr().err


def test_reproduce_on_a_robot_file_designs_its_gait_and_runs_every_stage(
    rabbit_file, tmp_path, capsys
):
    folder = tmp_path / "run"
    _ok(["reproduce", "--model", rabbit_file, "--quick", "--out", folder], capsys)
    meta = json.loads((folder / "gait.json").read_text())
    assert meta["model"] == "my_rabbit" and meta["robot"]["model"]["name"] == "my_rabbit"
    summary = json.loads((folder / "summary.json").read_text())
    assert summary["model"]["name"] == "my_rabbit" and not summary["simulation"]["fell"]
    # The folder carries its robot: the stage commands need no file and no shipped name.
    moved = tmp_path / "elsewhere"
    shutil.copytree(folder, moved)
    rabbit_file.rename(rabbit_file.with_suffix(".gone"))
    try:
        _ok(["simulate", moved, "--steps", "2"], capsys)
        _ok(["design", moved, "--resume"], capsys)
        _ok(["report", moved], capsys)
    finally:
        rabbit_file.with_suffix(".gone").rename(rabbit_file)


def test_a_gait_of_an_unknown_robot_without_its_description_is_refused(tmp_path, capsys):
    folder = tmp_path / "g"
    _ok(["gait", "rabbit", "--reference", "--out", folder], capsys)
    meta = json.loads((folder / "gait.json").read_text())
    meta["model"] = "somebody_elses_robot"
    (folder / "gait.json").write_text(json.dumps(meta))
    assert main(["simulate", str(folder), "--steps", "1"]) == 2
    err = capsys.readouterr().err
    assert "gait.json: robot: missing" in err and err.count("hybridstab:") == 1


def test_an_imported_urdf_goes_through_every_stage(tmp_path, capsys):
    """Quick level: a URDF that was never a TOML (tests/data/biped3d.urdf) through
    import → gait → analyze → design → simulate → report; the slow test below walks the
    full design."""
    toml = tmp_path / "biped3d.toml"
    out = _ok(["model", "import", DATA / "biped3d.urdf", "--out", toml], capsys)
    assert "stance_hip_pitch = LHipPitch" in out and "frozen     RShoulder, LShoulder" in out
    folder = tmp_path / "run"
    _ok(["gait", toml, "--no-refine", "--intervals", "12", "--out", folder], capsys)
    _ok(["analyze", folder, "--no-fd", "--no-sensitivities"], capsys)
    _ok(["design", folder, "--max-iter", "2"], capsys)
    # From a 10% error: this robot's full design converges from there but slips from the
    # paper's 90% (docs), and a 2-iteration design is not the full one.
    _ok(["simulate", folder, "--steps", "2", "--velocity-error", "0.1"], capsys)
    _ok(["report", folder], capsys)
    summary = json.loads((folder / "summary.json").read_text())
    assert summary["model"]["name"] == "biped3d" and summary["simulation"]["steps"] == 2
    assert summary["gait"]["fixed_point_residual"] < 1e-9


def test_an_explicit_mirror_table_replaces_the_inferred_one(tmp_path, capsys):
    urdf = tmp_path / "rabbit.urdf"
    _ok(["model", "export-urdf", "rabbit", urdf], capsys)
    table = tmp_path / "mirror.toml"
    # A deliberately different involution: the knees swap, the hips stay.
    table.write_text('[relabel]\ntorso_pitch = "torso_pitch"\nstance_hip_pitch = '
                     '"stance_hip_pitch"\nswing_hip_pitch = "swing_hip_pitch"\nstance_knee = '
                     '"swing_knee"\nswing_knee = "stance_knee"\n')  # fmt: skip
    _ok(["model", "import", urdf, "--mirror", table, "--out", tmp_path / "m.toml"], capsys)
    relabel = models.load(str(tmp_path / "m.toml")).desc.relabel
    assert relabel["stance_hip_pitch"] == (1.0, "stance_hip_pitch")
    assert relabel["stance_knee"] == (1.0, "swing_knee")
    table.write_text('[relabel]\ntorso_pitch = "torso_pitch"\n')
    assert main(["model", "import", str(urdf), "--mirror", str(table), "--out",
                 str(tmp_path / "n.toml")]) == 2  # fmt: skip
    err = capsys.readouterr().err
    assert "relabel: expected an entry for every coordinate" in err and err.count("\n") == 1
