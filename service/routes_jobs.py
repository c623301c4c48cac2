"""Routes of `/v1/jobs`: submit, poll, events (long-poll), result, cancel, delete, restart,
list."""

from __future__ import annotations

import time
from typing import Annotated, Any

from fastapi import APIRouter, Query, Request, Response
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import JSONResponse

from client.wire import CancelReply, EventList, JobAccepted, JobList, JobView
from worker.queue import enqueue, queue_position, queue_position_async
from worker.store import TERMINAL, current_attempt_events, decode_event

from . import quotas, webhooks
from .auth import CallerDep
from .backend import Backend
from .deps import BackendDep, StoreDep, require_job, require_job_async
from .ingest import MAX_OPTIONS_BYTES, UploadCheck, UploadSink, receive_multipart, receive_raw
from .job_actions import cancel_job, delete_job, job_name, require_device, restart_job
from .option_parsing import parse_options, parse_options_json
from .problems import Problem
from .results import ResultFormat, result_response
from .tail import RECHECK_S
from .views import job_view, links

router = APIRouter(prefix="/v1/jobs", tags=["jobs"])

RAW_TYPES = {"application/octet-stream", "application/x-bzip2", "application/x-bzip",
             "application/gzip", "application/x-gzip", "text/plain", "application/zip",
             "application/x-zip-compressed"}
MAX_WAIT_S = 30.0


@router.post("", status_code=202, summary="Submit a BAL problem", response_model=JobAccepted,
             responses={202: {"description": "Accepted; poll the `self` link."}})
async def submit(request: Request, backend: BackendDep, caller: CallerDep) -> JSONResponse:
    """Multipart (`file`, optional `options` JSON) or a raw body with options as query
    parameters. The key's quotas are checked first; the body is checked as it streams to
    storage (ingest.UploadCheck), and refused at its first defect."""
    content_type = request.headers.get("content-type", "")
    media = content_type.split(";")[0].strip().lower()
    store, settings = backend.store, backend.settings
    query = dict(request.query_params)
    query_name = query.pop("name", None)
    query_webhook = query.pop("webhook", None)
    job_id = store.new_id()
    await run_in_threadpool(quotas.admit, store, settings, caller.owner, job_id)
    sink = UploadSink(backend.aredis, store.keys.input(job_id), settings, UploadCheck(settings))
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
    except BaseException:
        await backend.aredis.delete(store.keys.input(job_id))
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


@router.get("", summary="Recent jobs, newest first", response_model=JobList)
def list_jobs(backend: BackendDep, caller: CallerDep,
              limit: Annotated[int, Query(ge=1, le=200)] = 20,
              offset: Annotated[int, Query(ge=0)] = 0) -> dict[str, Any]:
    """With API keys, only the caller's own jobs."""
    owner = caller.owner if caller.enforced else None
    ids, total = backend.store.list_ids(limit, offset, owner)
    jobs = [job_view(r, queue_position(backend.queue, r), full=False)
            for r in backend.store.get_jobs(ids)]
    return {"jobs": jobs, "total": total, "limit": limit, "offset": offset}


@router.get("/{job_id}", summary="Poll one job", response_model=JobView,
            responses={200: {"description": "The job object (docs/api.md)."}})
async def get_job(job_id: str, backend: BackendDep, caller: CallerDep) -> JSONResponse:
    """The most frequent request: served on the event loop with the async Redis client
    (one HGETALL, plus one LPOS while queued), no threadpool hop, and the plain dict
    written as JSON without FastAPI's generic re-encoding."""
    record = await require_job_async(backend, job_id, caller)
    position = await queue_position_async(backend.aredis, backend.queue, record)
    return JSONResponse(job_view(record, position))


@router.get("/{job_id}/events", summary="Iteration reports after iteration N",
            response_model=EventList)
async def get_events(job_id: str, request: Request, backend: BackendDep, caller: CallerDep,
                     after: Annotated[int, Query(ge=-1)] = -1,
                     wait: Annotated[float, Query(ge=0)] = 0.0) -> dict[str, Any]:
    """With `wait` > 0, long-polls up to `wait` seconds (at most 30) until an event exists
    or the job is terminal; a long-poll takes one of the key's stream slots (429 past
    `max_streams_per_key`)."""
    record = await require_job_async(backend, job_id, caller)
    if wait <= 0:
        return await _events_after(request, backend, record, after, 0.0)
    with backend.streams.hold(quotas.stream_holder(request, caller)):
        return await _events_after(request, backend, record, after, min(wait, MAX_WAIT_S))


async def _events_after(request: Request, backend: Backend, record: dict[str, Any],
                        after: int, wait: float) -> dict[str, Any]:
    """The job's events after iteration `after`, waiting on the event tail up to `wait`
    seconds for one (or for the end of the job, or for the client to leave)."""
    store, aredis, job_id = backend.store, backend.aredis, record["id"]
    deadline = time.monotonic() + wait
    key = store.keys.events(job_id)
    while True:
        entries = await aredis.xrange(key)
        events = current_attempt_events([decode_event(f) for _, f in entries], after)
        status = (await aredis.hget(store.keys.job(job_id), "status") or b"").decode()
        status = status or record["status"]
        remaining = deadline - time.monotonic()
        if (events or status in TERMINAL or remaining <= 0
                or await request.is_disconnected()):
            return {"id": job_id, "status": status, "events": events}
        last = entries[-1][0] if entries else "0-0"
        await backend.tail.wait(key, last, min(remaining, RECHECK_S))


@router.get("/{job_id}/result", summary="The solution of a finished job",
            responses={200: {"content": {"application/json": {}, "text/plain": {},
                                         "application/x-ply": {}, "application/x-npz": {},
                                         "application/zip": {},
                                         "application/octet-stream": {}}}})
def get_result(job_id: str, store: StoreDep, caller: CallerDep,
               format: ResultFormat = "json") -> Response:
    """A succeeded job's solution, or the last accepted iterate of a solve that was
    cancelled (`result_kind` `partial` in the job object)."""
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
    return result_response(store, record, *solution, format)


@router.post("/{job_id}/cancel", status_code=202, summary="Cancel a queued or running job",
             response_model=CancelReply,
             responses={202: {"description": "Cancelled (queued) or cancelling (running)."},
                        409: {"description": "The job already finished; nothing changed."}})
def cancel(job_id: str, backend: BackendDep, caller: CallerDep) -> JSONResponse:
    """A queued job ends `cancelled` at once; a running one stops at its next iteration
    and keeps its last accepted iterate as a partial result."""
    record = require_job(backend.store, job_id, caller)
    return JSONResponse({**cancel_job(backend, record), "links": links(job_id)},
                        status_code=202)


@router.delete("/{job_id}", status_code=204, summary="Delete a job and its data",
               responses={204: {"description": "Deleted (a running solve was stopped)."}})
def delete(job_id: str, backend: BackendDep, caller: CallerDep) -> Response:
    delete_job(backend, require_job(backend.store, job_id, caller))
    return Response(status_code=204)


@router.post("/{job_id}/restart", status_code=202, summary="Run a finished job again",
             response_model=JobView,
             responses={202: {"description": "The new job (queued)."},
                        409: {"description": "The job is still queued or running."}})
async def restart(job_id: str, request: Request, backend: BackendDep,
                  caller: CallerDep) -> JSONResponse:
    """A new job on the same input. New options, if any, as a JSON object body (the
    multipart `options` field's rules) or as query parameters; they replace the old
    job's values of the options they name. `?name=` renames it; `?webhook=` gives it a
    webhook (the old job's is not carried over)."""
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
