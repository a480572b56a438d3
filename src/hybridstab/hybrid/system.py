"""The single-phase hybrid system Σ = (f, g, h, Δ, s, σ) of paper eq. (1).

    ẋ = f(x) + g(x) u        while x⁻ ∉ S
    y = h(x)
    x⁺ = Δ(x⁻)               when  x⁻ ∈ S = {x : s(x) = 0, σ(x) < 0}

Every piece is a CasADi ``Function`` of the state alone, so exact Jacobians come by
automatic differentiation. Conventions used by the simulator (``hybrid.simulate``):

* during the flow s(x) > 0; an impact happens where s crosses zero from above while
  σ(x) < 0 (for walkers: swing-foot height reaches the ground with the foot in front);
* an optional ``fall`` function reports a fall when fall(x) > 0 (e.g. hip below the
  ground); the simulator stops with :class:`~hybridstab.hybrid.errors.FallError`.

The state dimension n is read from f, the input dimension m from g (m = 0 for passive
or closed-loop systems) and the output dimension ν from h.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import casadi as ca
import numpy as np

from .errors import HybridSystemError
from .mechanics import Mechanics, PhaseConstraints


def _shape(fn: ca.Function, i: int) -> tuple[int, int]:
    return tuple(fn.size_out(i))  # type: ignore[return-value]


def _check_function(name: str, fn: object, n: int, shape: tuple[int, int]) -> None:
    if not isinstance(fn, ca.Function):
        raise HybridSystemError(f"{name}: expected a casadi.Function of x, got {type(fn).__name__}")
    if fn.n_in() != 1:
        raise HybridSystemError(
            f"{name}: expected exactly one input (the state x), got {fn.n_in()}"
        )
    if fn.n_out() != 1:
        raise HybridSystemError(f"{name}: expected exactly one output, got {fn.n_out()}")
    if tuple(fn.size_in(0)) != (n, 1):
        raise HybridSystemError(
            f"{name}: expected input x of shape ({n}, 1) (n read from f), "
            f"got {tuple(fn.size_in(0))}"
        )
    if _shape(fn, 0) != shape:
        raise HybridSystemError(f"{name}: expected output of shape {shape}, got {_shape(fn, 0)}")


@dataclass(frozen=True, eq=False)
class Breaks:
    """Where the flow is not smooth: f is smooth except where the linear phase w·x crosses
    one of ``values`` (e.g. the knots of a piecewise-polynomial virtual constraint in θ).

    The simulator ends its solver steps on these crossings instead of stepping across them:
    high-order steps straddling a kink need tiny step sizes to meet tight tolerances.
    """

    weights: np.ndarray
    values: np.ndarray

    def __post_init__(self) -> None:
        w = np.asarray(self.weights, dtype=float)
        v = np.asarray(self.values, dtype=float)
        if w.ndim != 1 or not np.all(np.isfinite(w)):
            raise HybridSystemError(f"breaks: weights: expected a finite vector, got {w.shape}")
        if v.ndim != 1 or not np.all(np.isfinite(v)) or np.any(np.diff(v) <= 0):
            raise HybridSystemError("breaks: values: expected strictly increasing finite values")
        object.__setattr__(self, "weights", w)
        object.__setattr__(self, "values", v)

    def stretch(self, phase: float, ahead: bool = True) -> tuple[float, float]:
        """The break values (lo, hi) around ``phase`` = w·x, ±inf past the first and last;
        at a break (to rounding), the stretch the phase moves into (``ahead``: increasing)."""
        values = self.values
        slack = 1e-9 * (np.diff(values).min() if len(values) > 1 else 1.0)
        k = int(np.searchsorted(values, phase + slack if ahead else phase - slack))
        return (values[k - 1] if k > 0 else -np.inf, values[k] if k < len(values) else np.inf)


@dataclass(frozen=True, eq=False)
class HybridSystem:
    """Σ of paper eq. (1); every field a ``casadi.Function`` of x (n×1).

    ============  ===============  ===============================================
    field         output shape     meaning
    ============  ===============  ===============================================
    ``f``         n×1              drift vector field
    ``g``         n×m              input vector fields (m = 0 allowed)
    ``h``         ν×1              measurements y = h(x) (ν = 0 allowed)
    ``Delta``     n×1              reset map x⁺ = Δ(x⁻)
    ``s``         1×1              switching function, S = {s = 0, σ < 0}
    ``sigma``     1×1              feasibility of switching, σ(x) < 0
    ``fall``      1×1 or None      fall(x) > 0 means the system has failed
    ============  ===============  ===============================================

    ``max_step_time`` bounds the duration of one continuous phase: a simulation that has
    not reached the guard by then stops with ``NoImpactError``. ``mechanics`` optionally
    gives the Lagrangian structure behind f, g and Δ (see :mod:`.mechanics`); the numeric
    layer then evaluates them and their Jacobians by linear solves instead of compiling
    the symbolic ones. Both describe the same system; the tests check that they agree.
    ``breaks`` optionally says where f is not smooth (see :class:`Breaks`).
    """

    f: ca.Function
    g: ca.Function
    h: ca.Function
    Delta: ca.Function
    s: ca.Function
    sigma: ca.Function
    fall: ca.Function | None = None
    state_names: tuple[str, ...] = field(default=())
    name: str = "hybrid system"
    max_step_time: float = 10.0
    mechanics: Mechanics | None = None
    breaks: Breaks | None = None

    def __post_init__(self) -> None:
        for label in ("f", "g", "h"):
            fn = getattr(self, label)
            if not isinstance(fn, ca.Function) or fn.n_in() != 1 or fn.n_out() != 1:
                raise HybridSystemError(
                    f"{label}: expected a casadi.Function of the state x with one output"
                )
        n, cols = self.f.size_in(0)
        if n < 1 or cols != 1:
            raise HybridSystemError(
                f"f: expected a column-vector input x of shape (n, 1), got {(n, cols)}"
            )
        _check_function("f", self.f, n, (n, 1))
        _check_function("g", self.g, n, (n, _shape(self.g, 0)[1]))
        _check_function("h", self.h, n, (_shape(self.h, 0)[0], 1))
        _check_function("Delta", self.Delta, n, (n, 1))
        _check_function("s", self.s, n, (1, 1))
        _check_function("sigma", self.sigma, n, (1, 1))
        if self.fall is not None:
            _check_function("fall", self.fall, n, (1, 1))
        if not 0 < self.max_step_time < float("inf"):
            raise HybridSystemError(
                f"max_step_time: expected a positive finite time, got {self.max_step_time}"
            )
        if self.mechanics is not None and 2 * self.mechanics.nq != n:
            raise HybridSystemError(
                f"mechanics: expected {n // 2} coordinates for {n} states, got {self.mechanics.nq}"
            )
        if self.breaks is not None and self.breaks.weights.shape != (n,):
            raise HybridSystemError(
                f"breaks: weights: expected {n} entries (one per state), "
                f"got {self.breaks.weights.shape[0]}"
            )
        if self.state_names and len(self.state_names) != n:
            raise HybridSystemError(
                f"state_names: expected {n} names (one per state), got {len(self.state_names)}"
            )

    # -- dimensions ------------------------------------------------------------------------
    @property
    def n(self) -> int:
        """State dimension."""
        return int(self.f.size_in(0)[0])

    @property
    def m(self) -> int:
        """Input dimension (0 for an autonomous system)."""
        return int(_shape(self.g, 0)[1])

    @property
    def nu(self) -> int:
        """Output dimension ν."""
        return int(_shape(self.h, 0)[0])

    @property
    def is_autonomous(self) -> bool:
        return self.m == 0

    # -- construction ----------------------------------------------------------------------
    @classmethod
    def from_expressions(
        cls,
        x: ca.SX | ca.MX,
        *,
        f: ca.SX | ca.MX,
        g: ca.SX | ca.MX | None = None,
        h: ca.SX | ca.MX | None = None,
        Delta: ca.SX | ca.MX,
        s: ca.SX | ca.MX,
        sigma: ca.SX | ca.MX,
        fall: ca.SX | ca.MX | None = None,
        state_names: Sequence[str] = (),
        name: str = "hybrid system",
        max_step_time: float = 10.0,
        mechanics: Mechanics | None = None,
    ) -> HybridSystem:
        """Build Σ from symbolic expressions in the state symbol ``x`` (n×1).

        ``g`` defaults to no inputs (n×0) and ``h`` to no outputs.
        """
        if x.size2() != 1 or not x.is_valid_input():
            raise HybridSystemError(f"x: expected a column vector of symbols, got shape {x.shape}")
        n = x.size1()
        sym = type(x)
        g = sym(n, 0) if g is None else g
        h = sym(0, 1) if h is None else h

        def fn(label: str, expr: ca.SX | ca.MX) -> ca.Function:
            inputs: list[Any] = [x]  # x's kind, SX or MX, as the outputs'
            outputs: list[Any] = [ca.densify(expr)]
            return ca.Function(label, inputs, outputs, ["x"], [label])

        return cls(
            f=fn("f", f),
            g=fn("g", g),
            h=fn("h", h),
            Delta=fn("Delta", Delta),
            s=fn("s", s),
            sigma=fn("sigma", sigma),
            fall=None if fall is None else fn("fall", fall),
            state_names=tuple(state_names),
            name=name,
            max_step_time=max_step_time,
            mechanics=mechanics,
        )

    def closed_loop(self, feedback: ca.Function, name: str | None = None) -> HybridSystem:
        """Σ_ξ^cl of paper eq. (4): the autonomous system with u = Γ(x) substituted."""
        _check_function("feedback", feedback, self.n, (self.m, 1))
        x = ca.SX.sym("x", self.n)
        f_cl = self.f(x) + ca.mtimes(self.g(x), feedback(x))
        return self._autonomous(
            ca.Function("f", [x], [ca.densify(f_cl)], ["x"], ["f"]),
            name or f"{self.name} (closed loop)",
            None if self.mechanics is None else self.mechanics.with_feedback(feedback),
        )

    def io_linearized(
        self, outputs: ca.Function, k0: float, k1: float, name: str | None = None
    ) -> HybridSystem:
        """The closed loop under input–output linearization of y = outputs(q) (paper eq. 6,
        relative degree 2): ÿ + k1 ẏ + k0 y = 0. Needs ``mechanics``; f is built with an MX
        linear solve (exact, for AD), the numeric layer uses the implicit structure."""
        if self.mechanics is None:
            raise HybridSystemError("io_linearized: the system has no mechanics structure")
        mech = self.mechanics.with_outputs(outputs, k0, k1)
        nq = mech.nq
        xs = ca.SX.sym("x", self.n)
        A, b, _ = mech.io_linearization(
            xs[:nq], xs[nq:], ca.SX.sym("qdd", nq), ca.SX.sym("u", self.m)
        )
        Ab = ca.Function("Ab", [xs], [A, b])
        x = ca.MX.sym("x", self.n)
        A_mx, b_mx = Ab(x)
        w = ca.solve(A_mx, b_mx)
        return self._autonomous(
            ca.Function("f", [x], [ca.vertcat(x[nq:], w[:nq])], ["x"], ["f"]),
            name or f"{self.name} (io-linearized)",
            mech,
        )

    def phase_constrained(
        self, constraints: PhaseConstraints, name: str | None = None
    ) -> HybridSystem:
        """The closed loop under input–output linearization of z = H (q − q_d(c·q)) (paper
        eqs. 6 and 31). The numeric layer assembles the feedback from the robot's compiled
        dynamics and the constraints' numbers, so changing H, the gains or q_d compiles
        nothing; f is the same loop built symbolically (exact, for checks and AD)."""
        if self.mechanics is None:
            raise HybridSystemError("phase_constrained: the system has no mechanics structure")
        base = self.mechanics.open_loop
        mech = base.with_constraints(constraints)
        nq = mech.nq
        q = ca.SX.sym("q", nq)
        outputs = ca.Function("z", [q], [constraints.outputs(q)])
        symbolic = base.with_outputs(outputs, constraints.k0, constraints.k1)
        xs = ca.SX.sym("x", self.n)
        A, b, _ = symbolic.io_linearization(
            xs[:nq], xs[nq:], ca.SX.sym("qdd", nq), ca.SX.sym("u", self.m)
        )
        x = ca.MX.sym("x", self.n)
        A_mx, b_mx = ca.Function("Ab", [xs], [A, b])(x)
        w = ca.solve(A_mx, b_mx)
        return self._autonomous(
            ca.Function("f", [x], [ca.vertcat(x[nq:], w[:nq])], ["x"], ["f"]),
            name or f"{self.name} (phase constraints)",
            mech,
        )

    def _autonomous(self, f: ca.Function, name: str, mechanics: Mechanics | None) -> HybridSystem:
        """This system with drift ``f``, no inputs, and everything else kept."""
        x = ca.SX.sym("x", self.n)
        g = ca.Function("g", [x], [ca.SX(self.n, 0)], ["x"], ["g"])
        return dataclasses.replace(self, f=f, g=g, name=name, mechanics=mechanics)

    def require_autonomous(self, what: str) -> None:
        if not self.is_autonomous:
            raise HybridSystemError(
                f"{what}: {self.name} has {self.m} inputs; close the loop first with "
                "system.closed_loop(feedback)"
            )
