"""The hybrid-dynamics core: Σ of paper eq. (1), simulation, orbits and Poincaré Jacobians."""

from .errors import (
    FallError,
    HybridSystemError,
    IntegrationError,
    NoImpactError,
    ShootingError,
    SimulationError,
)
from .mechanics import PhaseConstraints
from .numeric import NumericSystem, numeric
from .poincare import (
    MapValue,
    PeriodicOrbit,
    PoincareJacobian,
    find_periodic_orbit,
    poincare_jacobian,
    poincare_map,
)
from .simulate import Step, simulate
from .system import Breaks, HybridSystem

__all__ = [
    "Breaks",
    "FallError",
    "HybridSystem",
    "HybridSystemError",
    "IntegrationError",
    "MapValue",
    "NoImpactError",
    "NumericSystem",
    "PeriodicOrbit",
    "PhaseConstraints",
    "PoincareJacobian",
    "ShootingError",
    "SimulationError",
    "Step",
    "find_periodic_orbit",
    "numeric",
    "poincare_jacobian",
    "poincare_map",
    "simulate",
]
