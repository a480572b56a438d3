"""Shipped models, by name: ``load(name, **parameters)``.

Passive walkers (``PassiveWalker``, with parameters):

* ``simplest-walker`` — Garcia, Chatterjee, Ruina & Coleman (1998), dimensionless.
* ``compass-gait`` — Goswami, Thuilot & Espiau (1998), m = 5 kg, m_H = 10 kg, a = b = 0.5 m.

Rigid-body robots (``Robot``, from TOML descriptions in ``models/data``; see
:mod:`hybridstab.models.description` for the format):

* ``humanoid3d`` — the paper's 3D point-foot humanoid, 9 DOF, de Leva (1996) segments.
* ``five_link_3d`` — the 3D five-link biped of Chevallereau, Grizzle & Shih (2009).
* ``rabbit`` — planar five-link RABBIT (Chevallereau et al. 2003).

Names may be written with ``-`` or ``_``. Other robots: a path to a robot file
(``*.toml``, see :mod:`.description`; ``*.urdf``, imported by :mod:`.importer` with its
feet found automatically) wherever a name is accepted.
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path

from . import compass_gait, simplest_walker
from .base import ModelError, ModelSpec, Parameter, PassiveWalker
from .description import Description, DescriptionError, load_file
from .robot import Robot

MODELS: dict[str, ModelSpec] = {m.name: m for m in (simplest_walker.SPEC, compass_gait.SPEC)}
ROBOTS: tuple[str, ...] = ("humanoid3d", "five_link_3d", "rabbit")


def _key(name: str) -> str:
    return name.strip().lower().replace("_", "-")


def names() -> list[str]:
    """All shipped model names."""
    return sorted(MODELS) + list(ROBOTS)


def spec(name: str) -> ModelSpec:
    """The :class:`ModelSpec` of passive walker ``name``."""
    key = _key(name)
    if key not in MODELS:
        raise ModelError(f"unknown model {name!r} (models: {', '.join(names())})")
    return MODELS[key]


def robot_description(name: str) -> Description:
    """The validated description of shipped robot ``name``."""
    for robot in ROBOTS:
        if _key(robot) == _key(name):
            path = resources.files(__package__) / "data" / f"{robot}.toml"
            with resources.as_file(path) as file:
                return load_file(file)
    raise ModelError(f"unknown model {name!r} (models: {', '.join(names())})")


def is_robot_file(name: str) -> bool:
    """Whether ``name`` names a robot file rather than a shipped model."""
    return Path(name).suffix.lower() in (".toml", ".urdf") or "/" in name


def robot_file(path: str | Path) -> Description:
    """The description in a ``.toml`` robot file, or imported from a ``.urdf``."""
    path = Path(path)
    if path.suffix.lower() == ".urdf":
        from .importer import import_urdf

        return import_urdf(path).description
    if path.suffix.lower() != ".toml":
        raise ModelError(f"{path}: expected a robot file ending in .toml or .urdf")
    return load_file(path)


def load(name: str, **parameters: float) -> PassiveWalker | Robot:
    """Build shipped model ``name``, or the robot of a ``.toml``/``.urdf`` file; passive
    walkers take parameter overrides."""
    if is_robot_file(name):
        if parameters:
            raise ModelError(f"{name}: a robot file takes no parameters (got {sorted(parameters)})")
        return Robot(robot_file(name))
    if _key(name) in MODELS:
        model = spec(name)
        return model.build(**model.resolve(parameters))
    desc = robot_description(name)
    if parameters:
        raise ModelError(f"model {desc.name!r} takes no parameters (got {sorted(parameters)})")
    return Robot(desc)


__all__ = [
    "MODELS",
    "ROBOTS",
    "Description",
    "DescriptionError",
    "ModelError",
    "ModelSpec",
    "Parameter",
    "PassiveWalker",
    "Robot",
    "load",
    "is_robot_file",
    "load_file",
    "robot_file",
    "names",
    "robot_description",
    "spec",
]
