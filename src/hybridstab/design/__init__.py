"""Design of stabilizing controllers and observers: Jacobians, sensitivities, BMIs."""

from .sensitivity import (
    ControllerJacobian,
    KickJacobian,
    ObserverJacobian,
    OrbitLinearization,
    dominant_eigenvalues,
    spectral_radius,
)

__all__ = [
    "ControllerJacobian",
    "KickJacobian",
    "ObserverJacobian",
    "OrbitLinearization",
    "dominant_eigenvalues",
    "spectral_radius",
]
