"""A run folder's results, read back for figures and the report (never unpickled).

A folder holds, stage by stage, ``gait.json``/``gait.npz`` (``hybridstab gait``),
``analysis.json``/``analysis.npz`` (``hybridstab analyze``), ``design.json``/``design.npz``
(``hybridstab design``) and ``simulation.json``/``simulation.npz`` (``hybridstab
simulate``), and the studies' summaries ``robustness.json`` and ``sensors.json``.
:class:`Results` loads whichever are there, each checked field by field and array by array
against its format and the gait's robot; a missing stage is ``None`` and a malformed file
raises :class:`ResultsError` naming the file and the field.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..design.runs import OPTIONAL_ARRAYS, design_arrays, gait_sha256
from ..design.runs import SCHEMA as DESIGN_SCHEMA
from ..gait.files import Gait, load_gait
from ..storage import (
    BOOLEAN,
    INTEGER,
    NONNEG,
    NUMBER,
    STRING,
    ArraySpec,
    FileFormatError,
    check_pair,
    nullable,
    numbers,
    obj,
    read_json,
    read_npz,
    sha256_file,
)


class ResultsError(FileFormatError):
    """A stage's file is unreadable (one line: which file, what is wrong)."""


_SPECTRUM = obj({"spectral_radius": NUMBER, "shape": numbers(2)})
#: analysis.json: the fields the report reads.
ANALYSIS_SCHEMA = obj(
    {
        "format": {"const": "hybridstab-analysis/1"},
        "model": STRING,
        "A11": _SPECTRUM,
        "A22": _SPECTRUM,
        "A": _SPECTRUM,
        "A21_relative_norm": NUMBER,
        "eig_union_error": NUMBER,
    },
    {"fd_check": obj({"relative_error": NUMBER})},
)
ANALYSIS_ARRAYS = {
    "A11": ArraySpec(("n11", "n11")),
    "A22": ArraySpec(("n22", "n22")),
    "A": ArraySpec(("na", "na")),
}
#: simulation.json: the fields the report and summary read.
SIMULATION_SCHEMA = obj(
    {
        "format": {"const": "hybridstab-simulation/1"},
        "model": STRING,
        "velocity_error": NONNEG,
        "requested_steps": {"type": "integer", "minimum": 1},
        "seconds": NONNEG,
        "simulation": obj(
            {
                "steps": INTEGER,
                "fell": BOOLEAN,
                "fall": STRING,
                "section_error": numbers(),
                "estimation_error": numbers(),
            },
            {
                "initial_estimation_error": NONNEG,
                "max_friction_ratio": {"type": "array", "items": nullable(NUMBER)},
                "peak_torque": {"type": "array", "items": nullable(NUMBER)},
            },
        ),
    }
)
#: robustness.json (``hybridstab robustness``): what the report shows of a study.
ROBUSTNESS_SCHEMA = obj(
    {
        "format": {"const": "hybridstab-robustness-summary/1"},
        "model": STRING,
        "settings": obj({"folder_digest": STRING, "steps": INTEGER, "tol": NUMBER,
                         "seed": INTEGER, "scenarios": INTEGER}, {"dt": NUMBER}),
        "results": {"type": "array", "items": obj({
            "family": STRING, "magnitude": NUMBER, "walked": INTEGER, "successes": INTEGER,
            "errors": INTEGER, "success_rate": nullable(NUMBER), "wilson_95": numbers(2),
            "median_failure_step": nullable(NUMBER),
            "causes": {"type": "object", "additionalProperties": INTEGER},
        })},
    },
    {"wall_seconds": NUMBER},
)  # fmt: skip
#: sensors.json (``hybridstab sensors``): what the report shows of a sensor-set study.
SENSORS_SCHEMA = obj(
    {
        "format": {"const": "hybridstab-sensors-summary/1"},
        "model": STRING,
        "settings": obj({"folder_digest": STRING, "steps": INTEGER, "dt": NUMBER}),
        "candidates": INTEGER,
        "walking": INTEGER,
        "rows": {"type": "array", "items": obj({"name": STRING, "imus": INTEGER,
                                                 "size": INTEGER, "status": STRING})},
        "smallest": {"type": "array", "items": obj({"name": STRING, "toml": STRING})},
    },
    {"wall_seconds": NUMBER, "refused": INTEGER, "reached": INTEGER},
)  # fmt: skip
SIMULATION_ARRAYS = {
    "t": ArraySpec(("samples",)),
    "x": ArraySpec(("samples", "n")),
    "x_hat": ArraySpec(("samples", "n")),
    "u": ArraySpec(("samples", "m")),
    "path_t": ArraySpec(("path",)),
    "path_x": ArraySpec(("path", "n")),
    "path_step": ArraySpec(("path",), kind="i"),
}
#: simulation.npz's arrays by the record they come from: the kept steps' dense samples and
#: every completed step's path (none of them for a walk that fails in its first step).
SIMULATION_GROUPS = (("t", "x", "x_hat", "u"), ("path_t", "path_x", "path_step"))


@dataclass
class Stage:
    """One stage's JSON record and NPZ arrays."""

    meta: dict
    arrays: dict[str, np.ndarray]


def load_stage(
    folder: Path,
    stem: str,
    schema: dict | None = None,
    arrays: dict[str, ArraySpec] | None = None,
    dims: dict[str, int] | None = None,
    optional: tuple[str, ...] = (),
) -> Stage | None:
    """``folder/stem.json`` and ``folder/stem.npz`` checked against ``schema`` and
    ``arrays`` (with the robot's ``dims``), or None when the JSON is absent."""
    path, npz = folder / f"{stem}.json", folder / f"{stem}.npz"
    if not path.is_file():
        return None
    try:
        meta = read_json(path, schema)
        data = read_npz(npz, arrays or {}, dims, optional) if (arrays or npz.is_file()) else {}
        if data or npz.is_file():
            check_pair(path, meta, npz)
    except FileFormatError as exc:
        raise ResultsError(str(exc)) from None
    return Stage(meta, data)


@dataclass
class Results:
    """Everything a run folder holds (stages not yet run are None)."""

    folder: Path
    gait: Gait
    analysis: Stage | None
    design: Stage | None
    simulation: Stage | None
    robustness: dict | None = None
    sensors: dict | None = None

    @classmethod
    def load(cls, folder: Path) -> Results:
        folder = Path(folder)
        gait = load_gait(folder)
        robot = gait.robot
        dims = {"n": robot.n, "m": robot.m}
        stages = {
            "analysis": load_stage(folder, "analysis", ANALYSIS_SCHEMA, ANALYSIS_ARRAYS),
            "design": load_stage(
                folder, "design", DESIGN_SCHEMA, design_arrays(robot), optional=OPTIONAL_ARRAYS
            ),
            # A walk that fails inside its first step has no dense records (the report
            # then shows its figures without the walk's).
            "simulation": load_stage(
                folder, "simulation", SIMULATION_SCHEMA, SIMULATION_ARRAYS, dims,
                optional=tuple(SIMULATION_ARRAYS),
            ),  # fmt: skip
        }
        for name, stage in stages.items():
            if stage is not None and stage.meta["model"] != robot.desc.name:
                raise ResultsError(
                    f"{folder / f'{name}.json'}: model: {stage.meta['model']!r} is not the "
                    f"gait's {robot.desc.name!r}"
                )
        fingerprint = gait_sha256(folder)
        for name, stage in stages.items():
            if stage is not None and stage.meta.get("gait_sha256", fingerprint) != fingerprint:
                raise ResultsError(
                    f"{folder / f'{name}.json'}: gait_sha256: made for another gait than "
                    f"{folder / 'gait.json'} (run that stage again)"
                )
        sim = stages["simulation"]
        used = None if sim is None else sim.meta.get("design_npz_sha256")
        if used is not None and used != sha256_file(folder / "design.npz"):
            raise ResultsError(
                f"{folder / 'simulation.json'}: design_npz_sha256: the walk used another "
                f"design than {folder / 'design.npz'} (run `hybridstab simulate` again)"
            )
        if sim is not None:
            record = sim.meta["simulation"]
            for key in ("section_error", "estimation_error"):
                if len(record[key]) != record["steps"]:
                    raise ResultsError(
                        f"{folder / 'simulation.json'}: simulation.{key}: expected "
                        f"{record['steps']} entries (one per step), got {len(record[key])}"
                    )
            for group in SIMULATION_GROUPS:  # a walk writes each group whole or not at all
                missing = [k for k in group if k not in sim.arrays]
                if 0 < len(missing) < len(group):
                    raise ResultsError(
                        f"{folder / 'simulation.npz'}: {missing[0]}: missing array (the file "
                        f"has {', '.join(k for k in group if k in sim.arrays)})"
                    )
        return cls(
            folder, gait, **stages, robustness=_robustness(folder),
            sensors=_study(folder, "sensors.json", SENSORS_SCHEMA),
        )  # fmt: skip


def _robustness(folder: Path) -> dict | None:
    """robustness.json when the folder has one (see :func:`_study`)."""
    return _study(folder, "robustness.json", ROBUSTNESS_SCHEMA)


def _study(folder: Path, name: str, schema: Mapping) -> dict | None:
    """A study's summary ``name`` when the folder has one: the study, or ``{"stale":
    True}`` when it was made for another gait or design (the report says so instead of
    showing it)."""
    from ..study.robustness import folder_digest

    path = folder / name
    if not path.is_file():
        return None
    try:
        study = read_json(path, schema)
    except FileFormatError as exc:
        raise ResultsError(str(exc)) from None
    if study["settings"]["folder_digest"] != folder_digest(folder):
        return {"stale": True}
    return study
