"""The conic solvers of the design's convex subproblems, behind one :func:`solve`.

The subproblems (:func:`~hybridstab.design.bmi.bmi_step`, :func:`~hybridstab.design.kick.
kick_step`) have one dense LMI of size 2k (36 for the humanoid's A22) in r ≲ 100 unknowns
and a few second-order cones. An interior point that factors the PSD cone's scaling
block in the KKT system (Clarabel: a dense (2k(2k+1)/2)² block, 666² here) pays for
the cone's size; one that eliminates the cone first and factors the r × r Schur
complement H_ij = ⟨F_i, W F_j W⟩ (QICS, CVXOPT) pays for the unknowns, which these
problems have few of (docs/method.md, "Speed", compares the two on the main job).

:class:`QICS` runs QICS (MIT licensed, NumPy/SciPy/Numba) as a CVXPY conic solver: CVXPY
canonicalizes in SCS's standard form (A x + s = b, s in zero, nonnegative, second-order
and PSD cones, a PSD block as its lower triangle with off-diagonals scaled by √2) and
this class maps that to QICS's form (b − A x = 0, h − G x ∈ K, a PSD block as its full
n² vector) and the solution back.
"""

from __future__ import annotations

import time
import warnings
from functools import cache

import cvxpy as cp
import numpy as np
import scipy.sparse as sps
from cvxpy.constraints import ExpCone, PowCone3D
from cvxpy.reductions.solvers.conic_solvers.conic_solver import ConicSolver
from cvxpy.reductions.solvers.conic_solvers.scs_conif import SCS

#: The subproblems' solvers in the order :func:`solve` tries them.
SOLVERS = ("QICS", "CLARABEL", "SCS")

#: QICS's solution status → SCS's status value (which :meth:`SCS.invert` maps to CVXPY's).
_STATUS = {
    "optimal": 1, "near_optimal": 2, "pinfeas": -2, "near_pinfeas": -7,
    "dinfeas": -1, "near_dinfeas": -6,
}  # fmt: skip


@cache
def _svec_to_full(n: int) -> sps.csr_matrix:
    """T (n² × n(n+1)/2) with vec(S) = T svec(S): svec is SCS's lower triangle, column by
    column (numpy's ``triu_indices`` order of the transpose), off-diagonals times √2."""
    rows, cols = np.triu_indices(n)
    idx = np.arange(rows.size)
    off = rows != cols
    r = np.concatenate([rows * n + cols, (cols * n + rows)[off]])
    c = np.concatenate([idx, idx[off]])
    v = np.where(rows == cols, 1.0, 1 / np.sqrt(2))
    return sps.csr_matrix((np.concatenate([v, v[off]]), (r, c)), shape=(n * n, rows.size))


class QICS(SCS):
    """QICS as a CVXPY solver for problems with zero, nonnegative, second-order and PSD
    cones and a linear objective (pass an instance: ``problem.solve(solver=QICS())``)."""

    SUPPORTED_CONSTRAINTS = [
        c for c in SCS.SUPPORTED_CONSTRAINTS if c not in (ExpCone, PowCone3D)
    ]  # zero, nonnegative, second-order, PSD

    def name(self) -> str:
        return "HYBRIDSTAB_QICS"  # not a name CVXPY's own solvers may take

    def import_solver(self) -> None:
        import qics  # noqa: F401

    def supports_quad_obj(self) -> bool:
        return False

    def solve_via_data(self, data, warm_start, verbose, solver_opts, solver_cache=None):
        import qics

        start = time.perf_counter()
        dims = data[ConicSolver.DIMS]
        A = sps.csr_matrix(data[cp.settings.A])
        b, c = np.asarray(data[cp.settings.B], float), np.asarray(data[cp.settings.C], float)
        zero = dims.zero
        if dims.exp or dims.p3d or getattr(dims, "pnd", None) or cp.settings.P in data:
            raise cp.SolverError("QICS: only zero, nonnegative, second-order and PSD cones")
        # The cone rows of SCS's form, in its order: nonnegative, second-order, PSD (svec).
        blocks, cones = [], []
        if dims.nonneg:
            blocks.append(sps.identity(dims.nonneg, format="csr"))
            cones.append(qics.cones.NonNegOrthant(dims.nonneg))
        for q in dims.soc:
            blocks.append(sps.identity(q, format="csr"))
            cones.append(qics.cones.SecondOrder(q - 1))
        for n in dims.psd:
            blocks.append(_svec_to_full(n))
            cones.append(qics.cones.PosSemidefinite(n))
        T = sps.block_diag(blocks, format="csr") if blocks else sps.csr_matrix((0, 0))
        G, h = T @ A[zero:], T @ b[zero:]
        model = qics.Model(
            c=c.reshape(-1, 1),
            A=A[:zero].toarray() if zero else None,
            b=b[:zero].reshape(-1, 1) if zero else None,
            G=G.toarray(),
            h=h.reshape(-1, 1),
            cones=cones,
        )
        options = {"verbose": 2 if verbose else 0, **solver_opts}
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", RuntimeWarning)  # near-singular steps
                info = qics.Solver(model, **options).solve()
        except Exception as exc:  # whatever QICS raises is a failed solve: the next solver
            raise cp.SolverError(f"QICS: {type(exc).__name__}: {exc}") from exc
        seconds = time.perf_counter() - start
        status = _STATUS.get(info["sol_status"], -4)  # -4: CVXPY raises a SolverError
        y = np.concatenate(
            [np.ravel(info["y_opt"]) if zero else np.zeros(0), T.T @ info["z_opt"].vec.ravel()]
        )
        s = np.concatenate([np.zeros(zero), T.T @ info["s_opt"].vec.ravel()])
        return {
            "x": np.ravel(info["x_opt"]), "y": y, "s": s,
            "info": {
                "status_val": status, "iter": info["num_iter"], "pobj": info["p_obj"],
                "solve_time": 1000 * seconds, "setup_time": 0.0,
            },
        }  # fmt: skip


#: Statuses after which :func:`solve` tries the next solver: an inaccurate certificate.
_RETRY = ("infeasible_inaccurate", "unbounded_inaccurate")


def solve(problem: cp.Problem, solvers: tuple[str, ...] = SOLVERS) -> tuple[str, float]:
    """Solve with the first of ``solvers`` ("QICS" is :class:`QICS`) that neither raises a
    solver error nor returns an inaccurate infeasibility certificate: (CVXPY's status, or
    the last solver's error; seconds)."""
    if not solvers:
        raise ValueError("solve: no solvers given")
    start = time.perf_counter()
    status = ""
    for name in solvers:
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", UserWarning)  # the status says it
                problem.solve(solver=QICS() if name == "QICS" else name)
            status = str(problem.status)
        except cp.SolverError as exc:
            status = f"solver error ({name}): {str(exc)[:60]}"
            continue
        if status not in _RETRY:
            break
    return status, time.perf_counter() - start
