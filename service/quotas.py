"""Per-key quotas and per-problem limits, each refused with its own problem+json.

- queued + running jobs per key (429 `too-many-active-jobs`): a sorted set of the owner's
  active job ids in Redis; a slot is reserved before the upload is read, released when
  the upload is refused, and freed by the store when the job reaches a terminal status;
- submissions per key in any 60 s (429 `rate-limited` with `Retry-After`): a sliding
  window of submission times in Redis, timed by Redis' clock, so every API process shares
  it; both checks are WATCH/MULTI transactions, so concurrent submissions cannot overshoot;
- streams (websockets and `events?wait=` long-polls) a key holds open at once on this API
  process (429 `too-many-streams`, websocket close 4429): counted in memory, since what
  they use up (connections, tasks) is this process's; without API keys, per client address;
- cameras / points / observations of a problem, from its header (413 `problem-too-large`);
- the solve time: a user's `max_wall_time_s` is capped at `job_timeout_s`.
"""

from __future__ import annotations

import math
import uuid
from collections import Counter
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any

from redis.client import Pipeline
from redis.exceptions import WatchError
from starlette.requests import HTTPConnection

from solver import SolverOptions
from worker.settings import Settings
from worker.store import TERMINAL, JobStore
from worker.time_limit import capped_options

from .auth import Caller
from .problems import Problem

WINDOW_S = 60
ACTIVE_RETRY_AFTER_S = 5
STREAM_RETRY_AFTER_S = 5
UPLOAD_GRACE_S = 3600


def admit(store: JobStore, settings: Settings, owner: str, job_id: str) -> None:
    """Reserve an active-job slot for `job_id` and count one submission of `owner`;
    429 past either quota (a refused submission does not count)."""
    reserve_slot(store, owner, job_id, settings.max_active_jobs_per_key)
    try:
        count_submission(store, owner, settings.max_submissions_per_minute)
    except BaseException:
        release_slot(store, owner, job_id)
        raise


def release_slot(store: JobStore, owner: str, job_id: str) -> None:
    """Give back the slot of a submission that was refused or failed."""
    store.redis.zrem(store.keys.owner_active(owner), job_id)


def reserve_slot(store: JobStore, owner: str, job_id: str, limit: int) -> None:
    """Add `job_id` to the owner's active jobs unless `limit` (> 0) are active already."""
    key = store.keys.owner_active(owner)

    def attempt(pipe: Pipeline, now: float) -> Callable[[Pipeline], None]:
        members = [(m.decode(), s) for m, s in pipe.zrange(key, 0, -1, withscores=True)]
        stale = _finished(store, members, now)
        active = len(members) - len(stale)
        if limit and active >= limit:
            raise Problem(
                429, f"This API key already has {active} queued or running jobs, the most "
                f"this service allows ({limit}); wait for one to finish or cancel one.",
                slug="too-many-active-jobs", title="Too many active jobs",
                headers={"Retry-After": str(ACTIVE_RETRY_AFTER_S)}, limit=limit,
                limit_name="max_active_jobs_per_key", retry_after_s=ACTIVE_RETRY_AFTER_S)

        def commit(tx: Pipeline) -> None:
            if stale:
                tx.zrem(key, *stale)
            tx.zadd(key, {job_id: now})
        return commit

    _transaction(store, key, attempt)


def count_submission(store: JobStore, owner: str, limit: int) -> None:
    """Record one submission, or 429 with `Retry-After` when `limit` (> 0) were made in
    the last 60 s."""
    if not limit:
        return
    key = store.keys.owner_submissions(owner)

    def attempt(pipe: Pipeline, now: float) -> Callable[[Pipeline], None]:
        since = f"({now - WINDOW_S}"
        if pipe.zcount(key, since, "+inf") >= limit:
            oldest = pipe.zrangebyscore(key, since, "+inf", start=0, num=1, withscores=True)
            wait = max(1, math.ceil(oldest[0][1] + WINDOW_S - now)) if oldest else WINDOW_S
            raise Problem(
                429, f"Too many submissions: this API key may submit {limit} jobs per "
                f"minute; retry in {wait} s.", slug="rate-limited",
                title="Too many submissions", headers={"Retry-After": str(wait)},
                limit=limit, limit_name="max_submissions_per_minute", retry_after_s=wait)

        def commit(tx: Pipeline) -> None:
            tx.zremrangebyscore(key, "-inf", now - WINDOW_S)
            tx.zadd(key, {uuid.uuid4().hex: now})
            tx.expire(key, WINDOW_S + 1)
        return commit

    _transaction(store, key, attempt)


class StreamSlots:
    """The streams each holder (a key, or a client address) has open on this process, at
    most `limit` each (0: no limit). Only the event loop touches it: no lock needed."""

    def __init__(self, limit: int) -> None:
        self.limit = limit
        self._open: Counter[str] = Counter()
        self._total = 0

    @contextmanager
    def hold(self, holder: str) -> Iterator[None]:
        """One slot of `holder` for the duration of the block; 429 when none is free."""
        if self.limit and self._open[holder] >= self.limit:
            raise too_many_streams(self.limit, holder)
        self._open[holder] += 1
        self._total += 1
        try:
            yield
        finally:
            self._total -= 1
            self._open[holder] -= 1
            if self._open[holder] <= 0:
                del self._open[holder]

    @property
    def total(self) -> int:
        """Streams open now, all holders together (safe to read from another thread)."""
        return self._total


def stream_holder(connection: HTTPConnection, caller: Caller) -> str:
    """Whose slots a stream takes: the caller's key, or without keys the client address."""
    if caller.enforced:
        return caller.owner
    return "address:" + (connection.client.host if connection.client else "unknown")


def too_many_streams(limit: int, holder: str) -> Problem:
    who = "client address" if holder.startswith("address:") else "API key"
    return Problem(
        429, f"This {who} already has {limit} streams open (websockets and long-polls "
        f"with `wait`), at most {limit} at once; close one, or poll without `wait`.",
        slug="too-many-streams", title="Too many streams",
        headers={"Retry-After": str(STREAM_RETRY_AFTER_S)}, limit=limit,
        limit_name="max_streams_per_key", retry_after_s=STREAM_RETRY_AFTER_S)


def check_problem_size(num_cameras: int, num_points: int, num_observations: int,
                       settings: Settings) -> None:
    """413 when the header announces more cameras, points or observations than allowed."""
    for name, value, limit in (("cameras", num_cameras, settings.max_cameras),
                               ("points", num_points, settings.max_points),
                               ("observations", num_observations, settings.max_observations)):
        if value > limit:
            raise Problem(413, f"The problem has {value} {name}, more than this service's "
                          f"limit of {limit} (max_{name}).", slug="problem-too-large",
                          title="Problem too large", limit=limit, limit_name=f"max_{name}",
                          value=value)


def cap_wall_time(options: SolverOptions, settings: Settings) -> tuple[SolverOptions, list[str]]:
    """`options` with `max_wall_time_s` at most the job time limit, and a notice for the
    submitter when the value they chose was lowered."""
    capped = capped_options(options, settings)
    cap = capped.max_wall_time_s
    if cap == options.max_wall_time_s:
        return options, []
    if "max_wall_time_s" not in options.model_fields_set:
        return capped, []
    return capped, [f"max_wall_time_s was lowered from {options.max_wall_time_s:g} to "
                    f"{cap:g} s, this service's time limit per job (job_timeout_s)."]


def _finished(store: JobStore, members: list[tuple[str, float]], now: float) -> list[str]:
    """Ids in an active set that are not active: terminal, or gone (an upload that never
    became a job is given `UPLOAD_GRACE_S`)."""
    if not members:
        return []
    with store.redis.pipeline(transaction=False) as pipe:
        for job_id, _ in members:
            pipe.hget(store.keys.job(job_id), "status")
        statuses = pipe.execute()
    return [job_id for (job_id, since), status in zip(members, statuses, strict=True)
            if (status is not None and status.decode() in TERMINAL)
            or (status is None and now - since > UPLOAD_GRACE_S)]


def _transaction(store: JobStore, key: str,
                 attempt: Callable[[Pipeline, float], Callable[[Pipeline], None]]) -> Any:
    """Run `attempt` (reads, may raise) then its commit in MULTI, retrying on WatchError."""
    with store.redis.pipeline() as pipe:
        while True:
            try:
                pipe.watch(key)
                seconds, micros = pipe.time()
                commit = attempt(pipe, seconds + micros / 1e6)
                pipe.multi()
                commit(pipe)
                pipe.execute()
                return
            except WatchError:
                continue
