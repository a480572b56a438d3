"""Regenerate the shipped reference gaits (``src/hybridstab/gait/data/MODEL``).

Runs ``hybridstab gait MODEL --speed 0.6`` with the default design settings for each
robot. Deterministic for a given machine; IPOPT's path (and so the last digits) may differ
between machines, which is why tests check the acceptance figures, not equality.

    .venv/bin/python tools/reference_gaits.py [MODEL ...]
"""

import sys
from pathlib import Path

from hybridstab.cli import main

MODELS = ("rabbit", "five_link_3d", "humanoid3d")
# The five-link biped's CMT estimate does not settle under refinement (0.105, 0.109, 0.119,
# 0.129 at 16, 24, 36, 54 intervals): its reference is the 16-interval optimum.
EXTRA = {"five_link_3d": ["--no-refine"]}
DATA = Path(__file__).resolve().parents[1] / "src" / "hybridstab" / "gait" / "data"

if __name__ == "__main__":
    for model in sys.argv[1:] or MODELS:
        args = ["gait", model, "--speed", "0.6", "--out", str(DATA / model)]
        code = main(args + EXTRA.get(model, []))
        if code:
            sys.exit(code)
