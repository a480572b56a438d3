"""Event-accurate simulation of an autonomous hybrid system over N steps.

Each continuous phase is integrated with an adaptive SciPy solver (DOP853 by default, tight
tolerances) stepping one accepted step at a time. After every step the switching function
is checked for a crossing from s > 0 to s ≤ 0; the crossing time is located on the solver's
dense output by Brent's method (~1e-13 in time at the default tolerances) and accepted as an
impact if σ < 0 there (a crossing with σ ≥ 0, e.g. foot scuffing at mid-stance, is
ignored). Then Δ is applied. A system that offers compiled solver steps (``solver_step``,
the observer loop on its own model) is stepped by :class:`CompiledDOP853`: the same method,
its twelve stages per step in one compiled call.

Where f has kinks (``Breaks``: w·x crossing given values), a system that can stretch (a
phase-constrained loop) is integrated one stretch between two breaks at a time, its
q_d pieces extended smoothly past the stretch's ends, each step that leaves the stretch
being cut where w·x reaches the break (Brent's method on the dense output); other systems
aim their solver steps at the predicted crossings.

Limits: a guard that is touched and left again within one solver step (grazing) is missed;
solver steps are therefore capped at a tenth of ``system.max_step_time``. A break crossed
and crossed back within one step is missed alike (its stages use the extended piece, which
errs by O(δθ³) on a C² q_d).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from scipy.integrate import DOP853, LSODA, RK45, DenseOutput, OdeSolver, Radau
from scipy.integrate._ivp import dop853_coefficients as dop
from scipy.integrate._ivp import rk as _rk
from scipy.optimize import brentq
from threadpoolctl import threadpool_limits

from .errors import FallError, IntegrationError, NoImpactError
from .numeric import HybridFlow, numeric
from .system import Breaks, HybridSystem

METHODS = {"DOP853": DOP853, "RK45": RK45, "LSODA": LSODA, "Radau": Radau}

#: Default tolerances: tight, because Poincaré Jacobians are checked by finite differences.
RTOL = 1e-12
ATOL = 1e-12

#: Most vector-field evaluations one phase may take before :class:`IntegrationError`. Bad
#: parameters can shrink the solver's steps towards 1e-19 s without the solver ever failing;
#: real phases take a few thousand evaluations (~12 per DOP853 step), so the cap leaves them
#: a wide margin and still ends a stuck phase within seconds.
MAX_EVALUATIONS = 200_000


@dataclass(frozen=True)
class Step:
    """One continuous phase followed by its impact.

    ``t`` holds absolute times of the solver's accepted steps and of the cuts where they
    reach a break (first = start of the phase, last = impact time) and ``x`` the states
    there (k×n); ``x_minus`` is the state at the impact and ``x_plus = Δ(x_minus)``.
    """

    index: int
    t: np.ndarray
    x: np.ndarray
    x_minus: np.ndarray
    x_plus: np.ndarray

    @property
    def duration(self) -> float:
        return float(self.t[-1] - self.t[0])


@dataclass(frozen=True)
class GuardHit:
    """Result of flowing one phase to the guard (internal to the hybrid layer)."""

    T: float
    y_minus: np.ndarray
    t: np.ndarray
    y: np.ndarray


class CompiledDOP853(DOP853):
    """SciPy's DOP853 whose twelve stages per step are one compiled call, ``stages(t, y, f,
    h)`` → (y_new, K) with K as ``DOP853.K`` (e.g. ``NumericSystem.augmented_step``): the
    step-size control is the usual one for an embedded pair (Hairer, Nørsett & Wanner I,
    §II.4) with SciPy's constants, so the steps are SciPy's to rounding; the error norm and
    the dense output are SciPy's own (the latter's three extra stages call ``fun``). Where
    a right-hand side costs tens of µs in C, SciPy's stage loop in Python costs as much
    again per stage."""

    t: float
    y: np.ndarray
    f: np.ndarray
    h_abs: float

    def __init__(self, fun, t0, y0, t_bound, *, stages: Callable, **options) -> None:
        super().__init__(fun, t0, y0, t_bound, **options)
        self._stages = stages

    def _step_impl(self) -> tuple[bool, str | None]:
        t, y, f = self.t, self.y, self.f
        min_step = 10 * abs(np.nextafter(t, self.direction * np.inf) - t)
        h_abs = min(max(self.h_abs, min_step), self.max_step)
        rejected = False
        while True:
            if h_abs < min_step:
                return False, self.TOO_SMALL_STEP
            t_new = t + self.direction * h_abs
            if self.direction * (t_new - self.t_bound) > 0:
                t_new = self.t_bound
            h = t_new - t
            h_abs = abs(h)
            y_new, self.K[:] = self._stages(t, y, f, h)
            scale = self.atol + np.maximum(np.abs(y), np.abs(y_new)) * self.rtol
            error = self._estimate_error_norm(self.K, h, scale)
            if error < 1:
                break
            h_abs *= max(_rk.MIN_FACTOR, _rk.SAFETY * error**self.error_exponent)
            rejected = True
        grow = _rk.MAX_FACTOR if error == 0 else _rk.SAFETY * error**self.error_exponent
        grow = min(grow, 1.0 if rejected else _rk.MAX_FACTOR)
        self.h_previous, self.y_old = h, y
        self.t, self.y, self.f, self.h_abs = t_new, y_new, self.K[-1].copy(), h_abs * grow
        return True, None


def flow_to_guard(
    num: HybridFlow,
    y0: np.ndarray,
    rhs: Callable[[float, np.ndarray, HybridFlow], np.ndarray],
    *,
    step: int = 0,
    t0: float = 0.0,
    method: str = "DOP853",
    rtol: float | np.ndarray = RTOL,
    atol: float | np.ndarray = ATOL,
    max_evaluations: int | None = None,
    compiled: bool = False,
) -> GuardHit:
    """Integrate ``rhs`` from ``y0`` until the state part ``y[:n]`` reaches the guard S.

    ``rhs(t, y, system)`` gets the system of the current segment: ``num`` itself, or for
    a system that can stretch (``num.can_stretch``, with breaks) the stretch between two
    breaks, which it must use in place of ``num``. ``y`` may carry more than the state (e.g.
    the variational matrix); only ``y[:n]`` is used for the guard and the fall check.
    Raises the named ``SimulationError``s; :class:`IntegrationError` too once the phase has
    taken more than ``max_evaluations`` (default :data:`MAX_EVALUATIONS`) evaluations of
    ``rhs``. ``compiled``: ``rhs`` is the segment system's own flow, so a system that offers
    compiled DOP853 steps (``solver_step``) is stepped by them (:class:`CompiledDOP853`).
    """
    cap = MAX_EVALUATIONS if max_evaluations is None else max_evaluations
    # Every right-hand side solves tiny (≤ 40×40) systems: BLAS threads only add overhead,
    # and on a busy 2-core machine they made a 9-DOF Jacobian 2.8× slower.
    with threadpool_limits(limits=1, user_api="blas"):
        phase = _PhaseIntegrator(num, rhs, step, t0, method, rtol, atol, cap, compiled)
        return phase.run(np.asarray(y0, dtype=float))


class _PhaseIntegrator:
    """One continuous phase, integrated segment by segment up to its impact.

    A segment is one solver run: for a system that can stretch, on one stretch between two
    breaks (its ``system``, extended smoothly past them, so no stage ever sees a kink) until
    a step leaves it; for one with other breaks, up to the next predicted break crossing;
    else up to ``t0 + max_step_time``. Each step is then checked for leaving the stretch
    (:meth:`cut_at_break`) and for crossing S (:meth:`locate_impact`), as SciPy's
    ``solve_ivp`` checks each step for its events.
    """

    def __init__(
        self,
        num: HybridFlow,
        rhs: Callable[[float, np.ndarray, HybridFlow], np.ndarray],
        step: int,
        t0: float,
        method: str,
        rtol: float | np.ndarray,
        atol: float | np.ndarray,
        cap: int,
        compiled: bool = False,
    ) -> None:
        self.num, self.rhs, self.step_number, self.t0 = num, rhs, step, t0
        self.compiled = compiled
        self.n = num.n
        self.t_max = num.max_step_time
        try:
            self.solver_cls = METHODS[method]
        except KeyError:
            raise ValueError(f"method: expected one of {sorted(METHODS)}, got {method!r}") from None
        self.method, self.rtol, self.atol, self.cap = method, rtol, atol, cap
        breaks = num.breaks
        # The breaks a stretching system's segments lie between, or those other systems'
        # segments aim at (at most one of the two is set).
        self.stretch_breaks = breaks if breaks is not None and num.can_stretch else None
        self.aimed_breaks = breaks if self.stretch_breaks is None else None
        self.t_end = t0 + self.t_max
        self.system: HybridFlow = num  # the current segment's system (its stretch)
        self.lo, self.hi = -np.inf, np.inf  # the current stretch's phase range
        self.evaluations = 0

    def vector_field(self, t: float, y: np.ndarray) -> np.ndarray:
        """``rhs`` on the current segment's system, counted against the cap; raises
        :class:`IntegrationError` past the cap and on a failed or non-finite evaluation."""
        return self._checked(t, y, 1, lambda: self.rhs(t, y, self.system))

    def _checked(self, t: float, y: np.ndarray, count: int, evaluate: Callable[[], object]):
        """``evaluate()``'s result, its ``count`` evaluations counted against the cap, and
        checked: :class:`IntegrationError` past the cap, on a failed evaluation and on a
        non-finite result (SciPy's step-size control loops forever on NaN)."""
        n = self.n
        self.evaluations += count
        if self.evaluations > self.cap:
            raise IntegrationError(
                f"integrator {self.method} gave up: {self.cap} vector-field evaluations in one "
                f"phase covered {t - self.t0:.3g} s without reaching the guard",
                step=self.step_number,
                t=t,
                x=y[:n],
            )
        try:
            out = evaluate()
        except (np.linalg.LinAlgError, FloatingPointError) as exc:
            raise IntegrationError(
                f"vector field: {exc}", step=self.step_number, t=t, x=y[:n]
            ) from None
        if not all(np.all(np.isfinite(v)) for v in (out if isinstance(out, tuple) else (out,))):
            raise IntegrationError("non-finite vector field", step=self.step_number, t=t, x=y[:n])
        return out

    def _compiled_step(self) -> Callable | None:
        """The current segment's compiled DOP853 step (t, y, f, h) → (y_new, K), counted and
        checked as :meth:`vector_field` is, where the system has one and ``rhs`` is its
        flow; else None."""
        offer = getattr(self.system, "solver_step", None) if self.compiled else None
        step = None if offer is None or self.method != "DOP853" else offer()
        if step is None:
            return None

        def checked(t: float, y: np.ndarray, f: np.ndarray, h: float):
            return self._checked(t, y, dop.N_STAGES, lambda: step(y, f, h))

        return checked

    def restart(
        self, t: float, y: np.ndarray, first_step: float | None = None, ahead: bool | None = None
    ) -> OdeSolver:
        """A solver for the segment from (t, y): pinned to the stretch y's phase moves into
        (``ahead``: increasing; by default the flow's direction), or whose last step ends on
        the next predicted break crossing. ``first_step``, the step size the last solver
        proposed before its segment's end clipped it, is clipped to this segment."""
        bound = self.t_end
        if self.stretch_breaks is not None:
            self._pin_stretch(self.stretch_breaks, y, ahead)
        elif self.aimed_breaks is not None:
            bound = min(bound, self._aim(self.aimed_breaks, t, y))
        options = {
            "rtol": self.rtol,
            "atol": self.atol,
            "max_step": self.t_max / 10,
            "first_step": None if first_step is None else min(first_step, bound - t),
        }
        stages = self._compiled_step()
        if stages is not None:
            return CompiledDOP853(self.vector_field, t, y, bound, stages=stages, **options)
        return self.solver_cls(self.vector_field, t, y, bound, **options)

    def _pin_stretch(self, breaks: Breaks, y: np.ndarray, ahead: bool | None) -> None:
        """Make the stretch y's phase moves into the current segment's system."""
        n, w = self.n, breaks.weights
        if ahead is None:
            ahead = w @ self.num.F(y[:n]) >= 0
        self.lo, self.hi = breaks.stretch(w @ y[:n], ahead=ahead)
        self.system = self.num.stretch(self.lo, self.hi)

    def _aim(self, breaks: Breaks, t: float, y: np.ndarray) -> float:
        """The end of a segment from (t, y) that is not pinned: the predicted break time."""
        # No prediction (no break ahead, turning back) or one below the resolution of t:
        # predict again after a maximal step, so later breaks are still stepped onto.
        t_break = _next_break_time(breaks, self.num, t, y[: self.n])
        if not t_break > t + 64 * np.spacing(abs(t) + 1.0):
            t_break = t + self.t_max / 10
        return t_break

    def advance(self, solver: OdeSolver) -> None:
        """One step of ``solver``; raises :class:`IntegrationError` where it fails or leaves
        the finite states."""
        message = solver.step()
        if solver.status == "failed" or not np.all(np.isfinite(solver.y)):
            raise IntegrationError(
                f"integrator {self.method} failed: {message or 'non-finite state'}",
                step=self.step_number,
                t=solver.t,
                x=solver.y[: self.n],
            )

    def cut_at_break(
        self, breaks: Breaks, solver: OdeSolver
    ) -> tuple[float, np.ndarray, DenseOutput | None, bool | None]:
        """Where the step just taken ends on its stretch, as (t, y, dense output or None,
        side): ``side`` None while it stays inside; where it leaves, whether the next stretch
        lies above the edge it crossed, with the step cut where the phase reaches that break
        (Brent's method on the dense output, which there is still that of the smooth
        extended flow)."""
        n, w = self.n, breaks.weights
        t_new, y_new = solver.t, solver.y
        phase = w @ y_new[:n]
        if self.lo <= phase <= self.hi:
            return t_new, y_new, None, None
        edge = self.hi if phase > self.hi else self.lo
        beyond = bool(phase > edge)
        dense = solver.dense_output()

        def gap(t: float) -> float:
            return w @ dense(t)[:n] - edge

        start_gap = gap(solver.t_old)
        if start_gap != 0.0 and (start_gap < 0.0) == beyond:
            t_new = brentq(gap, solver.t_old, solver.t, xtol=1e-15, rtol=1e-15)
            y_new = dense(t_new)
        # Otherwise the step began on the break (to rounding) and turned back across it at
        # once: it is kept whole (q_d is C² there, so the few stages past the break on the
        # extended piece err by O(δθ³)) and goes on beyond it.
        return t_new, y_new, dense, beyond

    def locate_impact(
        self, t_old: float, t_new: float, dense: DenseOutput
    ) -> tuple[float, np.ndarray] | None:
        """The impact in a step from ``t_old`` to ``t_new`` that crossed S downwards (s > 0
        to s ≤ 0): the crossing time by Brent's method on the dense output and the state
        there, or None where σ ≥ 0 there (a crossing that is no impact, e.g. a scuff)."""
        num, n = self.num, self.n

        def s_of_t(t: float) -> float:
            return num.s(dense(t)[:n])

        t_hit = brentq(s_of_t, t_old, t_new, xtol=1e-15, rtol=1e-15)
        y_hit = dense(t_hit)
        if num.s_sigma(y_hit[:n])[1] < 0.0:
            return t_hit, y_hit
        return None

    def run(self, y0: np.ndarray) -> GuardHit:
        """Integrate from (t0, y0) to the first impact, recording the accepted steps and
        their cuts; raises :class:`NoImpactError` at ``t0 + max_step_time`` and
        :class:`FallError` at the first recorded state that has fallen."""
        num, n = self.num, self.n
        solver = self.restart(self.t0, y0)
        h_next = None  # the step size the solver proposed before a segment end clipped it
        ts, ys = [self.t0], [solver.y.copy()]
        s_old = num.s(solver.y[:n])
        while True:
            if solver.status == "finished":
                if solver.t >= self.t_end:
                    raise NoImpactError(
                        f"no impact within max_step_time = {self.t_max:g}",
                        step=self.step_number,
                        t=solver.t,
                        x=solver.y[:n],
                    )
                solver = self.restart(solver.t, solver.y.copy(), h_next)
            self.advance(solver)
            if solver.status != "finished":
                h_next = getattr(solver, "h_abs", None)
            t_new, y_new, dense, beyond = solver.t, solver.y, None, None
            if self.stretch_breaks is not None:
                t_new, y_new, dense, beyond = self.cut_at_break(self.stretch_breaks, solver)
            s_new = num.s(y_new[:n])
            if s_old > 0.0 >= s_new:
                impact = self.locate_impact(solver.t_old, t_new, dense or solver.dense_output())
                if impact is not None:
                    ts.append(impact[0])
                    ys.append(impact[1])
                    return GuardHit(impact[0] - self.t0, impact[1], np.array(ts), np.array(ys))
            if num.fallen(y_new[:n]):
                raise FallError(
                    "fall condition fall(x) > 0", step=self.step_number, t=t_new, x=y_new[:n]
                )
            ts.append(t_new)
            ys.append(y_new.copy())
            s_old = s_new
            if beyond is not None:
                solver = self.restart(t_new, y_new.copy(), h_next, ahead=beyond)


def _next_break_time(breaks: Breaks, num: HybridFlow, t: float, x: np.ndarray) -> float:
    """When w·x next reaches a break value, predicted to second order along the flow; inf
    if it does not move towards one (the caller then predicts again later).

    A segment aims short of the break (by a tenth of the gap, at least 1e-4 of the break
    spacing) and the next, shorter, ones predict again, the error shrinking like the cube of
    the gap, until one lands on it: the step that straddles the kink then straddles it by a
    vanishing amount.
    """
    w, values = breaks.weights, breaks.values
    dx = num.F(x)
    eps = 1e-7 * (1 + float(np.linalg.norm(x))) / max(float(np.linalg.norm(dx)), 1e-300)
    b, rate = w @ x, w @ dx
    accel = w @ (num.F(x + eps * dx) - dx) / eps
    spacing = np.diff(values).min() if len(values) > 1 else 1.0
    if rate > 0:
        ahead = values[values > b + 1e-9 * spacing]
        if not len(ahead):
            return np.inf
        gap = ahead[0] - b
    elif rate < 0:
        behind = values[values < b - 1e-9 * spacing]
        if not len(behind):
            return np.inf
        gap = behind[-1] - b
    else:
        return np.inf
    margin = 1e-4 * spacing
    if abs(gap) > 2 * margin:
        gap -= np.sign(gap) * max(margin, 0.1 * abs(gap))
    # Smallest τ > 0 with b + rate τ + accel τ²/2 = b + gap (rate and gap share a sign).
    disc = rate**2 + 2 * accel * gap
    if disc < 0:
        return np.inf  # turns back before reaching it
    return t + 2 * gap / (rate + np.sign(rate) * np.sqrt(disc))


def simulate(
    system: HybridSystem | HybridFlow,
    x0: np.ndarray,
    steps: int,
    *,
    method: str = "DOP853",
    rtol: float = RTOL,
    atol: float = ATOL,
) -> list[Step]:
    """Simulate ``steps`` phases of an autonomous system from ``x0`` (start of a phase).

    Returns one :class:`Step` per phase. Raises :class:`NoImpactError`, :class:`FallError`
    or :class:`IntegrationError` (with step number, time and state) on failure.
    """
    if steps < 1:
        raise ValueError(f"steps: expected a positive number of steps, got {steps}")
    num = numeric(system)
    x = np.asarray(x0, dtype=float).reshape(-1)
    if x.shape != (num.n,):
        raise ValueError(f"x0: expected {num.n} states, got {x.size}")

    def rhs(_t: float, y: np.ndarray, system: HybridFlow) -> np.ndarray:
        return system.F(y)

    records: list[Step] = []
    t0 = 0.0
    for k in range(steps):
        hit = flow_to_guard(
            num, x, rhs, step=k, t0=t0, method=method, rtol=rtol, atol=atol, compiled=True
        )
        x_plus = num.Delta(hit.y_minus)
        records.append(Step(k, hit.t, hit.y, hit.y_minus.copy(), x_plus))
        t0 = float(hit.t[-1])
        x = x_plus
    return records
