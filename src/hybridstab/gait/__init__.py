"""Periodic gait design: direct collocation with IPOPT, then the exact closed-loop orbit."""

from .collocation import (
    CollocationResult,
    GaitSpec,
    Guess,
    MeshLevel,
    design_refined,
    design_step,
    initial_guess,
)
from .orbit import (
    ExactOrbit,
    GaitController,
    PiecewisePolynomial,
    exact_orbit,
    gait_controller,
    orbit_figures,
    orbit_reference,
    phase_coefficients,
)

__all__ = [
    "CollocationResult",
    "ExactOrbit",
    "GaitController",
    "GaitSpec",
    "Guess",
    "MeshLevel",
    "PiecewisePolynomial",
    "design_refined",
    "design_step",
    "exact_orbit",
    "gait_controller",
    "initial_guess",
    "orbit_figures",
    "orbit_reference",
    "phase_coefficients",
]
