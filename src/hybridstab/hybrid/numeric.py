"""Compiled numeric evaluators of an autonomous hybrid system and its first derivatives.

One :class:`NumericSystem` per :class:`HybridSystem` holds compiled F(x), the Jacobian
J(x) = ∂F/∂x, s and ∂s/∂x, σ, Δ and D(x) = ∂Δ/∂x (all exact, by CasADi AD), and the
optional fall condition. For a system with ``mechanics`` the flow and reset come from its
compiled pieces and LAPACK solves (see :mod:`.mechanics`) rather than from f and Δ.
The simulator and the Poincaré-map code use only the :class:`HybridFlow` interface, which
a :class:`NumericSystem` implements, and so does the plant-plus-observer loop
(``control.AugmentedLoop``) by composition of two of them.
"""

from __future__ import annotations

import contextlib
import copy
import dataclasses
import gc
import re
from collections.abc import Callable, Iterator
from typing import Protocol, Self, TypeVar, overload

import casadi as ca
import numpy as np
from scipy.integrate._ivp import dop853_coefficients as dop
from scipy.linalg.lapack import dgesv, dgetrf, dgetrs

from .compiled import compile_functions
from .mechanics import Mechanics, PhaseConstraints, PiecewiseReference, window_jet
from .system import Breaks, HybridSystem


class HybridFlow(Protocol):
    """What :func:`~.simulate.simulate`, :func:`~.poincare.poincare_map` and the
    along-orbit passes use of an autonomous hybrid system with state x (n,): the flow ẋ =
    F(x) and its Jacobian, the guard s(x) = 0 (crossed downwards where σ(x) < 0), the reset
    x⁺ = Δ(x⁻) and its Jacobian D, the fall check, the kinks of F (``breaks``, or None),
    and, where ``can_stretch``, the flow restricted to one stretch between two kinks."""

    n: int

    @property
    def max_step_time(self) -> float: ...

    @property
    def breaks(self) -> Breaks | None: ...

    @property
    def can_stretch(self) -> bool: ...

    def stretch(self, lo: float, hi: float) -> Self: ...

    def F(self, x: np.ndarray) -> np.ndarray: ...

    def FJ(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]: ...

    def Delta(self, x: np.ndarray) -> np.ndarray: ...

    def D(self, x: np.ndarray) -> np.ndarray: ...

    def s(self, x: np.ndarray) -> float: ...

    def s_sigma(self, x: np.ndarray) -> tuple[float, float]: ...

    def ds(self, x: np.ndarray) -> np.ndarray: ...

    def fallen(self, x: np.ndarray) -> bool: ...

    def saltation(self, x_minus: np.ndarray) -> np.ndarray: ...


def saltation(system: HybridFlow, x_minus: np.ndarray) -> np.ndarray:
    """Saltation matrix Π = I − F(x⁻) ∂s/∂x / (∂s/∂x F(x⁻)) of paper eq. (17)."""
    F = system.F(x_minus)
    ds = system.ds(x_minus)
    rate = float(ds @ F)
    if rate == 0.0:
        raise ValueError("saltation: the flow is tangent to the guard (ds/dx · F = 0)")
    return np.eye(system.n) - np.outer(F, ds) / rate


def _lu(A: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """LU factors of a small square matrix (LAPACK dgetrf). SciPy's ``lu_factor`` and
    ``lu_solve`` and NumPy's ``solve`` spend 10–20 µs on checks per call, against ~5 µs
    here, and the integrators' right-hand sides make several per evaluation."""
    lu, piv, info = dgetrf(A)
    if info > 0:
        raise np.linalg.LinAlgError("Singular matrix")
    return lu, piv


def _lu_solve(factors: tuple[np.ndarray, np.ndarray], b: np.ndarray) -> np.ndarray:
    return dgetrs(*factors, b)[0]


def _solve(A: np.ndarray, b: np.ndarray) -> np.ndarray:
    _, _, x, info = dgesv(A, b)
    if info > 0:
        raise np.linalg.LinAlgError("Singular matrix")
    return x


#: Compiled functions by the identity of the symbolic pieces they came from.
_COMPILED: dict[tuple[int, ...], tuple[tuple, dict]] = {}


@contextlib.contextmanager
def compiled_scope() -> Iterator[None]:
    """Forget, at the end of the block, the compiled functions it added to the process-wide
    table: the table keeps every system it compiled alive (it is keyed by the symbolic
    pieces' identities), which a process that builds a new system per task must not let
    grow. The libraries stay cached on disk."""
    before = set(_COMPILED)
    try:
        yield
    finally:
        for key in set(_COMPILED) - before:
            del _COMPILED[key]
        gc.collect()  # CasADi graphs sit in reference cycles


def cached_functions(sources: tuple, build: Callable[[], dict]) -> dict:
    """The compiled functions ``build()`` makes, once per process for the same ``sources``
    (objects whose identities key them; kept alive with the entry, so ids stay unique).
    :func:`compiled_scope` forgets entries added within it."""
    key = tuple(id(v) for v in sources)
    cached = _COMPILED.get(key)
    if cached is None:
        cached = _COMPILED[key] = (sources, build())
    return cached[1]


def _functions(system: HybridSystem) -> list[ca.Function]:
    """The CasADi functions a :class:`NumericSystem` compiles."""
    mech = system.mechanics
    x = ca.SX.sym("x", system.n)
    s = system.s(x)
    fns = [
        ca.Function("hs_s", [x], [s, system.sigma(x)]),
        ca.Function("hs_ds", [x], [ca.jacobian(s, x)]),
    ]
    if system.fall is not None:
        fns.append(ca.Function("hs_fall", [x], [system.fall(x)]))
    if system.nu:
        y = system.h(x)
        fns.append(ca.Function("hs_h", [x], [y, ca.jacobian(y, x)]))
    if mech is None:
        F = system.f(x)
        Delta = system.Delta(x)
        fns += [
            ca.Function("hs_F", [x], [F]),
            ca.Function("hs_FJ", [x], [F, ca.jacobian(F, x)]),
            ca.Function("hs_Delta", [x], [Delta]),
            ca.Function("hs_D", [x], [ca.jacobian(Delta, x)]),
        ]
    else:
        fns += mech.functions()
    return fns


def _constrained_solution(fns: dict[str, ca.Function], x: ca.MX, numbers: tuple,
                          jacobian: bool) -> tuple:  # fmt: skip
    """(A, w, R, ∂w/∂x) of the phase-constrained flow at x as MX: w = (q̈, u) from A w = b
    (``hs_pc``); with ``jacobian`` R = ∂(τ − B u)/∂x at that w and ∂w/∂x = −A⁻¹ [R; H ∂ν/∂x]
    (``hs_pc_x``), else None for both."""
    A, b = fns["hs_pc"](x, *numbers)
    w = ca.solve(A, b, "qr")
    if not jacobian:
        return A, w, None, None
    R, nu_x = fns["hs_pc_x"](x, w, *numbers)
    H = numbers[1]
    return A, w, R, ca.solve(A, -ca.vertcat(R, ca.mtimes(H, nu_x)), "qr")


def pc_linearization(fns: dict[str, ca.Function], plant: bool) -> ca.Function:
    """``hs_pc_fj(x, jet, H, c, k)`` → (F, J, u, ∂u/∂x) of a phase-constrained loop, and
    with ``plant`` ``hs_pc_lin`` → also Jp, the plant's ∂(f + g u)/∂x at the fixed u: from
    :func:`_constrained_solution`'s w and ∂w/∂x, F = (q̇, q̈), J = [0, I; ∂q̈/∂x] and Jp's
    rows −M⁻¹ R (M q̈ = B u − bias is A w = b's first block row, so the plant at the loop's
    own u has the loop's q̈ and M is A's first block). One MX
    function with the linear solves as QR nodes in C, where the numeric layer would
    otherwise make five calls and three LAPACK solves from Python."""
    x, jet, H, c, k = fns["hs_pc"].mx_in()
    nq = x.numel() // 2
    A, w, R, w_x = _constrained_solution(fns, x, (jet, H, c, k), jacobian=True)
    top = ca.horzcat(ca.MX.zeros(nq, nq), ca.MX.eye(nq))
    out = [ca.vertcat(x[nq:], w[:nq]), ca.vertcat(top, w_x[:nq, :]), w[nq:], w_x[nq:, :]]
    name = "hs_pc_fj"
    if plant:
        out.append(ca.vertcat(top, -ca.solve(A[:nq, :nq], R, "qr")))
        name = "hs_pc_lin"
    return ca.Function(name, [x, jet, H, c, k], [ca.densify(o) for o in out])


#: The saturation numbers (:func:`smooth_clip`'s lo, hi) of an input without limits: far
#: beyond any torque, so the clip's identity branch is taken and adds exactly zero.
NO_LIMIT = 1e30


def smooth_clip(u, lo, hi, width):
    """C¹ saturation of u into [lo, hi], element by element (CasADi SX or MX): u itself on
    [lo + width, hi − width], lo or hi beyond ``width`` past those ends, and a quadratic
    blend u ∓ z²/(4 width) between (z the distance past the end). With |lo|, |hi| at
    :data:`NO_LIMIT` it returns u exactly."""
    up, down = u - (hi - width), (lo + width) - u
    out = ca.if_else(up > 0, ca.if_else(up < 2 * width, u - up**2 / (4 * width), hi), u)
    return ca.if_else(down > 0, ca.if_else(down < 2 * width, u + down**2 / (4 * width), lo), out)


def clip_function(m: int) -> ca.Function:
    """``hs_clip(u, lo, hi, width)`` → :func:`smooth_clip` of m inputs, as one SX function
    (to be called on MX)."""
    u, lo, hi, width = (ca.SX.sym(name, m) for name in ("u", "lo", "hi", "width"))
    return ca.Function("hs_clip", [u, lo, hi, width], [smooth_clip(u, lo, hi, width)])


def no_limits(m: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(lo, hi, width) of m inputs that are never clipped (:data:`NO_LIMIT`)."""
    return np.full(m, -NO_LIMIT), np.full(m, NO_LIMIT), np.ones(m)


def saturated_flow(fns: dict[str, ca.Function]) -> ca.Function:
    """``hs_aug_sat(x, x̂, jet, H, c, k, L, lo, hi, width)`` → (ẋ, x̂̇): :func:`augmented_flow`'s
    loop with the applied input u_s = :func:`smooth_clip` (Γ(x̂), lo, hi, width) — the
    plant's M q̈ = B u_s − bias at x, and the observer told of u_s: x̂'s q̈ that of Γ(x̂)
    plus M(x̂)⁻¹ B(x̂) (u_s − Γ(x̂)), which is exactly zero where the clip is the identity."""
    dyn, h = fns["hs_dyn"], fns["hs_h"]
    xh, jet, H, c, k = fns["hs_pc"].mx_in()
    n = xh.numel()
    nq = n // 2
    m = H.size1()
    x = ca.MX.sym("x", n)
    L = ca.MX.sym("L", n, h.size_out(0)[0])
    lo, hi, width = (ca.MX.sym(name, m) for name in ("lo", "hi", "width"))
    A, w, _, _ = _constrained_solution(fns, xh, (jet, H, c, k), jacobian=False)
    u = w[nq:]
    applied = clip_function(m)(u, lo, hi, width)
    M, bias, B = dyn(x)
    qdd = ca.solve(M, ca.mtimes(B, applied) - bias, "qr")
    # A = [M, −B; …] at x̂, so M(x̂)⁻¹ B(x̂) (u_s − u) = −A₁₁⁻¹ A₁₂ (u_s − u).
    told = w[:nq] - ca.solve(A[:nq, :nq], ca.mtimes(A[:nq, nq:], applied - u), "qr")
    (y, _), (yh, _) = h(x), h(xh)
    out = [ca.vertcat(x[nq:], qdd), ca.vertcat(xh[nq:], told) + ca.mtimes(L, y - yh)]
    return ca.Function(
        "hs_aug_sat", [x, xh, jet, H, c, k, L, lo, hi, width], [ca.densify(o) for o in out]
    )


def augmented_flow(fns: dict[str, ca.Function], jacobian: bool = False) -> ca.Function:
    """``hs_aug(x, x̂, jet, H, c, k, L)`` → (ẋ, x̂̇) of the plant-plus-observer loop on this
    model (``control.AugmentedLoop``): u = Γ(x̂) from A w = b at x̂ (``hs_pc``), the plant
    M q̈ = B u − bias at x (``hs_dyn``), and x̂̇ = F(x̂) + L (h(x) − h(x̂)) (``hs_h``); the
    jet is q_d's at θ(x̂). With ``jacobian``, ``hs_aug_fj`` → also ∂(ẋ, x̂̇)/∂(x, x̂) =
    [[Jp, g ∂u/∂x̂], [L C(x), Ĵ − L C(x̂)]] (Jp the plant's Jacobian at the fixed u, from
    ``hs_dyn_x``; Ĵ and ∂u/∂x̂ from ``hs_pc_x`` as in :func:`pc_linearization`). One call
    where the loop would otherwise make five or more."""
    dyn, h = fns["hs_dyn"], fns["hs_h"]
    xh, jet, H, c, k = fns["hs_pc"].mx_in()
    n = xh.numel()
    x = ca.MX.sym("x", n)
    nq = n // 2
    L = ca.MX.sym("L", n, h.size_out(0)[0])
    _, w, _, w_x = _constrained_solution(fns, xh, (jet, H, c, k), jacobian)
    M, bias, B = dyn(x)
    qdd = ca.solve(M, ca.mtimes(B, w[nq:]) - bias, "qr")
    (y, C), (yh, Ch) = h(x), h(xh)
    out = [ca.vertcat(x[nq:], qdd), ca.vertcat(xh[nq:], w[:nq]) + ca.mtimes(L, y - yh)]
    if not jacobian:
        return ca.Function("hs_aug", [x, xh, jet, H, c, k, L], [ca.densify(o) for o in out])
    top = ca.horzcat(ca.MX.zeros(nq, nq), ca.MX.eye(nq))
    Jh = ca.vertcat(top, w_x[:nq, :])
    Jp = ca.vertcat(top, -ca.solve(M, fns["hs_dyn_x"](x, qdd, w[nq:]), "qr"))
    g_u = ca.vertcat(ca.MX.zeros(nq, n), ca.solve(M, ca.mtimes(B, w_x[nq:, :]), "qr"))
    J = ca.vertcat(ca.horzcat(Jp, g_u), ca.horzcat(ca.mtimes(L, C), Jh - ca.mtimes(L, Ch)))
    return ca.Function(
        "hs_aug_fj", [x, xh, jet, H, c, k, L], [ca.densify(ca.vertcat(*out)), ca.densify(J)]
    )


#: Pieces of q_d one compiled solver step sees, and their highest degree: a stretch
#: between two kinks spans two of a nominal orbit's degree-7 pieces (the knot between is a
#: smooth join); lower degrees are padded with zeros, and a stretch of another count or a
#: higher degree is stepped from Python.
STEP_PIECES = 2
STEP_DEGREE = 7


def augmented_steps(fns: dict[str, ca.Function], degree: int = STEP_DEGREE) -> ca.Function:
    """``hs_aug_rk(y, f, h, knots, coef, H, c, k, L, lo, hi, width)`` → (y_new, K): one
    step of the Dormand–Prince 8(5,3) pair (SciPy's DOP853 tableau) of
    :func:`saturated_flow`'s loop (:data:`NO_LIMIT` bounds: :func:`augmented_flow`'s, to
    the bit) from y = (x, x̂) with f = F(y) over h, in one call instead of twelve: K holds the
    stages as rows, the last F(y_new), as SciPy's ``DOP853.K``. q_d comes from
    :data:`STEP_PIECES` pieces of degree ≤ ``degree`` (``knots``; ``coef`` column k the piece
    from knots[k] in powers of θ − knots[k], entry i·nq + j the power i of coordinate j,
    as :func:`~.mechanics.window_jet` reads them), the end pieces extrapolating."""
    aug = saturated_flow(fns)
    xh0, jet0, H, c, k = fns["hs_pc"].mx_in()
    n, nq, order = xh0.numel(), xh0.numel() // 2, jet0.size1() - 1
    L = ca.MX.sym("L", n, fns["hs_h"].size_out(0)[0])
    bounds = [ca.MX.sym(name, H.size1()) for name in ("lo", "hi", "width")]
    theta = ca.SX.sym("theta")
    kn = ca.SX.sym("knots", STEP_PIECES + 1)
    co = ca.SX.sym("coef", (degree + 1) * nq, STEP_PIECES)
    jet = ca.Function("hs_step_jet", [theta, kn, co], [window_jet(theta, kn, co, nq, order)])
    y, f, h = ca.MX.sym("y", 2 * n), ca.MX.sym("f", 2 * n), ca.MX.sym("h")
    knots, coef = ca.MX.sym("knots", STEP_PIECES + 1), ca.MX.sym("coef", co.shape)

    def F(Y: ca.MX) -> ca.MX:
        xh = Y[n:]
        flows = aug(Y[:n], xh, jet(ca.dot(c, xh[:nq]), knots, coef), H, c, k, L, *bounds)
        return ca.vertcat(flows[0], flows[1])

    K = [f]
    for s in range(1, dop.N_STAGES):
        K.append(F(y + h * sum(float(a) * K[j] for j, a in enumerate(dop.A[s, :s]) if a)))
    y_new = y + h * sum(float(b) * K[j] for j, b in enumerate(dop.B) if b)
    K.append(F(y_new))
    return ca.Function(
        "hs_aug_rk",
        [y, f, h, knots, coef, H, c, k, L, *bounds],
        [ca.densify(y_new), ca.densify(ca.horzcat(*K).T)],
    )


def _composites(system: HybridSystem) -> list[Callable[[dict[str, ca.Function]], ca.Function]]:
    """Builders of the functions composed of :func:`_functions`' ones (for
    ``compile_functions``' ``composites``): a phase-constrained loop's one-call
    linearizations, and with sensors its plant-plus-observer flow."""
    mech = system.mechanics
    if mech is None or mech.constraints is None:
        return []
    builders: list[Callable[[dict[str, ca.Function]], ca.Function]] = [
        lambda fns: pc_linearization(fns, plant=False),
        lambda fns: pc_linearization(fns, plant=True),
    ]
    if system.nu:
        builders += [augmented_flow, lambda fns: augmented_flow(fns, jacobian=True),
                     saturated_flow]  # fmt: skip
        builders.append(augmented_steps)
    return builders


class Flow:
    """ẋ = F(x), its Jacobian and the input u(x), evaluated one way from compiled pieces
    (``fn``: :func:`compile_functions`' callables by name). :func:`flow_of` picks the
    kind a system needs."""

    def __init__(self, fn: dict, n: int) -> None:
        self._fn = fn
        self.n = n

    def F(self, x: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def FJ(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        raise NotImplementedError

    def control(self, x: np.ndarray) -> np.ndarray:
        return np.zeros(0)

    def _jacobian(self, nq: int, qdd_x: np.ndarray) -> np.ndarray:
        """J = [0, I; ∂q̈/∂x] of x = (q, q̇)."""
        J = np.zeros((self.n, self.n))
        J[:nq, nq:] = np.eye(nq)
        J[nq:] = qdd_x
        return J


class SymbolicFlow(Flow):
    """A system without mechanical structure: f and its AD Jacobian, compiled as they are."""

    def F(self, x: np.ndarray) -> np.ndarray:
        return self._fn["hs_F"](x)[0]

    def FJ(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return self._fn["hs_FJ"](x)


class OpenLoopFlow(Flow):
    """M q̈ = B u − bias with u = Γ(x) a symbolic feedback (or none): one LAPACK solve, and
    ∂q̈/∂x = −M⁻¹ ∂(τ − B u)/∂x at the current q̈."""

    def __init__(self, fn: dict, n: int, mech: Mechanics) -> None:
        super().__init__(fn, n)
        self.mech = mech

    def F(self, x: np.ndarray) -> np.ndarray:
        nq = self.mech.nq
        M, bias, Bu = self._fn["hs_flow"](x)
        return np.concatenate((x[nq:], _solve(M, Bu - bias)))

    def FJ(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        nq = self.mech.nq
        M, bias, Bu = self._fn["hs_flow"](x)
        lu = _lu(M)
        qdd = _lu_solve(lu, Bu - bias)
        J = self._jacobian(nq, -_lu_solve(lu, self._fn["hs_flow_x"](x, qdd)[0]))
        return np.concatenate((x[nq:], qdd)), J

    def control(self, x: np.ndarray) -> np.ndarray:
        if self.mech.feedback is None:
            return np.zeros(self.mech.B.size_out(0)[1])
        return np.array(self.mech.feedback(x)).ravel()


class OutputFlow(Flow):
    """Input–output linearization of outputs y(q): w = (q̈, u) from one linear system
    A w = b, and ∂w/∂x = A⁻¹ ∂(b − A w)/∂x at the current w."""

    def __init__(self, fn: dict, n: int, mech: Mechanics) -> None:
        super().__init__(fn, n)
        self.mech = mech

    def F(self, x: np.ndarray) -> np.ndarray:
        A, b = self._fn["hs_vc"](x)
        return np.concatenate((x[self.mech.nq :], _solve(A, b)[: self.mech.nq]))

    def FJ(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        nq = self.mech.nq
        A, b = self._fn["hs_vc"](x)
        lu = _lu(A)
        w = _lu_solve(lu, b)
        dw = _lu_solve(lu, self._fn["hs_vc_x"](x, w)[0])
        return np.concatenate((x[nq:], w[:nq])), self._jacobian(nq, dw[:nq])

    def control(self, x: np.ndarray) -> np.ndarray:
        A, b = self._fn["hs_vc"](x)
        return _solve(A, b)[self.mech.nq :]


class ConstrainedFlow(Flow):
    """Phase constraints (:class:`~.mechanics.PhaseConstraints`): w = (q̈, u) from
    A w = b assembled from the compiled pieces and the reference's jet at θ = c·q, and
    ∂w/∂x by the same implicit differentiation."""

    def __init__(self, fn: dict, n: int, mech: Mechanics, constraints: PhaseConstraints) -> None:
        super().__init__(fn, n)
        self.nq = mech.nq
        self.vc = constraints

    def w(self, x: np.ndarray) -> np.ndarray:
        """w = (q̈, u) at x."""
        A, b = self._fn["hs_pc"](x, *self._numbers(x))
        return _solve(A, b)

    def w_jacobian(self, x: np.ndarray):
        """(w, ∂w/∂x, the LU of A, the jet, ∂ν/∂x) at x."""
        numbers = self._numbers(x)
        A, b = self._fn["hs_pc"](x, *numbers)
        lu = _lu(A)
        w = _lu_solve(lu, b)
        dyn_x, nu_x = self._fn["hs_pc_x"](x, w, *numbers)
        # ∂(b − A w)/∂x at fixed w: −∂(τ − B u)/∂x on top, −H ∂ν/∂x below.
        R_x = -np.concatenate((dyn_x, self.vc.H @ nu_x))
        return w, _lu_solve(lu, R_x), lu, numbers[0], nu_x

    def F(self, x: np.ndarray) -> np.ndarray:
        return np.concatenate((x[self.nq :], self.w(x)[: self.nq]))

    def FJ(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return self.feedback_jacobian(x)[:2]

    def control(self, x: np.ndarray) -> np.ndarray:
        return self.w(x)[self.nq :]

    def feedback(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        w, nq = self.w(x), self.nq
        return np.concatenate((x[nq:], w[:nq])), w[nq:]

    def feedback_jacobian(
        self, x: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        return self._fn["hs_pc_fj"](x, *self._numbers(x))

    def linearization(
        self, x: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        return self._fn["hs_pc_lin"](x, *self._numbers(x))

    def augmented(
        self, x: np.ndarray, xh: np.ndarray, L: np.ndarray, bounds: tuple | None = None
    ) -> tuple[np.ndarray, ...]:
        if bounds is None:
            return self._sensed("hs_aug")(x, xh, *self._numbers(xh), L)
        return self._sensed("hs_aug_sat")(x, xh, *self._numbers(xh), L, *bounds)

    def augmented_jacobian(
        self, x: np.ndarray, xh: np.ndarray, L: np.ndarray
    ) -> tuple[np.ndarray, ...]:
        return self._sensed("hs_aug_fj")(x, xh, *self._numbers(xh), L)

    def augmented_step(self, L: np.ndarray, bounds: tuple | None = None) -> Callable | None:
        """(y, f, h) → (y_new, K) of :func:`augmented_steps` on this loop's q_d (its input
        clipped by ``bounds`` = (lo, hi, width), or not at all), or None where that is not
        :data:`STEP_PIECES` pieces of degree ≤ :data:`STEP_DEGREE`."""
        fn, ref = self._fn.get("hs_aug_rk"), self.vc.reference
        if fn is None or not isinstance(ref, PiecewiseReference):
            return None
        pieces, powers, nq = ref.coefficients.shape
        if pieces != STEP_PIECES or powers > STEP_DEGREE + 1:
            return None
        padded = np.zeros((pieces, STEP_DEGREE + 1, nq))
        padded[:, :powers] = ref.coefficients
        coef = padded.reshape(pieces, -1).T
        if bounds is None:
            bounds = no_limits(self.vc.H.shape[0])
        numbers = (ref.knots, coef, self.vc.H, self.vc.c, self.vc.gains, L, *bounds)
        return lambda y, f, h: fn(y, f, h, *numbers)

    def _sensed(self, name: str):
        if name not in self._fn:
            raise ValueError(f"{name}: the observer loop needs a model with sensors")
        return self._fn[name]

    def _numbers(self, x: np.ndarray) -> tuple[np.ndarray, ...]:
        """The constraints' numbers at x: q_d's jet at θ = c·q, H, c and the gains."""
        vc = self.vc
        return vc.reference.jet(float(vc.c @ x[: self.nq])), vc.H, vc.c, vc.gains

    def input_sensitivity(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(u, ∂u/∂ξ) at x, ξ = vec H: H enters A w = b only in the output rows H ν = 0,
        so ∂w/∂H_ab = −A⁻¹ e_(nq+a) ν_b, ν the full-coordinate residual at the solution."""
        numbers = self._numbers(x)
        A, b = self._fn["hs_pc"](x, *numbers)
        lu = _lu(A)
        w = _lu_solve(lu, b)
        nq, vc, jet = self.nq, self.vc, numbers[0]
        q, dq, ddq = x[:nq], x[nq:], w[:nq]
        rate = vc.c @ dq
        nu = (ddq - jet[1] * (vc.c @ ddq) - jet[2] * rate**2 + vc.k1 * (dq - jet[1] * rate)
              + vc.k0 * (q - jet[0]))  # fmt: skip
        columns = _lu_solve(lu, np.eye(len(w))[:, nq:])  # A⁻¹ e_(nq+a), a < m
        return w[nq:], -np.kron(nu[None, :], columns[nq:])  # column a + m b: ν_b A⁻¹ e_(nq+a)

    def sensitivity(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(G, ρ) of :meth:`NumericSystem.constraint_sensitivity`."""
        nq, m = self.nq, self.vc.H.shape[0]
        _, w_x, lu, jet, nu_x = self.w_jacobian(x)
        G = _lu_solve(lu, np.eye(nq + m)[:, nq:])[:nq]
        N = np.eye(nq) - np.outer(jet[1], self.vc.c)
        return G, nu_x + N @ w_x[:nq]


def flow_of(fn: dict, n: int, mech: Mechanics | None) -> Flow:
    """The flow a system's structure calls for."""
    if mech is None:
        return SymbolicFlow(fn, n)
    if mech.constraints is not None:
        return ConstrainedFlow(fn, n, mech, mech.constraints)
    if "hs_vc" in fn:
        return OutputFlow(fn, n, mech)
    return OpenLoopFlow(fn, n, mech)


class NumericSystem:
    """Fast numeric access to an autonomous hybrid system (see :func:`numeric`)."""

    def __init__(self, system: HybridSystem) -> None:
        system.require_autonomous("numeric evaluation")
        self.system = system
        self.n = system.n
        self.mech = system.mechanics
        # Systems that differ only in numeric data (phase constraints) share the compiled
        # functions; the key holds the CasADi functions themselves, so ids stay unique.
        sources: tuple[object, ...] = (system.s, system.sigma, system.fall, system.h)
        if self.mech is not None:
            sources += (self.mech.tau, self.mech.B, self.mech.K, self.mech.r)
            sources += (self.mech.feedback, self.mech.outputs, self.mech.constraints is None)
        else:
            sources += (system.f, system.Delta)
        label = re.sub(r"[^A-Za-z0-9_]+", "_", system.name).strip("_") or "system"
        self._fn = cached_functions(
            sources,
            lambda: compile_functions(_functions(system), label, composites=_composites(system)),
        )
        self._s = self._fn["hs_s"]
        self._fall = self._fn.get("hs_fall")
        self.flow = flow_of(self._fn, self.n, self.mech)

    @property
    def mechanics(self) -> Mechanics:
        """The system's mechanical structure (for the methods that need one)."""
        if self.mech is None:
            raise ValueError(f"{self.system.name}: not a mechanical system")
        return self.mech

    @property
    def constraints(self) -> PhaseConstraints:
        """The phase constraints of a phase-constrained loop."""
        vc = self.mechanics.constraints
        if vc is None:
            raise ValueError(f"{self.system.name}: has no phase constraints")
        return vc

    @property
    def can_stretch(self) -> bool:
        """Whether :meth:`stretch` applies: phase constraints whose q_d has ``between``."""
        vc = None if self.mech is None else self.mech.constraints
        return vc is not None and isinstance(vc.reference, PiecewiseReference)

    def stretch(self, lo: float, hi: float) -> NumericSystem:
        """This loop on lo ≤ θ ≤ hi (two kinks of q_d, or ±inf), with q_d's pieces there
        extended smoothly beyond: integrating up to a kink, no stage on its far side sees
        the Jacobian jump."""
        if not self.can_stretch:
            raise ValueError(f"stretch: {self.system.name} has no piecewise phase constraints")
        reference = self.constraints.reference
        if not isinstance(reference, PiecewiseReference):
            raise ValueError(f"stretch: {self.system.name}'s q_d has no pieces")
        return self.with_constraints(reference=reference.between(lo, hi))

    def with_constraints(self, **changes) -> NumericSystem:
        """This phase-constrained loop with some of its constraints' numbers changed (``H``,
        ``reference``, …), sharing the compiled functions: the numeric layer assembles the
        feedback from them, so nothing is rebuilt (``system`` keeps the original loop's
        symbolic f, which the numeric methods of a mechanical system do not use)."""
        vc = self.constraints
        other = copy.copy(self)
        other.mech = dataclasses.replace(
            self.mechanics, constraints=dataclasses.replace(vc, **changes)
        )
        other.flow = flow_of(self._fn, self.n, other.mech)
        return other

    @property
    def max_step_time(self) -> float:
        return self.system.max_step_time

    @property
    def breaks(self) -> Breaks | None:
        return self.system.breaks

    def output(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Measurements y = h(x) and C = ∂h/∂x (ν×n)."""
        return self._fn["hs_h"](x)

    def dyn(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(M(q), bias(q, q̇), B(q)) of M q̈ + bias = B u."""
        return self._fn["hs_dyn"](x)

    def constraint_sensitivity(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(G, ∂ν/∂x along the loop) for ∂J/∂H of a phase-constrained loop.

        With R(x, w, H) = b − A w = 0 defining w = (q̈, u), and on the orbit (ν = 0, so
        ∂w/∂H = 0): ∂(∂q̈/∂x)/∂H_ij = −G[:, i] ρ[j, :], where G = (A⁻¹)[:nq, nq:] (nq×m) and
        ρ = ∂ν/∂x + N ∂q̈/∂x (nq×n) is the total derivative of ν(x, q̈(x)).
        """
        return self._constrained("constraint_sensitivity").sensitivity(x)

    def plant(self, x: np.ndarray, u: np.ndarray, jacobian: bool = False):
        """The open-loop flow f(x) + g(x) u at a given input; with ``jacobian`` also
        ∂/∂x at fixed u (n×n) and g(x) = ∂/∂u (n×m)."""
        nq = self.mechanics.nq
        M, bias, B = self._fn["hs_dyn"](x)
        if not jacobian:
            return np.concatenate((x[nq:], _solve(M, B @ u - bias)))
        lu = _lu(M)
        qdd = _lu_solve(lu, B @ u - bias)
        J = np.zeros((self.n, self.n))
        J[:nq, nq:] = np.eye(nq)
        J[nq:] = -_lu_solve(lu, self._fn["hs_dyn_x"](x, qdd, u)[0])
        g = np.zeros((self.n, B.shape[1]))
        g[nq:] = _lu_solve(lu, B)
        return np.concatenate((x[nq:], qdd)), J, g

    def control(self, x: np.ndarray) -> np.ndarray:
        """The input u the closed loop applies at x (empty for a passive system)."""
        return self.flow.control(x)

    def F(self, x: np.ndarray) -> np.ndarray:
        """Autonomous vector field F(x) (n,)."""
        return self.flow.F(x)

    def FJ(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """F(x) and its Jacobian J(x) = ∂F/∂x (n×n)."""
        return self.flow.FJ(x)

    def feedback(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(F, u) of a phase-constrained loop: the vector field and the input u = Γ(x)."""
        return self._constrained("feedback").feedback(x)

    def feedback_jacobian(
        self, x: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(F, ∂F/∂x, u, ∂u/∂x) of a phase-constrained loop: the vector field, the input
        u = Γ(x) and their Jacobians, from one linear solve."""
        return self._constrained("feedback_jacobian").feedback_jacobian(x)

    def linearization(
        self, x: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(F, ∂F/∂x, u, ∂u/∂x, Jp) of a phase-constrained loop in one call: those of
        :meth:`feedback_jacobian` and the plant's ∂(f + g u)/∂x at the fixed input u = Γ(x)
        (:meth:`plant`'s Jacobian there)."""
        return self._constrained("linearization").linearization(x)

    def augmented(
        self, x: np.ndarray, x_hat: np.ndarray, L: np.ndarray, bounds: tuple | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """(ẋ, x̂̇) of the plant-plus-observer loop whose plant is this model: ẋ = f(x) +
        g(x) Γ(x̂) with this loop's feedback Γ, x̂̇ = F(x̂) + L (h(x) − h(x̂)), in one call;
        with ``bounds`` = (lo, hi, width) the input applied, and told to the observer, is
        Γ(x̂) clipped by :func:`smooth_clip` (see :func:`saturated_flow`)."""
        return self._constrained("augmented").augmented(x, x_hat, L, bounds)  # type: ignore[return-value]

    def augmented_jacobian(
        self, x: np.ndarray, x_hat: np.ndarray, L: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """(F, ∂F/∂(x, x̂)) of :meth:`augmented`'s loop, F = (ẋ, x̂̇) stacked, in one call."""
        return self._constrained("augmented_jacobian").augmented_jacobian(  # type: ignore[return-value]
            x, x_hat, L
        )

    def augmented_step(self, L: np.ndarray, bounds: tuple | None = None) -> Callable | None:
        """One compiled solver step of :meth:`augmented`'s loop (with ``bounds`` as there),
        (y, f, h) → (y_new, K) (see :func:`augmented_steps`), or None where this loop's
        q_d has none (not a stretch of :data:`STEP_PIECES` pieces)."""
        return self._constrained("augmented_step").augmented_step(L, bounds)

    def input_sensitivity(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(u, ∂u/∂ξ (m × m·nq)) at x of a phase-constrained loop: the input Γ(x) and its
        derivative with respect to ξ = vec H at fixed x (one solve with A's LU)."""
        return self._constrained("input_sensitivity").input_sensitivity(x)

    def same_model(self, other: NumericSystem) -> bool:
        """Whether ``other`` evaluates the same compiled model (e.g. a stretch of this loop,
        or this loop with other constraint numbers)."""
        return self._fn is other._fn

    def _constrained(self, what: str) -> ConstrainedFlow:
        if not isinstance(self.flow, ConstrainedFlow):
            raise ValueError(f"{what}: {self.system.name} has no phase constraints")
        return self.flow

    # -- reset --------------------------------------------------------------------------------
    def _impact_solution(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        nq = self.mechanics.nq
        K, r = self._fn["hs_K"](x[:nq], x[nq:])
        return K, _solve(K, r)

    def Delta(self, x: np.ndarray) -> np.ndarray:
        mech = self.mech
        if mech is None:
            return self._fn["hs_Delta"](x)[0]
        _, z = self._impact_solution(x)
        return mech.Eq @ x[: mech.nq] + mech.Ez @ z

    def D(self, x: np.ndarray) -> np.ndarray:
        """Reset-map Jacobian D(x) = ∂Δ/∂x (n×n)."""
        mech = self.mech
        if mech is None:
            return self._fn["hs_D"](x)[0]
        nq = mech.nq
        K, z = self._impact_solution(x)
        dz = _solve(K, self._fn["hs_K_x"](x[:nq], x[nq:], z)[0])
        D = mech.Ez @ dz
        D[:, :nq] += mech.Eq
        return D

    def s_sigma(self, x: np.ndarray) -> tuple[float, float]:
        """Switching function s(x) and feasibility σ(x)."""
        s, sigma = self._s(x)
        return float(s[0]), float(sigma[0])

    def s(self, x: np.ndarray) -> float:
        return float(self._s(x)[0][0])

    def ds(self, x: np.ndarray) -> np.ndarray:
        """∂s/∂x as a 1-D array (n,)."""
        return self._fn["hs_ds"](x)[0].reshape(-1)

    def fallen(self, x: np.ndarray) -> bool:
        return self._fall is not None and float(self._fall(x)[0][0]) > 0.0

    def saltation(self, x_minus: np.ndarray) -> np.ndarray:
        """Saltation matrix Π of paper eq. (17) (:func:`saltation`)."""
        return saltation(self, x_minus)


FlowT = TypeVar("FlowT", bound=HybridFlow)


@overload
def numeric(system: HybridSystem) -> NumericSystem: ...


@overload
def numeric(system: FlowT) -> FlowT: ...


def numeric(system):
    """The (cached) :class:`NumericSystem` of an autonomous ``system``; a system that is
    numeric already (a :class:`HybridFlow`, e.g. an observer-augmented loop) is returned
    as it is."""
    if not isinstance(system, HybridSystem):
        return system
    cached = system.__dict__.get("_numeric")
    if cached is None:
        cached = NumericSystem(system)
        object.__setattr__(system, "_numeric", cached)
    return cached
