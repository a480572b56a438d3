"""``hybridstab robustness DIR``: the Monte-Carlo robustness study as a command.

Defined here and added to the ``hybridstab`` group by ``cli.py`` (``cli.add_command(
robustness)``); it can also be run on its own (``robustness.main(args)`` or click's test
runner). Errors are one line: bad input exits with status 2.
"""

from __future__ import annotations

import contextlib
import json
import math
from pathlib import Path

import click

from ..gait.files import SENSOR_SETS
from ..storage import FolderError, FolderLock
from .engine import StudyError
from .robustness import (
    DEFAULT_MARGIN,
    DEFAULT_NOISE_RATE,
    DEFAULT_SATURATED_STEPS,
    DEFAULT_SCENARIOS,
    DEFAULT_STEPS,
    FAMILIES,
    STUDY_DT,
    STUDY_TOL,
    SUBSPACES,
    result_line,
    run_study,
)
from .sensors import CANDIDATES, row_line, run_sensor_study


class StudyInputError(click.UsageError):
    """Bad input of the study (one line, exit status 2)."""


class SaturatedSteps(click.ParamType):
    """``--saturated-steps``: a count of first steps ≥ 0, or ``all`` (every step: None)."""

    name = "N|all"

    def convert(self, value, param, ctx) -> int | None:
        if value is None or isinstance(value, int):
            return value
        if str(value).strip().lower() == "all":
            return None
        try:
            count = int(str(value))
        except ValueError:
            count = -1
        if count < 0:
            self.fail(f"expected a count ≥ 0 or 'all', got {value!r}", param, ctx)
        return count


def saturated_steps_option(help_text: str):
    """The ``--saturated-steps`` option of simulate, reproduce and robustness."""
    default = "all" if DEFAULT_SATURATED_STEPS is None else DEFAULT_SATURATED_STEPS
    return click.option("--saturated-steps", type=SaturatedSteps(), default=default,
                        show_default=True, help=help_text)  # fmt: skip


def parse_magnitudes(items: tuple[str, ...], families: tuple[str, ...]) -> dict[str, list[float]]:
    """``--magnitudes`` values: ``0.5,1,2`` (every family chosen) or ``FAMILY=0.5,1,2``
    (one family; later ones win)."""
    result: dict[str, list[float]] = {}
    for item in items:
        name, sep, raw = item.rpartition("=")
        name = name.strip()
        if sep and name not in FAMILIES:
            raise StudyInputError(
                f"--magnitudes {item!r}: expected a family of {', '.join(FAMILIES)} before '='"
            )
        values = []
        for part in raw.split(","):
            try:
                value = float(part)
            except ValueError:
                value = math.nan
            if not (math.isfinite(value) and value > 0):
                raise StudyInputError(
                    f"--magnitudes {item!r}: expected finite numbers > 0 separated by commas, "
                    f"got {part.strip()!r}"
                )
            values.append(value)
        for family in [name] if sep else families:
            result[family] = values
    return result


def _engine_options(fn):
    """The studies' ``--workers`` and ``--scheduler``."""
    fn = click.option(
        "--scheduler", metavar="ADDRESS", default=None,
        help="A running Dask scheduler (tcp://HOST:PORT); default $DASK_SCHEDULER_ADDRESS, "
        "else a local cluster.",
    )(fn)  # fmt: skip
    return click.option("--workers", type=int, default=None,
                        help="Local worker processes (default: one per core).")(fn)  # fmt: skip


def _results_options(stem: str):
    """The studies' ``--resume``, ``--restart``, ``--quiet`` and ``--json`` for the results
    files DIR/STEM.jsonl and DIR/STEM.json."""

    def wrap(fn):
        fn = click.option("--json", "as_json", is_flag=True,
                          help=f"Print {stem}.json to stdout.")(fn)  # fmt: skip
        fn = click.option("--quiet", is_flag=True, help="No progress bar.")(fn)
        fn = click.option("--restart", is_flag=True,
                          help=f"Replace an earlier study's DIR/{stem}.jsonl.")(fn)  # fmt: skip
        return click.option("--resume", is_flag=True,
                            help=f"Continue DIR/{stem}.jsonl (same settings).")(fn)  # fmt: skip

    return wrap


@click.command()
@click.argument("folder", metavar="DIR", type=click.Path(path_type=Path, file_okay=False))
@click.option(
    "--family", "families", multiple=True,
    type=click.Choice(FAMILIES),
    help=f"Scenario family (repeatable; default all: {', '.join(FAMILIES)}).",
)  # fmt: skip
@click.option(
    "--scenarios", type=int, default=DEFAULT_SCENARIOS, show_default=True,
    help="Random scenarios per family and magnitude.",
)  # fmt: skip
@click.option(
    "--magnitudes", multiple=True, metavar="LIST",
    help="Comma-separated magnitudes, for every family or as FAMILY=LIST (repeatable); "
    "estimation: × the paper's 90% error norm, offset: ‖δ‖, mismatch: ±δ, terrain: ±h "
    "(m), noise: σ (degrees).",
)  # fmt: skip
@click.option("--steps", type=int, default=DEFAULT_STEPS, show_default=True,
              help="Steps each scenario walks.")  # fmt: skip
@click.option("--seed", type=int, default=0, show_default=True, help="Seed of the scenarios.")
@_engine_options
@click.option(
    "--dt", type=float, default=STUDY_DT, show_default=True,
    help="Step (s) of the walks' compiled RK4; 0: the adaptive DOP853 at --tol.",
)  # fmt: skip
@click.option(
    "--tol", type=float, default=STUDY_TOL, show_default=True,
    help="DOP853's rtol = atol: of every walk with --dt 0, else of the walks whose RK4 "
         "steps blew up, which are walked again adaptively (the walk's own default is 1e-12).",
)  # fmt: skip
@click.option(
    "--noise-rate", type=float, default=DEFAULT_NOISE_RATE, show_default=True,
    help="noise: the measurements' sample rate (Hz, zero-order hold).",
)  # fmt: skip
@click.option(
    "--subspace", type=click.Choice(SUBSPACES), default="velocity", show_default=True,
    help="estimation: directions in the velocity subspace or the whole state.",
)  # fmt: skip
@click.option(
    "--saturation", type=float, default=DEFAULT_MARGIN, show_default=True,
    help="The walks' input saturation margin, as `hybridstab simulate --saturation` "
    "(0: no clip, the paper's loop).",
)  # fmt: skip
@saturated_steps_option(
    "Clip in the walks' first N steps only (all: every step), as `hybridstab simulate "
    "--saturated-steps`."
)
@click.option(
    "--out", type=click.Path(path_type=Path, file_okay=False), default=None,
    help="Results folder (default DIR; the report of DIR shows the study in DIR).",
)  # fmt: skip
@_results_options("robustness")
def robustness(
    folder: Path, families: tuple[str, ...], scenarios: int, magnitudes: tuple[str, ...],
    steps: int, seed: int, workers: int | None, scheduler: str | None, dt: float, tol: float,
    noise_rate: float, subspace: str, saturation: float, saturated_steps: int | None,
    out: Path | None, resume: bool,
    restart: bool, quiet: bool, as_json: bool,
) -> None:  # fmt: skip
    """Monte-Carlo robustness study of the designed run folder DIR: walk SCENARIOS perturbed
    starts per family and magnitude on Dask, appending each outcome to
    DIR/robustness.jsonl as it finishes; write DIR/robustness.json (success rates with 95%
    Wilson intervals) and DIR/robustness.png/.svg."""
    if resume and restart:
        raise StudyInputError("--resume and --restart: expected one of them, not both")
    if not folder.is_dir():
        raise StudyInputError(f"robustness: {folder}: no such folder")
    chosen = tuple(dict.fromkeys(families)) or FAMILIES
    parsed = parse_magnitudes(magnitudes, chosen)
    # With --out elsewhere DIR is only read: other readers (studies) may share it.
    results = None
    if out is not None and out.resolve() != folder.resolve():
        results = FolderLock(out, "robustness")
    design = FolderLock(folder, "robustness", shared=results is not None)
    try:
        with design, results or contextlib.nullcontext():
            result = run_study(
                folder, families=chosen, scenarios=scenarios, magnitudes=parsed,
                steps=steps, seed=seed, workers=workers, scheduler=scheduler, dt=dt, tol=tol,
                noise_rate=noise_rate, subspace=subspace, saturation=saturation,
                saturated_steps=saturated_steps,
                resume=resume, restart=restart, out=out,
                show_progress=not quiet,
            )  # fmt: skip
    except StudyError as exc:
        raise StudyInputError(f"robustness: {exc}") from None
    except FolderError as exc:  # busy or unwritable, as the stage commands: status 2
        raise StudyInputError(" ".join(str(exc).split())) from None
    summary = result.summary
    if as_json:
        click.echo(json.dumps(summary, indent=2))
    else:
        for row in summary["results"]:
            click.echo(result_line(row))
    count = summary["scenarios"]
    click.echo(
        f"{count['total']} scenarios ({count['walked_now']} walked now), {count['failures']} "
        f"falls, {count['errors']} errors; wrote {result.results_path}, {result.summary_path}"
        + "".join(f", {p}" for p in result.figures),
        err=True,
    )


@click.command()
@click.argument("folder", metavar="DIR", type=click.Path(path_type=Path, file_okay=False))
@click.option(
    "--candidates", type=click.Choice(CANDIDATES), default="imu", show_default=True,
    help="imu: every subset of the sensor set's IMUs, each IMU with all its angles; "
         "channels: greedy backward elimination of single angles, round by round, while "
         "a set still walks.",
)  # fmt: skip
@click.option("--max-size", type=int, default=None,
              help="Only candidates of at most this many IMUs (imu; default: all).")  # fmt: skip
@click.option("--steps", type=int, default=100, show_default=True,
              help="Steps of each candidate's walk from the paper's 90% error.")  # fmt: skip
@click.option(
    "--dt", type=float, default=STUDY_DT, show_default=True,
    help="Step (s) of the walks' compiled RK4; 0: the walk's exact DOP853 (1e-12).",
)  # fmt: skip
@click.option("--max-iter-observer", type=int, default=25, show_default=True,
              help="BMI iterations of each candidate's observer design.")  # fmt: skip
@click.option("--max-iter-transient", type=int, default=16, show_default=True,
              help="Iterations of its transient refinement (0: none).")  # fmt: skip
@_engine_options
@_results_options("sensors")
def sensors(
    folder: Path, candidates: str, max_size: int | None, steps: int, dt: float,
    max_iter_observer: int, max_iter_transient: int, workers: int | None,
    scheduler: str | None, resume: bool, restart: bool, quiet: bool, as_json: bool,
) -> None:  # fmt: skip
    """Minimal sensor sets of the designed run folder DIR: for every candidate set, a
    detectability test, then the observer design with those sensors alone and the paper's
    walk, on Dask; results appended to DIR/sensors.jsonl as each finishes, the summary in
    DIR/sensors.json (with the robot-file blocks of the smallest walking sets) and
    DIR/sensors.png/.svg."""
    if resume and restart:
        raise StudyInputError("--resume and --restart: expected one of them, not both")
    if not folder.is_dir():
        raise StudyInputError(f"sensors: {folder}: no such folder")
    try:
        with FolderLock(folder, "sensors"):
            result = run_sensor_study(
                folder, candidates=candidates, max_size=max_size, steps=steps, dt=dt,
                max_iter_observer=max_iter_observer, max_iter_transient=max_iter_transient,
                workers=workers, scheduler=scheduler, resume=resume, restart=restart,
                show_progress=not quiet,
            )  # fmt: skip
    except StudyError as exc:
        raise StudyInputError(f"sensors: {exc}") from None
    except FolderError as exc:  # busy or unwritable, as the stage commands: status 2
        raise StudyInputError(" ".join(str(exc).split())) from None
    summary = result.summary
    if as_json:
        click.echo(json.dumps(summary, indent=2))
    else:
        for row in summary["rows"]:
            click.echo(row_line(row))
        if summary["smallest"]:
            click.echo("smallest sets that walk (robot-file blocks):")
            for entry in summary["smallest"]:
                click.echo(entry["toml"], nl=False)
        if summary["found"]:
            names = ", ".join(entry["key"] for entry in summary["found"])
            click.echo(f"on this folder: --sensors {names} (in {folder / SENSOR_SETS})",
                       err=True)  # fmt: skip
    click.echo(
        f"{summary['candidates']} candidates: {summary['refused']} refused as undetectable, "
        f"{summary['reached']} reached ρ(A22) ≤ 0.0053, {summary['walking']} walk, "
        f"{summary['errors']} errors ({summary['wall_seconds']:.0f} s); wrote "
        f"{result.results}, {result.summary_path}" + "".join(f", {p}" for p in result.figures),
        err=True,
    )


def main(argv: list[str] | None = None) -> int:
    """Run the command on its own (as ``hybridstab robustness`` would): one-line errors on
    stderr, exit status 2 for bad input."""
    try:
        robustness.main(args=argv, prog_name="hybridstab robustness", standalone_mode=False)
    except click.exceptions.Exit as exc:
        return exc.exit_code
    except click.ClickException as exc:
        click.echo(f"hybridstab: error: {exc.format_message()}", err=True)
        return 2 if isinstance(exc, click.UsageError) else exc.exit_code
    return 0
