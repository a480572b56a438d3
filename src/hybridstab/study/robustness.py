"""Robustness study: Monte-Carlo walks of a designed run folder on Dask (issue 17).

A study walks the designed closed loop (``design.npz``'s ξ and η) of a run folder from
many perturbed starts and counts how often it keeps walking. Scenario families:

``estimation``
    The plant starts at x0 = Δ(x*), the estimate off by e0 = x0 − x̂0 in a uniformly random
    direction of the velocity subspace (``subspace="state"``: of the whole state), of norm
    ``magnitude`` × E90, where E90 = ‖e0‖ of the paper's walk (``walk(velocity_error=0.9)``:
    every velocity estimate 90% low). Each magnitude also has one reference row in the
    paper's own direction (``velocity_error = 0.9 × magnitude``, so magnitude 1 is the
    paper's walk bit for bit).
``offset``
    The plant itself starts off the orbit, at x0 + δ, with the paper's 90% velocity
    estimation error of that start. δ: a standard normal vector of the state space
    projected onto the tangent space of the guard at x0 (∂s/∂x(x0) δ = 0), scaled to
    ‖δ‖ = ``magnitude`` (absolute, in the state's units, as the walk's section errors),
    then moved back onto the guard s(x) = 0 by Newton steps along ∂s/∂x (a change of second
    order in ‖δ‖): the swing foot starts on the ground. Directions whose swing foot would
    start moving into the ground (ṡ < 0) are drawn again.
``mismatch``
    The plant's link masses and inertias (each link's mass and its whole inertia tensor)
    are scaled by independent factors uniform in [1 − δ, 1 + δ], δ = ``magnitude`` < 1,
    while controller and observer keep the nominal model; the paper's 90% velocity
    estimation error. The plant is a :class:`~hybridstab.models.robot.Robot` of the scaled
    description walked with ``walk(plant=...)`` (:class:`~hybridstab.control.walk.
    AugmentedLoop`'s ``plant``): its own flow, impact, guard and sensors; the contact forces checked
    are the plant's. Each such plant compiles its own code (cached on disk like any model).

Scenarios come from ``numpy.random.default_rng`` seeded per (study seed, family, magnitude),
so the same seed gives the same scenarios, whichever other families or magnitudes a study
has. Walks run on ``dask.distributed`` (a ``LocalCluster`` of one single-threaded worker
process per core, or the cluster at a scheduler address); each worker loads the run folder
once (:func:`load_context`, keyed by path and content digest) and reuses it.

Files in the output folder (the run folder by default): ``robustness.jsonl`` (a header line
with the settings, then one outcome per line, appended and flushed as each scenario
finishes), ``robustness.json`` (the summary) and ``robustness.png``/``.svg`` (success rate
against magnitude per family with 95% Wilson intervals).
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import json
import math
import os
import socket
import statistics
import sys
import time
import tomllib
import uuid
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from ..control.saturation import DEFAULT_MARGIN, DEFAULT_SATURATED_STEPS, Saturation
from ..gait.files import SENSOR_SETS
from ..storage import sha256_file, write_json
from .engine import (
    Engine,
    StudyError,
    append_record,
    one_line,
    open_results,
)

if TYPE_CHECKING:  # the workers import the numerics when they load a folder
    from ..control import NominalOrbit, ObserverGain
    from ..hybrid import NumericSystem
    from ..models.robot import Robot

#: The families; new ones go at the end (their index seeds the scenarios).
FAMILIES = ("estimation", "offset", "mismatch", "terrain", "noise")
#: Default magnitudes: estimation in units of E90, offset in state units, mismatch as δ.
DEFAULT_MAGNITUDES = {
    "estimation": (0.1, 0.25, 0.5, 1.0, 2.0),
    "offset": (0.02, 0.05, 0.1, 0.2),
    "mismatch": (0.05, 0.1, 0.2, 0.3),
    "terrain": (0.005, 0.01, 0.02, 0.04),
    "noise": (0.01, 0.03, 0.1, 0.3),
}
#: Largest magnitude per family (estimation: the paper-direction row's velocity_error
#: 0.9 × magnitude must stay below the walk's limit of 10; mismatch: factors stay > 0).
MAX_MAGNITUDE = {
    "estimation": 10.0, "offset": 100.0, "mismatch": 1.0, "terrain": 0.5, "noise": 90.0,
}  # fmt: skip
SUBSPACES = ("velocity", "state")
#: The study's walk: compiled RK4 steps of this many seconds
#: (:mod:`hybridstab.control.fixed_step`); ``dt = 0`` walks with the adaptive DOP853 at
#: ``tol`` instead. bench/robustness.py measures both against the 1e-12 reference.
STUDY_DT = 0.002
#: The adaptive walk's tolerance (rtol = atol) where ``dt = 0``.
STUDY_TOL = 1e-8
DEFAULT_STEPS = 30
DEFAULT_SCENARIOS = 20
#: The walk's friction limit (as the ``simulate`` stage uses it).
DEFAULT_MU = 0.6
#: The sample rate (Hz) of the ``noise`` family's measurements.
DEFAULT_NOISE_RATE = 1000.0
#: The paper's initial velocity estimation error (a fraction).
PAPER_VELOCITY_ERROR = 0.9

FORMAT = "hybridstab-robustness/1"
SUMMARY_FORMAT = "hybridstab-robustness-summary/1"
RESULTS = "robustness.jsonl"
SUMMARY = "robustness.json"
FIGURE = "robustness"
#: Files of a run folder a study reads: their digest keys the workers' caches and the
#: settings a study resumes with.
DIGEST_FILES = ("gait.json", "gait.npz", "design.npz")
#: z of a two-sided 95% interval.
Z95 = 1.959963984540054


# -- records ---------------------------------------------------------------------------------
@dataclass(frozen=True)
class Scenario:
    """One perturbed start: ``family``, its ``magnitude``, the study ``seed``, ``index``
    (0, 1, … for random rows; -1 for the paper-direction row of ``estimation``) and the
    ``parameters`` the worker walks with (JSON: numbers and lists of numbers)."""

    family: str
    magnitude: float
    index: int
    seed: int
    parameters: dict

    @property
    def key(self) -> str:
        """The scenario's identity in the results file."""
        row = "paper" if self.index < 0 else str(self.index)
        return f"{self.family}/{self.magnitude!r}/{row}"

    @property
    def reference(self) -> bool:
        return self.index < 0

    def to_json(self) -> dict:
        return {
            "key": self.key,
            "family": self.family,
            "magnitude": self.magnitude,
            "index": self.index,
            "seed": self.seed,
            "parameters": self.parameters,
        }

    @classmethod
    def from_json(cls, data: Mapping) -> Scenario:
        return cls(
            str(data["family"]),
            float(data["magnitude"]),
            int(data["index"]),
            int(data["seed"]),
            dict(data["parameters"]),
        )


#: Outcome fields that depend on where and how fast a scenario ran, not on what it did.
TIMING_FIELDS = ("seconds", "cpu_seconds", "load_seconds", "worker")


@dataclass
class Outcome:
    """What one scenario did. ``status``: ``"walked"`` (all steps), ``"fell"`` or ``"error"``
    (the scenario raised: ``error`` holds the message). ``steps``: steps completed;
    ``failure_step``: the step the fall happened in (None without one); ``cause`` one of
    :data:`hybridstab.control.walk.CAUSES`, ``fall`` the walk's message, ``fall_time``
    the walk's ``fall_time`` (0.0: the initial torque Γ(x̂0) already broke the contact).
    Errors at the k-th pre-impact section: ``final_*`` at the last one completed.
    ``seconds``: the walk's wall time, ``cpu_seconds`` its process's CPU time (what a loaded
    machine does not inflate), ``load_seconds`` the folder's load where this task loaded
    it. ``integrator``: ``"rk4"`` (the fixed step), ``"dop853"`` (the adaptive one), or
    ``"dop853 after rk4"`` where the fixed-step walk's state stopped being finite and the
    scenario was walked again adaptively (see :func:`run_scenario`)."""

    key: str
    family: str
    magnitude: float
    index: int
    seed: int
    parameters: dict
    status: str
    steps: int = 0
    fell: bool = False
    failure_step: int | None = None
    cause: str = ""
    fall: str = ""
    fall_time: float | None = None
    initial_estimation_error: float | None = None
    final_section_error: float | None = None
    final_estimation_error: float | None = None
    peak_friction_ratio: float | None = None
    min_normal_force: float | None = None
    peak_torque: float | None = None
    rms_torque: float | None = None
    rms_estimation_error: float | None = None
    seconds: float = 0.0
    cpu_seconds: float = 0.0
    load_seconds: float = 0.0
    error: str = ""
    worker: str = ""
    integrator: str = ""

    def to_json(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_json(cls, data: Mapping) -> Outcome:
        names = {f.name for f in dataclasses.fields(cls)}
        return cls(**{k: v for k, v in data.items() if k in names})

    def essentials(self) -> dict:
        """The record without its timings and worker: what must agree between two runs of
        the same scenario."""
        return {k: v for k, v in self.to_json().items() if k not in TIMING_FIELDS}


@dataclass(frozen=True)
class Progress:
    """What a study's ``progress`` callback sees after each scenario."""

    done: int
    total: int
    failures: int
    errors: int
    outcome: Outcome


@dataclass
class StudyResult:
    """A finished (or resumed and finished) study: its summary (as in ``robustness.json``),
    every outcome recorded, and the files written."""

    summary: dict
    outcomes: list[Outcome]
    results_path: Path
    summary_path: Path
    figures: list[Path] = field(default_factory=list)


# -- the run folder --------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class Context:
    """A designed run folder, loaded: the nominal orbit, (H, gain), x0 = Δ(x*) and the
    paper's error norm E90 (what scenarios are generated from and walked with)."""

    folder: str
    digest: str
    nominal: NominalOrbit
    H: np.ndarray
    gain: ObserverGain
    x0: np.ndarray
    reference_norm: float
    loop: NumericSystem

    @property
    def robot(self) -> Robot:
        return self.nominal.robot

    def saturation(self, margin: float) -> Saturation | None:
        """The walks' input saturation of ``margin`` (None for 0), built once per margin."""
        if margin <= 0:
            return None
        cache = self.__dict__.setdefault("_saturations", {})
        if margin not in cache:
            cache[margin] = Saturation.from_orbit(self.nominal, self.H, margin)
        return cache[margin]

    def guard(self, x: np.ndarray) -> tuple[float, np.ndarray]:
        """(s(x), ∂s/∂x(x)) of the plant's guard."""
        return self.loop.s(x), self.loop.ds(x)


#: Contexts loaded in this process (driver or worker), the latest few.
CONTEXTS_KEPT = 2
_CONTEXTS: dict[tuple[str, str], Context] = {}


def folder_digest(folder: Path) -> str:
    """SHA-256 over the files a study reads (:data:`DIGEST_FILES`), and the table of the
    design's sensor set where that is one of the folder's own (its SENSOR_SETS file may
    gain other sets without changing the design)."""
    digest = hashlib.sha256()
    for name in DIGEST_FILES:
        digest.update(f"{name}:{sha256_file(Path(folder) / name)};".encode())
    table = _own_sensor_table(Path(folder))
    if table is not None:
        digest.update(f"{SENSOR_SETS}:{json.dumps(table, sort_keys=True)};".encode())
    return digest.hexdigest()


def _own_sensor_table(folder: Path):
    """The folder's own ``[sensors.NAME]`` table of the design's set NAME, None where the
    design uses none of them ("unreadable" where a file cannot be read: a digest that
    the loaders' own errors then explain)."""
    path = folder / SENSOR_SETS
    if not path.is_file():
        return None
    try:
        name = json.loads((folder / "design.json").read_text(encoding="utf-8")).get("sensors")
        with open(path, "rb") as fh:
            return tomllib.load(fh).get("sensors", {}).get(name)
    except (OSError, ValueError, AttributeError):  # TOMLDecodeError is a ValueError
        return "unreadable"


def load_context(folder: Path | str, digest: str | None = None) -> Context:
    """The designed folder, loaded once per process and content: a later call with the
    same path and digest returns the same object. With ``digest`` the folder must still
    have it (a worker checks that the folder is the one the study was planned on)."""
    from ..control import NominalOrbit
    from ..control.walk import initial_estimate
    from ..hybrid import numeric
    from ..report.stages import StageError, _open_gait, designed_parameters

    path = Path(folder).resolve()
    if digest is not None and (str(path), digest) in _CONTEXTS:
        return _CONTEXTS[(str(path), digest)]
    if not path.is_dir():
        raise StudyError(f"{folder}: no such folder")
    if not (path / "design.npz").is_file():
        raise StudyError(
            f"{folder}: no design (design.npz): run `hybridstab design {folder}` first"
        )
    before = folder_digest(path)
    if digest is not None and before != digest:
        raise StudyError(f"{folder}: its gait or design changed since the study was planned")
    if (str(path), before) in _CONTEXTS:
        return _CONTEXTS[(str(path), before)]
    try:
        gait = _open_gait(path, None)
        H, gain, sensors = designed_parameters(path, gait.robot)
    except StageError as exc:
        raise StudyError(" ".join(str(exc).split())) from None
    nominal = NominalOrbit.from_gait(gait, sensors)
    if folder_digest(path) != before:
        raise StudyError(f"{folder}: its gait or design changed while it was loaded")
    loop = numeric(nominal.closed_loop(H))
    x0 = loop.Delta(nominal.x_star)
    e90 = float(np.linalg.norm(x0 - initial_estimate(x0, PAPER_VELOCITY_ERROR)))
    context = Context(str(path), before, nominal, H, gain, x0, e90, loop)
    while len(_CONTEXTS) >= CONTEXTS_KEPT:
        del _CONTEXTS[next(iter(_CONTEXTS))]
    _CONTEXTS[(str(path), before)] = context
    return context


# -- scenarios -------------------------------------------------------------------------------
def _rng(seed: int, family: str, magnitude: float) -> np.random.Generator:
    """The generator of one (family, magnitude) of a study seed."""
    bits = int(np.float64(magnitude).view(np.uint64))
    return np.random.default_rng(
        np.random.SeedSequence(seed, spawn_key=(FAMILIES.index(family), bits))
    )


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v)


def generate_scenarios(
    context: Context,
    families: Sequence[str],
    magnitudes: Mapping[str, Sequence[float]],
    scenarios: int,
    seed: int,
    subspace: str = "velocity",
    noise_rate: float = DEFAULT_NOISE_RATE,
) -> list[Scenario]:
    """``scenarios`` random rows per family and magnitude (plus the paper-direction row of
    each ``estimation`` magnitude), in the order families × magnitudes × rows."""
    robot = context.robot
    n, nq = robot.n, robot.nq
    rows: list[Scenario] = []
    for family in families:
        for magnitude in magnitudes[family]:
            m = float(magnitude)
            rng = _rng(seed, family, m)
            if family == "estimation":
                rows.append(Scenario(family, m, -1, seed, {
                    "subspace": "velocity", "velocity_error": PAPER_VELOCITY_ERROR * m,
                }))  # fmt: skip
                for i in range(scenarios):
                    d = np.zeros(n)
                    if subspace == "velocity":
                        d[nq:] = rng.standard_normal(nq)
                    else:
                        d = rng.standard_normal(n)
                    error = m * context.reference_norm * _unit(d)
                    rows.append(Scenario(family, m, i, seed, {
                        "subspace": subspace, "error": error.tolist(),
                    }))  # fmt: skip
            elif family == "offset":
                for i in range(scenarios):
                    rows.append(Scenario(family, m, i, seed, _offset(context, rng, m)))
            elif family == "terrain":
                for i in range(scenarios):  # the heights themselves are drawn per step
                    rows.append(Scenario(family, m, i, seed, {
                        "height": m, "draw": int(rng.integers(2**63 - 1)),
                    }))  # fmt: skip
            elif family == "noise":
                for i in range(scenarios):
                    rows.append(Scenario(family, m, i, seed, {
                        "sigma_deg": m, "rate": noise_rate, "draw": int(rng.integers(2**63 - 1)),
                    }))  # fmt: skip
            elif family == "mismatch":
                links = len(robot.desc.links)
                for i in range(scenarios):
                    mass = rng.uniform(1 - m, 1 + m, links)
                    inertia = rng.uniform(1 - m, 1 + m, links)
                    rows.append(Scenario(family, m, i, seed, {
                        "mass_factors": mass.tolist(), "inertia_factors": inertia.tolist(),
                    }))  # fmt: skip
            else:
                raise StudyError(f"family: expected one of {', '.join(FAMILIES)}, got {family!r}")
    return rows


#: Most draws of an offset direction before the family gives up (a start moving the swing
#: foot into the ground is drawn again).
OFFSET_DRAWS = 1000


def _offset(context: Context, rng: np.random.Generator, magnitude: float) -> dict:
    """δ in the guard's tangent space at x0, ‖δ‖ = magnitude, moved onto s = 0 (see the
    module docstring)."""
    x0 = context.x0
    nq = context.robot.nq
    _, g0 = context.guard(x0)
    for _ in range(OFFSET_DRAWS):
        d = rng.standard_normal(x0.size)
        d -= (g0 @ d) / (g0 @ g0) * g0
        x = x0 + magnitude * _unit(d)
        for _ in range(50):
            s, g = context.guard(x)
            if abs(s) <= 1e-14:
                break
            x = x - s / (g @ g) * g
        s, g = context.guard(x)
        lift = float(g[:nq] @ x[nq:])  # ṡ = ∂s/∂q q̇ (s depends on q only)
        if lift >= 0 and abs(s) <= 1e-12:
            return {"offset": (x - x0).tolist(), "liftoff_rate": lift}
    raise StudyError(
        f"offset: no start of norm {magnitude} with the swing foot leaving the ground "
        f"in {OFFSET_DRAWS} draws"
    )


def mismatched_robot(robot, mass_factors: Sequence[float], inertia_factors: Sequence[float]):
    """``robot`` with each link's mass and inertia tensor scaled by its factors (the
    centres of mass, kinematics, actuators and sensors unchanged)."""
    from ..models.robot import Robot

    desc = robot.desc
    if len(mass_factors) != len(desc.links) or len(inertia_factors) != len(desc.links):
        raise StudyError(
            f"mismatch: expected {len(desc.links)} factors per kind, "
            f"got {len(mass_factors)} and {len(inertia_factors)}"
        )
    links = tuple(
        dataclasses.replace(link, mass=link.mass * float(fm), inertia=link.inertia * float(fi))
        for link, fm, fi in zip(desc.links, mass_factors, inertia_factors, strict=True)
    )
    return Robot(dataclasses.replace(desc, links=links, name=f"{desc.name}-mismatch"))


# -- one scenario (on a worker) --------------------------------------------------------------
def _number(value) -> float | None:
    value = float(value)
    return value if math.isfinite(value) else None


def _forget_compiled(forget: bool):
    """The numeric layer's :func:`~hybridstab.hybrid.numeric.compiled_scope` when ``forget``
    (a mismatched plant per scenario grew a rabbit worker by ~6 MB a scenario)."""
    from ..hybrid.numeric import compiled_scope

    return compiled_scope() if forget else contextlib.nullcontext()


def walk_past_blowups(nominal, H, gain, rewalk_tol: float | None = None, **options):
    """(``control.walk.walk(nominal, H, gain, **options)``, whether it was walked again): a
    fixed-step walk (``dt`` in ``options``) whose state stops being finite (cause
    "integration") is walked again by DOP853 at ``rewalk_tol`` (None: the walk's own), because a
    fixed step that blows up is the integrator's failure, not the robot's (a fast observer
    is stiff). Noise walks are not: their sampled measurements need the fixed step."""
    from ..control.walk import walk

    result = walk(nominal, H, gain, **options)
    blew_up = "dt" in options and result.fell and result.cause == "integration"
    if not blew_up or "noise" in options:
        return result, False
    options = {k: v for k, v in options.items() if k != "dt"}
    if rewalk_tol is not None:
        options["tol"] = rewalk_tol
    return walk(nominal, H, gain, **options), True


def run_scenario(
    folder: str,
    digest: str,
    scenario: Mapping,
    steps: int,
    tol: float,
    mu: float = DEFAULT_MU,
    dt: float = STUDY_DT,
    saturation: float = DEFAULT_MARGIN,
    saturated_steps: int | None = DEFAULT_SATURATED_STEPS,
) -> dict:
    """Walk one scenario (a :meth:`Scenario.to_json` dict), the input clipped by the
    ``saturation`` margin (0: not at all) in the first ``saturated_steps`` steps (None:
    every step), and return its :class:`Outcome` as a dict;
    never raises for the scenario's own failures (an exception is recorded as status
    ``"error"`` with its message). With ``dt`` > 0 the walk takes compiled RK4 steps; one
    whose state stops being finite (cause ``"integration"``) is walked again by the
    adaptive DOP853 at ``tol``, whose outcome is recorded (noise walks excepted: their
    sampled measurements need the fixed step)."""
    from ..control.walk import Noise

    sc = Scenario.from_json(scenario)
    record = Outcome(sc.key, sc.family, sc.magnitude, sc.index, sc.seed, sc.parameters, "error")
    record.worker = f"{socket.gethostname()}:{os.getpid()}"
    start = time.perf_counter()
    try:
        loaded = (str(Path(folder).resolve()), digest) in _CONTEXTS
        context = load_context(folder, digest)
        if not loaded:
            record.load_seconds = time.perf_counter() - start
        p = sc.parameters
        options: dict = {}
        if sc.family == "estimation":
            if "velocity_error" in p:
                options["velocity_error"] = float(p["velocity_error"])
            else:
                options["x_hat0"] = context.x0 - np.asarray(p["error"], dtype=float)
        elif sc.family == "offset":
            options["offset"] = np.asarray(p["offset"], dtype=float)
        elif sc.family == "terrain":  # on the orbit, the estimate exact: the ground alone
            options["velocity_error"] = 0.0
            h = float(p["height"])
            options["ground"] = np.random.default_rng(int(p["draw"])).uniform(-h, h, steps)
        elif sc.family == "noise":  # on the orbit, the estimate exact: the sensors alone
            options["velocity_error"] = 0.0
            sigma = math.radians(float(p["sigma_deg"]))
            options["noise"] = Noise(float(p["rate"]), sigma, int(p["draw"]))
        elif sc.family == "mismatch":
            options["plant"] = mismatched_robot(
                context.robot, p["mass_factors"], p["inertia_factors"]
            )
        else:
            raise StudyError(f"family: expected one of {', '.join(FAMILIES)}, got {sc.family!r}")
        options["saturation"] = context.saturation(saturation)
        options["saturated_steps"] = saturated_steps
        begin, cpu = time.perf_counter(), time.process_time()
        if dt > 0:
            options["dt"] = dt
        else:
            options["tol"] = tol
        with _forget_compiled(sc.family == "mismatch"):
            result, again = walk_past_blowups(
                context.nominal, context.H, context.gain, rewalk_tol=tol,
                steps=steps, mu=mu, keep=0, **options,
            )  # fmt: skip
            record.integrator = "dop853 after rk4" if again else ("rk4" if dt > 0 else "dop853")
        record.seconds = time.perf_counter() - begin
        record.cpu_seconds = time.process_time() - cpu
    except Exception as exc:  # noqa: BLE001 — a scenario's failure is its outcome
        record.error = one_line(exc)
        record.seconds = time.perf_counter() - start
        return record.to_json()
    record.status = "fell" if result.fell else "walked"
    record.steps = result.steps
    record.fell = result.fell
    record.cause = result.cause
    record.fall = result.fall
    if result.fell:
        # A simulator error ends a step that is not counted; a contact check fails in a
        # step that is.
        counted = result.cause in ("foot-lifts", "friction")
        record.failure_step = result.steps if counted else result.steps + 1
        record.fall_time = _number(result.fall_time)
    record.initial_estimation_error = _number(result.initial_estimation_error)
    if result.section_error:
        record.final_section_error = _number(result.section_error[-1])
        record.final_estimation_error = _number(result.estimation_error[-1])
        record.peak_friction_ratio = _number(max(result.max_friction_ratio))
        record.min_normal_force = _number(min(result.min_normal_force))
        record.peak_torque = _number(max(result.peak_torque))
        durations = np.diff(np.concatenate(([0.0], result.impact_times)))
        for name in ("rms_torque", "rms_estimation_error"):
            per_step = np.asarray(getattr(result, name))
            value = math.sqrt(float(per_step**2 @ durations) / float(durations.sum()))
            setattr(record, name, _number(value))
    return record.to_json()


# -- statistics ------------------------------------------------------------------------------
def wilson_interval(successes: int, trials: int, z: float = Z95) -> tuple[float, float]:
    """The Wilson score interval of a binomial proportion (95% for the default z)."""
    if trials <= 0:
        raise ValueError(f"trials: expected a positive number, got {trials}")
    if not 0 <= successes <= trials:
        raise ValueError(f"successes: expected 0 … {trials}, got {successes}")
    p = successes / trials
    z2 = z * z
    centre = (p + z2 / (2 * trials)) / (1 + z2 / trials)
    half = z / (1 + z2 / trials) * math.sqrt(p * (1 - p) / trials + z2 / (4 * trials**2))
    # At 0 or n successes a bound is 0 or 1 exactly (rounding would leave 1 − 1e-16).
    lo = 0.0 if successes == 0 else max(0.0, centre - half)
    hi = 1.0 if successes == trials else min(1.0, centre + half)
    return lo, hi


def summarize(outcomes: Iterable[Outcome], settings: Mapping) -> list[dict]:
    """Per family and magnitude (in the settings' order): the random rows' counts, success
    rate with its 95% Wilson interval, median step of failure and causes; for
    ``estimation`` also the paper-direction row."""
    by_group: dict[tuple[str, float], list[Outcome]] = {}
    paper: dict[tuple[str, float], Outcome] = {}
    for o in outcomes:
        if o.index < 0:
            paper[(o.family, o.magnitude)] = o
        else:
            by_group.setdefault((o.family, o.magnitude), []).append(o)
    rows = []
    for family in settings["families"]:
        for magnitude in settings["magnitudes"][family]:
            group = by_group.get((family, float(magnitude)), [])
            walked = [o for o in group if o.status != "error"]
            fell = [o for o in walked if o.fell]
            successes = len(walked) - len(fell)
            causes: dict[str, int] = {}
            for o in fell:
                causes[o.cause] = causes.get(o.cause, 0) + 1
            row = {
                "family": family,
                "magnitude": float(magnitude),
                "planned": settings["scenarios"],
                "recorded": len(group),
                "walked": len(walked),
                "successes": successes,
                "failures": len(fell),
                "errors": len(group) - len(walked),
                "success_rate": successes / len(walked) if walked else None,
                "wilson_95": list(wilson_interval(successes, len(walked))) if walked else None,
                "median_failure_step": (
                    statistics.median(o.failure_step or 0 for o in fell) if fell else None
                ),
                # Censored at the study's steps: a lower bound of the mean first passage.
                "mean_steps": statistics.mean(o.steps for o in walked) if walked else None,
                "causes": causes,
                # Contact falls at the initial state: the first torque, from the initial
                # estimate alone, breaks the contact before any observer gain acts.
                "falls_at_start": sum(
                    o.fall_time == 0.0 and o.cause in ("foot-lifts", "friction") for o in fell
                ),
            }
            for name in ("rms_estimation_error", "rms_torque", "peak_torque"):
                values = [getattr(o, name) for o in walked if getattr(o, name) is not None]
                row[f"median_{name}"] = statistics.median(values) if values else None
            if family == "estimation":
                ref = paper.get((family, float(magnitude)))
                row["paper_direction"] = None if ref is None else {
                    "status": ref.status, "steps": ref.steps, "failure_step": ref.failure_step,
                    "cause": ref.cause, "error": ref.error,
                }  # fmt: skip
            rows.append(row)
    return rows


def result_line(row: Mapping) -> str:
    """One line of a family/magnitude's result, as the command prints it."""
    head = f"{row['family']:<10} {row['magnitude']:<8g}"
    if not row["walked"]:
        text = f"{head} no walks recorded"
    else:
        lo, hi = row["wilson_95"]
        text = (
            f"{head} success {row['successes']}/{row['walked']} = {100 * row['success_rate']:.1f}%"
            f" [95% {100 * lo:.1f}–{100 * hi:.1f}%]"
        )
        if row["failures"]:
            causes = ", ".join(f"{k} {v}" for k, v in sorted(row["causes"].items()))
            text += f"; median failure step {row['median_failure_step']:g} ({causes})"
            if row.get("falls_at_start"):
                text += f", {row['falls_at_start']} at t = 0⁺"
        if row["family"] == "terrain" and row.get("mean_steps") is not None:
            text += f"; mean steps walked {row['mean_steps']:.3g}"
        if row["family"] == "noise" and row.get("median_rms_torque") is not None:
            text += (
                f"; median RMS estimation error {row['median_rms_estimation_error']:.3g}, "
                f"RMS torque {row['median_rms_torque']:.3g} N·m, "
                f"peak {row['median_peak_torque']:.3g} N·m"
            )
    if row["errors"]:
        text += f"; {row['errors']} errors"
    ref = row.get("paper_direction")
    if ref is not None:
        what = {"walked": f"walked {ref['steps']}", "error": "error"}.get(
            ref["status"], f"fell at step {ref['failure_step']} ({ref['cause']})"
        )
        text += f"; paper direction {what}"
    return text


# -- settings and the results file -----------------------------------------------------------
def _check_inputs(
    families,
    magnitudes,
    scenarios,
    steps,
    seed,
    tol,
    mu,
    subspace,
    workers,
    dt,
    noise_rate,
    saturation,
    saturated_steps,
) -> tuple[tuple[str, ...], dict[str, tuple[float, ...]]]:
    families = tuple(dict.fromkeys(families or FAMILIES))
    for f in families:
        if f not in FAMILIES:
            raise StudyError(f"family: expected one of {', '.join(FAMILIES)}, got {f!r}")
    given = dict(magnitudes or {})
    for f in given:
        if f not in FAMILIES:
            raise StudyError(f"magnitudes: expected a family of {', '.join(FAMILIES)}, got {f!r}")
        if f not in families:
            raise StudyError(
                f"magnitudes of {f}: {f} is not among the study's families ({', '.join(families)})"
            )
    chosen: dict[str, tuple[float, ...]] = {}
    for f in families:
        values = given.get(f, DEFAULT_MAGNITUDES[f])
        if isinstance(values, int | float):
            values = (values,)
        if not len(values):
            raise StudyError(f"magnitudes of {f}: expected at least one")
        for v in values:
            if isinstance(v, bool) or not isinstance(v, int | float | np.number):
                raise StudyError(f"magnitudes of {f}: expected numbers, got {v!r}")
            if not (math.isfinite(v) and v > 0):
                raise StudyError(f"magnitudes of {f}: expected finite numbers > 0, got {v!r}")
            if v >= MAX_MAGNITUDE[f]:
                raise StudyError(
                    f"magnitudes of {f}: expected numbers below {MAX_MAGNITUDE[f]:g}, got {v!r}"
                )
        chosen[f] = tuple(dict.fromkeys(float(v) for v in values))
    for name, value in (("scenarios", scenarios), ("steps", steps)):
        if isinstance(value, bool) or not isinstance(value, int | np.integer) or value <= 0:
            raise StudyError(f"{name}: expected a positive integer, got {value!r}")
    if isinstance(seed, bool) or not isinstance(seed, int | np.integer) or seed < 0:
        raise StudyError(f"seed: expected an integer ≥ 0, got {seed!r}")
    if not (isinstance(tol, int | float) and math.isfinite(tol) and 0 < tol < 1):
        raise StudyError(f"tol: expected a number in (0, 1), got {tol!r}")
    if not (isinstance(dt, int | float) and math.isfinite(dt) and 0 <= dt <= 0.05):
        raise StudyError(f"dt: expected 0 (adaptive) or a step in (0, 0.05] s, got {dt!r}")
    if "noise" in families and dt == 0:
        raise StudyError("noise: sampled measurements need the fixed-step walk (dt > 0)")
    if not (isinstance(noise_rate, int | float) and math.isfinite(noise_rate) and noise_rate > 0):
        raise StudyError(f"noise rate: expected a positive number of Hz, got {noise_rate!r}")
    if not (isinstance(mu, int | float) and math.isfinite(mu) and mu > 0):
        raise StudyError(f"mu: expected a positive number, got {mu!r}")
    if not (isinstance(saturation, int | float) and math.isfinite(saturation) and saturation >= 0):
        raise StudyError(f"saturation: expected a margin ≥ 0, got {saturation!r}")
    if saturated_steps is not None and (
        isinstance(saturated_steps, bool)
        or not isinstance(saturated_steps, int | np.integer)
        or saturated_steps < 0
    ):
        raise StudyError(f"saturated steps: expected an integer ≥ 0, got {saturated_steps!r}")
    if subspace not in SUBSPACES:
        raise StudyError(f"subspace: expected one of {', '.join(SUBSPACES)}, got {subspace!r}")
    if workers is not None and (
        isinstance(workers, bool) or not isinstance(workers, int) or workers <= 0
    ):
        raise StudyError(f"workers: expected a positive integer, got {workers!r}")
    return families, chosen


# -- the study -------------------------------------------------------------------------------
def run_study(
    folder: Path | str,
    *,
    families: Sequence[str] | None = None,
    scenarios: int = DEFAULT_SCENARIOS,
    magnitudes: Mapping[str, Sequence[float]] | None = None,
    steps: int = DEFAULT_STEPS,
    seed: int = 0,
    workers: int | None = None,
    scheduler: str | None = None,
    tol: float = STUDY_TOL,
    dt: float = STUDY_DT,
    noise_rate: float = DEFAULT_NOISE_RATE,
    mu: float = DEFAULT_MU,
    subspace: str = "velocity",
    saturation: float = DEFAULT_MARGIN,
    saturated_steps: int | None = DEFAULT_SATURATED_STEPS,
    resume: bool = False,
    restart: bool = False,
    out: Path | str | None = None,
    progress: Callable[[Progress], None] | None = None,
    show_progress: bool = True,
    figures: bool = True,
    client=None,
) -> StudyResult:
    """Run a robustness study of the designed run ``folder`` (see the module docstring).

    ``scenarios`` random rows per family and magnitude (``magnitudes``: per family, the
    defaults :data:`DEFAULT_MAGNITUDES` for a family left out), ``steps`` steps each, by
    compiled RK4 steps of ``dt`` s (``dt = 0``: the adaptive DOP853 at tolerance ``tol``);
    the ``noise`` family samples at ``noise_rate`` Hz; the walks' input is clipped by the
    ``saturation`` margin (:mod:`~hybridstab.control.saturation`; 0: not clipped, the
    paper's loop) in the first ``saturated_steps`` steps (None: every step). Results go to
    ``out`` (default ``folder``): with ``resume`` the scenarios already in
    ``robustness.jsonl`` are kept and not walked again (the file must have been made with
    the same settings); without it an existing file with results is refused unless
    ``restart``. ``client``: an existing ``dask.distributed`` client to use (else
    :func:`connect` with ``scheduler`` and ``workers``). ``progress`` is called after each
    scenario; ``show_progress`` draws a tqdm bar on stderr."""
    families, chosen = _check_inputs(
        families, magnitudes, scenarios, steps, seed, tol, mu, subspace, workers, dt, noise_rate,
        saturation, saturated_steps,
    )  # fmt: skip
    folder = Path(folder)
    out = Path(out) if out is not None else folder
    if not folder.is_dir():
        raise StudyError(f"{folder}: no such folder")
    if not (folder / "design.npz").is_file():
        raise StudyError(
            f"{folder}: no design (design.npz): run `hybridstab design {folder}` first"
        )
    with Engine(client, scheduler, workers) as engine:
        context = load_context(folder)
        plan = generate_scenarios(
            context, families, chosen, scenarios, seed, subspace, float(noise_rate)
        )
        settings = {
            "folder_digest": context.digest,
            "families": list(families),
            "magnitudes": {f: list(v) for f, v in chosen.items()},
            "scenarios": scenarios,
            "steps": steps,
            "seed": seed,
            "tol": float(tol),
            "dt": float(dt),
            "mu": float(mu),
            "subspace": subspace,
            "velocity_error": PAPER_VELOCITY_ERROR,
            "saturation": float(saturation),
            "saturated_steps": None if saturated_steps is None else int(saturated_steps),
            # A fixed-step blow-up is walked again adaptively (run_scenario): a study from
            # before that rule, whose outcomes stand as RK4 gave them, is not resumed.
            "fixed_step_blowup": "dop853" if dt > 0 else None,
        }
        out.mkdir(parents=True, exist_ok=True)
        path = out / RESULTS
        recorded = _prepare(path, settings, context, resume, restart)
        keys = {s.key for s in plan}
        recorded = [o for o in recorded if o.key in keys]
        done_keys = {o.key for o in recorded}
        pending = [s for s in plan if s.key not in done_keys]
        start = time.perf_counter()
        if pending:
            _execute(
                engine.get(), context, pending, settings, path, recorded, len(plan), progress,
                show_progress,
            )  # fmt: skip
        elapsed = time.perf_counter() - start
    order = {s.key: k for k, s in enumerate(plan)}
    recorded.sort(key=lambda o: order[o.key])
    summary = _summary(context, settings, recorded, elapsed, len(pending))
    summary_path = out / SUMMARY
    write_json(summary_path, summary)
    written = plot(summary, out) if figures else []
    return StudyResult(summary, recorded, path, summary_path, written)


def _prepare(path: Path, settings: dict, context: Context, resume: bool, restart: bool):
    """The outcomes a results file already holds for these settings (resume), or a new
    file with its header line (:func:`~.engine.open_results`)."""
    header = {
        "format": FORMAT,
        "model": context.robot.desc.name,
        "folder": context.folder,
        "settings": settings,
    }
    outcomes = []
    for number, data in open_results(path, header, resume, restart):
        try:
            outcomes.append(Outcome.from_json(data))
        except (TypeError, KeyError) as exc:
            raise StudyError(f"{path}: line {number}: not an outcome ({exc})") from None
    return outcomes


def _execute(client, context, pending, settings, path, recorded, total, progress, show):
    from dask.distributed import as_completed
    from tqdm import tqdm

    tag = uuid.uuid4().hex[:8]
    futures = {}
    for sc in pending:
        future = client.submit(
            run_scenario, context.folder, context.digest, sc.to_json(), settings["steps"],
            settings["tol"], settings["mu"], settings["dt"], settings["saturation"],
            settings["saturated_steps"], key=f"robustness-{tag}-{sc.key}",
            pure=False,
        )  # fmt: skip
        futures[future] = sc
    failures = sum(o.fell for o in recorded)
    errors = sum(o.status == "error" for o in recorded)
    bar = tqdm(
        total=total, initial=len(recorded), desc="robustness", unit="scenario",
        file=sys.stderr, disable=not show, dynamic_ncols=True,
    )  # fmt: skip
    bar.set_postfix(failures=failures, errors=errors)
    try:
        with open(path, "a", encoding="utf-8") as fh:
            for future in as_completed(futures, loop=client.loop):
                sc = futures[future]
                try:
                    outcome = Outcome.from_json(future.result())
                except Exception as exc:  # noqa: BLE001 — a lost worker, a cancelled task
                    outcome = Outcome(
                        sc.key, sc.family, sc.magnitude, sc.index, sc.seed, sc.parameters,
                        "error", error=one_line(exc),
                    )  # fmt: skip
                future.release()
                append_record(fh, outcome.to_json())
                recorded.append(outcome)
                failures += outcome.fell
                errors += outcome.status == "error"
                bar.update(1)
                bar.set_postfix(failures=failures, errors=errors)
                if progress is not None:
                    progress(Progress(len(recorded), total, failures, errors, outcome))
    finally:
        bar.close()
        for future in futures:
            if not future.done():
                future.cancel()


def _summary(context, settings, outcomes, elapsed, walked_now) -> dict:
    steps = sum(o.steps for o in outcomes if o.status != "error")
    seconds = sum(o.seconds for o in outcomes if o.status != "error")
    cpu = sum(o.cpu_seconds for o in outcomes if o.status != "error")
    return {
        "format": SUMMARY_FORMAT,
        "model": context.robot.desc.name,
        "folder": context.folder,
        "settings": settings,
        "reference_error_norm": context.reference_norm,
        "scenarios": {
            "total": len(outcomes),
            "errors": sum(o.status == "error" for o in outcomes),
            "failures": sum(o.fell for o in outcomes),
            "walked_now": walked_now,
        },
        "results": summarize(outcomes, settings),
        "wall_seconds": elapsed,
        "walk_steps": steps,
        "walk_steps_per_second_per_worker": steps / seconds if seconds > 0 else None,
        "walk_steps_per_cpu_second": steps / cpu if cpu > 0 else None,
    }


# -- figure -----------------------------------------------------------------------------------
_UNITS = {
    "estimation": "initial estimation error / E90 (paper: 1)",
    "offset": "initial plant offset ‖δ‖ (state units)",
    "mismatch": "mass and inertia scaling ±δ",
    "terrain": "ground height change per step ±h (m)",
    "noise": "measurement noise σ (degrees)",
}


def plot(summary: Mapping, folder: Path) -> list[Path]:
    """Success rate against magnitude, one panel per family, with the 95% Wilson
    intervals (and the paper-direction rows of ``estimation``); ``robustness.png`` and
    ``.svg`` written atomically."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    families = summary["settings"]["families"]
    fig, axes = plt.subplots(
        1, len(families), figsize=(4.2 * len(families), 3.6), squeeze=False, sharey=True
    )
    for ax, family in zip(axes[0], families, strict=True):
        rows = [r for r in summary["results"] if r["family"] == family and r["walked"]]
        x = np.array([r["magnitude"] for r in rows])
        rate = np.array([r["success_rate"] for r in rows])
        lo = np.array([r["wilson_95"][0] for r in rows])
        hi = np.array([r["wilson_95"][1] for r in rows])
        if len(rows):
            what = "directions" if family in ("estimation", "offset") else "draws"
            ax.errorbar(x, rate, yerr=[rate - lo, hi - rate], fmt="o-", capsize=4,
                        label=f"random {what} (95% Wilson)")  # fmt: skip
        refs = [(r["magnitude"], r["paper_direction"]) for r in summary["results"]
                if r["family"] == family and r.get("paper_direction")]  # fmt: skip
        if refs:
            ax.plot([m for m, _ in refs], [1.0 if p["status"] == "walked" else 0.0
                                           for _, p in refs],
                    "s", mfc="none", color="C3", label="paper direction (walked = 1)")  # fmt: skip
        if family == "terrain" and len(rows):  # steps to failure against the height
            twin = ax.twinx()
            twin.plot(x, [r["mean_steps"] for r in rows], "d--", color="C2",
                      label="mean steps walked")  # fmt: skip
            twin.set_ylabel("mean steps walked (censored)", color="C2")
            twin.set_ylim(0, summary["settings"]["steps"] * 1.05)
        ax.set_xlabel(_UNITS[family])
        ax.set_title(f"{family} (N = {summary['settings']['scenarios']})")
        ax.set_ylim(-0.05, 1.05)
        ax.grid(alpha=0.3)
        if len(rows) or refs:
            ax.legend(fontsize=7, loc="lower left")
    axes[0][0].set_ylabel(f"success rate ({summary['settings']['steps']} steps)")
    settings = summary["settings"]
    walk = f"RK4 dt {settings['dt']:g} s" if settings.get("dt") else f"tol {settings['tol']:g}"
    fig.suptitle(f"{summary['model']}: robustness ({walk})")
    fig.tight_layout()
    from ..report.figures import save

    return save(fig, Path(folder), FIGURE)
