"""The README's two set-up commands stay true: `.ci/run` runs the test command verbatim,
and the main job is `hybridstab reproduce`."""

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _blocks_after(text: str, heading: str) -> str:
    after = text[text.index(heading) :]
    return re.search(r"```bash\n(.*?)\n```", after, re.S).group(1).strip()


def test_ci_runs_the_readme_test_command_and_the_main_job_is_reproduce():
    readme = (ROOT / "README.md").read_text()
    tests = _blocks_after(readme, "Run the tests")
    ci = (ROOT / ".ci" / "run").read_text().strip().splitlines()[-1]
    assert ci == tests
    main_job = _blocks_after(readme, "Main job")
    assert main_job.endswith(".venv/bin/hybridstab reproduce")
