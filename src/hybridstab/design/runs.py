"""A design run folder: the gait, design.json and design.npz, checkpointed every iteration.

``design.json`` (format ``hybridstab-design/1``) holds ``model``, ``gait_sha256`` (the
gait files it was designed for), ``omega`` (of η0) and one object per part,
``controller`` and ``observer``, each with ``method``, ``rho_initial``, ``rho_final``,
``finished`` (why it stopped; empty while running), ``iterations`` (one record per
iteration, ``bmi.Iteration``: ``rho`` (true, after the iteration), ``rho_trial``,
``rho_predicted`` (Taylor model), ``accepted``, ``step_norm``, ``radius``, ``gamma`` and
``weight`` (of a BMI step; null for spectral steps), ``solver_status``, ``dominant``
eigenvalues as [re, im], ``certificate_min_eig``, ``transient_growth`` (max ‖Aᵏ‖ over 50
steps, for stable steps), ``seconds`` by part, ``note``, ``trials`` (each [radius,
predicted ρ, true ρ], ``trust_region.Trial``)) and ``state`` (what ``--resume`` continues
from, ``trust_region.DesignState``; its ``rho`` is the objective's value). An optional
third part, ``transient``, refines the designed observer's first-step kick κ
(``stabilize.design_observer_transient``): ``kick_initial``, ``kick_final``,
``kick_target``, ``rho_max``, ``rho_final`` (ρ(A22) at its η), ``directions`` and
``norm`` of κ (``stabilize.kick_directions``, ``kick.KickNorm``; absent: "paper" and
"frobenius"), ``horizon`` (the steps of A11 κ follows the kick through,
``stabilize.walk_propagator``; absent: 0), ``kicks`` (``stabilize.kick_measures`` at
the final (ξ, η)), ``finished``,
``iterations`` (``kick.KickIteration``: ``kick``, ``kick_trial``, ``kick_predicted``,
``rho``, ``rho_trial``, ``accepted``, ``step_norm``, ``radius``, ``solver_status``,
``seconds``, ``note``, ``trials`` as [radius, predicted κ, true κ, true ρ, model ρ]) and
``state`` (its ``rho`` is κ); when present, its η is the design's. The optional ``h2``
part refines the controller's ξ (``stabilize.design_controller_h2``) with the same fields
as ``start`` less ``errors``, ``seed`` and ``mu``, plus ``inputs``, ``weight`` (of the
first-instant reaction), ``horizon`` (of the H2 norm), ``norm`` ("hinf" where κ is the H∞
norm, on ``frequencies`` points; absent: "h2"), ``norms`` at its final ξ (``h2``: the
H2 norm, ``hinf``: the H∞ norm for the ground input alone, ``section``: the H2 norm to
the section deviation alone, ``transient_growth``: max‖A11ᵏ‖) and, from several starts
(``starts``), ``candidates`` (per start its ``seed``, ``controller_rho``, ``kick_initial``
and ``kick_final`` or why it was ``skipped``) and ``candidate`` (the kept start's seed;
while it runs, ``current`` is the start in progress); the ``start``
part, when present, refines the ξ before it (the ``h2`` part's, else the controller's),
and the last of them is the design's. After the parts,
``separation`` holds the augmented-Jacobian check at the final (ξ, η). ``design.npz``
holds ``xi`` (vec H), ``eta`` ((vec L0, ε)), for each finished part the true Jacobian at
its final parameters (``A11``, ``A22``) and, if stable, its Lyapunov matrix
``W_controller`` / ``W_observer`` (paper eq. 27, see ``bmi.certificate``). Both files are
replaced atomically; nothing is unpickled.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import TypeVar

import numpy as np
from threadpoolctl import threadpool_limits

from ..control.constraints import ControlError, NominalOrbit, selector, unvec, vec
from ..control.observer import default_gain
from ..gait.files import GaitFileError, load_gait, unknown_sensors
from ..hybrid.errors import SimulationError
from ..storage import (
    ANY_NUMBER,
    BOOLEAN,
    INTEGER,
    NUMBER,
    POSITIVE,
    STRING,
    ArraySpec,
    FileFormatError,
    check_pair,
    nullable,
    numbers,
    obj,
    read_json,
    read_npz,
    sha256_file,
    write_results,
)
from .analysis import augmented_jacobian
from .bmi import Iteration, certificate, transient_growth
from .kick import KICK_NORMS, KickIteration, KickNormName
from .sensitivity import OrbitLinearization, PassError, spectral_radius
from .stabilize import (
    CONTROLLER_TARGET,
    DECOUPLING_GROWTH,
    DECOUPLING_LIMIT,
    H2_HORIZON,
    H2_INPUTS,
    H2_NORMS,
    H2_START_SCALE,
    H2_TARGET,
    HINF_FREQUENCIES,
    KICK_DIRECTIONS,
    KICK_HORIZON,
    OBSERVER_TARGET,
    REACTION_WEIGHT,
    START_ERRORS,
    START_MU,
    START_SEED,
    START_TARGET,
    H2Input,
    H2Norm,
    KickDirections,
    check_h2_inputs,
    check_h2_norm,
    design_controller,
    design_controller_h2,
    design_controller_start,
    design_observer,
    design_observer_transient,
    h2_norms,
    kick_measures,
    observer_gain,
    perturbed_selector,
)
from .trust_region import DesignState, Record

R = TypeVar("R", bound=Record)

FORMAT = "hybridstab-design/1"
#: The longest kick horizon a plan may ask (κ's stack grows by n − 1 rows a step).
MAX_HORIZON = 200
#: The most starts an H2 refinement may take (each a controller design and a refinement).
MAX_H2_STARTS = 32
#: What a further start of the H2 refinement may fail with, numerically: it is skipped.
START_FAILURES = (ValueError, PassError, SimulationError)
PARTS = ("controller", "observer")
#: The refinements after the parts, in their order: the controller's H2 and start
#: refinements (each refines the ξ before it), the observer's transient one.
REFINEMENTS = ("h2", "start", "transient")
#: The parts whose p is ξ.
CONTROLLER_PARTS = ("controller", "h2", "start")
METHODS = ("bmi", "spectral")


@dataclass(frozen=True)
class DesignPlan:
    """What a design does, the defaults of both ``hybridstab design`` and ``reproduce``.

    ``omega`` 200 (the default) starts from a fast observer, already stable (ρ(A22) ~1e-44
    on the humanoid): with the walk's input saturation (``control.saturation``) it is the
    combination the robustness study walks most often with (docs/method.md, "Input
    saturation"), as a high-gain observer behind a saturated feedback recovers the state
    feedback's behaviour (ω 400 walks the velocity errors as often but amplifies IMU noise
    more; ω 100 amplifies it less but walks fewer of them). ``omega`` 20 gives the paper's
    kind of start, an unstable η0 that the observer design must stabilize. ``transient``
    adds the transient refinement, which shrinks the observer's first-step kick κ to
    ``kick_target`` with ρ(A22) ≤ ``OBSERVER_TARGET``. Spectral steps for the controller and
    BMI steps for the observer are the main job's combination. ``start`` adds the
    controller's start refinement after the controller design (beyond the paper, see
    ``stabilize.design_controller_start``: the first torque's contact excess over random
    velocity errors, ρ(A11) kept ≤ 0.76), before the transient refinement that follows its
    A11. Both refinements are remedies of the unsaturated loop's first step and are off by
    default: behind the saturated walk the unrefined design walks as often (humanoid) or at
    all (five_link_3d, which both refinements make fall; docs/method.md, "Input
    saturation").
    ``h2`` (on by default) adds the controller's H2 refinement after the controller design
    (beyond the paper, ``stabilize.design_controller_h2``: with ``h2_norm`` "hinf", the
    default, the H∞ norm, with "h2" the H2 norm, from ``h2_inputs`` to the section deviation
    and the first-instant reaction, ρ(A11) kept ≤ 0.76), before the start refinement. Its
    H∞ form is the default because it makes the design's walks on uneven ground independent
    of which local design the controller's steps reach, walks higher steps than the
    unrefined design and makes five_link_3d's walk converge (docs/method.md, "The
    controller's H2 refinement"); ``h2`` False is the paper's design.
    ``kick_directions`` and ``kick_norm`` choose κ = ‖G K E‖ (see ``stabilize``): the
    paper's directions and the Frobenius norm, or the study's velocity errors
    (``"velocity"``) and the worst case (``"spectral"``); ``kick_horizon`` N follows the kick
    through N steps of the designed A11 (G; 0: the first step's kick alone), because a
    non-normal A11 can amplify a small first kick enough to fell the walk."""

    controller_method: str = "spectral"
    observer_method: str = "bmi"
    omega: float = 200.0
    transient: bool = False
    kick_target: float = 0.2
    max_iter_controller: int = 10
    max_iter_observer: int = 25
    max_iter_transient: int = 16
    max_growth: float | None = None
    kick_directions: KickDirections = "paper"
    kick_norm: KickNormName = "frobenius"
    kick_horizon: int = KICK_HORIZON
    start: bool = False
    max_iter_start: int = 6
    h2: bool = True
    h2_inputs: tuple[H2Input, ...] = ("ground",)
    h2_norm: H2Norm = "hinf"
    h2_starts: int = 4
    max_iter_h2: int = 8

    def __post_init__(self) -> None:
        if self.kick_directions not in KICK_DIRECTIONS:
            raise ValueError(
                f"kick_directions: expected one of {KICK_DIRECTIONS}, got {self.kick_directions!r}"
            )
        check_h2_inputs(self.h2_inputs)
        check_h2_norm(self.h2_norm, self.h2_inputs if self.h2 else ("ground",))
        if self.kick_norm not in KICK_NORMS:
            raise ValueError(f"kick_norm: expected one of {KICK_NORMS}, got {self.kick_norm!r}")
        for name in ("controller_method", "observer_method"):
            if getattr(self, name) not in METHODS:
                raise ValueError(f"{name}: expected one of {METHODS}, got {getattr(self, name)!r}")
        for name in ("omega", "kick_target"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value > 0):
                raise ValueError(f"{name}: expected a finite positive number, got {value}")
        if not 1 <= self.h2_starts <= MAX_H2_STARTS:
            raise ValueError(
                f"h2_starts: expected a count in [1, {MAX_H2_STARTS}], got {self.h2_starts}"
            )
        if not 0 <= self.kick_horizon <= MAX_HORIZON:
            raise ValueError(
                f"kick_horizon: expected a count in [0, {MAX_HORIZON}], got {self.kick_horizon}"
            )
        for name in ("max_iter_controller", "max_iter_observer", "max_iter_transient",
                     "max_iter_start", "max_iter_h2"):  # fmt: skip
            if getattr(self, name) < 0:
                raise ValueError(f"{name}: expected a count ≥ 0, got {getattr(self, name)}")
        if self.max_growth is not None and not (np.isfinite(self.max_growth)
                                                and self.max_growth >= 1):  # fmt: skip
            raise ValueError(f"max_growth: expected a finite number ≥ 1, got {self.max_growth}")

    def method(self, part: str) -> str:
        return self.controller_method if part == "controller" else self.observer_method

    def max_iter(self, part: str) -> int:
        return {"controller": self.max_iter_controller, "observer": self.max_iter_observer,
                "transient": self.max_iter_transient,
                "start": self.max_iter_start, "h2": self.max_iter_h2}[part]  # fmt: skip

    def key(self) -> dict:
        """The plan as a dict for fingerprints (``reproduce``'s stage keys): its fields,
        less the kick's ``kick_directions``, ``kick_norm`` and ``kick_horizon`` where they
        are what the plan did before those options existed, the start refinement's fields
        where it is off (likewise the H2 refinement's), and ``h2_norm`` "h2" and
        ``h2_starts`` 1, so that such a plan keeps the key it had."""
        data = asdict(self)
        if not data["start"]:
            del data["start"], data["max_iter_start"]
        if not data["h2"] or data["h2_norm"] == "h2":
            del data["h2_norm"]
        if not data["h2"] or data["h2_starts"] == 1:
            del data["h2_starts"]
        if not data["h2"]:
            del data["h2"], data["h2_inputs"], data["max_iter_h2"]
        else:
            data["h2_inputs"] = list(data["h2_inputs"])
        for name, default in (("kick_directions", "paper"), ("kick_norm", "frobenius"),
                              ("kick_horizon", 0)):  # fmt: skip
            if data[name] == default:
                del data[name]
        return data

    def capped(self, cap: int) -> DesignPlan:
        """The plan with every part's iteration count capped at ``cap``."""
        return replace(
            self,
            max_iter_controller=min(self.max_iter_controller, cap),
            max_iter_observer=min(self.max_iter_observer, cap),
            max_iter_transient=min(self.max_iter_transient, cap),
            max_iter_start=min(self.max_iter_start, cap),
            max_iter_h2=min(self.max_iter_h2, cap),
        )


class DesignFileError(FileFormatError):
    """design.json/.npz is missing, malformed or from another run (one line, names the
    field)."""


_TRIAL = {"type": "array", "items": ANY_NUMBER, "minItems": 3, "maxItems": 5}
#: The fields of both iteration records (``bmi.Iteration``, ``kick.KickIteration``).
_RECORD: dict[str, dict] = {
    "index": INTEGER,
    "accepted": BOOLEAN,
    "seconds": {"type": "object", "additionalProperties": NUMBER},
    "rho": ANY_NUMBER,
    "rho_trial": ANY_NUMBER,
    "step_norm": ANY_NUMBER,
    "radius": NUMBER,
    "solver_status": STRING,
}
_OPTIONAL: dict[str, dict] = {"note": STRING, "trials": {"type": "array", "items": _TRIAL}}
_ITERATION = obj(
    _RECORD | {
        "rho_predicted": ANY_NUMBER,
        "gamma": nullable(ANY_NUMBER),
        "weight": nullable(ANY_NUMBER),
        "dominant": {"type": "array", "items": {"type": "array", "items": ANY_NUMBER,
                                                "minItems": 2, "maxItems": 2}},
        "certificate_min_eig": nullable(ANY_NUMBER),
    },
    _OPTIONAL | {"transient_growth": nullable(ANY_NUMBER)},
)  # fmt: skip
_KICK_ITERATION = obj(
    _RECORD | dict.fromkeys(("kick", "kick_predicted", "kick_trial"), ANY_NUMBER), _OPTIONAL
)


def _state(iteration: dict) -> dict:
    """A part's ``state`` (``trust_region.DesignState``) with iterations of ``iteration``."""
    return obj(
        {"p": numbers(), "rho": NUMBER, "radius": POSITIVE,
         "iterations": {"type": "array", "items": iteration}},
        {"finished": STRING, "rho_initial": NUMBER},
    )  # fmt: skip


_PART = obj(
    {
        "method": {"enum": list(METHODS)},
        "rho_initial": NUMBER,
        "rho_final": NUMBER,
        "finished": STRING,
        "iterations": {"type": "array", "items": _ITERATION},
        "state": _state(_ITERATION),
    },
    {"certificate_min_eig_final": nullable(NUMBER)},
)


def _refinement(method: str, target: dict, required: dict, optional: dict) -> dict:
    """The schema of a κ refinement's record (``_kick_header`` and the loop's fields) of
    ``method``, its ``kick_target`` schema, and its own ``required`` and ``optional``
    fields."""
    common: dict[str, dict] = {
        "method": {"const": method},
        "kick_initial": NUMBER,
        "kick_final": NUMBER,
        "kick_target": target,
        "rho_max": POSITIVE,
        "finished": STRING,
        "iterations": {"type": "array", "items": _KICK_ITERATION},
        "state": _state(_KICK_ITERATION),
    }
    extra = {"rho_final": nullable(NUMBER), "certificate_min_eig_final": nullable(NUMBER)}
    return obj(common | required, extra | optional)


_COUNT = {"type": "integer", "minimum": 0}
_TRANSIENT = _refinement(
    "kick", POSITIVE, {"rho_final": nullable(NUMBER)},
    {
        "directions": {"enum": list(KICK_DIRECTIONS)},
        "norm": {"enum": list(KICK_NORMS)},
        "horizon": _COUNT,
        "kicks": {"type": "object", "additionalProperties": NUMBER},
    },
) | {  # a finished refinement has its final ρ(A22)
    "if": {"properties": {"finished": {"minLength": 1}}},
    "then": {"properties": {"rho_final": NUMBER}},
}  # fmt: skip
_START = _refinement("start", POSITIVE, {"errors": INTEGER, "seed": INTEGER, "mu": POSITIVE}, {})
#: One start of the H2 refinement (design.json's ``h2.candidates``; while it runs, each
#: finished start also keeps its ``state``).
_H2_START = obj(
    {"seed": _COUNT},
    {"controller_rho": NUMBER, "controller_iterations": _COUNT, "skipped": STRING,
     "kick_initial": NUMBER, "kick_final": NUMBER, "finished": STRING},
) | {"anyOf": [{"required": ["skipped"]},
               {"required": ["kick_initial", "kick_final"]}]}  # fmt: skip
_H2 = _refinement(
    "h2", {"type": "number", "minimum": 0},
    {
        "inputs": {"type": "array", "items": {"enum": list(H2_INPUTS)}, "minItems": 1},
        "weight": {"type": "number", "minimum": 0},
        "horizon": _COUNT,
    },
    {"norms": {"type": "object", "additionalProperties": NUMBER},
     "norm": {"enum": list(H2_NORMS)}, "frequencies": _COUNT,
     "starts": {"type": "integer", "minimum": 2}, "candidate": _COUNT,
     "candidates": {"type": "array", "items": _H2_START | {"properties": _H2_START[
         "properties"] | {"state": _state(_KICK_ITERATION)}}},
     "current": obj({"seed": _COUNT, "controller_rho": NUMBER, "p": numbers()},
                    {"controller_iterations": _COUNT})},
)  # fmt: skip
#: design.json: every field that resuming, the walk and the report read.
SCHEMA = obj(
    {"format": {"const": FORMAT}, "model": STRING, "omega": POSITIVE},
    {
        "gait_sha256": STRING,
        "sensors": nullable(STRING),
        "controller": _PART,
        "h2": _H2,
        "start": _START,
        "observer": _PART,
        "transient": _TRANSIENT,
        "separation": obj(
            dict.fromkeys(("A21_relative_norm", "eig_union_error", "rho_A"), NUMBER)
        ),  # fmt: skip
    },
)


def design_arrays(robot) -> dict[str, ArraySpec]:
    """design.npz: ``xi`` (m·nq), ``eta`` (n·ν + 1), and optional final Jacobians and
    Lyapunov matrices."""
    return {
        "xi": ArraySpec((robot.m * robot.nq,)),
        "eta": ArraySpec(("eta",)),
        "A11": ArraySpec(("n11", "n11")),
        "A22": ArraySpec(("n22", "n22")),
        "W_controller": ArraySpec(("n11", "n11")),
        "W_observer": ArraySpec(("n22", "n22")),
    }


OPTIONAL_ARRAYS = ("A11", "A22", "W_controller", "W_observer")


def gait_sha256(folder: Path) -> str:
    """The fingerprint of a folder's gait (both files), which a design is valid for."""
    return sha256_file(folder / "gait.json") + sha256_file(folder / "gait.npz")


def _finished(record: dict, part: str) -> bool:
    return bool(record.get(part, {}).get("finished"))


def _kick_header(
    method: str, state: DesignState[KickIteration], target: float, rho_max: float, **extra
) -> dict:
    """The record fields of a κ refinement (h2, start or transient), then ``extra``."""
    return {
        "method": method,
        "kick_initial": state.value_initial,
        "kick_final": state.value,
        "kick_target": target,
        "rho_max": rho_max,
        "rho_final": state.iterations[-1].rho if state.iterations else None,
        **extra,
    }


class DesignRun:
    """The design of one gait folder (see the module docstring)."""

    def __init__(
        self,
        folder: Path,
        nominal: NominalOrbit,
        record: dict,
        resume: bool,
        notify: Callable[[str], None] = lambda message: None,
        arrays: dict[str, np.ndarray] | None = None,
    ) -> None:
        self.folder = folder
        self.nominal = nominal
        self.record = record
        self.resume = resume
        self.notify = notify
        self.lin = OrbitLinearization(nominal)
        # Final Jacobians and certificates by array name, kept from an earlier design.npz.
        self._arrays = dict(arrays or {})

    @classmethod
    def open(
        cls,
        folder: Path,
        *,
        sensors: str | None = None,
        resume: bool = False,
        omega: float | None = None,
        notify: Callable[[str], None] = lambda message: None,
    ) -> DesignRun:
        """A run on ``folder``.

        An existing design.json (checked field by field) is kept as far as it is valid:
        all of it only for the same gait; the observer and its transient refinement only
        for the same ``omega`` (None: the saved one, or ``DesignPlan.omega`` for a new
        design); ``sensors``, the observer's sensor set, likewise (None: the saved
        design's, else the robot's first). A finished part that is dropped is named
        through ``notify``. With
        ``resume`` design.json must exist, and unfinished parts continue where their
        checkpoint stopped."""
        folder = Path(folder)
        gait = load_gait(folder)
        if sensors is not None and sensors not in gait.robot.sensor_sets:
            raise GaitFileError(f"--sensors: {unknown_sensors(gait.robot.desc, sensors, folder)}")
        robot = gait.robot
        path, npz = folder / "design.json", folder / "design.npz"
        fingerprint = gait_sha256(folder)
        saved, arrays = None, {}
        if path.is_file():
            try:
                saved = read_json(path, SCHEMA)
            except FileFormatError as exc:
                raise DesignFileError(str(exc)) from None
            other = saved["model"] != robot.desc.name or (
                saved.get("gait_sha256", fingerprint) != fingerprint
            )
            if other and resume:
                raise DesignFileError(
                    f"{path}: gait_sha256: design.json was made for another gait "
                    f"({saved['model']}); design afresh without --resume"
                )
            if other:
                done = [p for p in (*PARTS, *REFINEMENTS) if _finished(saved, p)]
                if done:
                    notify(f"design.json was made for another gait: dropping {', '.join(done)}")
                saved = None
        elif resume:
            raise DesignFileError(f"{path}: no such file to resume from")
        if saved is not None and saved.get("sensors") not in (None, *robot.sensor_sets):
            raise DesignFileError(
                f"{path}: sensors: {unknown_sensors(robot.desc, saved['sensors'], folder)}"
            )
        if saved is not None and sensors is None:  # the saved design's sensors
            sensors = saved.get("sensors")
            sensors = None if sensors == next(iter(robot.sensor_sets)) else sensors
        sensor_set = sensors or next(iter(robot.sensor_sets), None)
        if saved is not None:
            try:
                arrays = read_npz(npz, design_arrays(robot), optional=OPTIONAL_ARRAYS)
                check_pair(path, saved, npz)
            except FileFormatError as exc:
                raise DesignFileError(str(exc)) from None
            _check_sizes(path, saved, robot)
        if omega is None:
            omega = saved["omega"] if saved is not None else DesignPlan.omega
        record = saved or {"format": FORMAT, "model": robot.desc.name, "omega": omega}
        record["gait_sha256"] = fingerprint
        old_sensors = record.get("sensors", sensor_set)
        if record["omega"] != omega or old_sensors != sensor_set:
            why = (f"ω = {record['omega']:g}; now ω = {omega:g}" if record["omega"] != omega
                   else f"sensors {old_sensors}; now {sensor_set}")  # fmt: skip
            if resume and any(not _finished(record, p) and p in record
                              for p in ("observer", "transient")):  # fmt: skip
                raise DesignFileError(f"{path}: the unfinished observer design used {why}")
            dropped = [p for p in ("observer", "transient") if _finished(record, p)]
            if dropped:
                notify(f"replacing the finished {' and '.join(dropped)} (designed with {why})")
            for p in ("observer", "transient"):
                record.pop(p, None)
            for name in ("A22", "W_observer"):
                arrays.pop(name, None)
            record["omega"] = omega
        record["sensors"] = sensor_set
        arrays = {k: v for k, v in arrays.items() if k in OPTIONAL_ARRAYS}
        nominal = NominalOrbit.from_gait(gait, sensors)
        return cls(folder, nominal, record, resume, notify, arrays)

    # -- parameters -------------------------------------------------------------------------
    def H(self) -> np.ndarray:
        record = self.record
        part = record.get("start") or record.get("h2") or record.get("controller")
        if part is None:
            return selector(self.nominal.robot)
        return unvec(np.array(part["state"]["p"]), self.nominal.m)

    def gain(self):
        part = self.record.get("transient") or self.record.get("observer")
        if part is None:
            return default_gain(self.nominal, omega=self.record["omega"])
        return observer_gain(np.array(part["state"]["p"]), self.nominal.robot.n)

    # -- running ----------------------------------------------------------------------------
    def design(
        self,
        part: str,
        max_iter: int | None = None,
        max_growth: float | None = None,
        progress: Callable[[Iteration], None] = lambda it: None,
        method: str | None = None,
    ) -> dict:
        """Run (or continue) one part with ``method`` (None: the saved part's when resuming,
        else ``DesignPlan``'s) for up to ``max_iter`` iterations (None: ``DesignPlan``'s);
        returns its record. Resuming keeps a finished part whatever the method asked; an
        unfinished one continues only with its own method. Without resume the part is
        designed afresh, and a finished one it replaces is named through ``notify``, as is
        the transient refinement that depended on it."""
        if part not in PARTS:
            raise ValueError(f"part: expected one of {PARTS}, got {part!r}")
        saved = self.record.get(part) if self.resume else None
        if saved is not None and saved["finished"]:
            return saved
        if saved is not None and method is not None and saved["method"] != method:
            raise DesignFileError(
                f"{self.folder / 'design.json'}: {part}.method: the unfinished design uses "
                f"{saved['method']!r}, asked {method!r} (resume without a method, or start "
                "afresh without --resume)"
            )
        if saved is None:
            self._replacing(part)
        method = method or (saved["method"] if saved else DesignPlan().method(part))
        max_iter = DesignPlan().max_iter(part) if max_iter is None else max_iter
        for stale in ("A11" if part == "controller" else "A22", f"W_{part}"):
            self._arrays.pop(stale, None)  # until this part finishes again

        def run(
            resume: DesignState[Iteration] | None,
            checkpoint: Callable[[DesignState[Iteration]], None],
        ) -> DesignState[Iteration]:
            if part == "controller":
                return design_controller(
                    self.lin, selector(self.nominal.robot), max_iter=max_iter, method=method,
                    max_growth=max_growth, resume=resume, checkpoint=checkpoint,
                    progress=progress,
                )  # fmt: skip
            return design_observer(
                self.lin, default_gain(self.nominal, omega=self.record["omega"]),
                max_iter=max_iter, method=method, max_growth=max_growth, resume=resume,
                checkpoint=checkpoint, progress=progress,
            )  # fmt: skip

        def header(state: DesignState[Iteration]) -> dict:
            return {"method": method, "rho_initial": state.value_initial,
                    "rho_final": state.value}  # fmt: skip

        return self._run_part(part, saved, Iteration.from_json, header, run)

    def _replacing(self, part: str) -> None:
        """Name the finished ``part`` that a fresh design replaces, and drop the transient
        refinement of the (ξ, η) it changes."""
        old = self.record.get(part)
        if old is not None and old["finished"]:
            self.notify(
                f"replacing the finished {part} design (ρ {old['rho_final']:.6g}, {old['method']})"
            )
        if part == "controller":
            for refinement in ("h2", "start"):
                if _finished(self.record, refinement):
                    self.notify(f"dropping the finished {refinement} refinement (it refined "
                                "this controller)")  # fmt: skip
                self.record.pop(refinement, None)
        if _finished(self.record, "transient"):
            self.notify(f"dropping the finished transient refinement (it refined this {part})")
        if self.record.pop("transient", None) is not None:  # it refined this (ξ, η)
            self._observer_arrays()  # η is the observer's again

    def design_start(
        self,
        max_iter: int = 12,
        progress: Callable[[KickIteration], None] = lambda it: None,
    ) -> dict:
        """Run (or continue) the controller's start refinement from the designed ξ
        (``stabilize.design_controller_start``); returns its record. Resuming keeps a
        finished refinement; a fresh one replaces a finished one (named through
        ``notify``) and drops the transient refinement, which followed the old A11."""
        saved = self.record.get("start") if self.resume else None
        if saved is not None and saved["finished"]:
            return saved
        if saved is None:
            if _finished(self.record, "start"):
                old = self.record["start"]
                self.notify(f"replacing the finished start refinement (κ {old['kick_final']:.4g})")
            self.record.pop("start", None)
            if _finished(self.record, "transient"):
                self.notify("dropping the finished transient refinement (it followed the old A11)")
            if self.record.pop("transient", None) is not None:
                self._observer_arrays()
        H0 = unvec(np.array(self._refined_from("start")["state"]["p"]), self.nominal.m)
        target = START_TARGET

        def run(
            resume: DesignState[KickIteration] | None,
            checkpoint: Callable[[DesignState[KickIteration]], None],
        ) -> DesignState[KickIteration]:
            return design_controller_start(
                self.lin, H0, target=target, max_iter=max_iter, resume=resume,
                checkpoint=checkpoint, progress=progress,
            )  # fmt: skip

        def header(state: DesignState[KickIteration]) -> dict:
            return _kick_header(
                "start", state, target, CONTROLLER_TARGET,
                errors=START_ERRORS, seed=START_SEED, mu=START_MU,
            )  # fmt: skip

        self._arrays.pop("A11", None)
        self._arrays.pop("W_controller", None)
        return self._run_part("start", saved, KickIteration.from_json, header, run)

    def _refined_from(self, refinement: str) -> dict:
        """The record whose ξ ``refinement`` ("h2" or "start") refines: for the start
        refinement the finished H2 refinement's, else the controller's."""
        if refinement == "start" and _finished(self.record, "h2"):
            return self.record["h2"]
        return self.record["controller"]

    def design_h2(
        self,
        inputs: tuple[H2Input, ...] = ("ground",),
        max_iter: int = 8,
        progress: Callable[[KickIteration], None] = lambda it: None,
        norm: H2Norm = DesignPlan.h2_norm,
        starts: int = DesignPlan.h2_starts,
        max_iter_controller: int = DesignPlan.max_iter_controller,
    ) -> dict:
        """Run (or continue) the controller's H2 refinement for the ``inputs`` in ``norm``
        (``stabilize.design_controller_h2``) from ``starts`` controllers, and keep the one of
        least verified κ; returns its record. Start 0 is the designed ξ; start s ≥ 1 is a
        spectral controller design of up to ``max_iter_controller`` iterations from
        ``stabilize.perturbed_selector(H0, s)`` (:meth:`_further_start`), skipped where it
        misses ``CONTROLLER_TARGET``, is worse conditioned than the designed controller
        allows, or fails. The record holds the kept start's refinement (``state`` and
        ``iterations``) and, for several starts, every start's figures (``candidates``) and
        the kept one's seed (``candidate``); ties keep the earliest. A checkpoint follows
        every iteration of every start; resuming continues the unfinished start (a
        controller design of a start in progress is redone). Resuming keeps a finished
        refinement; a fresh one replaces a finished one (named through ``notify``). An
        unfinished one continues only with its own inputs, norm and starts. Whenever it
        runs, it drops the start and transient refinements, which followed a ξ that was not
        its final one."""
        path = self.folder / "design.json"
        saved = self.record.get("h2") if self.resume else None
        if saved is not None and saved["finished"]:
            return saved
        if saved is not None:
            for name, theirs, ours, says in (
                ("inputs", ",".join(saved["inputs"]), ",".join(inputs), "is of {}"),
                ("norm", saved.get("norm", "h2"), norm, "is of {}"),
                ("starts", str(saved.get("starts", 1)), str(starts),
                 "has {} start" if saved.get("starts", 1) == 1 else "has {} starts"),
            ):
                if theirs != ours:
                    raise DesignFileError(
                        f"{path}: h2.{name}: the unfinished refinement {says.format(theirs)}, "
                        f"asked {ours} (resume with its own, or start afresh without --resume)"
                    )
        if saved is None:
            if _finished(self.record, "h2"):
                old = self.record["h2"]
                self.notify(f"replacing the finished h2 refinement (κ {old['kick_final']:.4g})")
            self.record.pop("h2", None)
        for refinement in ("start", "transient"):
            if _finished(self.record, refinement):
                self.notify(f"dropping the finished {refinement} refinement (it followed "
                            "another ξ than the h2 refinement's)")  # fmt: skip
        self.record.pop("start", None)
        if self.record.pop("transient", None) is not None:
            self._observer_arrays()
        self._arrays.pop("A11", None)
        self._arrays.pop("W_controller", None)
        m = self.nominal.m
        extra = {"inputs": list(inputs), "weight": REACTION_WEIGHT, "horizon": H2_HORIZON,
                 **({"norm": norm, "frequencies": HINF_FREQUENCIES} if norm == "hinf" else {}),
                 **({"starts": starts} if starts > 1 else {})}  # fmt: skip
        # Finished starts keep their state until the last one is done; "current" is the
        # start in progress (its seed, start ξ and controller figures).
        candidates: list[dict] = list(saved.get("candidates", [])) if saved else []
        designed = self._refined_from("h2")
        first = {"seed": 0, "controller_rho": designed["rho_final"], "p": designed["state"]["p"]}
        current = (saved.get("current") or (None if candidates else first)) if saved else None
        # Every start is held to the designed controller's decoupling conditioning (a further
        # start's own may be worse, and off the orbit its walk then meets a near-singular one).
        reference = self.nominal.check_decoupling(unvec(np.array(first["p"]), m), count=51)
        limit = min(DECOUPLING_LIMIT, DECOUPLING_GROWTH * reference)
        for index in range(len(candidates), starts):
            resume, why = None, ""
            if current is not None and current["seed"] == index:
                at = current
                assert saved is not None  # a current start comes from a saved record
                resume = DesignState.from_json(saved["state"], KickIteration.from_json)
            elif index == 0:
                at = first
                if starts > 1:
                    self.notify(f"h2 start 0 of {starts}: the designed controller")
            else:
                at, why = self._further_start(index, starts, max_iter_controller, limit)
            entry = {k: v for k, v in at.items() if k != "p"}
            if why:
                candidates.append(entry | {"skipped": why})
                continue

            def checkpoint(state: DesignState[KickIteration], at: dict = at) -> None:
                data = state.to_json()
                self.record["h2"] = _kick_header(
                    "h2", state, H2_TARGET, CONTROLLER_TARGET, **extra
                ) | {"finished": "", "iterations": data["iterations"], "state": data,
                     "current": at, "candidates": candidates}  # fmt: skip
                self.save()

            try:
                state = design_controller_h2(
                    self.lin, unvec(np.array(at["p"]), m), inputs=inputs, norm=norm,
                    max_iter=max_iter, resume=resume, checkpoint=checkpoint, progress=progress,
                    decoupling_reference=reference,
                )  # fmt: skip
            except START_FAILURES as exc:
                if index == 0:
                    raise
                candidates.append(entry | {"skipped": f"refinement failed: {exc}"})
                continue
            candidates.append(entry | {"kick_initial": state.value_initial,
                                       "kick_final": state.value, "finished": state.finished,
                                       "state": state.to_json()})  # fmt: skip
        kept = [c for c in candidates if "state" in c]
        # The first start within rounding of the least κ: ties (RABBIT's κ does not depend
        # on ξ) keep the designed controller.
        least = min(c["kick_final"] for c in kept)
        best = next(c for c in kept if c["kick_final"] <= least * (1 + 1e-9))
        state, data = DesignState.from_json(best["state"], KickIteration.from_json), best["state"]
        self.record["h2"] = _kick_header("h2", state, H2_TARGET, CONTROLLER_TARGET, **extra) | {
            "finished": state.finished, "iterations": data["iterations"], "state": data,
            **({"candidate": best["seed"], "candidates": [
                {k: v for k, v in c.items() if k != "state"} for c in candidates
            ]} if starts > 1 else {}),
        }  # fmt: skip
        self.save()
        return self._finish("h2")

    def _further_start(
        self, seed: int, starts: int, max_iter: int, limit: float
    ) -> tuple[dict, str]:
        """Start ``seed`` ≥ 1 of the H2 refinement: a spectral controller design of up to
        ``max_iter`` iterations from ``stabilize.perturbed_selector(H0, seed)``, as the
        record's ``current`` (seed, start ξ ``p``, controller figures), and why it is
        skipped ("" if it is not): its ρ(A11) above ``CONTROLLER_TARGET``, its decoupling
        matrix's condition number along the orbit above ``limit``, or a failed design."""
        entry: dict = {"seed": seed}
        H0 = perturbed_selector(selector(self.nominal.robot), seed)
        try:  # an inadmissible H0 first: the loop's flow is not defined there
            self.nominal.check_decoupling(H0, count=51, limit=DECOUPLING_LIMIT)
            designed = design_controller(self.lin, H0, max_iter=max_iter, method="spectral")
        except START_FAILURES as exc:
            return entry, f"controller design failed: {exc}"
        entry |= {"controller_rho": designed.value, "controller_iterations":
                  len(designed.iterations), "p": designed.p.tolist()}  # fmt: skip
        self.notify(
            f"h2 start {seed} of {starts}: controller from ξ0 + {H2_START_SCALE} N(0, 1) "
            f"(seed {seed}): ρ(A11) {designed.value:.4g} in {len(designed.iterations)} "
            "iterations"
        )
        if designed.value > CONTROLLER_TARGET:
            return entry, f"ρ(A11) above {CONTROLLER_TARGET}"
        try:
            self.nominal.check_decoupling(unvec(designed.p, self.nominal.m), count=51,
                                          limit=limit)  # fmt: skip
        except ControlError as exc:
            return entry, f"{exc}, above {limit:.4g} ({DECOUPLING_GROWTH} × the designed " \
                "controller's, or the absolute limit)"
        return entry, ""

    def design_transient(
        self,
        target: float = 0.2,
        max_iter: int = 16,
        rho_max: float | None = None,
        progress: Callable[[KickIteration], None] = lambda it: None,
        directions: KickDirections = "paper",
        norm: KickNormName = "frobenius",
        horizon: int = KICK_HORIZON,
    ) -> dict:
        """Run (or continue) the observer's transient refinement of κ = ‖G K E‖ (E of
        ``directions``, in ``norm``, G over ``horizon`` steps of A11) from the designed
        (ξ, η); ``rho_max`` defaults to the
        observer design's target ρ(A22) ≤ 0.0053. Returns its record. Resuming keeps a
        finished refinement whatever κ asked, as :meth:`design` keeps a finished part; an
        unfinished one continues only with its own κ."""
        bound = OBSERVER_TARGET if rho_max is None else rho_max
        saved = self.record.get("transient") if self.resume else None
        if saved is not None and saved["finished"]:
            return saved
        if saved is not None:
            kind = _kick_kind(saved)
            if kind != (directions, norm, horizon):
                raise DesignFileError(
                    f"{self.folder / 'design.json'}: transient: the unfinished refinement "
                    f"is of κ over {kind[0]} directions in the {kind[1]} norm followed "
                    f"{kind[2]} steps, asked {directions} in the {norm} norm followed "
                    f"{horizon} steps (resume with its own, or start afresh without --resume)"
                )
        if saved is None:
            if _finished(self.record, "transient"):
                old = self.record["transient"]
                self.notify(
                    f"replacing the finished transient refinement (κ {old['kick_final']:.4g})"
                )
            self.record.pop("transient", None)
        H, gain0 = self.H(), self.gain()

        def run(
            resume: DesignState[KickIteration] | None,
            checkpoint: Callable[[DesignState[KickIteration]], None],
        ) -> DesignState[KickIteration]:
            return design_observer_transient(
                self.lin, H, gain0, rho_max=bound, target=target, max_iter=max_iter,
                directions=directions, norm=norm, horizon=horizon, resume=resume,
                checkpoint=checkpoint, progress=progress,
            )  # fmt: skip

        def header(state: DesignState[KickIteration]) -> dict:
            return _kick_header(
                "kick", state, target, bound, directions=directions, norm=norm, horizon=horizon
            )

        return self._run_part("transient", saved, KickIteration.from_json, header, run)

    def _run_part(
        self,
        part: str,
        saved: dict | None,
        record: Callable[[dict], R],
        header: Callable[[DesignState[R]], dict],
        run: Callable[[DesignState[R] | None, Callable[[DesignState[R]], None]], DesignState[R]],
    ) -> dict:
        """``run(resume, checkpoint)`` from the ``saved`` part's state (its iterations
        rebuilt by ``record``; None: afresh), design.json's ``part`` checkpointed after every
        iteration as ``header(state)`` followed by ``finished``, ``iterations`` and
        ``state``; then its final Jacobian and certificate (:meth:`_finish`)."""
        resume = None if saved is None else DesignState.from_json(saved["state"], record)

        def checkpoint(state: DesignState[R]) -> None:
            data = state.to_json()
            self.record[part] = header(state) | {
                "finished": state.finished, "iterations": data["iterations"], "state": data,
            }  # fmt: skip
            self.save()

        checkpoint(run(resume, checkpoint))
        return self._finish(part)

    def _finish(self, part: str) -> dict:
        """A finished part's record completed with the certificate of its final Jacobian
        (and, for the transient refinement, its final ρ(A22)), both saved."""
        A = self._final_jacobian(part)
        record = self.record[part]
        if part in REFINEMENTS:
            record["rho_final"] = spectral_radius(A)
        if part == "h2":
            inputs = tuple(record["inputs"])
            norms = h2_norms(self.lin, self.H(), inputs)
            record["norms"] = {"h2": norms.pop("h2"), "section": norms.pop("section"),
                               "transient_growth": transient_growth(A), **norms}  # fmt: skip
        if part == "transient":
            record["kicks"] = kick_measures(
                self.lin, self.H(), self.gain(), max(_kick_kind(record)[2], KICK_HORIZON)
            )
        record["certificate_min_eig_final"] = self._keep_jacobian(part, A)
        self.save()
        return record

    def _keep_jacobian(self, part: str, A: np.ndarray) -> float | None:
        """Keep ``part``'s final Jacobian A (A11, or A22 for the observer and its
        refinement) and, if stable, its Lyapunov matrix for design.npz; returns the
        certificate's smallest eigenvalue (None if unstable)."""
        name, lyapunov = (
            ("A11", "W_controller") if part in CONTROLLER_PARTS else ("A22", "W_observer")
        )
        W, margin = certificate(A)
        self._arrays[name] = A
        self._arrays.pop(lyapunov, None)
        if W is not None:
            self._arrays[lyapunov] = W
        return margin

    def _observer_arrays(self) -> None:
        """A22 and its certificate at the current η (the observer's, or η0's: none)."""
        self._arrays.pop("A22", None)
        self._arrays.pop("W_observer", None)
        if _finished(self.record, "observer"):
            self._keep_jacobian("observer", self._final_jacobian("observer"))

    def _final_jacobian(self, part: str) -> np.ndarray:
        if part in CONTROLLER_PARTS:
            return self.lin.controller(self.H(), sensitivities=False).A11
        return self.lin.observer(self.gain(), sensitivities=False).A22

    def separation_check(self) -> dict:
        aug = augmented_jacobian(self.nominal, self.H(), self.gain())
        self.record["separation"] = {
            "A21_relative_norm": aug.A21_relative_norm,
            "eig_union_error": aug.eig_union_error,
            "rho_A": spectral_radius(aug.A),
            "seconds": aug.seconds,
        }
        self.save()
        return self.record["separation"]

    def save(self) -> None:
        arrays = {"xi": vec(self.H()), "eta": self.gain().eta}
        arrays |= self._arrays
        write_results(self.folder, "design", self.record, arrays)


def _kick_kind(record: dict) -> tuple[str, str, int]:
    """(directions, norm, horizon) of a transient record; absent fields are what the
    refinement did before they existed."""
    return (record.get("directions", "paper"), record.get("norm", "frobenius"),
            int(record.get("horizon", 0)))  # fmt: skip


def _check_sizes(path: Path, record: dict, robot) -> None:
    """Parameter vectors of design.json that fit the gait's robot and sensor set."""
    sensors = record.get("sensors") or next(iter(robot.sensor_sets), None)
    nu = len(robot.desc.sensors.get(sensors, ()))
    for part in PARTS + REFINEMENTS:
        if part not in record:
            continue
        p = record[part]["state"]["p"]
        controller = part in CONTROLLER_PARTS
        if controller and len(p) != robot.m * robot.nq:
            raise DesignFileError(
                f"{path}: {part}.state.p: expected {robot.m * robot.nq} entries (vec H for "
                f"{robot.desc.name}), got {len(p)}"
            )
        if not controller and len(p) != robot.n * nu + 1:
            raise DesignFileError(
                f"{path}: {part}.state.p: expected n·ν + 1 = {robot.n * nu + 1} entries (n = "
                f"{robot.n}, ν = {nu} outputs of {sensors}), got {len(p)}"
            )


def run_plan(
    run: DesignRun,
    plan: DesignPlan,
    parts: tuple[str, ...] = PARTS,
    progress: Callable[[str, object], None] = lambda part, it: None,
    done: Callable[[str, dict], None] = lambda part, record: None,
) -> dict:
    """The design of ``plan`` on ``run``: the ``parts`` (controller, observer) in order;
    where ``parts`` has the controller and the controller meets ``CONTROLLER_TARGET``, the
    H2 refinement when ``plan.h2`` and then the start refinement when ``plan.start``; the
    transient refinement when
    ``plan.transient`` and the observer meets ``OBSERVER_TARGET``; then the separation
    check at the final (ξ, η).
    ``progress(part, iteration)`` follows every iteration and ``done(part, record)`` every
    finished part (``done("h2", "start" or "transient", None)`` when a refinement is
    skipped).
    Returns design.json's
    record. When every part was already finished and the separation check is on record,
    nothing is recomputed or rewritten.

    The design runs with one BLAS/OpenMP thread: multithreaded BLAS rounds differently with
    the thread count, and the iterates of these nonconvex designs amplify that into
    different designs, so a run is reproducible on one machine whatever its cores."""
    with threadpool_limits(limits=1):
        return _run_plan(run, plan, parts, progress, done)


def _controller_refinement(run, name: str, refine, done) -> None:
    """``done(name, refine())`` (the controller's ``name`` refinement) where the controller
    design met ``CONTROLLER_TARGET``; else name why it is skipped."""
    controller = run.record.get("controller") or {}
    if not controller.get("finished") or controller["rho_final"] > CONTROLLER_TARGET:
        why = (f"ρ(A11) = {controller['rho_final']:.3g} is above {CONTROLLER_TARGET}"
               if controller.get("finished") else "no finished controller design")  # fmt: skip
        run.notify(f"{name} refinement skipped: {why}")
        done(name, None)
    else:
        done(name, refine())


def _run_plan(run, plan, parts, progress, done) -> dict:
    before = json.dumps(run.record, sort_keys=True)
    for part in parts:
        record = run.design(
            part, max_iter=plan.max_iter(part), max_growth=plan.max_growth,
            method=plan.method(part), progress=lambda it, p=part: progress(p, it),
        )  # fmt: skip
        done(part, record)
    if plan.h2 and "controller" in parts:
        _controller_refinement(run, "h2", lambda: run.design_h2(
            plan.h2_inputs, max_iter=plan.max_iter_h2, progress=lambda it: progress("h2", it),
            norm=plan.h2_norm, starts=plan.h2_starts, max_iter_controller=plan.max_iter_controller,
        ), done)  # fmt: skip
    if plan.start and "controller" in parts:
        _controller_refinement(run, "start", lambda: run.design_start(
            max_iter=plan.max_iter_start, progress=lambda it: progress("start", it)
        ), done)  # fmt: skip
    if plan.transient:
        rho = spectral_radius(run.lin.observer(run.gain(), sensitivities=False).A22)
        if rho > OBSERVER_TARGET:
            run.notify(
                f"transient refinement skipped: ρ(A22) = {rho:.3g} is above {OBSERVER_TARGET}"
            )
            done("transient", None)
        else:
            record = run.design_transient(
                target=plan.kick_target, max_iter=plan.max_iter_transient,
                progress=lambda it: progress("transient", it),
                directions=plan.kick_directions, norm=plan.kick_norm, horizon=plan.kick_horizon,
            )  # fmt: skip
            done("transient", record)
    unchanged = "separation" in run.record and json.dumps(run.record, sort_keys=True) == before
    done("separation", run.record["separation"] if unchanged else run.separation_check())
    return run.record


def iteration_line(part: str, it) -> str:
    """One progress line per design iteration (``design`` and ``reproduce``)."""
    flag = "accepted" if it.accepted else "rejected"
    seconds = f"{sum(it.seconds.values()):.1f} s"
    if part in ("h2", "start"):
        return (
            f"{part:10} {it.index:3d}  κ {it.kick:<11.6g} trial {it.kick_trial:<11.6g} "
            f"predicted {it.kick_predicted:<11.6g} ρ(A11) {it.rho:.4g} r {it.radius:.3f} "
            f"{flag}  {seconds} {it.note[:60]}"
        )
    if part == "transient":
        return (
            f"transient  {it.index:3d}  κ {it.kick:<11.6g} trial {it.kick_trial:<11.6g} "
            f"predicted {it.kick_predicted:<11.6g} ρ(A22) {it.rho:.3g} r {it.radius:.3f} "
            f"{flag}  {seconds} {it.note[:60]}"
        )
    cert = "" if it.certificate_min_eig is None else f" cert {it.certificate_min_eig:.1e}"
    return (
        f"{part:10} {it.index:3d}  ρ {it.rho:<11.6g} trial {it.rho_trial:<11.6g} "
        f"predicted {it.rho_predicted:<11.6g} |Δc| {it.step_norm:.3f} r {it.radius:.3f} "
        f"{flag}{cert}  {seconds} {it.note[:60]}"
    )


def kept_start(record: dict) -> str:
    """" from start S of N" for an H2 refinement of several starts (empty for one)."""
    if not record.get("candidates"):
        return ""
    return f" from start {record['candidate']} of {len(record['candidates'])}"


def part_line(part: str, record: dict) -> str:
    """One result line per finished design part."""
    if part == "h2":
        norms = record.get("norms", {})
        extra = "".join(
            f", {label} {norms[key]:.4g}" for key, label in
            (("section", "section H2"), ("transient_growth", "max‖A11ᵏ‖")) if key in norms
        )  # fmt: skip
        name = "H∞" if record.get("norm") == "hinf" else "H2"
        return (
            f"h2         κ ({name} of {','.join(record['inputs'])} → section and first reaction) "
            f"{record['kick_initial']:.4g} → {record['kick_final']:.4g} in "
            f"{len(record['iterations'])} iterations{kept_start(record)}, ρ(A11) "
            f"{record['rho_final']:.4g}{extra} ({record['finished']})"
        )
    if part == "start":
        return (
            f"start      κ (first-instant contact excess, {record.get('errors', START_ERRORS)} "
            f"velocity errors) {record['kick_initial']:.4g} → {record['kick_final']:.4g} in "
            f"{len(record['iterations'])} iterations, ρ(A11) {record['rho_final']:.4g} "
            f"({record['finished']})"
        )
    if part == "transient":
        directions, norm, horizon = _kick_kind(record)
        which = "" if (directions, norm) == ("paper", "frobenius") else (
            f" ({directions} directions, {norm})"
        )  # fmt: skip
        which += f" over {horizon} steps" if horizon else ""
        return (
            f"transient  κ{which} {record['kick_initial']:.6g} → {record['kick_final']:.6g} in "
            f"{len(record['iterations'])} iterations, ρ(A22) {record['rho_final']:.3g} "
            f"({record['finished']})"
        )
    if part == "separation":
        return (
            f"separation at the final (ξ, η): ‖A21‖/‖A‖ = {record['A21_relative_norm']:.1e}, "
            f"eig error {record['eig_union_error']:.1e}"
        )
    return (
        f"{part:10} ρ {record['rho_initial']:.6g} → {record['rho_final']:.6g} in "
        f"{len(record['iterations'])} iterations ({record['finished']})"
    )
