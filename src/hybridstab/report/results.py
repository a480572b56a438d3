"""A run folder's results, read back for figures and the report (never unpickled).

A folder holds, stage by stage, ``gait.json``/``gait.npz`` (``hybridstab gait``),
``analysis.json``/``analysis.npz`` (``hybridstab analyze``), ``design.json``/``design.npz``
(``hybridstab design``) and ``simulation.json``/``simulation.npz`` (``hybridstab
simulate``). :class:`Results` loads whichever are there; a missing stage is ``None`` and a
malformed file raises :class:`ResultsError` naming the file.
"""

from __future__ import annotations

import json
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..gait.files import Gait, load_gait


class ResultsError(ValueError):
    """A stage's file is unreadable (one line: which file, what is wrong)."""


@dataclass
class Stage:
    """One stage's JSON record and NPZ arrays."""

    meta: dict
    arrays: dict[str, np.ndarray]


def load_stage(folder: Path, stem: str) -> Stage | None:
    """``folder/stem.json`` and ``folder/stem.npz``, or None when the JSON is absent."""
    path = folder / f"{stem}.json"
    if not path.is_file():
        return None
    try:
        meta = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise ResultsError(f"{path}: not valid JSON ({exc})") from None
    if not isinstance(meta, dict):
        raise ResultsError(f"{path}: expected a JSON object")
    arrays: dict[str, np.ndarray] = {}
    npz = folder / f"{stem}.npz"
    if npz.is_file():
        try:
            with np.load(npz, allow_pickle=False) as data:
                arrays = {k: data[k] for k in data.files}
        except (OSError, ValueError, zipfile.BadZipFile) as exc:
            raise ResultsError(f"{npz}: not a readable NPZ file ({exc})") from None
    return Stage(meta, arrays)


@dataclass
class Results:
    """Everything a run folder holds (stages not yet run are None)."""

    folder: Path
    gait: Gait
    analysis: Stage | None
    design: Stage | None
    simulation: Stage | None

    @classmethod
    def load(cls, folder: Path) -> Results:
        folder = Path(folder)
        return cls(
            folder,
            load_gait(folder),
            load_stage(folder, "analysis"),
            load_stage(folder, "design"),
            load_stage(folder, "simulation"),
        )
