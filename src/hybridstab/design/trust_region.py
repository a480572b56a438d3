"""One trust-region loop for the sequential convex designs of paper §V.

An :class:`Objective` (ρ(A) of the stability NMI (27), or the transient's kick κ) gives at
p its :class:`TaylorModel` in scaled, reduced coordinates Δp = S B Δc, and checks a step on
its TRUE functions; a :class:`Subproblem` (the BMI step (28)–(30), the spectral step, the
kick step) proposes Δc with ‖Δc‖ ≤ r on that model. Per iteration:

* the model is built once per point (a rejected step leaves p, and so the model, as is);
* a step the true objective rejects is re-solved on the same model in a trust region of
  half the smaller of r and the last ‖Δc‖, up to ``BACKTRACKS`` times, while that region
  stays at least 2 ``min_radius``;
* after an accepted step r doubles when the model predicted the fall well
  (``Objective.fit``) and the step reached 0.9 r, halves when it predicted it poorly, and
  stays otherwise; after a rejection it is half the smaller of r and the last ‖Δc‖;
* the design stops before an iteration once the objective is at most the target, after
  ``max_iter`` iterations, or with r below ``min_radius``.

The whole :class:`DesignState` is checkpointed after every iteration; passing it back
(also through its JSON) continues to the same result, because an iteration depends on
nothing but the state.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, fields
from typing import Generic, Literal, Protocol, Self, TypeVar

import numpy as np

#: Smaller steps tried within one iteration when the true objective rejects a step.
BACKTRACKS = 3

#: How well the Taylor model predicted an accepted step's fall of the objective.
Fit = Literal["good", "fair", "poor"]


@dataclass(frozen=True)
class Trial:
    """One step tried within an iteration: the trust radius it was solved in, the
    objective the Taylor model predicted after it and the true one (inf where the step was
    not evaluated: zero, inadmissible or screened out); for the kick design also the true ρ
    of A and the Taylor model's (None where not recorded). JSON: the list [radius,
    predicted, true], followed by ρ and the model's ρ where recorded."""

    radius: float
    predicted: float
    true: float
    rho: float | None = None
    rho_model: float | None = None

    def to_json(self) -> list[float]:
        extra = [v for v in (self.rho, self.rho_model) if v is not None]
        return [self.radius, self.predicted, self.true, *extra]

    @classmethod
    def from_json(cls, data: list[float]) -> Trial:
        """The trial of :meth:`to_json` (3 to 5 numbers)."""
        if not 3 <= len(data) <= 5:
            raise ValueError(f"a trial: expected 3 to 5 numbers, got {len(data)}")
        return cls(*(float(v) for v in data))


@dataclass(frozen=True)
class TaylorModel:
    """The objective at p and the first-order model of A there in the reduced, scaled
    coordinates: A(p + S B Δc) ≈ A + Σ_j Δc_j dA_j, with S the per-parameter scales and B
    (P × r) an orthonormal basis of the scaled directions that move the objective."""

    p: np.ndarray
    value: float  # the objective at p
    rho: float  # ρ(A)
    A: np.ndarray
    dA: np.ndarray  # (r, n, n)
    S: np.ndarray
    B: np.ndarray

    def point(self, dc: np.ndarray) -> np.ndarray:
        """The parameters p + S B Δc."""
        return self.p + self.S * (self.B @ dc)

    def A_model(self, dc: np.ndarray) -> np.ndarray:
        """The Taylor model A + Σ_j Δc_j dA_j."""
        return self.A + np.einsum("r,rab->ab", dc, self.dA)


@dataclass(frozen=True)
class Proposal:
    """A subproblem's step Δc, the objective its Taylor model predicts after it, the
    solver's status and seconds; ``gamma`` and ``weight`` the γ and w of a BMI step
    (28), ``rho_model`` the ρ of the model of A after a kick step (None where the
    subproblem has none)."""

    dc: np.ndarray
    predicted: float
    status: str
    seconds: float
    gamma: float | None = None
    weight: float | None = None
    rho_model: float | None = None

    @property
    def size(self) -> float:
        """‖Δc‖."""
        return float(np.linalg.norm(self.dc))


@dataclass(frozen=True)
class Attempt:
    """A proposal checked on the true objective: the point p + S B Δc, its :class:`Trial`,
    whether the objective accepts it (``note``: why not, when it says), the seconds spent
    on the true functions, and the true A there with its ρ (None and inf where not
    evaluated)."""

    proposal: Proposal
    p: np.ndarray
    trial: Trial
    accepted: bool
    note: str
    seconds: float
    rho: float
    A: np.ndarray | None


@dataclass
class Record:
    """Base of an iteration's record, a dataclass with the :class:`Trial` s it made. JSON:
    the dict of its fields, ``trials`` last, each trial as its list."""

    trials: list[Trial] = field(default_factory=list, kw_only=True)

    def to_json(self) -> dict:
        data = asdict(self)
        del data["trials"]
        return data | {"trials": [t.to_json() for t in self.trials]}

    @classmethod
    def from_json(cls, data: dict) -> Self:
        """The record of :meth:`to_json` (keys that are not its fields ignored)."""
        known = {f.name for f in fields(cls)} - {"trials"}
        values = {k: v for k, v in data.items() if k in known}
        return cls(**values, trials=[Trial.from_json(t) for t in data.get("trials", [])])


M = TypeVar("M", bound=TaylorModel)
M_contra = TypeVar("M_contra", bound=TaylorModel, contravariant=True)
R = TypeVar("R", bound=Record)
R_co = TypeVar("R_co", bound=Record, covariant=True)


class Subproblem(Protocol[M_contra]):
    """A step on the Taylor model within ``radius``, given every trial of the design so far
    (``seen``)."""

    def __call__(self, model: M_contra, radius: float, seen: list[Trial]) -> Proposal: ...


class Objective(Protocol[M, R_co]):
    """What a design minimizes: its model at p, the check of a step on the true functions,
    how well the model predicted an accepted step, and the iteration's record."""

    @property
    def name(self) -> str:
        """The objective's symbol in the stopping reason (ρ, κ)."""
        ...

    @property
    def seconds_key(self) -> str:
        """The record's key for the seconds spent on the true functions."""
        ...

    def model(self, p: np.ndarray) -> M:
        """The objective at p and its Taylor model there (from the sensitivities)."""
        ...

    def attempt(self, model: M, proposal: Proposal, radius: float) -> Attempt:
        """``proposal`` (solved within ``radius``) checked on the true functions."""
        ...

    def fit(self, model: M, trial: Trial) -> Fit:
        """How well ``model`` predicted the fall of the objective at an accepted trial."""
        ...

    def record(
        self, index: int, model: M, attempts: list[Attempt], value: float, seconds: dict
    ) -> R_co:
        """The record of iteration ``index``: its ``attempts`` on ``model``, the objective
        ``value`` after it and its ``seconds`` by part."""
        ...


@dataclass
class DesignState(Generic[R]):
    """Everything needed to continue a design: the parameters p, the objective's ``value``
    there (ρ or κ), the trust radius, the iteration records, why it stopped ("" while it
    runs) and the objective at the start. JSON: ``p``, ``rho`` (the value), ``rho_initial``,
    ``radius``, ``iterations`` and ``finished``."""

    p: np.ndarray
    value: float
    radius: float
    iterations: list[R] = field(default_factory=list)
    finished: str = ""
    value_initial: float = float("nan")

    def __post_init__(self) -> None:
        if not np.isfinite(self.value_initial):
            self.value_initial = self.value

    def to_json(self) -> dict:
        return {
            "p": self.p.tolist(),
            "rho": self.value,
            "rho_initial": self.value_initial,
            "radius": self.radius,
            "iterations": [it.to_json() for it in self.iterations],
            "finished": self.finished,
        }

    @classmethod
    def from_json(cls, data: dict, record: Callable[[dict], R]) -> DesignState[R]:
        """The state of :meth:`to_json`, each iteration rebuilt by ``record``."""
        return cls(
            np.array(data["p"], dtype=float),
            float(data["rho"]),
            float(data["radius"]),
            [record(it) for it in data["iterations"]],
            data.get("finished", ""),
            float(data.get("rho_initial", data["rho"])),
        )


def _stop_reason(
    state: DesignState, target: float, max_iter: int, min_radius: float, what: str
) -> str:
    """Why a design stops before its next iteration ("" to go on)."""
    if state.value <= target:
        return f"target {what} ≤ {target:g} reached"
    if len(state.iterations) >= max_iter:
        return f"iteration cap {max_iter} reached"
    if state.radius < min_radius:
        return f"stalled: trust region below {min_radius:g}"
    return ""


def _backtrack(
    objective: Objective[M, R],
    subproblem: Subproblem[M],
    model: M,
    radius: float,
    min_radius: float,
    seen: list[Trial],
) -> list[Attempt]:
    """The steps of one iteration, the last accepted or the last one tried."""
    attempts: list[Attempt] = []
    size = radius
    for _ in range(BACKTRACKS + 1):
        if attempts:
            radius = 0.5 * min(radius, size)
        proposal = subproblem(model, radius, seen + [a.trial for a in attempts])
        size = proposal.size
        attempts.append(objective.attempt(model, proposal, radius))
        if attempts[-1].accepted or size == 0 or radius / 2 < min_radius:
            break
    return attempts


def next_radius(last: Attempt, fit: Fit | None) -> float:
    """The trust radius after an iteration whose last step is ``last`` (``fit`` None: it
    was rejected); see the module docstring."""
    radius, size = last.trial.radius, last.proposal.size
    if not last.accepted:
        return 0.5 * (min(radius, size) if size > 0 else radius)
    if fit == "good" and size > 0.9 * radius:
        return 2 * radius
    return 0.5 * radius if fit == "poor" else radius


def trust_region_design(
    objective: Objective[M, R],
    subproblem: Subproblem[M],
    state: DesignState[R],
    *,
    target: float,
    max_iter: int,
    min_radius: float,
    checkpoint: Callable[[DesignState[R]], None] = lambda state: None,
    progress: Callable[[R], None] = lambda it: None,
) -> DesignState[R]:
    """Run the loop of the module docstring from ``state`` until it stops;
    ``checkpoint(state)`` follows every iteration and the end, ``progress(record)`` every
    iteration. Returns the state (changed in place)."""
    model: M | None = None
    while not state.finished:
        state.finished = _stop_reason(state, target, max_iter, min_radius, objective.name)
        if state.finished:
            break
        start = time.perf_counter()
        if model is None or model.p.tobytes() != state.p.tobytes():
            model = objective.model(state.p)
        seconds = {"sensitivities": time.perf_counter() - start}
        seen = [t for it in state.iterations for t in it.trials]
        attempts = _backtrack(objective, subproblem, model, state.radius, min_radius, seen)
        last = attempts[-1]
        seconds["sdp"] = sum(a.proposal.seconds for a in attempts)
        seconds[objective.seconds_key] = sum(a.seconds for a in attempts)
        if last.accepted:
            state.p, state.value = last.p, last.trial.true
        fit = objective.fit(model, last.trial) if last.accepted else None
        record = objective.record(len(state.iterations), model, attempts, state.value, seconds)
        state.radius = next_radius(last, fit)
        state.iterations.append(record)
        checkpoint(state)
        progress(record)
    checkpoint(state)
    return state
