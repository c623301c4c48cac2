"""`Client`: the Faisceau HTTP API over httpx — submit, list, health, info (and, through
`Job`, cancel, delete and restart).

Server from `base_url` or `$FAISCEAU_URL` (default http://127.0.0.1:8000), key from
`api_key` or `$FAISCEAU_API_KEY` (sent as `Authorization: Bearer <key>`). Errors come back
as the typed exceptions of `client.errors`, carrying the server's problem+json.
"""

from __future__ import annotations

import io
import json
import os
from collections.abc import Callable
from pathlib import Path
from typing import Any, BinaryIO

import httpx
import numpy as np
from websockets.sync.client import connect as _websocket_connect

from .bal import is_problem_like, to_bal_bytes
from .errors import ServerUnavailable, error_from_response
from .job import Job

DEFAULT_URL = "http://127.0.0.1:8000"
CHUNK_BYTES = 1 << 20
_MAGIC_SUFFIXES = ((b"BZh", ".txt.bz2"), (b"\x1f\x8b", ".txt.gz"), (b"PK\x03\x04", ".zip"))
UploadProgress = Callable[[int, "int | None"], None]


class Client:
    """A connection to one Faisceau server. Use as a context manager or call `close()`."""

    def __init__(
        self,
        base_url: str | None = None,
        api_key: str | None = None,
        timeout: float = 30.0,
        *,
        transport: httpx.BaseTransport | None = None,
        ws_connect: Callable[..., Any] = _websocket_connect,
        max_reconnects: int = 5,
        reconnect_delay: float = 0.5,
    ) -> None:
        self.base_url = (base_url or os.environ.get("FAISCEAU_URL") or DEFAULT_URL).rstrip("/")
        self.api_key = api_key if api_key is not None else os.environ.get("FAISCEAU_API_KEY")
        self.timeout = float(timeout)
        self.ws_connect = ws_connect
        self.max_reconnects = max_reconnects
        self.reconnect_delay = reconnect_delay
        self._http = httpx.Client(
            base_url=self.base_url, headers=self.auth_headers, timeout=self.timeout,
            transport=transport)

    @property
    def auth_headers(self) -> dict[str, str]:
        return {"Authorization": f"Bearer {self.api_key}"} if self.api_key else {}

    def __enter__(self) -> Client:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        self._http.close()

    def __repr__(self) -> str:
        return f"Client({self.base_url!r})"

    def request(self, method: str, path: str, **kwargs: Any) -> httpx.Response:
        """Send one request; a 4xx/5xx answer raises its typed `FaisceauError`."""
        try:
            response = self._http.request(method, path, **kwargs)
        except httpx.TransportError as exc:
            raise self._unreachable(exc) from exc
        if response.is_error:
            raise error_from_response(response)
        return response

    def download(self, path: str, out: BinaryIO, **kwargs: Any) -> None:
        """Stream a GET response body into `out` in chunks."""
        try:
            with self._http.stream("GET", path, **kwargs) as response:
                if response.is_error:
                    response.read()
                    raise error_from_response(response)
                for chunk in response.iter_bytes(CHUNK_BYTES):
                    out.write(chunk)
        except httpx.TransportError as exc:
            raise self._unreachable(exc) from exc

    def submit(self, source: str | os.PathLike[str] | bytes | BinaryIO | Any,
               name: str | None = None, *, progress: UploadProgress | None = None,
               **options: Any) -> Job:
        """Upload a BAL problem — a path (plain, .bz2, .gz; streamed), bytes, a binary
        file object, or a problem-like object — or a .zip of a COLMAP model (path, bytes or
        file), with SolverOptions keys as keyword
        arguments (validated by the server). `name` labels the job in listings (default:
        the file's name); `progress(sent, total)` is called as the file's bytes are read
        for sending (`total` None when unknown). Returns the queued `Job`."""
        data = {"options": json.dumps(options, default=json_default)} if options else {}
        if name:
            data["name"] = name
        if isinstance(source, str | os.PathLike):
            path = Path(source)
            with open(path, "rb") as handle:
                return self._post_job(data, (path.name, handle), progress)
        if isinstance(source, bytes | bytearray | memoryview):
            payload = bytes(source)
            return self._post_job(data, (_upload_name(payload), payload), progress)
        if hasattr(source, "read"):
            label = Path(getattr(source, "name", "") or "problem.txt").name
            return self._post_job(data, (label, source), progress)
        if is_problem_like(source):
            return self._post_job(data, ("problem.txt", to_bal_bytes(source)), progress)
        raise TypeError(
            "submit() takes a path, bytes, a binary file or a problem-like object "
            f"(cameras, points, camera_index, point_index, observations), not "
            f"{type(source).__name__}")

    def job(self, job_id: str) -> Job:
        """A handle on an existing job (no request is made)."""
        return Job(self, job_id)

    def jobs(self, limit: int = 20, offset: int = 0) -> dict[str, Any]:
        """One page of recent jobs, newest first: `{"jobs", "total", "limit", "offset"}`."""
        return self.request("GET", "/v1/jobs", params={"limit": limit, "offset": offset}).json()

    def health(self) -> dict[str, Any]:
        """`{"status": "ok", "redis", "workers"}`; raises `ServerUnavailable` when not."""
        return self.request("GET", "/v1/health").json()

    def info(self) -> dict[str, Any]:
        """Version, embedded mode, workers and queue lengths."""
        return self.request("GET", "/v1/info").json()

    def _post_job(self, data: dict[str, str], file: tuple[str, Any],
                  progress: UploadProgress | None = None) -> Job:
        name, content = file
        if progress is not None:
            content = _CountingReader(io.BytesIO(content) if isinstance(content, bytes)
                                      else content, progress)
        files = {"file": (name, content, "application/octet-stream")}
        body = self.request("POST", "/v1/jobs", data=data or None, files=files).json()
        return Job(self, str(body["id"]), submitted=body)

    def _unreachable(self, exc: httpx.TransportError) -> ServerUnavailable:
        what = "timed out" if isinstance(exc, httpx.TimeoutException) else "failed"
        return ServerUnavailable(
            f"the request to {self.base_url} {what}: {exc or type(exc).__name__}",
            title="Server Unreachable")


class _CountingReader:
    """A binary file that reports how many of its bytes were read (for a progress line);
    httpx learns its length from `fileno` or `seek`/`tell`, and rewinds it to send."""

    def __init__(self, handle: Any, progress: UploadProgress) -> None:
        self.handle, self.progress = handle, progress
        self.sent = 0
        try:
            self.total: int | None = os.fstat(handle.fileno()).st_size
        except (AttributeError, OSError, io.UnsupportedOperation):
            self.total = None

    def read(self, size: int = -1) -> bytes:
        chunk = self.handle.read(size)
        self.sent += len(chunk)
        self.progress(self.sent, self.total)
        return chunk

    def fileno(self) -> int:
        return self.handle.fileno()

    def tell(self) -> int:
        return self.handle.tell()

    def seek(self, offset: int, whence: int = 0) -> int:
        position = self.handle.seek(offset, whence)
        if whence == 0 and offset == 0:
            self.sent = 0
        if self.total is None and whence == 2:
            self.total = position
        return position


def _upload_name(payload: bytes) -> str:
    """A file name whose suffix matches the compression the bytes start with."""
    for magic, suffix in _MAGIC_SUFFIXES:
        if payload.startswith(magic):
            return "problem" + suffix
    return "problem.txt"


def json_default(value: Any) -> Any:
    """JSON for numpy scalars and paths given as option values."""
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, Path):
        return str(value)
    raise TypeError(f"option value {value!r} is not JSON serializable")
