"""Command-line interface.

* ``hybridstab orbit MODEL [--set NAME=VALUE ...] [--json]`` — passive period-one orbits;
* ``hybridstab model list | show MODEL [--json] | export-urdf MODEL FILE | import URDF
  --out FILE.toml`` — models, URDF out and in;
* ``hybridstab gait MODEL --out DIR [--speed V] [--reference]`` — gait design (or the
  shipped reference gait);
* ``hybridstab analyze DIR`` — A11, A22, the augmented Poincaré Jacobian and the
  separation check for a gait folder;
* ``hybridstab design DIR`` — the iterative design of the controller ξ and the observer η
  (the paper's §V–VI) and the controller's H∞ refinement, with ``reproduce``'s defaults;
* ``hybridstab simulate DIR`` — the observer-based walk with the designed (ξ, η);
* ``hybridstab report DIR`` — figures, summary.json and report.html of a folder;
* ``hybridstab reproduce [--out DIR] [--model M] [--quick]`` — all of the above;
* ``hybridstab robustness DIR`` — a Monte-Carlo study of the designed walk on Dask;
* ``hybridstab sensors DIR`` — which sensor sets still give a walking observer design.

MODEL is a shipped model's name or a robot file (``.toml``, ``.urdf``). Errors are one line
on stderr: exit status 2 for bad input (an option, a model, a damaged file, a busy or
unwritable folder), 1 when a computation fails (no orbit, a fall), 130 on SIGINT.
"""

from __future__ import annotations

import contextlib
import json
import math
import signal
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from types import FrameType
from typing import TYPE_CHECKING, Any

import click
import numpy as np

from . import __version__, models
from .control.constraints import ControlError
from .control.saturation import DEFAULT_MARGIN
from .design.kick import KickNormName
from .design.runs import MAX_H2_STARTS, MAX_HORIZON, DesignPlan, kept_start
from .design.stabilize import H2_NORMS, H2_START_SCALE, KickDirections
from .gait.collocation import (
    COSTS,
    Cost,
    GaitSpec,
    InfeasibleSpecError,
    period_bounds,
    step_length_guess,
)
from .hybrid import ShootingError, SimulationError, find_periodic_orbit, poincare_jacobian
from .models.base import ModelError
from .storage import INTERRUPT, FileFormatError, FolderError, FolderLock, Interrupted, write_text
from .study.cli import robustness, saturated_steps_option, sensors

if TYPE_CHECKING:
    from .control.walk import Walk

#: Largest magnitude accepted for a model parameter: beyond it the dynamics only overflow.
MAX_PARAMETER = 1e6
#: Most walking steps one command may ask for.
MAX_STEPS = 100_000


class InputError(click.UsageError):
    """Bad input named by the user; reported as one line with exit status 2."""


class Number(click.FloatRange):
    """A finite float within the range (click's FloatRange lets NaN through)."""

    name = "number"

    def convert(
        self, value: Any, param: click.Parameter | None, ctx: click.Context | None
    ) -> float:
        rv = super().convert(value, param, ctx)
        if not math.isfinite(rv):
            self.fail(f"expected a finite number, got {value!r}", param, ctx)
        return rv


@contextlib.contextmanager
def _run_folder(folder: Path, command: str, *, create: bool = False) -> Iterator[None]:
    """Hold ``folder``'s lock for ``command``; without ``create`` the folder must exist."""
    if not create and not folder.is_dir():
        raise InputError(f"{command}: {folder}: no such folder")
    with FolderLock(folder, command):
        yield


def _parse_sets(items: tuple[str, ...]) -> dict[str, float]:
    values: dict[str, float] = {}
    for item in items:
        name, sep, raw = item.partition("=")
        if not sep or not name.strip():
            raise InputError(f"--set {item!r}: expected NAME=VALUE")
        try:
            value = float(raw)
        except ValueError:
            value = float("nan")
        if not np.isfinite(value):
            raise InputError(f"--set {item!r}: expected a finite number after '=', got {raw!r}")
        if abs(value) > MAX_PARAMETER:
            raise InputError(f"--set {item!r}: expected a magnitude ≤ {MAX_PARAMETER:g}")
        values[name.strip()] = value
    return values


@click.group()
@click.version_option(__version__, prog_name="hybridstab")
def cli() -> None:
    """Exponential stabilization of hybrid periodic orbits (Hamed, Ames & Gregg, ACC 2017)."""


@cli.command()
@click.argument("model")
@click.option(
    "--set", "sets", multiple=True, metavar="NAME=VALUE", help="Override a model parameter."
)
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object.")
def orbit(model: str, sets: tuple[str, ...], as_json: bool) -> None:
    """Find the period-one orbit of MODEL and its Poincaré-map eigenvalues.

    The fixed point is the pre-impact state x* on the guard S (paper §IV-B); the
    eigenvalues are those of the Poincaré Jacobian restricted to the tangent space of S.
    """
    try:
        walker = models.load(model, **_parse_sets(sets))
    except ValueError as exc:
        raise InputError(str(exc)) from None
    if not isinstance(walker, models.PassiveWalker):
        raise InputError(
            f"orbit: {walker.desc.name} is an actuated robot; its periodic orbit comes from a "
            f"designed gait, not from passive dynamics (passive models: {', '.join(models.MODELS)})"
        )
    start = time.perf_counter()
    found = find_periodic_orbit(walker.system, walker.fixed_point_guess)
    jac = poincare_jacobian(walker.system, found.x_star)
    elapsed = time.perf_counter() - start
    ev = jac.eigenvalues
    result = {
        "model": walker.name,
        "parameters": dict(walker.parameters),
        "state_names": list(walker.system.state_names),
        "fixed_point": found.x_star.tolist(),
        "post_impact_state": found.x0.tolist(),
        "period": found.period,
        "eigenvalues": [[float(z.real), float(z.imag)] for z in ev],
        "spectral_radius": jac.spectral_radius,
        "residual": found.residual,
        "newton_iterations": found.iterations,
        "seconds": elapsed,
    }
    if as_json:
        click.echo(json.dumps(result))
        return
    names = walker.system.state_names
    params = ", ".join(f"{k} = {v:g}" for k, v in walker.parameters.items())
    click.echo(f"model            {walker.name} ({params})")
    click.echo(f"states           {', '.join(names)}")
    click.echo(f"fixed point x*   {np.array2string(found.x_star, precision=9)}  (pre-impact, on S)")
    click.echo(f"x0 = Δ(x*)       {np.array2string(found.x0, precision=9)}  (post-impact)")
    click.echo(f"period T*        {found.period:.10g}")
    click.echo(f"residual         {found.residual:.3e}  ({found.iterations} Newton iterations)")
    click.echo("eigenvalues      " + ", ".join(f"{z.real:+.6f}{z.imag:+.6f}j" for z in ev))
    verdict = "stable" if jac.spectral_radius < 1 else "unstable"
    click.echo(f"spectral radius  {jac.spectral_radius:.6f}  ({verdict})")


@cli.command()
@click.argument("model_name", metavar="MODEL")
@click.option("--speed", type=Number(0, 10, min_open=True), default=0.6, show_default=True,
              help="Walking speed (m/s).")  # fmt: skip
@click.option("--out", type=click.Path(file_okay=False, path_type=Path), required=True)
@click.option(
    "--intervals", type=click.IntRange(4, 2000), default=16, show_default=True,
    help="First collocation mesh.",
)  # fmt: skip
@click.option(
    "--refine/--no-refine",
    default=True,
    show_default=True,
    help="Refine the mesh 1.5× at a time until the CMT estimate changes by < --cmt-tol.",
)
@click.option("--cmt-tol", type=Number(0, 1, min_open=True, max_open=True), default=0.01,
              show_default=True)  # fmt: skip
@click.option(
    "--cost",
    type=click.Choice(COSTS),
    default="cmt",
    show_default=True,
    help="CMT with torque and torque-rate regularization, or mean squared torque alone.",
)
@click.option(
    "--regularization",
    type=Number(0, 1e6),
    default=GaitSpec.regularization,
    show_default=True,
    help="Weight of the mean squared torque in the CMT cost.",
)
@click.option(
    "--smoothing",
    type=Number(0, 1e6),
    default=GaitSpec.smoothing,
    show_default=True,
    help="Weight of the mean squared torque rate in the CMT cost.",
)
@click.option("--seed", type=click.IntRange(0, 2**32 - 1), default=0, show_default=True,
              help="Initial-guess seed.")  # fmt: skip
@click.option("--reference", is_flag=True,
              help="Copy the shipped reference gait of MODEL (the one `reproduce` uses) "
                   "instead of designing one.")  # fmt: skip
@click.option("--json", "as_json", is_flag=True, help="Print the figures as one JSON object.")
def gait(
    model_name: str,
    speed: float,
    out: Path,
    intervals: int,
    refine: bool,
    cmt_tol: float,
    cost: Cost,  # click.Choice(COSTS) checked it
    regularization: float,
    smoothing: float,
    seed: int,
    reference: bool,
    as_json: bool,
) -> None:
    """Design a periodic gait for MODEL and write OUT/gait.json and OUT/gait.npz.

    Trajectory optimization (IPOPT) with mesh refinement, then the exact orbit of a
    virtual-constraint controller by Newton shooting; every reported figure is computed on
    that orbit. With --reference, the shipped reference gait is copied instead.
    """
    from .gait.files import FIGURES, load_gait
    from .report.stages import StageComputationError, StageError, copy_reference_gait, design_gait

    if reference:
        try:
            with _run_folder(out, "gait", create=True):
                copy_reference_gait(model_name, out)
        except StageError as exc:
            raise InputError(f"gait: {exc}") from None
        meta = load_gait(out).meta
        figures = {k: meta[k] for k in FIGURES if k in meta}
        _print_figures(figures, as_json)
        click.echo(f"copied the reference gait of {model_name} to {out}", err=True)
        _stale_notice(out)
        return

    robot = _load_model(model_name)
    if not isinstance(robot, models.Robot):
        raise InputError(f"gait: {model_name} is a passive walker; use `hybridstab orbit`")
    try:
        spec = GaitSpec(
            speed=speed, intervals=intervals, cost=cost, regularization=regularization,
            smoothing=smoothing,
        )  # fmt: skip
        period_bounds(spec, step_length_guess(robot, spec), f" for {robot.desc.name}")
    except ValueError as exc:
        raise InputError(str(exc)) from None
    with _run_folder(out, "gait", create=True):  # checked before IPOPT runs
        try:
            figures = design_gait(
                out, robot, spec, seed=seed, refine=refine, cmt_tol=cmt_tol,
                progress=lambda m: click.echo(m, err=True),
            )  # fmt: skip
        except InfeasibleSpecError as exc:
            raise InputError(str(exc)) from None
        except StageComputationError as exc:
            raise click.ClickException(str(exc)) from None
    _print_figures(figures, as_json)
    click.echo(f"wrote {out / 'gait.json'} and {out / 'gait.npz'}", err=True)
    _stale_notice(out)


def _stale_notice(folder: Path) -> None:
    """Name the later stages a new gait leaves behind (their commands refuse them now)."""
    stale = [s for s in ("analysis", "design", "simulation") if (folder / f"{s}.json").is_file()]
    if stale:
        click.echo(
            f"gait: {', '.join(f'{s}.json' for s in stale)} in {folder} were made for the "
            "previous gait; run those stages again",
            err=True,
        )


def _print_figures(figures: dict[str, float], as_json: bool) -> None:
    if as_json:
        click.echo(json.dumps(figures))
    else:
        for key, value in figures.items():
            click.echo(f"{key:30} {value:.6g}")


@cli.command()
@click.argument("folder", type=click.Path(path_type=Path))
@click.option(
    "--sensors",
    default=None,
    help="Sensor set: the model's or the folder's own (sensor_sets.toml) "
    "[default: the model's first].",
)
@click.option(
    "--fd/--no-fd",
    default=True,
    show_default=True,
    help="Check A by central differences of the nonlinear augmented map.",
)
@click.option(
    "--sensitivities/--no-sensitivities",
    default=True,
    show_default=True,
    help="Compute the exact sensitivities ∂A11/∂ξ and ∂A22/∂η.",
)
@click.option("--json", "as_json", is_flag=True, help="Print analysis.json to stdout.")
def analyze(folder: Path, sensors: str | None, fd: bool, sensitivities: bool,
            as_json: bool) -> None:  # fmt: skip
    """Linearize the observer-based loop of the gait in FOLDER (paper §IV) at ξ0 (H = the
    actuated-coordinate selector) and the default observer η0; write FOLDER/analysis.json
    and FOLDER/analysis.npz."""
    from .report.stages import StageError
    from .report.stages import analyze as run_analyze

    start = time.perf_counter()

    def progress(message: str) -> None:
        click.echo(f"[{time.perf_counter() - start:6.1f} s] {message} ...", err=True)

    try:
        with _run_folder(folder, "analyze"):
            summary = run_analyze(
                folder, sensors=sensors, fd=fd, sensitivities=sensitivities, progress=progress
            )
    except StageError as exc:
        raise InputError(f"analyze: {exc}") from None
    if as_json:
        click.echo(json.dumps(summary, indent=2))
    else:
        for key in ("A11", "A22", "A"):
            block = summary[key]
            ev = ", ".join(_complex(re, im) for re, im in block["dominant_eigenvalues"])
            click.echo(
                f"{key:4} {block['shape'][0]}×{block['shape'][1]}  ρ = "
                f"{block['spectral_radius']:.6g}  dominant: {ev}"
            )
        click.echo(f"A21_relative_norm {summary['A21_relative_norm']:.2e}")
        click.echo(f"eig_union_error   {summary['eig_union_error']:.2e}")
        if "fd_check" in summary:
            click.echo(f"fd_check          {summary['fd_check']['relative_error']:.2e}")
        click.echo(f"total             {summary['timings']['total']:.1f} s")
    click.echo(f"wrote {folder / 'analysis.json'} and {folder / 'analysis.npz'}", err=True)


_PLAN = DesignPlan()
_METHOD = click.Choice(["bmi", "spectral"])
OMEGA = Number(0, 1000, min_open=True)
KICK = Number(0, 100, min_open=True)
#: The walk's input saturation (``control.saturation``), shared by simulate and reproduce.
SATURATION = click.option(
    "--saturation", type=Number(0, 1000), default=DEFAULT_MARGIN, show_default=True,
    help="Clip the input to each joint's torque range along the orbit ± this × the orbit's "
         "peak torque, smoothly (protects the walk from the observer's peaking; 0: no clip, "
         "the paper's loop).",
)  # fmt: skip


def _option_error(exc: ValueError) -> str:
    """A DesignPlan field's error ("h2_norm: …") as its option's ("--h2-norm: …")."""
    field, _, why = str(exc).partition(": ")
    return f"--{field.replace('_', '-')}: {why}"


class H2Inputs(click.ParamType):
    """A comma-separated list of the H2 refinement's inputs (``stabilize.H2_INPUTS``)."""

    name = "INPUTS"

    def convert(
        self, value: object, param: click.Parameter | None, ctx: click.Context | None
    ) -> tuple[str, ...]:
        from .design.stabilize import check_h2_inputs

        if isinstance(value, tuple):
            return value
        try:
            return check_h2_inputs(tuple(v.strip() for v in str(value).split(",") if v.strip()))
        except ValueError as exc:
            self.fail(str(exc).removeprefix("h2_inputs: "), param, ctx)


H2 = click.option(
    "--h2/--no-h2", default=_PLAN.h2, show_default=True,
    help="Refine the designed controller: shrink the --h2-norm (H∞ or H2) norm of "
         "the step-to-step linearization from --h2-inputs to the section deviation and the "
         "stance foot's first-instant reaction, ρ(A11) kept ≤ 0.76 (beyond the paper; "
         "before the start refinement).",
)  # fmt: skip
H2_INPUT_OPTION = click.option(
    "--h2-inputs", type=H2Inputs(), default=",".join(_PLAN.h2_inputs), show_default=True,
    help="The H2 refinement's inputs: ground (the next foothold's height) and/or state (a "
         "deviation in every direction of the section: bounds the transient growth).",
)  # fmt: skip
H2_NORM_OPTION = click.option(
    "--h2-norm", type=click.Choice(list(H2_NORMS)), default=_PLAN.h2_norm, show_default=True,
    help="The H2 refinement's norm: h2 (the mean response to random inputs) or hinf (the "
         "peak over frequencies: the worst periodic ground; --h2-inputs ground only).",
)  # fmt: skip
H2_STARTS_OPTION = click.option(
    "--h2-starts", type=click.IntRange(1, MAX_H2_STARTS), default=_PLAN.h2_starts,
    show_default=True,
    help="The H2 refinement's starts: the designed controller and spectral designs from ξ0 "
         f"+ {H2_START_SCALE} N(0, 1) (seeds 1, 2, …); the least κ is kept (1: the designed "
         "one alone).",
)  # fmt: skip
SATURATED_STEPS = saturated_steps_option(
    "Clip in the walk's first N steps only (the observer's start-up, where its peaking is; "
    "all: every step)."
)


@cli.command()
@click.argument("folder", type=click.Path(path_type=Path))
@click.option("--controller/--no-controller", default=True, show_default=True)
@click.option("--observer/--no-observer", default=True, show_default=True)
@click.option("--controller-method", type=_METHOD, default=None,
              help=f"Controller steps: BMI (the paper's §V) or direct spectral-radius steps "
                   f"[default: {_PLAN.controller_method}; resuming: the saved one].")  # fmt: skip
@click.option("--observer-method", type=_METHOD, default=None,
              help=f"Observer steps [default: {_PLAN.observer_method}; resuming: the saved "
                   "one].")  # fmt: skip
@click.option("--transient/--no-transient", default=_PLAN.transient, show_default=True,
              help="Then refine the observer's first-step kick κ, ρ(A22) kept ≤ 0.0053 "
                   "(beyond the paper).")  # fmt: skip
@click.option("--start/--no-start", default=_PLAN.start, show_default=True,
              help="Refine the designed controller's first torque so that fewer initial "
                   "estimation errors break the stance foot's contact at t = 0⁺, ρ(A11) kept "
                   "≤ 0.76 (beyond the paper; before the transient refinement).")  # fmt: skip
@H2
@H2_INPUT_OPTION
@H2_NORM_OPTION
@H2_STARTS_OPTION
@click.option("--kick-target", type=KICK, default=_PLAN.kick_target, show_default=True,
              help="Target κ = ‖K E‖ of the transient refinement.")  # fmt: skip
@click.option("--kick-directions", type=click.Choice(["paper", "velocity"]),
              default=_PLAN.kick_directions, show_default=True,
              help="E of κ: the paper's (velocity errors ∝ q̇*(0⁺)) or the robustness "
                   "study's (every velocity direction at the paper's error norm).")  # fmt: skip
@click.option("--kick-norm", type=click.Choice(["frobenius", "spectral"]),
              default=_PLAN.kick_norm, show_default=True,
              help="κ's norm: Frobenius (RMS over E's columns) or spectral (worst "
                   "case).")  # fmt: skip
@click.option("--kick-horizon", type=click.IntRange(0, MAX_HORIZON),
              default=_PLAN.kick_horizon, show_default=True,
              help="Follow the kick through this many steps of the designed A11 (κ = the "
                   "walk's first-order section errors; 0: the first step's alone).")  # fmt: skip
@click.option("--resume", is_flag=True, help="Continue the unfinished parts of FOLDER/design.json.")
@click.option("--max-iter", type=click.IntRange(1, 10_000), default=None,
              help=f"Iteration cap of every part [default: controller "
                   f"{_PLAN.max_iter_controller}, observer {_PLAN.max_iter_observer}, "
                   f"transient {_PLAN.max_iter_transient}, start "
                   f"{_PLAN.max_iter_start}, h2 {_PLAN.max_iter_h2}].")  # fmt: skip
@click.option("--max-growth", type=Number(1, 1e12), default=None,
              help="Reject stable steps whose max‖Aᵏ‖ exceeds this (robustness).")  # fmt: skip
@click.option("--omega", type=OMEGA, default=None,
              help=f"ω of the initial observer gain η0 (see control.default_gain) [default: "
                   f"the saved one, else {_PLAN.omega:g}].")  # fmt: skip
@click.option("--sensors", default=None,
              help="Sensor set of the observer: the model's or the folder's own "
                   "(sensor_sets.toml) [default: the saved design's, else the model's "
                   "first].")  # fmt: skip
def design(folder: Path, controller: bool, observer: bool, controller_method: str | None,
           observer_method: str | None, transient: bool, start: bool, h2: bool,
           h2_inputs: tuple, h2_norm: str, h2_starts: int, kick_target: float,
           kick_directions: KickDirections,
           kick_norm: KickNormName, kick_horizon: int, resume: bool,
           max_iter: int | None, max_growth: float | None, omega: float | None,
           sensors: str | None) -> None:  # fmt: skip
    """Design stabilizing virtual constraints (A11) and observer (A22) for the gait in
    FOLDER, and refine the controller against uneven ground, with the defaults of
    ``reproduce``;
    checkpoint FOLDER/design.json and design.npz after every iteration.

    Finished parts that this run does not redesign are kept when still valid (same gait;
    for the observer, the same ω); a finished part that is replaced is named on stderr."""
    from .design.runs import DesignFileError, DesignRun, iteration_line, part_line, run_plan
    from .gait.files import GaitFileError

    parts = tuple(p for p, on in (("controller", controller), ("observer", observer)) if on)
    if not parts and not transient:
        raise InputError(
            "design: nothing to do (--no-controller, --no-observer, --no-transient; --h2 and "
            "--start refine the controller's design and run with it)"
        )
    caps = {} if max_iter is None else dict.fromkeys(
        ("max_iter_controller", "max_iter_observer", "max_iter_transient", "max_iter_start",
         "max_iter_h2"),
        max_iter,
    )  # fmt: skip
    with _run_folder(folder, "design"):
        try:
            run = DesignRun.open(
                folder, sensors=sensors, resume=resume, omega=omega,
                notify=lambda m: click.echo(f"design: {m}", err=True),
            )  # fmt: skip
        except (GaitFileError, ModelError, DesignFileError) as exc:
            raise InputError(f"design: {exc}") from None

        def saved_method(part: str) -> str:
            record = run.record.get(part)
            return record["method"] if resume and record else _PLAN.method(part)

        def done(part: str, record: dict | None) -> None:  # None: the part was skipped
            if record is not None:
                click.echo(part_line(part, record))

        try:
            plan = DesignPlan(
                controller_method=controller_method or saved_method("controller"),
                observer_method=observer_method or saved_method("observer"),
                omega=run.record["omega"], transient=transient, kick_target=kick_target,
                kick_directions=kick_directions, kick_norm=kick_norm,
                kick_horizon=kick_horizon, max_growth=max_growth, start=start, h2=h2,
                h2_inputs=h2_inputs, h2_norm=h2_norm,  # type: ignore[arg-type]
                h2_starts=h2_starts, **caps,
            )  # fmt: skip
        except ValueError as exc:
            raise InputError(f"design: {_option_error(exc)}") from None
        run_plan(
            run, plan, parts,
            progress=lambda part, it: click.echo(iteration_line(part, it), err=True),
            done=done,
        )  # fmt: skip
    click.echo(f"wrote {folder / 'design.json'} and {folder / 'design.npz'}", err=True)


@cli.command()
@click.argument("folder", type=click.Path(path_type=Path))
@click.option("--steps", type=click.IntRange(1, MAX_STEPS), default=100, show_default=True)
@click.option(
    "--velocity-error",
    type=Number(0, 10, max_open=True),
    default=0.9,
    show_default=True,
    help="Initial error of the velocity estimates, as a fraction.",
)
@click.option(
    "--initial", is_flag=True, help="Use ξ0 and η0 instead of FOLDER/design.npz (no design needed)."
)
@click.option(
    "--sensors", default=None, help="Sensor set [default: the design's]; another one is refused."
)
@SATURATION
@SATURATED_STEPS
@click.option("--json", "as_json", is_flag=True, help="Print simulation.json to stdout.")
def simulate(folder: Path, steps: int, velocity_error: float, initial: bool,
             sensors: str | None, saturation: float, saturated_steps: int | None,
             as_json: bool) -> None:  # fmt: skip
    """Walk STEPS steps with the observer-based controller from the start of a stance phase,
    the velocity estimates off by VELOCITY-ERROR; write FOLDER/simulation.json and
    FOLDER/simulation.npz."""
    from .report.stages import StageError
    from .report.stages import simulate as run_simulate

    try:
        with _run_folder(folder, "simulate"):
            summary, result = run_simulate(
                folder, steps=steps, velocity_error=velocity_error, initial=initial,
                sensors=sensors, saturation=saturation, saturated_steps=saturated_steps,
                notify=lambda m: click.echo(f"simulate: {m}", err=True),
                progress=lambda w: _walk_progress(w, steps),
            )  # fmt: skip
    except StageError as exc:
        raise InputError(f"simulate: {exc}") from None
    if as_json:
        click.echo(json.dumps(summary, indent=2))
    else:
        sec, est = result.section_error, result.estimation_error
        click.echo(
            f"steps            {result.steps}{'  FELL: ' + result.fall if result.fell else ''}"
        )
        if sec:
            click.echo(f"section error    {sec[0]:.3e} (step 1) → {sec[-1]:.3e} (step {len(sec)})")
            click.echo(
                f"estimation error {result.initial_estimation_error:.3e} (t = 0), {est[0]:.3e} "
                f"(step 1) → {est[-1]:.3e} (step {len(est)})"
            )
    click.echo(f"wrote {folder / 'simulation.json'} and {folder / 'simulation.npz'}", err=True)
    if result.fell:
        raise click.ClickException(f"the robot fell at {result.fall}")


def _walk_progress(walk: Walk, steps: int) -> None:
    if walk.steps % 10 == 0 or walk.steps == steps:
        click.echo(
            f"step {walk.steps}/{steps}: section error {walk.section_error[-1]:.3e}, "
            f"estimation error {walk.estimation_error[-1]:.3e}",
            err=True,
        )


@cli.command()
@click.argument("folder", type=click.Path(path_type=Path))
def report(folder: Path) -> None:
    """Write the figures, walk.gif, summary.json and report.html of FOLDER from the stages
    it holds (a gait at least); every file is checked before anything is written."""
    from .report.stages import StageError
    from .report.stages import report as run_report

    try:
        with _run_folder(folder, "report"):
            run_report(folder)
    except StageError as exc:
        raise InputError(f"report: {exc}") from None
    click.echo(f"report     {(folder / 'report.html').resolve()}")


@cli.command()
@click.option(
    "--out",
    type=click.Path(file_okay=False, path_type=Path),
    default=None,
    help="Run folder (default: results/MODEL); finished stages in it are reused.",
)
@click.option("--model", "model_name", default="humanoid3d", show_default=True,
              help="A model with a shipped reference gait, or a robot file (.toml, .urdf) "
                   "whose gait is designed first.")  # fmt: skip
@click.option("--quick", is_flag=True, help="Reduced path: fewer iterations and steps (CI).")
@click.option(
    "--controller-method",
    type=_METHOD,
    default=_PLAN.controller_method,
    show_default=True,
    help="Controller design steps (see `hybridstab design`).",
)
@click.option("--observer-method", type=_METHOD, default=_PLAN.observer_method,
              show_default=True, help="Observer design steps.")  # fmt: skip
@click.option("--omega", type=OMEGA, default=_PLAN.omega, show_default=True,
              help="ω of the initial observer gain η0 (200: fast, already stable, the robust "
                   "default with --saturation; 20: unstable, the paper's start, designed by "
                   "the BMI).")  # fmt: skip
@click.option(
    "--transient/--no-transient",
    default=_PLAN.transient,
    show_default=True,
    help="Then refine the designed observer's first-step kick κ (beyond the paper).",
)
@click.option("--start/--no-start", default=_PLAN.start, show_default=True,
              help="Refine the designed controller's first torque so that fewer initial "
                   "estimation errors break the stance foot's contact at t = 0⁺, ρ(A11) kept "
                   "≤ 0.76 (beyond the paper; before the transient refinement).")  # fmt: skip
@H2
@H2_INPUT_OPTION
@H2_NORM_OPTION
@H2_STARTS_OPTION
@click.option("--kick-target", type=KICK, default=_PLAN.kick_target, show_default=True,
              help="Target κ = ‖K E‖_F of the transient refinement.")  # fmt: skip
@click.option("--steps", type=click.IntRange(1, MAX_STEPS), default=100, show_default=True)
@click.option("--velocity-error", type=Number(0, 10, max_open=True), default=0.9,
              show_default=True)  # fmt: skip
@SATURATION
@SATURATED_STEPS
@click.option("--robustness", is_flag=True,
              help="Also run a small robustness study (random estimation-error directions; "
                   "`hybridstab robustness` runs bigger ones) and report it.")  # fmt: skip
@click.option("--sensors", default=None,
              help="Sensor set of the observer: the model's, or one of the run folder's "
                   "sensor_sets.toml (as `hybridstab sensors` writes) [default: the "
                   "model's first].")  # fmt: skip
def reproduce(out: Path | None, model_name: str, quick: bool, controller_method: str,
              observer_method: str, omega: float, transient: bool, start: bool,
              h2: bool, h2_inputs: tuple, h2_norm: str, h2_starts: int, kick_target: float,
              steps: int, velocity_error: float, saturation: float,
              saturated_steps: int | None, robustness: bool,
              sensors: str | None) -> None:  # fmt: skip
    """The paper's experiment in one command: gait → analyze → design → simulate → report.

    Writes every stage's files, the figures, walk.gif, summary.json and a self-contained
    report.html into the run folder; stages whose inputs and outputs did not change are
    reused."""
    from .report.reproduce import Options, Reproduction
    from .report.results import ResultsError
    from .report.stages import StageComputationError, StageError

    folder = out if out is not None else Path("results") / Path(model_name).stem
    try:
        plan = DesignPlan(controller_method=controller_method, observer_method=observer_method,
                          omega=omega, transient=transient, kick_target=kick_target, start=start,
                          h2=h2, h2_inputs=h2_inputs, h2_norm=h2_norm,  # type: ignore[arg-type]
                          h2_starts=h2_starts)
    except ValueError as exc:
        raise InputError(f"reproduce: {_option_error(exc)}") from None
    options = Options(model=model_name, quick=quick, design=plan, steps=steps,
                      velocity_error=velocity_error, saturation=saturation,
                      saturated_steps=saturated_steps, robustness=robustness,
                      sensors=sensors)  # fmt: skip
    began = time.perf_counter()

    def progress(message: str) -> None:
        click.echo(f"[{time.perf_counter() - began:7.1f} s] {message}", err=True)

    try:
        summary = Reproduction(folder, options, progress).run()
    except (StageError, ResultsError) as exc:
        raise InputError(f"reproduce: {exc}") from None
    except StageComputationError as exc:
        raise click.ClickException(f"reproduce: {exc}") from None
    for part in ("controller", "observer"):
        p = summary.get(part)
        if p:
            paper = p["paper"]
            click.echo(
                f"{part:10} ρ {p['rho_initial']:.6g} → {p['rho_final']:.6g} in "
                f"{p['iterations']} iterations (target {p['target']}: "
                f"{'met' if p['met'] else 'not met'}; paper {paper['rho_initial']} → "
                f"{paper['rho_final']} in {paper['iterations']})"
            )
    h2_part = summary.get("h2")
    if h2_part:
        norms = h2_part["norms"]
        click.echo(
            f"h2         κ {h2_part['kick_initial']:.4g} → {h2_part['kick_final']:.4g} in "
            f"{h2_part['iterations']} iterations{kept_start(h2_part)}, ρ(A11) "
            f"{h2_part['rho_final']:.4g}, max‖A11ᵏ‖ "
            f"{norms.get('transient_growth', float('nan')):.4g} "
            f"({'H∞' if h2_part.get('norm') == 'hinf' else 'H2'} of "
            f"{','.join(h2_part['inputs'])} → section and first reaction; "
            f"{h2_part['finished']})"
        )
    st = summary.get("start")
    if st:
        click.echo(
            f"start      κ {st['kick_initial']:.4g} → {st['kick_final']:.4g} in "
            f"{st['iterations']} iterations, ρ(A11) {st['rho_final']:.4g} (contact excess "
            f"at t = 0⁺ over {st['errors']} velocity errors; {st['finished']})"
        )
    tr = summary.get("transient")
    if tr:
        click.echo(
            f"transient  κ {tr['kick_initial']:.4g} → {tr['kick_final']:.4g} in "
            f"{tr['iterations']} iterations, ρ(A22) {tr['rho_final']:.3g} (target κ "
            f"{tr['kick_target']}: {'met' if tr['met'] else 'not met'})"
        )
    sim = summary.get("simulation")
    if sim and sim["section_error"]:
        sec, est = sim["section_error"], sim["estimation_error"]
        click.echo(
            f"walk       {sim['steps']} of {sim['requested_steps']} steps; section error "
            f"{sec[0]:.3e} → {sec[-1]:.3e}; estimation error {sim['initial_estimation_error']:.3e} "
            f"(t = 0) → {est[-1]:.3e}" + (f"; FELL at {sim['fall']}" if sim["fell"] else "")
        )
    for row in (summary.get("robustness") or {}).get("results", []):
        click.echo(
            f"robustness {row['family']} {row['magnitude']:g}: {row['successes']}/"
            f"{row['walked']} walked {summary['robustness']['settings']['steps']} steps"
        )
    click.echo(f"report     {(folder / 'report.html').resolve()}")
    click.echo(f"total      {time.perf_counter() - began:.1f} s")
    if sim and sim["fell"]:
        raise click.ClickException(f"the report is written, but the robot fell at {sim['fall']}")


def _complex(re: float, im: float) -> str:
    return f"{re:.4f}" if im == 0 else f"{re:.4f}{'+' if im > 0 else '−'}{abs(im):.4f}i"


@cli.group()
def model() -> None:
    """Inspect, export and import robot models."""


def _load_model(name: str) -> models.PassiveWalker | models.Robot:
    try:
        return models.load(name)
    except ValueError as exc:
        raise InputError(str(exc)) from None


@model.command("list")
def model_list() -> None:
    """List the shipped models."""
    for name in models.MODELS:
        click.echo(f"{name:16} passive  {models.MODELS[name].summary}")
    for name in models.ROBOTS:
        click.echo(f"{name:16} robot    {models.robot_description(name).summary}")


def _robot_summary(robot: models.Robot) -> dict:
    desc = robot.desc
    return {
        "model": desc.name,
        "summary": desc.summary,
        "source": desc.source,
        "dof": robot.nq,
        "states": robot.n,
        "actuators": robot.m,
        "coordinates": list(desc.coordinates),
        "actuated": list(desc.actuated),
        "masses": {link.name: link.mass for link in desc.links if link.mass > 0},
        "total_mass": desc.total_mass,
        "sensor_sets": {k: len(v) for k, v in desc.sensors.items()},
    }


@model.command("show")
@click.argument("name")
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object.")
def model_show(name: str, as_json: bool) -> None:
    """Show a model's coordinates, actuators and masses."""
    loaded = _load_model(name)
    if isinstance(loaded, models.PassiveWalker):
        info = {
            "model": loaded.name,
            "summary": models.spec(name).summary,
            "parameters": dict(loaded.parameters),
            "states": loaded.system.n,
            "state_names": list(loaded.system.state_names),
        }
    else:
        info = _robot_summary(loaded)
    if as_json:
        click.echo(json.dumps(info))
        return
    for key, value in info.items():
        if isinstance(value, dict):
            value = ", ".join(
                f"{k} = {v:g}" if isinstance(v, float) else f"{k} = {v}" for k, v in value.items()
            )
        elif isinstance(value, list):
            value = ", ".join(map(str, value))
        elif isinstance(value, float):
            value = f"{value:g}"
        click.echo(f"{key:12} {value}")


@model.command("export-urdf")
@click.argument("name")
@click.argument("file", type=click.Path(dir_okay=False, path_type=Path))
def model_export_urdf(name: str, file: Path) -> None:
    """Write a robot's URDF (base as explicit virtual joints) to FILE."""
    loaded = _load_model(name)
    if not isinstance(loaded, models.Robot):
        raise InputError(f"export-urdf: {loaded.name} is a point-mass walker with no URDF")
    target = file.resolve()
    if not target.parent.is_dir():
        raise InputError(f"export-urdf: {file}: the folder {target.parent} does not exist")
    try:
        write_text(target, loaded.to_urdf())
    except OSError as exc:
        raise InputError(f"export-urdf: cannot write {file}: {exc.strerror or exc}") from None
    click.echo(f"wrote {file}")


@model.command("import")
@click.argument("urdf", type=click.Path(dir_okay=False, path_type=Path))
@click.option("--stance-foot", default=None, metavar="FRAME[:x,y,z]",
              help="Link or frame of the stance foot, with an offset in its frame "
                   "[default: the lowest leaf at y > 0].")  # fmt: skip
@click.option(
    "--swing-foot",
    default=None,
    metavar="FRAME[:x,y,z]",
    help="Link or frame of the swing foot [default: the lowest leaf at y < 0].",
)
@click.option("--imu", "imus", multiple=True, metavar="LINK",
              help="A link whose IMU (yaw, roll, pitch) the sensor set has; repeat "
                   "[default: the base and the legs' massive links].")  # fmt: skip
@click.option(
    "--base",
    type=click.Choice(["floating", "planar"]),
    default=None,
    help="Base coordinates [default: the URDF's base chain, else floating].",
)
@click.option("--name", default=None, help="Model name [default: the URDF robot's].")
@click.option("--mirror", default="auto", metavar="auto|FILE.toml",
              help="The impact's relabelling: inferred from the joint axes, or the [relabel] "
                   "table of FILE.toml (in the imported coordinates' names).")  # fmt: skip
@click.option("--out", type=click.Path(dir_okay=False, path_type=Path), required=True,
              help="The robot file (.toml) to write.")  # fmt: skip
def model_import(urdf: Path, stance_foot: str | None, swing_foot: str | None,
                 imus: tuple[str, ...], base: str | None, name: str | None, mirror: str,
                 out: Path) -> None:  # fmt: skip
    """Import a biped's URDF as a robot file: the legs to the two feet become the model's
    joints (named by role), other joints are frozen, the impact's mirror relabelling and
    an IMU sensor set are inferred (see hybridstab.models.importer)."""
    from .models.description import to_toml
    from .models.importer import import_urdf

    if out.suffix.lower() != ".toml":
        raise InputError(f"model import: --out {out}: expected a file name ending in .toml")
    table = None if mirror == "auto" else _relabel_table(Path(mirror))
    imported = import_urdf(urdf, stance_foot=stance_foot, swing_foot=swing_foot,
                           imu=imus or None, base=base, name=name, mirror=table)  # fmt: skip
    desc = imported.description
    renamed = ", ".join(
        f"{new} = {'-' if imported.signs[new] < 0 else ''}{old}"
        for new, old in imported.renamed.items()
    )
    header = (
        f"Imported by `hybridstab model import` from {urdf.name}.\n"
        f"Coordinates from the URDF's joints: {renamed}.\n"
        f"Frozen at zero (not on a leg): {', '.join(imported.frozen) or 'none'}."
    )
    target = out.resolve()
    if not target.parent.is_dir():
        raise InputError(f"model import: {out}: the folder {target.parent} does not exist")
    try:
        write_text(target, to_toml(desc, header))
    except OSError as exc:
        raise InputError(f"model import: cannot write {out}: {exc.strerror or exc}") from None
    click.echo(f"joints     {renamed}")
    click.echo(f"frozen     {', '.join(imported.frozen) or 'none'}")
    click.echo(f"robot      {desc.name}: {len(desc.coordinates)} coordinates, "
               f"{len(desc.actuated)} actuated, {desc.total_mass:.4g} kg")  # fmt: skip
    click.echo(f"wrote {out}")


cli.add_command(robustness)
cli.add_command(sensors)


def _relabel_table(path: Path) -> dict[str, str]:
    """The ``[relabel]`` table of a TOML file, for ``model import --mirror``."""
    import tomllib

    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
        raise InputError(f"--mirror {path}: expected a readable TOML file ({exc})") from None
    table = data.get("relabel")
    if not isinstance(table, dict) or not all(isinstance(v, str) for v in table.values()):
        raise InputError(f"--mirror {path}: relabel: expected a table of coordinate = "
                         '"[-]coordinate"')  # fmt: skip
    return table


def _interrupt(signum: int, frame: FrameType | None) -> None:
    INTERRUPT.set()  # code that swallows the exception still ends with status 130
    raise Interrupted


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``hybridstab`` console script: every error is one line on stderr,
    exit status 2 for bad input, 1 for a failed computation, 130 for SIGINT."""
    # An inherited SIG_IGN (a background job of a script) stays ignored.
    INTERRUPT.clear()
    ignored = signal.getsignal(signal.SIGINT) == signal.SIG_IGN
    previous = (
        signal.getsignal(signal.SIGINT) if ignored else signal.signal(signal.SIGINT, _interrupt)
    )
    try:
        status = _run(argv)
    finally:
        signal.signal(signal.SIGINT, previous)
    if INTERRUPT.is_set():
        click.echo("hybridstab: interrupted", err=True)
        return 130
    return status


def _run(argv: list[str] | None) -> int:
    try:
        cli.main(args=argv, prog_name="hybridstab", standalone_mode=False)
    except BaseException as exc:
        if INTERRUPT.is_set() or isinstance(exc, Interrupted):
            return 130  # whatever the interrupted code made of it; main says so
        return _report(exc)
    return 0


def _report(exc: BaseException) -> int:
    """One line on stderr for ``exc`` and the exit status; other errors keep their
    traceback (they are bugs)."""
    if isinstance(exc, click.exceptions.Exit):
        return exc.exit_code
    if isinstance(exc, click.exceptions.Abort):  # end of input at a prompt
        click.echo("hybridstab: aborted", err=True)
        return 1
    if isinstance(exc, click.exceptions.NoArgsIsHelpError):
        click.echo(exc.format_message())
        return 0
    if isinstance(exc, click.ClickException):
        click.echo(f"hybridstab: error: {exc.format_message()}", err=True)
        return 2 if isinstance(exc, click.UsageError) else exc.exit_code
    if isinstance(exc, FileFormatError | FolderError | ModelError | ControlError):
        click.echo(f"hybridstab: error: {_one_line(exc)}", err=True)
        return 2
    if isinstance(exc, ShootingError | SimulationError):
        click.echo(f"hybridstab: failed: {_one_line(exc)}", err=True)
        return 1
    if isinstance(exc, Exception) and type(exc).__module__.startswith("hybridstab."):
        click.echo(f"hybridstab: failed: {type(exc).__name__}: {_one_line(exc)}", err=True)
        return 1
    raise exc


def _one_line(exc: BaseException) -> str:
    return " ".join(str(exc).split()) or type(exc).__name__


if __name__ == "__main__":
    sys.exit(main())
