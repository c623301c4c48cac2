"""The job storage: records, input blobs, event streams, results, all in Redis.

API and workers share nothing but the Redis URL. A job record is a hash; its input is a
list of chunks (uploads stream in, nothing is held whole), and, once read, its parsed
problem an npz beside it (`worker.job_io`); its events are one bounded
Stream; its result is two float64 arrays. State changes go through `transition`, a
WATCH/MULTI check-and-set, so a lost worker, a watchdog and a cancel never overwrite
each other. A running attempt writes (events, progress, snapshots, checkpoints, its
heartbeat) only through `owned_write`, fenced by its attempt number: once the job was
re-queued, cancelled or claimed again, a stale attempt's write raises `StaleAttempt`.
"""

from __future__ import annotations

import json
import time
import uuid
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from datetime import UTC, datetime
from typing import Any

import numpy as np
from redis import Redis
from redis.client import Pipeline
from redis.exceptions import WatchError

from client.wire import TERMINAL_STATUSES, JobStatus

from .keys import Keys

TERMINAL = frozenset(s.value for s in TERMINAL_STATUSES)
STATUSES = tuple(s.value for s in JobStatus)
JSON_FIELDS = ("problem", "options", "progress", "summary")
INT_FIELDS = ("attempts", "input_bytes")
DURATION_BUCKETS = (0.1, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0, 60.0, 300.0, 1800.0)


@dataclass(frozen=True)
class Checkpoint:
    """A running job's solution at `iteration` (numbered from the job's first attempt),
    with the cost the job started from and the LM trust-region radius there, so a later
    attempt resumes where this one was and reports as one. `precision` is the precision
    phase the iteration ran in (float32-then-float64 resumes in that phase)."""

    iteration: int
    initial_cost: float
    cameras: np.ndarray
    points: np.ndarray
    radius: float
    precision: str | None = None


class StaleAttempt(Exception):
    """An attempt wrote to a job it no longer owns (the watchdog re-queued it after its
    heartbeat expired, it was cancelled or deleted, or a later attempt claimed it): the
    write was not made, and the attempt must stop."""


def utc_now() -> str:
    """The current time as an ISO-8601 UTC string."""
    return datetime.now(UTC).isoformat(timespec="milliseconds").replace("+00:00", "Z")


def parse_time(text: str | None) -> float | None:
    """Seconds since the epoch of an ISO-8601 string written by `utc_now`."""
    if not text:
        return None
    return datetime.fromisoformat(text.replace("Z", "+00:00")).timestamp()


def decode_event(fields: dict[bytes, bytes]) -> dict[str, Any]:
    """The JSON record carried by one stream entry."""
    return json.loads(fields[b"data"])


def current_attempt_events(entries: list[dict[str, Any]], after: int) -> list[dict[str, Any]]:
    """Iteration records of the latest attempt with iteration > after, in order."""
    start = 0
    for i, event in enumerate(entries):
        if event.get("type") == "restart":
            start = i + 1
    return [e for e in entries[start:] if e.get("type") == "iteration" and e["iteration"] > after]


class JobStore:
    """Typed access to one deployment's jobs in Redis (a sync client, bytes responses)."""

    def __init__(self, redis: Redis, prefix: str = "faisceau") -> None:
        self.redis = redis
        self.keys = Keys(prefix)

    @staticmethod
    def new_id() -> str:
        return uuid.uuid4().hex

    # -- input blobs -------------------------------------------------------------------

    def append_input(self, job_id: str, chunk: bytes) -> None:
        self.redis.rpush(self.keys.input(job_id), chunk)

    def iter_input(self, job_id: str) -> Iterator[bytes]:
        """The stored input, chunk by chunk (one chunk in memory at a time)."""
        key = self.keys.input(job_id)
        for i in range(self.redis.llen(key)):
            chunk = self.redis.lindex(key, i)
            if chunk is not None:
                yield chunk

    def input_bytes(self, job_id: str) -> bytes:
        return b"".join(self.redis.lrange(self.keys.input(job_id), 0, -1))

    def discard_input(self, job_id: str) -> None:
        """Forget the job's input: its blob and its parsed problem."""
        self.redis.delete(self.keys.input(job_id), self.keys.problem(job_id))

    def copy_input(self, source_id: str, job_id: str) -> int:
        """Copy job `source_id`'s stored input to `job_id`, chunk by chunk (one chunk in
        memory at a time), and its parsed problem when there is one (the new job's run
        need not parse it again); returns the bytes copied (0 when the source has none
        left)."""
        total = 0
        for chunk in self.iter_input(source_id):
            self.redis.rpush(self.keys.input(job_id), chunk)
            total += len(chunk)
        parsed = self.redis.get(self.keys.problem(source_id)) if total else None
        if parsed is not None:
            self.redis.set(self.keys.problem(job_id), parsed)
        return total

    # -- records -----------------------------------------------------------------------

    def create_job(self, job_id: str, problem: dict[str, int], options: dict[str, Any],
                   input_bytes: int, owner: str | None = None, *, name: str | None = None,
                   restarted_from: str | None = None) -> dict[str, Any]:
        """Write a new `queued` record and index it (also under its owner, if any).
        `name` labels the job in listings (the upload's file name by default, chosen by
        the API); `restarted_from` is the job whose input and options it reran."""
        created = utc_now()
        record = {"id": job_id, "status": "queued", "created_at": created, "attempts": 0,
                  "problem": problem, "options": options, "input_bytes": input_bytes}
        if owner is not None:
            record["owner"] = owner
        if name:
            record["name"] = name
        if restarted_from:
            record["restarted_from"] = restarted_from
        now = time.time()
        with self.redis.pipeline() as pipe:
            pipe.hset(self.keys.job(job_id), mapping=_encode(record))
            pipe.zadd(self.keys.jobs, {job_id: now})
            if owner is not None:
                pipe.zadd(self.keys.owner_jobs(owner), {job_id: now})
            pipe.execute()
        return self.get_job(job_id) or record

    def get_job(self, job_id: str) -> dict[str, Any] | None:
        raw = self.redis.hgetall(self.keys.job(job_id))
        return decode_record(raw) if raw and b"status" in raw else None

    def owners(self, job_ids: list[str]) -> list[str | None]:
        """The owner of each job (None for a job without one, or without a record)."""
        with self.redis.pipeline(transaction=False) as pipe:
            for job_id in job_ids:
                pipe.hget(self.keys.job(job_id), "owner")
            return [o.decode() if o is not None else None for o in pipe.execute()]

    def get_jobs(self, job_ids: list[str]) -> list[dict[str, Any]]:
        with self.redis.pipeline() as pipe:
            for job_id in job_ids:
                pipe.hgetall(self.keys.job(job_id))
            raws = pipe.execute()
        return [decode_record(raw) for raw in raws if raw and b"status" in raw]

    def prune_index(self, index: str | None = None) -> None:
        """Forget entries of an index (default: all jobs) whose records expired."""
        index = index or self.keys.jobs
        ids = self.redis.zrange(index, 0, -1)
        if not ids:
            return
        with self.redis.pipeline() as pipe:
            for job_id in ids:
                pipe.exists(self.keys.job(job_id.decode()))
            present = pipe.execute()
        gone = [i for i, alive in zip(ids, present, strict=True) if not alive]
        if gone:
            self.redis.zrem(index, *gone)

    def list_ids(self, limit: int, offset: int,
                 owner: str | None = None) -> tuple[list[str], int]:
        """Job ids newest first (all, or one owner's), and how many there are (expired
        ones forgotten)."""
        index = self.keys.jobs if owner is None else self.keys.owner_jobs(owner)
        self.prune_index(index)
        ids = self.redis.zrevrange(index, offset, offset + limit - 1)
        return [i.decode() for i in ids], int(self.redis.zcard(index))

    def update(self, job_id: str, **fields: Any) -> None:
        self.redis.hset(self.keys.job(job_id), mapping=_encode(fields))

    def transition(self, job_id: str, allowed: set[str] | frozenset[str],
                   fields: dict[str, Any], *, attempt: int | None = None,
                   extra: Callable[[Pipeline, dict[str, Any]], None] | None = None,
                   ) -> dict[str, Any] | None:
        """Set `fields` atomically if the status is in `allowed` (and, when given, the
        attempt number matches); `extra` adds commands to the same transaction.
        Returns the record as it was before, or None when the check failed."""
        key = self.keys.job(job_id)
        with self.redis.pipeline() as pipe:
            while True:
                try:
                    pipe.watch(key)
                    raw = pipe.hgetall(key)
                    if not raw or b"status" not in raw:
                        return None
                    before = decode_record(raw)
                    if before["status"] not in allowed:
                        return None
                    if attempt is not None and before["attempts"] != attempt:
                        return None
                    pipe.multi()
                    pipe.hset(key, mapping=_encode(fields))
                    if fields.get("status") == "running":
                        pipe.sadd(self.keys.running, job_id)
                    else:
                        pipe.srem(self.keys.running, job_id)
                    if extra is not None:
                        extra(pipe, before)
                    pipe.execute()
                    return before
                except WatchError:
                    continue

    def owned_write(self, job_id: str, attempt: int,
                    commands: Callable[[Pipeline], None]) -> list[Any]:
        """Run the commands that `commands` adds to a pipeline in one MULTI/EXEC, only
        while attempt `attempt` owns the job: the record is `running` at that attempt
        number (the fencing token, raised by every claim), checked under WATCH of the
        record. Returns the commands' replies; raises StaleAttempt, writing nothing,
        when the attempt does not own the job."""
        key = self.keys.job(job_id)
        with self.redis.pipeline() as pipe:
            while True:
                try:
                    pipe.watch(key)
                    status, attempts = pipe.hmget(key, "status", "attempts")
                    if status != b"running" or int(attempts or 0) != attempt:
                        raise StaleAttempt(
                            f"job {job_id}: attempt {attempt} no longer owns the job (now "
                            f"{(status or b'gone').decode()} at attempt {int(attempts or 0)})")
                    pipe.multi()
                    commands(pipe)
                    return pipe.execute()
                except WatchError:
                    continue

    def claim(self, job_id: str, worker: str, heartbeat_ttl_s: float) -> int | None:
        """queued -> running for one worker; returns the attempt number, or None when the
        job is not queued (cancelled, deleted, or already taken)."""
        hb_key = self.keys.heartbeat(job_id)

        def beat(pipe: Pipeline, before: dict[str, Any]) -> None:
            pipe.set(hb_key, worker, px=int(heartbeat_ttl_s * 1000))

        record = self.get_job(job_id)
        if record is None:
            return None
        attempt = record["attempts"] + 1
        fields = {"status": "running", "started_at": utc_now(), "attempts": attempt,
                  "worker": worker, "finished_at": "", "error": ""}
        before = self.transition(job_id, {"queued"}, fields, attempt=attempt - 1, extra=beat)
        return attempt if before is not None else None

    def finish(self, job_id: str, status: str, *, attempt: int | None = None,
               summary: dict[str, Any] | None = None, error: str | None = None,
               cameras: np.ndarray | None = None, points: np.ndarray | None = None,
               ttl_s: int | None = None, only_from: frozenset[str] | None = None,
               result_kind: str | None = None) -> bool:
        """Move a job to a terminal status, with its result, in one step: from `running`
        with the given attempt, else from `only_from` (default: queued or running).
        `result_kind` says what the stored solution is: `final` (the solve ended on its
        own terms) or `partial` (the last accepted iterate of a solve stopped early, by a
        cancel or its time limit); it defaults to `final` when a solution is given."""
        fields: dict[str, Any] = {"status": status, "finished_at": utc_now()}
        if summary is not None:
            fields["summary"] = summary
        if error is not None:
            fields["error"] = error
        if cameras is not None and points is not None:
            fields["result_kind"] = result_kind or "final"

        def write(pipe: Pipeline, before: dict[str, Any]) -> None:
            # The marker wakes every reader blocked on the stream (websocket, long-poll)
            # now, instead of at the end of its XREAD block.
            pipe.xadd(self.keys.events(job_id),
                      {"data": json.dumps({"type": "finished", "status": status})})
            if cameras is not None and points is not None:
                pipe.hset(self.keys.result(job_id), mapping=_encode_result(cameras, points))
            pipe.delete(self.keys.heartbeat(job_id), self.keys.snapshot(job_id),
                        self.keys.checkpoint(job_id), self.keys.points_wanted(job_id))
            if before.get("owner"):
                pipe.zrem(self.keys.owner_active(before["owner"]), job_id)
            if ttl_s:
                for key in self.keys.per_job(job_id):
                    pipe.expire(key, ttl_s)

        allowed = {"running"} if attempt is not None else (only_from or {"queued", "running"})
        return self.transition(job_id, allowed, fields, attempt=attempt, extra=write) is not None

    def delete_job(self, job_id: str) -> None:
        owner = self.redis.hget(self.keys.job(job_id), "owner")
        with self.redis.pipeline() as pipe:
            if owner:
                pipe.zrem(self.keys.owner_jobs(owner.decode()), job_id)
                pipe.zrem(self.keys.owner_active(owner.decode()), job_id)
            pipe.delete(*self.keys.per_job(job_id))
            pipe.zrem(self.keys.jobs, job_id)
            pipe.srem(self.keys.running, job_id)
            pipe.execute()

    def count_by_status(self) -> dict[str, int]:
        self.prune_index()
        ids = [i.decode() for i in self.redis.zrange(self.keys.jobs, 0, -1)]
        with self.redis.pipeline() as pipe:
            for job_id in ids:
                pipe.hget(self.keys.job(job_id), "status")
            statuses = pipe.execute()
        counts = dict.fromkeys(STATUSES, 0)
        for s in statuses:
            if s is not None:
                counts[s.decode()] = counts.get(s.decode(), 0) + 1
        return counts

    # -- events, progress, snapshots ------------------------------------------------------

    def append_event(self, job_id: str, event: dict[str, Any], maxlen: int,
                     pipe: Pipeline | None = None) -> None:
        """Add one record to the job's stream; an iteration also becomes its progress."""
        target = pipe if pipe is not None else self.redis.pipeline()
        target.xadd(self.keys.events(job_id), {"data": json.dumps(event)},
                    maxlen=maxlen, approximate=True)
        if event.get("type") == "iteration":
            target.hset(self.keys.job(job_id), "progress", json.dumps(event))
        if pipe is None:
            target.execute()

    def raw_events(self, job_id: str) -> list[dict[str, Any]]:
        return [decode_event(f) for _, f in self.redis.xrange(self.keys.events(job_id))]

    def events(self, job_id: str, after: int = -1) -> list[dict[str, Any]]:
        """The latest attempt's iteration records with iteration > after."""
        return current_attempt_events(self.raw_events(job_id), after)

    def points_wanted(self, job_id: str) -> bool:
        return bool(self.redis.exists(self.keys.points_wanted(job_id)))

    def save_snapshot(self, job_id: str, iteration: int, points: np.ndarray,
                      pipe: Pipeline | None = None) -> None:
        data = np.ascontiguousarray(points, dtype=np.float64)
        (pipe if pipe is not None else self.redis).hset(
            self.keys.snapshot(job_id), mapping={"iteration": iteration, "points": data.tobytes()})

    def load_snapshot(self, job_id: str) -> tuple[int, np.ndarray] | None:
        return decode_snapshot(self.redis.hgetall(self.keys.snapshot(job_id)))

    def save_checkpoint(self, job_id: str, checkpoint: Checkpoint,
                        pipe: Pipeline | None = None) -> None:
        (pipe if pipe is not None else self.redis).hset(self.keys.checkpoint(job_id), mapping={
            "iteration": checkpoint.iteration, "initial_cost": repr(checkpoint.initial_cost),
            "radius": repr(checkpoint.radius), "precision": checkpoint.precision or "",
            **_encode_result(checkpoint.cameras, checkpoint.points)})

    def load_checkpoint(self, job_id: str) -> Checkpoint | None:
        raw = self.redis.hgetall(self.keys.checkpoint(job_id))
        if not raw:
            return None
        return Checkpoint(int(raw[b"iteration"]), float(raw[b"initial_cost"]),
                          *decode_result(raw), float(raw[b"radius"]),
                          raw.get(b"precision", b"").decode() or None)

    # -- results ------------------------------------------------------------------------

    def load_result(self, job_id: str) -> tuple[np.ndarray, np.ndarray] | None:
        raw = self.redis.hgetall(self.keys.result(job_id))
        return decode_result(raw) if raw else None

    # -- cancel flag and heartbeats ------------------------------------------------------

    def request_cancel(self, job_id: str, ttl_s: int) -> None:
        self.redis.set(self.keys.cancel(job_id), 1, ex=ttl_s)

    def clear_cancel(self, job_id: str) -> None:
        """Drop the job's cancel flag (a cancel that came after the job ended)."""
        self.redis.delete(self.keys.cancel(job_id))

    def cancel_requested(self, job_id: str) -> bool:
        return bool(self.redis.exists(self.keys.cancel(job_id)))

    def beat(self, job_id: str, worker: str, ttl_s: float,
             pipe: Pipeline | None = None) -> None:
        (pipe if pipe is not None else self.redis).set(self.keys.heartbeat(job_id), worker,
                                                       px=int(ttl_s * 1000))

    def heartbeat_alive(self, job_id: str) -> bool:
        return bool(self.redis.exists(self.keys.heartbeat(job_id)))

    def running_ids(self) -> list[str]:
        return sorted(i.decode() for i in self.redis.smembers(self.keys.running))

    # -- statistics for /metrics ---------------------------------------------------------

    def record_run(self, iterations: int, duration_s: float) -> None:
        """Count one finished run: its iterations and its duration histogram bucket."""
        with self.redis.pipeline() as pipe:
            pipe.hincrby(self.keys.stats, "iterations_total", iterations)
            pipe.hincrbyfloat(self.keys.stats, "duration_sum", duration_s)
            pipe.hincrby(self.keys.stats, "duration_count", 1)
            for bound in DURATION_BUCKETS:
                if duration_s <= bound:
                    pipe.hincrby(self.keys.stats, f"duration_le_{bound}", 1)
            pipe.execute()

    def stats(self) -> dict[str, float]:
        return {k.decode(): float(v) for k, v in self.redis.hgetall(self.keys.stats).items()}


def _encode(fields: dict[str, Any]) -> dict[str, str | int]:
    out: dict[str, str | int] = {}
    for name, value in fields.items():
        if name in JSON_FIELDS:
            out[name] = json.dumps(value)
        elif value is None:
            out[name] = ""
        else:
            out[name] = value
    return out


def decode_record(raw: dict[bytes, bytes]) -> dict[str, Any]:
    """A job record from its Redis hash (HGETALL), JSON and integer fields decoded."""
    record: dict[str, Any] = {}
    for key, value in raw.items():
        name, text = key.decode(), value.decode()
        if name in JSON_FIELDS:
            record[name] = json.loads(text) if text else None
        elif name in INT_FIELDS:
            record[name] = int(text or 0)
        else:
            record[name] = text or None
    record.setdefault("attempts", 0)
    return record


def _encode_result(cameras: np.ndarray, points: np.ndarray) -> dict[str, bytes]:
    return {"cameras": np.ascontiguousarray(cameras, dtype=np.float64).tobytes(),
            "points": np.ascontiguousarray(points, dtype=np.float64).tobytes()}


def decode_snapshot(raw: dict[bytes, bytes]) -> tuple[int, np.ndarray] | None:
    """(iteration, points m x 3) of a snapshot hash (HGETALL), or None when empty."""
    if not raw:
        return None
    points = np.frombuffer(raw[b"points"], np.float64).reshape(-1, 3).copy()
    return int(raw[b"iteration"]), points


def decode_result(raw: dict[bytes, bytes]) -> tuple[np.ndarray, np.ndarray]:
    """(cameras n x 9, points m x 3) of a hash written with `_encode_result`."""
    return (np.frombuffer(raw[b"cameras"], np.float64).reshape(-1, 9).copy(),
            np.frombuffer(raw[b"points"], np.float64).reshape(-1, 3).copy())
