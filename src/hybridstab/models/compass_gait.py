"""The passive compass-gait biped of Goswami, Thuilot & Espiau (1998).

Two straight legs of length l = a + b, each with a point mass m at distance a from its
foot, a point mass m_H at the hip, walking down a slope of angle ``slope`` (rad) under
vertical gravity g = 9.81 m/s². Defaults: m = 5 kg, m_H = 10 kg, a = b = 0.5 m.

State x = (θ₁, θ₂, θ̇₁, θ̇₂): absolute angles from the vertical of the stance leg (θ₁) and
the swing leg (θ₂), each measured from its foot to the hip, positive when the hip is ahead
(downhill) of that foot. World frame: x downhill horizontal, y up, stance foot at the
origin; the ground is the line y = −x tan γ.

* Swing: Euler–Lagrange equations M(q) q̈ + bias(q, q̇) = 0 from the kinetic and potential
  energy of the three point masses (CasADi AD).
* Guard: s = height of the swing foot above the slope, decreasing through 0, with the swing
  foot at least ``min_step`` ahead of the stance foot along the slope (σ < 0). Straight
  legs make the swing foot pass through the ground at mid-stance (foot scuffing); it is
  ignored, as in Goswami et al., and ``min_step`` keeps that crossing out of the guard.
* Impact: rigid, plastic and instantaneous. In extended coordinates (q, p) with p the stance
  foot position, D_e (q̇_e⁺ − q̇_e⁻) = E ᵀ λ and E q̇_e⁺ = 0, E the Jacobian of the swing-foot
  position; λ is the ground-reaction impulse. Then legs are relabelled (θ₁ ↔ θ₂).
* Fall: the hip at or below the slope.
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from ..hybrid import HybridSystem
from .base import ModelError, ModelSpec, Parameter, PassiveWalker

GRAVITY = 9.81


def _points(qe: ca.SX, a: float, b: float) -> dict[str, ca.SX]:
    """World positions of the feet, leg masses and hip in extended coordinates (θ₁, θ₂, p)."""
    th1, th2, p = qe[0], qe[1], qe[2:4]
    leg = a + b
    u1 = ca.vertcat(ca.sin(th1), ca.cos(th1))
    u2 = ca.vertcat(ca.sin(th2), ca.cos(th2))
    hip = p + leg * u1
    return {
        "stance_foot": p,
        "stance_mass": p + a * u1,
        "hip": hip,
        "swing_mass": hip - b * u2,
        "swing_foot": hip - leg * u2,
    }


def point_masses(q: np.ndarray, params: dict[str, float]) -> list[tuple[float, np.ndarray]]:
    """(mass, world position) of the three point masses, stance foot at the origin."""
    qe = ca.SX.sym("qe", 4)
    pts = ca.Function("pts", [qe], list(_points(qe, params["a"], params["b"]).values()))
    out = [np.array(v).ravel() for v in pts(np.concatenate((np.asarray(q, float), [0.0, 0.0])))]
    m, mh = params["m"], params["m_hip"]
    return [(m, out[1]), (mh, out[2]), (m, out[3])]


def build(
    slope: float, m: float, m_hip: float, a: float, b: float, min_step: float
) -> PassiveWalker:
    for label, value in (("m", m), ("m_hip", m_hip), ("a", a), ("b", b), ("min_step", min_step)):
        if not value > 0:
            raise ModelError(f"compass-gait: parameter {label} must be positive, got {value}")
    qe = ca.SX.sym("qe", 4)
    dqe = ca.SX.sym("dqe", 4)
    pts = _points(qe, a, b)
    masses = (("stance_mass", m), ("hip", m_hip), ("swing_mass", m))
    zero = ca.SX(0.0)
    kinetic = sum(
        (0.5 * mass * ca.sumsqr(ca.jtimes(pts[name], qe, dqe)) for name, mass in masses), zero
    )
    potential = sum((mass * GRAVITY * pts[name][1] for name, mass in masses), zero)
    Me = ca.hessian(kinetic, dqe)[0]

    # Swing dynamics in q = (θ₁, θ₂) with the stance foot pinned at the origin.
    x = ca.SX.sym("x", 4)
    q, dq = x[0:2], x[2:4]

    def on_stance(expr: ca.SX) -> ca.SX:
        return ca.substitute([expr], [qe, dqe], [ca.vertcat(q, 0, 0), ca.vertcat(dq, 0, 0)])[0]

    M = on_stance(Me[0:2, 0:2])
    L_q = on_stance(ca.gradient(kinetic - potential, qe)[0:2])
    Mdq = on_stance(ca.mtimes(Me[0:2, 0:2], dqe[0:2]))
    bias = ca.mtimes(ca.jacobian(Mdq, q), dq) - L_q
    ddq = ca.solve(M, -bias)

    # Impact in extended coordinates, then relabelling.
    E = on_stance(ca.jacobian(pts["swing_foot"], qe))
    Me_q = on_stance(Me)
    dqe_minus = ca.vertcat(dq, 0, 0)
    kkt = ca.blockcat([[Me_q, -E.T], [E, ca.SX.zeros(2, 2)]])
    sol = ca.solve(kkt, ca.vertcat(ca.mtimes(Me_q, dqe_minus), ca.SX.zeros(2)))
    dq_plus = sol[0:2]
    Delta = ca.vertcat(q[1], q[0], dq_plus[1], dq_plus[0])

    def height(point: ca.SX) -> ca.SX:  # perpendicular height above the slope
        return point[1] * np.cos(slope) + point[0] * np.sin(slope)

    def along(point: ca.SX) -> ca.SX:  # distance downhill along the slope
        return point[0] * np.cos(slope) - point[1] * np.sin(slope)

    swing_foot = on_stance(pts["swing_foot"])
    system = HybridSystem.from_expressions(
        x,
        f=ca.vertcat(dq, ddq),
        Delta=Delta,
        s=height(swing_foot),
        sigma=min_step - along(swing_foot),
        fall=-height(on_stance(pts["hip"])),
        state_names=("theta_stance", "theta_swing", "dtheta_stance", "dtheta_swing"),
        name="compass-gait",
        max_step_time=5.0,
    )
    energy = ca.Function("energy", [x], [on_stance(kinetic + potential)])
    impulse = ca.Function("impulse", [x], [sol[4:6]])
    params = {"slope": slope, "m": m, "m_hip": m_hip, "a": a, "b": b, "min_step": min_step}
    # Pre-impact state near the stable period-one gait at 3°, found by iterating the map.
    guess = np.array([0.3234, -0.2187, 1.4942, 1.8057])
    return PassiveWalker("compass-gait", params, system, guess, energy, impulse)


SPEC = ModelSpec(
    name="compass-gait",
    summary="Goswami et al. 1998 passive compass-gait biped (point masses, straight legs)",
    parameters=(
        Parameter("slope", np.deg2rad(3.0), "ground slope γ", "rad"),
        Parameter("m", 5.0, "leg mass", "kg"),
        Parameter("m_hip", 10.0, "hip mass m_H", "kg"),
        Parameter("a", 0.5, "foot to leg mass", "m"),
        Parameter("b", 0.5, "leg mass to hip", "m"),
        Parameter("min_step", 0.05, "least step length for an impact (scuffing filter)", "m"),
    ),
    build=build,
)
