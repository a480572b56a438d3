"""Regenerate the shipped reference gaits (``src/hybridstab/gait/data/MODEL``).

Runs ``hybridstab gait MODEL --speed 0.6`` with the default design settings for each
robot. Deterministic for a given machine; IPOPT's path (and so the last digits) may differ
between machines, which is why tests check the acceptance figures, not equality.

    .venv/bin/python tools/reference_gaits.py [MODEL ...]
"""

import sys
from pathlib import Path

from hybridstab.cli import main

MODELS = ("rabbit", "humanoid3d", "five_link_3d")
DATA = Path(__file__).resolve().parents[1] / "src" / "hybridstab" / "gait" / "data"

if __name__ == "__main__":
    for model in sys.argv[1:] or MODELS:
        code = main(["gait", model, "--speed", "0.6", "--out", str(DATA / model)])
        if code:
            sys.exit(code)
