"""A job's input and its covariance, as the worker writes them and the API reads them.

The input blob is a BAL file (plain, bz2 or gzip) or a .zip of a COLMAP model, told apart
by the zip's magic bytes. The covariance of a solve asked for with `options.covariance` is
stored beside the solution, in the job's result hash, as the npz of
`solver.covariance.Covariance.npz_bytes`; when it could not be computed the summary says why
in `covariance_error`, and the job still succeeds with its solution.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from redis.client import Pipeline

from .store import JobStore

if TYPE_CHECKING:
    from solver import BALProblem, SolverOptions
    from solver.colmap import ColmapMapping
    from solver.report import SolveSummary

ZIP_MAGIC = b"PK\x03\x04"
COVARIANCE_FIELD = "covariance"


def is_zip(head: bytes) -> bool:
    """Whether an upload starting with `head` is a .zip (a COLMAP model)."""
    return head.startswith(ZIP_MAGIC)


def input_is_zip(store: JobStore, job_id: str) -> bool:
    """Whether job `job_id`'s stored input is a .zip of a COLMAP model."""
    first = store.redis.lindex(store.keys.input(job_id), 0)
    return first is not None and is_zip(first)


def read_job_problem(store: JobStore, job_id: str, max_decompressed_bytes: int
                     ) -> tuple[BALProblem, ColmapMapping | None]:
    """The BAL problem of job `job_id`'s input, with the mapping back into its COLMAP model
    when the input is one (None for a BAL file). Raises the solver's format errors
    (BALFormatError, ColmapFormatError), which name the line (and the file in the zip)."""
    from solver import read_bal

    if input_is_zip(store, job_id):
        from solver.colmap import read_problem_zip

        return read_problem_zip(store.input_bytes(job_id), max_bytes=max_decompressed_bytes)
    return read_bal(store.iter_input(job_id), max_decompressed_bytes=max_decompressed_bytes), None


def covariance_after_solve(summary: SolveSummary, problem: BALProblem, options: SolverOptions,
                    partial: bool) -> tuple[SolveSummary, bytes | None, str | None]:
    """After a solve of `problem` asked for `options.covariance`: the summary with the
    covariance, its npz, and None; or, when it cannot be computed (a free gauge under
    `covariance_gauge` "refuse", a solve stopped early), the summary unchanged, None and a
    sentence saying why. A refused covariance never fails the job: the solution stands."""
    from solver import SolverError
    from solver.bundle import with_covariance as compute

    if partial:
        return summary, None, ("The covariance was not computed: the solve was stopped "
                               f"before it finished ({summary.status}).")
    try:
        summary = compute(summary, problem, options)
    except SolverError as err:
        return summary, None, f"The covariance was not computed: {err}."
    return summary, summary.covariance.npz_bytes(), None


def save_covariance(store: JobStore, job_id: str, npz: bytes, pipe: Pipeline) -> None:
    """Store the covariance npz in the job's result hash (it expires with the result)."""
    pipe.hset(store.keys.result(job_id), COVARIANCE_FIELD, npz)


def load_covariance(store: JobStore, job_id: str) -> bytes | None:
    """The stored covariance npz of job `job_id`, or None."""
    value: Any = store.redis.hget(store.keys.result(job_id), COVARIANCE_FIELD)
    return bytes(value) if value is not None else None
