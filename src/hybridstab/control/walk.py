"""Closed-loop walking with the observer-based controller (paper §VI-C, Figs. 1–2).

The plant and the observer (:class:`~hybridstab.control.observer.AugmentedLoop`) are
simulated together, step by step, from the beginning of a stance phase: the plant at
x0 = Δ(x*) (optionally displaced), the estimate with its velocity components off by a
given fraction (the paper: 90%). Each step records the pre-impact states of plant and observer,
the impact time, and the checks a fall is made of:

* the model's fall condition (torso too low) or no impact within the model's time limit
  (raised by the simulator, reported with the step and time);
* the stance foot's normal force ≤ 0 or its friction ratio above μ, checked at every
  solver step of the phase.

``section_error[k]`` = ‖x[k] − x*‖ and ``estimation_error[k]`` = ‖x[k] − x̂[k]‖ at the k-th
pre-impact section crossing (``initial_estimation_error`` is ‖x(0) − x̂(0)‖); the states
themselves are ``section_x`` and ``section_x_hat``,
and ``peak_torque`` is the largest |u| of each step. The plant's path of every step
(``path_t``, ``path_x``, with ``path_step`` the step of each sample) is kept at the
solver's points for phase portraits and animation; estimates and inputs only for the
first ``keep`` steps.

Options for studies (defaults keep the walk as it was): ``tol`` sets the solver's rtol and
atol (default :data:`~hybridstab.hybrid.simulate.RTOL`, 1e-12); ``plant`` gives the plant
another robot than the controller's and observer's (model mismatch: the same kinematics,
coordinates, actuators and sensors, other link masses and inertias; see
:class:`~.observer.AugmentedLoop`'s ``plant``). ``Walk.cause`` names the kind of fall in
one word (see :data:`CAUSES`) and ``Walk.fall_time`` when (s from the walk's start): the
first failed contact check, or where the simulator stopped. A contact fall at 0.0 came
from the initial state itself, the plant on its orbit and the torque Γ(x̂0) computed from
the initial estimate: no observer gain acts before it.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TypeAlias

import numpy as np

from ..hybrid import (
    FallError,
    IntegrationError,
    NoImpactError,
    SimulationError,
    numeric,
    simulate,
)
from ..hybrid.simulate import ATOL, RTOL
from ..models.robot import Robot
from .constraints import ControlError, NominalOrbit
from .observer import AugmentedLoop, ObserverGain
from .saturation import Saturation

#: One stance phase from y (plant and estimate) at a step index: its times, states (k × 2n),
#: inputs (k × m), stance-foot reactions (k × 3), pre-impact state and its reset.
Stance: TypeAlias = Callable[
    [np.ndarray, int],
    tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray],
]

#: ``Walk.cause`` of a fall: the fall condition (torso too low), no impact within the
#: model's time limit, the integrator failing, the stance foot lifting (normal force ≤ 0),
#: the friction ratio above μ; "simulation" for another simulator error; "" without a fall.
CAUSES = ("fall-condition", "no-impact", "integration", "foot-lifts", "friction", "simulation")


@dataclass
class Walk:
    """What a closed-loop walk did (per-step lists are as long as the steps completed)."""

    steps: int
    fell: bool
    fall: str
    initial_estimation_error: float = float("nan")
    section_error: list = field(default_factory=list)
    estimation_error: list = field(default_factory=list)
    impact_times: list = field(default_factory=list)
    min_normal_force: list = field(default_factory=list)
    max_friction_ratio: list = field(default_factory=list)
    peak_torque: list = field(default_factory=list)
    rms_torque: list = field(default_factory=list)
    rms_estimation_error: list = field(default_factory=list)
    section_x: list = field(default_factory=list)
    section_x_hat: list = field(default_factory=list)
    t: np.ndarray | None = None
    x: np.ndarray | None = None
    x_hat: np.ndarray | None = None
    u: np.ndarray | None = None
    path_t: np.ndarray | None = None
    path_x: np.ndarray | None = None
    path_step: np.ndarray | None = None
    cause: str = ""
    fall_time: float = float("nan")

    def summary(self) -> dict:
        return {
            "steps": self.steps,
            "fell": self.fell,
            "fall": self.fall,
            "initial_estimation_error": self.initial_estimation_error,
            "section_error": self.section_error,
            "estimation_error": self.estimation_error,
            "impact_times": self.impact_times,
            "min_normal_force_per_weight": self.min_normal_force,
            "max_friction_ratio": self.max_friction_ratio,
            "peak_torque": self.peak_torque,
            "rms_torque": self.rms_torque,
            "rms_estimation_error": self.rms_estimation_error,
            "fall_time": self.fall_time,
        }

    def arrays(self) -> dict[str, np.ndarray]:
        """The dense records for ``simulation.npz`` (those the walk has)."""
        names = ("t", "x", "x_hat", "u", "path_t", "path_x", "path_step")
        arrays = {k: getattr(self, k) for k in names if getattr(self, k) is not None}
        if self.section_x:
            arrays["section_x"] = np.array(self.section_x)
            arrays["section_x_hat"] = np.array(self.section_x_hat)
        return arrays


def initial_estimate(x0: np.ndarray, velocity_error: float) -> np.ndarray:
    """x̂0: positions exact, velocities off by the fraction ``velocity_error`` (e = 0.9 q̇
    for 90%, so x̂ has 0.1 q̇)."""
    nq = x0.size // 2
    x_hat = x0.copy()
    x_hat[nq:] *= 1.0 - velocity_error
    return x_hat


def _check_plant(nominal: NominalOrbit, plant: Robot) -> None:
    robot = nominal.robot
    if plant.coordinates != robot.coordinates:
        raise ControlError(
            f"plant: expected the coordinates of {robot.desc.name} "
            f"({', '.join(robot.coordinates)}), got {', '.join(plant.coordinates)}"
        )
    if plant.desc.actuated != robot.desc.actuated:
        raise ControlError(f"plant: expected the actuated joints of {robot.desc.name}")
    if plant.desc.sensors != robot.desc.sensors:
        raise ControlError(f"plant: expected the sensor sets of {robot.desc.name}")


def _cause(exc: SimulationError) -> str:
    if isinstance(exc, FallError):
        return "fall-condition"
    if isinstance(exc, NoImpactError):
        return "no-impact"
    if isinstance(exc, IntegrationError):
        return "integration"
    return "simulation"


def walk(
    nominal: NominalOrbit,
    H: np.ndarray,
    gain: ObserverGain,
    steps: int = 100,
    velocity_error: float = 0.9,
    offset: np.ndarray | None = None,
    mu: float = 0.6,
    keep: int = 5,
    progress: Callable[[Walk], None] = lambda walk: None,
    *,
    tol: float | None = None,
    dt: float | None = None,
    noise: Noise | None = None,
    plant: Robot | None = None,
    x_hat0: np.ndarray | None = None,
    ground: np.ndarray | None = None,
    saturation: Saturation | None = None,
    saturated_steps: int | None = None,
) -> Walk:
    """Walk ``steps`` steps (see the module docstring); dense records of the first
    ``keep`` steps (t, x, x̂, u) are kept for figures; ``progress`` sees the walk after
    every step.

    ``tol``: the solver's rtol = atol (default 1e-12). ``dt``: walk by compiled RK4 steps
    of ``dt`` seconds instead (:mod:`.fixed_step`: for studies; ``tol`` then has no use).
    ``noise``: the observer sees sampled, noisy measurements (:class:`Noise`; needs ``dt``).
    ``plant``: the robot the plant is (default the nominal robot; another one for model
    mismatch, same coordinates, inputs and sensors); the contact forces are then the
    plant's. ``x_hat0``: the initial estimate itself, in place of the one
    ``velocity_error`` gives. ``ground``: per step, the height (m) of the foothold it
    lands on above its stance foot (uneven terrain; at least ``steps`` entries).
    ``saturation``: the applied input is Γ(x̂) clipped by it (:mod:`.saturation`; default
    none, the paper's loop), in every step or, with ``saturated_steps`` N, in the first N
    (the observer's start-up, where its peaking is)."""
    if steps < 1:
        raise ValueError(f"steps: expected a positive number, got {steps}")
    if ground is not None and (len(ground) < steps or not np.all(np.isfinite(ground))):
        raise ValueError(f"ground: expected {steps} finite heights, got {len(ground)}")
    if not 0 <= velocity_error < 10:
        raise ValueError(f"velocity_error: expected a fraction ≥ 0, got {velocity_error}")
    if tol is not None and not (np.isfinite(tol) and 0 < tol < 1):
        raise ValueError(f"tol: expected a number in (0, 1), got {tol}")
    if saturated_steps is not None and saturated_steps < 0:
        raise ValueError(f"saturated_steps: expected a number ≥ 0, got {saturated_steps}")
    if noise is not None and dt is None:
        raise ValueError("noise: sampled measurements need the fixed-step walk (give dt)")
    rtol, atol = (RTOL, ATOL) if tol is None else (float(tol), float(tol))
    loop = numeric(nominal.closed_loop(H))
    robot = nominal.robot
    if plant is None or plant is robot:
        aug = AugmentedLoop(loop, gain, saturation=saturation)
        body = robot
    else:
        _check_plant(nominal, plant)
        # The plant's numeric system: the same phase-constrained loop on the plant robot (an
        # autonomous system, as numeric() needs); only its open-loop pieces are used.
        plant_loop = dataclasses.replace(nominal, robot=plant).closed_loop(H)
        aug = AugmentedLoop(loop, gain, plant=numeric(plant_loop), saturation=saturation)
        body = plant
    n = robot.n
    x0 = loop.Delta(nominal.x_star) + (0 if offset is None else np.asarray(offset, float))
    if x_hat0 is None:
        x_hat = initial_estimate(x0, velocity_error)
    else:
        x_hat = np.asarray(x_hat0, dtype=float).reshape(-1)
        if x_hat.shape != (n,):
            raise ValueError(f"x_hat0: expected {n} states, got {x_hat.size}")
    if dt is None:
        phase = _adaptive_phases(aug, body, rtol, atol)
    else:
        phase = _fixed_phases(aug, body, dt, noise)
    clipped = steps if saturated_steps is None else saturated_steps
    return _walk(nominal, aug, body, phase, np.concatenate((x0, x_hat)), steps, mu, keep,
                 progress, ground, clipped)  # fmt: skip


@dataclass(frozen=True)
class Noise:
    """Sampled measurements: the observer sees h(x(t_k)) + σ n_k at t_k = k/``rate`` (Hz),
    held until the next sample (zero-order hold), with n_k standard normal per channel
    from a generator seeded by ``seed``. ``sigma`` is in the measurements' units (rad for
    IMU angles)."""

    rate: float
    sigma: float
    seed: int = 0

    def __post_init__(self) -> None:
        if not (np.isfinite(self.rate) and self.rate > 0):
            raise ValueError(f"noise: rate: expected a positive number of Hz, got {self.rate}")
        if not (np.isfinite(self.sigma) and self.sigma >= 0):
            raise ValueError(f"noise: sigma: expected a number ≥ 0, got {self.sigma}")


def _adaptive_phases(aug: AugmentedLoop, body: Robot, rtol: float, atol: float) -> Stance:
    """Stance phases by :func:`~hybridstab.hybrid.simulate` (DOP853), with Γ(x̂) and the
    stance foot's reaction at the solver's points (one call of the mapped inverse
    dynamics)."""
    n, nq = aug.nx, body.nq
    plant = aug.plant
    inverse = body.trajectory_functions["inverse_dynamics"]

    def phase(y: np.ndarray, step: int):
        record = simulate(aug, y, 1, rtol=rtol, atol=atol)[0]
        X = record.x
        u = np.array([aug.control(yk) for yk in X])
        qdd = np.array([plant.plant(yk[:n], uk)[nq:] for yk, uk in zip(X, u, strict=True)])
        grf = np.array(inverse.map(len(X))(X[:, :nq].T, X[:, nq:n].T, qdd.T)[1]).T
        return record.t, X, u, grf, record.x_minus, record.x_plus

    return phase


def _fixed_phases(aug: AugmentedLoop, body: Robot, dt: float, noise: Noise | None) -> Stance:
    """Stance phases by compiled RK4 steps (:class:`~.fixed_step.FixedStepLoop`)."""
    from .fixed_step import FixedStepLoop

    # A mismatched plant is walked once: its library compiles at -O1.
    stepper = FixedStepLoop(aug, body, dt, "-O2" if aug.plant is aug.loop else "-O1")
    if noise is None:
        sample = None
    else:
        rng = np.random.default_rng(noise.seed)

        def sample(y: np.ndarray) -> np.ndarray:
            return y + noise.sigma * rng.standard_normal(y.shape)

    sampler = None if noise is None else (noise.rate, sample)

    def phase(y: np.ndarray, step: int):
        p = stepper.phase(y, step, sampler)
        return p.t, p.y, p.u, p.grf, p.y_minus, p.y_plus

    return phase


def _walk(nominal, aug, body, phase, y, steps, mu, keep, progress, ground, clipped) -> Walk:
    """The walk's loop over stance phases (see :func:`walk`); ``aug``'s saturation acts in
    the first ``clipped`` of them."""
    saturation = aug.saturation
    n, nq = body.n, body.nq
    weight = body.desc.total_mass * body.desc.gravity
    result = Walk(0, False, "", float(np.linalg.norm(y[:n] - y[n:])))
    dense_t, dense_x, dense_xh, dense_u = [], [], [], []
    path_t, path_x, path_step = [], [], []
    t0 = 0.0
    for k in range(steps):
        aug.ground = 0.0 if ground is None else float(ground[k])
        aug.saturation = saturation if k < clipped else None
        try:
            t, X, torque, grf, x_minus, x_plus = phase(y, k)
        except SimulationError as exc:
            speed = float(np.abs(exc.x[nq:n]).max())
            result.cause = _cause(exc)
            result.fall_time = float(t0 + exc.t)
            result.fell, result.fall = (
                True,
                (
                    f"step {k + 1}, t = {t0 + exc.t:.4f} s: {exc.reason} "
                    f"(largest joint speed {speed:.3g} rad/s)"
                ),
            )
            break
        force, tangential = body.contact_split(grf)
        normal = force / weight
        friction = tangential / np.maximum(force, 1e-12)
        result.min_normal_force.append(float(min(normal)))
        result.max_friction_ratio.append(float(max(friction)))
        result.peak_torque.append(float(np.abs(torque).max()))
        result.rms_torque.append(_rms(t, np.linalg.norm(torque, axis=1)))
        result.rms_estimation_error.append(_rms(t, np.linalg.norm(X[:, :n] - X[:, n:], axis=1)))
        result.section_x.append(x_minus[:n])
        result.section_x_hat.append(x_minus[n:])
        result.section_error.append(float(np.linalg.norm(x_minus[:n] - nominal.x_star)))
        result.estimation_error.append(float(np.linalg.norm(x_minus[:n] - x_minus[n:])))
        result.impact_times.append(float(t0 + t[-1]))
        path_t.append(t0 + t)
        path_x.append(X[:, :n])
        path_step.append(np.full(len(X), k, dtype=np.int32))
        if k < keep:
            dense_t.append(t0 + t)
            dense_x.append(X[:, :n])
            dense_xh.append(X[:, n:])
            dense_u.append(np.array(torque))
        result.steps = k + 1
        broken = (normal <= 0) | (friction > mu)
        if broken.any():
            result.fall_time = float(t0 + t[int(np.argmax(broken))])
        if min(normal) <= 0:
            result.fell, result.fall = True, f"step {k + 1}: normal force ≤ 0 (foot lifts)"
            result.cause = "foot-lifts"
            break
        if max(friction) > mu:
            result.fell, result.fall = (
                True,
                (f"step {k + 1}: friction ratio {max(friction):.3f} above μ = {mu}"),
            )
            result.cause = "friction"
            break
        progress(result)
        t0 += t[-1]
        y = x_plus
    if path_t:
        result.path_t = np.concatenate(path_t)
        result.path_x = np.vstack(path_x)
        result.path_step = np.concatenate(path_step)
    if dense_t:
        result.t = np.concatenate(dense_t)
        result.x = np.vstack(dense_x)
        result.x_hat = np.vstack(dense_xh)
        result.u = np.vstack(dense_u)
    return result


def _rms(t: np.ndarray, v: np.ndarray) -> float:
    """The root mean square of v(t) over the phase (trapezoid rule on its points)."""
    span = float(t[-1] - t[0])
    if span <= 0:
        return float(np.sqrt(np.mean(v**2)))
    return float(np.sqrt(np.trapezoid(v**2, t) / span))
