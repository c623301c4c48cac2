"""`WS /v1/jobs/{id}/stream`: replay the job's iteration records after `after`, tail new
ones live (woken by the backend's event tail), optionally send the current points every K
iterations, then the summary and the solution in parts, then close normally.

Each stream takes one of its key's stream slots (close 4429 when none is free) until the
job ends or the client goes away; a listener notices the client leaving even while the job
sends nothing, so a slot is never held by a closed connection.

Every message is one of the wire contract's `client.wire.StreamMessage` models; the
worker's iteration and restart records pass through as the worker stored them (the
solver's IterationReport JSON, which `IterationMessage` mirrors)."""

from __future__ import annotations

import asyncio
import logging
import time
from collections.abc import Awaitable
from contextlib import suppress
from typing import Any

import numpy as np
from fastapi import APIRouter, WebSocket, WebSocketDisconnect
from pydantic import BaseModel

from client.wire import (
    EndMessage,
    ErrorMessage,
    JobStatus,
    PointsMessage,
    QueuedMessage,
    SolutionMessage,
    SummaryMessage,
    dump_message,
)
from worker.store import TERMINAL

from .auth import Caller, caller_of
from .backend import Backend
from .deps import is_job_id
from .encoding import dumps_safe
from .problems import Problem
from .quotas import stream_holder
from .tail import RECHECK_S

log = logging.getLogger(__name__)
router = APIRouter(tags=["jobs"])

SOLUTION_PART_POINTS = 50_000
CLOSE_NOT_FOUND = 4404
CLOSE_TOO_MANY_STREAMS = 4429
# A client with points_every > 0 keeps the job's `points_wanted` flag alive; the worker
# stores snapshots only while it is set.
POINTS_WANTED_TTL_S = 30
POINTS_WANTED_REFRESH_S = 10.0


@router.websocket("/v1/jobs/{job_id}/stream")
async def stream(websocket: WebSocket, job_id: str, after: int = -1,
                 points_every: int = 0) -> None:
    backend: Backend = websocket.app.state.backend
    caller = caller_of(websocket)
    await websocket.accept()
    if not is_job_id(job_id):
        await _not_found(websocket, job_id)
        return
    try:
        with backend.streams.hold(stream_holder(websocket, caller)):
            streamer = _Streamer(backend, websocket, job_id, after, points_every, caller)
            await _until_disconnect(websocket, streamer.run())
    except Problem as refused:
        await websocket.send_text(dumps_safe(dump_message(ErrorMessage(
            status=refused.status, detail=refused.detail, slug=refused.slug))))
        await websocket.close(code=CLOSE_TOO_MANY_STREAMS, reason=f"too many streams: "
                              f"{backend.streams.limit} streams open already")
    except WebSocketDisconnect:
        return
    except Exception:
        log.exception("stream of job %s failed", job_id)
        with suppress(Exception):
            await websocket.close(code=1011)


async def _until_disconnect(websocket: WebSocket, work: Awaitable[None]) -> None:
    """Run `work` until it ends or the client disconnects, whichever comes first."""
    task = asyncio.ensure_future(work)
    listener = asyncio.ensure_future(_disconnected(websocket))
    try:
        await asyncio.wait({task, listener}, return_when=asyncio.FIRST_COMPLETED)
    finally:
        for pending in (task, listener):
            pending.cancel()
        await asyncio.gather(task, listener, return_exceptions=True)
    if not task.cancelled():
        task.result()


async def _disconnected(websocket: WebSocket) -> None:
    """Return once the client has gone (what it sends is ignored)."""
    while (await websocket.receive())["type"] != "websocket.disconnect":
        pass


async def _not_found(websocket: WebSocket, job_id: str) -> None:
    # The close code (4404) says what the status would: the client maps it to JobNotFound.
    await websocket.send_text(dumps_safe(dump_message(ErrorMessage(
        detail=f"There is no job {job_id!r}."))))
    await websocket.close(code=CLOSE_NOT_FOUND)


class _Streamer:
    def __init__(self, backend: Backend, websocket: WebSocket, job_id: str, after: int,
                 points_every: int, caller: Caller) -> None:
        self.backend, self.ws, self.job_id = backend, websocket, job_id
        self.caller = caller
        self.last_iteration = after
        self.points_every = max(0, points_every)
        self.last_points = -(10**9)
        self.cursor = "0-0"
        self.wanted_at = -POINTS_WANTED_REFRESH_S
        self.position: int | None = None

    async def run(self) -> None:
        astore = self.backend.astore
        status, owner = await astore.status_and_owner(self.job_id)
        if status is None or not self.caller.can_see({"owner": owner}):
            await _not_found(self.ws, self.job_id)
            return
        await self._want_points()
        await self._replay()
        events_key = astore.events_key(self.job_id)
        while True:
            await self._want_points()
            status = await self._status()
            if status == "queued":
                await self._send_position()
            entries = await astore.read_events(self.job_id, self.cursor)
            for entry_id, event in entries:
                self.cursor = entry_id
                await self._send_event(event)
            if status in TERMINAL and not entries:
                await self._finish(status)
                return
            if not entries:
                await self.backend.tail.wait(events_key, self.cursor, RECHECK_S)

    async def _want_points(self) -> None:
        """Tell the worker (every few seconds) that this client wants the live points."""
        now = time.monotonic()
        if self.points_every and now - self.wanted_at >= POINTS_WANTED_REFRESH_S:
            self.wanted_at = now
            await self.backend.astore.want_points(self.job_id, POINTS_WANTED_TTL_S)

    async def _replay(self) -> None:
        """Everything so far from the latest attempt (after its restart marker, if any)."""
        events = await self.backend.astore.entries(self.job_id)
        start = max((i + 1 for i, (_, e) in enumerate(events) if e.get("type") == "restart"),
                    default=0)
        for _, event in events[start:]:
            await self._send_event(event)
        if events:
            self.cursor = events[-1][0]

    async def _send(self, message: BaseModel | dict[str, Any]) -> None:
        """One message (a wire model, or a stored record passed through) as strict JSON
        (no NaN/Infinity, which browsers' JSON.parse refuse)."""
        body = dump_message(message) if isinstance(message, BaseModel) else message
        await self.ws.send_text(dumps_safe(body))

    async def _status(self) -> str:
        return await self.backend.astore.status(self.job_id) or "failed"

    async def _send_position(self) -> None:
        """While the job waits: `{"type": "queued", "position": n}` when n changed (0 is
        the next job to run), checked at each wake-up (at most RECHECK_S apart)."""
        astore = self.backend.astore
        record = await astore.get_job(self.job_id)
        if record is None:
            return
        position = await astore.queue_position(record)
        if position is not None and position != self.position:
            self.position = position
            await self._send(QueuedMessage(position=position))

    async def _send_event(self, event: dict[str, Any]) -> None:
        if event.get("type") == "restart":
            self.last_iteration, self.last_points = -1, -(10**9)
            await self._send(event)
            return
        if event.get("type") != "iteration" or event["iteration"] <= self.last_iteration:
            return
        self.last_iteration = event["iteration"]
        await self._send(event)
        if self.points_every and event["iteration"] - self.last_points >= self.points_every:
            await self._send_points()

    async def _send_points(self) -> None:
        snapshot = await self.backend.astore.load_snapshot(self.job_id)
        if snapshot is None or snapshot[0] <= self.last_points:
            return
        iteration, points = snapshot
        self.last_points = iteration
        # Built unvalidated: the arrays are the worker's own float64 snapshot.
        await self._send(PointsMessage.model_construct(iteration=iteration,
                                                       points=points.tolist()))

    async def _finish(self, status: str) -> None:
        astore = self.backend.astore
        record = await astore.get_job(self.job_id) or {}
        if status == "succeeded" or record.get("result_kind"):
            # A cancelled solve's last accepted iterate comes as a succeeded one's does.
            summary = {**(record.get("summary") or {}), "type": "summary"}
            summary.setdefault("status", status)
            await self._send(SummaryMessage.model_validate(summary))
            solution = await astore.load_result(self.job_id)
            if solution is not None:
                for message in solution_parts(*solution):
                    await self._send(message)
            await self._send(EndMessage(status=JobStatus(status)))
        elif status == "failed":
            await self._send(EndMessage(status=JobStatus.FAILED,
                                        error=record.get("error") or "the job failed"))
        else:
            await self._send(EndMessage(status=JobStatus(status)))
        await self.ws.close(code=1000)


def solution_parts(cameras: np.ndarray, points: np.ndarray,
                   part_points: int = SOLUTION_PART_POINTS) -> list[dict[str, Any]]:
    """The `solution` messages (JSON objects of `SolutionMessage`): points in parts of at
    most `part_points`, cameras in part 0. Built unvalidated: the arrays are the stored
    float64 result."""
    parts = max(1, -(-len(points) // part_points))
    return [dump_message(SolutionMessage.model_construct(
        part=p, parts=parts, point_offset=p * part_points,
        points=points[p * part_points:(p + 1) * part_points].tolist(),
        cameras=cameras.tolist() if p == 0 else [])) for p in range(parts)]
