"""Benchmark: wall time of ``hybridstab gait humanoid3d --speed 0.6``, cold and warm.

Run: ``python bench/gait.py [MODEL]``. Both runs happen side by side in this process's
session: first with an empty compiled-model cache (cold: every CasADi function is
generated and compiled), then again with the cache it left (warm). It prints both wall
times, their ratio, the goal (warm ≤ 60 s on 2 cores) and the stage times the command
reported. The gait itself is the same both times (deterministic for a given seed). The
compiled code depends on the robot only (the controller's numbers are inputs), so a new
gait (another speed or seed) runs warm too.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def run(model: str, cache: Path, out: Path) -> tuple[float, dict, str]:
    env = {**os.environ, "HYBRIDSTAB_CACHE_DIR": str(cache)}
    cmd = [sys.executable, "-m", "hybridstab.cli", "gait", model, "--speed", "0.6"]
    t0 = time.perf_counter()
    proc = subprocess.run(
        [*cmd, "--out", str(out)], env=env, capture_output=True, text=True, check=True
    )
    elapsed = time.perf_counter() - t0
    return elapsed, json.loads((out / "gait.json").read_text()), proc.stderr


def main() -> None:
    model = sys.argv[1] if len(sys.argv) > 1 else "humanoid3d"
    with tempfile.TemporaryDirectory() as tmp:
        cache = Path(tmp) / "cache"
        cold, meta, log = run(model, cache, Path(tmp) / "cold")
        warm, meta_w, _ = run(model, cache, Path(tmp) / "warm")
    ipopt = sum(level["seconds"] for level in meta["optimizer"]["mesh"])
    print(f"hybridstab gait {model} --speed 0.6  (cores: {os.cpu_count()})")
    print(f"  cold cache   {cold:7.1f} s")
    print(f"  warm cache   {warm:7.1f} s   (goal ≤ 60 s)   cold/warm = {cold / warm:.2f}")
    print(f"  IPOPT (all meshes) {ipopt:.1f} s of the cold run")
    print(
        f"  speed {meta['speed']:.4f} m/s, CMT {meta['cmt']:.4f}, same gait warm: "
        f"{abs(meta_w['cmt'] - meta['cmt']) < 1e-9}"
    )
    print("  cold run's progress:\n    " + log.strip().replace("\n", "\n    "))


if __name__ == "__main__":
    main()
