"""Controllers: virtual constraints Γ(x, ξ) on a gait's orbit and the observer L(η)."""

from .constraints import ControlError, NominalOrbit, selector, unvec, vec
from .observer import AugmentedLoop, ObserverGain, default_gain, to_error

__all__ = [
    "AugmentedLoop",
    "ControlError",
    "NominalOrbit",
    "ObserverGain",
    "default_gain",
    "selector",
    "to_error",
    "unvec",
    "vec",
]
