"""The watchdog: a job whose worker died (SIGKILL, lost host) must not stay `running`, nor
`queued` with its run gone.

A running job's heartbeat key is refreshed by the process that runs it. RQ notices
abandoned jobs too, but only a minute or more after the fact and without our records,
so this adds what RQ lacks: when a heartbeat has expired, the job is re-queued (an event
says the attempt restarted) until `max_attempts` runs were started, then failed with a
message. A worker can also die after taking a run off the queue and before claiming it:
the job is still `queued` but its run is in no queue; that run is put back
(`requeue_dequeued_jobs`). Every worker and the API run it; a short lock makes one of them
act. It also fails queued device jobs that no live worker can run any more
(`devices.fail_stranded_jobs`).
"""

from __future__ import annotations

import logging
import threading

from rq import Queue

from .devices import device_queue, fail_stranded_jobs
from .presence import live_workers
from .queue import (
    DequeuedRun,
    dequeued_runs,
    enqueue,
    execution_holder,
    forget_run,
    intermediate_age_s,
    push_run,
    still_dequeued,
    waiting_run,
)
from .settings import Settings
from .store import JobStore

log = logging.getLogger(__name__)


def reap_lost_jobs(store: JobStore, queue: Queue, settings: Settings) -> list[tuple[str, str]]:
    """Handle every running job whose heartbeat expired; returns (job id, new status)."""
    actions = []
    for job_id in store.running_ids():
        record = store.get_job(job_id)
        if record is None or record["status"] != "running":
            store.redis.srem(store.keys.running, job_id)
            continue
        if store.heartbeat_alive(job_id):
            continue
        if not _take_reap_lock(store, job_id, settings):
            continue
        status = _recover(store, queue, settings, record)
        if status is not None:
            actions.append((job_id, status))
            log.warning("job %s lost its worker after attempt %d: now %s",
                        job_id, record["attempts"], status)
    return actions


def _take_reap_lock(store: JobStore, job_id: str, settings: Settings) -> bool:
    """Whether this process may act on `job_id` now (one watchdog per heartbeat TTL)."""
    lock = store.keys.reap_lock(job_id)
    return bool(store.redis.set(lock, 1, nx=True, px=int(settings.heartbeat_ttl_s * 1000)))


def _recover(store: JobStore, queue: Queue, settings: Settings, record: dict) -> str | None:
    job_id, attempt = record["id"], record["attempts"]
    lost = f"the worker {record.get('worker') or ''} running attempt {attempt} stopped responding"
    if store.cancel_requested(job_id):
        ok = store.finish(job_id, "cancelled", attempt=attempt, ttl_s=settings.result_ttl_s)
        return "cancelled" if ok else None
    if attempt >= settings.max_attempts:
        error = f"{lost}; giving up after {attempt} of {settings.max_attempts} attempts"
        ok = store.finish(job_id, "failed", attempt=attempt, error=error,
                          ttl_s=settings.result_ttl_s)
        return "failed" if ok else None
    event = {"type": "restart", "attempt": attempt + 1, "reason": lost}

    def add_event(pipe, before) -> None:
        store.append_event(job_id, event, settings.events_maxlen, pipe=pipe)

    before = store.transition(job_id, {"running"}, {"status": "queued", "progress": None},
                              attempt=attempt, extra=add_event)
    if before is None:
        return None
    enqueue(queue, store, job_id, settings)
    return "queued"


def requeue_dequeued_jobs(store: JobStore, queue: Queue, settings: Settings) -> list[str]:
    """Put back on its queue every queued job whose run a worker took off the queue and
    died with before claiming it; returns their ids.

    Reads only the runs RQ counts as taken from our queues (`dequeued_runs`: about one per
    busy worker), never the job records at large. A run is lost when no live worker
    (presence) holds it; a run only in RQ's intermediate list has no worker named, so it
    is lost once it stayed there a heartbeat TTL (a live worker starts it within
    milliseconds). The new run keeps the run id (the attempt did not start) and goes to
    the front of the queue, where the job was; no event is added, as no attempt began.
    """
    runs = dequeued_runs([queue, device_queue(queue)])
    if not runs:
        return []
    records = {r["id"]: r for r in store.get_jobs(sorted({run.job_id for run in runs}))}
    pending = [run for run in runs
               if waiting_run(records.get(run.job_id) or {}) == run.rq_id]
    if not pending:
        return []
    live = {w["name"] for w in live_workers(store.redis, store.keys) if w.get("name")}
    requeued = []
    for run in pending:
        if not _run_lost(run, live, settings.heartbeat_ttl_s):
            continue
        if not _take_reap_lock(store, run.job_id, settings):
            continue
        if _replace_run(store, settings, records[run.job_id], run):
            requeued.append(run.job_id)
            holders = ", ".join(e.worker_name or "?" for e in run.executions) or "unknown"
            log.warning("job %s: its run %s was taken off %s by a worker that is gone (%s) "
                        "before it started; queued again", run.job_id, run.rq_id,
                        run.queue.name, holders)
    return requeued


def _run_lost(run: DequeuedRun, live: set[str], grace_s: float) -> bool:
    """Whether no live worker holds `run` (`live`: names with a live presence)."""
    if run.executions:
        return not any(execution_holder(e) in live for e in run.executions)
    return intermediate_age_s(run) > grace_s


def _replace_run(store: JobStore, settings: Settings, record: dict, run: DequeuedRun) -> bool:
    """Swap the dead run for a fresh one of the same id in one transaction, if the job is
    still queued at the same attempt (a late claim by the worker wins instead)."""
    if not still_dequeued(run):
        return False

    def swap(pipe, before) -> None:
        forget_run(run, pipe)
        push_run(run.queue, run.job_id, run.rq_id, settings, pipeline=pipe, at_front=True)

    return store.transition(run.job_id, {"queued"}, {"rq_id": run.rq_id},
                            attempt=record["attempts"], extra=swap) is not None


WATCH_STEPS = (reap_lost_jobs, requeue_dequeued_jobs, fail_stranded_jobs)


def watch_once(store: JobStore, queue: Queue, settings: Settings) -> None:
    """One watchdog pass. Device jobs put back by `requeue_dequeued_jobs` are seen by
    `fail_stranded_jobs` in the same pass; one step failing does not skip the others."""
    for step in WATCH_STEPS:
        try:
            step(store, queue, settings)
        except Exception:
            log.exception("watchdog step %s failed", step.__name__)


class Watchdog:
    """Runs `watch_once` every heartbeat interval in a daemon thread."""

    def __init__(self, store: JobStore, queue: Queue, settings: Settings) -> None:
        self.store, self.queue, self.settings = store, queue, settings
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="watchdog", daemon=True)

    def start(self) -> Watchdog:
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()

    def _run(self) -> None:
        while not self._stop.wait(self.settings.heartbeat_s):
            watch_once(self.store, self.queue, self.settings)
