"""FastAPI dependencies: the backend of the app serving the request.

They are `async def` although they do not await: FastAPI runs a plain `def` dependency in
its threadpool, one thread hand-off (and GIL wait) per request for nothing."""

from __future__ import annotations

import re
from typing import Annotated, Any

from fastapi import Depends, Request

from worker.store import JobStore

from .auth import Caller
from .backend import Backend
from .problems import Problem

# What `JobStore.new_id` makes (uuid4().hex). Anything else names no job: it is refused
# before any Redis key is built from it (`<id>:input` would name another key's data).
_JOB_ID = re.compile(r"[0-9a-f]{32}")


async def get_backend(request: Request) -> Backend:
    return request.app.state.backend


async def get_store(backend: Annotated[Backend, Depends(get_backend)]) -> JobStore:
    return backend.store


def is_job_id(job_id: str) -> bool:
    """Whether `job_id` has the form of the ids this service gives jobs."""
    return _JOB_ID.fullmatch(job_id) is not None


def require_job(store: JobStore, job_id: str, caller: Caller) -> dict[str, Any]:
    """The job's record, or a 404 problem when it does not exist or belongs to another
    API key (the two look the same, so ids of others' jobs reveal nothing)."""
    if not is_job_id(job_id):
        raise not_found(job_id)
    return _visible(store.get_job(job_id), job_id, caller)


async def require_job_async(backend: Backend, job_id: str, caller: Caller) -> dict[str, Any]:
    """`require_job` on the async store: for `async def` routes, which must not make
    blocking Redis calls (they would stall the event loop and every other request)."""
    if not is_job_id(job_id):
        raise not_found(job_id)
    return _visible(await backend.astore.get_job(job_id), job_id, caller)


def _visible(record: dict[str, Any] | None, job_id: str, caller: Caller) -> dict[str, Any]:
    if record is None or not caller.can_see(record):
        raise not_found(job_id)
    return record


def not_found(job_id: str) -> Problem:
    """The one 404 of every job route: unknown, expired, deleted, or another key's."""
    return Problem(404, f"There is no job {job_id!r} (it never existed, expired or was "
                   "deleted).", slug="job-not-found", title="Job not found")


BackendDep = Annotated[Backend, Depends(get_backend)]
StoreDep = Annotated[JobStore, Depends(get_store)]
