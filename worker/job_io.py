"""A job's input and its covariance, as the worker writes them and the API reads them.

The input blob is a BAL file (plain, bz2 or gzip) or a .zip of a COLMAP model, told apart
by the zip's magic bytes. The API checks it as it streams in (`service.ingest`) and stores
it as uploaded. Its values are parsed once: by the API for a COLMAP model its check read
whole, which stores that problem; else by the first stage that needs them (the worker,
normally; `/scene` of a job still queued), whose `read_job_problem` parses the blob and
stores the problem's arrays beside it as a compact npz (`Keys.problem`); the API's check
of a BAL file keeps no values, so that it never holds an upload whole. Every later reader
(a later attempt, the `bal`, `ply` and `colmap-*` result formats, `/scene`, a restart)
loads that npz instead. The blob stays: a restart copies it, and the `colmap-text` and
`colmap-bin` results of a COLMAP upload are written back into its model, which only the
blob holds.

The covariance of a solve asked for with `options.covariance` is stored beside the
solution, in the job's result hash, as the npz of `solver.covariance.Covariance.npz_bytes`;
when it could not be computed the summary says why in `covariance_error`, and the job
still succeeds with its solution.
"""

from __future__ import annotations

import io
import zipfile
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.lib import format as npy_format
from redis.client import Pipeline
from redis.exceptions import WatchError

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


def read_job_problem(store: JobStore, job_id: str, max_decompressed_bytes: int, *,
                     mapping: bool = True, observation_sigma_px: float = 1.0
                     ) -> tuple[BALProblem, ColmapMapping | None]:
    """The BAL problem of job `job_id`'s input, with the mapping back into its COLMAP model
    when the input is one and `mapping` is asked for (None for a BAL file, or when it is
    not). The one way to a job's input problem: from the stored parsed form when there is
    one, else parsed from the blob (and that parsed form stored). Raises the solver's
    format errors (BALFormatError, ColmapFormatError), which name the line (and the file in
    the zip). `observation_sigma_px`: the sigma of the observations a COLMAP model's
    sigma side file omits, where the blob is parsed here."""
    if not (mapping and input_is_zip(store, job_id)):
        stored: Any = store.redis.get(store.keys.problem(job_id))
        if stored is not None:
            return problem_from_npz(bytes(stored)), None
    problem, colmap = _parse_input(store, job_id, max_decompressed_bytes,
                                   observation_sigma_px)
    save_parsed(store, job_id, problem_npz(problem))
    return problem, colmap if mapping else None


def _parse_input(store: JobStore, job_id: str, max_decompressed_bytes: int,
                 observation_sigma_px: float = 1.0
                 ) -> tuple[BALProblem, ColmapMapping | None]:
    """The problem (and COLMAP mapping) of the stored blob, read by the solver's readers."""
    from solver import read_bal

    if input_is_zip(store, job_id):
        from solver.colmap import read_problem_zip

        return read_problem_zip(store.input_bytes(job_id), max_bytes=max_decompressed_bytes,
                                observation_sigma_px=observation_sigma_px)
    return read_bal(store.iter_input(job_id), max_decompressed_bytes=max_decompressed_bytes), None


# Deflate level 1: Ladybug's npz is 457 KB, written in 14 ms; level 6 makes 413 KB in 49 ms
# (`python -m bench.parsed_input --level N`).
PARSED_COMPRESSLEVEL = 1
_PARSED_FIELDS = ("cameras", "points", "camera_index", "point_index", "observations",
                  "observation_sigma", "observation_covariance")
_INDEX_FIELDS = ("camera_index", "point_index")


def problem_npz(problem: BALProblem) -> bytes:
    """The problem's arrays as an npz (the indices as int32 when they fit): what
    `problem_from_npz` reads back, value for value."""
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w", zipfile.ZIP_DEFLATED,
                         compresslevel=PARSED_COMPRESSLEVEL) as archive:
        for name in _PARSED_FIELDS:
            array = getattr(problem, name)
            if array is None:
                continue
            if name in _INDEX_FIELDS and (array.size == 0 or array.max() < 2**31):
                array = array.astype(np.int32)
            with archive.open(f"{name}.npy", "w") as member:
                npy_format.write_array(member, np.ascontiguousarray(array), allow_pickle=False)
    return buffer.getvalue()


def problem_from_npz(data: bytes) -> BALProblem:
    """The BALProblem of an npz written by `problem_npz`."""
    from solver import BALProblem

    with np.load(io.BytesIO(data), allow_pickle=False) as arrays:
        return BALProblem(**{name: arrays[name] for name in _PARSED_FIELDS
                             if name in arrays.files})


def save_parsed(store: JobStore, job_id: str, npz: bytes) -> None:
    """Store job `job_id`'s parsed problem beside its blob, expiring with it. Nothing is
    stored once the blob is gone (the job was deleted or expired) or while it changes: the
    next reader parses it again."""
    source, target = store.keys.input(job_id), store.keys.problem(job_id)
    with store.redis.pipeline() as pipe:
        try:
            pipe.watch(source)
            ttl_ms = int(pipe.pttl(source))
            if ttl_ms == -2:
                return
            pipe.multi()
            pipe.set(target, npz, px=ttl_ms if ttl_ms > 0 else None)
            pipe.execute()
        except WatchError:
            return


def covariance_after_solve(summary: SolveSummary, problem: BALProblem, options: SolverOptions,
                           partial: bool, keep_going: Callable[[], bool] | None = None
                           ) -> tuple[SolveSummary, bytes | None, str | None]:
    """After a solve of `problem` asked for `options.covariance`: the summary with the
    covariance, its npz, and None; or, when it cannot be computed (a free gauge under
    `covariance_gauge` "refuse", a solve stopped early, a cancel or the time limit while it
    is computed: `keep_going`, `solver.bundle.with_covariance`), the summary unchanged, None
    and a sentence saying why. A refused covariance never fails the job: the solution
    stands."""
    from solver import SolverError
    from solver.bundle import with_covariance as compute

    if partial:
        return summary, None, ("The covariance was not computed: the solve was stopped "
                               f"before it finished ({summary.status}).")
    try:
        summary = compute(summary, problem, options, keep_going=keep_going)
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
