"""Benchmark: wall time of the main job's design, by part and by kind of work.

Run: ``python bench/design.py [--model humanoid3d] [--compare]``.

On the model's shipped reference gait, after one controller and one observer pass with
sensitivities (which compile or load every function the design calls), it runs the design
of ``hybridstab reproduce`` (``DesignPlan()``: the controller's H∞ refinement from four
starts) on a fresh run folder in this process, as ``hybridstab design`` does, then the same
from one start (``--h2-starts 1``), without the refinement (``--no-h2``, the paper's
design), with its H2 form from one start, and an earlier default: the paper's kind of
observer start (``--omega 20``, an unstable η0 that the BMI must work on; the default
ω = 200 starts from an observer already past its targets) with the start and transient
refinements. Per part it prints the iterations, the objective
initial → final and the wall time, split into the exact sensitivities, the convex
subproblems (SDP) and the true-value checks on the nonlinear model; then each total and
its ratios to issue 20's goal (≤ 20 s on 2 cores) and issue 21's bound on the whole
robust design (≤ 45 s). ``--compare`` also designs the
controller and the observer by each method (``bmi``, ``spectral``) from
ξ0 and η0. The last line is the same as JSON.
"""

from __future__ import annotations

import argparse
import json
import shutil
import tempfile
import time
from pathlib import Path

from hybridstab.control import NominalOrbit, default_gain, selector
from hybridstab.design import OrbitLinearization
from hybridstab.design.runs import DesignPlan, DesignRun, run_plan
from hybridstab.design.stabilize import design_controller, design_observer
from hybridstab.gait.files import REFERENCE_DIR, reference_gait

GOAL_SECONDS = 20.0
BOUND_SECONDS = 45.0
PAPER_OMEGA = 20.0


def by_kind(iterations: list[dict]) -> dict[str, float]:
    """Seconds of a part's iterations summed by kind of work."""
    parts: dict[str, float] = {}
    for it in iterations:
        for key, value in it["seconds"].items():
            parts[key] = parts.get(key, 0.0) + value
    return parts


def main_job_design(model: str, plan: DesignPlan) -> dict:
    """``plan`` on a fresh copy of the shipped gait: per part its figures and wall time
    (from the part's end to the next one's)."""
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        for name in ("gait.json", "gait.npz"):
            shutil.copy(REFERENCE_DIR / model / name, folder / name)
        run = DesignRun.open(folder, omega=plan.omega)
        start = time.perf_counter()
        ends: dict[str, float] = {}
        run_plan(run, plan, done=lambda part, record: ends.setdefault(
            part, time.perf_counter() - start))  # fmt: skip
        total = time.perf_counter() - start
        rows, previous = [], 0.0
        for part in ("controller", "observer", "h2", "start", "transient"):
            record = run.record.get(part)
            if record is None:
                continue
            iterations = record["iterations"]
            key = "kick" if part in ("h2", "start", "transient") else "rho"
            rows.append({
                "part": part,
                "iterations": len(iterations),
                "initial": record[f"{key}_initial"],
                "final": record[f"{key}_final"],
                "seconds": ends[part] - previous,
                "by_kind": by_kind(iterations),
            })  # fmt: skip
            previous = ends[part]
        rows.append({"part": "separation check", "seconds": total - previous})
        return {"total_seconds": total, "parts": rows}


def compare(model: str) -> list[dict]:
    """Controller and observer designs from ξ0, η0 by each method."""
    nominal = NominalOrbit.from_gait(reference_gait(model))
    lin = OrbitLinearization(nominal)
    rows = []
    for method in ("bmi", "spectral"):
        for kind in ("controller", "observer"):
            start = time.perf_counter()
            if kind == "controller":
                state = design_controller(lin, selector(nominal.robot), method=method,
                                          max_iter=10)  # fmt: skip
            else:
                state = design_observer(lin, default_gain(nominal), method=method, max_iter=25)
            rows.append({
                "part": kind, "method": method, "iterations": len(state.iterations),
                "initial": state.value_initial, "final": state.value,
                "seconds": time.perf_counter() - start,
                "by_kind": by_kind([it.to_json() for it in state.iterations]),
            })  # fmt: skip
    return rows


def line(row: dict) -> str:
    head = f"{row['part']:17} {row.get('method', ''):9}"
    if "iterations" not in row:
        return f"{head} {row['seconds']:6.1f} s"
    kinds = ", ".join(f"{k} {v:.1f} s" for k, v in row["by_kind"].items())
    return (f"{head} {row['initial']:.4g} → {row['final']:.4g} in {row['iterations']:2d} "
            f"iterations, {row['seconds']:6.1f} s ({kinds})")  # fmt: skip


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", default="humanoid3d")
    parser.add_argument("--compare", action="store_true")
    args = parser.parse_args()

    nominal = NominalOrbit.from_gait(reference_gait(args.model))
    lin = OrbitLinearization(nominal)
    start = time.perf_counter()
    lin.controller(selector(nominal.robot))  # warm up: compile or load every function
    lin.observer(default_gain(nominal))
    print(f"warm-up (compile or load, one pass of each block) {time.perf_counter() - start:.1f} s")
    out: dict = {"model": args.model, "goal_seconds": GOAL_SECONDS,
                 "bound_seconds": BOUND_SECONDS}
    plans = {
        "main job": DesignPlan(),
        "main job --h2-starts 1": DesignPlan(h2_starts=1),
        "main job --no-h2 (the paper's design)": DesignPlan(h2=False),
        "main job --h2-norm h2 --h2-starts 1": DesignPlan(h2_norm="h2", h2_starts=1),
        "--omega 20 --start --transient --no-h2": DesignPlan(
            omega=PAPER_OMEGA, start=True, transient=True, h2=False
        ),
    }
    for name, plan in plans.items():
        result = main_job_design(args.model, plan)
        parts = [p for p in ("h2", "start", "transient") if getattr(plan, p)]
        print(f"{name} (ω {plan.omega:g}: controller, observer{''.join(', ' + p for p in parts)})")
        for row in result["parts"]:
            print(line(row), flush=True)
        total = result["total_seconds"]
        print(f"total {total:.1f} s = {total / GOAL_SECONDS:.2f}× the goal ({GOAL_SECONDS:g} s), "
              f"{total / BOUND_SECONDS:.2f}× the bound ({BOUND_SECONDS:g} s)")
        out[name] = {"omega": plan.omega, **result, "ratio_to_goal": total / GOAL_SECONDS,
                     "ratio_to_bound": total / BOUND_SECONDS}
    if args.compare:
        out["methods"] = compare(args.model)
        for row in out["methods"]:
            print(line(row), flush=True)
    print(json.dumps(out))


if __name__ == "__main__":
    main()
