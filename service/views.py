"""The API's JSON for a job, built from the stored record (see docs/api.md)."""

from __future__ import annotations

from typing import Any

from .encoding import json_safe


def links(job_id: str) -> dict[str, str]:
    base = f"/v1/jobs/{job_id}"
    return {"self": base, "events": f"{base}/events", "stream": f"{base}/stream",
            "result": f"{base}/result"}


def job_view(record: dict[str, Any], queue_position: int | None, *,
             full: bool = True) -> dict[str, Any]:
    """One job object (`queue_position` from `worker.queue`); `full=False` leaves out the
    progress and summary bodies (listings). The stored bodies pass through `json_safe`:
    whatever a record holds (a non-finite number, an unencodable string) is written as
    strict JSON."""
    return {
        "id": record["id"],
        "status": record["status"],
        "created_at": record.get("created_at"),
        "started_at": record.get("started_at"),
        "finished_at": record.get("finished_at"),
        "problem": json_safe(record.get("problem")),
        "options": json_safe(record.get("options")),
        "queue_position": queue_position,
        "progress": json_safe(record.get("progress")) if full else None,
        "summary": json_safe(record.get("summary")) if full else None,
        "error": json_safe(record.get("error")),
        "attempts": record.get("attempts", 0),
        "links": links(record["id"]),
    }
