"""Typed exceptions of the client, one per kind of server answer.

Each carries the server's `application/problem+json` body (`type`, `title`, `status`,
`detail`, `instance`) and its extra members (`line` of a BAL format error, `errors` of
invalid options, ...), so callers can branch on the class and show the server's sentence.
The class comes from the problem's `type` slug (the catalogue `client.wire.PROBLEM_TYPES`):
a 422 `device-unavailable` is a `DeviceUnavailable`, not an `InvalidOptions`. A slug the
catalogue does not know (a newer server's) falls back to the class of its HTTP status.
"""

from __future__ import annotations

from typing import Any

import httpx

from .wire import PROBLEM_TYPES, problem_slug

_PROBLEM_KEYS = ("type", "title", "status", "detail", "instance")


class FaisceauError(Exception):
    """Base of every error the client raises on purpose."""

    def __init__(
        self,
        detail: str,
        *,
        status: int | None = None,
        title: str | None = None,
        type: str | None = None,
        instance: str | None = None,
        extras: dict[str, Any] | None = None,
    ) -> None:
        self.detail = detail
        self.status = status
        self.title = title
        self.type = type
        self.instance = instance
        self.extras = dict(extras or {})
        super().__init__(self._message())

    @property
    def line(self) -> int | None:
        """The 1-based line of a BAL format error, when the server names one."""
        return self.extras.get("line")

    @property
    def errors(self) -> list[dict[str, Any]]:
        """Per-field errors of rejected options: `[{"field": ..., "message": ...}]`."""
        return list(self.extras.get("errors") or [])

    @property
    def problem(self) -> dict[str, Any]:
        """The problem+json body this error was built from."""
        body = {k: getattr(self, k) for k in _PROBLEM_KEYS if getattr(self, k) is not None}
        return {**body, **self.extras}

    def _message(self) -> str:
        head = " ".join(str(p) for p in (self.status, self.title) if p is not None)
        text = f"{head}: {self.detail}" if head else self.detail
        fields = "; ".join(
            f"{e.get('field')}: {e.get('message')}" for e in self.errors if isinstance(e, dict))
        return f"{text} ({fields})" if fields else text


class InvalidRequest(FaisceauError):
    """400: the server could not accept the input (e.g. not a BAL file)."""


class UnsupportedMediaType(InvalidRequest):
    """415: the upload's content type is not one the server takes."""


class InvalidOptions(InvalidRequest):
    """422: unknown or invalid solver options; `errors` names the fields."""


class InvalidBAL(InvalidRequest):
    """400 `bal-format`: the upload is not a valid BAL file; `line` names where."""


class DeviceUnavailable(InvalidRequest):
    """422 `device-unavailable`: no live worker has the OpenCL device the options ask for;
    `extras["device"]` is the device asked for."""


class WebhookRefused(InvalidRequest):
    """422 `webhook-refused`: this service may not call the webhook URL given (its host
    is not among those the service allows); `errors` names the field."""


class Unauthorized(FaisceauError):
    """401/403: missing or wrong API key."""


class NotFound(FaisceauError):
    """404: no such job (or it was deleted)."""


class JobNotFound(NotFound):
    """404 `job-not-found`: no such job, or not one this API key may see."""


class Conflict(FaisceauError):
    """409: the job is not in a state that allows this (e.g. result while running)."""


class AlreadyFinished(Conflict):
    """409 `already-finished`: a cancel of a job that has ended; its result is kept."""


class JobActive(Conflict):
    """409 `job-active`: a restart of a job still queued or running."""


class NoResult(Conflict):
    """409 `no-result`/`no-scene`: the job has no result (yet, or any more) to show."""


class InputGone(Conflict):
    """409 `no-input`: a restart of a job whose input is no longer stored."""


class PayloadTooLarge(FaisceauError):
    """413: the upload or its decompressed size is over the server's cap."""


class ProblemTooLarge(PayloadTooLarge):
    """413 `problem-too-large`: more cameras, points or observations than the service
    takes; `extras` name the limit (`limit_name`, `limit`) and the problem's `value`."""


class RateLimited(FaisceauError):
    """429: too many requests; `retry_after` is the server's hint in seconds, if any."""

    @property
    def retry_after(self) -> float | None:
        value = self.extras.get("retry_after")
        try:
            return float(value) if value is not None else None
        except (TypeError, ValueError):
            return None


class TooManyActiveJobs(RateLimited):
    """429 `too-many-active-jobs`: the API key has its most queued or running jobs."""


class TooManyStreams(RateLimited):
    """429 `too-many-streams`: the API key has its most websockets and long-polls open."""


class ServerError(FaisceauError):
    """5xx: the server failed."""


class ServerUnavailable(ServerError):
    """503 (or unreachable): Redis down, no worker alive, or no server listening."""


class NoWorkers(ServerUnavailable):
    """503 `no-workers`: the service is up, but no worker is alive to run jobs."""


class WaitTimeout(FaisceauError, TimeoutError):
    """`Job.wait(timeout=...)` ran out before the job finished."""


_BY_STATUS: dict[int, type[FaisceauError]] = {
    400: InvalidRequest,
    401: Unauthorized,
    403: Unauthorized,
    404: NotFound,
    409: Conflict,
    413: PayloadTooLarge,
    415: UnsupportedMediaType,
    422: InvalidOptions,
    429: RateLimited,
    502: ServerUnavailable,
    503: ServerUnavailable,
    504: ServerUnavailable,
}


def error_class(status: int, slug: str | None = None) -> type[FaisceauError]:
    """The exception class for a problem's slug (`client.wire.PROBLEM_TYPES`), else for
    its HTTP status."""
    if slug is not None and slug in _BY_SLUG:
        return _BY_SLUG[slug]
    if status in _BY_STATUS:
        return _BY_STATUS[status]
    if status >= 500:
        return ServerError
    if status >= 400:
        return InvalidRequest
    return FaisceauError


def error_from_problem(body: dict[str, Any], status: int | None = None) -> FaisceauError:
    """Build the typed exception for a problem+json body."""
    status = status if status is not None else body.get("status")
    extras = {k: v for k, v in body.items() if k not in _PROBLEM_KEYS}
    slug = problem_slug(body.get("type")) if isinstance(body.get("type"), str) else None
    if isinstance(status, int):
        cls = error_class(status, slug)
    else:
        cls = _BY_SLUG.get(slug, FaisceauError) if slug is not None else FaisceauError
    detail = body.get("detail") or body.get("title") or "the server rejected the request"
    return cls(
        str(detail),
        status=status,
        title=body.get("title"),
        type=body.get("type"),
        instance=body.get("instance"),
        extras=extras,
    )


def error_from_response(response: httpx.Response) -> FaisceauError:
    """Build the typed exception for an HTTP error response (problem+json or not)."""
    body: dict[str, Any] = {}
    try:
        parsed = response.json()
        if isinstance(parsed, dict):
            body = parsed
    except ValueError:
        pass
    if not isinstance(body.get("detail"), str):
        # FastAPI's default {"detail": ...} or a proxy's HTML page: keep the server's words.
        raw = body.get("detail")
        text = raw if raw is not None else response.text.strip()
        body = {**body, "detail": _short(text) or response.reason_phrase}
    body.setdefault("title", response.reason_phrase)
    body.setdefault("instance", response.request.url.path if _has_request(response) else None)
    if "retry-after" in response.headers:
        body.setdefault("retry_after", response.headers["retry-after"])
    return error_from_problem(body, status=response.status_code)


def _has_request(response: httpx.Response) -> bool:
    try:
        response.request  # noqa: B018 - raises when the response was built without one
    except RuntimeError:
        return False
    return True


def _short(value: Any, limit: int = 500) -> str:
    text = value if isinstance(value, str) else str(value)
    return text if len(text) <= limit else text[:limit] + "..."


# The catalogue's exception names resolved to the classes above (its test checks each).
_BY_SLUG: dict[str, type[FaisceauError]] = {
    slug: globals()[problem.exception] for slug, problem in PROBLEM_TYPES.items()}
