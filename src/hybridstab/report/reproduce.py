"""``hybridstab reproduce``: the paper's whole experiment on one run folder, stage by stage.

gait → analysis → design → simulation → report, each stage reading what the ones before
wrote (see :mod:`.stages`). ``stages.json`` in the folder records, per stage, a key (a
SHA-256 of the stage's input files and options) and its wall time; a stage whose key is
unchanged and whose outputs exist is reused, so a second run only re-does what changed
(a new gait re-runs everything after it; other walk options re-run the walk and the report).
A design interrupted mid-run resumes from its checkpoint with the same key.

``quick`` is the reduced path CI affords: no sensitivities in the analysis, at most
``QUICK_ITERATIONS`` design iterations per part (``QUICK_TRANSIENT_ITERATIONS`` for the
observer's transient refinement), ``QUICK_STEPS`` walking steps.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, TypedDict

from ..control.saturation import DEFAULT_MARGIN, DEFAULT_SATURATED_STEPS
from ..design.runs import DesignPlan
from ..gait.files import SENSOR_SETS
from ..storage import (
    NUMBER,
    FileFormatError,
    FolderLock,
    obj,
    read_json,
    sha256_file,
    write_json,
)
from . import stages
from .html import write_report

if TYPE_CHECKING:
    from ..control.walk import Walk

FORMAT = "hybridstab-stages/1"
QUICK_ITERATIONS = 2
QUICK_TRANSIENT_ITERATIONS = 1
QUICK_STEPS = 4
STAGES = ("gait", "analysis", "design", "simulation", "robustness", "report")


class _StudyPlan(TypedDict):
    family: str
    magnitudes: tuple[float, ...]
    scenarios: int
    steps: int


#: ``--robustness``: a small study of the design (``hybridstab robustness`` runs bigger ones).
ROBUSTNESS = _StudyPlan(family="estimation", magnitudes=(0.25, 0.5, 1.0), scenarios=10, steps=15)
QUICK_ROBUSTNESS = _StudyPlan(family="estimation", magnitudes=(0.5,), scenarios=2, steps=2)
#: Output files whose presence and recorded SHA-256 mark a stage as done.
OUTPUTS = {
    "gait": ("gait.json", "gait.npz"),
    "analysis": ("analysis.json", "analysis.npz"),
    "design": ("design.json", "design.npz"),
    "simulation": ("simulation.json", "simulation.npz"),
    "robustness": ("robustness.json", "robustness.jsonl"),
    "report": ("report.html", "summary.json"),
}
#: Files each stage reads (besides its options).
INPUTS = {
    "gait": (),
    "analysis": ("gait.json", "gait.npz"),
    "design": ("gait.json", "gait.npz"),
    "simulation": ("gait.json", "gait.npz", "design.npz"),
    "robustness": ("gait.json", "gait.npz", "design.json", "design.npz"),
    "report": ("gait.json", "gait.npz", "analysis.npz", "design.json", "design.npz",
               "simulation.json", "simulation.npz", "robustness.json"),
}  # fmt: skip
_ENTRY = obj(
    {"key": {"type": "string"}, "state": {"enum": ["running", "done"]}},
    {"seconds": NUMBER, "outputs": {"type": "object",
                                    "additionalProperties": {"type": "string"}}},
)  # fmt: skip
#: stages.json: per stage the key of its inputs, its state, wall time and output hashes.
SCHEMA = obj(
    {
        "format": {"const": FORMAT},
        "stages": {"type": "object", "properties": dict.fromkeys(STAGES, _ENTRY),
                   "additionalProperties": False},
    }
)  # fmt: skip


@dataclass(frozen=True)
class Options:
    """What ``reproduce`` does (the CLI's options); the design's defaults are
    :class:`~hybridstab.design.runs.DesignPlan`'s, shared with ``hybridstab design``."""

    model: str = "humanoid3d"
    quick: bool = False
    design: DesignPlan = field(default_factory=DesignPlan)
    steps: int = 100
    velocity_error: float = 0.9
    #: The walk's input saturation margin (``stages.simulate``'s; 0: none).
    saturation: float = DEFAULT_MARGIN
    saturated_steps: int | None = DEFAULT_SATURATED_STEPS
    animate_steps: int = 6
    robustness: bool = False
    #: The sensor set of the observer (None: the robot's first): the robot's own, or one
    #: of the run folder's ``sensor_sets.toml`` (see :mod:`hybridstab.gait.files`).
    sensors: str | None = None

    def effective(self) -> Options:
        """The options with ``quick``'s reductions applied."""
        if not self.quick:
            return self
        plan = self.design.capped(QUICK_ITERATIONS)
        plan = dataclasses.replace(
            plan, max_iter_transient=min(plan.max_iter_transient, QUICK_TRANSIENT_ITERATIONS)
        )
        return dataclasses.replace(
            self,
            design=plan,
            steps=min(self.steps, QUICK_STEPS),
            animate_steps=min(self.animate_steps, QUICK_STEPS),
        )


def _key(folder: Path, files: tuple[str, ...], options: dict) -> str:
    digest = hashlib.sha256(json.dumps(options, sort_keys=True).encode())
    for name in files:
        digest.update(name.encode())
        digest.update(sha256_file(folder / name).encode())
    return digest.hexdigest()


class Reproduction:
    """One ``reproduce`` run on ``folder`` (see the module docstring)."""

    def __init__(
        self,
        folder: Path,
        options: Options,
        progress: Callable[[str], None] = lambda message: None,
    ) -> None:
        self.robot_file = stages.check_model(options.model)  # fail before any work
        self.folder = Path(folder)
        if options.sensors is not None:
            stages.check_sensors(options.model, self.folder, options.sensors)
        self.options = options.effective()
        self.progress = progress
        self.manifest_path = self.folder / "stages.json"
        self.manifest: dict = {"format": FORMAT, "stages": {}}
        if self.manifest_path.is_file():
            try:
                self.manifest = read_json(self.manifest_path, SCHEMA)
            except FileFormatError as exc:
                raise stages.StageError(f"{exc} (delete it to run every stage again)") from None

    def _save(self) -> None:
        write_json(self.manifest_path, self.manifest)

    def _stage_options(self, stage: str) -> dict:
        o = asdict(self.options)
        wanted = {
            "gait": ("model",),
            "analysis": ("quick",),
            "design": (),
            "simulation": ("steps", "velocity_error", "saturation", "saturated_steps"),
            "robustness": ("quick",),
            "report": ("animate_steps",),
        }[stage]
        chosen = {k: o[k] for k in wanted}
        if stage == "gait" and self.robot_file is not None:  # the file's content, not its name
            chosen["robot_file"] = sha256_file(self.robot_file)
        elif stage == "gait":  # a new shipped reference gait is a new input
            source = stages.reference_folder(self.options.model)
            chosen["reference"] = _key(source, OUTPUTS["gait"], {})
        if stage == "analysis":
            chosen["omega"] = self.options.design.omega
        if stage == "design":
            chosen |= self.options.design.key()
        if stage in ("analysis", "design", "simulation") and self.options.sensors is not None:
            chosen["sensors"] = self.options.sensors
            chosen["sensor_sets"] = sha256_file(self.folder / SENSOR_SETS)
        return chosen

    def _outputs(self, stage: str) -> dict[str, str]:
        return {name: sha256_file(self.folder / name) for name in OUTPUTS[stage]}

    def _gait_is_ours(self, entry: dict) -> bool:
        """Whether the folder has no gait, or the one this command's stages recorded (an
        older stages.json without output hashes counts as recording it)."""
        path = self.folder / "gait.json"
        if not path.is_file():
            return True
        if not entry:
            return False
        recorded = entry.get("outputs", {}).get("gait.json")
        return recorded is None or recorded == sha256_file(path)

    def _run_stage(self, stage: str, action: Callable[[bool], None]) -> None:
        key = _key(self.folder, INPUTS[stage], self._stage_options(stage))
        entry = self.manifest["stages"].get(stage, {})
        if entry.get("key") == key and entry.get("state") == "done":
            if entry.get("outputs") == self._outputs(stage):
                self.progress(f"{stage}: reused (inputs and outputs unchanged)")
                return
            self.progress(f"{stage}: its files changed since it ran; running it again")
        if stage == "gait" and not self._gait_is_ours(entry):
            raise stages.StageError(
                f"{self.folder / 'gait.json'}: not the gait reproduce put there (made by "
                "`hybridstab gait`?); use another --out, or remove it to let reproduce write "
                "its own"
            )
        resume = entry.get("key") == key and entry.get("state") == "running"
        self.manifest["stages"][stage] = {"key": key, "state": "running"}
        self._save()
        start = time.perf_counter()
        action(resume)
        self.manifest["stages"][stage] = {
            "key": key,
            "state": "done",
            "seconds": time.perf_counter() - start,
            "outputs": self._outputs(stage),
        }
        self._save()

    def timings(self) -> dict[str, float]:
        return {
            stage: float(entry["seconds"])
            for stage, entry in self.manifest["stages"].items()
            if "seconds" in entry
        }

    # -- the stages ----------------------------------------------------------------------------
    def _gait(self, resume: bool) -> None:
        if self.robot_file is None:
            self.progress(f"gait: the shipped reference gait of {self.options.model}")
            stages.copy_reference_gait(self.options.model, self.folder)
            return
        from ..gait.collocation import GaitSpec, InfeasibleSpecError
        from ..models import Robot, robot_file

        self.progress(f"gait: no reference gait ships for {self.robot_file}; designing one")
        try:
            stages.design_gait(
                self.folder, Robot(robot_file(self.robot_file)), GaitSpec(),
                progress=lambda m: self.progress(f"gait: {m.strip()}"),
            )  # fmt: skip
        except InfeasibleSpecError as exc:
            raise stages.StageError(str(exc)) from None

    def _analysis(self, resume: bool) -> None:
        self.progress("analysis: A11, A22 and the augmented Jacobian at (ξ0, η0)")
        stages.analyze(
            self.folder, sensors=self.options.sensors, fd=False,
            sensitivities=not self.options.quick, omega=self.options.design.omega,
            progress=lambda m: self.progress(f"analysis: {m}"),
        )  # fmt: skip

    def _design(self, resume: bool) -> None:
        from ..design.runs import DesignFileError, DesignRun, iteration_line, part_line, run_plan

        plan = self.options.design
        if not resume:  # new inputs: neither part of an earlier design.json is valid
            if (self.folder / "design.json").is_file():
                self.progress("design: designing afresh (replacing the earlier design.json)")
            for name in ("design.json", "design.npz"):
                (self.folder / name).unlink(missing_ok=True)
        try:
            run = DesignRun.open(
                self.folder, sensors=self.options.sensors,
                resume=resume and (self.folder / "design.json").is_file(), omega=plan.omega,
                notify=lambda m: self.progress(f"design: {m}"),
            )  # fmt: skip
        except DesignFileError as exc:
            raise stages.StageError(str(exc)) from None

        def done(part: str, record: dict | None) -> None:
            if record is not None:
                self.progress(f"design: {part_line(part, record)}")

        run_plan(run, plan, progress=lambda part, it: self.progress(
            f"design: {iteration_line(part, it)}"), done=done)  # fmt: skip

    def _simulation(self, resume: bool) -> None:
        o = self.options
        clip = f"input saturation margin {o.saturation:g}" if o.saturation else "no saturation"
        if o.saturation and o.saturated_steps is not None:
            clip += f" in the first {o.saturated_steps} step{'s' * (o.saturated_steps != 1)}"
        self.progress(
            f"simulation: {o.steps} steps from a {o.velocity_error:.0%} velocity error, {clip}"
        )

        def show(w: Walk) -> None:
            if w.steps % 10 == 0 or w.steps == o.steps:
                self.progress(
                    f"simulation: step {w.steps}/{o.steps}: section error "
                    f"{w.section_error[-1]:.3e}, estimation error {w.estimation_error[-1]:.3e}"
                )

        summary, _ = stages.simulate(
            self.folder,
            steps=o.steps,
            velocity_error=o.velocity_error,
            saturation=o.saturation,
            saturated_steps=o.saturated_steps,
            sensors=o.sensors,
            progress=show,
        )
        sim = summary["simulation"]
        self.progress(
            f"simulation: {sim['steps']} steps"
            + (f", FELL at {sim['fall']}" if sim["fell"] else " without a fall")
        )

    def _robustness(self, resume: bool) -> None:
        from ..study.robustness import result_line, run_study

        plan = QUICK_ROBUSTNESS if self.options.quick else ROBUSTNESS
        family = plan["family"]
        self.progress(f"robustness: {family}, {plan['scenarios']} scenarios per magnitude")
        result = run_study(
            self.folder, families=[family], scenarios=plan["scenarios"],
            magnitudes={family: list(plan["magnitudes"])}, steps=plan["steps"], seed=0,
            restart=True, show_progress=False,
        )  # fmt: skip
        for row in result.summary["results"]:
            self.progress(f"robustness: {result_line(row)}")

    def _report(self, resume: bool) -> None:
        self.progress("report: figures, animation, summary.json and report.html")
        write_report(self.folder, self.timings(), animate_steps=self.options.animate_steps)

    def run(self) -> dict:
        """Run (or reuse) every stage, holding the folder's lock; returns summary.json's
        content."""
        with FolderLock(self.folder, "reproduce"):
            for stage in STAGES:
                if stage == "robustness" and not self.options.robustness:
                    continue
                self._run_stage(stage, getattr(self, f"_{stage}"))
            summary = stages.read_summary(self.folder)
            if summary.get("timings") != self.timings():  # the report stage's own time
                summary["timings"] = self.timings()
                write_json(self.folder / "summary.json", summary)
                self.manifest["stages"]["report"]["outputs"] = self._outputs("report")
                self._save()
        return summary
