"""Gait run folders: ``gait.json`` (figures and metadata) and ``gait.npz`` (dense arrays).

``gait.json`` keys:

* ``format`` (``"hybridstab-gait/1"``), ``model``, ``target_speed``;
* figures on the exact orbit: ``speed``, ``cmt``, ``step_length``, ``period``,
  ``fixed_point_residual``, ``energy_balance_error``, ``net_work``, ``impact_loss``,
  ``peak_torque``, ``peak_normal_force_per_weight``, ``min_normal_force_per_weight``,
  ``max_friction_ratio``, ``impact_normal_impulse``, ``impact_friction_ratio``,
  ``liftoff_velocity``, ``min_theta_rate``;
* ``optimizer``: IPOPT ``status``, ``iterations``, ``seconds`` and its own ``estimates``
  (``cmt``, ``step_length``, ``torque_sq``, ``torque_rate_sq``) of the final mesh beside the
  exact figures, and ``mesh``: per refinement level ``intervals``, ``cmt_estimate``,
  ``iterations``, ``seconds``;
* ``theta``: the phasing variable θ = Σ c_i q_i as ``{coordinate: c_i}``;
* ``controller``: ``kind`` (``"io-linearization, C2 piecewise quintic in theta"``), gains ``k0``,
  ``k1``, ``outputs`` (the actuated coordinates);
* ``spec``: the :class:`~.collocation.GaitSpec` used; ``seed``; ``fixed_point`` (x* on S);
* ``robot``: the robot's description (the tables of its TOML file, see
  :mod:`hybridstab.models.description`), so that a folder carries its robot and needs no
  name registry; absent in the shipped reference gaits, whose ``model`` is a shipped name.

``gait.npz`` arrays: ``spline_knots`` (K+1,), ``spline_coefficients`` (K, 6, m) in powers of
(θ − θ_k); ``orbit_t``, ``orbit_x``, ``orbit_u`` (the exact orbit at the simulator's steps);
``x_star``; ``colloc_t``, ``colloc_q``, ``colloc_dq``, ``colloc_u``. Loading uses
``allow_pickle=False``: no code runs.

An optional ``sensor_sets.toml`` beside them holds more ``[sensors.NAME]`` tables (the robot
file's format; ``hybridstab sensors`` writes the sets it finds there): the stages'
``--sensors NAME`` can then name them on this folder without a robot file of its own.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from ..models import ROBOTS, ModelError
from ..models import load as load_model
from ..models.description import (
    Description,
    DescriptionError,
    parse,
    read_sensor_sets,
    to_data,
)
from ..models.robot import Robot
from ..storage import (
    NUMBER,
    POSITIVE,
    ArraySpec,
    FileFormatError,
    check_pair,
    numbers,
    obj,
    read_json,
    read_npz,
    write_results,
)
from .collocation import CollocationResult, MeshLevel
from .orbit import ExactOrbit, GaitController, PiecewisePolynomial, build_controller

FORMAT = "hybridstab-gait/1"

#: Shipped reference gaits, one folder per robot (regenerate: ``tools/reference_gaits.py``).
REFERENCE_DIR = Path(__file__).parent / "data"
#: A run folder's own sensor sets (``[sensors.NAME]`` tables, e.g. written by
#: ``hybridstab sensors``), added to the gait's robot by :func:`load_gait`.
SENSOR_SETS = "sensor_sets.toml"


class GaitFileError(FileFormatError):
    """A gait folder is missing, incomplete or malformed; the message names file and field."""


FIGURES = ("speed", "cmt", "step_length", "period", "fixed_point_residual",
           "energy_balance_error", "net_work", "impact_loss", "peak_torque",
           "peak_normal_force_per_weight", "min_normal_force_per_weight", "max_friction_ratio",
           "impact_normal_impulse", "impact_friction_ratio", "liftoff_velocity",
           "min_theta_rate")  # fmt: skip

#: gait.json: the fields that loading and the report read.
SCHEMA = obj(
    {
        "format": {"const": FORMAT},
        "model": {"type": "string", "minLength": 1},
        "theta": {"type": "object", "additionalProperties": NUMBER, "minProperties": 1},
        "controller": obj({"k0": POSITIVE, "k1": POSITIVE}),
        "fixed_point": numbers(),
    },
    {
        "robot": {"type": "object"},
        "target_speed": NUMBER,
        "spec": obj({}, {"mu": POSITIVE}),
        **dict.fromkeys(FIGURES, NUMBER),
    },
)

#: gait.npz: n states, m inputs, K spline pieces (dimensions checked against the robot).
ARRAYS = {
    "spline_knots": ArraySpec(("knots",)),
    "spline_coefficients": ArraySpec(("pieces", 6, "m")),
    "x_star": ArraySpec(("n",)),
    "orbit_t": ArraySpec(("samples",)),
    "orbit_x": ArraySpec(("samples", "n")),
    "orbit_u": ArraySpec(("samples", "m")),
}


def save_gait(
    folder: Path,
    robot: Robot,
    step: CollocationResult,
    exact: ExactOrbit,
    figures: dict[str, float],
    seed: int = 0,
    mesh: list[MeshLevel] | None = None,
) -> None:
    """Write ``gait.json`` and ``gait.npz`` into ``folder`` (created if needed), atomically."""
    if exact.t is None or exact.x is None or exact.u is None:
        raise ValueError("save_gait: the exact orbit has no samples (t, x, u)")
    folder.mkdir(parents=True, exist_ok=True)
    ctrl = exact.controller
    meta = {
        "format": FORMAT,
        "model": robot.desc.name,
        "target_speed": step.spec.speed,
        **{k: float(v) for k, v in figures.items()},
        "optimizer": {
            **step.stats,
            "estimates": step.estimates,
            "mesh": [dataclasses.asdict(level) for level in mesh or [MeshLevel.of(step)]],
        },
        "theta": {n: float(c) for n, c in zip(robot.coordinates, ctrl.c, strict=True) if c},
        "controller": {
            "kind": "io-linearization, C2 piecewise quintic in theta",
            "k0": ctrl.k0,
            "k1": ctrl.k1,
            "outputs": list(robot.desc.actuated),
        },
        "spec": dataclasses.asdict(step.spec),
        "seed": seed,
        "fixed_point": exact.orbit.x_star.tolist(),
        "robot": to_data(robot.desc),
    }
    arrays = {
        "spline_knots": ctrl.desired.knots,
        "spline_coefficients": ctrl.desired.coefficients,
        "orbit_t": exact.t,
        "orbit_x": exact.x,
        "orbit_u": exact.u,
        "x_star": exact.orbit.x_star,
        "colloc_t": step.t,
        "colloc_q": step.q,
        "colloc_dq": step.dq,
        "colloc_u": step.u,
    }
    write_results(folder, "gait", meta, arrays)


@dataclasses.dataclass(frozen=True)
class Gait:
    """A saved gait: its robot, metadata, controller and arrays."""

    folder: Path
    meta: dict
    robot: Robot
    controller: GaitController
    arrays: dict[str, np.ndarray]

    @property
    def x_star(self) -> np.ndarray:
        return self.arrays["x_star"]


def load_gait(folder: Path) -> Gait:
    """Read a gait folder written by :func:`save_gait`, checking every field and array it
    uses against the format and the robot's dimensions; never executes code."""
    folder = Path(folder)
    json_path, npz_path = folder / "gait.json", folder / "gait.npz"
    for p in (json_path, npz_path):
        if not p.is_file():
            raise GaitFileError(f"{p}: no such file (is {folder} a gait folder?)")
    try:
        meta = read_json(json_path, SCHEMA)
        robot = _with_folder_sensors(folder, _robot(json_path, meta))
        if len(meta["fixed_point"]) != robot.n:
            raise GaitFileError(
                f"{json_path}: fixed_point: expected {robot.n} entries for {robot.desc.name}, "
                f"got {len(meta['fixed_point'])}"
            )
        unknown = set(meta["theta"]) - set(robot.coordinates)
        if unknown:
            raise GaitFileError(f"{json_path}: theta: unknown coordinates {sorted(unknown)}")
        arrays = read_npz(npz_path, ARRAYS, dims={"n": robot.n, "m": robot.m})
        check_pair(json_path, meta, npz_path)
    except FileFormatError as exc:
        raise GaitFileError(str(exc)) from None
    knots, coefficients = arrays["spline_knots"], arrays["spline_coefficients"]
    if len(knots) != len(coefficients) + 1 or not np.all(np.diff(knots) > 0):
        raise GaitFileError(
            f"{npz_path}: spline_knots: expected {len(coefficients) + 1} increasing knots "
            f"(one more than spline_coefficients' {len(coefficients)} pieces)"
        )
    if len(arrays["orbit_t"]) < 2 or not np.all(np.diff(arrays["orbit_t"]) >= 0):
        raise GaitFileError(f"{npz_path}: orbit_t: expected at least 2 non-decreasing times")
    c = np.array([float(meta["theta"].get(n, 0.0)) for n in robot.coordinates])
    desired = PiecewisePolynomial(knots, coefficients)
    ctrl_meta = meta["controller"]
    controller = build_controller(robot, c, desired, float(ctrl_meta["k0"]), float(ctrl_meta["k1"]))
    return Gait(folder, meta, robot, controller, arrays)


def unknown_sensors(desc: Description, name: str, folder: Path) -> str:
    """What an error says of a sensor set ``name`` that the robot ``desc`` lacks."""
    return (
        f"no sensor set {name!r}: {desc.name} has "
        f"{', '.join(desc.sensors) or 'none'} (a run folder's own sets are "
        f"[sensors.NAME] tables in {Path(folder) / SENSOR_SETS})"
    )


def _with_folder_sensors(folder: Path, robot: Robot) -> Robot:
    """``robot`` with the sensor sets of ``folder``'s SENSOR_SETS file, where it has one."""
    path = folder / SENSOR_SETS
    if not path.is_file():
        return robot
    try:
        sets = read_sensor_sets(robot.desc, path)
    except DescriptionError as exc:
        raise GaitFileError(str(exc)) from None
    for name, channels in sets.items():
        robot = robot.with_sensor_set(name, channels)
    return robot


def _robot(json_path: Path, meta: dict) -> Robot:
    """The gait's robot: the embedded description, else the shipped robot ``model``."""
    if "robot" in meta:
        try:
            desc = parse(meta["robot"], f"{json_path}: robot")
        except DescriptionError as exc:
            raise GaitFileError(str(exc)) from None
        if desc.name != meta["model"]:
            raise GaitFileError(
                f"{json_path}: robot.model.name: {desc.name!r} is not the gait's model "
                f"{meta['model']!r}"
            )
        return Robot(desc)
    if meta["model"] not in ROBOTS:
        raise GaitFileError(
            f"{json_path}: robot: missing (the gait of a robot that is not shipped must carry "
            f"its description; shipped robots: {', '.join(ROBOTS)})"
        )
    try:
        robot = load_model(meta["model"])
    except ModelError as exc:
        raise GaitFileError(f"{json_path}: model: {exc}") from None
    if not isinstance(robot, Robot):
        raise GaitFileError(f"{json_path}: model: expected a robot, got {meta['model']!r}")
    return robot


def reference_models() -> list[str]:
    """Robots with a shipped reference gait."""
    return sorted(p.name for p in REFERENCE_DIR.iterdir() if (p / "gait.json").is_file())


def reference_gait(model: str) -> Gait:
    """The shipped reference gait of ``model`` (0.6 m/s, default design settings)."""
    if model not in reference_models():
        raise GaitFileError(
            f"reference gait: {model!r}: none shipped; expected one of {reference_models()}"
        )
    return load_gait(REFERENCE_DIR / model)
