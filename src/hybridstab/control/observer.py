"""The full-order observer of paper eq. (3) and the plant-plus-observer closed loop.

    x̂̇ = f(x̂) + g(x̂) u + L(η)(y − ŷ),   u = Γ(x̂, ξ),   x̂⁺ = Δ(x̂⁻) at the plant's impacts,

with y = h(x) the plant's measurements (for the humanoid the 15 IMU angles: yaw, roll and
pitch of torso, femurs and tibias; no joint angle and no velocity) and the gain
L(η) = L0/ε. Parameters: η = (vec L0, ε), vec stacking columns (η[k + n l] = L0[k, l]),
n·ν + 1 = 271 for the humanoid.

:class:`AugmentedLoop` is the 2n-state hybrid system of plant and observer, integrated in
(x, x̂) coordinates (the observer runs on x̂); paper eqs. (7)–(11) use (x, e) with
e = x − x̂, and :func:`to_error` maps between the two.
"""

from __future__ import annotations

import copy
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from ..hybrid import Breaks, NumericSystem, numeric
from ..hybrid.numeric import saltation
from .constraints import ControlError, NominalOrbit, selector
from .saturation import Saturation


@dataclass(frozen=True)
class ObserverGain:
    """L = L0/ε (n×ν), ε > 0."""

    L0: np.ndarray
    eps: float

    def __post_init__(self) -> None:
        L0 = np.asarray(self.L0, dtype=float)
        if L0.ndim != 2 or not np.all(np.isfinite(L0)):
            raise ControlError(f"observer gain: L0: expected a finite n×ν matrix, got {L0.shape}")
        if not (np.isfinite(self.eps) and self.eps > 0):
            raise ControlError(f"observer gain: ε: expected a positive number, got {self.eps}")
        object.__setattr__(self, "L0", L0)
        object.__setattr__(self, "eps", float(self.eps))

    @property
    def L(self) -> np.ndarray:
        return self.L0 / self.eps

    @property
    def eta(self) -> np.ndarray:
        """η = (vec L0, ε)."""
        return np.append(self.L0.reshape(-1, order="F"), self.eps)

    @classmethod
    def from_eta(cls, eta: np.ndarray, n: int) -> ObserverGain:
        eta = np.asarray(eta, dtype=float)
        if eta.ndim != 1 or (eta.size - 1) % n:
            raise ControlError(f"η: expected n·ν + 1 entries (n = {n}), got {eta.shape}")
        return cls(eta[:-1].reshape(n, -1, order="F"), float(eta[-1]))


def default_gain(
    nominal: NominalOrbit, omega: float = 20.0, zeta: float = 1.0, eps: float = 1.0
) -> ObserverGain:
    """η0: a Luenberger-style gain that treats the configuration as a double integrator seen
    through the linearized sensors at x*. With C_q = ∂h/∂q(x*) and its pseudo-inverse C⁺,
    L = [2ζω C⁺; ω² C⁺] would give ë + 2ζω ė + ω² e = 0 for the configuration error if the
    dynamics were q̈ = v; they are not (gravity, coupling, impacts), so A22 is what it is:
    ρ(A22) falls steeply with ω, and the default ω = 20 leaves the humanoid's observer
    unstable, a start for the design like the paper's (ρ = 26.9). L0 = ε L."""
    num = numeric(nominal.closed_loop(selector(nominal.robot)))
    nq = nominal.robot.nq
    _, C = num.output(nominal.x_star)
    pinv = np.linalg.pinv(C[:, :nq])
    L = np.vstack((2 * zeta * omega * pinv, omega**2 * pinv))
    return ObserverGain(eps * L, eps)


def to_error(n: int) -> np.ndarray:
    """T with T (x, x̂) = (x, e), e = x − x̂, for n plant states; T is its own inverse, so a
    Jacobian A in (x, x̂) is T A T in (x, e)."""
    eye = np.eye(n)
    return np.block([[eye, np.zeros((n, n))], [eye, -eye]])


class AugmentedLoop:
    """Plant and observer (paper eqs. 1 and 3) as one autonomous hybrid system in (x, x̂).

    ===========  =====  ==========================================================
    state        size   meaning
    ===========  =====  ==========================================================
    ``x``        n      the plant's state (q, q̇)
    ``x̂``       n      the observer's estimate
    ===========  =====  ==========================================================

    Flow: ẋ = f(x) + g(x) Γ(x̂), x̂̇ = f(x̂) + g(x̂) Γ(x̂) + L (h(x) − h(x̂)). Guard, fall
    check and impact detection are the plant's (the observer is told of impacts, paper
    §III); the reset applies Δ to both. Solver steps end where θ(x̂) crosses a knot of
    q_d (the feedback's kinks).

    ``plant`` (default: ``loop`` itself) is the system the plant's x follows: another
    robot's mechanical system with the same coordinates, inputs and sensors (a model
    mismatch). Only its open-loop flow f + g u, Δ, D, s, ∂s/∂x, fall check and outputs are
    used, while the feedback Γ(x̂) and the observer keep ``loop``'s model. ``ground``
    (default 0) moves the guard to s(x) = ground: the next foothold that much above the
    stance foot (uneven terrain; the configuration after the impact then puts the new swing
    foot that much below the new stance foot by itself). ``saturation`` (default none):
    the input applied to the plant, and told to the observer, is Γ(x̂) clipped by it
    (:mod:`.saturation`); on the orbit, inside the clip's identity range, the loop and its
    Jacobian are the unsaturated loop's.
    """

    def __init__(
        self,
        loop: NumericSystem,
        gain: ObserverGain,
        plant: NumericSystem | None = None,
        saturation: Saturation | None = None,
    ) -> None:
        if loop.mech is None or loop.mech.constraints is None:
            raise ControlError("observer: the closed loop must use phase constraints")
        n = loop.n
        if gain.L0.shape != (n, loop.system.nu):
            raise ControlError(
                f"observer gain: L0: expected shape ({n}, {loop.system.nu}) (n × ν), "
                f"got {gain.L0.shape}"
            )
        plant = loop if plant is None else plant
        if plant.mech is None or plant.n != n or plant.system.nu != loop.system.nu:
            raise ControlError(
                f"plant: expected a mechanical system with {n} states and "
                f"{loop.system.nu} measurements, got {plant.n} and {plant.system.nu}"
            )
        m = loop.constraints.H.shape[0]
        if saturation is not None and saturation.lo.size != m:
            raise ControlError(f"saturation: expected {m} inputs, got {saturation.lo.size}")
        self.loop = loop
        self.plant = plant
        self.saturation = saturation
        self.ground = 0.0  # height of the next foothold above the stance foot (terrain)
        self.gain = gain
        self.L = gain.L
        self.n = 2 * n
        self.nx = n
        b = loop.breaks
        self._breaks = (
            None if b is None else Breaks(np.concatenate((0 * b.weights, b.weights)), b.values)
        )

    @property
    def max_step_time(self) -> float:
        return self.loop.max_step_time

    @property
    def breaks(self) -> Breaks | None:
        return self._breaks

    @property
    def can_stretch(self) -> bool:
        return self.loop.can_stretch

    def stretch(self, lo: float, hi: float) -> AugmentedLoop:
        """This loop with the estimate's feedback on lo ≤ θ(x̂) ≤ hi, extended smoothly
        (see ``NumericSystem.stretch``)."""
        other = copy.copy(self)
        other.loop = self.loop.stretch(lo, hi)
        return other

    @property
    def _bounds(self) -> tuple | None:
        return None if self.saturation is None else self.saturation.bounds

    def F(self, y: np.ndarray) -> np.ndarray:
        n, loop = self.nx, self.loop
        x, xh = y[:n], y[n:]
        if self.plant.same_model(loop):
            return np.concatenate(loop.augmented(x, xh, self.L, self._bounds))
        Fh, u = loop.feedback(xh)
        innovation = self.plant.output(x)[0] - loop.output(xh)[0]
        if self.saturation is not None:
            u = self.saturation(u)[0]
            Fh = loop.plant(xh, u)
        return np.concatenate((self.plant.plant(x, u), Fh + self.L @ innovation))

    def FJ(self, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        n, loop = self.nx, self.loop
        x, xh = y[:n], y[n:]
        if self.plant.same_model(loop) and self.saturation is None:
            return loop.augmented_jacobian(x, xh, self.L)
        Fh, Jh, u, u_x = loop.feedback_jacobian(xh)
        if self.saturation is not None:
            # x̂ follows the open-loop flow at the applied u_s(Γ(x̂)): its Jacobian at
            # fixed u_s plus the input's path through the clip's slope.
            u, slope = self.saturation(u)
            u_x = slope[:, None] * u_x
            Fh, Jo, gh = loop.plant(xh, u, jacobian=True)
            Jh = Jo + gh @ u_x
        Fp, Jp, g = self.plant.plant(x, u, jacobian=True)
        yx, Cx = self.plant.output(x)
        yh, Ch = loop.output(xh)
        J = np.empty((self.n, self.n))
        J[:n, :n] = Jp
        J[:n, n:] = g @ u_x
        J[n:, :n] = self.L @ Cx
        J[n:, n:] = Jh - self.L @ Ch
        return np.concatenate((Fp, Fh + self.L @ (yx - yh))), J

    def solver_step(self) -> Callable | None:
        """One compiled DOP853 step of this loop's flow, (y, f, h) → (y_new, K), for the
        simulator (see ``NumericSystem.augmented_step``); None for a plant of another
        model or a q_d the compiled step does not cover."""
        if not self.plant.same_model(self.loop):
            return None
        return self.loop.augmented_step(self.L, self._bounds)

    def Delta(self, y: np.ndarray) -> np.ndarray:
        n = self.nx
        return np.concatenate((self.plant.Delta(y[:n]), self.loop.Delta(y[n:])))

    def D(self, y: np.ndarray) -> np.ndarray:
        n = self.nx
        D = np.zeros((self.n, self.n))
        D[:n, :n] = self.plant.D(y[:n])
        D[n:, n:] = self.loop.D(y[n:])
        return D

    def s_sigma(self, y: np.ndarray) -> tuple[float, float]:
        s, sigma = self.plant.s_sigma(y[: self.nx])
        return s - self.ground, sigma

    def s(self, y: np.ndarray) -> float:
        return self.plant.s(y[: self.nx]) - self.ground

    def ds(self, y: np.ndarray) -> np.ndarray:
        return np.concatenate((self.plant.ds(y[: self.nx]), np.zeros(self.nx)))

    def fallen(self, y: np.ndarray) -> bool:
        return self.plant.fallen(y[: self.nx])

    def control(self, y: np.ndarray) -> np.ndarray:
        """The input applied at y: Γ(x̂), clipped where the loop saturates."""
        u = self.loop.control(y[self.nx :])
        return u if self.saturation is None else self.saturation(u)[0]

    def saltation(self, y_minus: np.ndarray) -> np.ndarray:
        """Saltation matrix Π of paper eq. (17) at the plant's impact."""
        return saltation(self, y_minus)
