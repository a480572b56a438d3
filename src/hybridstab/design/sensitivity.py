"""A11(ξ), A22(η) along the fixed orbit, and their exact first-order sensitivities.

By the invariance condition (Assumption 3) the orbit 𝒪, x*, Π11 and D11 do not move with
(ξ, η), so (paper eqs. 22 and 24)

    A11(ξ) = Π11 Φ11(T*, ξ) D11 (restricted to T_x*S: 17×17),  A22(η) = Φ22(T*, η) D11,

with Φ11̇ = J11(t, ξ) Φ11 and Φ22̇ = J22(t, η) Φ22 along φ*(t), J11 = ∂(f + gΓ)/∂x and
J22 = ∂(f + g u*)/∂x − L(η) ∂h/∂x (paper eq. 20). Both are integrated piece by piece between
the times where θ crosses a knot of q_d (the integrands' kinks) with DOP853 and dense output.

Exact sensitivities (not finite differences of the map): for a parameter p of J,

    ∂Φ(T*)/∂p = ∫₀^T* Φ(T*, s) ∂J/∂p(s) Φ(s, 0) ds,

with Φ(T*, s) = Ψ(s) from the adjoint Ψ̇ = −Ψ J, Ψ(T*) = I, integrated backwards (well
posed where the forward flow contracts, unlike Φ(T*) Φ(s)⁻¹), and the integral by
Gauss–Legendre quadrature on each piece, subdivided so that every sub-piece spans at most
``STIFF_SPAN`` time constants of J (its largest eigenvalue modulus at the piece's start;
8 nodes: ~1e-13 relative quadrature error for an exponential over 4 time constants).
∂J/∂p is rank one for every parameter:

* controller, ξ = vec H: ∂J11/∂H_ij = [0; −G[:, i] ρ[j, :]]
  (see ``NumericSystem.constraint_sensitivity``);
* observer, L0_kl: ∂J22/∂L0_kl = −(1/ε) e_k C[l, :], C = ∂h/∂x; and
  ∂/∂ε = −(1/ε) Σ_kl L0_kl ∂/∂L0_kl because L depends on L0/ε only.

So all 54 (resp. 270) sensitivities come from outer products of a few vectors at the nodes.
Accuracy: set by the integration tolerance (``tol``, Φ and Ψ relative) and holds while J22
stays within ~1/tol of the orbit's time scale; for very high gains (ε → 0) the adjoint
becomes stiff and the tolerance, not the method, limits it.
"""

from __future__ import annotations

import dataclasses
import itertools
import time
from dataclasses import dataclass, field

import numpy as np
from numpy.polynomial.legendre import leggauss
from scipy.integrate import solve_ivp
from threadpoolctl import threadpool_limits

from ..control.constraints import ControlError, NominalOrbit, selector, unvec, vec
from ..control.observer import ObserverGain
from ..hybrid import numeric
from ..hybrid.poincare import tangent_lift

#: Gauss–Legendre nodes per sub-piece.
GL_NODES = 8
#: Forward passes kept (the last ones, e.g. one kick and one observer pass of a design).
KEPT_PASSES = 2
#: The most time constants of J (h max |eig J|) one quadrature sub-piece may span.
STIFF_SPAN = 4.0
#: Stretches of the step in :meth:`OrbitLinearization.error_segments`.
ERROR_SEGMENTS = 16


class PassError(RuntimeError):
    """An along-orbit pass could not be integrated (the integrator gave up, e.g. on the
    diverging variational equation of a wild trial point)."""


@dataclass
class Pass:
    """One integration along the orbit: per piece, a dense solution of the stacked states."""

    pieces: list = field(default_factory=list)
    seconds: float = 0.0
    blocks: list[str] = field(default_factory=list)
    loops: list = field(default_factory=list)

    def __call__(self, t: float, k: int) -> np.ndarray:
        return self.pieces[k].sol(t)


@dataclass(frozen=True)
class ControllerJacobian:
    """A11(ξ) restricted to T_x*S ((n−1)×(n−1)) and, when asked, the stack ``dA11[r]`` =
    ∂A11/∂ξ_r; with ``inputs`` V (n × c), also the input matrix ``B`` = liftᵀ Π Φ11 D V
    ((n−1) × c, the next section's deviation per unit of each column of V added to the
    pre-impact state) and ``dB[r]`` = ∂B/∂ξ_r. Times in seconds."""

    A11: np.ndarray
    dA11: np.ndarray | None = None
    timings: dict[str, float] = field(default_factory=dict)
    B: np.ndarray | None = None
    dB: np.ndarray | None = None


@dataclass(frozen=True)
class ObserverJacobian:
    """A22(η) (n×n) and, when asked, the stack ``dA22[r]`` = ∂A22/∂η_r. Times in seconds."""

    A22: np.ndarray
    dA22: np.ndarray | None = None
    timings: dict[str, float] = field(default_factory=dict)


@dataclass(frozen=True)
class KickJacobian:
    """The kick K(ξ, η) and A22(η) (n×n) and, when asked, the stacks ``dK[r]`` = ∂K/∂η_r
    and ``dA22[r]`` = ∂A22/∂η_r. Times in seconds."""

    A22: np.ndarray
    K: np.ndarray
    dA22: np.ndarray | None = None
    dK: np.ndarray | None = None
    timings: dict[str, float] = field(default_factory=dict)


def computed(stack: np.ndarray | None, name: str) -> np.ndarray:
    """``stack``, a sensitivity stack of a linearization; a ValueError naming it when that
    linearization was asked with ``sensitivities=False``."""
    if stack is None:
        raise ValueError(f"{name}: not computed (the linearization had sensitivities=False)")
    return stack


def spectral_radius(A: np.ndarray) -> float:
    return float(np.max(np.abs(np.linalg.eigvals(A))))


def dominant_eigenvalues(A: np.ndarray, count: int = 4) -> np.ndarray:
    ev = np.linalg.eigvals(A)
    return ev[np.argsort(-np.abs(ev), kind="stable")][:count]


class OrbitLinearization:
    """The along-orbit linearization of one gait (see the module docstring).

    ``tol``: relative and absolute tolerance of the state, Φ and Ψ integrations.
    """

    def __init__(self, nominal: NominalOrbit, tol: float = 1e-10) -> None:
        self.nominal = nominal
        self.tol = tol
        robot = nominal.robot
        self.nq, self.n, self.m = robot.nq, robot.n, robot.m
        self.H0 = selector(robot)
        base = self._base = numeric(nominal.closed_loop(self.H0))
        self.nu = base.system.nu
        x_star = nominal.x_star
        self.lift = tangent_lift(base, x_star)
        self.D = base.D(x_star)
        self.x0 = base.Delta(x_star)
        self.edges = self._piece_edges()
        # Per piece, q_d's polynomials between its ends, extrapolated: a stage a rounding
        # error past a kink would otherwise see J jump, and the integrator would reject and
        # shrink its steps onto the kinks.
        theta = self.nominal.dense.sol(self.edges)[: self.nq].T @ nominal.c
        self.stretches = list(itertools.pairwise(theta))
        # The last forward passes: a design's true-ρ check at a trial point is the forward
        # pass of the next iteration's sensitivities there (about a third of its cost).
        self._kept: dict[bytes, Pass] = {}

    def _piece_edges(self) -> np.ndarray:
        """0, the times θ(t) crosses the loop's kinks, and T*."""
        nom = self.nominal
        sol = nom.dense
        theta = sol.y[: self.nq].T @ nom.c
        knots = nom.kinks
        inner = knots[(knots > theta[0]) & (knots < theta[-1])]
        return np.array([0.0, *(sol.when(nom.c, value) for value in inner), nom.period])

    def _loops(self, H: np.ndarray | None) -> list:
        """The closed loop at H (H0 if None), one copy per piece with its stretch of q_d
        (numeric copies of the H0 loop: building a loop symbolically costs far more)."""
        loop = self._base
        if H is not None:
            H = np.array(H, dtype=float)  # a copy: kept passes must not change with the caller's
            if H.shape != self.H0.shape:
                raise ControlError(f"H: expected shape {self.H0.shape} (m × nq), got {H.shape}")
            loop = loop.with_constraints(H=H)
        return [loop.stretch(lo, hi) for lo, hi in self.stretches]

    def forget(self) -> None:
        """Drop the kept forward passes (for timing a pass from scratch)."""
        self._kept.clear()

    # -- the forward and backward passes ---------------------------------------------------
    def _jacobians(self, loop, x: np.ndarray, gain: ObserverGain | None, closed: bool = True):
        """(F, J11, J22, Jp) at x on the orbit (J22 and Jp None without a gain, J11 None
        unless ``closed``); Jp is the plant's ∂(f + g u*)/∂x at the fixed input, so
        Jp − J11 = −g ∂Γ/∂x is how an estimation error e (x̂ = x − e) drives the plant."""
        if gain is None:
            return (*loop.feedback_jacobian(x)[:2], None, None) if closed else (
                loop.F(x), None, None, None)  # fmt: skip
        F, J11, _, _, Jp = loop.linearization(x)
        return F, J11 if closed else None, Jp - gain.L @ loop.output(x)[1], Jp

    def _forward(self, H: np.ndarray | None, gain: ObserverGain | None, kick: bool = False) -> Pass:
        """x, Φ11 (if H is given and not ``kick``), Φ22 (if gain is given) and, with
        ``kick``, Φ12 of the (x, e) loop: Φ12̇ = J11 Φ12 + (Jp − J11) Φ22, Φ12(0) = 0."""
        key = b"".join(
            b"-" if v is None else np.ascontiguousarray(v, dtype=float).tobytes()
            for v in (H, None if gain is None else gain.eta)
        ) + (b"kick" if kick else b"")
        if key in self._kept:
            return dataclasses.replace(self._kept[key], seconds=0.0)  # reused: no time spent
        n = self.n
        loops = self._loops(H)
        blocks = [
            b
            for b, on in (
                ("11", H is not None and not kick), ("22", gain is not None), ("12", kick)
            )
            if on
        ]  # fmt: skip

        closed = blocks != ["22"]  # J11 is needed

        def rhs(_t: float, y: np.ndarray, piece: int) -> np.ndarray:
            F, J11, J22, Jp = self._jacobians(loops[piece], y[:n], gain, closed)
            out = [F]
            Phi = {
                b: y[n + k * n * n : n + (k + 1) * n * n].reshape(n, n)
                for k, b in enumerate(blocks)
            }
            for b in blocks:
                if b == "12":
                    out.append((J11 @ Phi["12"] + (Jp - J11) @ Phi["22"]).reshape(-1))
                else:
                    out.append(((J11 if b == "11" else J22) @ Phi[b]).reshape(-1))
            return np.concatenate(out)

        start_of = {"11": np.eye(n), "22": np.eye(n), "12": np.zeros((n, n))}
        y = np.concatenate([self.x0] + [start_of[b].reshape(-1) for b in blocks])
        result = Pass()
        start = time.perf_counter()
        step = None
        with threadpool_limits(limits=1, user_api="blas"):
            for k, (a, b) in enumerate(zip(self.edges[:-1], self.edges[1:], strict=True)):
                sol, step = self._piece(rhs, (a, b), y, k, step, "variational equation")
                result.pieces.append(sol)
                y = sol.y[:, -1]
        result.seconds = time.perf_counter() - start
        result.blocks, result.loops = blocks, loops
        self._kept = dict(list(self._kept.items())[-(KEPT_PASSES - 1) :]) | {key: result}
        return result

    def _piece(self, rhs, span: tuple[float, float], y: np.ndarray, k: int,
               step: float | None, what: str):  # fmt: skip
        """DOP853 with dense output over one piece (``span``, either direction) from the
        step size the previous piece reached: (solution, the step size to go on with, the
        larger of its last two steps, as the last is clipped to the piece's end). Why: a
        restart at each of the kinks would otherwise pay for the step-size selection and
        the rejected steps of a fresh start, a third of a pass's evaluations."""
        length = abs(span[1] - span[0])
        first = min(step, length) if step and length > 0 else None
        sol = solve_ivp(
            rhs, span, y, method="DOP853", rtol=self.tol, atol=self.tol, dense_output=True,
            args=(k,), first_step=first,
        )  # fmt: skip
        if sol.status != 0:
            raise PassError(f"{what} along the orbit: {sol.message}")
        return sol, float(np.abs(np.diff(sol.t))[-2:].max())

    def _final(self, fwd: Pass, block: str) -> np.ndarray:
        n = self.n
        k = fwd.blocks.index(block)
        y = fwd.pieces[-1].y[:, -1]
        return y[n + k * n * n : n + (k + 1) * n * n].reshape(n, n)

    def _saltation(self, fwd: Pass) -> np.ndarray:
        return fwd.loops[-1].saltation(fwd.pieces[-1].y[: self.n, -1])

    def _backward(self, fwd: Pass, block: str, gain: ObserverGain | None) -> Pass:
        """Ψ(s) = Φ(T*, s) for one block, on the forward pass's pieces; for block "12",
        the stacked [Ψ11, Ψ12, Ψ22] of the (x, e) loop: Ψ12̇ = −(Ψ11 (Jp − J11) + Ψ12 J22),
        Ψ12(T*) = 0."""
        n = self.n

        def rhs(t: float, y: np.ndarray, k: int) -> np.ndarray:
            x = fwd(t, k)[:n]
            _, J11, J22, Jp = self._jacobians(
                fwd.loops[k], x, None if block == "11" else gain, block != "22"
            )
            if block == "12":
                P11, P12, P22 = (y[i * n * n : (i + 1) * n * n].reshape(n, n) for i in range(3))
                return -np.concatenate(
                    (
                        (P11 @ J11).reshape(-1),
                        (P11 @ (Jp - J11) + P12 @ J22).reshape(-1),
                        (P22 @ J22).reshape(-1),
                    )
                )
            return -(y.reshape(n, n) @ (J11 if block == "11" else J22)).reshape(-1)

        psi = np.eye(n).reshape(-1)
        if block == "12":
            psi = np.concatenate((psi, np.zeros(n * n), psi))
        result = Pass(pieces=[None] * (len(self.edges) - 1))
        start = time.perf_counter()
        step = None
        with threadpool_limits(limits=1, user_api="blas"):
            for k in reversed(range(len(self.edges) - 1)):
                a, b = self.edges[k], self.edges[k + 1]
                sol, step = self._piece(rhs, (b, a), psi, k, step, "adjoint equation")
                result.pieces[k] = sol
                psi = sol.y[:, -1]
        result.seconds = time.perf_counter() - start
        return result

    def _nodes(self, fwd: Pass, gain: ObserverGain | None, block: str):
        """Quadrature nodes (piece, t, weight), sub-pieces sized by the stiffness of J."""
        base, weights = leggauss(GL_NODES)
        for k, (a, b) in enumerate(zip(self.edges[:-1], self.edges[1:], strict=True)):
            x = fwd(a, k)[: self.n]
            _, J11, J22, _ = self._jacobians(
                fwd.loops[k], x, None if block == "11" else gain, block != "22"
            )
            J = {"11": [J11], "22": [J22], "12": [J11, J22]}[block]
            rate = max(float(np.abs(np.linalg.eigvals(j)).max()) for j in J)
            sub = max(1, int(np.ceil((b - a) * rate / STIFF_SPAN)))
            cuts = np.linspace(a, b, sub + 1)
            for lo, hi in zip(cuts[:-1], cuts[1:], strict=True):
                half = (hi - lo) / 2
                for node, wt in zip(base, weights, strict=True):
                    yield k, lo + half * (node + 1), half * wt

    # -- public API -------------------------------------------------------------------------
    def ground_input(self) -> np.ndarray:
        """v = F(x*) / (∂s/∂x F(x*)): the first-order shift of the pre-impact state per metre
        the next foothold lies above the stance foot (the impact happens where s(x) = h, so
        the flow reaches it h / |ṡ| earlier, ṡ < 0). F and ṡ are the orbit's, which do not move with
        ξ. With ``inputs=v[:, None]``, :meth:`controller`'s B is the step-to-step map's
        input column of the ground height, B h the next section's deviation."""
        F = self._base.F(self.nominal.x_star)
        return F / float(self._base.ds(self.nominal.x_star) @ F)

    def first_reaction(
        self, H: np.ndarray, sensitivities: bool = True
    ) -> tuple[np.ndarray, np.ndarray | None]:
        """(R, ∂R/∂ξ) with δλ(0⁺)/(m g) = R δx⁻ to first order: the stance foot's reaction λ
        at the first instant of a step (per the robot's weight) after a pre-impact
        deviation δx⁻ of the closed loop at ξ = vec H; R is (3 × n), ∂R/∂ξ (m·nq, 3, n).
        λ = λ(q, q̇, q̈(x)) at x = x0 + D δx⁻; only q̈'s Jacobian moves with ξ (on the orbit
        ν = 0, see :meth:`NumericSystem.constraint_sensitivity`): ∂(∂q̈/∂x)/∂H_ij =
        −G[:, i] ρ[j, :]. Why: the walks' falls are the contact check failing, mostly in
        the first instants of a step, where the virtual constraints' correction of a
        section deviation is largest."""
        from ..control.start import reaction_jacobian

        nq, m, n = self.nq, self.m, self.n
        robot = self.nominal.robot
        loop = self._loops(np.asarray(H, dtype=float))[0]
        x0 = self.x0
        w, w_x, *_ = loop.flow.w_jacobian(x0)
        _, R_a, R_x = (np.array(v) for v in reaction_jacobian(robot)(x0[:nq], x0[nq:], w[:nq]))
        weight = robot.desc.total_mass * robot.desc.gravity
        R = (R_x + R_a @ w_x[:nq]) @ self.D / weight
        if not sensitivities:
            return R, None
        G, rho = loop.constraint_sensitivity(x0)
        left, right = R_a @ G, rho @ self.D / weight
        return R, -np.einsum("ai,jb->jiab", left, right).reshape(m * nq, len(R), n)

    def controller(
        self, H: np.ndarray, sensitivities: bool = True, inputs: np.ndarray | None = None
    ) -> ControllerJacobian:
        """A11(ξ) for ξ = vec H and, with ``sensitivities``, ∂A11/∂ξ_r for all r (54 for
        the humanoid), each restricted to T_x*S; with ``inputs`` V (n × c) also B and ∂B/∂ξ
        (see :class:`ControllerJacobian`), from the same passes."""
        n, nq, m = self.n, self.nq, self.m
        H = np.asarray(H, dtype=float)
        fwd = self._forward(H, None)
        Pi = self._saltation(fwd)
        lift = self.lift
        step = lift.T @ Pi @ self._final(fwd, "11")  # the full-state step map, liftᵀ Π Φ11
        A11 = step @ self.D @ lift
        B = None if inputs is None else step @ self.D @ inputs
        timings = {"forward": fwd.seconds}
        if not sensitivities:
            return ControllerJacobian(A11, timings=timings, B=B)
        bwd = self._backward(fwd, "11", None)
        timings["adjoint"] = bwd.seconds
        start = time.perf_counter()
        lefts, rights = [], []
        for k, t, wt in self._nodes(fwd, None, "11"):
            y = fwd(t, k)
            x, Phi = y[:n], y[n : n + n * n].reshape(n, n)
            Psi = bwd(t, k).reshape(n, n)
            G, rho = fwd.loops[k].constraint_sensitivity(x)
            lefts.append(wt * (Psi[:, nq:] @ G))  # (n, m)
            rights.append(rho @ Phi)  # (nq, n)
        # S[i, j, p, q] = −Σ_nodes a[p, i] b[j, q]: one matrix product over the nodes.
        a, b = (
            np.asarray(lefts).reshape(len(lefts), -1),
            np.asarray(rights).reshape(len(rights), -1),
        )
        S = -(a.T @ b).reshape(n, m, nq, n).transpose(1, 2, 0, 3)
        # ∂A11/∂H_ij = liftᵀ Π ∂Φ11/∂H_ij D lift, ordered as ξ = vec H (column-major).
        left, right = lift.T @ Pi, self.D @ lift
        dA = np.einsum("ap,ijpq,qb->jiab", left, S, right, optimize=True)
        dA = dA.reshape(m * nq, n - 1, n - 1)
        dB = None
        if inputs is not None:
            dB = np.einsum("ap,ijpq,qb->jiab", left, S, self.D @ inputs, optimize=True)
            dB = dB.reshape(m * nq, n - 1, inputs.shape[1])
        timings["quadrature"] = time.perf_counter() - start
        return ControllerJacobian(A11, dA, timings, B, dB)

    def _gain_derivative(self, fwd: Pass, bwd: Pass, gain: ObserverGain, block: str, *lefts):
        """∂Y/∂η_r, η = (vec L0, ε), for each Y = ∫-weighted left(Ψ) Φ22 of ``lefts``: the
        quadrature of left(Ψ(s)) ∂J22/∂L0_kl(s) Φ22(s, 0) with ∂J22/∂L0_kl = −(1/ε) e_k
        C[l, :], ordered as vec L0 (column-major), then ε (∂/∂ε = −(1/ε) Σ L0_kl ∂/∂L0_kl).
        The node values are stacked first, so each sum over the nodes is one matrix product."""
        n, nu = self.n, self.nu
        j = fwd.blocks.index("22")
        weights, psis, outputs = [], [], []
        for k, t, wt in self._nodes(fwd, gain, block):
            y = fwd(t, k)
            x, Phi = y[:n], y[n + j * n * n : n + (j + 1) * n * n].reshape(n, n)
            outputs.append(fwd.loops[k].output(x)[1] @ Phi)  # (ν, n)
            psis.append(bwd(t, k))
            weights.append(wt)
        b = (np.asarray(weights)[:, None, None] * np.asarray(outputs)).reshape(len(weights), -1)
        stacks = []
        for left in lefts:
            a = np.asarray([left(psi) for psi in psis]).reshape(len(psis), -1)  # (N, p·k)
            S = (a.T @ b).reshape(n, n, nu, n).transpose(1, 2, 0, 3)  # (k, l, p, q)
            dL0 = (-S / gain.eps).transpose(1, 0, 2, 3).reshape(n * nu, n, n)
            d_eps = -np.einsum("r,rab->ab", vec(gain.L0), dL0) / gain.eps
            stacks.append(np.concatenate((dL0, d_eps[None])))
        return stacks

    def observer(self, gain: ObserverGain, sensitivities: bool = True) -> ObserverJacobian:
        """A22(η) and, with ``sensitivities``, ∂A22/∂η_r for η = (vec L0, ε) (271 for the
        humanoid)."""
        n = self.n
        fwd = self._forward(None, gain)
        A22 = self._final(fwd, "22") @ self.D
        timings = {"forward": fwd.seconds}
        if not sensitivities:
            return ObserverJacobian(A22, timings=timings)
        bwd = self._backward(fwd, "22", gain)
        timings["adjoint"] = bwd.seconds
        start = time.perf_counter()
        (d,) = self._gain_derivative(fwd, bwd, gain, "22", lambda psi: psi.reshape(n, n))
        timings["quadrature"] = time.perf_counter() - start
        return ObserverJacobian(A22, d @ self.D, timings)

    def error_segments(
        self, gain: ObserverGain, segments: int = ERROR_SEGMENTS
    ) -> tuple[list[np.ndarray], list[np.ndarray]]:
        """The estimation error's step at ``gain`` cut into ``segments`` stretches of the
        step (whole pieces between kinks, about as many in each): per stretch k its
        transition Φ_k = Φ22(t_{k+1}, t_k) and its output rows O_k, the sensors' view
        √w C(t) Φ22(t, t_k) at the quadrature nodes of :meth:`_nodes` (C = ∂h/∂x), so that
        ‖O_k e‖² is the stretch's ∫ ‖y − ŷ‖² dt from an error e at t_k. The step map is
        A22 = Φ_{N−1} ⋯ Φ_0 D. Each Φ22 starts from I at its stretch's start, so no matrix
        carries the whole step's growth (over 1e6 on the humanoid with L = 0)."""
        n = self.n
        loops = self._loops(None)
        pieces = len(self.edges) - 1
        count = max(1, min(int(segments), pieces))
        starts = {int(round(k)) for k in np.linspace(0, pieces, count + 1)[:-1]}

        def rhs(_t: float, y: np.ndarray, piece: int) -> np.ndarray:
            F, _, J22, _ = self._jacobians(loops[piece], y[:n], gain, closed=False)
            return np.concatenate((F, (J22 @ y[n:].reshape(n, n)).reshape(-1)))

        fwd = Pass(blocks=["22"], loops=loops)
        x = self.x0
        Phi: list[np.ndarray] = []
        step = None
        with threadpool_limits(limits=1, user_api="blas"):
            for k, (a, b) in enumerate(zip(self.edges[:-1], self.edges[1:], strict=True)):
                if k in starts:
                    if k:
                        Phi.append(fwd.pieces[-1].y[n:, -1].reshape(n, n))
                    y = np.concatenate((x, np.eye(n).reshape(-1)))
                sol, step = self._piece(rhs, (a, b), y, k, step, "error transition")
                fwd.pieces.append(sol)
                y = sol.y[:, -1]
                x = y[:n]
        Phi.append(y[n:].reshape(n, n))
        segment = np.cumsum([k in starts for k in range(pieces)]) - 1
        rows: list[list[np.ndarray]] = [[] for _ in range(count)]
        for k, t, weight in self._nodes(fwd, gain, "22"):
            z = fwd(t, k)
            C = loops[k].output(z[:n])[1]
            rows[segment[k]].append(np.sqrt(weight) * C @ z[n:].reshape(n, n))
        return Phi, [np.vstack(r) for r in rows]

    def kick(self, H: np.ndarray, gain: ObserverGain, sensitivities: bool = True) -> KickJacobian:
        """The first step's kick K(ξ, η) = Π Φ12(T*, 0) and A22(η), with ``sensitivities``
        also ∂K/∂η_r and ∂A22/∂η_r (η as in :meth:`observer`), from one forward and one
        backward pass.

        K maps an estimation error e(0⁺) just after an impact to the plant's deviation at
        the next pre-impact section (first order): the part of the augmented Jacobian that
        the separation principle leaves free, A12 = liftᵀ K D (paper eq. 20's coupling
        through Γ(x̂)). ρ(A22) bounds how fast e dies step to step; K measures how hard the
        dying error pushes the plant first. With Φ12(T*, s) from the stacked adjoint,
        ∂K/∂η_r = Π ∫ Φ12(T*, s) ∂J22/∂η_r(s) Φ22(s, 0) ds (∂J11/∂η = 0). A22 does not
        depend on ξ (u = u* on the orbit), so it is the same as :meth:`observer`'s."""
        n = self.n
        fwd = self._forward(np.asarray(H, dtype=float), gain, kick=True)
        Pi = self._saltation(fwd)
        K, A22 = Pi @ self._final(fwd, "12"), self._final(fwd, "22") @ self.D
        timings = {"forward": fwd.seconds}
        if not sensitivities:
            return KickJacobian(A22, K, timings=timings)
        bwd = self._backward(fwd, "12", gain)
        timings["adjoint"] = bwd.seconds
        start = time.perf_counter()
        dK, d22 = self._gain_derivative(
            fwd, bwd, gain, "12",
            lambda psi: Pi @ psi[n * n : 2 * n * n].reshape(n, n),
            lambda psi: psi[2 * n * n :].reshape(n, n),
        )  # fmt: skip
        timings["quadrature"] = time.perf_counter() - start
        return KickJacobian(A22, K, d22 @ self.D, dK, timings)

    def central_differences(
        self,
        kind: str,
        params: np.ndarray,
        indices: list[int],
        step: float = 3e-3,
        richardson: bool = True,
    ) -> np.ndarray:
        """∂A/∂p_r for the given parameter indices by central differences of Φ along the
        orbit (IJRR'16 Theorem 2): A11 = Π Φ11(ξ) D or A22 = Φ22(η) D re-integrated at
        p ± h e_r, h = ``step`` · max(1, |p_r|); ``kind`` is "controller" (params = ξ) or
        "observer" (params = η). With ``richardson`` the differences at h and 2h are
        combined, (4 D(h) − D(2h))/3, cancelling the h² error (four passes per parameter).
        The default step balances that truncation error against the integration error
        (``tol``) that a smaller step amplifies; tests compare these with the exact
        sensitivities.
        """
        if kind not in ("controller", "observer"):
            raise ValueError(f"kind: expected 'controller' or 'observer', got {kind!r}")

        def A(p: np.ndarray) -> np.ndarray:
            if kind == "controller":
                return self.controller(unvec(p, self.m), sensitivities=False).A11
            return self.observer(ObserverGain.from_eta(p, self.n), sensitivities=False).A22

        def difference(r: int, h: float) -> np.ndarray:
            e = np.zeros(len(params))
            e[r] = h
            return (A(params + e) - A(params - e)) / (2 * h)

        params = np.asarray(params, dtype=float)
        out = []
        for r in indices:
            h = step * max(1.0, abs(params[r]))
            d = difference(r, h)
            out.append((4 * d - difference(r, 2 * h)) / 3 if richardson else d)
        return np.array(out)
