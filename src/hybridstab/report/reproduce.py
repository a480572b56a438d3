"""``hybridstab reproduce``: the seed's whole experiment on one run folder, stage by stage.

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
from dataclasses import asdict, dataclass
from pathlib import Path

from ..gait.files import atomic_write
from . import stages
from .html import write_report

FORMAT = "hybridstab-stages/1"
#: ω of the initial observer gain η0: the seed's kind of start, unstable (ρ(A22) = 18.6 on
#: the humanoid). The BMI designs it to ρ(A22) ≈ 0.0015–0.0029 in 8 iterations; alone,
#: that observer's first-step transient kicks the humanoid 0.38 off the orbit and its foot
#: slips at step 3 of the 90% walk, so the transient refinement follows (κ 2.40 → 0.178 in
#: 13 iterations, then the walk converges: section error 0.086 → 2.0e-9). At ω = 48
#: (``--omega 48 --no-transient``, faster) η0 is already stable (1.3e-6, 0 design
#: iterations), its kick κ is 0.36 and the walk converges too.
OMEGA = 20.0
#: Target of the observer's transient refinement, κ = ‖K E‖_F (``design.stabilize``): on
#: the humanoid the BMI observer has κ 2.0–2.4 (its walk slips), the ω = 48 gain 0.36 (its
#: walk converges).
KICK_TARGET = 0.2
QUICK_ITERATIONS = 2
QUICK_TRANSIENT_ITERATIONS = 1
QUICK_STEPS = 4
#: Output files whose presence marks a stage as done.
OUTPUTS = {
    "gait": ("gait.json", "gait.npz"),
    "analysis": ("analysis.json", "analysis.npz"),
    "design": ("design.json", "design.npz"),
    "simulation": ("simulation.json", "simulation.npz"),
    "report": ("report.html", "summary.json"),
}
#: Files each stage reads (besides its options).
INPUTS = {
    "gait": (),
    "analysis": ("gait.json", "gait.npz"),
    "design": ("gait.json", "gait.npz"),
    "simulation": ("gait.json", "gait.npz", "design.npz"),
    "report": ("gait.json", "gait.npz", "analysis.npz", "design.json", "design.npz",
               "simulation.json", "simulation.npz"),
}  # fmt: skip


@dataclass(frozen=True)
class Options:
    """What ``reproduce`` does (the CLI's options)."""

    model: str = "humanoid3d"
    quick: bool = False
    controller_method: str = "spectral"
    observer_method: str = "bmi"
    steps: int = 100
    velocity_error: float = 0.9
    omega: float = OMEGA
    max_iter_controller: int = 10
    max_iter_observer: int = 25
    transient: bool = True
    kick_target: float = KICK_TARGET
    max_iter_transient: int = 16
    animate_steps: int = 6

    def effective(self) -> Options:
        """The options with ``quick``'s reductions applied."""
        if not self.quick:
            return self
        return dataclasses.replace(
            self,
            steps=min(self.steps, QUICK_STEPS),
            max_iter_controller=min(self.max_iter_controller, QUICK_ITERATIONS),
            max_iter_observer=min(self.max_iter_observer, QUICK_ITERATIONS),
            max_iter_transient=min(self.max_iter_transient, QUICK_TRANSIENT_ITERATIONS),
            animate_steps=min(self.animate_steps, QUICK_STEPS),
        )


def _key(folder: Path, files: tuple[str, ...], options: dict) -> str:
    digest = hashlib.sha256(json.dumps(options, sort_keys=True).encode())
    for name in files:
        path = folder / name
        digest.update(name.encode())
        digest.update(path.read_bytes() if path.is_file() else b"<absent>")
    return digest.hexdigest()


class Reproduction:
    """One ``reproduce`` run on ``folder`` (see the module docstring)."""

    def __init__(
        self,
        folder: Path,
        options: Options,
        progress: Callable[[str], None] = lambda message: None,
    ) -> None:
        stages.reference_folder(options.model)  # fail before any work on a bad model
        self.folder = Path(folder)
        self.options = options.effective()
        self.progress = progress
        self.manifest_path = self.folder / "stages.json"
        self.manifest: dict = {"format": FORMAT, "stages": {}}
        if self.manifest_path.is_file():
            try:
                saved = json.loads(self.manifest_path.read_text())
            except json.JSONDecodeError:
                saved = None  # a damaged manifest only costs re-running stages
            if isinstance(saved, dict) and saved.get("format") == FORMAT:
                self.manifest = saved

    def _save(self) -> None:
        text = json.dumps(self.manifest, indent=2) + "\n"
        atomic_write(self.manifest_path, lambda tmp: Path(tmp).write_text(text))

    def _stage_options(self, stage: str) -> dict:
        o = asdict(self.options)
        wanted = {
            "gait": ("model",),
            "analysis": ("quick", "omega"),
            "design": (
                "controller_method",
                "observer_method",
                "omega",
                "max_iter_controller",
                "max_iter_observer",
                "transient",
                "kick_target",
                "max_iter_transient",
            ),  # fmt: skip
            "simulation": ("steps", "velocity_error"),
            "report": ("animate_steps",),
        }[stage]
        chosen = {k: o[k] for k in wanted}
        if stage == "gait":  # a new shipped reference gait is a new input
            source = stages.reference_folder(self.options.model)
            chosen["reference"] = _key(source, OUTPUTS["gait"], {})
        return chosen

    def _run_stage(self, stage: str, action: Callable[[bool], None]) -> None:
        key = _key(self.folder, INPUTS[stage], self._stage_options(stage))
        entry = self.manifest["stages"].get(stage, {})
        done = all((self.folder / f).is_file() for f in OUTPUTS[stage])
        if entry.get("key") == key and entry.get("state") == "done" and done:
            self.progress(f"{stage}: reused (inputs unchanged)")
            return
        resume = entry.get("key") == key and entry.get("state") == "running"
        self.manifest["stages"][stage] = {"key": key, "state": "running"}
        self._save()
        start = time.perf_counter()
        action(resume)
        self.manifest["stages"][stage] = {
            "key": key,
            "state": "done",
            "seconds": time.perf_counter() - start,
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
        self.progress(f"gait: the shipped reference gait of {self.options.model}")
        stages.copy_reference_gait(self.options.model, self.folder)

    def _analysis(self, resume: bool) -> None:
        self.progress("analysis: A11, A22 and the augmented Jacobian at (ξ0, η0)")
        stages.analyze(
            self.folder, fd=False, sensitivities=not self.options.quick,
            omega=self.options.omega, progress=lambda m: self.progress(f"analysis: {m}"),
        )  # fmt: skip

    def _design(self, resume: bool) -> None:
        from ..design.runs import DesignFileError, DesignRun
        from ..design.stabilize import OBSERVER_TARGET

        o = self.options
        if not resume:  # new inputs: neither part of an earlier design.json is valid
            for name in ("design.json", "design.npz"):
                (self.folder / name).unlink(missing_ok=True)
        try:
            run = DesignRun.open(
                self.folder, resume=resume and (self.folder / "design.json").is_file(),
                omega=o.omega,
            )  # fmt: skip
        except DesignFileError as exc:
            raise stages.StageError(str(exc)) from None
        plan = (
            ("controller", o.max_iter_controller, o.controller_method),
            ("observer", o.max_iter_observer, o.observer_method),
        )
        for part, cap, method in plan:

            def show(it, part=part) -> None:
                flag = "accepted" if it.accepted else "rejected"
                self.progress(
                    f"design: {part} iteration {it.index}: ρ {it.rho:.6g} ({flag}, "
                    f"{sum(it.seconds.values()):.1f} s)"
                )

            record = run.design(part, max_iter=cap, progress=show, method=method)
            self.progress(
                f"design: {part} ρ {record['rho_initial']:.6g} → {record['rho_final']:.6g} in "
                f"{len(record['iterations'])} iterations ({record['finished']})"
            )
        observer = run.record["observer"]
        if o.transient and observer["rho_final"] > OBSERVER_TARGET:
            self.progress(f"design: observer transient skipped (ρ(A22) is above {OBSERVER_TARGET})")
        elif o.transient:

            def show_kick(it) -> None:
                flag = "accepted" if it.accepted else "rejected"
                self.progress(
                    f"design: observer transient iteration {it.index}: κ {it.kick:.4g}, "
                    f"ρ(A22) {it.rho:.3g} ({flag}, {sum(it.seconds.values()):.1f} s)"
                )

            record = run.design_transient(
                target=o.kick_target, max_iter=o.max_iter_transient, progress=show_kick
            )
            self.progress(
                f"design: observer transient κ {record['kick_initial']:.4g} → "
                f"{record['kick_final']:.4g} in {len(record['iterations'])} iterations, "
                f"ρ(A22) {record['rho_final']:.3g} ({record['finished']})"
            )
        sep = run.separation_check()
        self.progress(
            f"design: separation at the final (ξ, η): ‖A21‖/‖A‖ = {sep['A21_relative_norm']:.1e}"
        )

    def _simulation(self, resume: bool) -> None:
        o = self.options
        self.progress(f"simulation: {o.steps} steps from a {o.velocity_error:.0%} velocity error")

        def show(w) -> None:
            if w.steps % 10 == 0 or w.steps == o.steps:
                self.progress(
                    f"simulation: step {w.steps}/{o.steps}: section error "
                    f"{w.section_error[-1]:.3e}, estimation error {w.estimation_error[-1]:.3e}"
                )

        summary, _ = stages.simulate(
            self.folder, steps=o.steps, velocity_error=o.velocity_error, progress=show
        )
        sim = summary["simulation"]
        self.progress(
            f"simulation: {sim['steps']} steps"
            + (f", FELL at {sim['fall']}" if sim["fell"] else " without a fall")
        )

    def _report(self, resume: bool) -> None:
        self.progress("report: figures, animation, summary.json and report.html")
        write_report(self.folder, self.timings(), animate_steps=self.options.animate_steps)

    def run(self) -> dict:
        """Run (or reuse) every stage; returns summary.json's content."""
        self.folder.mkdir(parents=True, exist_ok=True)
        for stage in ("gait", "analysis", "design", "simulation", "report"):
            self._run_stage(stage, getattr(self, f"_{stage}"))
        summary = json.loads((self.folder / "summary.json").read_text())
        if summary.get("timings") != self.timings():  # the report stage's own time
            summary["timings"] = self.timings()
            text = json.dumps(summary, indent=2) + "\n"
            atomic_write(self.folder / "summary.json", lambda tmp: Path(tmp).write_text(text))
        return summary
