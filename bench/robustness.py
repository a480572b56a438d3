"""Benchmark: the robustness study's walks against the 1e-12 reference, and their scaling.

Run: ``python bench/robustness.py [--folder DIR] [--scenarios N] [--steps K] [--dt DT]
[--tol T]``. On the humanoid main job's design (``runs/humanoid``, made with ``hybridstab
reproduce`` when absent, ~2 min; or ``--folder``) it walks N random scenarios (default
100, split over ``estimation`` at 0.5 and 1 × the paper's error norm, ``offset`` at 0.05
and 0.1 and ``terrain`` at ±1 cm, plus the paper-direction rows), all measured side by side
in this one run, three ways:

1. the reference: the adaptive DOP853 walk at 1e-12 (the walk's default), 2 local workers;
2. the adaptive walk at ``--tol`` (default 1e-8);
3. the study's default: compiled RK4 steps of ``--dt`` (default 2 ms, ``control/fixed_step``);

then, for 2 and 3: the agreement of their outcomes with the reference (whether each
scenario fell, and at which step; whether for the same cause; the largest absolute
difference of the final section error where both walked on, and relative one of the peak
friction ratio); walk steps per second per core (steps completed / walk
seconds, summed over the scenarios; a fall's last step costs time but is not counted, so
also over the scenarios that walked all their steps; and per CPU second of the workers,
which a machine loaded by other work does not inflate) and its ratio to the reference's; the
1 → 2 worker scaling of the study's default: the wall time of all the scenarios on a warm
1-worker cluster over that on the warm 2-worker one (a short study's last task is a tail
that one worker walks alone, so fewer scenarios scale less).

Workers are started and warmed (folder loaded, fixed-step code compiled) before any
timing. The last line is the same as JSON.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import tempfile
from pathlib import Path

from hybridstab.study.engine import connect
from hybridstab.study.robustness import (
    STUDY_DT,
    STUDY_TOL,
    generate_scenarios,
    load_context,
    run_study,
)

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_FOLDER = ROOT / "runs" / "humanoid"
MAGNITUDES = {"estimation": [0.5, 1.0], "offset": [0.05, 0.1], "terrain": [0.01]}
REFERENCE_TOL = 1e-12


def ensure_folder(folder: Path) -> Path:
    """The designed folder; the humanoid main job is run into it when it has no design."""
    if (folder / "design.npz").is_file() and (folder / "gait.json").is_file():
        return folder
    print(f"making {folder} with `hybridstab reproduce` (about 3 min) ...", file=sys.stderr)
    cmd = [sys.executable, "-m", "hybridstab.cli", "reproduce", "--out", str(folder)]
    proc = subprocess.run(cmd, capture_output=True, text=True)
    if not (folder / "design.npz").is_file():
        sys.exit(f"{' '.join(cmd)} exited {proc.returncode}:\n{proc.stderr[-2000:]}")
    return folder  # a walk that fell still leaves a design to study


def _warm(folder: str, dt: float) -> str:
    """Load the folder and compile the fixed-step walk (one step) in this process."""
    from hybridstab.control.walk import walk

    context = load_context(folder)
    walk(context.nominal, context.H, context.gain, steps=1, keep=0, dt=dt)
    return context.digest


def warm_client(workers: int, folder: Path, dt: float):
    """The study's own local cluster of ``workers``, each worker warmed."""
    client, cluster = connect(None, workers)
    client.run(_warm, str(folder), dt)  # every worker loads the folder once
    return client, cluster


def study(folder, client, out, walk, scenarios, steps, seed):
    """The study with the walk options ``walk`` (dt, tol)."""
    result = run_study(
        folder, client=client, out=out, scenarios=scenarios, steps=steps, seed=seed, **walk,
        families=list(MAGNITUDES), magnitudes=MAGNITUDES, show_progress=False, figures=False,
    )  # fmt: skip
    return result


def throughput(outcomes, statuses=("walked", "fell"), clock="seconds") -> float:
    """Steps completed per second of walking (``clock``: wall ``seconds`` or the worker
    process's ``cpu_seconds``), over the scenarios of these statuses."""
    chosen = [o for o in outcomes if o.status in statuses]
    seconds = sum(getattr(o, clock) for o in chosen)
    return sum(o.steps for o in chosen) / seconds if seconds > 0 else math.nan


def causes(outcomes) -> dict[str, int]:
    counts: dict[str, int] = {}
    for o in outcomes:
        if o.fell:
            counts[o.cause] = counts.get(o.cause, 0) + 1
    return dict(sorted(counts.items()))


def compare(ref, other) -> dict:
    """How ``other``'s outcomes agree with the reference's: scenarios with the same
    (fell, failure step) and those that differ, those with the same cause too, and where
    both walked the first step, the largest absolute difference of the final section
    error (both walked all steps) and relative one of the peak friction ratio."""
    by_key = {o.key: o for o in other.outcomes}
    agree, same_cause, differ, section, friction = 0, 0, [], 0.0, 0.0
    for o in ref.outcomes:
        f = by_key[o.key]
        if (o.fell, o.failure_step, o.status) == (f.fell, f.failure_step, f.status):
            agree += 1
            same_cause += o.cause == f.cause
        else:
            differ.append(f"{o.key}: {o.status} {o.failure_step} vs {f.status} {f.failure_step}")
        if o.status == f.status == "walked" and o.final_section_error is not None:
            section = max(section, abs(f.final_section_error - o.final_section_error))
        if o.peak_friction_ratio and f.peak_friction_ratio:
            rel = abs(f.peak_friction_ratio - o.peak_friction_ratio) / o.peak_friction_ratio
            friction = max(friction, rel)
    return {"agreement": agree / len(ref.outcomes), "same_cause": same_cause,
            "disagreements": differ, "max_final_section_error_abs_diff": section,
            "max_peak_friction_rel_diff": friction}  # fmt: skip


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--folder", type=Path, default=DEFAULT_FOLDER)
    parser.add_argument("--scenarios", type=int, default=100, help="random scenarios in all")
    parser.add_argument("--steps", type=int, default=30)
    parser.add_argument("--dt", type=float, default=STUDY_DT)
    parser.add_argument("--tol", type=float, default=STUDY_TOL)
    parser.add_argument("--seed", type=int, default=0)
    opts = parser.parse_args()
    folder = ensure_folder(opts.folder)
    groups = sum(len(v) for v in MAGNITUDES.values())
    per_group = max(1, math.ceil(opts.scenarios / groups))
    context = load_context(folder)
    plan = generate_scenarios(context, list(MAGNITUDES), MAGNITUDES, per_group, opts.seed)
    print(
        f"robustness bench: {context.robot.desc.name} ({folder}), {len(plan)} scenarios "
        f"({per_group} per family and magnitude + paper rows), {opts.steps} steps, "
        f"cores {os.cpu_count()}",
        flush=True,
    )
    walks = {
        f"DOP853 {REFERENCE_TOL:g}": {"dt": 0.0, "tol": REFERENCE_TOL},
        f"DOP853 {opts.tol:g}": {"dt": 0.0, "tol": opts.tol},
        f"RK4 dt {opts.dt:g} s": {"dt": opts.dt},
    }
    names = list(walks)
    default = names[-1]
    results = {}
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        client2, cluster2 = warm_client(2, folder, opts.dt)
        try:
            for k, (name, walk) in enumerate(walks.items()):
                results[name] = study(folder, client2, tmp / f"w{k}", walk, per_group,
                                      opts.steps, opts.seed)  # fmt: skip
                print(f"  {name}: {results[name].summary['wall_seconds']:.1f} s", flush=True)
        finally:
            client2.close()
            cluster2.close()
        client1, cluster1 = warm_client(1, folder, opts.dt)
        try:
            one = study(folder, client1, tmp / "one", walks[default], per_group,
                        opts.steps, opts.seed)  # fmt: skip
        finally:
            client1.close()
            cluster1.close()
    ref = results[names[0]]
    n = len(ref.outcomes)
    report: dict = {"model": context.robot.desc.name, "scenarios": n, "steps": opts.steps,
                    "walks": {}}  # fmt: skip
    base = throughput(ref.outcomes)
    for name in names:
        res = results[name]
        entry = {
            "steps_per_second_per_core": throughput(res.outcomes),
            "steps_per_second_per_core_walked": throughput(res.outcomes, ("walked",)),
            "steps_per_cpu_second": throughput(res.outcomes, clock="cpu_seconds"),
            "seconds_per_scenario": sum(o.seconds for o in res.outcomes) / n,
            "falls": sum(o.fell for o in res.outcomes),
            "causes": causes(res.outcomes),
        }
        entry["speed_ratio_to_reference"] = entry["steps_per_second_per_core"] / base
        if name != names[0]:
            entry |= compare(ref, res)
        report["walks"][name] = entry
        print(
            f"  {name}: {entry['steps_per_second_per_core']:.2f} walk steps/s per core "
            f"({entry['speed_ratio_to_reference']:.2f}× the reference; "
            f"{entry['steps_per_second_per_core_walked']:.2f} over the scenarios that walked "
            f"all steps; {entry['steps_per_cpu_second']:.2f} per CPU second), "
            f"{entry['seconds_per_scenario']:.2f} s per scenario, "
            f"{entry['falls']} falls {entry['causes']}"
        )
        if "agreement" in entry:
            print(f"    outcomes agree with the reference (fell, failure step): "
                  f"{entry['agreement'] * n:.0f}/{n} = {entry['agreement']:.3f}, the cause "
                  f"too in {entry['same_cause']}; largest difference of the final section "
                  f"error {entry['max_final_section_error_abs_diff']:.2e} (absolute), of the "
                  f"peak friction ratio {entry['max_peak_friction_rel_diff']:.2e} "
                  f"(relative)")  # fmt: skip
            for line in entry["disagreements"]:
                print(f"      differs: {line}")
    two = results[default]
    wall1, wall2 = one.summary["wall_seconds"], two.summary["wall_seconds"]
    print(
        f"  scaling ({len(one.outcomes)} scenarios, {default}): 1 worker {wall1:.1f} s, "
        f"2 workers {wall2:.1f} s, ratio {wall1 / wall2:.2f}"
    )
    report["scaling"] = {"walk": default, "scenarios": len(one.outcomes), "wall_1": wall1,
                         "wall_2": wall2, "ratio": wall1 / wall2}  # fmt: skip
    print(json.dumps(report))


if __name__ == "__main__":
    main()
