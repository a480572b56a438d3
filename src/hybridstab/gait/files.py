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
* ``spec``: the :class:`~.collocation.GaitSpec` used; ``seed``; ``fixed_point`` (x* on S).

``gait.npz`` arrays: ``spline_knots`` (K+1,), ``spline_coefficients`` (K, 6, m) in powers of
(θ − θ_k); ``orbit_t``, ``orbit_x``, ``orbit_u`` (the exact orbit at the simulator's steps);
``x_star``; ``colloc_t``, ``colloc_q``, ``colloc_dq``, ``colloc_u``. Loading uses
``allow_pickle=False``: no code runs.
"""

from __future__ import annotations

import dataclasses
import json
import os
import uuid
from pathlib import Path

import numpy as np

from ..models import load as load_model
from ..models.robot import Robot
from .collocation import CollocationResult, MeshLevel
from .orbit import ExactOrbit, GaitController, PiecewisePolynomial, build_controller

FORMAT = "hybridstab-gait/1"

#: Shipped reference gaits, one folder per robot (regenerate: ``tools/reference_gaits.py``).
REFERENCE_DIR = Path(__file__).parent / "data"


class GaitFileError(ValueError):
    """A gait folder is missing, incomplete or malformed; the message names file and field."""


def atomic_write(path: Path, write) -> None:
    """Call ``write(tmp_name)`` and move the file into ``path`` in one step (no torn files)."""
    # The temporary keeps the suffix: writers such as Pillow pick the format from it.
    name = str(path.parent / f".{path.stem}.{os.getpid()}.{uuid.uuid4().hex}.tmp{path.suffix}")
    # Mode 0o666 under the umask, as a plain open() would (mkstemp's would be 0600).
    os.close(os.open(name, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666))
    try:
        write(name)
        os.replace(name, path)
    finally:
        if os.path.exists(name):
            os.unlink(name)


def write_results(folder: Path, stem: str, meta: dict, arrays: dict[str, np.ndarray]) -> None:
    """``folder/stem.npz`` (the arrays) and ``folder/stem.json`` (meta), each atomically;
    the JSON last, so a reader that finds it finds its arrays."""

    def write_npz(name: str) -> None:
        with open(name, "wb") as fh:
            np.savez(fh, **arrays)

    atomic_write(folder / f"{stem}.npz", write_npz)
    atomic_write(
        folder / f"{stem}.json",
        lambda name: Path(name).write_text(json.dumps(meta, indent=2) + "\n"),
    )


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
    """Read a gait folder written by :func:`save_gait`; never executes code."""
    folder = Path(folder)
    json_path, npz_path = folder / "gait.json", folder / "gait.npz"
    for p in (json_path, npz_path):
        if not p.is_file():
            raise GaitFileError(f"{p}: no such file (is {folder} a gait folder?)")
    try:
        meta = json.loads(json_path.read_text())
    except json.JSONDecodeError as exc:
        raise GaitFileError(f"{json_path}: not valid JSON ({exc})") from None
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise GaitFileError(f"{json_path}: format: expected {FORMAT!r}, got {meta.get('format')!r}")
    for key in ("model", "theta", "controller", "fixed_point"):
        if key not in meta:
            raise GaitFileError(f"{json_path}: {key}: missing")
    try:
        with np.load(npz_path, allow_pickle=False) as data:
            arrays = {k: data[k] for k in data.files}
    except (ValueError, OSError) as exc:
        raise GaitFileError(f"{npz_path}: not a readable .npz without pickles ({exc})") from None
    for key in ("spline_knots", "spline_coefficients", "x_star", "orbit_t", "orbit_x"):
        if key not in arrays:
            raise GaitFileError(f"{npz_path}: {key}: missing array")
    robot = load_model(meta["model"])
    if not isinstance(robot, Robot):
        raise GaitFileError(f"{json_path}: model: expected a robot model, got {meta['model']!r}")
    c = np.array([float(meta["theta"].get(n, 0.0)) for n in robot.coordinates])
    unknown = set(meta["theta"]) - set(robot.coordinates)
    if unknown:
        raise GaitFileError(f"{json_path}: theta: unknown coordinates {sorted(unknown)}")
    desired = PiecewisePolynomial(arrays["spline_knots"], arrays["spline_coefficients"])
    ctrl_meta = meta["controller"]
    controller = build_controller(robot, c, desired, float(ctrl_meta["k0"]), float(ctrl_meta["k1"]))
    return Gait(folder, meta, robot, controller, arrays)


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
