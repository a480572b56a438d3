"""``hybridstab`` console script and ``python -m hybridstab``: Ctrl-C exits with 130 and one
line from the first instant, before the command-line module's heavy imports are done."""

from __future__ import annotations

import sys


def main() -> int:
    try:
        from .cli import main as run
    except KeyboardInterrupt:
        print("hybridstab: interrupted", file=sys.stderr)
        return 130
    return run()


if __name__ == "__main__":
    sys.exit(main())
