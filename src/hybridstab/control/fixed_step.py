"""Fixed-step walks of the plant-plus-observer loop in compiled code (for studies).

:func:`~.walk.walk` integrates the augmented loop with DOP853 from Python, one call of the
vector field per stage, and stretch by stretch between the kinks of q_d: exact to 1e-12,
and slow for it. A robustness study walks thousands of steps and asks only whether they
walk. Here the whole step of the classical four-stage
Runge–Kutta method is one compiled function, eight steps per call:

* the vector field of :class:`~.observer.AugmentedLoop` as one CasADi MX graph: the
  phase-constrained system A (q̈, u) = b at x̂ (:meth:`~hybridstab.hybrid.mechanics.
  Mechanics.constrained_system`), the plant's M q̈ = B u − bias at x, both solved by CasADi's
  sparse QR (``linsol`` "qr", one node in C instead of a symbolic elimination), and the
  innovation L (y − h(x̂));
* q_d(θ) from a window of W pieces around the current θ(x̂)
  (:func:`~hybridstab.hybrid.mechanics.window_jet`), the window's numbers being inputs, so
  one library serves every gait, H and L of a robot (cached on disk like the others);
* after every step, what the walk checks: the guard s(x) − ground and σ(x), the fall
  condition, u = Γ(x̂), the stance foot's reaction (the plant's inverse dynamics at its
  q̈) and the plant's measurements h(x).

Impacts are located between two steps by Brent's method on the step length (one RK4 step
from the last state before the crossing); the RK4 steps themselves do not stop at the
kinks of q_d, so the accuracy is that of RK4 at ``dt`` with O(dt²) local errors at the
kinks: outcomes, not digits. ``bench/robustness.py`` measures the agreement with the
1e-12 reference.

Measurements may be sampled: ``noise`` = (rate in Hz, σ in rad) makes the observer see
h(x(t_k)) + σ n_k (n_k standard normal per channel) held from sample t_k to the next
(zero-order hold); the RK4 step is then the sample period over ⌈period/dt⌉.
"""

from __future__ import annotations

import math
import re
from collections.abc import Callable
from dataclasses import dataclass, fields

import casadi as ca
import numpy as np
from scipy.optimize import brentq

from ..hybrid import FallError, IntegrationError, NoImpactError
from ..hybrid.compiled import compile_functions
from ..hybrid.mechanics import PiecewiseReference, window_jet
from ..hybrid.numeric import NumericSystem, cached_functions, clip_function, no_limits
from ..models.robot import Robot
from .constraints import ControlError
from .observer import AugmentedLoop

#: RK4 steps per compiled call.
CHUNK = 8
#: Pieces of q_d the compiled vector field sees (the window starts two pieces behind θ).
WINDOW = 8
BEHIND = 1
#: The window moves ahead of a whole call when θ + this × the last call's θ span would
#: leave it.
SPAN_MARGIN = 1.5


@dataclass(frozen=True)
class Probe:
    """What the walk checks after each RK4 step (columns: steps)."""

    s: np.ndarray  # guard s(x) (the ground height not subtracted)
    sigma: np.ndarray
    fall: np.ndarray  # the fall condition (> 0: fallen), zeros without one
    u: np.ndarray  # m × k inputs Γ(x̂)
    grf: np.ndarray  # 3 × k stance-foot reaction (or 2 × k on a planar robot)
    theta: np.ndarray  # θ(x̂)
    y: np.ndarray  # ν × k plant measurements h(x)


@dataclass(frozen=True)
class Phase:
    """One stance phase: times (from its start), states (k × 2n), inputs (k × m), the
    stance foot's reactions (k × 3), the pre-impact state and its reset."""

    t: np.ndarray
    y: np.ndarray
    u: np.ndarray
    grf: np.ndarray
    y_minus: np.ndarray
    y_plus: np.ndarray


def _functions(aug: AugmentedLoop, body: Robot, window: int) -> list[ca.Function]:
    """``step`` (one RK4 step + its probe) and ``chunk`` (:data:`CHUNK` of them)."""
    loop, plant = aug.loop, aug.plant
    mech, pmech, psys = loop.mechanics, plant.mechanics, plant.system
    nq, n, nu = mech.nq, loop.n, loop.system.nu
    m = mech.B.size_out(0)[1]
    degree = _reference(loop).coefficients.shape[1] - 1
    # SX pieces (small, expanded); the solves stay MX nodes.
    xs = ca.SX.sym("x", n)
    H, c, k = ca.SX.sym("H", m, nq), ca.SX.sym("c", nq), ca.SX.sym("k", 2)
    knots, coef = ca.SX.sym("knots", window + 1), ca.SX.sym("coef", (degree + 1) * nq, window)
    theta = ca.dot(c, xs[:nq])
    jet = window_jet(theta, knots, coef, nq)
    pc = ca.Function(
        "pc", [xs, H, c, k, knots, coef], [*mech.constrained_system(xs[:nq], xs[nq:], jet, H, c, k)]
    )
    dyn = ca.Function("dyn", [xs], [*pmech.dynamics(xs[:nq], xs[nq:])])
    h_loop = ca.Function("h_loop", [xs], [loop.system.h(xs)])
    h_plant = ca.Function("h_plant", [xs], [psys.h(xs)])
    fall = psys.fall(xs) if psys.fall is not None else ca.SX(0)
    guard = ca.Function("guard", [xs], [psys.s(xs), psys.sigma(xs), fall])
    inverse = body.trajectory_functions["inverse_dynamics"]

    y = ca.MX.sym("y", 2 * n)
    L = ca.MX.sym("L", n, nu)
    HM, cM, kM = ca.MX.sym("H", m, nq), ca.MX.sym("c", nq), ca.MX.sym("k", 2)
    kn, co = ca.MX.sym("knots", window + 1), ca.MX.sym("coef", (degree + 1) * nq, window)
    held, use_held, dt = ca.MX.sym("held", nu), ca.MX.sym("use_held"), ca.MX.sym("dt")
    bounds = [ca.MX.sym(name, m) for name in ("lo", "hi", "width")]
    params = [L, HM, cM, kM, kn, co, *bounds, held, use_held]
    clip = clip_function(m)

    def flow(Y):
        x, xh = Y[:n], Y[n:]
        A, b = pc(xh, HM, cM, kM, kn, co)
        w = ca.solve(A, b, "qr")
        M, bias, B = dyn(x)
        u = clip(w[nq:], *bounds)
        qdd_plant = ca.solve(M, ca.mtimes(B, u) - bias, "qr")
        seen = (1 - use_held) * h_plant(x) + use_held * held
        # The observer is told of the applied u (see hybrid.numeric.saturated_flow).
        told = w[:nq] - ca.solve(A[:nq, :nq], ca.mtimes(A[:nq, nq:], u - w[nq:]), "qr")
        observer = ca.vertcat(xh[nq:], told) + ca.mtimes(L, seen - h_loop(xh))
        return ca.vertcat(x[nq:], qdd_plant, observer), u, qdd_plant

    flow_fn = ca.Function("flow", [y, *params], list(flow(y)))

    def probe(Y, u, qdd_plant):
        x = Y[:n]
        s, sigma, fallen = guard(x)
        grf = inverse(x[:nq], x[nq:], qdd_plant)[1]
        return [s, sigma, fallen, u, grf, ca.dot(cM, Y[n : n + nq]), h_plant(x)]

    def rk4(Y, k1):
        """One RK4 step from Y whose first stage k1 = F(Y) is given; the state reached, its
        F and its probe (F there is the next step's first stage)."""
        k2 = flow_fn(Y + dt / 2 * k1, *params)[0]
        k3 = flow_fn(Y + dt / 2 * k2, *params)[0]
        k4 = flow_fn(Y + dt * k3, *params)[0]
        Y1 = Y + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        F1, u1, qdd1 = flow_fn(Y1, *params)
        return Y1, F1, probe(Y1, u1, qdd1)

    k1 = flow_fn(y, *params)[0]
    one, _, looked = rk4(y, k1)
    step = ca.Function("step", [y, *params, dt], [one, *looked])
    states, probes, Y, F = [], [], y, k1
    for _ in range(CHUNK):
        Y, F, looked = rk4(Y, F)
        states.append(Y)
        probes.append(looked)
    outs = [ca.horzcat(*states)] + [ca.horzcat(*col) for col in zip(*probes, strict=True)]
    chunk = ca.Function("chunk", [y, *params, dt], outs)
    return [step, chunk]


def _reference(loop: NumericSystem) -> PiecewiseReference:
    reference = loop.constraints.reference
    if not isinstance(reference, PiecewiseReference):
        raise ControlError("fixed-step walk: q_d must be a piecewise polynomial")
    return reference


class FixedStepLoop:
    """The augmented loop ``aug`` walked by compiled RK4 steps of length ``dt`` (see the
    module docstring); ``body`` is the plant's robot (its inverse dynamics give the stance
    foot's reaction). ``optimize``: the C compiler's level for this loop's library (-O2
    walks faster; -O1 compiles about 2.5 times faster, for a plant walked only once)."""

    def __init__(self, aug: AugmentedLoop, body: Robot, dt: float, optimize: str = "-O2") -> None:
        if not (math.isfinite(dt) and 0 < dt <= aug.max_step_time / 10):
            raise ValueError(f"dt: expected a step in (0, {aug.max_step_time / 10:g}] s, got {dt}")
        self.aug = aug
        self.dt = float(dt)
        loop, plant = aug.loop, aug.plant
        reference = _reference(loop)
        self._knots = np.asarray(reference.knots, dtype=np.float64)
        self.window = min(WINDOW, len(self._knots) - 1)
        # Column k: piece k's coefficients, power i of coordinate j at row i·nq + j.
        self._coef = np.stack([c.reshape(-1) for c in reference.coefficients], axis=1)
        mech, pmech = loop.mechanics, plant.mechanics
        sources = (mech.tau, mech.B, loop.system.h, pmech.tau, pmech.B, plant.system.s,
                   plant.system.h, plant.system.fall, body, self.window, optimize)  # fmt: skip
        label = re.sub(r"[^A-Za-z0-9_]+", "_", f"{body.desc.name}_fixed_step")
        self._fn = cached_functions(
            sources, lambda: compile_functions(_functions(aug, body, self.window), label, optimize)
        )
        vc = loop.constraints
        self._fixed = [aug.L, vc.H, vc.c, vc.gains]
        self._box: list[np.ndarray] = []  # the saturation's numbers (see _clip)
        self._clip()
        self._lo, self._hi = np.inf, -np.inf  # the window's inner θ range (none yet)
        self._span = 0.0  # how far θ(x̂) moved over the last whole call
        self._params: list[np.ndarray] = []
        self._nu = loop.system.nu
        self._c = vc.c
        self._xh = slice(aug.nx, aug.nx + mech.nq)

    # -- the compiled calls -----------------------------------------------------------------
    def _window(self, theta: float) -> None:
        """Centre the q_d window on θ (:data:`BEHIND` pieces behind it)."""
        knots, w = self._knots, self.window
        first = int(np.searchsorted(knots, theta, side="right")) - 1 - BEHIND
        first = min(max(first, 0), len(knots) - 1 - w)
        last = first + w
        self._lo = -np.inf if first == 0 else float(knots[first + 1])
        self._hi = np.inf if last == len(knots) - 1 else float(knots[last - 1])
        self._params = [
            *self._fixed,
            knots[first : last + 1],
            self._coef[:, first:last],
            *self._box,
        ]

    def _clip(self) -> None:
        """Take the loop's present saturation (a walk may clip its first steps only); the
        next call's window carries it."""
        saturation = self.aug.saturation
        m = self._fixed[1].shape[0]
        self._box = list(no_limits(m) if saturation is None else saturation.bounds)
        self._lo, self._hi = np.inf, -np.inf

    def _follow(self, y: np.ndarray, ahead: float = 0.0) -> None:
        """Move the window to θ(x̂) of y if θ has left its inner pieces, or if θ + ``ahead``
        (where the next call is expected to take θ) would leave them."""
        theta = float(self._c @ y[self._xh])
        if not self._lo <= theta <= theta + ahead <= self._hi:
            self._window(theta)

    def _inside(self, theta: np.ndarray) -> bool:
        return bool(np.all((theta >= self._lo) & (theta <= self._hi)))

    def _call(
        self, name: str, y: np.ndarray, held: np.ndarray | None, dt: float
    ) -> tuple[np.ndarray, Probe]:
        use = 0.0 if held is None else 1.0
        seen = np.zeros(self._nu) if held is None else held
        out = self._fn[name](y, *self._params, seen, use, dt)
        Y = out[0].reshape(len(y), -1).T
        probe = Probe(*(v.reshape(-1, 1) if v.ndim == 1 else v for v in out[1:]))
        return Y, probe

    def advance(
        self, y: np.ndarray, dt: float, held: np.ndarray | None = None, whole: bool = True
    ) -> tuple[np.ndarray, Probe]:
        """:data:`CHUNK` RK4 steps (``whole``) or one, from y: (states k × 2n, probe),
        the q_d window moved along where θ(x̂) leaves it."""
        name = "chunk" if whole else "step"
        # Moving the window before a call that would outrun it saves calling twice.
        self._follow(y, SPAN_MARGIN * self._span if whole else 0.0)
        Y, probe = self._call(name, y, held, dt)
        if whole:
            self._span = max(float(probe.theta[0, -1] - self._c @ y[self._xh]), 0.0)
        if not self._inside(probe.theta[0]):
            self._window(float(self._c @ y[self._xh]))
            Y, probe = self._call(name, y, held, dt)
            if whole and not self._inside(probe.theta[0]):
                # θ(x̂) swept past the whole window within one call: one step at a time.
                return self._steps(y, dt, held, CHUNK)
        return Y, probe

    def _steps(
        self, y: np.ndarray, dt: float, held: np.ndarray | None, count: int
    ) -> tuple[np.ndarray, Probe]:
        """``count`` single RK4 steps from y: (states, probe)."""
        states, probes = [], []
        for _ in range(count):
            Y, probe = self.advance(y, dt, held, whole=False)
            states.append(Y)
            probes.append(probe)
            y = Y[-1]
        merged = Probe(*(np.hstack([getattr(p, f.name) for p in probes]) for f in fields(Probe)))
        return np.vstack(states), merged

    def step(
        self, y: np.ndarray, h: float, held: np.ndarray | None = None
    ) -> tuple[np.ndarray, Probe]:
        """One RK4 step of length h from y: the state reached and its probe."""
        self._follow(y)
        Y, probe = self._call("step", y, held, h)
        return Y[0], probe

    def probe(self, y: np.ndarray) -> Probe:
        """The probe of the state y itself (an RK4 step of length 0)."""
        return self.step(y, 0.0)[1]

    # -- one phase ----------------------------------------------------------------------------
    def phase(
        self,
        y0: np.ndarray,
        step: int,
        sampler: tuple[float, Callable[[np.ndarray], np.ndarray]] | None = None,
    ) -> Phase:
        """Walk from y0 to the plant's next impact. With ``sampler`` = (rate in Hz,
        sample), the observer sees ``sample(h(x))`` taken every 1/rate s and held."""
        aug, n = self.aug, self.aug.nx
        ground = aug.ground
        t_max = aug.max_step_time
        self._clip()
        if sampler is None:
            dt, per_call = self.dt, CHUNK
        else:
            rate, sample = sampler
            per_call = math.ceil(1.0 / (rate * self.dt) - 1e-9)
            dt = 1.0 / (rate * per_call)
        y = np.asarray(y0, dtype=float)
        first = self.probe(y)
        s0 = float(first.s[0, 0]) - ground
        # Blocks of rows (times, states, inputs, reactions), stacked once at the impact.
        ts: list = [np.zeros(1)]
        ys = [y[None, :]]
        us, grfs = [first.u[:, :1].T], [first.grf[:, :1].T]
        t = 0.0
        while True:
            held = None if sampler is None else sample(self.probe(y).y[:, 0])
            if held is None:
                Y, probe = self.advance(y, dt)
            else:
                Y, probe = self._steps(y, dt, held, per_call)
            if not np.all(np.isfinite(Y)):
                bad = int(np.argmin(np.all(np.isfinite(Y), axis=1)))
                raise IntegrationError(
                    "non-finite state in a fixed step", step=step, t=t + (bad + 1) * dt,
                    x=(Y[bad - 1] if bad else y)[:n],
                )  # fmt: skip
            s = probe.s[0] - ground
            s_prev = np.concatenate(([s0], s[:-1]))
            crossing = np.flatnonzero((s_prev > 0) & (s <= 0) & (probe.sigma[0] < 0))
            fallen = np.flatnonzero(probe.fall[0] > 0)
            end = crossing[0] if len(crossing) else len(s)
            if len(fallen) and fallen[0] < end:
                j = int(fallen[0])
                raise FallError(
                    "fall condition fall(x) > 0", step=step, t=t + (j + 1) * dt, x=Y[j, :n]
                )
            if len(crossing):
                j = int(crossing[0])
                base = y if j == 0 else Y[j - 1]
                tau = brentq(self._guard_gap, 0.0, dt, args=(base, held, ground),
                             xtol=1e-12, rtol=1e-12)  # fmt: skip
                y_minus, hit = self.step(base, tau, held)
                ts += [t + dt * np.arange(1, j + 1), [t + j * dt + tau]]
                ys += [Y[:j], y_minus[None, :]]
                us += [probe.u.T[:j], hit.u[:, :1].T]
                grfs += [probe.grf.T[:j], hit.grf[:, :1].T]
                return Phase(np.concatenate(ts), np.vstack(ys), np.vstack(us),
                             np.vstack(grfs), y_minus, aug.Delta(y_minus))  # fmt: skip
            ts.append(t + dt * np.arange(1, len(s) + 1))
            ys.append(Y)
            us.append(probe.u.T)
            grfs.append(probe.grf.T)
            t = float(ts[-1][-1])
            s0, y = float(s[-1]), Y[-1]
            if t >= t_max:
                raise NoImpactError(
                    f"no impact within max_step_time = {t_max:g}", step=step, t=t, x=y[:n]
                )

    def _guard_gap(
        self, h: float, base: np.ndarray, held: np.ndarray | None, ground: float
    ) -> float:
        """s(x) − ground one RK4 step of length h after ``base``."""
        return float(self.step(base, h, held)[1].s[0, 0]) - ground
