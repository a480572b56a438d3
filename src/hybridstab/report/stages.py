"""The pipeline's stages on a run folder, shared by the single commands and ``reproduce``.

gait (``gait.json``/``.npz``) → analysis (``analysis.*``) → design (``design.*``) →
simulation (``simulation.*``) → report (``report.html``, ``summary.json``, figures). Each
function reads what the stages before it wrote, writes its own files atomically, and
raises :class:`StageError` (one line) on bad input.
"""

from __future__ import annotations

import os
import shutil
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from ..control import NominalOrbit, ObserverGain, default_gain, selector, unvec
from ..control.constraints import ControlError
from ..control.walk import Walk, walk
from ..design.runs import design_arrays
from ..gait.files import REFERENCE_DIR, GaitFileError, load_gait
from ..models.description import DescriptionError
from ..storage import FileFormatError, obj, read_json, read_npz, write_results

Progress = Callable[[str], None]


class StageError(ValueError):
    """A stage cannot run on this folder (one line: which file or option, what is wrong)."""


#: Where a failed walk keeps the last walk that did not fall, instead of losing it.
KEPT_WALK = "simulation-last-success"
#: summary.json as read back: its format and the timings ``reproduce`` completes.
SUMMARY_SCHEMA = obj(
    {"format": {"const": "hybridstab-summary/1"}},
    {"timings": {"type": "object", "additionalProperties": {"type": "number"}}},
)


def reference_folder(model: str) -> Path:
    """The shipped reference gait's folder of ``model``."""
    source = REFERENCE_DIR / model
    if not (source / "gait.json").is_file():
        shipped = sorted(p.name for p in REFERENCE_DIR.iterdir() if (p / "gait.json").is_file())
        raise StageError(f"model: no reference gait for {model!r} (shipped: {', '.join(shipped)})")
    return source


def copy_reference_gait(model: str, folder: Path) -> None:
    """Put the shipped reference gait of ``model`` into ``folder`` (gait.json, gait.npz)."""
    source = reference_folder(model)
    folder.mkdir(parents=True, exist_ok=True)
    for name in ("gait.npz", "gait.json"):  # the JSON last, as write_results does
        shutil.copyfile(source / name, folder / name)


def _open_gait(folder: Path, sensors: str | None):
    try:
        gait = load_gait(folder)
    except (GaitFileError, DescriptionError) as exc:
        raise StageError(str(exc)) from None
    if sensors is not None and sensors not in gait.robot.sensor_sets:
        raise StageError(
            f"--sensors {sensors!r}: {gait.robot.desc.name} has "
            f"{', '.join(gait.robot.sensor_sets) or 'no sensor sets'}"
        )
    if not gait.robot.sensor_sets:
        raise StageError(f"{gait.robot.desc.name} has no sensors for an observer")
    return gait


def analyze(
    folder: Path,
    *,
    sensors: str | None = None,
    fd: bool = True,
    sensitivities: bool = True,
    omega: float = 20.0,
    progress: Progress = lambda message: None,
) -> dict:
    """A11, A22 and the augmented Jacobian at (ξ0, η0 = ``default_gain`` at ``omega``);
    writes analysis.json/.npz."""
    from ..design.analysis import analyze as run_analysis

    gait = _open_gait(folder, sensors)
    start = time.perf_counter()
    progress("exact orbit (Newton shooting from the saved x*)")
    nominal = NominalOrbit.from_gait(gait, sensors)
    summary, arrays = run_analysis(
        nominal, selector(gait.robot), default_gain(nominal, omega=omega), fd=fd,
        sensitivities=sensitivities, progress=progress,
    )  # fmt: skip
    summary["timings"]["total"] = time.perf_counter() - start
    summary["gait"] = str(folder)
    write_results(folder, "analysis", summary, arrays)
    return summary


def designed_parameters(folder: Path, robot) -> tuple[np.ndarray, ObserverGain]:
    """(H, observer gain) from ``folder/design.npz``."""
    path = folder / "design.npz"
    if not path.is_file():
        raise StageError(
            f"{path}: no such file (run `hybridstab design {folder}` or pass --initial)"
        )
    try:
        data = read_npz(path, design_arrays(robot), optional=("A11", "A22", "W_controller",
                                                             "W_observer"))  # fmt: skip
        return unvec(data["xi"], robot.m), ObserverGain.from_eta(data["eta"], robot.n)
    except FileFormatError as exc:
        raise StageError(str(exc)) from None
    except ControlError as exc:
        raise StageError(f"{path}: eta: {exc}") from None


def read_summary(folder: Path) -> dict:
    """``folder/summary.json`` (the report stage's), checked."""
    try:
        return read_json(Path(folder) / "summary.json", SUMMARY_SCHEMA)
    except FileFormatError as exc:
        raise StageError(str(exc)) from None


def report(folder: Path, timings: dict[str, float] | None = None, animate_steps: int = 6) -> dict:
    """Figures, ``summary.json`` and ``report.html`` from whatever stages ``folder`` holds
    (every file checked first); returns the summary."""
    from .html import write_report
    from .results import ResultsError

    try:
        return write_report(Path(folder), timings or {}, animate_steps=animate_steps)
    except (ResultsError, GaitFileError, DescriptionError) as exc:
        raise StageError(str(exc)) from None


def simulate(
    folder: Path,
    *,
    steps: int = 100,
    velocity_error: float = 0.9,
    initial: bool = False,
    sensors: str | None = None,
    progress: Callable[[Walk], None] = lambda walk: None,
    notify: Callable[[str], None] = lambda message: None,
) -> tuple[dict, Walk]:
    """The observer-based walk with the designed (ξ, η) (or ξ0, η0 with ``initial``);
    writes simulation.json/.npz."""
    if steps < 1:
        raise StageError(f"--steps: expected a positive number, got {steps}")
    if not 0 <= velocity_error < 10:
        raise StageError(f"--velocity-error: expected a fraction ≥ 0, got {velocity_error}")
    gait = _open_gait(folder, sensors)
    robot = gait.robot
    start = time.perf_counter()
    if not initial:
        H, gain = designed_parameters(folder, robot)
    nominal = NominalOrbit.from_gait(gait, sensors)
    if initial:
        H, gain = selector(robot), default_gain(nominal)
    result = walk(nominal, H, gain, steps=steps, velocity_error=velocity_error, progress=progress)
    summary = {
        "format": "hybridstab-simulation/1",
        "model": robot.desc.name,
        "velocity_error": velocity_error,
        "requested_steps": steps,
        "parameters": "initial (ξ0, η0)" if initial else "designed (design.npz)",
        "simulation": result.summary(),
        "seconds": time.perf_counter() - start,
    }
    _keep_last_success(folder, result.fell, notify)
    write_results(folder, "simulation", summary, result.arrays())
    return summary, result


def _keep_last_success(folder: Path, fell: bool, notify: Callable[[str], None]) -> None:
    """Before a walk that fell replaces one that did not, move the latter to
    ``KEPT_WALK.json``/``.npz`` and say so; nothing else is touched."""
    path = folder / "simulation.json"
    if not fell or not path.is_file():
        return
    try:
        previous = read_json(path)
    except FileFormatError:
        return  # not a walk worth keeping
    if previous.get("simulation", {}).get("fell", True):
        return
    for suffix in (".npz", ".json"):  # the JSON last, as write_results writes it
        if (folder / f"simulation{suffix}").is_file():
            os.replace(folder / f"simulation{suffix}", folder / f"{KEPT_WALK}{suffix}")
    notify(
        f"the walk fell; the previous walk, which did not, is kept as {folder / KEPT_WALK}.json"
    )
