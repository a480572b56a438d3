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
from typing import TYPE_CHECKING, NamedTuple

import numpy as np

from ..control import NominalOrbit, ObserverGain, default_gain, selector, unvec
from ..control.constraints import ControlError
from ..control.saturation import DEFAULT_MARGIN, DEFAULT_SATURATED_STEPS, Saturation
from ..control.walk import Walk, walk
from ..design.runs import OPTIONAL_ARRAYS, DesignPlan, design_arrays, gait_sha256
from ..design.runs import SCHEMA as DESIGN_SCHEMA
from ..gait.files import (
    REFERENCE_DIR,
    SENSOR_SETS,
    Gait,
    GaitFileError,
    load_gait,
    reference_models,
    unknown_sensors,
)
from ..models.description import DescriptionError
from ..storage import (
    FileFormatError,
    atomic_write,
    check_pair,
    obj,
    read_json,
    read_npz,
    sha256_file,
    write_results,
)

if TYPE_CHECKING:
    from ..gait import GaitSpec
    from ..models.robot import Robot

Progress = Callable[[str], None]


class StageError(ValueError):
    """A stage cannot run on this folder (one line: which file or option, what is wrong)."""


class StageComputationError(RuntimeError):
    """A stage's computation failed (IPOPT found no gait, no periodic orbit): one line."""


#: Where a failed walk keeps the last walk that did not fall, instead of losing it.
KEPT_WALK = "simulation-last-success"
#: summary.json as read back: its format and the timings ``reproduce`` completes.
SUMMARY_SCHEMA = obj(
    {"format": {"const": "hybridstab-summary/2"}},
    {"timings": {"type": "object", "additionalProperties": {"type": "number"}}},
)


def reference_folder(model: str) -> Path:
    """The shipped reference gait's folder of ``model`` (spelt with ``-`` or ``_``, any case)."""
    key = model.strip().lower().replace("-", "_")
    shipped = reference_models()
    if key not in shipped:
        raise StageError(f"model: no reference gait for {model!r} (shipped: {', '.join(shipped)})")
    return REFERENCE_DIR / key


def check_model(model: str) -> Path | None:
    """The robot file ``model`` names (checked to load), or None for a shipped model with
    a reference gait; raises :class:`StageError` otherwise."""
    from .. import models

    if not models.is_robot_file(model):
        reference_folder(model)
        return None
    try:
        models.robot_file(model)
    except (DescriptionError, models.ModelError) as exc:
        raise StageError(str(exc)) from None
    return Path(model)


def check_sensors(model: str, folder: Path, name: str) -> None:
    """That sensor set ``name`` is the robot ``model``'s or one of ``folder``'s own
    (:data:`~hybridstab.gait.files.SENSOR_SETS`); raises :class:`StageError` otherwise."""
    from .. import models
    from ..models.description import read_sensor_sets

    try:
        if models.is_robot_file(model):
            desc = models.robot_file(model)
        else:
            desc = models.robot_description(model)
        path = Path(folder) / SENSOR_SETS
        extra = read_sensor_sets(desc, path) if path.is_file() else {}
    except (DescriptionError, models.ModelError) as exc:
        raise StageError(str(exc)) from None
    if name not in desc.sensors and name not in extra:
        for set_name, channels in extra.items():
            desc = desc.with_sensors(set_name, channels)
        raise StageError(f"--sensors: {unknown_sensors(desc, name, folder)}")


def copy_reference_gait(model: str, folder: Path) -> None:
    """Put the shipped reference gait of ``model`` into ``folder`` (gait.json, gait.npz)."""
    source = reference_folder(model)
    folder.mkdir(parents=True, exist_ok=True)
    for name in ("gait.npz", "gait.json"):  # the JSON last, as write_results does

        def copy(tmp: str, name: str = name) -> None:
            shutil.copyfile(source / name, tmp)

        atomic_write(folder / name, copy)


def design_gait(
    folder: Path,
    robot: Robot,
    spec: GaitSpec,
    *,
    seed: int = 0,
    refine: bool = True,
    cmt_tol: float = 0.01,
    progress: Progress = lambda message: None,
) -> dict[str, float]:
    """Optimize one step of ``robot`` (IPOPT, mesh refinement unless ``refine`` is off),
    find the exact orbit of its virtual-constraint controller (Newton shooting), compute
    the figures on that orbit and write gait.json/.npz into ``folder``; returns the figures.
    Raises ``InfeasibleSpecError`` for a spec no step can meet and :class:`StageComputationError`
    (one line) when IPOPT or the shooting fails."""
    from ..gait import design_refined, design_step, exact_orbit, orbit_figures
    from ..gait.collocation import InfeasibleSpecError, MeshLevel
    from ..gait.files import save_gait
    from ..hybrid import ShootingError, SimulationError

    progress(f"[1/3] optimizing one step of {robot.desc.name} at {spec.speed} m/s (IPOPT) ...")

    def report(level: MeshLevel) -> None:
        progress(
            f"      {level.intervals} intervals: {level.iterations} iterations, "
            f"{level.seconds:.1f} s; estimated CMT {level.cmt_estimate:.4f}"
        )

    try:
        if refine:
            step, mesh = design_refined(robot, spec, seed=seed, cmt_tol=cmt_tol, progress=report)
        else:
            step = design_step(robot, spec, seed=seed)
            mesh = [MeshLevel.of(step)]
            report(mesh[0])
    except InfeasibleSpecError:
        raise
    except RuntimeError as exc:
        raise StageComputationError(str(exc)) from None
    progress("[2/3] exact orbit of the virtual-constraint controller (Newton shooting) ...")
    start = time.perf_counter()
    try:
        exact = exact_orbit(robot, step)
    except (ShootingError, SimulationError) as exc:
        raise StageComputationError(
            f"the optimized gait is not close to a periodic orbit of its controller ({exc}); "
            "try more --intervals or another --seed"
        ) from None
    progress(
        f"      residual {exact.orbit.residual:.1e} after {exact.orbit.iterations} Newton "
        f"steps, {time.perf_counter() - start:.1f} s"
    )
    progress("[3/3] figures on the exact orbit ...")
    figures = orbit_figures(robot, exact)
    save_gait(folder, robot, step, exact, figures, seed=seed, mesh=mesh)
    return figures


def _open_gait(folder: Path, sensors: str | None) -> Gait:
    try:
        gait = load_gait(folder)
    except (GaitFileError, DescriptionError) as exc:
        raise StageError(str(exc)) from None
    if sensors is not None and sensors not in gait.robot.sensor_sets:
        raise StageError(f"--sensors: {unknown_sensors(gait.robot.desc, sensors, folder)}")
    if not gait.robot.sensor_sets:
        raise StageError(f"{gait.robot.desc.name} has no sensors for an observer")
    return gait


def analyze(
    folder: Path,
    *,
    sensors: str | None = None,
    fd: bool = True,
    sensitivities: bool = True,
    omega: float = DesignPlan.omega,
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
    summary["gait_sha256"] = gait_sha256(folder)
    write_results(folder, "analysis", summary, arrays)
    return summary


class Designed(NamedTuple):
    """A folder's designed parameters: ``H`` (ξ), the observer ``gain`` (η) and the sensor
    set it was designed for (None: the robot's first)."""

    H: np.ndarray
    gain: ObserverGain
    sensors: str | None


def designed_parameters(folder: Path, robot: Robot) -> Designed:
    """The design of ``folder/design.npz`` (and design.json's sensor set)."""
    path = folder / "design.npz"
    if not path.is_file():
        raise StageError(
            f"{path}: no such file (run `hybridstab design {folder}` or pass --initial)"
        )
    record = folder / "design.json"
    try:
        meta = read_json(record, DESIGN_SCHEMA)
        data = read_npz(path, design_arrays(robot), optional=OPTIONAL_ARRAYS)
        check_pair(record, meta, path)
        fingerprint = gait_sha256(folder)
        if meta.get("gait_sha256", fingerprint) != fingerprint:
            raise StageError(
                f"{record}: gait_sha256: the design was made for another gait than "
                f"{folder / 'gait.json'} (run `hybridstab design {folder}` again)"
            )
        sensors = meta.get("sensors")
        if sensors is not None and sensors not in robot.sensor_sets:
            raise StageError(f"{record}: sensors: {unknown_sensors(robot.desc, sensors, folder)}")
        gain = ObserverGain.from_eta(data["eta"], robot.n)
        return Designed(unvec(data["xi"], robot.m), gain, sensors)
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
    saturation: float = DEFAULT_MARGIN,
    saturated_steps: int | None = DEFAULT_SATURATED_STEPS,
    progress: Callable[[Walk], None] = lambda walk: None,
    notify: Callable[[str], None] = lambda message: None,
) -> tuple[dict, Walk]:
    """The observer-based walk with the designed (ξ, η) (or ξ0, η0 with ``initial``), its
    input clipped to the orbit's torques ± ``saturation`` × their peak
    (:meth:`~hybridstab.control.saturation.Saturation.from_orbit`; 0: not clipped, the
    paper's loop) in the first ``saturated_steps`` steps (None: every step); writes
    simulation.json/.npz."""
    if steps < 1:
        raise StageError(f"--steps: expected a positive number, got {steps}")
    if not 0 <= velocity_error < 10:
        raise StageError(f"--velocity-error: expected a fraction ≥ 0, got {velocity_error}")
    if not (np.isfinite(saturation) and saturation >= 0):
        raise StageError(f"--saturation: expected a margin ≥ 0, got {saturation}")
    if saturated_steps is not None and saturated_steps < 0:
        raise StageError(f"--saturated-steps: expected a number ≥ 0, got {saturated_steps}")
    gait = _open_gait(folder, sensors)
    robot = gait.robot
    start = time.perf_counter()
    if not initial:
        H, gain, designed_for = designed_parameters(folder, robot)
        first = robot.sensor_sets[0]
        if sensors is not None and (sensors or first) != (designed_for or first):
            raise StageError(
                f"--sensors {sensors!r}: {folder / 'design.json'} was designed for sensor "
                f"set {designed_for or first!r} (walk it without --sensors, or design for "
                f"{sensors!r} first)"
            )
        sensors = designed_for
    nominal = NominalOrbit.from_gait(gait, sensors)
    if initial:
        H, gain = selector(robot), default_gain(nominal, omega=DesignPlan.omega)
    clip = Saturation.from_orbit(nominal, H, saturation) if saturation > 0 else None
    result = walk(nominal, H, gain, steps=steps, velocity_error=velocity_error,
                  progress=progress, saturation=clip,
                  saturated_steps=saturated_steps)  # fmt: skip
    summary = {
        "format": "hybridstab-simulation/1",
        "model": robot.desc.name,
        "velocity_error": velocity_error,
        "saturation": None
        if clip is None
        else {"margin": saturation, "steps": saturated_steps, **clip.to_json()},
        "requested_steps": steps,
        "parameters": "initial (ξ0, η0)" if initial else "designed (design.npz)",
        "gait_sha256": gait_sha256(folder),
        "design_npz_sha256": None if initial else sha256_file(folder / "design.npz"),
        "simulation": result.summary(),
        "seconds": time.perf_counter() - start,
    }
    _keep_last_success(folder, result.fell, notify)
    write_results(folder, "simulation", summary, result.arrays())
    return summary, result


def _keep_last_success(folder: Path, fell: bool, notify: Callable[[str], None]) -> None:
    """Before a walk that fell replaces one that did not, move the latter to
    ``KEPT_WALK.json``/``.npz`` and say so; nothing else is touched."""
    from .results import SIMULATION_SCHEMA

    path, npz = folder / "simulation.json", folder / "simulation.npz"
    if not fell or not path.is_file() or not npz.is_file():
        return
    try:
        previous = read_json(path, SIMULATION_SCHEMA)
        check_pair(path, previous, npz)
    except FileFormatError:
        return  # not a whole walk worth keeping
    if previous["simulation"]["fell"]:
        return
    for suffix in (".npz", ".json"):  # the JSON last, as write_results writes it
        if (folder / f"simulation{suffix}").is_file():
            os.replace(folder / f"simulation{suffix}", folder / f"{KEPT_WALK}{suffix}")
    notify(f"the walk fell; the previous walk, which did not, is kept as {folder / KEPT_WALK}.json")
