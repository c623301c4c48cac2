"""The API's async job store: what the routes and the stream read on the event loop.

It is `worker.store.JobStore`'s twin on the async client: the same key names
(`worker.keys.Keys`, under the store's prefix) and the same decoding of records and events
(`worker.store`). It reads, and writes only what belongs to the API's side of a job (its
upload, a stream's wish for live points); every status transition stays `JobStore`'s
(a WATCH/MULTI check-and-set), which the routes call in the threadpool. Route code never
builds a key: it calls one of these methods.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from redis.asyncio import Redis as AsyncRedis
from rq import Queue

from worker.keys import Keys
from worker.queue import queue_position_async
from worker.settings import Settings
from worker.store import (
    current_attempt_events,
    decode_event,
    decode_record,
    decode_result,
    decode_snapshot,
)

from .ingest import UploadCheck, UploadSink

Entry = tuple[bytes | str, dict[str, Any]]


class AsyncJobStore:
    """Async reads of one deployment's jobs (bytes responses, as JobStore's client)."""

    def __init__(self, redis: AsyncRedis, keys: Keys, queue: Queue) -> None:
        self.redis, self.keys, self.queue = redis, keys, queue

    # -- records -----------------------------------------------------------------------

    async def get_job(self, job_id: str) -> dict[str, Any] | None:
        """The job's record (one HGETALL), or None when there is none."""
        raw = await self.redis.hgetall(self.keys.job(job_id))
        return decode_record(raw) if raw and b"status" in raw else None

    async def status(self, job_id: str) -> str | None:
        """The job's status, or None when it has no record (any more)."""
        raw = await self.redis.hget(self.keys.job(job_id), "status")
        return raw.decode() if raw else None

    async def status_and_owner(self, job_id: str) -> tuple[str | None, str | None]:
        """The job's status and owner (None for each it lacks), in one HMGET."""
        status, owner = await self.redis.hmget(self.keys.job(job_id), ["status", "owner"])
        return (status.decode() if status else None), (owner.decode() if owner else None)

    async def queue_position(self, record: dict[str, Any]) -> int | None:
        """The queued job's place in its queue (0: next), None once it left it."""
        return await queue_position_async(self.redis, self.queue, record)

    # -- events ------------------------------------------------------------------------

    def events_key(self, job_id: str) -> str:
        """The job's event stream, as the event tail waits on it."""
        return self.keys.events(job_id)

    async def entries(self, job_id: str) -> list[Entry]:
        """Every entry of the job's event stream: (entry id, decoded record)."""
        return [(eid, decode_event(f))
                for eid, f in await self.redis.xrange(self.keys.events(job_id))]

    async def events_after(self, job_id: str, after: int) -> tuple[list[dict[str, Any]],
                                                                   bytes | str]:
        """The latest attempt's iteration records with iteration > after, and the id of
        the stream's last entry ("0-0" when it has none) to wait after."""
        entries = await self.entries(job_id)
        events = current_attempt_events([event for _, event in entries], after)
        return events, (entries[-1][0] if entries else "0-0")

    async def read_events(self, job_id: str, cursor: bytes | str,
                          count: int = 1000) -> list[Entry]:
        """Up to `count` entries after `cursor` (one XREAD, not blocking)."""
        replies = await self.redis.xread({self.keys.events(job_id): cursor}, count=count)
        return [(eid, decode_event(f)) for _, batch in replies for eid, f in batch]

    async def want_points(self, job_id: str, ttl_s: int) -> None:
        """Tell the job's worker, for `ttl_s`, that a client wants its live points."""
        await self.redis.set(self.keys.points_wanted(job_id), 1, ex=ttl_s)

    # -- solutions ---------------------------------------------------------------------

    async def load_result(self, job_id: str) -> tuple[np.ndarray, np.ndarray] | None:
        """The job's stored solution (cameras n x 9, points m x 3), or None."""
        raw = await self.redis.hgetall(self.keys.result(job_id))
        return decode_result(raw) if raw else None

    async def load_snapshot(self, job_id: str) -> tuple[int, np.ndarray] | None:
        """The running job's last live points (iteration, points m x 3), or None."""
        return decode_snapshot(await self.redis.hgetall(self.keys.snapshot(job_id)))

    # -- the upload ----------------------------------------------------------------------

    def upload_sink(self, job_id: str, settings: Settings) -> UploadSink:
        """Where the job's upload streams to, checked chunk by chunk (`ingest`)."""
        return UploadSink(self.redis, self.keys.input(job_id), settings, UploadCheck(settings))

    async def save_parsed(self, job_id: str, npz: bytes) -> None:
        """Store an upload's parsed problem (`worker.job_io.problem_npz`) beside it, before
        its job exists (it expires with the job, as the upload does)."""
        await self.redis.set(self.keys.problem(job_id), npz)

    async def discard_input(self, job_id: str) -> None:
        """Forget a refused upload: its stored chunks and parsed problem."""
        await self.redis.delete(self.keys.input(job_id), self.keys.problem(job_id))
