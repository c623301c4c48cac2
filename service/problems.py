"""RFC 9457 problem+json for every error the API returns, FastAPI's own included. Every
`type` is a slug of the wire contract's catalogue (`client.wire.PROBLEM_TYPES`), whose
entry gives the status and the default title, and the client's exception for it."""

from __future__ import annotations

import logging
from http import HTTPStatus
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from redis.exceptions import ConnectionError as RedisConnectionError
from redis.exceptions import TimeoutError as RedisTimeoutError
from starlette.exceptions import HTTPException as StarletteHTTPException

from client.wire import DEFAULT_SLUGS, PROBLEM_BASE, PROBLEM_TYPES

from .encoding import SafeJSONResponse

log = logging.getLogger(__name__)

MEDIA_TYPE = "application/problem+json"
REDIS_RETRY_AFTER_S = 2


class Problem(Exception):
    """An error the API reports on purpose: status, slug, title, a sentence, extras."""

    def __init__(self, status: int, detail: str, *, slug: str | None = None,
                 title: str | None = None, headers: dict[str, str] | None = None,
                 **extra: Any) -> None:
        super().__init__(detail)
        self.status = status
        self.detail = detail
        self.slug = slug or DEFAULT_SLUGS.get(status, "error")
        known = PROBLEM_TYPES.get(self.slug)
        self.title = title or (known.title if known else HTTPStatus(status).phrase)
        self.headers = headers
        self.extra = extra

    def body(self, instance: str) -> dict[str, Any]:
        return {"type": PROBLEM_BASE + self.slug, "title": self.title, "status": self.status,
                "detail": self.detail, "instance": instance, **self.extra}


def problem_response(problem: Problem, instance: str) -> JSONResponse:
    """The problem+json response; a client's text echoed in it never breaks its encoding."""
    return SafeJSONResponse(problem.body(instance), status_code=problem.status,
                            media_type=MEDIA_TYPE, headers=problem.headers)


def validation_errors(errors: list[dict[str, Any]], *, skip_loc: int = 0) -> list[dict[str, str]]:
    """pydantic errors as [{"field", "message"}], unknown keys said plainly."""
    out = []
    for error in errors:
        field = ".".join(str(p) for p in error.get("loc", ())[skip_loc:]) or "(body)"
        message = "unknown option" if error.get("type") == "extra_forbidden" else error["msg"]
        out.append({"field": field, "message": message})
    return out


def install(app: FastAPI) -> None:
    """Route every error of `app` through problem+json."""

    @app.exception_handler(Problem)
    async def _problem(request: Request, exc: Problem) -> JSONResponse:
        return problem_response(exc, request.url.path)

    @app.exception_handler(StarletteHTTPException)
    async def _http(request: Request, exc: StarletteHTTPException) -> JSONResponse:
        detail = exc.detail if isinstance(exc.detail, str) else HTTPStatus(exc.status_code).phrase
        if exc.status_code == 404 and detail == "Not Found":
            detail = f"There is nothing at {request.url.path}."
        elif exc.status_code == 405:
            detail = f"{request.method} is not allowed on {request.url.path}."
        return problem_response(Problem(exc.status_code, detail, headers=exc.headers),
                                request.url.path)

    @app.exception_handler(RequestValidationError)
    async def _invalid(request: Request, exc: RequestValidationError) -> JSONResponse:
        errors = validation_errors(list(exc.errors()), skip_loc=1)
        text = "; ".join(f"{e['field']}: {e['message']}" for e in errors)
        return problem_response(Problem(422, f"The request is invalid: {text}.",
                                        errors=errors), request.url.path)

    @app.exception_handler(RedisConnectionError)
    @app.exception_handler(RedisTimeoutError)
    async def _redis_down(request: Request, exc: Exception) -> JSONResponse:
        # An outage of the job store is temporary: say so (503, Retry-After), not 500.
        log.warning("Redis unavailable on %s %s: %s", request.method, request.url.path, exc)
        return problem_response(Problem(
            503, "The job store (Redis) is unreachable right now; retry shortly.",
            slug="redis-unavailable", title="Redis unavailable",
            headers={"Retry-After": str(REDIS_RETRY_AFTER_S)}), request.url.path)

    @app.exception_handler(Exception)
    async def _unexpected(request: Request, exc: Exception) -> JSONResponse:
        log.exception("unhandled error on %s %s", request.method, request.url.path)
        return problem_response(Problem(500, "The server failed on this request; the error "
                                        "was logged.", slug="internal-error"), request.url.path)
