"""The report's figures (matplotlib, headless), each written as PNG and SVG.

* ``estimation_errors`` — paper Fig. 1: the velocity components of e = x − x̂ over the first
  steps of the walk;
* ``phase_portraits`` — paper Fig. 2: torso yaw, roll, pitch and the stance hip's roll
  (frontal hip) over every step, the nominal orbit in black;
* ``eigenvalues`` — eig A11 and eig A22 at (ξ0, η0) and after the design, with the unit
  circle;
* ``design_history`` — the true spectral radius per design iteration, both designs, with the
  targets and the paper's final values;
* ``gait`` — the exact orbit: joint angles against θ, torques against time, the stance
  foot's normal force and friction ratio.

Every function takes arrays already computed on the verified artifacts and returns a
:class:`matplotlib.figure.Figure`; :func:`save` writes it (atomically) as ``NAME.png`` and
``NAME.svg``.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import matplotlib

matplotlib.use("Agg")  # headless: no display on CI machines

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402

from ..storage import atomic_write  # noqa: E402

if TYPE_CHECKING:
    from ..gait.orbit import OrbitProfile

#: The paper's design results (ACC 2017 §VI-B, §VI-C): ρ initial, final, iterations.
PAPER = {"controller": (4.0307, 0.7621, 4), "observer": (26.8856, 0.0053, 19)}
TARGET = {"controller": 0.76, "observer": 0.0053}


def save(fig: Figure, folder: Path, name: str) -> list[Path]:
    """Write ``folder/name.png`` (150 dpi) and ``folder/name.svg``; close the figure."""
    paths = []
    for ext in ("png", "svg"):
        path = folder / f"{name}.{ext}"

        def write(tmp: str, ext: str = ext) -> None:
            fig.savefig(tmp, format=ext, dpi=150)

        atomic_write(path, write)
        paths.append(path)
    plt.close(fig)
    return paths


def _label(name: str) -> str:
    return name.replace("_", " ")


def estimation_errors(
    t: np.ndarray, x: np.ndarray, x_hat: np.ndarray, coordinates: tuple[str, ...]
) -> Figure:
    """Paper Fig. 1: e_q̇ = q̇ − q̂̇ per coordinate against time."""
    nq = len(coordinates)
    e = x[:, nq:] - x_hat[:, nq:]
    cols = 3
    rows = -(-nq // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(10, 2.2 * rows), sharex=True, squeeze=False)
    for k, ax in enumerate(axes.flat):
        if k >= nq:
            ax.axis("off")
            continue
        ax.plot(t, e[:, k], lw=1.0, color="C0")
        ax.axhline(0.0, color="0.6", lw=0.5)
        ax.set_title(f"d/dt {_label(coordinates[k])}", fontsize=9)
        ax.tick_params(labelsize=8)
    for ax in axes[-1]:
        ax.set_xlabel("t (s)", fontsize=9)
    fig.suptitle("Velocity estimation errors (rad/s), first steps of the walk")
    fig.tight_layout()
    return fig


def phase_portraits(
    path_x: np.ndarray,
    path_step: np.ndarray,
    orbit_x: np.ndarray,
    coordinates: tuple[str, ...],
    names: tuple[str, ...],
) -> Figure:
    """Paper Fig. 2: (q_i, q̇_i) over every step, coloured from the first step to the last."""
    nq = len(coordinates)
    fig, axes = plt.subplots(
        1, len(names), figsize=(3.4 * len(names), 3.4), squeeze=False, layout="constrained"
    )
    steps = int(path_step.max()) + 1 if path_step.size else 1
    cmap = plt.get_cmap("viridis")
    for ax, name in zip(axes[0], names, strict=True):
        i = coordinates.index(name)
        for k in range(steps):
            sel = path_step == k
            ax.plot(path_x[sel, i], path_x[sel, nq + i], lw=0.6, color=cmap(k / max(steps - 1, 1)))
        ax.plot(orbit_x[:, i], orbit_x[:, nq + i], color="k", lw=1.2, ls="--", label="orbit")
        ax.set_xlabel(f"{_label(name)} (rad)", fontsize=9)
        ax.set_ylabel("rate (rad/s)", fontsize=9)
        ax.tick_params(labelsize=8)
    axes[0][0].legend(fontsize=8, loc="best")
    sm = plt.cm.ScalarMappable(cmap=cmap, norm=plt.Normalize(1, steps))
    fig.colorbar(sm, ax=axes[0].tolist(), label="step", shrink=0.8)
    fig.suptitle(f"Phase portraits over {steps} steps")
    return fig


def eigenvalues(blocks: dict[str, tuple[np.ndarray, np.ndarray | None]]) -> Figure:
    """eig of each block before (ξ0, η0) and after the design, against the unit circle."""
    fig, axes = plt.subplots(1, len(blocks), figsize=(5 * len(blocks), 4.6), squeeze=False)
    circle = np.exp(1j * np.linspace(0, 2 * np.pi, 400))
    for ax, (name, (before, after)) in zip(axes[0], blocks.items(), strict=True):
        ax.plot(circle.real, circle.imag, color="0.5", lw=0.8)
        lb = np.linalg.eigvals(before)
        ax.plot(lb.real, lb.imag, "x", color="C3", label=f"initial, ρ = {np.abs(lb).max():.4g}")
        everything = [lb]
        if after is not None:
            la = np.linalg.eigvals(after)
            ax.plot(la.real, la.imag, "o", mfc="none", color="C0",
                    label=f"designed, ρ = {np.abs(la).max():.4g}")  # fmt: skip
            everything.append(la)
        reach = max(1.1, 1.1 * max(np.abs(np.concatenate(everything)).max(), 1.0))
        ax.set_xlim(-reach, reach)
        ax.set_ylim(-reach, reach)
        ax.set_aspect("equal")
        ax.set_title(f"eig {name}")
        ax.set_xlabel("Re")
        ax.set_ylabel("Im")
        ax.legend(fontsize=8, loc="lower left")
        if reach > 3:  # a zoom on the unit disc, where the designed eigenvalues are
            inset = ax.inset_axes([0.6, 0.6, 0.38, 0.38])
            inset.plot(circle.real, circle.imag, color="0.5", lw=0.8)
            for values, style in zip(everything, ("x", "o"), strict=False):
                inset.plot(values.real, values.imag, style, ms=3, mfc="none",
                           color="C3" if style == "x" else "C0")  # fmt: skip
            inset.set_xlim(-1.2, 1.2)
            inset.set_ylim(-1.2, 1.2)
            inset.set_aspect("equal")
            inset.tick_params(labelsize=6)
    fig.tight_layout()
    return fig


def design_history(parts: dict[str, dict]) -> Figure:
    """The true ρ after each iteration (line), rejected trials (×), targets (dashed) and the
    paper's final values (★ at its iteration count)."""
    fig, axes = plt.subplots(1, len(parts), figsize=(5.5 * len(parts), 4), squeeze=False)
    for ax, (name, record) in zip(axes[0], parts.items(), strict=True):
        its = record["iterations"]
        rho = [record["rho_initial"]] + [it["rho"] for it in its]
        ax.semilogy(range(len(rho)), rho, "o-", color="C0", label=f"{record['method']} (ours)")
        rejected = [(i + 1, it["rho_trial"]) for i, it in enumerate(its)
                    if not it["accepted"] and np.isfinite(it["rho_trial"])]  # fmt: skip
        if rejected:
            ax.semilogy(*zip(*rejected, strict=True), "x", color="C3", label="rejected trial")
        if name in TARGET:
            ax.axhline(TARGET[name], color="C2", ls="--", lw=1, label=f"target {TARGET[name]}")
        if name in PAPER:
            r0, r1, n = PAPER[name]
            ax.semilogy([0, n], [r0, r1], "*--", color="C1", ms=10, lw=0.8, label="seed")
        ax.axhline(1.0, color="0.5", lw=0.6)
        ax.set_xlabel("iteration")
        ax.set_ylabel("ρ")
        ax.set_title(f"{name}: ρ(A{'11' if name == 'controller' else '22'}) per iteration")
        ax.legend(fontsize=8)
    fig.tight_layout()
    return fig


def gait(
    profile: OrbitProfile,
    coordinates: tuple[str, ...],
    actuated: tuple[str, ...],
    mu: float,
) -> Figure:
    """The exact orbit (an :class:`~hybridstab.gait.orbit.OrbitProfile`)."""
    fig, axes = plt.subplots(1, 3, figsize=(15, 4))
    for i, name in enumerate(coordinates):
        axes[0].plot(profile.theta, profile.x[:, i], lw=1, label=_label(name))
    axes[0].set_xlabel("θ (rad)")
    axes[0].set_ylabel("angle (rad)")
    axes[0].set_title("Coordinates along the orbit")
    axes[0].legend(fontsize=7, ncol=2)
    for j, name in enumerate(actuated):
        axes[1].plot(profile.t, profile.u[:, j], lw=1, label=_label(name))
    axes[1].set_xlabel("t (s)")
    axes[1].set_ylabel("torque (N·m)")
    axes[1].set_title("Joint torques u*(t)")
    axes[1].legend(fontsize=7)
    axes[2].plot(profile.t, profile.friction_ratio, color="C0", label="friction ratio")
    axes[2].plot(profile.t, profile.normal_per_weight, color="C1", label="normal force / weight")
    axes[2].axhline(mu, color="C3", ls="--", lw=1, label=f"μ = {mu}")
    axes[2].set_xlabel("t (s)")
    axes[2].set_title("Stance-foot contact")
    axes[2].legend(fontsize=7)
    fig.tight_layout()
    return fig
