"""Animation of a walk: the robot's stick figure in 3D, as a GIF (matplotlib + Pillow).

The walk's states are in stance-foot coordinates, step by step. The k-th step's stance foot
sits in the world at p_k, and for 3D walkers relabelling mirrors the frame about the
sagittal plane at every impact (``Robot.mirrored``), so a point r of step k is drawn at
p_k + M^k r with M = diag(1, −1, 1), and p_{k+1} = p_k + M^k r_swing(impact).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.artist import Artist  # noqa: E402
from matplotlib.backends.backend_agg import FigureCanvasAgg  # noqa: E402
from PIL import Image  # noqa: E402

from ..storage import atomic_write  # noqa: E402

if TYPE_CHECKING:  # the GIF renders in a process of its own, which needs no model
    from ..models.robot import Robot


def world_points(
    robot: Robot, path_t: np.ndarray, path_x: np.ndarray, path_step: np.ndarray, fps: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(frame times, points (frames, 3, P), step of each frame) at ``fps`` frames per
    second of walk time."""
    fn, _, names = robot.skeleton
    swing = names.index("swing_foot")
    nq = robot.nq
    mirror = np.diag([1.0, -1.0, 1.0]) if robot.mirrored else np.eye(3)
    steps = int(path_step.max()) + 1
    origins, frames = [np.zeros(3)], []
    for k in range(steps):
        last = path_x[path_step == k][-1, :nq]
        local = np.array(fn(last))  # 3 × P world vectors, planar models included
        origins.append(origins[-1] + np.linalg.matrix_power(mirror, k) @ local[:, swing])
    times = np.arange(path_t[0], path_t[-1], 1.0 / fps)
    steps_at = []
    for t in times:
        i = min(int(np.searchsorted(path_t, t)), len(path_t) - 1)
        k = int(path_step[i])
        local = np.array(fn(path_x[i, :nq]))
        frames.append(origins[k][:, None] + np.linalg.matrix_power(mirror, k) @ local)
        steps_at.append(k)
    return times, np.array(frames), np.array(steps_at)


@dataclass(frozen=True)
class WalkFrames:
    """What the GIF draws, as plain arrays (so another process can render it): the
    skeleton's segments (pairs of point indices) and point names, the frame times, the
    points (frames, 3, P) and each frame's step."""

    segments: list[tuple[int, int]]
    names: list[str]
    times: np.ndarray
    points: np.ndarray
    steps: np.ndarray


def walk_frames(
    robot: Robot, path_t: np.ndarray, path_x: np.ndarray, path_step: np.ndarray,
    fps: float = 20.0,
) -> WalkFrames:  # fmt: skip
    """The frames of a walk at ``fps`` frames per second of walk time."""
    _, segments, names = robot.skeleton
    times, pts, steps = world_points(robot, path_t, path_x, path_step, fps)
    return WalkFrames([(int(a), int(b)) for a, b in segments], list(names), times, pts, steps)


def walk_gif(
    robot: Robot,
    path_t: np.ndarray,
    path_x: np.ndarray,
    path_step: np.ndarray,
    out: Path,
    fps: float = 20.0,
    title: str = "",
) -> int:
    """Write the walk as a GIF to ``out`` (atomically); returns the number of frames."""
    return render_walk(walk_frames(robot, path_t, path_x, path_step, fps), out, fps, title)


def render_walk(frames: WalkFrames, out: Path, fps: float = 20.0, title: str = "") -> int:
    """Write :func:`walk_frames`' frames as a GIF to ``out`` (atomically); returns the
    number of frames."""
    segments, names, times, pts, steps = (
        frames.segments, frames.names, frames.times, frames.points, frames.steps
    )  # fmt: skip
    # Legs keep their colour across relabelling: "stance" names the other leg every step.
    side = [0 if "stance" in names[b] else 1 if "swing" in names[b] else -1 for _, b in segments]
    fig = plt.figure(figsize=(6, 4.5))
    ax = fig.add_subplot(projection="3d")
    lines = [ax.plot([], [], [], lw=3)[0] for _ in segments]
    height = float(np.ptp(pts[:, 2, :]) + 0.1)
    ax.set_box_aspect((1.6, 1.0, 1.4))
    label = ax.text2D(0.02, 0.95, "", transform=ax.transAxes)
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_zlabel("z (m)")
    ax.set_title(title)
    ax.view_init(elev=15, azim=-60)

    def draw(j: int) -> list[Artist]:
        P = pts[j]
        centre = P[0, 0]
        ax.set_xlim(centre - 0.8, centre + 0.8)
        ax.set_ylim(-0.5, 0.5)
        ax.set_zlim(0.0, height)
        for line, (a, b), leg in zip(lines, segments, side, strict=True):
            line.set_data_3d([P[0, a], P[0, b]], [P[1, a], P[1, b]], [P[2, a], P[2, b]])
            line.set_color("0.3" if leg < 0 else ("C0", "C1")[(leg + steps[j]) % 2])
        label.set_text(f"t = {times[j]:.2f} s")
        return [*lines, label]

    # Each frame is rendered once (matplotlib's PillowWriter renders it twice: its draw and
    # a savefig), then the frames are quantized and written by Pillow.
    fig.set_dpi(80)
    canvas = fig.canvas
    if not isinstance(canvas, FigureCanvasAgg):  # the frames are read from Agg's buffer
        raise RuntimeError(f"walk_gif: needs an Agg canvas, not {type(canvas).__name__}")
    images = []
    for j in range(len(times)):
        draw(j)
        canvas.draw()
        rgba = np.asarray(canvas.buffer_rgba())
        images.append(Image.fromarray(rgba[..., :3]).quantize(colors=64))
    plt.close(fig)
    atomic_write(
        out,
        lambda tmp: images[0].save(
            tmp, format="GIF", save_all=True, append_images=images[1:],
            duration=round(1000 / fps), loop=0,
        ),
    )  # fmt: skip
    return len(times)
