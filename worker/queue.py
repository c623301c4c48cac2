"""The RQ side: the queue of one deployment, how a job id is put on it, and what RQ keeps
of a run a worker took off it.

Each run of a job is its own RQ job (`{job_id}-{attempt}`), so a re-run after a lost
worker never collides with the dead run's RQ bookkeeping. The RQ job carries only our id.
A run that a worker took but never claimed keeps its id when it is put back: its dead RQ
bookkeeping is deleted in the same transaction (`forget_run`).
"""

from __future__ import annotations

import time
from collections.abc import Iterable, Sequence
from contextlib import suppress
from dataclasses import dataclass
from datetime import datetime

from redis import Redis
from redis.asyncio import Redis as AsyncRedis
from redis.client import Pipeline
from rq import Queue, SimpleWorker
from rq.exceptions import DequeueTimeout, InvalidJobOperation, NoSuchJobError
from rq.executions import Execution
from rq.job import Job
from rq.utils import as_text, get_version, now, utcparse

from .devices import job_queue
from .settings import Settings
from .store import JobStore

JOB_FUNCTION = "worker.jobs.run_job"
HARD_TIMEOUT_GRACE_S = 60


def rq_queue(connection: Redis, settings: Settings) -> Queue:
    return Queue(settings.queue, connection=connection)


class ClaimingQueue(Queue):
    """RQ's Queue whose `dequeue_any` moves a run into its queue's intermediate list
    (LMOVE) for workers on several queues too, as RQ does only for one queue (BLMOVE):
    RQ pops from several queues with BLPOP, and a worker killed between that pop and
    RQ's started registry left the run nowhere, its job `queued` for ever.

    Several queues are tried in order without blocking, then the worker blocks on the
    first (an OpenCL worker's device queue) for at most `poll_s` and tries them all
    again, until its dequeue timeout: a run on a later queue waits at most `poll_s`.
    """

    poll_s = 1

    @classmethod
    def dequeue_any(cls, queues: Iterable[Queue], timeout: int | None, connection: Redis,
                    job_class: type[Job] | None = None, serializer: object = None,
                    death_penalty_class: type | None = None) -> tuple[Job, Queue] | None:
        queues = list(queues)
        if len(queues) <= 1 or get_version(connection) < (6, 2, 0):  # LMOVE: Redis 6.2
            return super().dequeue_any(queues, timeout, connection, job_class=job_class,
                                       serializer=serializer,
                                       death_penalty_class=death_penalty_class)
        keys = [queue.key for queue in queues]
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            result = next((found for found in (cls.lmove(connection, key, None)
                                               for key in keys) if found), None)
            if result is None:
                if deadline is None:
                    return None
                left = deadline - time.monotonic()
                if left <= 0:
                    raise DequeueTimeout(timeout, keys)
                try:
                    result = cls.lmove(connection, keys[0], max(1, min(cls.poll_s, int(left))))
                except DequeueTimeout:
                    continue
            queue_key, rq_id = (as_text(v) for v in result)
            fetched = cls._fetch_dequeued_job(connection, queue_key, rq_id,
                                              job_class=job_class, serializer=serializer,
                                              death_penalty_class=death_penalty_class)
            if fetched is not None:
                return fetched


def job_of_run(rq_id: str) -> str:
    """Our job id of an RQ run id."""
    return rq_id.rsplit("-", 1)[0]


def enqueue(queue: Queue, store: JobStore, job_id: str, settings: Settings) -> str:
    """Put one run of `job_id` on the queue (its device queue for a device job); returns
    the RQ job id."""
    record = store.get_job(job_id)
    queue = job_queue(queue, record)
    attempt = (record["attempts"] if record else 0) + 1
    rq_id = f"{job_id}-{attempt}"
    store.update(job_id, rq_id=rq_id)
    push_run(queue, job_id, rq_id, settings)
    return rq_id


def push_run(queue: Queue, job_id: str, rq_id: str, settings: Settings, *,
             pipeline: Pipeline | None = None, at_front: bool = False) -> None:
    """Create the RQ run `rq_id` of `job_id` on `queue` (in `pipeline` when given)."""
    queue.enqueue(JOB_FUNCTION, job_id, job_id=rq_id,
                  job_timeout=int(settings.job_timeout_s) + HARD_TIMEOUT_GRACE_S,
                  result_ttl=0, failure_ttl=settings.result_ttl_s,
                  pipeline=pipeline, at_front=at_front)


def waiting_run(record: dict) -> str | None:
    """The RQ id of a queued job's pending run; None when the job is not waiting."""
    if record.get("status") != "queued" or not record.get("rq_id"):
        return None
    return record["rq_id"]


def queue_position(queue: Queue, record: dict) -> int | None:
    """0 for the next job to run; None when it is not waiting. One LPOS (Redis >= 6.0.6),
    not a scan of the queue."""
    rq_id = waiting_run(record)
    return None if rq_id is None else queue.connection.lpos(job_queue(queue, record).key, rq_id)


async def queue_position_async(aredis: AsyncRedis, queue: Queue, record: dict) -> int | None:
    """`queue_position` on the async client, for routes that run on the event loop."""
    rq_id = waiting_run(record)
    return None if rq_id is None else await aredis.lpos(job_queue(queue, record).key, rq_id)


def remove_queued(queue: Queue, record: dict) -> None:
    """Take a cancelled job's pending run off the queue."""
    if record.get("rq_id"):
        job_queue(queue, record).remove(record["rq_id"])


# -- runs taken off a queue ------------------------------------------------------------------

@dataclass(frozen=True)
class DequeuedRun:
    """An RQ run a worker took off `queue` and RQ has not finished.

    RQ 3.0 keeps such a run as executions in the queue's StartedJobRegistry (one per
    start, each naming its worker), and in the queue's intermediate list from the moment
    a worker pops the run (BLMOVE, or `ClaimingQueue`'s LMOVE for a worker on several
    queues) until it has started it. `executions` is empty for a run that is only in the
    intermediate list.
    """

    queue: Queue
    rq_id: str
    executions: tuple[Execution, ...]

    @property
    def job_id(self) -> str:
        return job_of_run(self.rq_id)


def dequeued_runs(queues: Sequence[Queue]) -> list[DequeuedRun]:
    """Every run taken off `queues` and not finished, read in one round trip. A handful:
    a live worker holds at most one, and RQ drops a run from both places when it ends."""
    connection = queues[0].connection
    with connection.pipeline(transaction=False) as pipe:
        for queue in queues:
            pipe.zrange(queue.started_job_registry.key, 0, -1)
            pipe.lrange(queue.intermediate_queue_key, 0, -1)
        replies = pipe.execute()
    runs = []
    for i, queue in enumerate(queues):
        started, moved = replies[2 * i], replies[2 * i + 1]
        executions: dict[str, list[Execution]] = {}
        for entry in started:
            execution = Execution.from_composite_key(as_text(entry), connection)
            executions.setdefault(execution.job_id, []).append(execution)
        for rq_id in moved:
            executions.setdefault(as_text(rq_id), [])
        runs += [DequeuedRun(queue, rq_id, tuple(found)) for rq_id, found in executions.items()]
    return runs


def execution_holder(execution: Execution) -> str | None:
    """The name of the RQ worker that holds `execution`: the worker that started it, while
    that worker's RQ registration is alive and older than the execution (a worker started
    again under the same name, after Redis came back or a restart, does not hold its
    predecessor's runs). None when no registered worker holds it."""
    try:
        execution.refresh()
    except ValueError:  # the execution's hash expired
        return None
    if not execution.worker_name:
        return None
    key = SimpleWorker.redis_worker_namespace_prefix + execution.worker_name
    birth, death = execution.connection.hmget(key, "birth", "death")
    if birth is None or death is not None or utcparse(as_text(birth)) > execution.created_at:
        return None
    return execution.worker_name


def intermediate_age_s(run: DequeuedRun) -> float:
    """Seconds since `run` was first seen in its queue's intermediate list (0 the first
    time), by RQ's own first-seen mark."""
    intermediate = run.queue.intermediate_queue
    if intermediate.set_first_seen(run.rq_id):
        return 0.0
    first: datetime | None = intermediate.get_first_seen(run.rq_id)
    return 0.0 if first is None else (now() - first).total_seconds()


def still_dequeued(run: DequeuedRun) -> bool:
    """Whether `run` is still where `dequeued_runs` found it and not back in its queue."""
    queue = run.queue
    with queue.connection.pipeline(transaction=False) as pipe:
        pipe.lpos(queue.key, run.rq_id)
        for execution in run.executions:
            pipe.zscore(queue.started_job_registry.key, execution.composite_key)
        if not run.executions:
            pipe.lpos(queue.intermediate_queue_key, run.rq_id)
        waiting, *found = pipe.execute()
    return waiting is None and all(place is not None for place in found)


def forget_run(run: DequeuedRun, pipeline: Pipeline) -> None:
    """Delete, in `pipeline`, what RQ keeps of a dead run (its job hash, executions,
    registry and intermediate-list entries, first-seen mark), so a fresh run can take its
    id without the old one's bookkeeping (RQ would later fail it as abandoned)."""
    queue = run.queue
    with suppress(NoSuchJobError, InvalidJobOperation, ValueError):
        Job.fetch(run.rq_id, connection=queue.connection).delete(pipeline=pipeline)
    for execution in run.executions:
        pipeline.delete(execution.key)
        queue.started_job_registry.remove_execution(execution, pipeline=pipeline)
    pipeline.delete(Job.key_for(run.rq_id))
    pipeline.lrem(queue.intermediate_queue_key, 0, run.rq_id)
    pipeline.delete(queue.intermediate_queue.get_first_seen_key(run.rq_id))
