"""URDF import: a biped's kinematic tree as hybridstab's pinned-stance, point-foot model.

:func:`import_urdf` reads a URDF with yourdfpy (no meshes) and builds a
:class:`~.description.Description`:

* **Base.** The URDF's root link is the base link (floating base: x, y, z, yaw, roll,
  pitch; ``base="planar"``: x, z, pitch). A root chain of massless links that realizes
  exactly those base coordinates, as ``model export-urdf`` writes it, or a ``floating``
  root joint, is recognised and removed.
* **Legs.** The stance and swing feet are links (or frames: fixed child links such as
  ``l_sole``) with an optional offset in their frame. The moving joints on the two paths
  from the base to the feet are the model's joints, all actuated; every other joint
  (arms, head, toes) is frozen at its zero angle and its links merged into their parent
  body, as are links on ``fixed`` joints (masses, centres of mass and inertias combined
  exactly). Each leg joint is named by its role, found from its axis in the base frame and
  its place along the leg: ``hip_yaw``, ``hip_roll``, ``hip_pitch``, ``knee`` (the second
  pitch joint), ``ankle_pitch``, ``ankle_roll``, prefixed ``stance_`` or ``swing_``, which
  is what the gait layer expects; :attr:`Imported.renamed` keeps the URDF names.
* **Frames.** The description's link frames are parallel to the base frame at q = 0 (its
  format's convention), so every joint origin, axis, centre of mass, inertia and contact
  point is rotated by the link's orientation at q = 0; the dynamics are unchanged.
* **Impact relabelling.** The legs swap roles, mirrored about the base's x–z plane for a
  floating base: torso yaw and roll change sign, and a leg joint maps to its counterpart
  with the sign that the reflection gives its axis. The legs must be mirror images
  (joint origins and axes, masses, centres of mass and inertias, to ``symmetry_tol``
  relative) and the base link must be symmetric: a one-step model with relabelling is
  only the robot if they are; otherwise the import is refused, naming the element.
* **Limits.** URDF position and effort limits of the leg joints are carried over (the
  gait uses them as bounds); limits of magnitude ≥ 100 rad or effort ≥ 1e6 are
  placeholders meaning none (``model export-urdf`` writes them for unlimited joints).
* **Sensors.** One IMU set (world-frame yaw, roll and pitch; pitch only when planar) of the
  base link and, in pairs, the legs' massive bodies, or of the links given.

Refused with one line naming the element: unreadable XML, mimic joints, closed loops (a
link with two parents), joint types other than revolute, continuous, prismatic, fixed, an
unknown foot link, feet whose paths share a joint, a moving leaf body without mass,
unpairable or asymmetric legs.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING
from xml.etree import ElementTree

import numpy as np
from numpy.typing import ArrayLike

from .description import BASES, Description, DescriptionError, parse

if TYPE_CHECKING:  # imported lazily at run time (the URDF importer is optional)
    import yourdfpy

#: Limits at or beyond these magnitudes are placeholders for "none".
NO_POSITION_LIMIT = 100.0
NO_EFFORT_LIMIT = 1e6
MIRROR = np.diag([1.0, -1.0, 1.0])  # reflection about the base's x–z (sagittal) plane
_ROLES = {  # per axis kind, the roles of the 1st, 2nd, ... such joint along a leg
    "pitch": ("hip_pitch", "knee", "ankle_pitch"),
    "roll": ("hip_roll", "ankle_roll"),
    "yaw": ("hip_yaw", "ankle_yaw"),
    "slide": ("slide",),
}


@dataclass(frozen=True)
class Imported:
    """An imported robot: its description, the URDF name of each joint, the sign relating
    each coordinate to the URDF joint's (q = sign · q_URDF: axes point along +x, +y or +z)
    and the URDF joints that were frozen (not on a leg)."""

    description: Description
    renamed: dict[str, str] = field(default_factory=dict)
    signs: dict[str, float] = field(default_factory=dict)
    frozen: tuple[str, ...] = ()


@dataclass
class _Body:
    """Links rigidly attached to one moving joint's child (or the base), in that link's
    URDF frame: mass, centre of mass, inertia about it, and each member's pose."""

    link: str
    mass: float = 0.0
    com: np.ndarray = field(default_factory=lambda: np.zeros(3))
    inertia: np.ndarray = field(default_factory=lambda: np.zeros((3, 3)))
    poses: dict[str, np.ndarray] = field(default_factory=dict)

    def add(self, mass: float, com: np.ndarray, inertia: np.ndarray) -> None:
        if mass <= 0:
            return
        total = self.mass + mass
        c = (self.mass * self.com + mass * com) / total
        moved = np.zeros((3, 3))
        for m, p, inertia_p in ((self.mass, self.com, self.inertia), (mass, com, inertia)):
            d = p - c
            moved = moved + inertia_p + m * (d @ d * np.eye(3) - np.outer(d, d))
        self.mass, self.com, self.inertia = total, c, moved


def _fail(path: Path, where: str, message: str) -> DescriptionError:
    return DescriptionError(f"{path}: {where}: {message}")


def _parse_foot(spec: str) -> tuple[str, np.ndarray]:
    name, _, offset = spec.partition(":")
    if not offset:
        return name, np.zeros(3)
    try:
        values = np.array([float(v) for v in offset.split(",")])
    except ValueError:
        values = np.array([])
    if values.shape != (3,) or not np.all(np.isfinite(values)):
        raise ValueError(f"foot {spec!r}: expected FRAME or FRAME:x,y,z with 3 finite numbers")
    return name, values


def _load(path: Path) -> yourdfpy.Robot:
    import yourdfpy

    if not path.is_file():
        raise DescriptionError(f"{path}: no such file")
    try:  # strictly first: yourdfpy's recovering parser would accept broken XML
        ElementTree.parse(path)
    except ElementTree.ParseError as exc:
        raise DescriptionError(f"{path}: not well-formed XML ({exc})") from None
    except OSError as exc:
        raise DescriptionError(f"{path}: cannot read ({exc.strerror or exc})") from None
    try:
        urdf = yourdfpy.URDF.load(
            str(path), load_meshes=False, load_collision_meshes=False,
            build_scene_graph=False, build_collision_scene_graph=False,
        )  # fmt: skip
    except Exception as exc:  # lxml and yourdfpy raise many kinds; the reason is the message
        reason = " ".join(str(exc).split()) or type(exc).__name__
        raise DescriptionError(f"{path}: not a readable URDF ({reason})") from None
    return urdf.robot


def _axis_kind(axis: np.ndarray, joint_type: str) -> str:
    if joint_type == "prismatic":
        return "slide"
    return ("roll", "pitch", "yaw")[int(np.argmax(np.abs(axis)))]


def import_urdf(
    path: str | Path,
    *,
    stance_foot: str | None = None,
    swing_foot: str | None = None,
    imu: tuple[str, ...] | None = None,
    base: str | None = None,
    name: str | None = None,
    symmetry_tol: float = 1e-6,
    mirror: dict[str, str] | None = None,
) -> Imported:
    """The robot of the URDF at ``path`` (see the module docstring). ``stance_foot`` and
    ``swing_foot`` are ``FRAME`` or ``FRAME:x,y,z`` (an offset in that link's frame; both
    None: the two lowest leaves of the tree at q = 0, the left one (y > 0) in stance);
    ``imu`` names the links of the sensor set; ``base`` is ``"floating"`` or ``"planar"``
    (default: what a recognised base chain says, else floating); ``mirror`` replaces the
    inferred impact relabelling by a table ``{coordinate: "[-]coordinate"}`` in the
    imported coordinates' names (checked as a description's ``[relabel]``). Raises
    :class:`DescriptionError` naming the element at fault."""
    path = Path(path)
    robot = _load(path)
    links = {link.name: link for link in robot.links}
    parent_joint: dict[str, object] = {}
    children: dict[str, list] = {n: [] for n in links}
    for joint in robot.joints:
        where = f"joint {joint.name!r}"
        for end in (joint.parent, joint.child):
            if end not in links:
                raise _fail(path, where, f"links to an unknown link {end!r}")
        if joint.child in parent_joint:
            raise _fail(path, where, f"closes a loop: link {joint.child!r} has two parents")
        if joint.mimic is not None:
            raise _fail(path, where, "mimic joints are not supported (no closed chains)")
        if joint.type not in ("revolute", "continuous", "prismatic", "fixed", "floating"):
            raise _fail(path, where, f"type {joint.type!r} is not supported")
        parent_joint[joint.child] = joint
        children[joint.parent].append(joint)
    roots = [n for n in links if n not in parent_joint]
    if len(roots) != 1:
        raise _fail(path, "robot", f"expected one root link, got {len(roots)}: {roots}")
    base_link, chain_base = _strip_base(roots[0], links, children)
    base = base or chain_base or "floating"
    if base not in BASES:
        raise _fail(path, "base", f"expected one of {sorted(BASES)}, got {base!r}")
    for joint in robot.joints:
        if joint.type == "floating" and joint.parent != roots[0]:
            raise _fail(path, f"joint {joint.name!r}", "a floating joint inside the tree")

    # Link poses relative to the base link at q = 0.
    pose: dict[str, np.ndarray] = {base_link: np.eye(4)}
    order = [base_link]
    for current in order:
        for joint in children[current]:
            pose[joint.child] = pose[current] @ np.asarray(joint.origin, float)
            order.append(joint.child)

    if stance_foot is None and swing_foot is None:
        stance_foot, swing_foot = _lowest_leaves(path, base_link, children, pose)
    elif stance_foot is None or swing_foot is None:
        raise _fail(path, "feet", "give both the stance and the swing foot, or neither")
    feet = {}
    for role, spec in (("stance_foot", stance_foot), ("swing_foot", swing_foot)):
        try:
            frame, offset = _parse_foot(spec)
        except ValueError as exc:
            raise _fail(path, role, str(exc)) from None
        if frame not in pose:
            raise _fail(path, role, f"no link or frame {frame!r} below the base {base_link!r}")
        feet[role] = (frame, offset)
    legs = {role: _path_to(feet[role][0], base_link, parent_joint) for role in feet}
    shared = {j.name for j in legs["stance_foot"]} & {j.name for j in legs["swing_foot"]}
    if shared:
        raise _fail(path, "feet", f"the two feet share the joints {sorted(shared)}")
    kept = {j.name for leg in legs.values() for j in leg if j.type != "fixed"}
    frozen = tuple(
        j.name for j in robot.joints
        if j.type not in ("fixed", "floating") and j.name not in kept and j.parent in pose
    )  # fmt: skip

    bodies = _bodies(base_link, children, kept, links, pose)
    body_of = {member: key for key, b in bodies.items() for member in b.poses}
    R = {b: pose[b][:3, :3] for b in bodies}  # body orientation at q = 0 (base frame)

    data_links, data_joints, renamed, signs = [], [], {}, {}
    data_links.append(_link_data(bodies[base_link], R[base_link]))
    roles: dict[str, dict[str, object]] = {}
    for role, prefix in (("stance_foot", "stance"), ("swing_foot", "swing")):
        count: dict[str, int] = {}
        roles[prefix] = {}
        for joint in (j for j in legs[role] if j.type != "fixed"):
            parent_body = body_of[joint.parent]
            T = bodies[parent_body].poses[joint.parent] @ np.asarray(joint.origin, float)
            R_child = R[joint.child]
            axis = R_child @ np.asarray(joint.axis, float)
            axis = axis / np.linalg.norm(axis)
            # Axes along +x, +y, +z: positive pitch then swings a foot backwards and bends a
            # knee as the gait layer's bounds and phase variable expect.
            sign = -1.0 if axis[int(np.argmax(np.abs(axis)))] < 0 else 1.0
            axis = sign * axis
            kind = _axis_kind(axis, "prismatic" if joint.type == "prismatic" else "revolute")
            k = count.get(kind, 0)
            count[kind] = k + 1
            options = _ROLES[kind]
            label = options[k] if k < len(options) else f"{options[-1]}{k + 1}"
            new = f"{prefix}_{label}"
            renamed[new], signs[new] = joint.name, sign
            item = {
                "name": new,
                "type": "prismatic" if joint.type == "prismatic" else "revolute",
                "parent": parent_body,
                "child": joint.child,
                "origin": (R[parent_body] @ T[:3, 3]).tolist(),
                "axis": axis.tolist(),
                "actuated": True,
            }
            item |= _limits(joint, sign)
            data_joints.append(item)
            body = bodies[joint.child]
            if body.mass <= 0 and not any(
                j.parent in body.poses for j in legs[role] if j.name in kept
            ):
                raise _fail(path, f"link {joint.child!r}", "a moving leaf without mass")
            data_links.append(_link_data(body, R_child))
            roles[prefix][label] = (item, joint, body, data_links[-1])
    _check_pairs(path, roles, base)
    contacts = []
    for role, (frame, offset) in feet.items():
        b = body_of[frame]
        point = bodies[b].poses[frame] @ np.append(offset, 1.0)
        contacts.append({"name": role, "link": b, "point": (R[b] @ point[:3]).tolist()})
    relabel = _relabel(roles, base) if mirror is None else dict(mirror)
    M = MIRROR if base == "floating" else np.eye(3)
    stance_point, swing_point = (np.array(c["point"]) for c in contacts)
    if not _close(M @ stance_point, swing_point, symmetry_tol):
        raise _fail(
            path,
            "feet",
            f"the contact points {stance_point.round(6).tolist()} and "
            f"{swing_point.round(6).tolist()} (in their links) are not mirror images",
        )
    if base == "floating":
        _check_base_symmetry(path, bodies[base_link], base_link, symmetry_tol)
    _check_mirror(path, roles, base, symmetry_tol, relabel)
    sensor_links = list(imu) if imu else _default_imus(base_link, roles)
    for link in sensor_links:
        if link not in bodies:
            hint = f" (merged into {body_of[link]!r})" if link in body_of else ""
            raise _fail(path, "imu", f"{link!r} is not a moving body of the model{hint}")
    per_link = 1 if base == "planar" else 3
    model_name = name or robot.name or path.stem
    data = {
        "model": {
            "name": model_name,
            "summary": f"imported from {path.name}: {len(data_joints)} leg joints, "
            f"{sum(b.mass for b in bodies.values()):.4g} kg",
            "source": f"URDF {path.name}",
            "base": base,
            "base_link": base_link,
        },  # fmt: skip
        "link": data_links,
        "joint": data_joints,
        "contact": contacts,
        "relabel": relabel,
        "sensors": {f"imu{per_link * len(sensor_links)}": {"links": sensor_links}},
    }
    description = parse(data, f"{path} (imported)")
    return Imported(description, renamed, signs, frozen)


def _strip_base(root: str, links: dict, children: dict) -> tuple[str, str | None]:
    """The base link below a recognised virtual base chain at the root, and that chain's
    base kind (None when there is no such chain)."""
    kids = children[root]
    if len(kids) == 1 and kids[0].type == "floating":
        return kids[0].child, "floating"
    for kind, pattern in BASES.items():
        current, ok = root, True
        for _, jtype, axis in pattern:
            out = children[current]
            inertial = links[current].inertial
            if (len(out) != 1 or (inertial is not None and inertial.mass > 0)
                    or out[0].type not in ("prismatic", "revolute", "continuous")
                    or (out[0].type == "prismatic") != (jtype == "prismatic")
                    or not np.allclose(np.asarray(out[0].origin, float), np.eye(4))
                    or not np.allclose(out[0].axis, axis)):  # fmt: skip
                ok = False
                break
            current = out[0].child
        if ok:
            return current, kind
    return root, None


def _lowest_leaves(path: Path, base_link: str, children: dict, pose: dict) -> tuple[str, str]:
    leaves = sorted((pose[n][2, 3], n) for n in pose if not children[n] and n != base_link)
    if len(leaves) < 2:
        raise _fail(path, "feet", "fewer than two leaf links to stand on")
    (z0, a), (z1, b) = leaves[:2]
    # Stance and swing by name where the names tell (``stance_foot_point`` of an export,
    # ``l_sole``), else the left foot (y > 0) in stance.
    ya, yb = _side(a), _side(b)
    if ya * yb >= 0:
        ya, yb = pose[a][1, 3], pose[b][1, 3]
    tied = len(leaves) > 2 and leaves[2][0] - z1 < 1e-9
    if tied or ya * yb >= 0 or abs(z0 - z1) > 1e-6 * max(1.0, abs(z0)):
        lowest = [n for _, n in leaves[:3]]
        raise _fail(
            path,
            "feet",
            f"cannot tell the feet from the leaves {lowest}"
            "; name them (hybridstab model import --stance-foot FRAME --swing-foot FRAME)",
        )
    return (a, b) if ya > 0 else (b, a)


_STANCE = re.compile(r"(^|_)stance(_|$)", re.IGNORECASE)
_SWING = re.compile(r"(^|_)swing(_|$)", re.IGNORECASE)
_LEFT = re.compile(r"(^|_)(l|left)(_|$)|^left|^L[A-Z]", re.IGNORECASE)
_RIGHT = re.compile(r"(^|_)(r|right)(_|$)|^right|^R[A-Z]", re.IGNORECASE)


def _side(name: str) -> float:
    """+1 for a stance (else left) name, −1 for a swing (else right) one, 0 when unknown."""
    for first, second in ((_STANCE, _SWING), (_LEFT, _RIGHT)):
        a, b = bool(first.search(name)), bool(second.search(name))
        if a != b:
            return 1.0 if a else -1.0
    return 0.0


def _path_to(link: str, base_link: str, parent_joint: dict) -> list:
    path = []
    while link != base_link:
        joint = parent_joint[link]
        path.append(joint)
        link = joint.parent
    return path[::-1]


def _bodies(base_link: str, children: dict, kept: set, links: dict, pose: dict) -> dict:
    """One :class:`_Body` per kept joint's child and the base, with every other link of
    the tree merged into the body it is rigidly attached to (frozen joints at zero)."""
    bodies: dict[str, _Body] = {}

    def visit(link: str, body: _Body, T: np.ndarray) -> None:
        body.poses[link] = T
        inertial = links[link].inertial
        if inertial is not None and inertial.mass > 0:
            frame = T @ np.asarray(inertial.origin, float)
            inertia = np.asarray(inertial.inertia, float)
            rot = frame[:3, :3]
            body.add(float(inertial.mass), frame[:3, 3], rot @ inertia @ rot.T)
        for joint in children[link]:
            if joint.name in kept:
                child = _Body(joint.child)
                bodies[joint.child] = child
                visit(joint.child, child, np.eye(4))
            else:
                visit(joint.child, body, T @ np.asarray(joint.origin, float))

    bodies[base_link] = _Body(base_link)
    visit(base_link, bodies[base_link], np.eye(4))
    return bodies


def _link_data(body: _Body, R: np.ndarray) -> dict:
    inertia = R @ body.inertia @ R.T
    inertia = 0.5 * (inertia + inertia.T)
    return {"name": body.link, "mass": body.mass, "com": (R @ body.com).tolist(),
            "inertia": inertia.tolist()}  # fmt: skip


def _limits(joint: yourdfpy.Joint, sign: float) -> dict:
    limit = joint.limit
    if limit is None:
        return {}
    out = {}
    if joint.type != "continuous":
        ends = (limit.lower, limit.upper) if sign > 0 else (limit.upper, limit.lower)
        for key, value in zip(("lower", "upper"), ends, strict=True):
            if value is not None and abs(value) < NO_POSITION_LIMIT:
                out[key] = float(sign * value)
        if "lower" in out and "upper" in out and not out["lower"] < out["upper"]:
            out = {}  # a degenerate range says nothing
    if limit.effort is not None and 0 < limit.effort < NO_EFFORT_LIMIT:
        out["effort"] = float(limit.effort)
    return out


def _check_pairs(path: Path, roles: dict, base: str) -> None:
    stance, swing = set(roles["stance"]), set(roles["swing"])
    if stance != swing:
        lone = [roles["stance"][r][1].name for r in sorted(stance - swing)]
        lone += [roles["swing"][r][1].name for r in sorted(swing - stance)]
        raise _fail(path, "mirror", f"cannot pair the leg joints {lone} with the other leg's")
    required = {"hip_pitch", "knee"} | ({"hip_roll"} if base == "floating" else set())
    missing = sorted(required - stance)
    if missing:
        raise _fail(path, "legs", f"each leg needs the joints {sorted(required)}; no {missing} "
                    f"(joints found: {sorted(stance)})")  # fmt: skip
    if base == "planar":
        off = [roles[leg][r][1].name for leg in roles for r in roles[leg]
               if roles[leg][r][0]["type"] != "revolute"
               or abs(roles[leg][r][0]["axis"][1]) < 1 - 1e-9]  # fmt: skip
        if off:
            raise _fail(path, "legs", f"a planar model's joints turn about y; not {off}")


def _relabel(roles: dict, base: str) -> dict[str, str]:
    out = {"torso_pitch": "torso_pitch"}
    if base == "floating":
        out = {"torso_yaw": "-torso_yaw", "torso_roll": "-torso_roll", **out}
    for label in roles["stance"]:
        a = np.array(roles["stance"][label][0]["axis"])
        b = np.array(roles["swing"][label][0]["axis"])
        kind = roles["stance"][label][0]["type"]
        if base == "planar":
            sign = 1.0 if np.dot(a, b) > 0 else -1.0
        else:  # a mirrored rotation about a is one about −M a; a translation along M a
            image = MIRROR @ a * (-1.0 if kind == "revolute" else 1.0)
            sign = 1.0 if np.dot(image, b) > 0 else -1.0
        minus = "-" if sign < 0 else ""
        out[f"stance_{label}"] = f"{minus}swing_{label}"
        out[f"swing_{label}"] = f"{minus}stance_{label}"
    return out


def _close(a: ArrayLike, b: ArrayLike, tol: float) -> bool:
    a, b = np.asarray(a, float), np.asarray(b, float)
    return bool(np.all(np.abs(a - b) <= tol * max(1.0, np.abs(a).max(), np.abs(b).max())))


def _check_mirror(path: Path, roles: dict, base: str, tol: float, relabel: dict) -> None:
    M = MIRROR if base == "floating" else np.eye(3)
    for label in roles["stance"]:
        (js, us, _, ls), (jw, uw, _, lw) = roles["stance"][label], roles["swing"][label]
        where = f"legs ({us.name!r} and {uw.name!r})"
        if not _close(M @ np.array(js["origin"]), jw["origin"], tol):
            raise _fail(path, where, "joint origins are not mirror images")
        image, b = M @ np.array(js["axis"]), np.array(jw["axis"])
        if not (_close(image, b, tol) or _close(image, -b, tol)):
            raise _fail(path, where, f"joint axes {np.round(js['axis'], 6).tolist()} and "
                        f"{np.round(b, 6).tolist()} are not mirror images")  # fmt: skip
        sign = -1.0 if str(relabel.get(js["name"], "")).startswith("-") else 1.0
        lower, upper = jw.get("lower"), jw.get("upper")
        mirrored = (
            (lower, upper)
            if sign > 0
            else (None if upper is None else -upper, None if lower is None else -lower)
        )
        if (js.get("lower"), js.get("upper")) != mirrored or not (
            js.get("effort") == jw.get("effort")
        ):
            raise _fail(path, where, "joint or effort limits differ between the legs (the "
                        "one-step model uses each leg's limits on every step)")  # fmt: skip
        if not _close(ls["mass"], lw["mass"], tol):
            raise _fail(path, where, f"moving masses {ls['mass']:g} and {lw['mass']:g} kg differ")
        Is, Iw = np.array(ls["inertia"]), np.array(lw["inertia"])
        if not (_close(M @ np.array(ls["com"]), lw["com"], tol)
                and _close(M @ Is @ M, Iw, tol)):  # fmt: skip
            raise _fail(path, where, "centres of mass or inertias are not mirror images")


def _check_base_symmetry(path: Path, body: _Body, name: str, tol: float) -> None:
    inertia = body.inertia
    if not (_close(body.com[1], 0.0, tol) and _close(MIRROR @ inertia @ MIRROR, inertia, tol)):
        raise _fail(path, f"link {name!r}",
                    "the base is not symmetric about its x–z plane (centre of mass y = "
                    f"{body.com[1]:.3g} m, inertia xy, yz = {inertia[0, 1]:.3g}, "
                    f"{inertia[1, 2]:.3g}); the impact's mirror relabelling needs it")  # fmt: skip


def _default_imus(base_link: str, roles: dict) -> list[str]:
    links = [base_link]
    for label in roles["stance"]:
        for prefix in ("stance", "swing"):
            body = roles[prefix][label][2]
            if body.mass > 0:
                links.append(body.link)
    return links
