"""Controller and observer designs of seed §VI-B and §VI-C as instances of the BMI loop.

* Controller: p = ξ = vec H (54 for the humanoid), from ξ0 = the actuated-coordinate
  selector; the true A11(ξ) and its exact sensitivities come from
  :class:`~hybridstab.design.sensitivity.OrbitLinearization`; a step is admissible only if
  the decoupling matrix stays invertible with condition number ≤ ``decoupling_limit``
  along the orbit (a prototype's torques exploded as it grew from ~170 to ~6e3).
* Observer: p = (vec L0, log ε) (271), from η0 = ``control.default_gain``; ε moves through
  log ε (∂/∂log ε = ε ∂/∂ε), and the L0 entries are scaled by their RMS, so that a trust
  region on ‖Δc‖ is a relative change of the gain.
"""

from __future__ import annotations

import numpy as np

from ..control.constraints import ControlError, NominalOrbit, unvec, vec
from ..control.observer import ObserverGain
from .bmi import DesignState, bmi_design
from .sensitivity import OrbitLinearization


def design_controller(
    lin: OrbitLinearization,
    H0: np.ndarray,
    *,
    target: float = 0.76,
    max_iter: int = 10,
    decoupling_limit: float = 2e3,
    weight0: float = 500.0,
    radius: float = 0.6,
    **options,
) -> DesignState:
    """Stabilize A11 from H0; the state's ``p`` is ξ = vec H.

    The first trust region ``radius`` (in ξ, whose entries are O(1)) matters: on the
    humanoid's reference gait the spectral steps reached ρ(A11) 0.594 in 5 iterations
    from 0.6, but needed 9 iterations to 0.760 from 0.3, and from 1.0 were still at 1.008
    after 5 (their long first steps left the region where the Taylor model holds)."""
    nominal: NominalOrbit = lin.nominal
    m = nominal.m

    def admissible(p: np.ndarray) -> str:
        try:
            nominal.check_decoupling(unvec(p, m), count=51, limit=decoupling_limit)
        except ControlError as exc:
            return str(exc)
        return ""

    def sensitivity(p):
        result = lin.controller(unvec(p, m))
        return result.A11, result.dA11

    return bmi_design(
        lambda p: lin.controller(unvec(p, m), sensitivities=False).A11,
        sensitivity,
        vec(H0),
        lambda p: np.ones_like(p),
        target=target,
        max_iter=max_iter,
        admissible=admissible,
        weight0=weight0,
        radius=radius,
        **options,
    )


def observer_parameters(gain: ObserverGain) -> np.ndarray:
    """The design coordinates (vec L0, log ε) of a gain."""
    return np.append(gain.L0.reshape(-1, order="F"), np.log(gain.eps))


def observer_gain(p: np.ndarray, n: int) -> ObserverGain:
    return ObserverGain.from_eta(np.append(p[:-1], np.exp(p[-1])), n)


def design_observer(
    lin: OrbitLinearization,
    gain0: ObserverGain,
    *,
    target: float = 0.0053,
    max_iter: int = 25,
    **options,
) -> DesignState:
    """Stabilize A22 from gain0; the state's ``p`` is (vec L0, log ε)."""
    n = lin.n

    def sensitivity(p):
        gain = observer_gain(p, n)
        result = lin.observer(gain)
        dA = result.dA22.copy()
        dA[-1] *= gain.eps  # ∂/∂log ε
        return result.A22, dA

    def scale(p: np.ndarray) -> np.ndarray:
        S = np.full(p.size, float(np.sqrt(np.mean(p[:-1] ** 2))) or 1.0)
        S[-1] = 1.0
        return S

    return bmi_design(
        lambda p: lin.observer(observer_gain(p, n), sensitivities=False).A22,
        sensitivity,
        observer_parameters(gain0),
        scale,
        target=target,
        max_iter=max_iter,
        **options,
    )
