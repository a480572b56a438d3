"""Input saturation of the observer-based feedback against the observer's peaking.

An observer that converges within a fraction of a step starts from estimates far off the
orbit, and the torque Γ(x̂) computed from them may be many times what the gait needs: on
the humanoid's design, 48 of 200 velocity errors of the paper's norm make the stance foot
slip or lift at t = 0⁺, before any observer gain has acted. As with high-gain observers in
general (Esfandiari & Khalil, 1992), the remedy is to saturate the input outside the range
the closed loop uses near its orbit: there the saturation is the identity, so the orbit,
its Poincaré map's Jacobian (A11, A22, A21 = 0) and the design are those of the
unsaturated loop, and far from it the torque stays bounded while the estimate converges.

:class:`Saturation` holds per input a box [lo, hi] and a blend width: u itself on
[lo + width, hi − width], a C¹ quadratic blend to lo or hi over ``width`` either side of
each end (:func:`~hybridstab.hybrid.numeric.smooth_clip`; a C¹ right-hand side keeps the
solvers' steps regular where a hard clip makes DOP853 fail). :meth:`Saturation.from_orbit`
builds the box from the torques along the orbit: each input's range there widened by
r = ``margin`` × the orbit's largest |u| (no wider than the robot file's effort limit where
it has one), width r/2: u itself up to r/2 beyond the range, the box's edge from 3r/2 on.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..hybrid import numeric
from .constraints import ControlError, NominalOrbit

#: The default ``margin`` of :meth:`Saturation.from_orbit`: the box reaches this fraction
#: of the orbit's largest torque beyond each input's range along the orbit.
DEFAULT_MARGIN = 1.0
#: The default number of a walk's first steps the saturation acts in (None: every step):
#: the first, where the observer's peaking is; once the estimate is right the clip only
#: takes authority from the state feedback (the terrain family walks less often with a
#: clip in every step: docs/method.md, "Input saturation").
DEFAULT_SATURATED_STEPS: int | None = 1
#: Points of the orbit the torque range is taken from.
ORBIT_SAMPLES = 401


def clip(u: np.ndarray, lo: np.ndarray, hi: np.ndarray, width: np.ndarray):
    """(u_s, ∂u_s/∂u) of :func:`~hybridstab.hybrid.numeric.smooth_clip` in NumPy, element
    by element."""
    u = np.asarray(u, dtype=float)
    up, down = u - (hi - width), (lo + width) - u
    value, slope = u.copy(), np.ones_like(u)
    blend = (up > 0) & (up < 2 * width)
    value = np.where(blend, u - up**2 / (4 * width), value)
    slope = np.where(blend, 1 - up / (2 * width), slope)
    full = up >= 2 * width
    value, slope = np.where(full, hi, value), np.where(full, 0.0, slope)
    blend = (down > 0) & (down < 2 * width)
    value = np.where(blend, u + down**2 / (4 * width), value)
    slope = np.where(blend, 1 - down / (2 * width), slope)
    full = down >= 2 * width
    return np.where(full, lo, value), np.where(full, 0.0, slope)


@dataclass(frozen=True)
class Saturation:
    """The box the applied input is clipped to, per input (N·m or N): u itself on
    [lo + width, hi − width], lo or hi beyond ``width`` past those ends."""

    lo: np.ndarray
    hi: np.ndarray
    width: np.ndarray

    def __post_init__(self) -> None:
        arrays = [np.asarray(v, dtype=float).reshape(-1) for v in (self.lo, self.hi, self.width)]
        for name, value in zip(("lo", "hi", "width"), arrays, strict=True):
            if value.shape != arrays[0].shape:
                raise ControlError(
                    f"saturation: {name}: expected {arrays[0].size} numbers, got {value.size}"
                )
            if not np.all(np.isfinite(value)):
                raise ControlError(f"saturation: {name}: expected finite numbers, got {value}")
            object.__setattr__(self, name, value)
        lo, hi, width = arrays
        if not np.all(width > 0):
            raise ControlError(f"saturation: width: expected positive numbers, got {width}")
        if not np.all(hi - lo >= 2 * width):
            raise ControlError(
                "saturation: expected hi − lo ≥ 2 width for every input (a range where the "
                f"input is itself), got lo {lo}, hi {hi}, width {width}"
            )

    @classmethod
    def from_orbit(
        cls, nominal: NominalOrbit, H: np.ndarray, margin: float = DEFAULT_MARGIN
    ) -> Saturation:
        """The box around the torques Γ(x) along the orbit (module docstring): input j's
        range there ± r, r = ``margin`` × the orbit's largest |u|, width r/2, and no wider
        than the robot file's effort limit of its joint."""
        if not (np.isfinite(margin) and margin > 0):
            raise ControlError(f"saturation margin: expected a positive number, got {margin}")
        loop = numeric(nominal.closed_loop(H))
        _, X = nominal.samples(ORBIT_SAMPLES)
        U = np.array([loop.control(x) for x in X])
        low, high = U.min(axis=0), U.max(axis=0)
        reach = margin * float(np.abs(U).max())
        lo, hi = low - reach, high + reach
        robot = nominal.robot
        joints = [j for j in robot.desc.joints if j.actuated]
        for i, joint in enumerate(joints[: len(lo)]):
            if joint.effort is None:
                continue
            lo[i], hi[i] = max(lo[i], -joint.effort), min(hi[i], joint.effort)
        width = np.minimum(reach / 2, np.minimum(hi - high, low - lo))
        for i, joint in enumerate(joints[: len(lo)]):
            if not width[i] > 0:
                raise ControlError(
                    f"saturation: {robot.desc.name}: joint {joint.name}: the orbit needs "
                    f"{max(abs(low[i]), abs(high[i])):.4g} of its effort limit {joint.effort:g}, "
                    "which leaves no room for a saturation"
                )
        return cls(lo, hi, width)

    @property
    def bounds(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(lo, hi, width), as the compiled loops take them."""
        return self.lo, self.hi, self.width

    def __call__(self, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(u_s, ∂u_s/∂u as a vector: the diagonal)."""
        return clip(u, self.lo, self.hi, self.width)

    def to_json(self) -> dict:
        return {"lo": self.lo.tolist(), "hi": self.hi.tolist(), "width": self.width.tolist()}
