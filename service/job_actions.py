"""What the job verbs do: cancel, delete and restart a job, and a job's name.

Each is one function the route calls (in the threadpool: they use the sync store). Cancel
and delete are separate verbs: a cancel never removes anything, so a cancel that arrives
just after a job finished answers 409 and leaves the result alone; a delete removes the
job and its data, stopping a running solve first.
"""

from __future__ import annotations

import re
import unicodedata
from typing import Any

from worker.devices import check_device
from worker.queue import enqueue, queue_position, remove_queued
from worker.store import TERMINAL, JobStore

from . import quotas
from .auth import Caller
from .backend import Backend
from .deps import not_found
from .option_parsing import parse_options
from .problems import Problem
from .views import job_view

MAX_NAME_CHARS = 200
_BLANKS = re.compile(r"\s+")


def job_name(*given: str | None, filename: str | None = None) -> str | None:
    """The first non-empty name given, else `filename` without its directories, cleaned:
    control characters and runs of blanks made single spaces, at most 200 characters;
    None when all are empty."""
    base = filename.replace("\\", "/").rsplit("/", 1)[-1] if filename else None
    for candidate in (*given, base):
        if not candidate:
            continue
        text = "".join(" " if unicodedata.category(c)[0] == "C" else c for c in candidate)
        text = _BLANKS.sub(" ", text).strip()[:MAX_NAME_CHARS].strip()
        if text:
            return text
    return None


def require_device(store: JobStore, device: str) -> None:
    """422 unless a live worker has the OpenCL device the options ask for."""
    reason = check_device(store.redis, store.keys, device)
    if reason is not None:
        raise Problem(422, f"The job cannot run: {reason}.", slug="device-unavailable",
                      title="Device unavailable", device=device)


def already_finished(record: dict[str, Any]) -> Problem:
    """409 for a cancel of a job that has ended: nothing is changed, its result is kept."""
    job_id, status = record["id"], record["status"]
    kept = " Its result is kept." if record.get("result_kind") else ""
    return Problem(409, f"Job {job_id} already finished ({status}); there is nothing to "
                   f"cancel.{kept}", slug="already-finished", title="Job already finished",
                   job_status=status)


def cancel_job(backend: Backend, record: dict[str, Any]) -> dict[str, Any]:
    """Cancel a queued job at once (`cancelled`), or ask a running one to stop at its next
    iteration (`cancelling`; it ends `cancelled` with its last accepted iterate as a
    partial result). A job that has ended, including one that ended while the request
    was made, is left as it is: 409 `already-finished`."""
    store, settings, job_id = backend.store, backend.settings, record["id"]
    if record["status"] in TERMINAL:
        raise already_finished(record)
    store.request_cancel(job_id, settings.result_ttl_s)
    if record["status"] == "queued" and store.finish(
            job_id, "cancelled", ttl_s=settings.result_ttl_s, only_from=frozenset({"queued"})):
        remove_queued(backend.queue, record)
        return {"id": job_id, "status": "cancelled"}
    now = store.get_job(job_id)
    if now is None:
        raise not_found(job_id)
    if now["status"] == "cancelled":
        return {"id": job_id, "status": "cancelled"}
    if now["status"] in TERMINAL:
        # It ended before the worker saw the flag: the flag must not outlive the request.
        store.clear_cancel(job_id)
        raise already_finished(now)
    return {"id": job_id, "status": "cancelling"}


def delete_job(backend: Backend, record: dict[str, Any]) -> None:
    """Remove a job and all its data. A queued job's run leaves the queue; a running
    solve is told to stop, and its worker, whose every write is fenced by the record it
    no longer finds, stops at its next iteration writing nothing."""
    store, job_id = backend.store, record["id"]
    if record["status"] not in TERMINAL:
        store.request_cancel(job_id, backend.settings.result_ttl_s)
        remove_queued(backend.queue, record)
    store.delete_job(job_id)


def restart_job(backend: Backend, record: dict[str, Any], caller: Caller,
                new_options: dict[str, Any], name: str | None) -> dict[str, Any]:
    """A new job on the same input as the finished job `record`: its options with
    `new_options` (the keys given, already validated) replacing theirs, its name unless
    `name` is given. Counts as a submission for the caller's quotas. Returns the new
    job's view."""
    store, settings, source = backend.store, backend.settings, record["id"]
    if record["status"] not in TERMINAL:
        raise Problem(409, f"Job {source} is still {record['status']}; cancel it first, or "
                      "wait until it ends, to restart it.", slug="job-active",
                      title="Job still active", job_status=record["status"])
    options = parse_options({**(record.get("options") or {}), **new_options})
    require_device(store, options.device)
    job_id = store.new_id()
    quotas.admit(store, settings, caller.owner, job_id)
    try:
        copied = store.copy_input(source, job_id)
        if copied == 0:
            raise Problem(409, f"Job {source}'s input is no longer stored; submit the file "
                          "again.", slug="no-input", title="Input gone")
        options, _ = quotas.cap_wall_time(options, settings)
        store.create_job(job_id, record.get("problem") or {}, options.model_dump(mode="json"),
                         copied, owner=caller.owner, name=name or record.get("name"),
                         restarted_from=source)
        enqueue(backend.queue, store, job_id, settings)
    except BaseException:
        store.discard_input(job_id)
        quotas.release_slot(store, caller.owner, job_id)
        raise
    created = store.get_job(job_id)
    return job_view(created, queue_position(backend.queue, created))

