"""URDF export of a description, with its base as explicit virtual joints.

The base chain (prismatic x, y, z, revolute yaw, roll, pitch; or x, z, pitch for planar
models) becomes massless virtual links rooted at a fixed ``world`` link, so any URDF
consumer (Pinocchio, Drake, RViz) sees exactly our extended coordinates q_e in our order.
Joint limits are the description's where it has them, else wide placeholders (±100 rad,
effort 1e6) that :mod:`.importer` reads as none. Each contact point is a massless frame
``<contact>_point`` on a fixed joint, so an importer finds the feet.
"""

from __future__ import annotations

from xml.sax.saxutils import quoteattr

import numpy as np

from .description import BASES, Description, Joint


def _vec(v: np.ndarray) -> str:
    return " ".join(repr(float(x)) for x in v)


def _joint(
    name: str,
    kind: str,
    parent: str,
    child: str,
    origin: np.ndarray,
    axis: np.ndarray,
    joint: Joint | None = None,
) -> list[str]:
    lower = -100.0 if joint is None or joint.lower is None else joint.lower
    upper = 100.0 if joint is None or joint.upper is None else joint.upper
    effort = 1e6 if joint is None or joint.effort is None else joint.effort
    return [
        f"  <joint name={quoteattr(name)} type={quoteattr(kind)}>",
        f"    <parent link={quoteattr(parent)}/>",
        f"    <child link={quoteattr(child)}/>",
        f'    <origin xyz="{_vec(origin)}" rpy="0 0 0"/>',
        f'    <axis xyz="{_vec(axis)}"/>',
        f'    <limit lower="{lower!r}" upper="{upper!r}" effort="{effort!r}" velocity="1e6"/>',
        "  </joint>",
    ]


def to_urdf(desc: Description) -> str:
    """The URDF text of ``desc``."""
    lines = [
        '<?xml version="1.0"?>',
        f"<robot name={quoteattr(desc.name)}>",
        '  <link name="world"/>',
    ]
    base = BASES[desc.base]
    parent = "world"
    for k, (name, kind, axis) in enumerate(base):
        child = desc.base_link if k == len(base) - 1 else f"{name}_link"
        if child != desc.base_link:
            lines.append(f"  <link name={quoteattr(child)}/>")
        lines += _joint(name, kind, parent, child, np.zeros(3), np.array(axis, float))
        parent = child
    for link in desc.links:
        lines.append(f"  <link name={quoteattr(link.name)}>")
        if link.mass > 0:
            inertia = link.inertia
            lines += [
                "    <inertial>",
                f'      <origin xyz="{_vec(link.com)}" rpy="0 0 0"/>',
                f'      <mass value="{float(link.mass)!r}"/>',
                "      <inertia "
                + " ".join(
                    f'i{a}{b}="{float(inertia[i, j])!r}"'
                    for a, b, i, j in (
                        ("x", "x", 0, 0),
                        ("x", "y", 0, 1),
                        ("x", "z", 0, 2),
                        ("y", "y", 1, 1),
                        ("y", "z", 1, 2),
                        ("z", "z", 2, 2),
                    )
                )
                + "/>",
                "    </inertial>",
            ]
        lines.append("  </link>")
    for j in desc.joints:
        lines += _joint(j.name, j.type, j.parent, j.child, j.origin, j.axis, j)
    for c in desc.contacts:  # contact points as massless frames on fixed joints
        frame = f"{c.name}_point"
        lines += [
            f"  <link name={quoteattr(frame)}/>",
            f'  <joint name={quoteattr(frame + "_fixed")} type="fixed">',
            f"    <parent link={quoteattr(c.link)}/>",
            f"    <child link={quoteattr(frame)}/>",
            f'    <origin xyz="{_vec(c.point)}" rpy="0 0 0"/>',
            "  </joint>",
        ]
    lines.append("</robot>")
    return "\n".join(lines) + "\n"
