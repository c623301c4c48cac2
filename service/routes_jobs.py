"""Routes of `/v1/jobs`: submit, poll, events (long-poll), result, cancel, delete, restart,
list. Each declares its parameters and calls one function of the job layer
(`job_layer`)."""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, Query, Request, Response
from fastapi.responses import JSONResponse

from client.wire import CancelReply, EventList, JobAccepted, JobList, JobView

from . import job_layer
from .auth import CallerDep
from .deps import BackendDep
from .results import ResultFormat

router = APIRouter(prefix="/v1/jobs", tags=["jobs"])

@router.post("", status_code=202, summary="Submit a BAL problem", response_model=JobAccepted,
             responses={202: {"description": "Accepted; poll the `self` link."}})
async def submit(request: Request, backend: BackendDep, caller: CallerDep) -> JSONResponse:
    """Multipart (`file`, optional `options` JSON) or a raw body with options as query
    parameters. The key's quotas are checked first; the body is checked as it streams to
    storage (ingest.UploadCheck), and refused at its first defect."""
    return await job_layer.submit_job(request, backend, caller)


@router.get("", summary="Recent jobs, newest first", response_model=JobList)
def list_jobs(backend: BackendDep, caller: CallerDep,
              limit: Annotated[int, Query(ge=1, le=200)] = 20,
              offset: Annotated[int, Query(ge=0)] = 0) -> dict[str, Any]:
    """With API keys, only the caller's own jobs."""
    return job_layer.list_jobs(backend, caller, limit, offset)


@router.get("/{job_id}", summary="Poll one job", response_model=JobView,
            responses={200: {"description": "The job object (docs/api.md)."}})
async def get_job(job_id: str, backend: BackendDep, caller: CallerDep) -> JSONResponse:
    """The most frequent request: served on the event loop with the async Redis client
    (one HGETALL, plus one LPOS while queued), no threadpool hop, and the plain dict
    written as JSON without FastAPI's generic re-encoding."""
    return JSONResponse(await job_layer.job_object(backend, job_id, caller))


@router.get("/{job_id}/events", summary="Iteration reports after iteration N",
            response_model=EventList)
async def get_events(job_id: str, request: Request, backend: BackendDep, caller: CallerDep,
                     after: Annotated[int, Query(ge=-1)] = -1,
                     wait: Annotated[float, Query(ge=0)] = 0.0) -> dict[str, Any]:
    """With `wait` > 0, long-polls up to `wait` seconds (at most 30) until an event exists
    or the job is terminal; a long-poll takes one of the key's stream slots (429 past
    `max_streams_per_key`)."""
    return await job_layer.job_events(request, backend, job_id, caller, after, wait)


@router.get("/{job_id}/result", summary="The solution of a finished job",
            responses={200: {"content": {"application/json": {}, "text/plain": {},
                                         "application/x-ply": {}, "application/x-npz": {},
                                         "application/zip": {},
                                         "application/octet-stream": {}}}})
def get_result(job_id: str, backend: BackendDep, caller: CallerDep,
               format: ResultFormat = "json") -> Response:
    """A succeeded job's solution, or the last accepted iterate of a solve that was
    cancelled (`result_kind` `partial` in the job object)."""
    return job_layer.job_result(backend, job_id, caller, format)


@router.post("/{job_id}/cancel", status_code=202, summary="Cancel a queued or running job",
             response_model=CancelReply,
             responses={202: {"description": "Cancelled (queued) or cancelling (running)."},
                        409: {"description": "The job already finished; nothing changed."}})
def cancel(job_id: str, backend: BackendDep, caller: CallerDep) -> JSONResponse:
    """A queued job ends `cancelled` at once; a running one stops at its next iteration
    and keeps its last accepted iterate as a partial result."""
    return job_layer.cancel(backend, job_id, caller)


@router.delete("/{job_id}", status_code=204, summary="Delete a job and its data",
               responses={204: {"description": "Deleted (a running solve was stopped)."}})
def delete(job_id: str, backend: BackendDep, caller: CallerDep) -> Response:
    return job_layer.delete(backend, job_id, caller)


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
    return await job_layer.restart(request, backend, job_id, caller)
