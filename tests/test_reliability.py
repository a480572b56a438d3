"""Off the happy path: damaged run-folder files, bad options, busy or unwritable folders,
resuming and keeping finished work, interrupts.

Every failure must be one line on stderr with exit status 2 (bad input) or 1 (a failed
computation), no traceback, and leave every other file of the folder as it was.
"""

import json
import math
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from hybridstab.cli import main
from hybridstab.storage import LOCK_NAME, FolderLock

EXE = Path(sys.executable).parent / "hybridstab"
#: The fixture's main job: the paper's kind of observer start and the transient refinement,
#: so that the folder has every design part, and the unsaturated walk, so that a large
#: velocity error fells it.
RUN = ["--model", "rabbit", "--quick", "--omega", "20", "--transient", "--saturation", "0"]


@pytest.fixture(scope="module")
def run(tmp_path_factory) -> Path:
    """A finished quick ``reproduce`` of RABBIT: every stage's files."""
    folder = tmp_path_factory.mktemp("reliability") / "rabbit"
    assert main(["reproduce", "--out", str(folder), *RUN]) == 0
    return folder


def _snapshot(folder: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in folder.iterdir() if p.name != LOCK_NAME}


def _one_line_failure(capsys, status: int, code: int = 2) -> str:
    err = capsys.readouterr().err
    assert status == code, err
    assert "Traceback" not in err
    lines = err.splitlines()  # progress lines may come first; the error is the last
    assert err.endswith("\n") and lines[-1].startswith("hybridstab: "), err
    assert sum(line.startswith("hybridstab: ") for line in lines) == 1, err
    return lines[-1]


# -- damaged files ---------------------------------------------------------------------------
#: JSON fields that a reader uses, per file: (path, a value of the wrong type).
JSON_FIELDS = {
    "gait.json": [("model",), ("theta",), ("controller", "k0"), ("controller", "k1"),
                  ("fixed_point",), ("format",)],
    "design.json": [("omega",), ("model",), ("controller", "rho_final"),
                    ("controller", "state", "p"), ("observer", "state", "radius"),
                    ("observer", "iterations"), ("transient", "kick_final")],
    "analysis.json": [("A11", "spectral_radius"), ("A22",), ("A21_relative_norm",),
                      ("eig_union_error",), ("model",)],
    "simulation.json": [("simulation", "steps"), ("simulation", "section_error"),
                        ("simulation", "fell"), ("velocity_error",), ("seconds",)],
    "stages.json": [("format",), ("stages",), ("stages", "design", "key"),
                    ("stages", "gait", "state")],
}  # fmt: skip
#: Numeric fields that must be finite.
FINITE_FIELDS = {
    "gait.json": [("controller", "k0"), ("fixed_point", 0)],
    "design.json": [("omega",), ("controller", "state", "p", 0), ("observer", "rho_final")],
    "analysis.json": [("A11", "spectral_radius"), ("A21_relative_norm",)],
    "simulation.json": [("simulation", "section_error", 0), ("velocity_error",)],
    "stages.json": [],
}
NPZ_FILES = {
    "gait.npz": ["spline_knots", "spline_coefficients", "x_star", "orbit_t", "orbit_x"],
    "design.npz": ["xi", "eta"],
    "analysis.npz": ["A11", "A22"],
    "simulation.npz": ["t", "x", "x_hat", "path_x", "path_step"],
}
#: The command that reads each file (and must refuse it).
READER = {
    "gait.json": ["analyze", "{d}", "--no-fd", "--no-sensitivities"],
    "gait.npz": ["simulate", "{d}", "--steps", "1"],
    "design.json": ["design", "{d}", "--resume"],
    "design.npz": ["simulate", "{d}", "--steps", "1"],
    "analysis.json": ["report", "{d}"],
    "analysis.npz": ["report", "{d}"],
    "simulation.json": ["report", "{d}"],
    "simulation.npz": ["report", "{d}"],
    "stages.json": ["reproduce", "--out", "{d}", *RUN],
}
WRONG = ["text", [1, "x"], {"a": 1}, True, None, -1]


def _set(data, path, value):
    for key in path[:-1]:
        data = data[key]
    data[path[-1]] = value


def _get(data, path):
    for key in path:
        data = data[key]
    return data


@st.composite
def json_damage(draw):
    name = draw(st.sampled_from(sorted(JSON_FIELDS)))
    kinds = ["not-utf8", "truncated", "empty", "top-level", "missing", "wrong-type"]
    if FINITE_FIELDS[name]:
        kinds.append("non-finite")
    kind = draw(st.sampled_from(kinds))
    if kind in ("missing", "wrong-type"):
        detail = draw(st.sampled_from(JSON_FIELDS[name]))
    elif kind == "non-finite":
        detail = (draw(st.sampled_from(FINITE_FIELDS[name])),
                  draw(st.sampled_from([math.nan, math.inf, -math.inf])))  # fmt: skip
    elif kind == "top-level":
        detail = draw(st.sampled_from([[], "gait", 3, None]))
    else:
        detail = draw(st.floats(0.05, 0.95))
    return name, kind, detail, draw(st.sampled_from(WRONG))


def _damage_json(path: Path, kind: str, detail, wrong) -> None:
    raw = path.read_bytes()
    if kind == "not-utf8":
        path.write_bytes(b"\xff\xfe" + raw[: int(len(raw) * detail)])
    elif kind == "truncated":
        path.write_bytes(raw[: int(len(raw) * detail)])
    elif kind == "empty":
        path.write_bytes(b"")
    elif kind == "top-level":
        path.write_text(json.dumps(detail))
    else:
        data = json.loads(raw)
        if kind == "missing":
            parent = _get(data, detail[:-1])
            del parent[detail[-1]]
        elif kind == "wrong-type":
            old = _get(data, detail)
            if type(wrong) is type(old) or (isinstance(old, float) and isinstance(wrong, int)
                                            and not isinstance(wrong, bool)):  # fmt: skip
                wrong = "text" if not isinstance(old, str) else [1, "x"]
            _set(data, detail, wrong)
        else:
            field, value = detail
            _set(data, field, value)
        path.write_text(json.dumps(data))  # NaN and Infinity as Python's json writes them


@st.composite
def npz_damage(draw):
    name = draw(st.sampled_from(sorted(NPZ_FILES)))
    kind = draw(st.sampled_from(
        ["empty", "truncated", "not-zip", "missing", "shape", "dtype", "non-finite", "object",
         "single-array"]
    ))  # fmt: skip
    array = draw(st.sampled_from(NPZ_FILES[name]))
    return name, kind, array, draw(st.floats(0.05, 0.95))


def _damage_npz(path: Path, kind: str, array: str, cut: float) -> None:
    raw = path.read_bytes()
    if kind == "empty":
        path.write_bytes(b"")
        return
    if kind == "truncated":
        path.write_bytes(raw[: int(len(raw) * cut)])
        return
    if kind == "not-zip":
        path.write_text("this is not an archive\n")
        return
    with np.load(path) as data:
        arrays = {k: data[k] for k in data.files}
    if kind == "single-array":
        with open(path, "wb") as fh:
            np.save(fh, arrays[array])
        return
    a = arrays[array]
    if kind == "missing":
        del arrays[array]
    elif kind == "shape":
        arrays[array] = np.concatenate([a, a[:1]]) if a.ndim else np.array([a, a])
    elif kind == "dtype":
        arrays[array] = a.astype(str)
    elif kind == "non-finite":
        if a.dtype.kind != "f":
            arrays[array] = a.astype(float)  # wrong dtype and NaN: either is refused
        arrays[array] = np.array(arrays[array], dtype=float)
        arrays[array].flat[int(cut * (a.size - 1))] = np.nan
    elif kind == "object":
        arrays[array] = np.array([a, "x"], dtype=object)
    with open(path, "wb") as fh:
        np.savez(fh, **arrays, allow_pickle=True)


def _refused(run: Path, tmp: Path, name: str, damage, capsys) -> None:
    folder = tmp / f"case-{os.getpid()}-{time.monotonic_ns()}"
    shutil.copytree(run, folder)
    damage(folder / name)
    before = _snapshot(folder)
    args = [a.format(d=folder) for a in READER[name]]
    status = main(args)
    err = _one_line_failure(capsys, status)
    assert name in err, err
    assert _snapshot(folder) == before  # nothing else written or replaced
    shutil.rmtree(folder)


_SETTINGS = settings(
    max_examples=40, deadline=None, derandomize=True,
    suppress_health_check=[HealthCheck.function_scoped_fixture],
)  # fmt: skip


@_SETTINGS
@given(case=json_damage())
def test_a_damaged_json_file_is_one_line_and_changes_nothing(run, tmp_path, capsys, case):
    name, kind, detail, wrong = case
    _refused(run, tmp_path, name, lambda p: _damage_json(p, kind, detail, wrong), capsys)


@_SETTINGS
@given(case=npz_damage())
def test_a_damaged_npz_file_is_one_line_and_changes_nothing(run, tmp_path, capsys, case):
    name, kind, array, cut = case
    _refused(run, tmp_path, name, lambda p: _damage_npz(p, kind, array, cut), capsys)


def test_arrays_of_another_robot_are_refused(run, tmp_path, capsys):
    folder = tmp_path / "other"
    shutil.copytree(run, folder)
    meta = json.loads((folder / "gait.json").read_text())
    meta["model"] = "five_link_3d"  # a real robot whose arrays have other sizes
    (folder / "gait.json").write_text(json.dumps(meta))
    err = _one_line_failure(capsys, main(["simulate", str(folder), "--steps", "1"]))
    assert "gait.json: fixed_point: expected 18 entries for five_link_3d, got 10" in err


# -- options -----------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "args",
    [
        ["design", "{d}", "--omega", "nan"],
        ["design", "{d}", "--omega", "inf"],
        ["design", "{d}", "--omega", "0"],
        ["design", "{d}", "--omega", "-5"],
        ["design", "{d}", "--omega", "1e300"],
        ["design", "{d}", "--max-iter", "0"],
        ["design", "{d}", "--max-iter", "-3"],
        ["design", "{d}", "--max-growth", "nan"],
        ["design", "{d}", "--kick-target", "0"],
        ["simulate", "{d}", "--steps", "1e20"],
        ["simulate", "{d}", "--steps", "100000000000000000000"],
        ["simulate", "{d}", "--velocity-error", "nan"],
        ["reproduce", "--out", "{d}", "--omega", "inf"],
        ["gait", "rabbit", "--out", "{d}", "--speed", "inf"],
        ["gait", "rabbit", "--out", "{d}", "--speed", "nan"],
        ["gait", "rabbit", "--out", "{d}", "--speed", "0"],
        ["orbit", "compass-gait", "--set", "m=1e308"],
        ["orbit", "compass-gait", "--set", "a=1e10"],
    ],
)
def test_bad_numbers_are_one_line_before_any_work(args, run, tmp_path, capsys):
    folder = tmp_path / "copy"
    shutil.copytree(run, folder)
    before = _snapshot(folder)
    _one_line_failure(capsys, main([a.format(d=folder) for a in args]))
    assert _snapshot(folder) == before


def test_a_folder_that_does_not_exist_is_not_created(tmp_path, capsys):
    missing = tmp_path / "nowhere"
    for command in ("analyze", "design", "simulate", "report"):
        err = _one_line_failure(capsys, main([command, str(missing)]))
        assert "no such folder" in err
    assert not missing.exists()


# -- folders -----------------------------------------------------------------------------------
@pytest.mark.parametrize("where", ["under-a-file", "proc"])
def test_an_unwritable_output_is_refused_before_optimizing(where, tmp_path, capsys):
    if where == "under-a-file":
        (tmp_path / "file").write_text("x")
        out = tmp_path / "file" / "gait"
    else:
        out = Path("/proc/hybridstab-test/gait")
    start = time.perf_counter()
    err = _one_line_failure(capsys, main(["gait", "rabbit", "--out", str(out)]))
    assert str(out.parent) in err and "optimizing" not in err
    assert time.perf_counter() - start < 60  # refused up front, not after IPOPT's minutes


def test_a_busy_folder_fails_at_once_naming_the_holder(run, tmp_path):
    folder = tmp_path / "busy"
    shutil.copytree(run, folder)
    before = _snapshot(folder)
    with FolderLock(folder, "test-holder"):  # this process holds it; the CLI is another
        for args in (
            ["simulate", str(folder), "--steps", "1"],
            ["report", str(folder)],
            ["reproduce", "--out", str(folder), *RUN],
        ):
            proc = subprocess.run([EXE, *args], capture_output=True, text=True, timeout=120)
            assert proc.returncode == 2, proc.stderr
            assert f"in use by another hybridstab command (PID {os.getpid()} test-holder)" in (
                proc.stderr
            )
            assert proc.stderr.count("\n") == 1
    assert _snapshot(folder) == before
    proc = subprocess.run([EXE, "simulate", str(folder), "--steps", "1"], capture_output=True,
                          text=True, timeout=300)  # fmt: skip
    assert proc.returncode == 0, proc.stderr  # usable once the holder is gone


def test_studies_writing_elsewhere_share_the_design_folder_and_writers_still_wait(run, tmp_path):
    """``robustness DIR --out OTHER`` only reads DIR: it runs beside another reader of DIR
    (a shared lock held here, as a second study holds it) and leaves DIR as it was, while
    a command writing DIR fails at once; a writer's lock on DIR stops the study too."""
    folder = tmp_path / "shared"
    shutil.copytree(run, folder)
    before = _snapshot(folder)
    study = [EXE, "robustness", str(folder), "--family", "estimation", "--magnitudes", "0.5",
             "--scenarios", "1", "--steps", "1", "--workers", "1", "--quiet"]  # fmt: skip
    with FolderLock(folder, "test-reader", shared=True):
        proc = subprocess.run([*study, "--out", str(tmp_path / "other")], capture_output=True,
                              text=True, timeout=300)  # fmt: skip
        assert proc.returncode == 0, proc.stderr
        assert (tmp_path / "other" / "robustness.json").exists()
        proc = subprocess.run([EXE, "simulate", str(folder), "--steps", "1"],
                              capture_output=True, text=True, timeout=120)  # fmt: skip
        assert proc.returncode == 2 and "in use by another hybridstab command" in proc.stderr
    assert _snapshot(folder) == before
    with FolderLock(folder, "test-writer"):
        proc = subprocess.run([*study, "--out", str(tmp_path / "third")], capture_output=True,
                              text=True, timeout=120)  # fmt: skip
        assert proc.returncode == 2 and "(PID " in proc.stderr and "test-writer" in proc.stderr
    assert not (tmp_path / "third" / "robustness.json").exists()


def _default_sigint() -> None:
    """In the child before exec: SIGINT's default action, whatever the test runner's (a
    runner started in the background inherits SIGINT ignored, and so would the command)."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def _wait_for_lock(proc: subprocess.Popen, folder: Path) -> None:
    """Until ``proc`` holds the folder's lock (its PID is in the lock file)."""
    lock = folder / LOCK_NAME
    deadline = time.monotonic() + 60
    while str(proc.pid) not in (lock.read_text() if lock.exists() else ""):
        assert time.monotonic() < deadline and proc.poll() is None
        time.sleep(0.05)


def test_two_commands_on_one_folder_do_not_interleave(run, tmp_path):
    folder = tmp_path / "race"
    shutil.copytree(run, folder)
    first = subprocess.Popen([EXE, "simulate", str(folder), "--steps", "40"],
                             stderr=subprocess.PIPE, text=True)  # fmt: skip
    _wait_for_lock(first, folder)
    second = subprocess.run([EXE, "simulate", str(folder), "--steps", "2"],
                            capture_output=True, text=True, timeout=120)  # fmt: skip
    assert second.returncode == 2 and f"PID {first.pid} simulate" in second.stderr
    assert first.wait(timeout=600) == 0, first.stderr.read()
    steps = json.loads((folder / "simulation.json").read_text())["requested_steps"]
    assert steps == 40  # the first's walk, not the second's


def test_sigint_exits_130_with_one_line(run, tmp_path):
    folder = tmp_path / "interrupted"
    shutil.copytree(run, folder)
    before = _snapshot(folder)
    proc = subprocess.Popen(
        [EXE, "simulate", str(folder), "--steps", "500"],
        stderr=subprocess.PIPE, text=True, preexec_fn=_default_sigint,
    )  # fmt: skip
    _wait_for_lock(proc, folder)
    time.sleep(1.0)  # inside the walk
    proc.send_signal(signal.SIGINT)
    assert proc.wait(timeout=120) == 130
    err = proc.stderr.read()
    assert err.strip().splitlines()[-1] == "hybridstab: interrupted" and "Traceback" not in err
    assert _snapshot(folder) == before  # no temporary left, nothing half-written


def test_no_file_is_committed_after_an_interrupt_was_swallowed(tmp_path):
    """A SIGINT whose exception library code swallowed (the walk once finished and wrote
    its files after one) still commits nothing: the write raises instead."""
    from hybridstab.storage import INTERRUPT, Interrupted, write_json

    path = tmp_path / "result.json"
    write_json(path, {"a": 1})
    INTERRUPT.set()
    try:
        with pytest.raises(Interrupted):
            write_json(path, {"a": 2})
    finally:
        INTERRUPT.clear()
    assert json.loads(path.read_text()) == {"a": 1}
    assert [p.name for p in tmp_path.iterdir()] == ["result.json"]  # no temporary left


# -- resuming and keeping finished work ------------------------------------------------------
def test_design_resume_on_a_reproduce_folder_keeps_everything(run, tmp_path, capsys):
    folder = tmp_path / "resume"
    shutil.copytree(run, folder)
    before = _snapshot(folder)
    assert main(["design", str(folder), "--resume", "--transient"]) == 0, capsys.readouterr().err
    out = capsys.readouterr().out
    assert "controller ρ" in out and "transient  κ" in out and "separation" in out
    assert _snapshot(folder) == before  # finished: nothing recomputed or rewritten
    # A method other than the saved one applies only to unfinished parts.
    assert (
        main(["design", str(folder), "--resume", "--transient", "--controller-method", "bmi"]) == 0
    )
    assert _snapshot(folder) == before


def test_a_new_omega_keeps_the_finished_controller_and_says_what_it_replaces(run, tmp_path, capsys):
    folder = tmp_path / "omega"
    shutil.copytree(run, folder)
    old = json.loads((folder / "design.json").read_text())
    args = ["design", str(folder), "--no-controller", "--omega", "24", "--max-iter", "1",
            "--no-transient"]  # fmt: skip
    assert main(args) == 0
    err = capsys.readouterr().err
    assert "replacing the finished observer and transient (designed with ω = 20; now ω = 24)" in err
    new = json.loads((folder / "design.json").read_text())
    assert new["controller"] == old["controller"] and new["omega"] == 24
    assert "transient" not in new
    assert new["observer"]["rho_initial"] != old["observer"]["rho_initial"]
    with np.load(folder / "design.npz") as d, np.load(run / "design.npz") as d0:
        assert np.array_equal(d["xi"], d0["xi"]) and np.array_equal(d["A11"], d0["A11"])


def test_reproduce_reruns_a_stage_whose_outputs_were_replaced(run, tmp_path, capsys):
    folder = tmp_path / "edited"
    shutil.copytree(run, folder)
    with np.load(folder / "design.npz") as data:
        arrays = {k: data[k] for k in data.files}
    arrays["xi"] = arrays["xi"] * 1.01  # another design than design.json describes
    np.savez(folder / "design.npz", **arrays)
    assert main(["reproduce", "--out", str(folder), *RUN]) == 0
    err = capsys.readouterr().err
    assert "design: its files changed since it ran; running it again" in err
    with np.load(folder / "design.npz") as d, np.load(run / "design.npz") as d0:
        assert np.array_equal(d["xi"], d0["xi"])  # designed again, as before
    assert "gait: reused" in err and "analysis: reused" in err


def test_a_failed_walk_keeps_the_last_successful_one(run, tmp_path, capsys):
    folder = tmp_path / "fall"
    shutil.copytree(run, folder)
    good = {n: (folder / n).read_bytes() for n in ("simulation.json", "simulation.npz")}
    status = main(
        ["simulate", str(folder), "--steps", "3", "--velocity-error", "5", "--saturation", "0"]
    )
    err = capsys.readouterr().err
    assert status == 1 and "fell" in err and "Traceback" not in err
    assert "the previous walk, which did not, is kept as" in err
    assert (folder / "simulation-last-success.json").read_bytes() == good["simulation.json"]
    assert (folder / "simulation-last-success.npz").read_bytes() == good["simulation.npz"]
    assert json.loads((folder / "simulation.json").read_text())["simulation"]["fell"]


# -- stale stages and other gaps a review found ----------------------------------------------
def test_stages_made_for_another_gait_are_refused_not_used(run, tmp_path, capsys):
    folder = tmp_path / "regait"
    shutil.copytree(run, folder)
    status = main(["gait", "rabbit", "--out", str(folder), "--speed", "0.5", "--no-refine",
                   "--intervals", "8"])  # fmt: skip
    err = capsys.readouterr().err
    assert status == 0 and "were made for the previous gait" in err
    err = _one_line_failure(capsys, main(["simulate", str(folder), "--steps", "1"]))
    assert "design was made for another gait" in err
    err = _one_line_failure(capsys, main(["report", str(folder)]))
    assert "gait_sha256: made for another gait" in err
    assert main(["design", str(folder), "--max-iter", "1", "--no-transient"]) == 0
    assert "design.json was made for another gait: dropping" in capsys.readouterr().err


def test_reproduce_does_not_overwrite_a_gait_it_did_not_make(run, tmp_path, capsys):
    folder = tmp_path / "mine"
    assert main(["gait", "rabbit", "--out", str(folder), "--no-refine", "--intervals", "8"]) == 0
    mine = (folder / "gait.json").read_bytes()
    capsys.readouterr()
    err = _one_line_failure(capsys, main(["reproduce", "--out", str(folder), "--model", "rabbit",
                                          "--quick"]))  # fmt: skip
    assert "not the gait reproduce put there" in err
    assert (folder / "gait.json").read_bytes() == mine


def test_a_redesigned_controller_leaves_the_observers_own_jacobian(run, tmp_path, capsys):
    folder = tmp_path / "drop"
    shutil.copytree(run, folder)
    args = ["design", str(folder), "--no-observer", "--no-transient", "--max-iter", "1"]
    assert main(args) == 0
    assert "dropping the finished transient refinement" in capsys.readouterr().err
    design = json.loads((folder / "design.json").read_text())
    with np.load(folder / "design.npz") as data:
        eta, A22 = data["eta"], data["A22"]
    assert "transient" not in design
    p = np.array(design["observer"]["state"]["p"])
    assert np.allclose(eta[:-1], p[:-1]) and np.isclose(eta[-1], np.exp(p[-1]))
    rho = np.abs(np.linalg.eigvals(A22)).max()
    assert rho == pytest.approx(design["observer"]["rho_final"], rel=1e-6)


@pytest.mark.parametrize(
    ("name", "edit"),
    [
        ("design.json", lambda d: d.update(separation={"A21_relative_norm": 1.0})),
        ("design.json", lambda d: d["transient"].update(rho_final=None)),
        ("design.json", lambda d: d["controller"]["state"].update(iterations=[1, 2])),
        ("design.json", lambda d: d["transient"]["iterations"][0].pop("rho")),
    ],
)
def test_fields_that_are_read_are_validated(name, edit, run, tmp_path, capsys):
    folder = tmp_path / "field"
    shutil.copytree(run, folder)
    data = json.loads((folder / name).read_text())
    edit(data)
    (folder / name).write_text(json.dumps(data))
    for args in (["design", str(folder), "--resume"], ["report", str(folder)]):
        assert name in _one_line_failure(capsys, main(args))


def test_a_falling_walk_over_a_damaged_record_still_writes_its_own(run, tmp_path, capsys):
    folder = tmp_path / "damaged"
    shutil.copytree(run, folder)
    data = json.loads((folder / "simulation.json").read_text())
    data["simulation"] = [1]
    (folder / "simulation.json").write_text(json.dumps(data))
    status = main(
        ["simulate", str(folder), "--steps", "3", "--velocity-error", "5", "--saturation", "0"]
    )
    err = capsys.readouterr().err
    assert status == 1 and "Traceback" not in err and "fell" in err
    assert json.loads((folder / "simulation.json").read_text())["simulation"]["fell"]


def test_sigint_during_ipopt_exits_130(tmp_path):
    proc = subprocess.Popen(
        [EXE, "gait", "rabbit", "--out", str(tmp_path / "g")],
        stderr=subprocess.PIPE, text=True, preexec_fn=_default_sigint,
    )  # fmt: skip
    deadline = time.monotonic() + 60
    while not (tmp_path / "g" / LOCK_NAME).exists():  # past the imports, inside the command
        assert time.monotonic() < deadline and proc.poll() is None
        time.sleep(0.05)
    time.sleep(0.5)
    proc.send_signal(signal.SIGINT)
    assert proc.wait(timeout=120) == 130
    err = proc.stderr.read()
    assert err.strip().splitlines()[-1] == "hybridstab: interrupted" and "Traceback" not in err
    assert not (tmp_path / "g" / "gait.json").exists()
