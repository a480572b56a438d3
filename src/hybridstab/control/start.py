"""The stance foot's contact at the first instant of an observer-based walk (t = 0⁺).

The walks of the paper's experiment and of the robustness study start with the plant on
its orbit, x0 = Δ(x*), and the estimate off it, x̂0 = x0 − e. The first torque Γ(x̂0)
comes from the controller alone: no observer gain has acted yet, so whatever the observer,
the stance foot's reaction λ to that torque may already leave the friction cone. On the
humanoid's main-job design that is so for 26 of 200 random velocity errors at half the
paper's norm and 82 of 200 at the paper's norm, most of the study's falls.

:func:`contact_excess` gives, per error, g(e) = (‖λ_t‖ − μ λ_n)/(m g) at t = 0⁺: positive
exactly where the walk's contact check fails there (λ_n ≤ 0, or ‖λ_t‖ > μ λ_n), and its
exact derivative with respect to the controller's ξ = vec H. The plant's state is x0 for
every error, so λ = c + G u is affine in the torque with c and G computed once.
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from ..hybrid import NumericSystem
from ..models.robot import Robot

#: Per inverse-dynamics function (kept alive): (q, q̇, q̈) → (λ, ∂λ/∂q̈, ∂λ/∂(q, q̇)).
_REACTIONS: dict[int, tuple[ca.Function, ca.Function]] = {}


def reaction_jacobian(robot: Robot) -> ca.Function:
    """(q, q̇, q̈) → (λ, ∂λ/∂q̈, ∂λ/∂x) of the stance foot's reaction (the inverse
    dynamics'), x = (q, q̇)."""
    inverse = robot.trajectory_functions["inverse_dynamics"]
    if id(inverse) not in _REACTIONS:
        q, dq, ddq = (ca.MX.sym(name, robot.nq) for name in ("q", "dq", "ddq"))
        reaction = inverse(q, dq, ddq)[1]
        jacobian = ca.Function(
            "reaction", [q, dq, ddq],
            [reaction, ca.jacobian(reaction, ddq), ca.jacobian(reaction, ca.vertcat(q, dq))],
        )  # fmt: skip
        _REACTIONS[id(inverse)] = (inverse, jacobian)
    return _REACTIONS[id(inverse)][1]


def contact_excess(
    loop: NumericSystem,
    robot: Robot,
    x0: np.ndarray,
    errors: np.ndarray,
    mu: float,
    derivative: bool = False,
) -> tuple[np.ndarray, np.ndarray | None]:
    """(g, ∂g/∂ξ): g[i] = (‖λ_t‖ − μ λ_n)/(m g) of the plant at x0 under the torque
    Γ(x0 − errors[i]) of the phase-constrained ``loop`` (module docstring); with
    ``derivative`` also ∂g/∂ξ (errors × m·nq), ξ = vec H, else None."""
    nq = robot.nq
    M, bias, B = loop.dyn(x0)
    reaction, jac, _ = (
        np.array(v) for v in reaction_jacobian(robot)(x0[:nq], x0[nq:], np.zeros(nq))
    )
    reaction = reaction.ravel()
    G = jac @ np.linalg.solve(M, B)  # λ = c + G u at x0
    c = reaction - jac @ np.linalg.solve(M, bias)
    iz, tangential = robot.contact_axes
    weight = robot.desc.total_mass * robot.desc.gravity
    g = np.empty(len(errors))
    dg = np.empty((len(errors), B.shape[1] * nq)) if derivative else None
    for i, e in enumerate(np.asarray(errors, dtype=float)):
        x_hat = x0 - e
        if derivative:
            u, u_xi = loop.input_sensitivity(x_hat)
        else:
            u, u_xi = loop.feedback(x_hat)[1], None
        force = c + G @ u
        slip = float(np.linalg.norm(force[tangential]))
        g[i] = (slip - mu * force[iz]) / weight
        if dg is not None and u_xi is not None:
            direction = np.zeros_like(force)
            if slip > 0:
                direction[tangential] = force[tangential] / slip
            direction[iz] -= mu
            dg[i] = direction @ G @ u_xi / weight
    return g, dg
