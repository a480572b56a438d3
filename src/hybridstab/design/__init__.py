"""Design of stabilizing controllers and observers: Jacobians, sensitivities, BMIs."""

from .sensitivity import Jacobians, OrbitLinearization, dominant_eigenvalues, spectral_radius

__all__ = ["Jacobians", "OrbitLinearization", "dominant_eigenvalues", "spectral_radius"]
