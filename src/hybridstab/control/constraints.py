"""The family of state feedbacks u = Γ(x, ξ) of paper §VI-B, on a gait's exact orbit.

Virtual constraints z(x, ξ) = H(ξ)(q − q_d(θ)) (paper eq. 31), θ = c·q, enforced by the
input–output linearizing feedback of paper eq. (6) with z̈ + k1 ż + k0 z = 0. Here q_d(θ) is
the exact orbit itself, for all nq coordinates (``gait.orbit_reference``), so the orbit is
invariant under every H (Assumption 3): on it q = q_d(θ), z = ż = 0 and the feedback
applies the nominal u*(t) whatever H.

Parameters: ξ = vec(H), stacking the columns of the m×nq matrix H (54 for the humanoid);
ξ0 is the actuated-coordinate selector, for which z = q_a − q_{a,d}(θ) is the gait's own
controller.

Limit: the invariance holds to the accuracy of q_d(θ) (its second θ-derivative);
:meth:`NominalOrbit.invariance_error` measures what is left.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from dataclasses import dataclass
from functools import cached_property

import numpy as np

from ..gait.files import Gait
from ..gait.orbit import (
    ExactOrbit,
    PiecewisePolynomial,
    actuated_selector,
    dense_orbit,
    orbit_reference,
)
from ..hybrid import (
    Breaks,
    HybridSystem,
    NumericSystem,
    PeriodicOrbit,
    PhaseConstraints,
    find_periodic_orbit,
    numeric,
    poincare_map,
)
from ..models.robot import Robot


class ControlError(ValueError):
    """A controller that cannot be built or used as asked (one line, says why)."""


def selector(robot: Robot) -> np.ndarray:
    """H0: the m×nq matrix with H0 q = the actuated coordinates (paper §VI-B's ξ0), the gait
    controller's own outputs."""
    return actuated_selector(robot)


def vec(H: np.ndarray) -> np.ndarray:
    """ξ = vec(H): the columns of H stacked (ξ[i + m j] = H[i, j])."""
    return np.asarray(H, dtype=float).reshape(-1, order="F")


def unvec(xi: np.ndarray, m: int) -> np.ndarray:
    """H from ξ = vec(H) with m rows."""
    xi = np.asarray(xi, dtype=float)
    if xi.ndim != 1 or xi.size % m:
        raise ControlError(f"ξ: expected a vector of m·nq entries (m = {m}), got {xi.shape}")
    return xi.reshape(m, -1, order="F")


#: Nominal orbits kept by :meth:`NominalOrbit.from_gait` (the latest ones).
NOMINALS_KEPT = 4
_NOMINAL: dict[str, NominalOrbit] = {}


def _content_key(gait: Gait, sensors: str | None) -> str:
    """A digest of everything a nominal orbit is computed from: the gait's metadata and
    arrays, the sensors and the robot's description, numbers to the bit."""
    digest = hashlib.sha256(json.dumps([gait.meta, sensors], sort_keys=True).encode())
    _update(digest, gait.arrays)
    _update(digest, gait.robot.desc)
    return digest.hexdigest()


def _update(digest, value) -> None:
    """Feed ``value`` (dataclasses, mappings, sequences, arrays, numbers, strings) to it."""
    if dataclasses.is_dataclass(value):
        digest.update(type(value).__name__.encode())
        value = {f.name: getattr(value, f.name) for f in dataclasses.fields(value)}
    if isinstance(value, dict):
        for key in sorted(value, key=str):
            digest.update(f"<{key}>".encode())
            _update(digest, value[key])
    elif isinstance(value, list | tuple):
        digest.update(f"[{len(value)}".encode())
        for item in value:
            _update(digest, item)
    elif isinstance(value, np.ndarray | np.generic | float | int):
        a = np.ascontiguousarray(value)
        digest.update(f"{a.dtype}{a.shape}".encode())
        digest.update(a.tobytes())
    else:
        digest.update(repr(value).encode())


@dataclass(frozen=True, eq=False)
class NominalOrbit:
    """A gait's exact orbit 𝒪 and q_d(θ) along it: what every controller of the family, and
    the observer, share. ``x_star`` is the pre-impact fixed point on S, ``x0 = Δ(x*)``."""

    robot: Robot
    gait: Gait
    orbit: PeriodicOrbit
    reference: PiecewisePolynomial
    c: np.ndarray
    k0: float
    k1: float
    sensors: str | None = None

    @classmethod
    def from_gait(cls, gait: Gait, sensors: str | None = None) -> NominalOrbit:
        """The exact orbit of a saved gait (re-converged by Newton shooting from its x*).

        Kept per gait content and sensors for the process: the stages of one run each load
        the gait and would re-converge the same orbit (seconds each on the humanoid)."""
        key = _content_key(gait, sensors)
        if key in _NOMINAL:
            return _NOMINAL[key]
        ctrl = gait.controller
        # The design converged x* to 1e-11: a saved x* within 1e-10 is kept as it is, one
        # further off re-converged (to the integration's floor where 1e-10 is out of reach).
        orbit = find_periodic_orbit(ctrl.system, gait.x_star, tol=1e-10)
        reference = orbit_reference(ExactOrbit(ctrl, orbit, None, None, None))
        nominal = cls(gait.robot, gait, orbit, reference, ctrl.c, ctrl.k0, ctrl.k1, sensors)
        while len(_NOMINAL) >= NOMINALS_KEPT:
            del _NOMINAL[next(iter(_NOMINAL))]
        _NOMINAL[key] = nominal
        return nominal

    @property
    def x_star(self) -> np.ndarray:
        return self.orbit.x_star

    @property
    def period(self) -> float:
        return self.orbit.period

    @property
    def m(self) -> int:
        return self.robot.m

    def closed_loop(self, H: np.ndarray) -> HybridSystem:
        """Σ_ξ^cl of paper eq. (4) with z = H (q − q_d(θ)); the plant keeps its sensors.
        The loop of the H last asked for is kept (building one forms its symbolic flow, and
        a study walks one H thousands of times)."""
        H = np.array(H, dtype=float)  # a copy: the loop must not change with the caller's H
        if H.shape != (self.m, self.robot.nq):
            raise ControlError(
                f"H: expected shape ({self.m}, {self.robot.nq}) (m × nq), got {H.shape}"
            )
        kept = self.__dict__.get("_last_loop")
        if kept is not None and kept[0] == H.tobytes():
            return kept[1]
        loop = self._closed_loop(H)
        object.__setattr__(self, "_last_loop", (H.tobytes(), loop))
        return loop

    def _any_loop(self) -> NumericSystem:
        """The numeric closed loop of the last H asked for (or of the selector): for what
        does not depend on H, without building a loop per H."""
        kept = self.__dict__.get("_last_loop")
        return numeric(kept[1] if kept is not None else self.closed_loop(selector(self.robot)))

    def _closed_loop(self, H: np.ndarray) -> HybridSystem:
        plant = self.robot.hybrid_system(self.sensors)
        constraints = PhaseConstraints(self.c, H, self.reference, self.k0, self.k1)
        loop = plant.phase_constrained(constraints, name=f"{self.robot.desc.name}-vc")
        breaks = Breaks(np.concatenate((self.c, np.zeros_like(self.c))), self.kinks)
        return dataclasses.replace(loop, breaks=breaks)

    @property
    def kinks(self) -> np.ndarray:
        """θ where the loop's Jacobian jumps: the inner knots of the gait's controller (q_d
        is C³ at its other knots)."""
        return self.gait.controller.desired.knots[1:-1]

    @cached_property
    def dense(self):
        """One step of the orbit with dense output (DOP853 at 1e-13), t from x0 = Δ(x*)."""
        return dense_orbit(ExactOrbit(self.gait.controller, self.orbit, None, None, None))

    def samples(self, count: int = 201) -> tuple[np.ndarray, np.ndarray]:
        """(t, x) at ``count`` equally spaced times along one step of the orbit."""
        t = np.linspace(0.0, self.period, count)
        return t, self.dense.sol(t).T

    def check_decoupling(self, H: np.ndarray, count: int = 201, limit: float = 1e8) -> float:
        """The largest condition number of the decoupling matrix L_g L_f z = H N M⁻¹ B along
        the orbit; raises :class:`ControlError` (with where) when it is singular or above
        ``limit``."""
        num = self._any_loop()  # M and B do not depend on H
        nq = self.robot.nq
        t, X = self.samples(count)
        worst = 0.0
        for ti, x in zip(t, X, strict=True):
            M, _, B = num.dyn(x)
            jet = self.reference.jet(float(self.c @ x[:nq]))
            N = np.eye(nq) - np.outer(jet[1], self.c)
            decoupling = H @ N @ np.linalg.solve(M, B)
            cond = float(np.linalg.cond(decoupling))
            if not np.isfinite(cond) or cond > limit:
                raise ControlError(
                    f"H: the decoupling matrix L_g L_f z is singular on the orbit "
                    f"(condition number {cond:.3g} at t = {ti:.4f} s of {self.period:.4f} s, "
                    f"θ = {self.c @ x[:nq]:.4f})"
                )
            worst = max(worst, cond)
        return worst

    def invariance_error(self, H: np.ndarray) -> float:
        """‖P_H(x*) − x*‖: how far the closed loop with H moves the fixed point (0 exactly
        for an exact q_d; what is left comes from q_d's accuracy)."""
        return float(np.linalg.norm(poincare_map(self.closed_loop(H), self.x_star).P - self.x_star))
