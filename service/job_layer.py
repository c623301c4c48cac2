"""The job layer: what each route of `/v1/jobs` does, one function per route.

The routes (`routes_jobs`, `routes_web`'s scene) only declare their parameters and call
one of these. A job goes one way: its upload is checked as it streams into the store
(`ingest`), accepted as a record and a queued run, solved by a worker from the input's
parsed form (`worker.job_io.read_job_problem`, which also serves the result formats and
the scene), and read back from the store. Reads on the event loop go through the async
store (`job_store.AsyncJobStore`); status changes through the sync `JobStore`, in the
threadpool.
"""

from __future__ import annotations

import time
from typing import Any

from fastapi import Request, Response
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import JSONResponse

from solver.colmap import fill_omitted_sigmas
from worker.job_io import problem_npz
from worker.queue import enqueue, queue_position
from worker.store import TERMINAL

from . import quotas, webhooks
from .auth import Caller
from .backend import Backend
from .deps import require_job, require_job_async
from .ingest import MAX_OPTIONS_BYTES, receive_multipart, receive_raw
from .job_actions import cancel_job, delete_job, job_name, require_device, restart_job
from .option_parsing import parse_options, parse_options_json
from .problems import Problem
from .results import ResultFormat, result_response
from .tail import RECHECK_S
from .views import job_view, links

RAW_TYPES = {"application/octet-stream", "application/x-bzip2", "application/x-bzip",
             "application/gzip", "application/x-gzip", "text/plain", "application/zip",
             "application/x-zip-compressed"}
MAX_WAIT_S = 30.0


async def submit_job(request: Request, backend: Backend, caller: Caller) -> JSONResponse:
    """Admit, receive and accept one upload: the key's quotas first, then the body checked
    as it streams to storage (refused at its first defect, its stored part discarded),
    then the job's record and its queued run. The 202 answer."""
    content_type = request.headers.get("content-type", "")
    media = content_type.split(";")[0].strip().lower()
    store, astore, settings = backend.store, backend.astore, backend.settings
    query = dict(request.query_params)
    query_name = query.pop("name", None)
    query_webhook = query.pop("webhook", None)
    job_id = store.new_id()
    await run_in_threadpool(quotas.admit, store, settings, caller.owner, job_id)
    sink = astore.upload_sink(job_id, settings)
    try:
        if media == "multipart/form-data":
            if query:
                parse_options(query)
            parts: dict[str, str] = {}
            options = parse_options_json(
                await receive_multipart(request.stream(), content_type, sink, parts))
            name = job_name(parts.get("name"), query_name, filename=parts.get("filename"))
            webhook = parts.get("webhook") or query_webhook
        elif media in RAW_TYPES:
            options = parse_options(query)
            await receive_raw(request.stream(), sink)
            name = job_name(query_name, filename=_disposition_filename(request))
            webhook = query_webhook
        else:
            raise Problem(415, f"Content-Type {media or '(none)'!r} is not supported: send "
                          "multipart/form-data with a `file` part, or the file itself as "
                          "application/octet-stream.", slug="unsupported-media-type")
        await run_in_threadpool(require_device, store, options.device)
        webhook = await run_in_threadpool(webhooks.require_webhook, settings, webhook)
        if sink.total == 0:
            raise Problem(400, "The uploaded file is empty.", slug="empty-file",
                          title="Empty file")
        problem = await sink.inspect()
        parsed = sink.check.parsed if sink.check is not None else None
        if parsed is not None:
            parsed = fill_omitted_sigmas(parsed, options.observation_sigma_px)
            await astore.save_parsed(job_id, await run_in_threadpool(problem_npz, parsed))
    except BaseException:
        await astore.discard_input(job_id)
        await run_in_threadpool(quotas.release_slot, store, caller.owner, job_id)
        raise
    options, notices = quotas.cap_wall_time(options, settings)
    options_record = options.model_dump(mode="json")

    def accept() -> dict[str, Any]:
        store.create_job(job_id, problem, options_record, sink.total, owner=caller.owner,
                         name=name)
        if webhook:
            webhooks.register(store, job_id, webhook)
        enqueue(backend.queue, store, job_id, settings)
        body = {"id": job_id, "name": name, "status": "queued", "links": links(job_id)}
        return {**body, "notices": notices} if notices else body

    body = await run_in_threadpool(accept)
    return JSONResponse(body, status_code=202, headers={"Location": f"/v1/jobs/{job_id}"})


def _disposition_filename(request: Request) -> str | None:
    """The `filename` of a raw upload's Content-Disposition header, if it has one."""
    from python_multipart.multipart import parse_options_header

    header = request.headers.get("content-disposition")
    if not header:
        return None
    _, params = parse_options_header(header)
    value = params.get(b"filename")
    return value.decode("utf-8", errors="replace") if value else None


def list_jobs(backend: Backend, caller: Caller, limit: int, offset: int) -> dict[str, Any]:
    """A page of jobs, newest first (with API keys, only the caller's own), as list rows."""
    owner = caller.owner if caller.enforced else None
    ids, total = backend.store.list_ids(limit, offset, owner)
    jobs = [job_view(r, queue_position(backend.queue, r), full=False)
            for r in backend.store.get_jobs(ids)]
    return {"jobs": jobs, "total": total, "limit": limit, "offset": offset}


async def job_object(backend: Backend, job_id: str, caller: Caller) -> dict[str, Any]:
    """The job object, on the async store (one HGETALL, plus one LPOS while queued)."""
    record = await require_job_async(backend, job_id, caller)
    return job_view(record, await backend.astore.queue_position(record))


async def job_events(request: Request, backend: Backend, job_id: str, caller: Caller,
                     after: int, wait: float) -> dict[str, Any]:
    """The job's events after iteration `after`; with `wait` > 0, long-polled up to `wait`
    seconds (at most MAX_WAIT_S) holding one of the key's stream slots."""
    record = await require_job_async(backend, job_id, caller)
    if wait <= 0:
        return await _events_after(request, backend, record, after, 0.0)
    with backend.streams.hold(quotas.stream_holder(request, caller)):
        return await _events_after(request, backend, record, after, min(wait, MAX_WAIT_S))


async def _events_after(request: Request, backend: Backend, record: dict[str, Any],
                        after: int, wait: float) -> dict[str, Any]:
    """The job's events after iteration `after`, waiting on the event tail up to `wait`
    seconds for one (or for the end of the job, or for the client to leave)."""
    astore, job_id = backend.astore, record["id"]
    deadline = time.monotonic() + wait
    while True:
        events, last = await astore.events_after(job_id, after)
        status = await astore.status(job_id) or record["status"]
        remaining = deadline - time.monotonic()
        if (events or status in TERMINAL or remaining <= 0
                or await request.is_disconnected()):
            return {"id": job_id, "status": status, "events": events}
        await backend.tail.wait(astore.events_key(job_id), last, min(remaining, RECHECK_S))


def job_result(backend: Backend, job_id: str, caller: Caller, fmt: ResultFormat) -> Response:
    """A job's stored solution as `fmt`; 409 `no-result` saying why it has none."""
    store = backend.store
    record = require_job(store, job_id, caller)
    status = record["status"]
    if not record.get("result_kind"):
        why = {"queued": "is still queued", "running": "is still running",
               "failed": f"failed: {record.get('error')}",
               "cancelled": "was cancelled before its solve began"}.get(status, status)
        raise Problem(409, f"Job {job_id} has no result: it {why}.", slug="no-result",
                      title="No result", job_status=status)
    solution = store.load_result(job_id)
    if solution is None:
        raise Problem(409, f"Job {job_id} {status} but its result has expired.",
                      slug="no-result", title="No result", job_status=status)
    return result_response(store, record, *solution, fmt)


def cancel(backend: Backend, job_id: str, caller: Caller) -> JSONResponse:
    """Cancel a queued or running job (`job_actions.cancel_job`); the 202 answer."""
    record = require_job(backend.store, job_id, caller)
    return JSONResponse({**cancel_job(backend, record), "links": links(job_id)},
                        status_code=202)


def delete(backend: Backend, job_id: str, caller: Caller) -> Response:
    """Remove a job and its data (`job_actions.delete_job`); the 204 answer."""
    delete_job(backend, require_job(backend.store, job_id, caller))
    return Response(status_code=204)


async def restart(request: Request, backend: Backend, job_id: str,
                  caller: Caller) -> JSONResponse:
    """A new job on a finished job's input, with the options, name and webhook the
    request gives (query parameters, or a JSON object of options as its body); the 202
    answer with the new job's view."""
    record = await require_job_async(backend, job_id, caller)
    query = dict(request.query_params)
    name = job_name(query.pop("name", None))
    webhook = await run_in_threadpool(webhooks.require_webhook, backend.settings,
                                      query.pop("webhook", None))
    given = parse_options(query).model_dump(mode="json", exclude_unset=True) if query else {}
    text = await _small_body(request)
    if text.strip():
        given.update(parse_options_json(text).model_dump(mode="json", exclude_unset=True))
    view = await run_in_threadpool(restart_job, backend, record, caller, given, name)
    if webhook:
        # Registered once the job exists: should it end first, the sweep delivers it.
        await run_in_threadpool(webhooks.register, backend.store, view["id"], webhook)
        view["webhook"] = webhooks.webhook_view({"webhook_url": webhook})
    return JSONResponse(view, status_code=202, headers={"Location": view["links"]["self"]})


async def _small_body(request: Request) -> str:
    """The request body as text, refused past the options field's size."""
    body = bytearray()
    async for chunk in request.stream():
        body += chunk
        if len(body) > MAX_OPTIONS_BYTES:
            raise Problem(413, "The restart body is too long for a JSON object of options.",
                          slug="payload-too-large", limit=MAX_OPTIONS_BYTES)
    return body.decode("utf-8", errors="replace")
