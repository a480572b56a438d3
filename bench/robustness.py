"""Benchmark: the robustness study's tolerance against the 1e-12 reference, and its scaling.

Run: ``python bench/robustness.py [--folder DIR] [--scenarios N] [--steps K] [--tol T]``.
On the humanoid main job's design (``runs/humanoid``, made with ``hybridstab reproduce``
when absent, ~3 min; or ``--folder``) it walks N random scenarios (default 100, split over
``estimation`` at 0.5 and 1 × the paper's error norm and ``offset`` at 0.05 and 0.1, plus
the paper-direction rows), all measured side by side in this one run:

1. the study at the reference tolerance (1e-12, the walk's default) on 2 local workers;
2. the same scenarios at the study tolerance (``--tol``, default the study's 1e-8);
3. the agreement of their outcomes: whether each scenario fell, and at which step (with
   the largest relative difference of the final section error where both walked on);
4. walk steps per second per core at each tolerance (steps completed / walk seconds,
   summed over the scenarios; a fall's last step costs time but is not counted, so this is
   also given over the scenarios that walked all their steps), and seconds per scenario;
5. the 1 → 2 worker scaling: the wall time of the first M scenarios (``--scaling``,
   default 20) on a warm 1-worker cluster over that on a warm 2-worker cluster.

Workers are started and warmed (folder loaded) before any timing. The last line is the
same as JSON.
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

from hybridstab.study.robustness import (
    STUDY_TOL,
    generate_scenarios,
    load_context,
    run_study,
)

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_FOLDER = ROOT / "runs" / "humanoid"
MAGNITUDES = {"estimation": [0.5, 1.0], "offset": [0.05, 0.1]}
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


def _warm(folder: str) -> str:
    return load_context(folder).digest


def warm_client(workers: int, folder: Path):
    from dask.distributed import Client, LocalCluster

    cluster = LocalCluster(
        n_workers=workers, threads_per_worker=1, processes=True, dashboard_address=None
    )
    client = Client(cluster, set_as_default=False)
    client.run(_warm, str(folder))  # every worker loads the folder once
    return client, cluster


def study(folder, client, out, tol, scenarios, steps, seed):
    result = run_study(
        folder, client=client, out=out, tol=tol, scenarios=scenarios, steps=steps, seed=seed,
        families=list(MAGNITUDES), magnitudes=MAGNITUDES, show_progress=False, figures=False,
    )  # fmt: skip
    return result


def throughput(outcomes, statuses=("walked", "fell")) -> float:
    """Steps completed per second of walking, over the scenarios of these statuses."""
    chosen = [o for o in outcomes if o.status in statuses]
    seconds = sum(o.seconds for o in chosen)
    return sum(o.steps for o in chosen) / seconds if seconds > 0 else math.nan


def causes(outcomes) -> dict[str, int]:
    counts: dict[str, int] = {}
    for o in outcomes:
        if o.fell:
            counts[o.cause] = counts.get(o.cause, 0) + 1
    return dict(sorted(counts.items()))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--folder", type=Path, default=DEFAULT_FOLDER)
    parser.add_argument("--scenarios", type=int, default=100, help="random scenarios in all")
    parser.add_argument("--steps", type=int, default=30)
    parser.add_argument("--tol", type=float, default=STUDY_TOL)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--scaling", type=int, default=20, help="scenarios of the scaling run")
    opts = parser.parse_args()
    folder = ensure_folder(opts.folder)
    groups = sum(len(v) for v in MAGNITUDES.values())
    per_group = max(1, math.ceil(opts.scenarios / groups))
    scaling_per_group = max(1, math.ceil(min(opts.scaling, opts.scenarios) / groups))
    context = load_context(folder)
    plan = generate_scenarios(context, list(MAGNITUDES), MAGNITUDES, per_group, opts.seed)
    print(
        f"robustness bench: {context.robot.desc.name} ({folder}), {len(plan)} scenarios "
        f"({per_group} per family and magnitude + paper rows), {opts.steps} steps, "
        f"cores {os.cpu_count()}",
        flush=True,
    )
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        client2, cluster2 = warm_client(2, folder)
        try:
            ref = study(folder, client2, tmp / "ref", REFERENCE_TOL, per_group, opts.steps,
                        opts.seed)  # fmt: skip
            fast = study(folder, client2, tmp / "fast", opts.tol, per_group, opts.steps,
                         opts.seed)  # fmt: skip
            two = study(folder, client2, tmp / "two", opts.tol, scaling_per_group, opts.steps,
                        opts.seed)  # fmt: skip
        finally:
            client2.close()
            cluster2.close()
        client1, cluster1 = warm_client(1, folder)
        try:
            one = study(folder, client1, tmp / "one", opts.tol, scaling_per_group, opts.steps,
                        opts.seed)  # fmt: skip
        finally:
            client1.close()
            cluster1.close()
    by_key = {o.key: o for o in fast.outcomes}
    agree, differ, section = 0, [], 0.0
    for o in ref.outcomes:
        f = by_key[o.key]
        if (o.fell, o.failure_step, o.status) == (f.fell, f.failure_step, f.status):
            agree += 1
        else:
            differ.append(f"{o.key}: {o.status} {o.failure_step} vs {f.status} {f.failure_step}")
        if o.status == f.status == "walked" and o.final_section_error:
            rel = abs(f.final_section_error - o.final_section_error) / o.final_section_error
            section = max(section, rel)
    n = len(ref.outcomes)
    rates = {REFERENCE_TOL: throughput(ref.outcomes), opts.tol: throughput(fast.outcomes)}
    walking = {
        REFERENCE_TOL: throughput(ref.outcomes, ("walked",)),
        opts.tol: throughput(fast.outcomes, ("walked",)),
    }
    scenario_seconds = {
        REFERENCE_TOL: sum(o.seconds for o in ref.outcomes) / n,
        opts.tol: sum(o.seconds for o in fast.outcomes) / n,
    }
    wall1, wall2 = one.summary["wall_seconds"], two.summary["wall_seconds"]
    falls = {
        "reference": sum(o.fell for o in ref.outcomes),
        "study": sum(o.fell for o in fast.outcomes),
    }
    print(f"  outcomes agree (fell, failure step): {agree}/{n} = {agree / n:.3f}")
    for line in differ:
        print(f"    differs: {line}")
    print(
        f"  falls: {falls['reference']} at {REFERENCE_TOL:g} {causes(ref.outcomes)}, "
        f"{falls['study']} at {opts.tol:g} {causes(fast.outcomes)}"
    )
    print(f"  largest relative difference of the final section error (both walked): {section:.2e}")
    for tol, rate in rates.items():
        print(
            f"  tol {tol:g}: {rate:.2f} walk steps/s per core (all scenarios; the failing "
            f"step's time counted, not the step), {walking[tol]:.2f} over the scenarios "
            f"that walked all steps; {scenario_seconds[tol]:.2f} s per scenario"
        )
    print(f"  speed-up of tol {opts.tol:g} over {REFERENCE_TOL:g}: "
          f"{rates[opts.tol] / rates[REFERENCE_TOL]:.2f}×")  # fmt: skip
    print(
        f"  scaling ({len(one.outcomes)} scenarios at {opts.tol:g}): 1 worker {wall1:.1f} s, "
        f"2 workers {wall2:.1f} s, ratio {wall1 / wall2:.2f}"
    )
    print(
        json.dumps(
            {
                "model": context.robot.desc.name,
                "scenarios": n,
                "steps": opts.steps,
                "tol": opts.tol,
                "reference_tol": REFERENCE_TOL,
                "agreement": agree / n,
                "disagreements": differ,
                "falls": falls,
                "max_section_error_rel_diff": section,
                "steps_per_second_per_core": {f"{k:g}": v for k, v in rates.items()},
                "steps_per_second_per_core_walked": {f"{k:g}": v for k, v in walking.items()},
                "seconds_per_scenario": {f"{k:g}": v for k, v in scenario_seconds.items()},
                "causes": {"reference": causes(ref.outcomes), "study": causes(fast.outcomes)},
                "scaling": {
                    "scenarios": len(one.outcomes),
                    "wall_1": wall1,
                    "wall_2": wall2,
                    "ratio": wall1 / wall2,
                },  # fmt: skip
            }
        )
    )


if __name__ == "__main__":
    main()
