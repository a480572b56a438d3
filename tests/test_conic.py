"""The QICS bridge (design/conic.py) against Clarabel, on problems of every cone it maps."""

from __future__ import annotations

import cvxpy as cp
import numpy as np
import pytest

from hybridstab.design.conic import QICS, _svec_to_full, solve


def lmi_problem(seed: int, k: int = 5, r: int = 7):
    """A BMI-step-like problem: min −w γ + δ + 1ᵀz with [[I, M(x)], [⋆, (1 − γ) I]] ⪰ 0,
    ‖x‖² ≤ δ, ‖x‖ ≤ 1, an equality and nonnegative z ≥ Fx (every cone the bridge maps)."""
    rng = np.random.default_rng(seed)
    M0 = rng.normal(size=(k, k)) / np.sqrt(k)
    Mk = rng.normal(size=(r, k, k)) / np.sqrt(k)
    F = rng.normal(size=(3, r))
    x, gamma, delta, z = cp.Variable(r), cp.Variable(), cp.Variable(), cp.Variable(3)
    M = M0 + cp.reshape(Mk.reshape(r, -1).T @ x, (k, k), order="C")
    lmi = cp.bmat([[np.eye(k), M], [M.T, (1 - gamma) * np.eye(k)]])
    constraints = [
        (lmi + lmi.T) / 2 >> 0,
        cp.sum_squares(x) <= delta,
        cp.norm(x) <= 1.0,
        cp.sum(x) == 0.1,
        z >= F @ x,
        z >= 0,
    ]
    problem = cp.Problem(cp.Minimize(-2.0 * gamma + delta + cp.sum(z)), constraints)
    return problem, x


@pytest.mark.parametrize("seed", range(4))
def test_qics_solves_what_clarabel_solves(seed):
    problem, x = lmi_problem(seed)
    problem.solve(solver="CLARABEL")
    value, point = problem.value, x.value.copy()
    duals = [np.asarray(c.dual_value) for c in problem.constraints]
    problem.solve(solver=QICS())
    assert problem.status == "optimal"
    assert problem.value == pytest.approx(value, rel=1e-6, abs=1e-7)
    np.testing.assert_allclose(x.value, point, atol=1e-4)
    # The duals come back through the same svec map (the LMI's is a matrix).
    for c, d in zip(problem.constraints, duals, strict=True):
        np.testing.assert_allclose(np.asarray(c.dual_value), d, atol=2e-3 * (1 + abs(d).max()))
    assert np.all(np.linalg.eigvalsh(problem.constraints[0].args[0].value) > -1e-7)


def test_qics_reports_an_infeasible_problem():
    x = cp.Variable(2)
    problem = cp.Problem(cp.Minimize(cp.sum(x)), [cp.norm(x) <= 1, x[0] >= 2])
    status, seconds = solve(problem)
    assert status == "infeasible" and seconds > 0


def test_solve_falls_back_when_a_solver_fails():
    problem, x = lmi_problem(0)
    status, _ = solve(problem, solvers=("NO_SUCH_SOLVER", "CLARABEL"))
    assert status == "optimal" and x.value is not None
    status, _ = solve(problem, solvers=("NO_SUCH_SOLVER",))
    assert status.startswith("solver error (NO_SUCH_SOLVER)")


@pytest.mark.parametrize("n", [1, 2, 5])
def test_the_svec_map_is_cvxpys_own(n):
    """T maps SCS's svec (as CVXPY writes it) to the full matrix, and Tᵀ back."""
    from cvxpy.utilities.psd_utils import TriangleKind, psd_format_mat

    S = np.random.default_rng(n).normal(size=(n, n))
    S = S + S.T
    constraint = cp.Variable((n, n), symmetric=True) >> 0
    svec = psd_format_mat(constraint, TriangleKind.LOWER, sqrt2_scaling=True) @ S.reshape(
        -1, order="F"
    )
    T = _svec_to_full(n)
    np.testing.assert_allclose(T @ svec, S.reshape(-1), atol=1e-12)
    np.testing.assert_allclose(T.T @ (T @ svec), svec, atol=1e-12)


def test_qics_solves_an_equality_only_problem():
    x = cp.Variable(3)
    problem = cp.Problem(cp.Minimize(cp.sum(x)), [x == np.array([1.0, 2.0, 3.0])])
    status, _ = solve(problem, solvers=("QICS",))
    assert status == "optimal" and problem.value == pytest.approx(6.0)
