"""Benchmark: all sensitivities ∂A11/∂ξ and ∂A22/∂η, exact method vs central differences.

Run: ``python bench/sensitivities.py [--model humanoid3d] [--sample 6] [--all]``.

Both methods run on the same orbit, in the same process, at the same integration
tolerance (1e-10), after a warm-up pass of each block that builds (or loads from the
cache) every compiled function they call; it prints what it compiled:

* exact: one forward pass (Φ), one adjoint pass (Ψ) and Gauss–Legendre quadrature per
  block (``OrbitLinearization.controller`` / ``.observer``), all 54 + 271 parameters;
* central differences of Φ (IJRR'16 Theorem 2): two passes per parameter, relative step
  1e-4. Timed on ``--sample`` parameters per block spread over ξ and η (the cost per
  parameter does not depend on which), scaled to all of them; ``--all`` times every one.
  (At ξ0 most controller sensitivities vanish identically: H0 ν = 0 and c·ν = 0 leave only
  the torso yaw and roll columns of H; errors are relative to the block's largest entry.)

Accuracy of each, on the sampled parameters, against an independent reference:
Richardson-extrapolated central differences (steps 3e-3 and 6e-3) at tolerance 1e-12.
Prints a table and one JSON line with ``speedup`` (total central-difference time over
exact time).
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

from hybridstab.control import NominalOrbit, default_gain, selector, vec
from hybridstab.design import OrbitLinearization
from hybridstab.gait.files import reference_gait
from hybridstab.hybrid.compiled import cache_dir


def error(values: np.ndarray, reference: np.ndarray) -> float:
    """Worst entry error over the sampled parameters, relative to the largest reference
    entry (some sensitivities vanish identically, e.g. ξ in actuated columns at H0)."""
    return float(np.abs(values - reference).max() / np.abs(reference).max())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", default="humanoid3d")
    parser.add_argument("--sample", type=int, default=6)
    parser.add_argument("--all", action="store_true")
    args = parser.parse_args()

    # Warm up: the orbit, then one pass of each block, so that every compiled function the
    # timed passes call (model, closed loop, their Jacobians) is built, or loaded from the
    # cache, before the clock starts.
    cache = cache_dir()
    before = set(cache.glob("*")) if cache.is_dir() else set()
    t0 = time.perf_counter()
    nominal = NominalOrbit.from_gait(reference_gait(args.model))
    lin = OrbitLinearization(nominal, tol=1e-10)
    H0, gain = selector(nominal.robot), default_gain(nominal)
    xi, eta = vec(H0), gain.eta
    lin.controller(H0)
    lin.observer(gain)
    compiled = sorted(p.name for p in set(cache.glob("*")) - before) if cache.is_dir() else []
    print(f"warm-up {time.perf_counter() - t0:.1f} s: compiled {len(compiled)} new "
          f"librar{'y' if len(compiled) == 1 else 'ies'} into {cache}"
          + "".join(f"\n  {name}" for name in compiled))  # fmt: skip
    lin.forget()  # time the forward passes too

    t0 = time.perf_counter()
    ctrl = lin.controller(H0)
    t_ctrl = time.perf_counter() - t0
    t0 = time.perf_counter()
    obs = lin.observer(gain)
    t_obs = time.perf_counter() - t0

    rows = []
    fine = OrbitLinearization(nominal, tol=1e-12)
    for kind, params, stack, t_exact in (
        ("controller", xi, ctrl.dA11, t_ctrl),
        ("observer", eta, obs.dA22, t_obs),
    ):
        count = params.size if args.all else args.sample
        # Spread over the parameters, always including the first (a torso-yaw column of H,
        # which moves A11) and the last (ε for the observer).
        pool = sorted(set(np.linspace(0, params.size - 1, count).astype(int).tolist()))
        t0 = time.perf_counter()
        cd = lin.central_differences(kind, params, pool, step=1e-4, richardson=False)
        t_cd = (time.perf_counter() - t0) / len(pool) * params.size
        ref = fine.central_differences(kind, params, pool)
        rows.append(
            {
                "block": kind,
                "parameters": int(params.size),
                "exact_seconds": t_exact,
                "central_differences_seconds": t_cd,
                "timed_parameters": len(pool),
                "exact_error": error(stack[pool], ref),
                "central_differences_error": error(cd, ref),
            }
        )
    total_exact = sum(r["exact_seconds"] for r in rows)
    total_cd = sum(r["central_differences_seconds"] for r in rows)
    head = ("block", "params", "exact", "cent.diff", "ratio", "err exact", "err CD")
    widths = (-11, 6, 9, 10, 7, 10, 9)
    print(
        " ".join(f"{h:<{-w}}" if w < 0 else f"{h:>{w}}" for h, w in zip(head, widths, strict=True))
    )
    for r in rows:
        print(
            f"{r['block']:11} {r['parameters']:6d} {r['exact_seconds']:8.1f}s "
            f"{r['central_differences_seconds']:9.1f}s "
            f"{r['central_differences_seconds'] / r['exact_seconds']:7.1f} "
            f"{r['exact_error']:10.1e} {r['central_differences_error']:9.1e}"
        )
    ratio = total_cd / total_exact
    print(f"{'all':11} {xi.size + eta.size:6d} {total_exact:8.1f}s {total_cd:9.1f}s {ratio:7.1f}")
    print(json.dumps({"model": args.model, "speedup": ratio, "blocks": rows}))


if __name__ == "__main__":
    main()
