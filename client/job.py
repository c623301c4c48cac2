"""`Job`: a handle on one submitted solve — status, events, stream, wait, result, cancel,
delete, restart."""

from __future__ import annotations

import io
import json
import time
from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from .models import RESULT_FORMATS, TERMINAL_STATUSES, Result, format_from_suffix
from .progress import ProgressLine
from .stream import follow

if TYPE_CHECKING:
    from .client import Client


class Job:
    """A job on the server, known by its id. Cheap: every method is one request."""

    def __init__(self, client: Client, job_id: str, submitted: dict[str, Any] | None = None):
        self.client = client
        self.id = job_id
        self.submitted = submitted or {}

    def __repr__(self) -> str:
        return f"Job({self.id!r})"

    @property
    def path(self) -> str:
        return f"/v1/jobs/{self.id}"

    def status(self) -> dict[str, Any]:
        """The job record of `GET /v1/jobs/{id}` (status, progress, summary, error, ...)."""
        return self.client.request("GET", self.path).json()

    def events(self, after: int = -1, wait: float = 0) -> list[dict[str, Any]]:
        """IterationReport records with iteration > `after`; with `wait` > 0 the server
        holds the request up to `wait` seconds (max 30) until one exists."""
        response = self.client.request(
            "GET", f"{self.path}/events", params={"after": after, "wait": wait},
            timeout=self.client.timeout + max(wait, 0))
        return list(response.json()["events"])

    def stream(self, after: int = -1, points_every: int = 0) -> Iterator[dict[str, Any]]:
        """Stream messages (iteration, points, summary, solution, end) over the websocket,
        each once, reconnecting with `?after=` when the connection drops."""
        return self._follow(after, points_every, deadline=None)

    def wait(self, progress: bool = True, timeout: float | None = None) -> dict[str, Any]:
        """Follow the stream to the end (showing a progress line on stderr if `progress`)
        and return the final job record. Raises `WaitTimeout` after `timeout` seconds."""
        deadline = None if timeout is None else time.monotonic() + timeout
        line = ProgressLine(self.id) if progress else None
        try:
            for message in self._follow(-1, 0, deadline):
                if line is not None:
                    line.update(message)
        finally:
            if line is not None:
                line.close()
        return self._final_status(deadline)

    def result(self, format: str = "npz") -> Result:
        """The solution as numpy arrays plus the summary record (via npz or json)."""
        if format == "json":
            return Result.from_json(self.client.request(
                "GET", f"{self.path}/result", params={"format": "json"}).json())
        if format != "npz":
            raise ValueError(f"result() reads npz or json, not {format!r}; use download()")
        data = self.client.request("GET", f"{self.path}/result", params={"format": "npz"})
        return Result.from_npz(self.id, data.content, self.status().get("summary"))

    def covariance(self) -> dict[str, Any]:
        """The covariance of the solution (the job was submitted with `covariance=True`):
        numpy arrays `cameras` (n, 9, 9) and `points` (m, 3, 3), the blocks of (J^T J)^-1,
        and `variance_factor` and `rank`. A job without one raises `NotFound`, whose
        message says why (not asked for, or the gauge is free)."""
        data = self.client.request("GET", f"{self.path}/result",
                                   params={"format": "covariance"}).content
        with np.load(io.BytesIO(data)) as npz:
            arrays = {key: npz[key] for key in npz.files}
        return {**arrays, "variance_factor": float(arrays["variance_factor"]),
                "rank": int(arrays["rank"])}

    def download(self, path: str | Path, format: str | None = None) -> Path:
        """Write the result to `path` in `format` (default: from the suffix); returns it."""
        target = Path(path)
        fmt = format or format_from_suffix(target)
        if fmt not in RESULT_FORMATS:
            raise ValueError(f"unknown result format {fmt!r}; expected one of "
                             f"{', '.join(RESULT_FORMATS)}")
        partial = target.with_name(target.name + ".part")
        try:
            with open(partial, "wb") as out:
                self.client.download(f"{self.path}/result", out, params={"format": fmt})
            partial.replace(target)
        finally:
            partial.unlink(missing_ok=True)
        return target

    def cancel(self) -> dict[str, Any]:
        """Cancel a queued job (`status` cancelled) or ask a running one to stop
        (`status` cancelling: it ends cancelled, its last accepted iterate kept as a
        partial result). A job that already finished is left alone: `Conflict`."""
        return self.client.request("POST", f"{self.path}/cancel").json()

    def delete(self) -> dict[str, Any]:
        """Remove the job and all its data (a running solve is stopped first); returns
        `{"id", "status": "deleted"}`. The job is gone afterwards (`NotFound`)."""
        self.client.request("DELETE", self.path)
        return {"id": self.id, "status": "deleted"}

    def restart(self, name: str | None = None, **options: Any) -> Job:
        """Run this finished job's input again as a new job: its options, with those given
        here (SolverOptions keys) replacing theirs; its name unless `name` is given.
        Returns the new, queued `Job` (`Conflict` while this one is still active)."""
        from .client import json_default

        params = {"name": name} if name else None
        body = json.dumps(options, default=json_default) if options else None
        view = self.client.request(
            "POST", f"{self.path}/restart", params=params, content=body,
            headers={"Content-Type": "application/json"} if body else None).json()
        return Job(self.client, str(view["id"]), submitted=view)

    def _follow(self, after: int, points_every: int,
                deadline: float | None) -> Iterator[dict[str, Any]]:
        client = self.client
        return follow(
            client.ws_connect, client.base_url, self.id, headers=client.auth_headers,
            after=after, points_every=points_every, deadline=deadline,
            open_timeout=client.timeout, max_reconnects=client.max_reconnects,
            reconnect_delay=client.reconnect_delay)

    def _final_status(self, deadline: float | None) -> dict[str, Any]:
        """The job record once the server reports it terminal: the stream's `end` can
        arrive a moment before the record is updated, so poll briefly (at most 5 s)."""
        limit = time.monotonic() + 5.0
        if deadline is not None:
            limit = min(limit, deadline)
        record = self.status()
        while record.get("status") not in TERMINAL_STATUSES and time.monotonic() < limit:
            time.sleep(0.05)
            record = self.status()
        return record
