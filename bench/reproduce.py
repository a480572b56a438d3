"""Benchmark: wall time of the main job, ``hybridstab reproduce``: cold, warm-cache, again.

Run: ``python bench/reproduce.py [--model humanoid3d] [--quick]``. Three runs side by side
in this process's session: into a fresh run folder with an empty compiled-model cache
(cold: every CasADi function is generated and compiled, every stage computed); into a
second fresh folder with that cache (warm-cache: every stage computed, nothing compiled);
and the same command again on that folder (again: every stage reused). It prints the three
wall times, their ratios to issue 20's goals (≤ 60 s, ≤ 45 s and ≤ 3 s on 2 cores), the
stage times of both computing runs from ``summary.json`` and the walk's convergence
figures; the last line is the same as JSON.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

GOALS = {"cold": 60.0, "warm-cache": 45.0, "again": 3.0}


def run(args: list[str], cache: Path, out: Path) -> float:
    env = {**os.environ, "HYBRIDSTAB_CACHE_DIR": str(cache)}
    cmd = [sys.executable, "-m", "hybridstab.cli", "reproduce", "--out", str(out), *args]
    start = time.perf_counter()
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True)
    if proc.returncode != 0:
        sys.exit(f"{' '.join(cmd)} exited {proc.returncode}:\n{proc.stderr[-2000:]}")
    return time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", default="humanoid3d")
    parser.add_argument("--quick", action="store_true")
    opts = parser.parse_args()
    args = ["--model", opts.model, *(["--quick"] if opts.quick else [])]
    with tempfile.TemporaryDirectory() as tmp:
        cache, cold, warm = Path(tmp) / "cache", Path(tmp) / "cold", Path(tmp) / "warm"
        seconds = {"cold": run(args, cache, cold)}
        stages = {"cold": json.loads((cold / "summary.json").read_text())["timings"]}
        seconds["warm-cache"] = run(args, cache, warm)
        summary = json.loads((warm / "summary.json").read_text())
        stages["warm-cache"] = summary["timings"]
        seconds["again"] = run(args, cache, warm)
    sim = summary["simulation"]
    print(f"hybridstab reproduce {' '.join(args)}  (cores: {os.cpu_count()})")
    for kind, value in seconds.items():
        goal = GOALS[kind]
        print(f"  {kind:10s} {value:7.1f} s   goal ≤ {goal:.0f} s   ratio {value / goal:.2f}")
    for kind, timings in stages.items():
        print(f"  {kind} stages: " + ", ".join(f"{k} {v:.1f} s" for k, v in timings.items()))
    print(
        f"  walk: {sim['steps']} steps, converged {sim.get('converged')}, section error "
        f"ratio {sim.get('section_error_ratio', float('nan')):.3g}, estimation error ratio "
        f"{sim.get('estimation_error_ratio', float('nan')):.3g}"
    )
    ratios = {kind: seconds[kind] / GOALS[kind] for kind in seconds}
    print(
        json.dumps(
            {
                "args": args,
                "seconds": seconds,
                "goals": GOALS,
                "ratio_to_goal": ratios,
                "stages": stages,
            }
        )
    )


if __name__ == "__main__":
    main()
