"""The API's JSON for a job, built from the stored record (see docs/api.md). Its shape is
the wire contract's `client.wire.JobView`: the routes name it as their response model,
and its fields are the keys written here (a test holds the two equal)."""

from __future__ import annotations

import time
from typing import Any

from worker.store import parse_time
from worker.webhooks import webhook_view

from .encoding import json_safe


def links(job_id: str) -> dict[str, str]:
    base = f"/v1/jobs/{job_id}"
    return {"self": base, "events": f"{base}/events", "stream": f"{base}/stream",
            "result": f"{base}/result", "cancel": f"{base}/cancel",
            "restart": f"{base}/restart"}


def job_view(record: dict[str, Any], queue_position: int | None, *,
             full: bool = True) -> dict[str, Any]:
    """One job object (`queue_position` from `worker.queue`); `full=False` leaves out the
    progress and summary bodies (listings), whose list columns (`final_cost`,
    `iterations`, `duration_s`, `termination`) stay. The stored bodies pass through
    `json_safe`: whatever a record holds (a non-finite number, an unencodable string) is
    written as strict JSON."""
    summary = record.get("summary") or {}
    progress = record.get("progress") or {}
    result_kind = record.get("result_kind")
    iterations = summary.get("iterations", progress.get("iteration"))
    return {
        "id": record["id"],
        "name": record.get("name"),
        "status": record["status"],
        "created_at": record.get("created_at"),
        "started_at": record.get("started_at"),
        "finished_at": record.get("finished_at"),
        "duration_s": duration_s(record),
        "problem": json_safe(record.get("problem")),
        "options": json_safe(record.get("options")),
        "queue_position": queue_position,
        "iterations": iterations,
        "final_cost": json_safe(summary.get("final_cost")),
        "termination": summary.get("status"),
        "result_kind": result_kind,
        "partial": result_kind == "partial",
        "progress": json_safe(record.get("progress")) if full else None,
        "summary": json_safe(record.get("summary")) if full else None,
        "error": json_safe(record.get("error")),
        "attempts": record.get("attempts", 0),
        "restarted_from": record.get("restarted_from"),
        "webhook": webhook_view(record),
        "resumed_from_iteration": summary.get("resumed_from_iteration"),
        "links": links(record["id"]),
    }


def duration_s(record: dict[str, Any]) -> float | None:
    """Seconds from the start of the job's run to its end (to now while it runs); None
    before it started."""
    started = parse_time(record.get("started_at"))
    if started is None:
        return None
    finished = parse_time(record.get("finished_at"))
    end = finished if finished is not None else time.time()
    return round(max(end - started, 0.0), 3)
