"""Compiled numeric evaluators of an autonomous hybrid system and its first derivatives.

One :class:`NumericSystem` per :class:`HybridSystem` holds compiled F(x), the Jacobian
J(x) = ∂F/∂x, s and ∂s/∂x, σ, Δ and D(x) = ∂Δ/∂x (all exact, by CasADi AD), and the
optional fall condition. For a system with ``mechanics`` the flow and reset come from its
compiled pieces and LAPACK solves (see :mod:`.mechanics`) rather than from f and Δ.
The simulator and the Poincaré-map code use only this object.
"""

from __future__ import annotations

import re

import casadi as ca
import numpy as np
import scipy.linalg

from .compiled import compile_functions
from .system import HybridSystem


class NumericSystem:
    """Fast numeric access to an autonomous hybrid system (see :func:`numeric`)."""

    def __init__(self, system: HybridSystem) -> None:
        system.require_autonomous("numeric evaluation")
        self.system = system
        self.n = system.n
        self.mech = system.mechanics
        x = ca.SX.sym("x", self.n)
        s = system.s(x)
        fns = [
            ca.Function("hs_s", [x], [s, system.sigma(x)]),
            ca.Function("hs_ds", [x], [ca.jacobian(s, x)]),
        ]
        if system.fall is not None:
            fns.append(ca.Function("hs_fall", [x], [system.fall(x)]))
        if self.mech is None:
            F = system.f(x)
            Delta = system.Delta(x)
            fns += [
                ca.Function("hs_F", [x], [F]),
                ca.Function("hs_FJ", [x], [F, ca.jacobian(F, x)]),
                ca.Function("hs_Delta", [x], [Delta]),
                ca.Function("hs_D", [x], [ca.jacobian(Delta, x)]),
            ]
        else:
            fns += self.mech.functions()
        label = re.sub(r"[^A-Za-z0-9_]+", "_", system.name).strip("_") or "system"
        self._fn = compile_functions(fns, label)
        self._s = self._fn["hs_s"]
        self._fall = self._fn.get("hs_fall")

    # -- flow ---------------------------------------------------------------------------------
    def _mechanical_flow(self, x: np.ndarray, jacobian: bool):
        nq = self.mech.nq
        if "hs_vc" in self._fn:
            A, b = self._fn["hs_vc"](x)
            if not jacobian:
                return np.concatenate((x[nq:], np.linalg.solve(A, b)[:nq]))
            lu = scipy.linalg.lu_factor(A, check_finite=False)
            w = scipy.linalg.lu_solve(lu, b, check_finite=False)
            J = np.zeros((self.n, self.n))
            J[:nq, nq:] = np.eye(nq)
            dw = scipy.linalg.lu_solve(lu, self._fn["hs_vc_x"](x, w)[0], check_finite=False)
            J[nq:] = dw[:nq]
            return np.concatenate((x[nq:], w[:nq])), J
        M, h, Bu = self._fn["hs_flow"](x)
        if not jacobian:
            return np.concatenate((x[nq:], np.linalg.solve(M, Bu - h)))
        lu = scipy.linalg.lu_factor(M, check_finite=False)
        qdd = scipy.linalg.lu_solve(lu, Bu - h, check_finite=False)
        J = np.zeros((self.n, self.n))
        J[:nq, nq:] = np.eye(nq)
        J[nq:] = -scipy.linalg.lu_solve(lu, self._fn["hs_flow_x"](x, qdd)[0], check_finite=False)
        return np.concatenate((x[nq:], qdd)), J

    def control(self, x: np.ndarray) -> np.ndarray:
        """The input u the closed loop applies at x (empty for a passive system)."""
        if self.mech is None:
            return np.zeros(0)
        if "hs_vc" in self._fn:
            A, b = self._fn["hs_vc"](x)
            return np.linalg.solve(A, b)[self.mech.nq :]
        if self.mech.feedback is None:
            return np.zeros(self.mech.B.size_out(0)[1])
        return np.array(self.mech.feedback(x)).ravel()

    def F(self, x: np.ndarray) -> np.ndarray:
        """Autonomous vector field F(x) (n,)."""
        if self.mech is not None:
            return self._mechanical_flow(x, jacobian=False)
        return self._fn["hs_F"](x)[0]

    def FJ(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """F(x) and its Jacobian J(x) = ∂F/∂x (n×n)."""
        if self.mech is not None:
            return self._mechanical_flow(x, jacobian=True)
        return self._fn["hs_FJ"](x)

    # -- reset --------------------------------------------------------------------------------
    def _impact_solution(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        nq = self.mech.nq
        K, r = self._fn["hs_K"](x[:nq], x[nq:])
        return K, np.linalg.solve(K, r)

    def Delta(self, x: np.ndarray) -> np.ndarray:
        if self.mech is None:
            return self._fn["hs_Delta"](x)[0]
        _, z = self._impact_solution(x)
        return self.mech.Eq @ x[: self.mech.nq] + self.mech.Ez @ z

    def D(self, x: np.ndarray) -> np.ndarray:
        """Reset-map Jacobian D(x) = ∂Δ/∂x (n×n)."""
        if self.mech is None:
            return self._fn["hs_D"](x)[0]
        nq = self.mech.nq
        K, z = self._impact_solution(x)
        dz = np.linalg.solve(K, self._fn["hs_K_x"](x[:nq], x[nq:], z)[0])
        D = self.mech.Ez @ dz
        D[:, :nq] += self.mech.Eq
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
        """Saltation matrix Π = I − F(x⁻) ∂s/∂x / (∂s/∂x F(x⁻)) of seed eq. (17)."""
        F = self.F(x_minus)
        ds = self.ds(x_minus)
        rate = float(ds @ F)
        if rate == 0.0:
            raise ValueError("saltation: the flow is tangent to the guard (ds/dx · F = 0)")
        return np.eye(self.n) - np.outer(F, ds) / rate


def numeric(system: HybridSystem) -> NumericSystem:
    """The (cached) :class:`NumericSystem` of an autonomous ``system``."""
    cached = system.__dict__.get("_numeric")
    if cached is None:
        cached = NumericSystem(system)
        object.__setattr__(system, "_numeric", cached)
    return cached
