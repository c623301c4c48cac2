"""The job time limit, defined once: how much wall time a solve is given, and when the
worker stops a solve that ignores it.

A job may ask for any `max_wall_time_s`; the service gives it at most `job_timeout_s`
(`FAISCEAU_JOB_TIMEOUT_S`). The API applies the rule at submit and restart (so the stored
options and the submitter's notice say what the job will get), and the worker applies it
again with what its attempt has already spent (reading the input), so the limit holds for
each attempt from its start. The solver
then stops itself at its own `max_wall_time_s` (status `max_wall_time`, best solution so
far); the worker fails the job only as a backstop, when an iteration report comes
`grace_s` past the limit after the previous one was already past it. RQ's hard timeout
(`worker.queue.HARD_TIMEOUT_GRACE_S` later) covers an iteration that never ends.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from solver import SolverOptions

    from .settings import Settings

# The least wall time a solve is given, so a job whose input took all of its limit to read
# still runs its first evaluation and ends `max_wall_time` with its input as the solution.
MIN_SOLVE_BUDGET_S = 1e-3
BACKSTOP_GRACE_S = 1.0


def wall_time_cap(requested_s: float, remaining_s: float) -> float:
    """The effective `max_wall_time_s` of a solve: what the job asked for, at most what is
    left of the job time limit (`remaining_s`), and never under `MIN_SOLVE_BUDGET_S`
    unless the job asked for less."""
    return min(requested_s, max(remaining_s, MIN_SOLVE_BUDGET_S))


def within_budget(options: SolverOptions, remaining_s: float) -> SolverOptions:
    """`options` with `max_wall_time_s` as `wall_time_cap` makes it (the same object when
    it is unchanged)."""
    cap = wall_time_cap(options.max_wall_time_s, remaining_s)
    if cap == options.max_wall_time_s:
        return options
    return options.model_copy(update={"max_wall_time_s": cap})


def capped_options(options: SolverOptions, settings: Settings,
                   elapsed_s: float = 0.0) -> SolverOptions:
    """`options` within the job time limit of `settings`, `elapsed_s` of it already spent
    (0 at submit; the attempt's time so far in the worker)."""
    return within_budget(options, settings.job_timeout_s - elapsed_s)


def ignored_limit(previous_report_s: float, settings: Settings,
                  grace_s: float = BACKSTOP_GRACE_S) -> bool:
    """Whether a solve ignored its limit: its previous iteration report came (at
    `previous_report_s` into the attempt) more than `grace_s` past `job_timeout_s`, and it
    still reported again."""
    return previous_report_s > settings.job_timeout_s + grace_s
