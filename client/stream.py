"""Follow a job's websocket stream, reconnecting on a dropped connection.

On reconnect the stream is reopened with `?after=<last iteration seen>`, and messages the
server replays again (summary, solution parts, points) are dropped, so the caller sees
every message exactly once, in order, ending with the `end` message. Each message is
parsed with the wire contract's `StreamMessage` union (`client.wire`): `follow` yields the
JSON objects as sent, `follow_messages` the parsed models.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Any
from urllib.parse import urlencode

from pydantic import BaseModel, ValidationError
from websockets.exceptions import ConnectionClosed, InvalidHandshake, InvalidStatus

from .errors import FaisceauError, ServerError, ServerUnavailable, WaitTimeout, error_class
from .wire import (
    PROBLEM_BASE,
    STREAM_CLOSE_SLUGS,
    EndMessage,
    ErrorMessage,
    IterationMessage,
    PointsMessage,
    SolutionMessage,
    SummaryMessage,
    parse_message,
)

Connect = Callable[..., Any]

MAX_MESSAGE_BYTES = 64 * 2**20  # a 50 000-point solution part is a few MB of JSON


@dataclass
class _Seen:
    """What the caller has already been given, to drop replayed messages."""

    last_iteration: int
    last_points: int = -1
    summary: bool = False
    parts: set[int] = field(default_factory=set)

    def admit(self, message: BaseModel) -> bool:
        """True (and remember it) when `message` has not been yielded before."""
        if isinstance(message, IterationMessage):
            if message.iteration <= self.last_iteration:
                return False
            self.last_iteration = message.iteration
        elif isinstance(message, PointsMessage):
            if message.iteration <= self.last_points:
                return False
            self.last_points = message.iteration
        elif isinstance(message, SummaryMessage):
            if self.summary:
                return False
            self.summary = True
        elif isinstance(message, SolutionMessage):
            if message.part in self.parts:
                return False
            self.parts.add(message.part)
        return True


def stream_url(base_url: str, job_id: str, after: int, points_every: int) -> str:
    """The ws:// (or wss://) URL of a job's stream."""
    scheme, rest = base_url.split("://", 1)
    ws_scheme = {"http": "ws", "https": "wss"}.get(scheme, scheme)
    query = urlencode({"after": after, "points_every": points_every})
    return f"{ws_scheme}://{rest.rstrip('/')}/v1/jobs/{job_id}/stream?{query}"


def follow(connect: Connect, base_url: str, job_id: str, *, headers: dict[str, str],
           **options: Any) -> Iterator[dict[str, Any]]:
    """Yield the job's stream messages (JSON objects as sent) once each, reconnecting up to
    `max_reconnects` times in a row (a received message resets the count). Ends after the
    `end` message. `options`: those of `_follow` (after, points_every, deadline,
    open_timeout, max_reconnects, reconnect_delay)."""
    for raw, _ in _follow(connect, base_url, job_id, headers=headers, **options):
        yield raw


def follow_messages(connect: Connect, base_url: str, job_id: str, *,
                    headers: dict[str, str], **options: Any) -> Iterator[BaseModel]:
    """`follow`, yielding each message as its `client.wire` model (`IterationMessage`,
    `SummaryMessage`, ..., `OtherMessage` for a type this client does not know)."""
    for _, message in _follow(connect, base_url, job_id, headers=headers, **options):
        yield message


def _follow(
    connect: Connect,
    base_url: str,
    job_id: str,
    *,
    headers: dict[str, str],
    after: int = -1,
    points_every: int = 0,
    deadline: float | None = None,
    open_timeout: float = 10.0,
    max_reconnects: int = 5,
    reconnect_delay: float = 0.5,
) -> Iterator[tuple[dict[str, Any], BaseModel]]:
    """The stream's messages once each, as (JSON object, parsed model)."""
    seen = _Seen(last_iteration=after)
    failures = 0
    while True:
        _remaining(deadline, job_id)
        url = stream_url(base_url, job_id, seen.last_iteration, points_every)
        try:
            ws = connect(url, additional_headers=headers, open_timeout=open_timeout,
                         max_size=MAX_MESSAGE_BYTES)
        except InvalidStatus as exc:
            status = exc.response.status_code
            if status < 500:
                raise error_class(status)(
                    f"the server refused the stream of job {job_id} (HTTP {status})",
                    status=status) from exc
            failures = _count_failure(failures, max_reconnects, job_id, exc)
            _pause(reconnect_delay, failures, deadline)
            continue
        except (OSError, InvalidHandshake, TimeoutError) as exc:
            failures = _count_failure(failures, max_reconnects, job_id, exc)
            _pause(reconnect_delay, failures, deadline)
            continue
        refusal: ErrorMessage | None = None
        with ws:
            try:
                while True:
                    raw = json.loads(ws.recv(timeout=_remaining(deadline, job_id)))
                    message = _parse(raw, job_id)
                    failures = 0
                    if isinstance(message, ErrorMessage):
                        refusal = message
                    elif seen.admit(message):
                        yield raw, message
                    if isinstance(message, EndMessage):
                        return
            except ConnectionClosed as exc:
                code = exc.rcvd.code if exc.rcvd is not None else None
                if refusal is not None or (code is not None and 4000 <= code < 5000):
                    raise _refused(job_id, code, refusal) from exc
                failures = _count_failure(failures, max_reconnects, job_id, exc)
            except TimeoutError:
                raise WaitTimeout(f"job {job_id} did not finish in time") from None
        _pause(reconnect_delay, failures, deadline)


def _parse(raw: Any, job_id: str) -> BaseModel:
    """One message as its wire model; a malformed one is the server's error."""
    if not isinstance(raw, dict):
        raise ServerError(f"the stream of job {job_id} sent a message that is not a JSON "
                          f"object: {str(raw)[:200]}")
    try:
        return parse_message(raw)
    except ValidationError as exc:
        raise ServerError(f"the stream of job {job_id} sent a malformed "
                          f"{raw.get('type')!r} message: {exc}") from None


def _refused(job_id: str, code: int | None, refusal: ErrorMessage | None) -> FaisceauError:
    """The typed error for a refused stream: from the `error` message's slug and status,
    else from the application close code 4xxx (4000 + HTTP status, e.g. 4404)."""
    status = code - 4000 if code is not None and 4000 <= code < 5000 else None
    if refusal is not None and refusal.status is not None:
        status = refusal.status
    slug = refusal.slug if refusal is not None else None
    slug = slug or STREAM_CLOSE_SLUGS.get(code or 0)
    cls = error_class(status, slug) if status is not None else FaisceauError
    text = (refusal.detail if refusal is not None and refusal.detail
            else f"the server closed the stream of job {job_id} (code {code})")
    return cls(text, status=status, type=_type_of(slug))


def _type_of(slug: str | None) -> str | None:
    return PROBLEM_BASE + slug if slug else None


def _count_failure(failures: int, limit: int, job_id: str, exc: BaseException) -> int:
    failures += 1
    if failures > limit:
        raise ServerUnavailable(
            f"lost the stream of job {job_id} and could not reconnect after {limit} "
            f"attempts: {exc}", title="Stream Unavailable") from exc
    return failures


def _pause(delay: float, failures: int, deadline: float | None) -> None:
    """Back off before reconnecting: delay, 2·delay, 4·delay ... (capped at 5 s)."""
    wait = min(delay * 2 ** max(failures - 1, 0), 5.0)
    if deadline is not None:
        wait = min(wait, max(deadline - time.monotonic(), 0.0))
    if wait > 0:
        time.sleep(wait)


def _remaining(deadline: float | None, job_id: str) -> float | None:
    if deadline is None:
        return None
    left = deadline - time.monotonic()
    if left <= 0:
        raise WaitTimeout(f"job {job_id} did not finish in time")
    return left

