"""Benchmark: wall time of the controller and observer designs, by part and by method.

Run: ``python bench/design.py [--model humanoid3d] [--methods bmi,spectral]
[--controller-iter 10] [--observer-iter 25] [--transient]``.

On the model's shipped reference gait, after compiling its model (the orbit and one
A11/A22 pass warm every cache), each method designs the controller from ξ0 and the
observer from η0 (ω = 20) in the same process. Per design it prints the iterations, ρ
initial → final, and the wall time split into the parts of an iteration: exact
sensitivities, the step's convex or smooth subproblem, and the true-ρ check on the nonlinear
model. The goal (issue 6) is ≤ 20 s for both designs together on 2 cores; the last JSON
line has each method's total and its ratio to that goal. ``--transient`` then times the
observer's transient refinement (``design_observer_transient``, target 0.2) from the first
method's designed (ξ, η), split the same way (its true check is κ and ρ(A22)).
"""

from __future__ import annotations

import argparse
import json
import time

from hybridstab.control import NominalOrbit, default_gain, selector, unvec
from hybridstab.design import OrbitLinearization
from hybridstab.design.stabilize import (
    design_controller,
    design_observer,
    design_observer_transient,
    observer_gain,
)
from hybridstab.gait.files import reference_gait

GOAL_SECONDS = 20.0


def run(kind: str, lin: OrbitLinearization, method: str, max_iter: int, start_from=None) -> dict:
    nominal = lin.nominal
    start = time.perf_counter()
    if kind == "controller":
        state = design_controller(lin, selector(nominal.robot), method=method, max_iter=max_iter)
    elif kind == "observer":
        state = design_observer(lin, default_gain(nominal), method=method, max_iter=max_iter)
    else:
        H, gain = start_from
        state = design_observer_transient(lin, H, gain, target=0.2, max_iter=max_iter)
    wall = time.perf_counter() - start
    parts: dict[str, float] = {}
    for it in state.iterations:
        for key, value in it.seconds.items():
            parts[key] = parts.get(key, 0.0) + value
    return {
        "design": kind,
        "method": method,
        "iterations": len(state.iterations),
        "rho_initial": state.value_initial,
        "rho_final": state.value,
        "finished": state.finished,
        "seconds": wall,
        "by_part": parts,
        "p": state.p,
    }


def show(row: dict, symbol: str) -> dict:
    """Print one design's line (``symbol``: its objective, ρ or κ); returns the row."""
    parts = ", ".join(f"{k} {v:.1f} s" for k, v in row["by_part"].items())
    print(
        f"{row['design']:10} {row['method']:8} {symbol} {row['rho_initial']:.4g} → "
        f"{row['rho_final']:.4g} in {row['iterations']:2d} iterations, {row['seconds']:7.1f} s "
        f"({parts})",
        flush=True,
    )
    return row


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", default="humanoid3d")
    parser.add_argument("--methods", default="bmi,spectral")
    parser.add_argument("--controller-iter", type=int, default=10)
    parser.add_argument("--observer-iter", type=int, default=25)
    parser.add_argument("--transient", action="store_true")
    args = parser.parse_args()

    nominal = NominalOrbit.from_gait(reference_gait(args.model))
    lin = OrbitLinearization(nominal)
    lin.controller(selector(nominal.robot), sensitivities=False)  # warm the caches
    lin.observer(default_gain(nominal), sensitivities=False)
    rows = []
    for method in args.methods.split(","):
        for kind, cap in (("controller", args.controller_iter), ("observer", args.observer_iter)):
            rows.append(show(run(kind, lin, method, cap), "ρ"))
    if args.transient:
        first = [r for r in rows if r["method"] == args.methods.split(",")[0]]
        H = unvec(first[0]["p"], nominal.m)
        gain = observer_gain(first[1]["p"], nominal.robot.n)
        rows.append(show(run("transient", lin, "kick", 16, start_from=(H, gain)), "κ"))
    for row in rows:
        row.pop("p")
    totals = {}
    for method in args.methods.split(","):
        total = sum(r["seconds"] for r in rows if r["method"] == method)
        totals[method] = {"seconds": total, "ratio_to_goal": total / GOAL_SECONDS}
        print(f"{method:8} both designs {total:.1f} s = {total / GOAL_SECONDS:.1f}× the goal")
    print(json.dumps({"model": args.model, "goal_seconds": GOAL_SECONDS, "totals": totals,
                      "runs": rows}))  # fmt: skip


if __name__ == "__main__":
    main()
