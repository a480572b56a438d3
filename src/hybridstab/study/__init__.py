"""Studies built on the walk: Monte-Carlo robustness of a designed run folder (issue 17)."""

from .robustness import (
    FAMILIES,
    STUDY_TOL,
    Outcome,
    Scenario,
    StudyError,
    StudyResult,
    generate_scenarios,
    load_context,
    run_scenario,
    run_study,
    wilson_interval,
)

__all__ = [
    "FAMILIES",
    "STUDY_TOL",
    "Outcome",
    "Scenario",
    "StudyError",
    "StudyResult",
    "generate_scenarios",
    "load_context",
    "run_scenario",
    "run_study",
    "wilson_interval",
]
