"""The wire contract of the HTTP API: every shape the service sends and the client reads.

One definition, imported by both sides: the service builds its answers from these models
(and documents them in its OpenAPI), the client parses them with the same models, and the
web page's constants are generated from this module (`python -m service.webwire`). It
needs pydantic alone, so a client install carries it without the server's packages.

- `JobStatus`: the statuses a job record has; `CANCELLING` is the one extra word a
  cancel's reply may say of a running job that was told to stop.
- `JobView` (`GET /v1/jobs/{id}`), `JobList`, `JobAccepted`, `CancelReply`, `EventList`.
- `StreamMessage`: the websocket's messages, a union discriminated on `type`.
- `PROBLEM_TYPES`: every problem+json `type` the service answers with, by slug, with its
  HTTP status and the client exception (in `client.errors`) it becomes.
- `ITERATION_COLUMNS`, `JOB_COLUMNS`: the columns of the iteration table and job list.

Records mirrored from the solver (`IterationMessage`, `SummaryMessage`) allow extra
fields: fields may be added to the solver's records, never renamed.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, TypeAdapter, ValidationError


class JobStatus(StrEnum):
    """The status of a job record: queued, then running, then one of the terminal three."""

    QUEUED = "queued"
    RUNNING = "running"
    SUCCEEDED = "succeeded"
    FAILED = "failed"
    CANCELLED = "cancelled"


TERMINAL_STATUSES: frozenset[JobStatus] = frozenset(
    {JobStatus.SUCCEEDED, JobStatus.FAILED, JobStatus.CANCELLED})
# A cancel's reply for a running job: it stops at its next iteration and ends `cancelled`.
CANCELLING = "cancelling"
ResultKind = Literal["final", "partial"]
CancelState = Literal["cancelled", "cancelling"]


# A JSON number that is null where the value was not finite (strict JSON has no NaN or
# Infinity): the service writes a diverging solve's inf or nan as null.
Real = float | None


class _Open(BaseModel):
    """A record whose producer may add fields: unknown keys are kept, not refused."""

    model_config = ConfigDict(extra="allow")


# --- job objects ------------------------------------------------------------------------

class JobLinks(_Open):
    """The URLs of a job's resources, relative to the server."""

    self: str
    events: str
    stream: str
    result: str
    cancel: str
    restart: str


class ProblemSize(_Open):
    """The size of the uploaded problem, from its BAL header."""

    num_cameras: int | None = None
    num_points: int | None = None
    num_observations: int | None = None


class JobView(_Open):
    """One job, as `GET /v1/jobs/{id}` answers it. In a listing the `progress` and
    `summary` bodies are null; the list columns (`final_cost`, `iterations`,
    `duration_s`, `termination`) are there in both."""

    id: str
    name: str | None = Field(None, description="The upload's file name, or the name given.")
    status: JobStatus
    created_at: str | None = Field(None, description="ISO-8601 UTC time of the submission.")
    started_at: str | None = None
    finished_at: str | None = None
    duration_s: float | None = Field(
        None, description="Seconds from the start of the run to its end (to now while it "
        "runs); null before it started.")
    problem: ProblemSize | None = None
    options: dict[str, Any] | None = Field(None, description="The SolverOptions it runs with.")
    queue_position: int | None = Field(
        None, description="While queued: jobs ahead of it (0: the next to run).")
    iterations: int | None = Field(
        None, description="LM iterations so far (the summary's count once finished).")
    final_cost: Real = None
    termination: str | None = Field(
        None, description="The solver's termination (the summary's `status`): converged, "
        "max_iterations, max_wall_time, cancelled, failure, ...")
    result_kind: ResultKind | None = Field(
        None, description="`final`, or `partial` when the result is the last accepted "
        "iterate of a solve stopped by a cancel or its time limit; null without a result.")
    partial: bool = False
    progress: IterationMessage | None = Field(None, description="The latest iteration.")
    summary: SummaryMessage | None = None
    error: str | None = Field(None, description="Why a failed job failed.")
    attempts: int = 0
    restarted_from: str | None = Field(None, description="The job this one reruns.")
    resumed_from_iteration: int | None = Field(
        None, description="Where a retried attempt resumed from its checkpoint.")
    webhook: dict[str, Any] | None = None
    links: JobLinks


class JobList(_Open):
    """`GET /v1/jobs`: a page of jobs, newest first."""

    jobs: list[JobView]
    total: int
    limit: int
    offset: int


class JobAccepted(_Open):
    """`POST /v1/jobs` (202): the new job, queued; `notices` say what the service changed
    in its options (a wall time capped to the service's limit)."""

    id: str
    name: str | None = None
    status: JobStatus
    links: JobLinks
    notices: list[Any] | None = None


class CancelReply(_Open):
    """`POST /v1/jobs/{id}/cancel` (202)."""

    id: str
    status: CancelState
    links: JobLinks | None = None


# --- stream messages --------------------------------------------------------------------

class IterationMessage(_Open):
    """One LM iteration: the solver's IterationReport as JSON. The solver sends every
    field; a reader needs only `iteration` and `cost`."""

    type: Literal["iteration"] = "iteration"
    iteration: int
    cost: Real
    cost_change: Real = None
    gradient_max_norm: Real = None
    step_norm: Real = None
    relative_decrease: Real = None
    trust_region_radius: Real = None
    step_accepted: bool | None = None
    linear_solver_iterations: int | None = None
    residual_time_s: Real = None
    jacobian_time_s: Real = None
    linear_solver_time_s: Real = None
    iteration_time_s: Real = None
    wall_time_s: Real = None
    precision: str | None = None


class SummaryMessage(_Open):
    """The solve's final record: the solver's SolveSummary as JSON (sent once finished)."""

    type: Literal["summary"] = "summary"
    status: str = Field(description="The solver's termination.")
    message: str | None = None
    converged: bool | None = None
    initial_cost: Real = None
    final_cost: Real = None
    iterations: int | None = None
    successful_iterations: int | None = None
    wall_time_s: float | None = None
    rms_reprojection_error_px: float | None = None
    linear_solver: str | None = None
    precision: str | None = None
    num_cameras: int | None = None
    num_points: int | None = None
    num_observations: int | None = None
    resumed_from_iteration: int | None = Field(
        None, description="Where a retried attempt resumed from its checkpoint.")


class QueuedMessage(BaseModel):
    """While the job waits: its place in the queue (0: the next to run), when it changes."""

    type: Literal["queued"] = "queued"
    position: int


class PointsMessage(BaseModel):
    """The current points (m×3) at `iteration`, every `points_every` iterations."""

    type: Literal["points"] = "points"
    iteration: int
    points: list[list[float]]


class RestartMessage(_Open):
    """A retried attempt begins: iterations start over from its checkpoint."""

    type: Literal["restart"] = "restart"
    attempt: int
    reason: str | None = None


class SolutionMessage(BaseModel):
    """One part of the solution: points from `point_offset`, cameras (n×9) in part 0."""

    type: Literal["solution"] = "solution"
    part: int
    parts: int
    point_offset: int
    points: list[list[float]]
    cameras: list[list[float]]


class EndMessage(BaseModel):
    """The last message: the job's terminal status (and a failed job's error)."""

    type: Literal["end"] = "end"
    status: JobStatus
    error: str | None = None


class ErrorMessage(BaseModel):
    """The stream was refused (unknown job, too many streams); the socket closes next with
    code 4000 + `status`."""

    type: Literal["error"] = "error"
    detail: str
    status: int | None = None
    slug: str | None = Field(None, description="The problem type's slug (PROBLEM_TYPES).")


class OtherMessage(_Open):
    """A message of a type this client does not know (a newer server's): kept as is."""

    type: str


StreamMessage = Annotated[
    IterationMessage | QueuedMessage | PointsMessage | RestartMessage | SummaryMessage
    | SolutionMessage | EndMessage | ErrorMessage,
    Field(discriminator="type")]
STREAM_MESSAGES: TypeAdapter[Any] = TypeAdapter(StreamMessage)
MESSAGE_TYPES: frozenset[str] = frozenset(
    {"iteration", "queued", "points", "restart", "summary", "solution", "end", "error"})


def parse_message(data: dict[str, Any]) -> BaseModel:
    """One stream message as its model; a type this contract does not name comes back as
    `OtherMessage`. Raises `pydantic.ValidationError` for a known type with bad fields."""
    if data.get("type") not in MESSAGE_TYPES:
        return OtherMessage.model_validate(data)
    return STREAM_MESSAGES.validate_python(data)


def dump_message(message: BaseModel) -> dict[str, Any]:
    """A message as the JSON object sent: its `type` and the fields it was given (optional
    fields it was not given are left out, so a message carries only what it says)."""
    return {"type": message.type, **message.model_dump(mode="json", exclude_unset=True)}


class EventList(_Open):
    """`GET /v1/jobs/{id}/events`: the latest attempt's iterations after `after`."""

    id: str
    status: JobStatus
    events: list[IterationMessage]


# --- errors -----------------------------------------------------------------------------

PROBLEM_BASE = "https://faisceau.dev/problems/"


@dataclass(frozen=True)
class ProblemType:
    """A problem+json `type` the service answers with: `PROBLEM_BASE + slug`, its HTTP
    status, its default title, and the name of its exception class in `client.errors`."""

    slug: str
    status: int
    title: str
    exception: str


PROBLEM_TYPES: dict[str, ProblemType] = {p.slug: p for p in (
    # Defaults for a status raised without a slug of its own (FastAPI's and Starlette's).
    ProblemType("bad-request", 400, "Bad Request", "InvalidRequest"),
    ProblemType("unauthorized", 401, "Unauthorized", "Unauthorized"),
    ProblemType("forbidden", 403, "Forbidden", "Unauthorized"),
    ProblemType("not-found", 404, "Not Found", "NotFound"),
    ProblemType("method-not-allowed", 405, "Method Not Allowed", "InvalidRequest"),
    ProblemType("conflict", 409, "Conflict", "Conflict"),
    ProblemType("payload-too-large", 413, "Request Entity Too Large", "PayloadTooLarge"),
    ProblemType("unsupported-media-type", 415, "Unsupported Media Type",
                "UnsupportedMediaType"),
    ProblemType("invalid-request", 422, "Unprocessable Entity", "InvalidRequest"),
    ProblemType("internal-error", 500, "Internal Server Error", "ServerError"),
    ProblemType("service-unavailable", 503, "Service Unavailable", "ServerUnavailable"),
    # The upload.
    ProblemType("empty-file", 400, "Empty file", "InvalidRequest"),
    ProblemType("bad-multipart", 400, "Malformed multipart body", "InvalidRequest"),
    ProblemType("missing-file", 400, "No file", "InvalidRequest"),
    ProblemType("bal-format", 400, "Invalid BAL file", "InvalidBAL"),
    ProblemType("colmap-format", 400, "Invalid COLMAP model", "InvalidRequest"),
    ProblemType("zip-bomb", 400, "Zip bomb refused", "InvalidRequest"),
    ProblemType("upload-too-large", 413, "Upload too large", "PayloadTooLarge"),
    ProblemType("decompressed-too-large", 413, "Decompressed file too large",
                "PayloadTooLarge"),
    ProblemType("problem-too-large", 413, "Problem too large", "ProblemTooLarge"),
    ProblemType("invalid-options", 422, "Invalid solver options", "InvalidOptions"),
    ProblemType("device-unavailable", 422, "Device unavailable", "DeviceUnavailable"),
    ProblemType("webhook-refused", 422, "Webhook refused", "WebhookRefused"),
    # Keys and quotas.
    ProblemType("missing-api-key", 401, "API key required", "Unauthorized"),
    ProblemType("invalid-api-key", 401, "Invalid API key", "Unauthorized"),
    ProblemType("rate-limited", 429, "Too many submissions", "RateLimited"),
    ProblemType("too-many-active-jobs", 429, "Too many active jobs", "TooManyActiveJobs"),
    ProblemType("too-many-streams", 429, "Too many streams", "TooManyStreams"),
    # Jobs.
    ProblemType("job-not-found", 404, "Job not found", "JobNotFound"),
    ProblemType("already-finished", 409, "Job already finished", "AlreadyFinished"),
    ProblemType("job-active", 409, "Job still active", "JobActive"),
    ProblemType("no-result", 409, "No result", "NoResult"),
    ProblemType("no-input", 409, "Input gone", "InputGone"),
    ProblemType("no-scene", 409, "No scene", "NoResult"),
    ProblemType("no-covariance", 404, "No covariance", "NotFound"),
    # The service.
    ProblemType("redis-unavailable", 503, "Redis unavailable", "ServerUnavailable"),
    ProblemType("no-workers", 503, "No workers", "NoWorkers"),
)}
# The slug of a status raised without one.
DEFAULT_SLUGS: dict[int, str] = {
    400: "bad-request", 401: "unauthorized", 403: "forbidden", 404: "not-found",
    405: "method-not-allowed", 409: "conflict", 413: "payload-too-large",
    415: "unsupported-media-type", 422: "invalid-request", 500: "internal-error",
    503: "service-unavailable"}


def problem_slug(type_uri: str | None) -> str | None:
    """The slug of a problem+json `type` (`.../problems/no-result` -> `no-result`)."""
    if not type_uri or not type_uri.startswith(PROBLEM_BASE):
        return None
    return type_uri[len(PROBLEM_BASE):] or None


# --- table columns ----------------------------------------------------------------------

@dataclass(frozen=True)
class Column:
    """One column of a table: the JSON key it shows, its heading and width in the CLI's
    text table, and its heading on the web page (which has room for symbols)."""

    key: str
    label: str
    width: int
    heading: str


# The live iteration table: Ceres' column order, plus `accepted`.
ITERATION_COLUMNS: tuple[Column, ...] = (
    Column("iteration", "iter", 5, "iter"), Column("cost", "cost", 13, "cost"),
    Column("cost_change", "cost_change", 12, "Δcost"),
    Column("gradient_max_norm", "|gradient|", 11, "|g|∞"),
    Column("step_norm", "|step|", 11, "|step|"),
    Column("trust_region_radius", "tr_radius", 11, "radius"),
    Column("step_accepted", "accepted", 9, "ok"),
    Column("linear_solver_iterations", "lin_iter", 9, "lin. it."),
    Column("iteration_time_s", "iter_time", 10, "time s"),
    Column("wall_time_s", "total_time", 11, "total s"),
)
# The job list (CLI `list`, the web page's recent jobs); `problem` is cameras/points/obs.
JOB_COLUMNS: tuple[Column, ...] = (
    Column("id", "id", 32, "job"), Column("name", "name", 24, "name"),
    Column("status", "status", 17, "status"),
    Column("problem", "cameras/points/obs", 22, "cameras/points/observations"),
    Column("final_cost", "final_cost", 13, "final cost"),
    Column("iterations", "iterations", 10, "iterations"),
    Column("duration_s", "duration", 10, "duration"),
)
# Application close codes of the websocket (4000 + HTTP status) and their problem slugs.
STREAM_CLOSE_SLUGS: dict[int, str] = {4404: "job-not-found", 4429: "too-many-streams"}


def constants() -> dict[str, Any]:
    """The contract's constants as plain JSON (what the web page is generated from)."""
    return {
        "job_statuses": [s.value for s in JobStatus],
        "terminal_statuses": [s.value for s in JobStatus if s in TERMINAL_STATUSES],
        "cancelling": CANCELLING,
        "message_types": sorted(MESSAGE_TYPES),
        "iteration_columns": [{"key": c.key, "heading": c.heading} for c in ITERATION_COLUMNS],
        "job_columns": [{"key": c.key, "heading": c.heading} for c in JOB_COLUMNS],
        "problem_base": PROBLEM_BASE,
        "problem_types": {p.slug: {"status": p.status, "title": p.title}
                          for p in PROBLEM_TYPES.values()},
    }


JobView.model_rebuild()

__all__ = [
    "CANCELLING", "DEFAULT_SLUGS", "ITERATION_COLUMNS", "JOB_COLUMNS", "MESSAGE_TYPES",
    "PROBLEM_BASE", "PROBLEM_TYPES", "STREAM_MESSAGES", "TERMINAL_STATUSES", "CancelReply",
    "CancelState", "Column", "EndMessage", "ErrorMessage", "EventList", "IterationMessage",
    "JobAccepted", "JobLinks", "JobList", "JobStatus", "JobView", "OtherMessage",
    "PointsMessage", "ProblemSize", "ProblemType", "QueuedMessage", "RestartMessage",
    "ResultKind", "STREAM_CLOSE_SLUGS", "SolutionMessage", "StreamMessage", "SummaryMessage",
    "ValidationError",
    "constants", "dump_message", "parse_message", "problem_slug",
]
