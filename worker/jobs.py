"""The RQ job function: one run of one job, given only its id.

Reads the job's input problem (`job_io.read_job_problem`: parsed from the input blob, a
format error failing the job with the parser's message, line included, and stored parsed
for every later reader; or, on a later attempt or a restart, loaded parsed), runs
`solver.solve`, appends every iteration to the job's stream, checks the cancel flag and
the time limit between iterations, stores the result (for a cancelled or time-limited
solve, its last accepted iterate, marked `partial`). Whatever happens, the job leaves
`running`. Every write of the attempt is fenced by its attempt number
(`JobStore.owned_write`): an attempt the watchdog gave up on (its worker was stopped, not
dead) stops at its next write and writes nothing more.
"""

from __future__ import annotations

import logging
import os
import socket
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

import numpy as np
from redis import Redis
from redis.exceptions import ConnectionError as RedisConnectionError
from redis.exceptions import TimeoutError as RedisTimeoutError

from . import time_limit
from .job_io import covariance_after_solve, read_job_problem, save_covariance
from .settings import Settings, get_settings
from .store import Checkpoint, JobStore, StaleAttempt
from .time_limit import within_budget as within_budget
from .webhooks import mark_due

log = logging.getLogger(__name__)


# The time limit's rule (the solver's own limit first, the worker's backstop after) is
# `worker.time_limit`'s; each report passes this module's grace to its backstop check.
BACKSTOP_GRACE_S = time_limit.BACKSTOP_GRACE_S
MIN_SOLVE_BUDGET_S = time_limit.MIN_SOLVE_BUDGET_S
# Solver terminations whose solution is the last accepted iterate of an interrupted solve.
PARTIAL_TERMINATIONS = frozenset({"cancelled", "max_wall_time"})


class JobTimeLimitExceeded(Exception):
    """Raised from the solve callback when the solve ignored the job's time limit."""


# A process about to stop asks its running job for a checkpoint at its next accepted
# iteration, so the attempt that resumes it loses nothing (`checkpoint_before_stop`).
_checkpoint_asked = threading.Event()
_checkpoint_stored = threading.Event()


def checkpoint_before_stop(timeout_s: float) -> bool:
    """Ask the job running in this process to store a checkpoint at its next accepted
    iteration, and wait up to `timeout_s` for it; whether one was stored. (Only where the
    settings keep checkpoints at all: `checkpoint_s` > 0.)"""
    _checkpoint_stored.clear()
    _checkpoint_asked.set()
    return _checkpoint_stored.wait(timeout_s)


def run_job(job_id: str) -> str:
    """Run job `job_id` to a terminal status; returns that status ("skipped" when the job
    was not queued any more: cancelled, deleted or taken by another worker; "superseded"
    when this attempt lost the job while it ran)."""
    settings = get_settings()
    store = JobStore(_connection(settings), settings.queue)
    return JobRun(store, settings, job_id, _worker_name()).run()


class JobRun:
    """One attempt at one job, owned by one worker."""

    def __init__(self, store: JobStore, settings: Settings, job_id: str, worker: str) -> None:
        self.store, self.settings, self.job_id, self.worker = store, settings, job_id, worker
        self.attempt = 0
        self.started = 0.0
        self.iterations = 0
        self.last_report_s = 0.0
        self.points_wanted = False
        # Iterations done by earlier attempts (a resumed run's reports continue from
        # there), the job's initial cost, and when the last checkpoint was stored.
        self.offset = 0
        self.initial_cost: float | None = None
        self.last_checkpoint_s = 0.0
        # A due checkpoint's (iteration, cameras, points), stored with the radius of that
        # iteration's report, which `solve` hands over just after the snapshot.
        self.pending_checkpoint: tuple[int, Any, Any] | None = None

    def run(self) -> str:
        attempt = self.store.claim(self.job_id, self.worker, self.settings.heartbeat_ttl_s)
        if attempt is None:
            return "skipped"
        self.attempt, self.started = attempt, time.monotonic()
        with self._heartbeat():
            try:
                status, fields = self._solve()
            except (RedisConnectionError, RedisTimeoutError):
                # The job store is gone: this attempt cannot record anything, so it is
                # abandoned; its heartbeat expires and the watchdog re-queues the job.
                log.warning("job %s: lost Redis mid-run; abandoning attempt %d",
                            self.job_id, self.attempt)
                raise
            except StaleAttempt as exc:
                log.warning("%s; this attempt stops and writes nothing more", exc)
                return "superseded"
            except JobTimeLimitExceeded:
                status, fields = "failed", {"error": (
                    f"the job exceeded its time limit of {self.settings.job_timeout_s:g} s")}
            except Exception as exc:  # every failure must end the job with a message
                status, fields = "failed", {"error": _describe(exc)}
                if not _is_expected(exc):
                    log.exception("job %s failed", self.job_id)
            if not self.store.finish(self.job_id, status, attempt=self.attempt,
                                     ttl_s=self.settings.result_ttl_s, **fields):
                log.warning("job %s: attempt %d no longer owns the job; its %s outcome is "
                            "dropped", self.job_id, self.attempt, status)
                return "superseded"
        try:
            mark_due(self.store, self.job_id)
        except Exception:  # the deliverers' sweep finds the ended job all the same
            log.warning("job %s: its webhook was not marked due", self.job_id, exc_info=True)
        self.store.record_run(self.iterations, time.monotonic() - self.started)
        return status

    def _solve(self) -> tuple[str, dict[str, Any]]:
        from solver import SolverOptions, solve

        record = self.store.get_job(self.job_id) or {}
        options = SolverOptions(**(record.get("options") or {}))
        problem = read_job_problem(self.store, self.job_id,
                                   self.settings.max_decompressed_bytes, mapping=False,
                                   observation_sigma_px=options.observation_sigma_px)[0]
        options, resume_from, resume_precision = self._resume(problem, options)
        options = time_limit.capped_options(options, self.settings, self._elapsed())
        options = within_thread_cap(options, self.settings.max_threads_per_job)
        self.points_wanted = self.store.points_wanted(self.job_id)
        self.last_checkpoint_s = self._elapsed()
        # Every iteration's solution reaches `_on_snapshot`, which applies snapshot_every
        # on the job's iteration numbers (a resumed run's do not start at 0).
        wanted = self.settings.snapshot_every > 0 or self.settings.checkpoint_s > 0
        # The covariance comes after the solve, so that a refused one keeps the solution.
        summary = solve(problem, options.model_copy(update={"covariance": False}),
                        self._on_iteration, snapshot_every=int(wanted),
                        snapshot_callback=self._on_snapshot, resume_from=resume_from,
                        resume_precision=resume_precision)
        covariance_error = None
        cancelled = summary.status == "cancelled"
        if options.covariance and summary.status != "failure":
            def keep_going() -> bool:
                nonlocal cancelled
                cancelled = cancelled or self.store.cancel_requested(self.job_id)
                return not cancelled

            summary, npz, covariance_error = covariance_after_solve(
                summary, problem, options, result_kind(summary.status) == "partial",
                keep_going)
            if npz is not None:
                self.store.owned_write(self.job_id, self.attempt, lambda pipe: save_covariance(
                    self.store, self.job_id, npz, pipe))
        fields: dict[str, Any] = {"summary": summary.record()}
        if covariance_error:
            fields["summary"]["covariance_error"] = covariance_error
        if self.offset:
            fields["summary"].update(resumed_from_iteration=self.offset,
                                     iterations=self.offset + summary.iterations,
                                     initial_cost=self.initial_cost)
        if summary.status == "failure":
            return "failed", {**fields, "error": f"the solver failed: {summary.message}"}
        # A solve stopped by a cancel or its time limit still returns its last accepted
        # iterate (as Ceres does on USER_FAILURE/termination): it is kept as the result.
        fields.update(cameras=summary.cameras, points=summary.points,
                      result_kind=result_kind(summary.status))
        # A cancel while the covariance was computed ends the job cancelled, its solution
        # (final) kept.
        return ("cancelled" if cancelled else "succeeded"), fields

    def _resume(self, problem: Any, options: Any) -> tuple[Any, tuple | None, str | None]:
        """From the last checkpoint of an earlier attempt, if there is one that fits: the
        options with the iterations left and the checkpoint's trust-region radius, its
        cameras and points to resume from (`solve`'s `resume_from`: the Jacobi scaling
        stays the problem's start's, so the run goes on as the interrupted one) and the
        precision phase it was in."""
        checkpoint = self.store.load_checkpoint(self.job_id) if self.attempt > 1 else None
        if (checkpoint is None or checkpoint.cameras.shape != problem.cameras.shape
                or checkpoint.points.shape != problem.points.shape):
            return options, None, None
        self.offset, self.initial_cost = checkpoint.iteration, checkpoint.initial_cost
        log.info("job %s: attempt %d resumes from iteration %d", self.job_id, self.attempt,
                 self.offset)
        left = max(options.max_iterations - self.offset, 1)
        return (options.model_copy(update={"max_iterations": left,
                                           "initial_trust_region_radius": checkpoint.radius}),
                (checkpoint.cameras, checkpoint.points), checkpoint.precision)

    def _on_iteration(self, report: Any) -> bool:
        """Publish one IterationReport (numbered from the job's first attempt); False stops
        the solve (cancel requested)."""
        event = report.model_dump(mode="json")
        event["iteration"] += self.offset
        if self.initial_cost is None:
            self.initial_cost = report.cost
        # Only at accepted steps: the LM's shrink factor is reset there, so the radius is
        # all of its state a resumed run needs.
        checkpoint = None
        if (self.pending_checkpoint and self.pending_checkpoint[0] == event["iteration"]
                and report.step_accepted):
            iteration, cameras, points = self.pending_checkpoint
            checkpoint = Checkpoint(iteration, self.initial_cost, cameras, points,
                                    report.trust_region_radius, report.precision)
        self.pending_checkpoint = None

        def publish(pipe: Any) -> None:
            if checkpoint is not None:
                self.store.save_checkpoint(self.job_id, checkpoint, pipe)
            self.store.append_event(self.job_id, event, self.settings.events_maxlen, pipe=pipe)
            pipe.exists(self.store.keys.cancel(self.job_id))
            pipe.exists(self.store.keys.points_wanted(self.job_id))

        cancelled, wanted = self.store.owned_write(self.job_id, self.attempt, publish)[-2:]
        if checkpoint is not None:
            self.last_checkpoint_s = self._elapsed()
            if _checkpoint_asked.is_set():
                _checkpoint_asked.clear()
                _checkpoint_stored.set()
        self.iterations = max(self.iterations, event["iteration"])
        self.points_wanted = bool(wanted)
        previous, self.last_report_s = self.last_report_s, self._elapsed()
        if time_limit.ignored_limit(previous, self.settings, BACKSTOP_GRACE_S):
            raise JobTimeLimitExceeded
        return not cancelled

    def _on_snapshot(self, iteration: int, cameras: Any, points: Any) -> None:
        """Store the points only while a websocket client asked for them (a snapshot is
        the whole point array, too much to write every iteration for nobody); every
        `checkpoint_s`, keep the solution for a checkpoint, which `_on_iteration` stores
        with the radius of the same iteration's report (`solve` calls it next)."""
        every, iteration = self.settings.snapshot_every, iteration + self.offset
        if self.points_wanted and every and iteration % every == 0:
            self.store.owned_write(self.job_id, self.attempt, lambda pipe: self.store.save_snapshot(
                self.job_id, iteration, points, pipe))
        due = self.settings.checkpoint_s > 0 and (
            _checkpoint_asked.is_set()
            or self._elapsed() - self.last_checkpoint_s >= self.settings.checkpoint_s)
        if due and iteration > self.offset and self.initial_cost is not None:
            self.pending_checkpoint = (iteration, np.asarray(cameras), np.asarray(points))

    def _elapsed(self) -> float:
        return time.monotonic() - self.started

    @contextmanager
    def _heartbeat(self) -> Iterator[None]:
        """Refresh the job's heartbeat from a thread while the solve runs, as long as this
        attempt owns the job (a stale attempt's beat would keep the job's successor alive
        in the watchdog's eyes)."""
        stop = threading.Event()

        def beat() -> None:
            while not stop.wait(self.settings.heartbeat_s):
                try:
                    self.store.owned_write(self.job_id, self.attempt, lambda pipe: self.store.beat(
                        self.job_id, self.worker, self.settings.heartbeat_ttl_s, pipe))
                except StaleAttempt:
                    return
                except Exception:  # a Redis hiccup; the next beat retries
                    continue

        thread = threading.Thread(target=beat, name=f"heartbeat-{self.job_id}", daemon=True)
        thread.start()
        try:
            yield
        finally:
            stop.set()
            thread.join()


def result_kind(termination: str) -> str:
    """`partial` for a solution a solve was stopped at before it met its own criteria
    (cancelled, or out of wall time), `final` otherwise."""
    return "partial" if termination in PARTIAL_TERMINATIONS else "final"


def within_thread_cap(options: Any, cap: int) -> Any:
    """`options` (SolverOptions) with `num_threads` at most `cap` (0: no cap); a job's 0
    ("every CPU") becomes the cap."""
    if cap <= 0 or 0 < options.num_threads <= cap:
        return options
    return options.model_copy(update={"num_threads": cap})


def _describe(exc: BaseException) -> str:
    """A sentence for the job's `error` field."""
    from solver import BALFormatError, SolverError
    from solver.colmap import ColmapFormatError

    if isinstance(exc, BALFormatError):
        return f"invalid BAL file: {exc}"
    if isinstance(exc, ColmapFormatError):
        return f"invalid COLMAP model: {exc}"
    if isinstance(exc, SolverError):
        return f"the solver failed: {exc}"
    if exc.__class__.__name__ == "JobTimeoutException":
        return f"the job was stopped by its hard time limit: {exc}"
    if isinstance(exc, MemoryError):
        return "the worker ran out of memory on this problem"
    return f"internal error while solving: {type(exc).__name__}: {exc}"


def _is_expected(exc: BaseException) -> bool:
    from solver import SolverError

    return isinstance(exc, SolverError | ValueError)


def _connection(settings: Settings) -> Redis:
    """The Redis of the running RQ job (fakeredis in embedded mode), else the settings'."""
    from rq import get_current_job

    job = get_current_job()
    if job is not None:
        return job.connection
    if not settings.redis_url:
        raise RuntimeError("FAISCEAU_REDIS_URL is not set and no RQ job is running")
    return Redis.from_url(settings.redis_url)


def _worker_name() -> str:
    from rq import get_current_job

    job = get_current_job()
    name = getattr(job, "worker_name", None) if job is not None else None
    return name or f"{socket.gethostname()}.{os.getpid()}"
