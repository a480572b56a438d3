"""A11(ξ), A22(η) along the fixed orbit, and their exact first-order sensitivities.

By the invariance condition (Assumption 3) the orbit 𝒪, x*, Π11 and D11 do not move with
(ξ, η), so (seed eqs. 22 and 24)

    A11(ξ) = Π11 Φ11(T*, ξ) D11 (restricted to T_x*S: 17×17),  A22(η) = Φ22(T*, η) D11,

with Φ11̇ = J11(t, ξ) Φ11 and Φ22̇ = J22(t, η) Φ22 along φ*(t), J11 = ∂(f + gΓ)/∂x and
J22 = ∂(f + g u*)/∂x − L(η) ∂h/∂x (seed eq. 20). Both are integrated piece by piece between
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
import time
from dataclasses import dataclass, field

import numpy as np
from numpy.polynomial.legendre import leggauss
from scipy.integrate import solve_ivp
from scipy.optimize import brentq
from threadpoolctl import threadpool_limits

from ..control.constraints import NominalOrbit, selector, unvec, vec
from ..control.observer import ObserverGain
from ..hybrid import numeric
from ..hybrid.poincare import tangent_lift

#: Gauss–Legendre nodes per sub-piece.
GL_NODES = 8
#: The most time constants of J (h max |eig J|) one quadrature sub-piece may span.
STIFF_SPAN = 4.0


@dataclass
class Pass:
    """One integration along the orbit: per piece, a dense solution of the stacked states."""

    pieces: list = field(default_factory=list)
    seconds: float = 0.0
    blocks: list[str] = field(default_factory=list)
    loop: object = None

    def __call__(self, t: float, k: int) -> np.ndarray:
        return self.pieces[k].sol(t)


@dataclass(frozen=True)
class Jacobians:
    """A11 (restricted, (n−1)×(n−1)) and/or A22 (n×n), with sensitivity stacks when asked:
    ``dA11[r]`` = ∂A11/∂ξ_r, ``dA22[r]`` = ∂A22/∂η_r. Times in seconds."""

    A11: np.ndarray | None = None
    A22: np.ndarray | None = None
    dA11: np.ndarray | None = None
    dA22: np.ndarray | None = None
    timings: dict = field(default_factory=dict)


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
        base = numeric(nominal.closed_loop(self.H0))
        self.nu = base.system.nu
        x_star = nominal.x_star
        self.lift = tangent_lift(base, x_star)
        self.D = base.D(x_star)
        self.x0 = base.Delta(x_star)
        self.edges = self._piece_edges()
        # The last forward pass: a design's true-ρ check at a trial point is the forward
        # pass of the next iteration's sensitivities there (about a third of its cost).
        self._last: tuple[bytes, Pass] | None = None

    def _piece_edges(self) -> np.ndarray:
        """0, the times θ(t) crosses the loop's kinks, and T*."""
        nom = self.nominal
        sol = nom.dense
        theta = sol.y[: self.nq].T @ nom.c
        knots = nom.kinks
        inner = knots[(knots > theta[0]) & (knots < theta[-1])]
        times = []
        for value in inner:
            k = int(np.searchsorted(theta, value))
            times.append(
                brentq(
                    lambda t, v=value: sol.sol(t)[: self.nq] @ nom.c - v,
                    sol.t[k - 1],
                    sol.t[k],
                    xtol=1e-15,
                    rtol=1e-15,
                )
            )
        return np.array([0.0, *times, nom.period])

    def forget(self) -> None:
        """Drop the kept forward pass (for timing a pass from scratch)."""
        self._last = None

    # -- the forward and backward passes ---------------------------------------------------
    def _jacobians(self, loop, x: np.ndarray, gain: ObserverGain | None):
        """(F, J11, J22 or None) at x on the orbit."""
        F, J11, u, _ = loop.feedback_jacobian(x)
        if gain is None:
            return F, J11, None
        _, Jp, _ = loop.plant(x, u, jacobian=True)
        return F, J11, Jp - gain.L @ loop.output(x)[1]

    def _forward(self, H: np.ndarray | None, gain: ObserverGain | None) -> Pass:
        """x, Φ11 (if H is given) and Φ22 (if gain is given) along the orbit."""
        key = b"".join(
            b"-" if v is None else np.ascontiguousarray(v, dtype=float).tobytes()
            for v in (H, None if gain is None else gain.eta)
        )
        if self._last is not None and self._last[0] == key:
            return dataclasses.replace(self._last[1], seconds=0.0)  # reused: no time spent
        n = self.n
        loop = numeric(self.nominal.closed_loop(self.H0 if H is None else H))
        blocks = [b for b, on in (("11", H is not None), ("22", gain is not None)) if on]

        def rhs(_t: float, y: np.ndarray) -> np.ndarray:
            F, J11, J22 = self._jacobians(loop, y[:n], gain)
            out = [F]
            for k, b in enumerate(blocks):
                Phi = y[n + k * n * n : n + (k + 1) * n * n].reshape(n, n)
                out.append(((J11 if b == "11" else J22) @ Phi).reshape(-1))
            return np.concatenate(out)

        y = np.concatenate([self.x0] + [np.eye(n).reshape(-1)] * len(blocks))
        result = Pass()
        start = time.perf_counter()
        with threadpool_limits(limits=1, user_api="blas"):
            for a, b in zip(self.edges[:-1], self.edges[1:], strict=True):
                sol = solve_ivp(
                    rhs, (a, b), y, method="DOP853", rtol=self.tol, atol=self.tol,
                    dense_output=True,
                )  # fmt: skip
                if sol.status != 0:
                    raise RuntimeError(f"variational equation along the orbit: {sol.message}")
                result.pieces.append(sol)
                y = sol.y[:, -1]
        result.seconds = time.perf_counter() - start
        result.blocks, result.loop = blocks, loop
        self._last = (key, result)
        return result

    def _final(self, fwd: Pass, block: str) -> np.ndarray:
        n = self.n
        k = fwd.blocks.index(block)
        y = fwd.pieces[-1].y[:, -1]
        return y[n + k * n * n : n + (k + 1) * n * n].reshape(n, n)

    def _saltation(self, fwd: Pass) -> np.ndarray:
        return fwd.loop.saltation(fwd.pieces[-1].y[: self.n, -1])

    def _backward(self, fwd: Pass, block: str, gain: ObserverGain | None) -> Pass:
        """Ψ(s) = Φ(T*, s) for one block, on the forward pass's pieces."""
        n = self.n
        loop = fwd.loop

        def rhs(t: float, y: np.ndarray, k: int) -> np.ndarray:
            x = fwd(t, k)[:n]
            _, J11, J22 = self._jacobians(loop, x, gain if block == "22" else None)
            return -(y.reshape(n, n) @ (J11 if block == "11" else J22)).reshape(-1)

        psi = np.eye(n).reshape(-1)
        result = Pass(pieces=[None] * (len(self.edges) - 1))
        start = time.perf_counter()
        with threadpool_limits(limits=1, user_api="blas"):
            for k in reversed(range(len(self.edges) - 1)):
                a, b = self.edges[k], self.edges[k + 1]
                sol = solve_ivp(
                    rhs, (b, a), psi, method="DOP853", rtol=self.tol, atol=self.tol,
                    dense_output=True, args=(k,),
                )  # fmt: skip
                if sol.status != 0:
                    raise RuntimeError(f"adjoint equation along the orbit: {sol.message}")
                result.pieces[k] = sol
                psi = sol.y[:, -1]
        result.seconds = time.perf_counter() - start
        return result

    def _nodes(self, fwd: Pass, gain: ObserverGain | None, block: str):
        """Quadrature nodes (piece, t, weight), sub-pieces sized by the stiffness of J."""
        base, weights = leggauss(GL_NODES)
        loop = fwd.loop
        for k, (a, b) in enumerate(zip(self.edges[:-1], self.edges[1:], strict=True)):
            x = fwd(a, k)[: self.n]
            _, J11, J22 = self._jacobians(loop, x, gain if block == "22" else None)
            J = J11 if block == "11" else J22
            rate = float(np.abs(np.linalg.eigvals(J)).max())
            sub = max(1, int(np.ceil((b - a) * rate / STIFF_SPAN)))
            cuts = np.linspace(a, b, sub + 1)
            for lo, hi in zip(cuts[:-1], cuts[1:], strict=True):
                half = (hi - lo) / 2
                for node, wt in zip(base, weights, strict=True):
                    yield k, lo + half * (node + 1), half * wt

    # -- public API -------------------------------------------------------------------------
    def controller(self, H: np.ndarray, sensitivities: bool = True) -> Jacobians:
        """A11(ξ) for ξ = vec H and, with ``sensitivities``, ∂A11/∂ξ_r for all r (54 for
        the humanoid), each restricted to T_x*S."""
        n, nq, m = self.n, self.nq, self.m
        H = np.asarray(H, dtype=float)
        fwd = self._forward(H, None)
        Pi = self._saltation(fwd)
        lift = self.lift
        A11 = lift.T @ Pi @ self._final(fwd, "11") @ self.D @ lift
        timings = {"forward": fwd.seconds}
        if not sensitivities:
            return Jacobians(A11=A11, timings=timings)
        bwd = self._backward(fwd, "11", None)
        timings["adjoint"] = bwd.seconds
        start = time.perf_counter()
        S = np.zeros((m, nq, n, n))
        loop = fwd.loop
        for k, t, wt in self._nodes(fwd, None, "11"):
            y = fwd(t, k)
            x, Phi = y[:n], y[n : n + n * n].reshape(n, n)
            Psi = bwd(t, k).reshape(n, n)
            G, rho = loop.constraint_sensitivity(x)
            a = Psi[:, nq:] @ G  # (n, m)
            b = rho @ Phi  # (nq, n)
            S -= wt * np.einsum("pi,jq->ijpq", a, b)
        # ∂A11/∂H_ij = liftᵀ Π ∂Φ11/∂H_ij D lift, ordered as ξ = vec H (column-major).
        left, right = lift.T @ Pi, self.D @ lift
        dA = np.einsum("ap,ijpq,qb->jiab", left, S, right).reshape(m * nq, n - 1, n - 1)
        timings["quadrature"] = time.perf_counter() - start
        return Jacobians(A11=A11, dA11=dA, timings=timings)

    def observer(self, gain: ObserverGain, sensitivities: bool = True) -> Jacobians:
        """A22(η) and, with ``sensitivities``, ∂A22/∂η_r for η = (vec L0, ε) (271 for the
        humanoid)."""
        n, nu = self.n, self.nu
        fwd = self._forward(None, gain)
        A22 = self._final(fwd, "22") @ self.D
        timings = {"forward": fwd.seconds}
        if not sensitivities:
            return Jacobians(A22=A22, timings=timings)
        bwd = self._backward(fwd, "22", gain)
        timings["adjoint"] = bwd.seconds
        start = time.perf_counter()
        S = np.zeros((n, nu, n, n))
        loop = fwd.loop
        for k, t, wt in self._nodes(fwd, gain, "22"):
            y = fwd(t, k)
            x, Phi = y[:n], y[n : n + n * n].reshape(n, n)
            Psi = bwd(t, k).reshape(n, n)
            b = loop.output(x)[1] @ Phi  # (ν, n)
            S += wt * np.einsum("pk,lq->klpq", Psi, b)
        S *= -1.0 / gain.eps
        # ∂A22/∂L0_kl = ∂Φ22/∂L0_kl D, ordered as vec L0 (column-major), then ε.
        dL0 = np.einsum("klpq,qb->lkpb", S, self.D).reshape(n * nu, n, n)
        d_eps = -np.einsum("r,rab->ab", vec(gain.L0), dL0) / gain.eps
        timings["quadrature"] = time.perf_counter() - start
        return Jacobians(A22=A22, dA22=np.concatenate((dL0, d_eps[None])), timings=timings)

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
        On the humanoid with tol = 1e-12 they agree with the exact sensitivities to ≤ 9.1e-7
        (controller) and ≤ 2e-7 (observer) relative at the default step; at step 1e-3 the
        controller's were noisier (3.5e-6).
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
