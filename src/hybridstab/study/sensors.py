"""Minimal sensor sets (the paper's future work, issue 19): which IMUs does the robot need?

``hybridstab sensors DIR`` takes a designed run folder (its gait and controller ξ) and, for
every candidate sensor set, asks whether an observer with those sensors alone stabilizes
the estimation error and walks the paper's experiment. Candidates (``candidates="imu"``):
every nonempty subset of the IMUs of the folder's sensor set (31 for the humanoid's five),
each IMU with all its angles. A candidate named ``torso+stance_femur`` reads the torso's
IMU and the stance femur's; through the impact's relabelling the stance femur is the
other leg's femur every other step, so it needs an IMU on both femurs (``physical_imus``
counts the IMUs a set needs on the robot: the set closed under
:attr:`~hybridstab.models.description.Description.link_mirror`).

With ``candidates="channels"`` the study is a greedy backward elimination over the single
angle channels instead: each round tries the current set without each one of its channels
(14 candidates from the humanoid's 15, then 13, ...), continues from the walking one whose
observer kicks least (smallest κ, then ρ(A22); :func:`choose`) and ends at the first round
in which none walks; the last set it continued from is the greedy minimum.

Each candidate, one task on the robustness study's Dask engine (:mod:`.engine`):

1. the detectability test of :mod:`hybridstab.design.sensors` (well under a second of the
   linearization on the humanoid): a set with an unobservable error mode of |λ| ≥ 1 is
   refused with the mode's states, and no design is tried;
2. the main job's observer design with those sensors, from η0 of the folder's ω (BMI steps
   to ρ(A22) ≤ 0.0053), then, where that is reached, the transient refinement of κ
   (the folder's kick horizon) with the folder's controller ξ;
3. the paper's walk: ``steps`` steps from the 90% velocity estimation error, by the study's
   compiled RK4 steps (``dt``; ``dt = 0``: the walk's exact DOP853 at 1e-12); where the RK4
   walk fails in the integrator (a high-gain observer too stiff for the fixed step), the
   exact walk is taken instead (``walk_integrator`` says which).

A candidate **walks** when its walk did not fall, and its estimation error and section
error at the last step are at most ``WALK_ESTIMATION`` and ``WALK_SECTION`` of their
initial values (RK4 settles on its own discrete orbit, ~5e-5 from x* on the humanoid).

Files (in the run folder): ``sensors.jsonl`` (header with the settings, then one record per
candidate, appended and flushed as each finishes; ``--resume`` continues it), ``sensors.json``
(the summary, with the smallest walking sets and their ``[sensors.NAME]`` blocks),
``sensors.png``/``.svg`` (achieved ρ(A22) against the number of channels), and the sets
found (every walking IMU subset but the folder's own set; the greedy elimination's chain,
``greedyN`` for N channels) added to ``sensor_sets.toml``, where ``--sensors NAME`` of the
folder's stages and of ``reproduce --out`` finds them.
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import math
import os
import socket
import sys
import time
import uuid
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

from ..gait.files import SENSOR_SETS
from ..storage import read_json, write_json, write_text
from .engine import (
    DESIGN_WORKER_ENVIRON,
    Engine,
    StudyError,
    append_record,
    one_line,
    open_results,
)
from .robustness import PAPER_VELOCITY_ERROR, STUDY_DT, load_context, walk_past_blowups

CANDIDATES = ("imu", "channels")
FORMAT = "hybridstab-sensors/1"
SUMMARY_FORMAT = "hybridstab-sensors-summary/1"
RESULTS = "sensors.jsonl"
SUMMARY = "sensors.json"
FIGURE = "sensors"
#: A candidate walks when its last step's estimation and section errors are at most these
#: shares of their initial values (and it did not fall).
WALK_ESTIMATION = 1e-6
WALK_SECTION = 1e-2
#: Candidate sets' names inside the study (kept apart from the robot file's own sets).
PREFIX = "study:"


@dataclass(frozen=True)
class Candidate:
    """A sensor set to try: the ``links`` it reads and its ``channels`` ("LINK.ANGLE");
    ``whole``: every angle of each link's IMU (written as ``links`` in a robot file)."""

    name: str
    links: tuple[str, ...]
    channels: tuple[str, ...]
    whole: bool = True

    def to_json(self) -> dict:
        return {"name": self.name, "links": list(self.links), "channels": list(self.channels),
                "whole": self.whole}  # fmt: skip

    @classmethod
    def from_json(cls, data: Mapping) -> Candidate:
        return cls(str(data["name"]), tuple(data["links"]), tuple(data["channels"]),
                   bool(data.get("whole", True)))  # fmt: skip

    @property
    def key(self) -> str:
        """Its name in a robot file: the IMUs' links joined by "_", or ``greedyN`` for the
        greedy elimination's set of N channels."""
        return self.name.replace("+", "_") if self.whole else f"greedy{len(self.channels)}"


def imu_candidates(desc, sensors: str, max_size: int | None = None) -> list[Candidate]:
    """Every nonempty subset of the IMUs of sensor set ``sensors`` (at most ``max_size``
    IMUs), largest first, each IMU with all its angles."""
    links = desc.sensor_links(sensors)
    top = len(links) if max_size is None else min(max_size, len(links))
    out = []
    for size in range(len(links), 0, -1):
        if size > top:
            continue
        for combo in itertools.combinations(links, size):
            out.append(Candidate("+".join(combo), combo, desc.imu_channels(combo)))
    return out


def channel_candidates(current: Candidate) -> list[Candidate]:
    """One round of the greedy backward elimination: ``current`` without each one of its
    channels, in channel order. A candidate's name is the chain of channels dropped so
    far ("-torso.yaw-swing_tibia.roll"), so a study's rounds are the same on resume."""
    prefix = current.name if current.name.startswith("-") else ""
    out = []
    for channel in current.channels:
        kept = tuple(c for c in current.channels if c != channel)
        links = tuple(dict.fromkeys(c.split(".")[0] for c in kept))
        out.append(Candidate(f"{prefix}-{channel}", links, kept, whole=False))
    return out


def choose(records: list[dict]) -> dict | None:
    """The round's set to continue from: among the candidates that walk, the one whose
    observer makes the smallest first-step kick κ (then the smallest ρ(A22)); None when
    none walks, which ends the elimination."""
    walking = [r for r in records if r.get("walks")]
    return min(walking, default=None, key=lambda r: (
        math.inf if r.get("kick_final") is None else r["kick_final"],
        math.inf if r.get("rho_final") is None else r["rho_final"],
    ))  # fmt: skip


def physical_imus(desc, links) -> tuple[str, ...]:
    """The IMUs a set of (stance/swing-labelled) links needs on the robot: the links and
    their counterparts after the impact's relabelling."""
    mirror = desc.link_mirror
    return tuple(sorted(set(links) | {mirror[link] for link in links}))


def toml_block(candidate: Candidate | Mapping) -> str:
    """The robot file's ``[sensors.NAME]`` block of a candidate (or of its record)."""
    cand = candidate if isinstance(candidate, Candidate) else Candidate.from_json(candidate)
    if cand.whole:
        return f"[sensors.{cand.key}]\nlinks = {json.dumps(list(cand.links))}\n"
    return f"[sensors.{cand.key}]\nchannels = {json.dumps(list(cand.channels))}\n"


def _design_settings(folder: Path) -> tuple[float, int, float]:
    """(ω, kick horizon, kick target) of the folder's design."""
    from ..design.runs import DesignPlan

    record = read_json(folder / "design.json")
    transient = record.get("transient") or {}
    plan = DesignPlan()
    return (
        float(record.get("omega", plan.omega)),
        int(transient.get("horizon", plan.kick_horizon)),
        float(transient.get("kick_target", plan.kick_target)),
    )


def evaluate_candidate(folder: str, digest: str, candidate: Mapping, settings: Mapping) -> dict:
    """Test, design and walk one candidate (a :meth:`Candidate.to_json` dict) on the
    designed ``folder`` (see the module docstring); returns its record. Never raises for
    the candidate's own failures: an exception is recorded as status ``"error"``."""
    from threadpoolctl import threadpool_limits

    from ..control import NominalOrbit
    from ..control.observer import default_gain
    from ..design.sensitivity import OrbitLinearization
    from ..design.sensors import detectability
    from ..design.stabilize import (
        OBSERVER_TARGET,
        design_observer,
        design_observer_transient,
        observer_gain,
    )

    cand = Candidate.from_json(candidate)
    record: dict = {
        **cand.to_json(),
        "size": len(cand.channels),
        "imus": len(cand.links),
        "status": "error",
        "worker": f"{socket.gethostname()}:{os.getpid()}",
    }
    start = time.perf_counter()
    try:
        context = load_context(folder, digest)
        desc = context.robot.desc
        record["physical_imus"] = list(physical_imus(desc, cand.links))
        own = context.nominal.sensors or context.robot.sensor_sets[0]
        if cand.channels == desc.sensors[own]:
            nominal = context.nominal  # the folder's own set: the main job's design again
        else:
            robot = context.robot.with_sensor_set(PREFIX + cand.name, cand.channels)
            gait = dataclasses.replace(context.nominal.gait, robot=robot)
            nominal = NominalOrbit.from_gait(gait, PREFIX + cand.name)
        lin = OrbitLinearization(nominal)
        test = detectability(lin)
        record |= {
            "detectable": test.detectable,
            "margin": _number(test.margin),
            "rho_floor": test.rho_floor,
            "reason": test.reason(),
            "detect_seconds": time.perf_counter() - start,
        }
        if not test.detectable:
            record["status"] = "refused"
            return record
        omega, horizon, kick_target = _design_settings(Path(folder))
        begin = time.perf_counter()
        # One BLAS thread, as run_plan's: the iterates must not depend on the core count.
        with threadpool_limits(limits=1):
            state = design_observer(
                lin, default_gain(nominal, omega=omega), max_iter=settings["max_iter_observer"]
            )
        record |= {
            "rho_initial": _number(state.value_initial),
            "rho_final": _number(state.value),
            "observer_iterations": len(state.iterations),
            "observer_finished": state.finished,
            "reached": bool(state.value <= OBSERVER_TARGET),
        }
        p = state.p
        if record["reached"] and settings["max_iter_transient"] > 0:
            with threadpool_limits(limits=1):
                refined = design_observer_transient(
                    lin, context.H, observer_gain(p, lin.n), rho_max=OBSERVER_TARGET,
                    target=kick_target, max_iter=settings["max_iter_transient"],
                    horizon=horizon,
                )  # fmt: skip
            p = refined.p
            record |= {
                "kick_initial": _number(refined.value_initial),
                "kick_final": _number(refined.value),
                "transient_iterations": len(refined.iterations),
                "rho_final": _number(refined.iterations[-1].rho)
                if refined.iterations else record["rho_final"],
            }  # fmt: skip
        record["design_seconds"] = time.perf_counter() - begin
        record["eta"] = observer_gain(p, lin.n).eta.tolist()
        record["status"] = "designed"
        if record["reached"]:
            begin = time.perf_counter()
            gain = observer_gain(p, lin.n)
            options = {"dt": settings["dt"]} if settings["dt"] > 0 else {}
            result, again = walk_past_blowups(
                nominal, context.H, gain, steps=settings["steps"],
                velocity_error=PAPER_VELOCITY_ERROR, keep=0, **options,
            )  # fmt: skip
            record["walk_integrator"] = (
                "DOP853 (the RK4 walk's integration failed)" if again
                else f"RK4 {settings['dt']:g} s" if options else "DOP853"
            )  # fmt: skip
            record |= _walk_record(result, settings["steps"])
            record["walk_seconds"] = time.perf_counter() - begin
    except Exception as exc:  # noqa: BLE001 — a candidate's failure is its record
        record["error"] = one_line(exc)
    finally:
        record["seconds"] = time.perf_counter() - start
    return record


def _number(value) -> float | None:
    value = float(value)
    return value if math.isfinite(value) else None


def _walk_record(result, steps: int) -> dict:
    out: dict = {"walk_steps": result.steps, "fell": result.fell, "cause": result.cause}
    section: float | None = None
    estimation: float | None = None
    if result.section_error:
        section = result.section_error[-1] / result.section_error[0]
        estimation = result.estimation_error[-1] / result.initial_estimation_error
    out["section_ratio"] = None if section is None else _number(section)
    out["estimation_ratio"] = None if estimation is None else _number(estimation)
    out["walks"] = bool(
        not result.fell and result.steps == steps and section is not None
        and section <= WALK_SECTION and estimation is not None
        and estimation <= WALK_ESTIMATION
    )  # fmt: skip
    return out


# -- the study -------------------------------------------------------------------------------
@dataclass
class SensorStudy:
    """A finished study: its summary, the candidates' records and the files written."""

    summary: dict
    records: list[dict]
    results: Path
    summary_path: Path
    figures: list[Path]


def run_sensor_study(
    folder: Path | str,
    *,
    candidates: str = "imu",
    max_size: int | None = None,
    steps: int = 100,
    dt: float = STUDY_DT,
    max_iter_observer: int = 25,
    max_iter_transient: int = 16,
    workers: int | None = None,
    scheduler: str | None = None,
    resume: bool = False,
    restart: bool = False,
    show_progress: bool = True,
    figures: bool = True,
    client=None,
) -> SensorStudy:
    """Run the sensor-set study of the designed run ``folder`` (see the module docstring)
    and write its files there. ``resume`` keeps the candidates ``sensors.jsonl`` already
    holds (same settings); without it an existing file with results is refused unless
    ``restart``."""
    folder = Path(folder)
    if candidates not in CANDIDATES:
        raise StudyError(f"candidates: expected one of {', '.join(CANDIDATES)}, got {candidates!r}")
    if max_size is not None and max_size < 1:
        raise StudyError(f"max-size: expected a count ≥ 1, got {max_size}")
    if steps < 1:
        raise StudyError(f"steps: expected a count ≥ 1, got {steps}")
    if not (math.isfinite(dt) and dt >= 0):
        raise StudyError(f"dt: expected a step ≥ 0 s, got {dt}")
    if min(max_iter_observer, max_iter_transient) < 0:
        raise StudyError("max-iter: expected counts ≥ 0")
    if candidates == "channels" and max_size is not None:
        raise StudyError("max-size: counts IMUs of --candidates imu; the channels' greedy "
                         "elimination runs until no set walks")  # fmt: skip
    with Engine(client, scheduler, workers, DESIGN_WORKER_ENVIRON) as engine:
        context = load_context(folder)
        desc = context.robot.desc
        sensors = context.nominal.sensors or context.robot.sensor_sets[0]
        settings = {
            "folder_digest": context.digest, "candidates": candidates, "sensors": sensors,
            "max_size": max_size, "steps": steps, "dt": float(dt),
            "max_iter_observer": max_iter_observer, "max_iter_transient": max_iter_transient,
        }  # fmt: skip
        path = folder / RESULTS
        recorded = _prepare(path, settings, context, resume, restart)
        start = time.perf_counter()
        chain: list[str] = []
        if candidates == "imu":
            plan = imu_candidates(desc, sensors, max_size)
            recorded, evaluated = _run_round(engine, context, plan, settings, path, recorded,
                                             "sensors", show_progress)  # fmt: skip
        else:
            links, own = desc.sensor_links(sensors), desc.sensors[sensors]
            current = Candidate("+".join(links), links, own, desc.imu_channels(links) == own)
            kept, evaluated = [], 0
            while len(current.channels) > 1:
                round_plan = channel_candidates(current)
                done, now = _run_round(engine, context, round_plan, settings, path, recorded,
                                       f"round {len(chain) + 1}", show_progress)  # fmt: skip
                kept += done
                evaluated += now
                best = choose(done)
                if best is None:
                    break
                chain.append(best["name"])
                current = Candidate.from_json(best)
            recorded = kept
        elapsed = time.perf_counter() - start
    summary = summarize(context, settings, recorded, elapsed, evaluated, chain)
    summary_path = folder / SUMMARY
    write_json(summary_path, summary)
    write_sensor_sets(folder, desc, summary)
    written = plot(summary, recorded, folder) if figures else []
    return SensorStudy(summary, recorded, path, summary_path, written)


def _run_round(engine, context, plan, settings, path, recorded, label, show) -> tuple[list, int]:
    """Evaluate the candidates of ``plan`` that ``recorded`` lacks; returns (the plan's
    records in plan order, how many were evaluated now)."""
    names = {c.name for c in plan}
    done = {r["name"]: r for r in recorded if r.get("name") in names}
    pending = [c for c in plan if c.name not in done]
    if pending:
        fresh: list[dict] = []
        _execute(engine.get(), context, pending, settings, path, fresh, len(plan),
                 len(done), label, show)  # fmt: skip
        done |= {r["name"]: r for r in fresh}
    return [done[c.name] for c in plan if c.name in done], len(pending)


def write_sensor_sets(folder: Path, desc, summary: Mapping) -> Path | None:
    """Add the study's walking sets (``sensors.json``'s ``found``) to the folder's
    SENSOR_SETS file as ``[sensors.NAME]`` tables, keeping its other tables; the stages'
    ``--sensors NAME`` then use them on this folder. None when there is nothing to add."""
    from ..models.description import DescriptionError, read_sensor_sets

    path = Path(folder) / SENSOR_SETS
    found = {e["key"]: e for e in summary["found"]}
    if not found:
        return None
    try:
        existing = read_sensor_sets(desc, path) if path.is_file() else {}
    except DescriptionError as exc:
        raise StudyError(f"{exc} (fix or remove it to let the study add its sets)") from None
    blocks = [
        f"[sensors.{name}]\nchannels = {json.dumps(list(channels))}\n"
        for name, channels in existing.items() if name not in found
    ]  # fmt: skip
    blocks += [entry["toml"] for entry in found.values()]
    text = (
        "# Sensor sets of this run folder: `--sensors NAME` of its stages reads them.\n"
        "# `hybridstab sensors` adds the sets it finds to walk; copy a block into the\n"
        "# robot file to use it elsewhere.\n\n" + "\n".join(blocks)
    )
    if path.is_file() and path.read_text(encoding="utf-8") == text:
        return path
    write_text(path, text)
    return path


def _prepare(path: Path, settings: dict, context, resume: bool, restart: bool) -> list[dict]:
    header = {"format": FORMAT, "model": context.robot.desc.name, "folder": context.folder,
              "settings": settings}  # fmt: skip
    return [data for _, data in open_results(path, header, resume, restart)]


def _execute(client, context, pending, settings, path, recorded, total, initial, label,
             show) -> None:  # fmt: skip
    from dask.distributed import as_completed
    from tqdm import tqdm

    tag = uuid.uuid4().hex[:8]
    futures = {
        client.submit(
            evaluate_candidate,
            context.folder,
            context.digest,
            c.to_json(),
            settings,
            key=f"sensors-{tag}-{c.name}",
            pure=False,
        ): c  # fmt: skip
        for c in pending
    }
    walking = 0
    bar = tqdm(total=total, initial=initial, desc=label, unit="set",
               file=sys.stderr, disable=not show, dynamic_ncols=True)  # fmt: skip
    bar.set_postfix(walking=walking)
    try:
        with open(path, "a", encoding="utf-8") as fh:
            for future in as_completed(futures, loop=client.loop):
                cand = futures[future]
                try:
                    record = future.result()
                except Exception as exc:  # noqa: BLE001 — a lost worker, a cancelled task
                    record = {**cand.to_json(), "status": "error", "error": one_line(exc)}
                future.release()
                append_record(fh, record)
                recorded.append(record)
                walking += bool(record.get("walks"))
                bar.update(1)
                bar.set_postfix(walking=walking)
    finally:
        bar.close()
        for future in futures:
            if not future.done():
                future.cancel()


ROW_FIELDS = ("name", "imus", "size", "physical_imus", "status", "detectable", "margin",
              "reason", "rho_initial", "rho_final", "observer_iterations", "reached",
              "kick_final", "walk_steps", "fell", "cause", "section_ratio",
              "estimation_ratio", "walks", "seconds", "error")  # fmt: skip


def summarize(
    context,
    settings: Mapping,
    records: list[dict],
    elapsed: float,
    evaluated_now: int,
    chain: list[str] | None = None,
) -> dict:
    """The study's summary: counts (``evaluated_now``: the candidates this run evaluated,
    the others came from the results file), the smallest walking sets, the sets ``found``
    (written to the folder's SENSOR_SETS: every walking set but the folder's own for the
    IMU subsets, the accepted ``chain`` of the greedy elimination), one row per candidate."""
    walking = [r for r in records if r.get("walks")]
    size = "imus" if settings["candidates"] == "imu" else "size"
    fewest = min((r[size] for r in walking), default=None)
    smallest = [r for r in walking if r[size] == fewest]
    own = tuple(context.robot.desc.sensors[settings["sensors"]])
    if settings["candidates"] == "imu":
        found = [r for r in walking if tuple(r["channels"]) != own]
    else:
        by_name = {r["name"]: r for r in records}
        found = [by_name[name] for name in chain or []]
    return {
        "format": SUMMARY_FORMAT,
        "model": context.robot.desc.name,
        "settings": dict(settings),
        "candidates": len(records),
        "refused": sum(r["status"] == "refused" for r in records),
        "designed": sum(r["status"] == "designed" for r in records),
        "reached": sum(bool(r.get("reached")) for r in records),
        "walking": len(walking),
        "errors": sum(r["status"] == "error" for r in records),
        "evaluated_now": evaluated_now,
        "wall_seconds": elapsed,
        "smallest": [_entry(r) for r in smallest],
        "found": [_entry(r) for r in found],
        "chain": list(chain or []),
        "rows": [{k: r.get(k) for k in ROW_FIELDS} for r in records],
    }


def _entry(record: Mapping) -> dict:
    """A walking set in the summary: what a robot file needs, and its figures."""
    cand = Candidate.from_json(record)
    return {
        "name": cand.name,
        "key": cand.key,
        "links": list(cand.links),
        "channels": list(cand.channels),
        "physical_imus": record.get("physical_imus"),
        "rho_final": record.get("rho_final"),
        "kick_final": record.get("kick_final"),
        "toml": toml_block(cand),
    }


def row_line(row: Mapping) -> str:
    """One candidate as a line of text."""
    head = f"{row['name']:<48} {row['imus']} IMU {row['size']:>2} ch"
    if row["status"] == "error":
        return f"{head}  error: {row.get('error')}"
    if row["status"] == "refused":
        return f"{head}  refused: {row.get('reason')}"
    rho = row.get("rho_final")
    text = f"{head}  ρ(A22) {rho:.3g} in {row.get('observer_iterations')}" if rho else head
    if not row.get("reached"):
        return f"{text}, target not reached (margin {row.get('margin'):.1e})"
    kick = row.get("kick_final")
    text += f", κ {kick:.3g}" if kick is not None else ""
    if row.get("walks"):
        return f"{text}, walks {row['walk_steps']} steps (section ×{row['section_ratio']:.1e})"
    return (
        f"{text}, walk: {row.get('cause') or 'not converged'} after {row.get('walk_steps')} steps"
    )


def plot(summary: Mapping, records: list[dict], folder: Path) -> list[Path]:
    """``sensors.png``/``.svg``: achieved ρ(A22) against the channels of each designed
    candidate (walking, not walking), refused ones at the top."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ..design.stabilize import OBSERVER_TARGET

    fig, ax = plt.subplots(figsize=(7, 4.2))
    groups: dict[str, tuple[list, list, str, str]] = {
        "walks": ([], [], "o", "tab:green"),
        "does not walk": ([], [], "x", "tab:red"),
        "refused (undetectable)": ([], [], "v", "tab:gray"),
    }
    top = max([r["rho_final"] for r in records if r.get("rho_final")] + [10.0])
    for r in records:
        if r["status"] == "refused":
            key, rho = "refused (undetectable)", top * 3
        elif r.get("rho_final") is not None:
            key, rho = ("walks" if r.get("walks") else "does not walk"), r["rho_final"]
        else:
            continue
        groups[key][0].append(r["size"])
        groups[key][1].append(rho)
    for label, (x, y, marker, color) in groups.items():
        if x:
            ax.scatter(x, y, marker=marker, color=color, label=f"{label} ({len(x)})")
    ax.axhline(OBSERVER_TARGET, color="k", lw=0.8, ls="--", label="target ρ(A22) ≤ 0.0053")
    ax.set_yscale("log")
    ax.set_xlabel("channels (IMU angles)")
    ax.set_ylabel("ρ(A22) reached")
    ax.set_title(f"{summary['model']}: sensor sets ({summary['walking']} of "
                 f"{summary['candidates']} walk)")  # fmt: skip
    ax.legend(fontsize=8)
    fig.tight_layout()
    from ..report.figures import save

    return save(fig, Path(folder), FIGURE)
