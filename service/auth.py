"""API keys: who is calling, and whether they may see a job.

When `FAISCEAU_API_KEYS` is set, every request under `/v1` (and `/metrics`) but
`/v1/health` needs a key, sent as `Authorization: Bearer <key>` or `X-API-Key: <key>`
(the websocket may also use `?token=<key>`, since browsers cannot set its headers).
The page, its assets and the OpenAPI docs stay open: they carry no data. A pure ASGI
middleware does it, so HTTP routes and the websocket are covered alike, and the token is
stripped from the query string before anything (routes, access logs) sees it. Keys are
held only as SHA-256 digests and compared in constant time; a job's owner is a prefix of
its key's digest, so another key's jobs look as if they did not exist (404 / 4404).
"""

from __future__ import annotations

import hashlib
import hmac
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from typing import Annotated, Any
from urllib.parse import parse_qsl, urlencode

from fastapi import Depends
from starlette.requests import HTTPConnection
from starlette.types import ASGIApp, Receive, Scope, Send
from starlette.websockets import WebSocket

from worker.apikeys import ANONYMOUS, DIGEST_PREFIX, owner_id

from .problems import Problem, problem_response
from .redact import is_token_name

SCOPE_KEY = "faisceau.caller"
PUBLIC_API_PATHS = frozenset({"/v1/health"})
TOKEN_PARAM = "token"
REALM = 'Bearer realm="faisceau"'
CLOSE_UNAUTHORIZED = 4401


@dataclass(frozen=True)
class Caller:
    """The identity of a request: an owner id, and whether ownership is enforced."""

    owner: str
    enforced: bool

    def can_see(self, record: Mapping[str, Any]) -> bool:
        """Whether the job `record` belongs to this caller (always, without keys)."""
        return not self.enforced or record.get("owner") == self.owner


OPEN = Caller(ANONYMOUS, enforced=False)
NOBODY = Caller("", enforced=True)


class Keyring:
    """The configured keys as SHA-256 digests, with their owner ids."""

    def __init__(self, digests: Iterable[str]) -> None:
        entries = [(bytes.fromhex(d[len(DIGEST_PREFIX):]), owner_id(d)) for d in digests]
        self._entries = entries

    @property
    def enabled(self) -> bool:
        return bool(self._entries)

    def identify(self, key: str) -> str | None:
        """The owner id of `key`, or None; every digest is compared, in constant time."""
        presented = hashlib.sha256(key.encode("utf-8")).digest()
        found = None
        for digest, owner in self._entries:
            if hmac.compare_digest(presented, digest):
                found = owner
        return found


def is_protected(path: str) -> bool:
    """API paths need a key; the page, static assets and docs do not."""
    if path in PUBLIC_API_PATHS:
        return False
    return path == "/v1" or path.startswith("/v1/") or path == "/metrics"


def caller_of(connection: HTTPConnection) -> Caller:
    """The caller the middleware identified; without one, nobody when keys are on."""
    caller = connection.scope.get(SCOPE_KEY)
    if isinstance(caller, Caller):
        return caller
    keyring: Keyring | None = getattr(connection.app.state, "keyring", None)
    return NOBODY if keyring is not None and keyring.enabled else OPEN


async def _caller_dependency(connection: HTTPConnection) -> Caller:
    """`caller_of` as a dependency; `async` so FastAPI calls it on the event loop instead
    of hopping to its threadpool (a GIL hand-off per request under load)."""
    return caller_of(connection)


CallerDep = Annotated[Caller, Depends(_caller_dependency)]


class AuthMiddleware:
    """Identify the caller of every HTTP and websocket request; refuse protected ones
    without a valid key (401 problem+json, or websocket close 4401)."""

    def __init__(self, app: ASGIApp, keyring: Keyring) -> None:
        self.app, self.keyring = app, keyring

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] not in ("http", "websocket"):
            await self.app(scope, receive, send)
            return
        token = _pop_query_token(scope)
        if not self.keyring.enabled:
            scope[SCOPE_KEY] = OPEN
        elif is_protected(scope["path"]):
            key = _header_key(scope) or (token if scope["type"] == "websocket" else None)
            owner = self.keyring.identify(key) if key else None
            if owner is None:
                await _refuse(scope, receive, send, missing=not key)
                return
            scope[SCOPE_KEY] = Caller(owner, enforced=True)
        await self.app(scope, receive, send)


def _header_key(scope: Scope) -> str | None:
    """The key of `Authorization: Bearer …`, else of `X-API-Key`."""
    headers = dict(scope.get("headers") or ())
    authorization = headers.get(b"authorization", b"").decode("latin-1").strip()
    scheme, _, value = authorization.partition(" ")
    if scheme.lower() == "bearer" and value.strip():
        return value.strip()
    api_key = headers.get(b"x-api-key", b"").decode("latin-1").strip()
    return api_key or None


def _pop_query_token(scope: Scope) -> str | None:
    """Remove every `token` parameter from the scope, however its name is spelled (in
    place, so access logs never show it); the value of the last one named exactly `token`
    (once decoded, as any query parameter) is the key."""
    raw = scope.get("query_string") or b""
    if b"=" not in raw:
        return None
    pairs = parse_qsl(raw.decode("latin-1"), keep_blank_values=True)
    kept = [(k, v) for k, v in pairs if not is_token_name(k)]
    if len(kept) == len(pairs):
        return None
    scope["query_string"] = urlencode(kept).encode()
    tokens = [v.strip() for k, v in pairs if k == TOKEN_PARAM]
    return tokens[-1] if tokens and tokens[-1] else None


def unauthorized(missing: bool) -> Problem:
    """The 401 problem; it never repeats what was sent."""
    if missing:
        return Problem(401, "This endpoint needs an API key: send it as `Authorization: "
                       "Bearer <key>` or `X-API-Key: <key>` (the websocket also accepts "
                       "`?token=<key>`).", slug="missing-api-key", title="API key required",
                       headers={"WWW-Authenticate": REALM})
    return Problem(401, "The API key sent is not valid for this service.",
                   slug="invalid-api-key", title="Invalid API key",
                   headers={"WWW-Authenticate": f'{REALM}, error="invalid_token"'})


async def _refuse(scope: Scope, receive: Receive, send: Send, *, missing: bool) -> None:
    problem = unauthorized(missing)
    if scope["type"] == "http":
        await problem_response(problem, scope["path"])(scope, receive, send)
        return
    websocket = WebSocket(scope, receive, send)
    await websocket.accept()
    await websocket.send_json({"type": "error", "status": 401, "detail": problem.detail})
    await websocket.close(code=CLOSE_UNAUTHORIZED)
