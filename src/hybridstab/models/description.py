"""Robot description files (TOML): a kinematic tree of rigid links, validated on load.

Format (all lengths in m, masses in kg, inertias in kg·m²; frames: x forward, y left,
z up; every joint frame is parallel to its parent link's frame at zero angle)::

    [model]
    name = "humanoid3d"
    summary = "one line"
    source = "where the numbers come from"
    base = "floating"        # "floating": x, y, z, yaw, roll, pitch;  "planar": x, z, pitch
    base_link = "torso"      # the link the base coordinates move
    gravity = 9.81           # optional, default 9.81

    [[link]]
    name = "torso"
    mass = 40.0
    com = [0.0, 0.0, 0.3]    # centre of mass in the link frame
    inertia = [[Ixx, Ixy, Ixz], [Ixy, Iyy, Iyz], [Ixz, Iyz, Izz]]   # about the COM
    # a massless link (mass = 0) must have a zero inertia, e.g. between the two hip axes;
    # a zero inertia with a positive mass is a point mass

    [[joint]]
    name = "stance_hip_roll"
    type = "revolute"        # or "prismatic"
    parent = "torso"
    child = "stance_hip"
    origin = [0.0, -0.1, 0.0]   # joint frame origin in the parent link frame
    axis = [1.0, 0.0, 0.0]      # unit vector in the joint frame
    actuated = true

    [[contact]]
    name = "stance_foot"     # walking models need "stance_foot" and "swing_foot"
    link = "stance_tibia"
    point = [0.0, 0.0, -0.45]

    [relabel]                # walking: coordinates after impact, in terms of those before
    torso_yaw = "-torso_yaw"
    stance_hip_roll = "-swing_hip_roll"
    ...

    [sensors.imu15]          # named measurement sets: the links whose world-frame
    links = ["torso", ...]   # yaw, roll and pitch an IMU measures (pitch only if planar)

    [sensors.few]            # or single angle channels LINK.ANGLE (yaw, roll, pitch)
    channels = ["torso.yaw", "torso.pitch", "stance_tibia.pitch"]

The generalized coordinates q are the base's rotation coordinates (yaw, roll, pitch, or
pitch for planar models) followed by the joints in file order. Loading never executes
code. Every problem is reported as ``FILE: PATH: what was expected``.
"""

from __future__ import annotations

import dataclasses
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from .base import ModelError

BASES = {
    "floating": (
        ("base_x", "prismatic", (1, 0, 0)),
        ("base_y", "prismatic", (0, 1, 0)),
        ("base_z", "prismatic", (0, 0, 1)),
        ("torso_yaw", "revolute", (0, 0, 1)),
        ("torso_roll", "revolute", (1, 0, 0)),
        ("torso_pitch", "revolute", (0, 1, 0)),
    ),
    "planar": (
        ("base_x", "prismatic", (1, 0, 0)),
        ("base_z", "prismatic", (0, 0, 1)),
        ("torso_pitch", "revolute", (0, 1, 0)),
    ),
}


class DescriptionError(ModelError):
    """A robot description file is malformed; the message names file, field and expectation."""


@dataclass(frozen=True)
class Link:
    name: str
    mass: float
    com: np.ndarray
    inertia: np.ndarray


@dataclass(frozen=True)
class Joint:
    name: str
    type: str
    parent: str
    child: str
    origin: np.ndarray
    axis: np.ndarray
    actuated: bool
    lower: float | None = None  # position limits (rad or m), where the robot has them
    upper: float | None = None
    effort: float | None = None  # torque or force limit (N·m or N)


@dataclass(frozen=True)
class Contact:
    name: str
    link: str
    point: np.ndarray


@dataclass(frozen=True)
class Description:
    """A validated robot description (see the module docstring for the file format)."""

    name: str
    summary: str
    source: str
    base: str
    base_link: str
    gravity: float
    links: tuple[Link, ...]
    joints: tuple[Joint, ...]
    contacts: tuple[Contact, ...]
    relabel: dict[str, tuple[float, str]] = field(default_factory=dict)
    #: Per sensor set its measured angles in output order, channels "LINK.ANGLE".
    sensors: dict[str, tuple[str, ...]] = field(default_factory=dict)
    path: str = "<memory>"

    @property
    def angles(self) -> tuple[str, ...]:
        """The angles an IMU measures on this base: yaw, roll, pitch (pitch if planar)."""
        return ("pitch",) if self.base == "planar" else ANGLES

    def imu_channels(self, links: tuple[str, ...] | list[str]) -> tuple[str, ...]:
        """The channels of whole IMUs on ``links``, link by link."""
        return tuple(f"{link}.{angle}" for link in links for angle in self.angles)

    def sensor_links(self, name: str) -> tuple[str, ...]:
        """The links that sensor set ``name`` has an IMU channel on, in channel order."""
        return tuple(dict.fromkeys(c.split(".")[0] for c in self.sensors[name]))

    @property
    def link_mirror(self) -> dict[str, str]:
        """Each link's counterpart after an impact's relabelling (the legs swap roles): the
        child of the joint whose coordinate a joint takes over; other links map to
        themselves. A sensor set closed under it uses the same IMUs at every step."""
        child = {j.name: j.child for j in self.joints}
        mirror = {link.name: link.name for link in self.links}
        for target, (_, source) in self.relabel.items():
            if target in child and source in child:
                mirror[child[source]] = child[target]
        return mirror

    def with_sensors(self, name: str, channels: tuple[str, ...] | list[str]) -> Description:
        """This description with sensor set ``name`` (added or replaced) of ``channels``."""
        r = _Reader(self.path)
        checked = _channels(r, self, f"sensors.{name}", channels)
        return dataclasses.replace(self, sensors={**self.sensors, name: checked})

    @property
    def base_coordinates(self) -> tuple[str, ...]:
        return tuple(name for name, kind, _ in BASES[self.base] if kind == "revolute")

    @property
    def coordinates(self) -> tuple[str, ...]:
        """Names of the minimal coordinates q: base rotations, then joints in file order."""
        return self.base_coordinates + tuple(j.name for j in self.joints)

    @property
    def actuated(self) -> tuple[str, ...]:
        return tuple(j.name for j in self.joints if j.actuated)

    @property
    def total_mass(self) -> float:
        return float(sum(link.mass for link in self.links))

    def joint_origin(self, name: str) -> np.ndarray:
        return next(j.origin for j in self.joints if j.name == name)

    def link(self, name: str) -> Link:
        return next(link for link in self.links if link.name == name)

    def contact(self, name: str) -> Contact:
        for c in self.contacts:
            if c.name == name:
                return c
        raise DescriptionError(f"{self.path}: contact: no contact named {name!r}")


KEYS = {
    "": {"model", "link", "joint", "contact", "relabel", "sensors"},
    "model": {"name", "summary", "source", "base", "base_link", "gravity"},
    "link": {"name", "mass", "com", "inertia"},
    "joint": {
        "name",
        "type",
        "parent",
        "child",
        "origin",
        "axis",
        "actuated",
        "lower",
        "upper",
        "effort",
    },
    "contact": {"name", "link", "point"},
    "sensors": {"links", "channels"},
}

#: The world-frame angles of an IMU, R = Rz(yaw) Rx(roll) Ry(pitch).
ANGLES = ("yaw", "roll", "pitch")


class _Reader:
    """Typed field access that reports problems by file and field path."""

    def __init__(self, path: str) -> None:
        self.path = path

    def known_keys(self, data: dict, kind: str, where: str) -> None:
        """Reject misspelt fields instead of silently ignoring them."""
        for key in data:
            if key not in KEYS[kind]:
                place = f"{where}.{key}" if where else key
                raise self.fail(place, f"one of the fields {sorted(KEYS[kind])} (unknown field)")

    def fail(self, where: str, expected: str, got: Any = None) -> DescriptionError:
        tail = "" if got is None else f", got {got!r}"
        return DescriptionError(f"{self.path}: {where}: expected {expected}{tail}")

    def table(self, data: dict, key: str, where: str) -> dict:
        value = data.get(key)
        if not isinstance(value, dict):
            raise self.fail(f"{where}{key}", "a table", value)
        return value

    def string(self, data: dict, key: str, where: str, default: str | None = None) -> str:
        if key not in data:
            if default is not None:
                return default
            raise self.fail(f"{where}.{key}", "a string (missing)")
        value = data[key]
        if not isinstance(value, str) or not value.strip():
            raise self.fail(f"{where}.{key}", "a non-empty string", value)
        return value

    def number(self, data: dict, key: str, where: str, default: float | None = None) -> float:
        if key not in data:
            if default is not None:
                return default
            raise self.fail(f"{where}.{key}", "a number (missing)")
        value = data[key]
        if isinstance(value, bool) or not isinstance(value, int | float) or not np.isfinite(value):
            raise self.fail(f"{where}.{key}", "a finite number", value)
        return float(value)

    def vector(self, data: dict, key: str, where: str, length: int = 3) -> np.ndarray:
        value = data.get(key)
        ok = (
            isinstance(value, list)
            and len(value) == length
            and all(isinstance(v, int | float) and not isinstance(v, bool) for v in value)
            and np.all(np.isfinite(value))
        )
        if not ok:
            raise self.fail(f"{where}.{key}", f"a list of {length} finite numbers", value)
        return np.array(value, dtype=float)

    def matrix3(self, data: dict, key: str, where: str) -> np.ndarray:
        value = data.get(key)
        ok = (
            isinstance(value, list)
            and len(value) == 3
            and all(isinstance(row, list) and len(row) == 3 for row in value)
            and all(
                isinstance(v, int | float) and not isinstance(v, bool) for row in value for v in row
            )
            and np.all(np.isfinite(value))
        )
        if not ok:
            raise self.fail(f"{where}.{key}", "a 3×3 list of finite numbers", value)
        return np.array(value, dtype=float)


def _unique(reader: _Reader, names: list[str], where: str) -> None:
    seen: set[str] = set()
    for i, name in enumerate(names):
        if name in seen:
            raise reader.fail(f"{where}[{i}].name", "a unique name", name)
        seen.add(name)


def _check_inertia(reader: _Reader, where: str, mass: float, inertia: np.ndarray) -> None:
    if not np.allclose(inertia, inertia.T, rtol=0, atol=1e-12 * max(1.0, np.abs(inertia).max())):
        raise reader.fail(f"{where}.inertia", "a symmetric matrix", inertia.tolist())
    if mass == 0.0 and np.any(inertia != 0.0):
        raise reader.fail(f"{where}.inertia", "zero inertia for a massless link")
    if np.all(inertia == 0.0):  # a massless link, or a point mass
        return
    eig = np.linalg.eigvalsh(inertia)
    if eig[0] <= 0.0:
        raise reader.fail(
            f"{where}.inertia", "a positive definite matrix", f"eigenvalues {eig.tolist()}"
        )
    if eig[2] > eig[0] + eig[1] + 1e-12 * eig[2]:
        raise reader.fail(
            f"{where}.inertia",
            "principal moments satisfying the triangle inequality",
            f"eigenvalues {eig.tolist()}",
        )


def parse(data: dict, path: str = "<memory>") -> Description:
    """Validate a description already read from TOML."""
    r = _Reader(path)
    r.known_keys(data, "", "")
    model = r.table(data, "model", "")
    r.known_keys(model, "model", "model")
    name = r.string(model, "name", "model")
    base = r.string(model, "base", "model")
    if base not in BASES:
        raise r.fail("model.base", f"one of {sorted(BASES)}", base)
    gravity = r.number(model, "gravity", "model", default=9.81)
    if gravity <= 0:
        raise r.fail("model.gravity", "a positive number", gravity)

    raw_links = data.get("link")
    if not isinstance(raw_links, list) or not raw_links:
        raise r.fail("link", "an array of tables [[link]] with at least one link", raw_links)
    links = []
    for i, item in enumerate(raw_links):
        where = f"link[{i}]"
        if not isinstance(item, dict):
            raise r.fail(where, "a table", item)
        r.known_keys(item, "link", where)
        mass = r.number(item, "mass", where)
        if mass < 0:
            raise r.fail(f"{where}.mass", "a non-negative number", mass)
        inertia = r.matrix3(item, "inertia", where)
        _check_inertia(r, where, mass, inertia)
        links.append(
            Link(r.string(item, "name", where), mass, r.vector(item, "com", where), inertia)
        )
    _unique(r, [link.name for link in links], "link")
    link_names = {link.name for link in links}
    base_link = r.string(model, "base_link", "model")
    if base_link not in link_names:
        raise r.fail("model.base_link", f"one of the links {sorted(link_names)}", base_link)

    joints = []
    for i, item in enumerate(data.get("joint", [])):
        where = f"joint[{i}]"
        if not isinstance(item, dict):
            raise r.fail(where, "a table", item)
        r.known_keys(item, "joint", where)
        kind = r.string(item, "type", where)
        if kind not in ("revolute", "prismatic"):
            raise r.fail(f"{where}.type", "'revolute' or 'prismatic'", kind)
        parent = r.string(item, "parent", where)
        child = r.string(item, "child", where)
        for key, value in (("parent", parent), ("child", child)):
            if value not in link_names:
                raise r.fail(
                    f"{where}.{key}", f"a known link ({', '.join(sorted(link_names))})", value
                )
        axis = r.vector(item, "axis", where)
        norm = float(np.linalg.norm(axis))
        if not abs(norm - 1.0) < 1e-6:
            raise r.fail(f"{where}.axis", "a unit vector", f"{axis.tolist()} of norm {norm:.6g}")
        axis = axis / norm
        actuated = item.get("actuated", False)
        if not isinstance(actuated, bool):
            raise r.fail(f"{where}.actuated", "true or false", actuated)
        limits = {k: r.number(item, k, where) for k in ("lower", "upper", "effort") if k in item}
        if "lower" in limits and "upper" in limits and not limits["lower"] < limits["upper"]:
            raise r.fail(f"{where}.upper", f"a number above lower = {limits['lower']}",
                         limits["upper"])  # fmt: skip
        if limits.get("effort", 1.0) <= 0:
            raise r.fail(f"{where}.effort", "a positive number", limits["effort"])
        joints.append(
            Joint(
                r.string(item, "name", where),
                kind,
                parent,
                child,
                r.vector(item, "origin", where),
                axis,
                actuated,
                **limits,
            )
        )
    _unique(r, [j.name for j in joints], "joint")
    for i, j in enumerate(joints):
        if j.name in {b for b, _, _ in BASES[base]}:
            raise r.fail(
                f"joint[{i}].name", f"a name other than the {base} base's coordinates", j.name
            )
    _check_tree(r, base_link, links, joints)

    contacts = []
    for i, item in enumerate(data.get("contact", [])):
        where = f"contact[{i}]"
        if not isinstance(item, dict):
            raise r.fail(where, "a table", item)
        r.known_keys(item, "contact", where)
        link = r.string(item, "link", where)
        if link not in link_names:
            raise r.fail(f"{where}.link", "a known link", link)
        contacts.append(
            Contact(r.string(item, "name", where), link, r.vector(item, "point", where))
        )
    _unique(r, [c.name for c in contacts], "contact")

    desc = Description(
        name=name,
        summary=r.string(model, "summary", "model", default=name),
        source=r.string(model, "source", "model", default="unspecified"),
        base=base,
        base_link=base_link,
        gravity=gravity,
        links=tuple(links),
        joints=tuple(joints),
        contacts=tuple(contacts),
        path=path,
    )
    relabel = _parse_relabel(r, data.get("relabel", {}), desc.coordinates)
    sensors = _parse_sensors(r, desc, data.get("sensors", {}))
    return dataclasses.replace(desc, relabel=relabel, sensors=sensors)


def _parse_sensors(r: _Reader, desc: Description, raw: Any) -> dict[str, tuple[str, ...]]:
    """The ``[sensors.NAME]`` tables: each a list of whole IMUs (``links``) and/or single
    ``channels``, checked against ``desc``'s links and angles."""
    if not isinstance(raw, dict):
        raise r.fail("sensors", "a table of named sensor sets [sensors.NAME]", raw)
    link_names = {link.name for link in desc.links}
    sensors = {}
    for set_name, item in raw.items():
        where = f"sensors.{set_name}"
        if not isinstance(item, dict):
            raise r.fail(where, "a table with links = [...] or channels = [...]", item)
        r.known_keys(item, "sensors", where)
        imus, extra = item.get("links", []), item.get("channels", [])
        if not isinstance(imus, list):
            raise r.fail(f"{where}.links", "a list of link names", imus)
        for k, n in enumerate(imus):
            if not isinstance(n, str) or n not in link_names:
                raise r.fail(f"{where}.links[{k}]", "a known link", n)
        if not isinstance(extra, list):
            raise r.fail(f"{where}.channels", 'a list of "LINK.ANGLE" names', extra)
        if not imus and not extra:
            raise r.fail(f"{where}.links", "a non-empty list of link names (or channels)", None)
        sensors[set_name] = _channels(r, desc, where, [*desc.imu_channels(imus), *extra])
    return sensors


def read_sensor_sets(desc: Description, path: str | Path) -> dict[str, tuple[str, ...]]:
    """The sensor sets of a TOML file holding only ``[sensors.NAME]`` tables (a run
    folder's ``sensor_sets.toml``), checked against ``desc``; a name the robot already
    uses is refused."""
    p = Path(path)
    data = _read_toml(p)
    r = _Reader(str(p))
    for key in data:
        if key != "sensors":
            raise r.fail(key, "only [sensors.NAME] tables (unknown table)")
    sets = _parse_sensors(r, desc, data.get("sensors", {}))
    for name in sets:
        if name in desc.sensors:
            raise r.fail(f"sensors.{name}", f"a name other than the robot's own sets "
                         f"({', '.join(desc.sensors)})")  # fmt: skip
    return sets


def _check_tree(r: _Reader, base_link: str, links: list[Link], joints: list[Joint]) -> None:
    """Every link but the base has exactly one parent joint; all reach the base; no cycles."""
    parent_of: dict[str, str] = {}
    for i, j in enumerate(joints):
        if j.child == base_link:
            raise r.fail(
                f"joint[{i}].child", f"a link other than the base link {base_link!r}", j.child
            )
        if j.child in parent_of:
            raise r.fail(f"joint[{i}].child", "a link with no other parent joint", j.child)
        parent_of[j.child] = j.parent
    defined = set()
    for i, j in enumerate(joints):  # file order must be topological, so q is well ordered
        if j.parent != base_link and j.parent not in defined:
            raise r.fail(
                f"joint[{i}].parent",
                "a link already attached to the tree by an earlier joint (joints in tree order)",
                j.parent,
            )
        defined.add(j.child)
    for i, link in enumerate(links):
        if link.name != base_link and link.name not in parent_of:
            raise r.fail(f"link[{i}]", f"a joint attaching {link.name!r} to the tree (none found)")


def _parse_relabel(r: _Reader, table: Any, coords: tuple[str, ...]) -> dict[str, tuple[float, str]]:
    if not isinstance(table, dict):
        raise r.fail("relabel", 'a table of coordinate = "[-]coordinate"', table)
    if not table:
        return {}
    out: dict[str, tuple[float, str]] = {}
    for key, value in table.items():
        if key not in coords:
            raise r.fail(f"relabel.{key}", f"a coordinate name ({', '.join(coords)})")
        if not isinstance(value, str):
            raise r.fail(f"relabel.{key}", 'a string "name" or "-name"', value)
        sign, src = (-1.0, value[1:]) if value.startswith("-") else (1.0, value)
        if src not in coords:
            raise r.fail(f"relabel.{key}", f"a coordinate name ({', '.join(coords)})", value)
        out[key] = (sign, src)
    missing = [c for c in coords if c not in out]
    if missing:
        raise r.fail("relabel", f"an entry for every coordinate; missing {missing}")
    sources = sorted(src for _, src in out.values())
    if sources != sorted(coords):
        raise r.fail("relabel", "a signed permutation (each coordinate used once)", sources)
    for name, (sign, src) in out.items():  # relabelling twice must give back the state
        back_sign, back = out[src]
        if back != name or sign * back_sign != 1.0:
            raise r.fail(
                f"relabel.{name}",
                f"an involution: relabel.{src} should be '{'-' if sign < 0 else ''}{name}'",
            )
    return out


def to_data(desc: Description) -> dict:
    """``desc`` as the TOML file's tables (plain lists, floats and strings): what
    :func:`parse` reads back to an identical description."""

    def vec(v: ArrayLike) -> list[float]:
        return [float(x) for x in np.asarray(v).ravel()]

    def joint(j: Joint) -> dict:
        item = {"name": j.name, "type": j.type, "parent": j.parent, "child": j.child,
                "origin": vec(j.origin), "axis": vec(j.axis), "actuated": j.actuated}  # fmt: skip
        return item | {k: float(getattr(j, k)) for k in ("lower", "upper", "effort")
                       if getattr(j, k) is not None}  # fmt: skip

    return {
        "model": {
            "name": desc.name,
            "summary": desc.summary,
            "source": desc.source,
            "base": desc.base,
            "base_link": desc.base_link,
            "gravity": float(desc.gravity),
        },
        "link": [
            {
                "name": k.name,
                "mass": float(k.mass),
                "com": vec(k.com),
                "inertia": [vec(row) for row in k.inertia],
            }
            for k in desc.links
        ],
        "joint": [joint(j) for j in desc.joints],
        "contact": [{"name": c.name, "link": c.link, "point": vec(c.point)} for c in desc.contacts],
        "relabel": {
            target: ("-" if sign < 0 else "") + source
            for target, (sign, source) in desc.relabel.items()
        },
        "sensors": {name: _sensor_data(desc, name) for name in desc.sensors},
    }


def _sensor_data(desc: Description, name: str) -> dict:
    """A sensor set's table: ``links`` where it is whole IMUs, else ``channels``."""
    links = desc.sensor_links(name)
    if desc.imu_channels(links) == desc.sensors[name]:
        return {"links": list(links)}
    return {"channels": list(desc.sensors[name])}


def _channels(r: _Reader, desc: Description, where: str, channels: Any) -> tuple[str, ...]:
    """``channels`` checked: each "LINK.ANGLE" of a known link and angle, none twice."""
    links = {link.name for link in desc.links}
    seen: set[str] = set()
    for k, c in enumerate(channels):
        link, _, angle = c.partition(".") if isinstance(c, str) else ("", "", "")
        if link not in links or angle not in desc.angles:
            expected = f'"LINK.ANGLE" of a known link and an angle of {", ".join(desc.angles)}'
            raise r.fail(f"{where}.channels[{k}]", expected, c)
        if c in seen:
            raise r.fail(f"{where}.channels[{k}]", "a channel not already in the set", c)
        seen.add(c)
    if not channels:
        raise r.fail(f"{where}.channels", "at least one channel", [])
    return tuple(channels)


def to_toml(desc: Description, header: str = "") -> str:
    """The TOML text of ``desc`` (``header`` lines become comments at the top)."""
    import tomli_w

    comments = "".join(f"# {line}\n" if line else "#\n" for line in header.splitlines())
    return comments + ("\n" if comments else "") + tomli_w.dumps(to_data(desc))


def _read_toml(p: Path) -> dict:
    try:
        with p.open("rb") as fh:
            return tomllib.load(fh)
    except FileNotFoundError:
        raise DescriptionError(f"{p}: no such file") from None
    except UnicodeDecodeError as exc:
        raise DescriptionError(f"{p}: not UTF-8 text (byte {exc.start})") from None
    except tomllib.TOMLDecodeError as exc:
        raise DescriptionError(f"{p}: not valid TOML ({exc})") from None
    except OSError as exc:
        raise DescriptionError(f"{p}: cannot read ({exc.strerror or exc})") from None


def load_file(path: str | Path) -> Description:
    """Read and validate a TOML description file."""
    p = Path(path)
    return parse(_read_toml(p), str(p))
