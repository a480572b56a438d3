"""Command-line interface.

* ``hybridstab orbit MODEL [--set NAME=VALUE ...] [--json]`` — passive period-one orbits;
* ``hybridstab model list | show NAME [--json] | export-urdf NAME FILE`` — shipped models;
* ``hybridstab gait MODEL --out DIR [--speed V] [--intervals N] [--seed S]`` — gait design;
* ``hybridstab analyze DIR [--json] [--no-fd] [--no-sensitivities]`` — A11, A22, the
  augmented Poincaré Jacobian and the separation check for a gait folder;
* ``hybridstab design DIR [--no-controller] [--no-observer] [--resume]`` — the iterative
  BMI design of the controller ξ and the observer η (seed §V–VI);
* ``hybridstab simulate DIR [--steps N] [--velocity-error 0.9] [--json]`` — the
  observer-based walk with the designed (ξ, η);
* ``hybridstab reproduce [--out DIR] [--model M] [--quick]`` — all of the above on a shipped
  gait, then figures, an animation, ``summary.json`` and ``report.html``.

Errors are one line on stderr: exit status 2 for bad usage or input (unknown model or
parameter, malformed value), 1 when a computation fails (no periodic orbit found, fall).
"""

from __future__ import annotations

import json
import os
import sys
import tempfile
import time
from pathlib import Path

import click
import numpy as np

from . import __version__, models
from .gait.collocation import GaitSpec
from .hybrid import ShootingError, SimulationError, find_periodic_orbit, poincare_jacobian


class InputError(click.UsageError):
    """Bad input named by the user; reported as one line with exit status 2."""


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

    The fixed point is the pre-impact state x* on the guard S (seed §IV-B); the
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
@click.option("--speed", type=float, default=0.6, show_default=True, help="Walking speed (m/s).")
@click.option("--out", type=click.Path(file_okay=False, path_type=Path), required=True)
@click.option(
    "--intervals", type=int, default=16, show_default=True, help="First collocation mesh."
)
@click.option(
    "--refine/--no-refine",
    default=True,
    show_default=True,
    help="Refine the mesh 1.5× at a time until the CMT estimate changes by < --cmt-tol.",
)
@click.option("--cmt-tol", type=float, default=0.01, show_default=True)
@click.option(
    "--cost",
    type=click.Choice(["cmt", "torque"]),
    default="cmt",
    show_default=True,
    help="CMT with torque and torque-rate regularization, or mean squared torque alone.",
)
@click.option(
    "--regularization",
    type=float,
    default=GaitSpec.regularization,
    show_default=True,
    help="Weight of the mean squared torque in the CMT cost.",
)
@click.option(
    "--smoothing",
    type=float,
    default=GaitSpec.smoothing,
    show_default=True,
    help="Weight of the mean squared torque rate in the CMT cost.",
)
@click.option("--seed", type=int, default=0, show_default=True, help="Initial-guess seed.")
@click.option("--json", "as_json", is_flag=True, help="Print the figures as one JSON object.")
def gait(
    model_name: str,
    speed: float,
    out: Path,
    intervals: int,
    refine: bool,
    cmt_tol: float,
    cost: str,
    regularization: float,
    smoothing: float,
    seed: int,
    as_json: bool,
) -> None:
    """Design a periodic gait for MODEL and write OUT/gait.json and OUT/gait.npz.

    Trajectory optimization (IPOPT) with mesh refinement, then the exact orbit of a
    virtual-constraint controller by Newton shooting; every reported figure is computed on
    that orbit.
    """
    from .gait import design_refined, design_step, exact_orbit, orbit_figures
    from .gait.collocation import MeshLevel
    from .gait.files import save_gait

    robot = _load_model(model_name)
    if not isinstance(robot, models.Robot):
        raise InputError(f"gait: {model_name} is a passive walker; use `hybridstab orbit`")
    if not 0 < cmt_tol < 1:
        raise InputError(f"gait: --cmt-tol: expected a fraction in (0, 1), got {cmt_tol}")
    try:
        spec = GaitSpec(
            speed=speed, intervals=intervals, cost=cost, regularization=regularization,
            smoothing=smoothing,
        )  # fmt: skip
    except ValueError as exc:
        raise InputError(str(exc)) from None
    click.echo(
        f"[1/3] optimizing one step of {robot.desc.name} at {speed} m/s (IPOPT) ...", err=True
    )

    def report(level: MeshLevel) -> None:
        click.echo(
            f"      {level.intervals} intervals: {level.iterations} iterations, "
            f"{level.seconds:.1f} s; estimated CMT {level.cmt_estimate:.4f}",
            err=True,
        )

    try:
        if refine:
            step, mesh = design_refined(robot, spec, seed=seed, cmt_tol=cmt_tol, progress=report)
        else:
            step = design_step(robot, spec, seed=seed)
            mesh = [MeshLevel.of(step)]
            report(mesh[0])
    except RuntimeError as exc:
        raise click.ClickException(str(exc)) from None
    click.echo(
        "[2/3] exact orbit of the virtual-constraint controller (Newton shooting) ...", err=True
    )
    start = time.perf_counter()
    try:
        exact = exact_orbit(robot, step)
    except (ShootingError, SimulationError) as exc:
        raise click.ClickException(
            f"the optimized gait is not close to a periodic orbit of its controller ({exc}); "
            "try more --intervals or another --seed"
        ) from None
    click.echo(
        f"      residual {exact.orbit.residual:.1e} after {exact.orbit.iterations} Newton "
        f"steps, {time.perf_counter() - start:.1f} s",
        err=True,
    )
    click.echo("[3/3] figures on the exact orbit ...", err=True)
    start = time.perf_counter()
    figures = orbit_figures(robot, exact)
    click.echo(f"      {time.perf_counter() - start:.1f} s", err=True)
    save_gait(out, robot, step, exact, figures, seed=seed, mesh=mesh)
    if as_json:
        click.echo(json.dumps(figures))
    else:
        for key, value in figures.items():
            click.echo(f"{key:30} {value:.6g}")
    click.echo(f"wrote {out / 'gait.json'} and {out / 'gait.npz'}", err=True)


@cli.command()
@click.argument("folder", type=click.Path(path_type=Path))
@click.option("--sensors", default=None, help="Sensor set of the model (default: its first).")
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
    """Linearize the observer-based loop of the gait in FOLDER (seed §IV) at ξ0 (H = the
    actuated-coordinate selector) and the default observer η0; write FOLDER/analysis.json
    and FOLDER/analysis.npz."""
    from .report.stages import StageError
    from .report.stages import analyze as run_analyze

    start = time.perf_counter()

    def progress(message: str) -> None:
        click.echo(f"[{time.perf_counter() - start:6.1f} s] {message} ...", err=True)

    try:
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


@cli.command()
@click.argument("folder", type=click.Path(path_type=Path))
@click.option("--controller/--no-controller", default=True, show_default=True)
@click.option("--observer/--no-observer", default=True, show_default=True)
@click.option(
    "--method",
    type=click.Choice(["bmi", "spectral"]),
    default="bmi",
    show_default=True,
    help="BMI steps (seed §V) or direct spectral-radius steps.",
)
@click.option("--resume", is_flag=True, help="Continue from FOLDER/design.json.")
@click.option("--max-iter", type=int, default=None, help="Iteration cap per design.")
@click.option(
    "--max-growth",
    type=float,
    default=None,
    help="Reject stable steps whose max‖Aᵏ‖ exceeds this (robustness).",
)
@click.option(
    "--omega",
    type=float,
    default=20.0,
    show_default=True,
    help="ω of the initial observer gain η0 (see control.default_gain).",
)
@click.option(
    "--kick-target",
    type=float,
    default=None,
    help="Then refine the observer's first-step kick κ to this target, ρ(A22) ≤ 0.0053 "
    "(beyond the seed; reproduce uses 0.2).",
)
@click.option("--sensors", default=None, help="Sensor set of the model (default: its first).")
def design(folder: Path, controller: bool, observer: bool, method: str, resume: bool,
           max_iter: int | None, max_growth: float | None, omega: float,
           kick_target: float | None, sensors: str | None) -> None:  # fmt: skip
    """Design stabilizing virtual constraints (A11) and observer (A22) for the gait in
    FOLDER by the iterative BMI algorithm; checkpoint FOLDER/design.json and design.npz
    after every iteration."""
    from .design.runs import DesignFileError, DesignRun
    from .design.stabilize import OBSERVER_TARGET
    from .gait.files import GaitFileError
    from .models.description import DescriptionError

    try:
        run = DesignRun.open(folder, sensors=sensors, resume=resume, omega=omega, method=method)
    except (GaitFileError, DescriptionError, DesignFileError) as exc:
        raise InputError(str(exc)) from None

    def show(part: str, it) -> None:
        flag = "accepted" if it.accepted else "rejected"
        cert = "" if it.certificate_min_eig is None else f" cert {it.certificate_min_eig:.1e}"
        click.echo(
            f"{part:10} {it.index:3d}  ρ {it.rho:<11.6g} trial {it.rho_trial:<11.6g} "
            f"predicted {it.rho_predicted:<11.6g} |Δc| {it.step_norm:.3f} r {it.radius:.3f} "
            f"{flag}{cert}  {sum(it.seconds.values()):.1f} s {it.note[:60]}",
            err=True,
        )

    parts = [p for p, on in (("controller", controller), ("observer", observer)) if on]
    if not parts and kick_target is None:
        raise InputError("design: nothing to do (--no-controller and --no-observer)")
    if kick_target is not None and not kick_target > 0:
        raise InputError(f"design: --kick-target: expected a positive number, got {kick_target}")
    for part in parts:
        result = run.design(
            part, max_iter=max_iter, max_growth=max_growth, progress=lambda it, p=part: show(p, it)
        )
        click.echo(
            f"{part:10} ρ {result['rho_initial']:.6g} → {result['rho_final']:.6g} in "
            f"{len(result['iterations'])} iterations ({result['finished']})"
        )
    if kick_target is not None:
        A22 = run.lin.observer(run.gain(), sensitivities=False).A22
        if np.abs(np.linalg.eigvals(A22)).max() > OBSERVER_TARGET:
            raise InputError(
                f"design: --kick-target needs an observer with ρ(A22) ≤ {OBSERVER_TARGET} first"
            )

        def show_kick(it) -> None:
            flag = "accepted" if it.accepted else "rejected"
            click.echo(
                f"transient  {it.index:3d}  κ {it.kick:<11.6g} trial {it.kick_trial:<11.6g} "
                f"predicted {it.kick_predicted:<11.6g} ρ(A22) {it.rho:.3g} r {it.radius:.3f} "
                f"{flag}  {sum(it.seconds.values()):.1f} s {it.note[:60]}",
                err=True,
            )

        tr = run.design_transient(target=kick_target, max_iter=max_iter or 16, progress=show_kick)
        click.echo(
            f"transient  κ {tr['kick_initial']:.6g} → {tr['kick_final']:.6g} in "
            f"{len(tr['iterations'])} iterations, ρ(A22) {tr['rho_final']:.3g} ({tr['finished']})"
        )
    sep = run.separation_check()
    click.echo(
        f"separation at the final (ξ, η): ‖A21‖/‖A‖ = {sep['A21_relative_norm']:.1e}, "
        f"eig error {sep['eig_union_error']:.1e}"
    )
    click.echo(f"wrote {folder / 'design.json'} and {folder / 'design.npz'}", err=True)


@cli.command()
@click.argument("folder", type=click.Path(path_type=Path))
@click.option("--steps", type=int, default=100, show_default=True)
@click.option(
    "--velocity-error",
    type=float,
    default=0.9,
    show_default=True,
    help="Initial error of the velocity estimates, as a fraction.",
)
@click.option(
    "--initial", is_flag=True, help="Use ξ0 and η0 instead of FOLDER/design.npz (no design needed)."
)
@click.option("--sensors", default=None, help="Sensor set of the model (default: its first).")
@click.option("--json", "as_json", is_flag=True, help="Print simulation.json to stdout.")
def simulate(folder: Path, steps: int, velocity_error: float, initial: bool,
             sensors: str | None, as_json: bool) -> None:  # fmt: skip
    """Walk STEPS steps with the observer-based controller from the start of a stance phase,
    the velocity estimates off by VELOCITY-ERROR; write FOLDER/simulation.json and
    FOLDER/simulation.npz."""
    from .report.stages import StageError
    from .report.stages import simulate as run_simulate

    click.echo(f"walking {steps} steps ...", err=True)
    try:
        summary, result = run_simulate(
            folder, steps=steps, velocity_error=velocity_error, initial=initial, sensors=sensors
        )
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


@cli.command()
@click.option(
    "--out",
    type=click.Path(file_okay=False, path_type=Path),
    default=None,
    help="Run folder (default: results/MODEL); finished stages in it are reused.",
)
@click.option("--model", "model_name", default="humanoid3d", show_default=True,
              help="A model with a shipped reference gait.")  # fmt: skip
@click.option("--quick", is_flag=True, help="Reduced path: fewer iterations and steps (CI).")
@click.option(
    "--controller-method",
    type=click.Choice(["bmi", "spectral"]),
    default="spectral",
    show_default=True,
    help="Controller design steps (see `hybridstab design`).",
)
@click.option("--observer-method", type=click.Choice(["bmi", "spectral"]), default="bmi",
              show_default=True, help="Observer design steps.")  # fmt: skip
@click.option("--omega", type=float, default=20.0, show_default=True,
              help="ω of the initial observer gain η0 (20: unstable, as the seed's start, "
                   "designed by the BMI; 48: already stable).")  # fmt: skip
@click.option(
    "--transient/--no-transient",
    default=True,
    show_default=True,
    help="Then refine the designed observer's first-step kick κ (beyond the seed).",
)
@click.option("--kick-target", type=float, default=0.2, show_default=True,
              help="Target κ = ‖K E‖_F of the transient refinement.")  # fmt: skip
@click.option("--steps", type=int, default=100, show_default=True)
@click.option("--velocity-error", type=float, default=0.9, show_default=True)
def reproduce(out: Path | None, model_name: str, quick: bool, controller_method: str,
              observer_method: str, omega: float, transient: bool, kick_target: float,
              steps: int, velocity_error: float) -> None:  # fmt: skip
    """The seed's experiment in one command: gait → analyze → design → simulate → report.

    Writes every stage's files, the figures, walk.gif, summary.json and a self-contained
    report.html into the run folder; stages whose inputs did not change are reused."""
    from .design.runs import DesignFileError
    from .gait.files import GaitFileError
    from .models.description import DescriptionError
    from .report.reproduce import Options, Reproduction
    from .report.results import ResultsError
    from .report.stages import StageError

    folder = out if out is not None else Path("results") / model_name
    if steps < 1:
        raise InputError(f"reproduce: --steps: expected a positive number, got {steps}")
    if not omega > 0:
        raise InputError(f"reproduce: --omega: expected a positive number, got {omega}")
    if not 0 <= velocity_error < 10:
        raise InputError(
            f"reproduce: --velocity-error: expected a fraction ≥ 0, got {velocity_error}"
        )
    if not kick_target > 0:
        raise InputError(f"reproduce: --kick-target: expected a positive number, got {kick_target}")
    options = Options(model=model_name, quick=quick, controller_method=controller_method,
                      observer_method=observer_method, omega=omega, transient=transient,
                      kick_target=kick_target, steps=steps,
                      velocity_error=velocity_error)  # fmt: skip
    start = time.perf_counter()

    def progress(message: str) -> None:
        click.echo(f"[{time.perf_counter() - start:7.1f} s] {message}", err=True)

    try:
        summary = Reproduction(folder, options, progress).run()
    except (StageError, ResultsError, GaitFileError, DesignFileError, DescriptionError) as exc:
        raise InputError(f"reproduce: {exc}") from None
    for part in ("controller", "observer"):
        p = summary.get(part)
        if p:
            seed = p["seed"]
            click.echo(
                f"{part:10} ρ {p['rho_initial']:.6g} → {p['rho_final']:.6g} in "
                f"{p['iterations']} iterations (target {p['target']}: "
                f"{'met' if p['met'] else 'not met'}; seed {seed['rho_initial']} → "
                f"{seed['rho_final']} in {seed['iterations']})"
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
    click.echo(f"report     {(folder / 'report.html').resolve()}")
    click.echo(f"total      {time.perf_counter() - start:.1f} s")
    if sim and sim["fell"]:
        raise click.ClickException(f"the report is written, but the robot fell at {sim['fall']}")


def _complex(re: float, im: float) -> str:
    return f"{re:.4f}" if im == 0 else f"{re:.4f}{'+' if im > 0 else '−'}{abs(im):.4f}i"


@cli.group()
def model() -> None:
    """Inspect and export the shipped models."""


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
        "sensor_sets": {k: len(v) * (1 if robot.planar else 3) for k, v in desc.sensors.items()},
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
    tmp_name = None
    try:
        with tempfile.NamedTemporaryFile(
            "w", dir=target.parent, suffix=".tmp", delete=False
        ) as tmp:
            tmp_name = tmp.name
            tmp.write(loaded.to_urdf())
        os.replace(tmp_name, target)
    except OSError as exc:
        if tmp_name is not None and os.path.exists(tmp_name):
            os.unlink(tmp_name)
        raise InputError(f"export-urdf: cannot write {file}: {exc.strerror or exc}") from None
    click.echo(f"wrote {file}")


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``hybridstab`` console script."""
    try:
        cli.main(args=argv, prog_name="hybridstab", standalone_mode=False)
    except click.exceptions.Exit as exc:
        return exc.exit_code
    except click.exceptions.Abort:
        click.echo("hybridstab: aborted", err=True)
        return 1
    except click.exceptions.NoArgsIsHelpError as exc:
        click.echo(exc.format_message())
        return 0
    except click.ClickException as exc:
        click.echo(f"hybridstab: error: {exc.format_message()}", err=True)
        return 2 if isinstance(exc, click.UsageError) else exc.exit_code
    except (ShootingError, SimulationError) as exc:
        click.echo(f"hybridstab: failed: {exc}", err=True)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
