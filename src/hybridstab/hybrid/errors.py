"""Named failures of the hybrid core. Each simulation failure carries where it happened."""

from __future__ import annotations

import numpy as np


class HybridSystemError(ValueError):
    """A hybrid system (or one of its pieces) is malformed; the message names the piece."""


class SimulationError(RuntimeError):
    """A simulation could not continue; carries the step number, time and state."""

    def __init__(self, message: str, *, step: int, t: float, x: np.ndarray) -> None:
        self.step = step
        self.t = float(t)
        self.x = np.asarray(x, dtype=float).copy()
        self.reason = message
        state = np.array2string(self.x, precision=6, max_line_width=10_000)
        super().__init__(f"step {step}, t = {self.t:.6g}: {message}; x = {state}")


class NoImpactError(SimulationError):
    """The guard was not reached within the time bound of one step."""


class FallError(SimulationError):
    """The model's fall condition fall(x) > 0 became true."""


class IntegrationError(SimulationError):
    """The ODE integrator failed (step size underflow, non-finite state, ...)."""


class ShootingError(RuntimeError):
    """Newton shooting for a periodic orbit did not converge."""
