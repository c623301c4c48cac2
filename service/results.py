"""A finished job's solution in the formats of `GET /v1/jobs/{id}/result`."""

from __future__ import annotations

from typing import Any, Literal

import numpy as np
from fastapi.responses import Response

from worker.store import JobStore

from .encoding import SafeJSONResponse, json_safe

ResultFormat = Literal["json", "bal", "ply", "npz"]


def result_response(store: JobStore, record: dict[str, Any], cameras: np.ndarray,
                    points: np.ndarray, fmt: ResultFormat) -> Response:
    job_id = record["id"]
    if fmt == "json":
        return SafeJSONResponse({"id": job_id, "cameras": cameras.tolist(),
                                 "points": points.tolist(),
                                 "summary": json_safe(record.get("summary"))})
    if fmt == "bal":
        return Response(_bal_text(store, job_id, cameras, points), media_type="text/plain",
                        headers=_attachment(job_id, "bal.txt"))
    if fmt == "ply":
        from solver.export import ply_bytes

        return Response(ply_bytes(points, cameras), media_type="application/x-ply",
                        headers=_attachment(job_id, "ply"))
    from solver.export import npz_bytes

    return Response(npz_bytes(cameras, points), media_type="application/x-npz",
                    headers=_attachment(job_id, "npz"))


def _bal_text(store: JobStore, job_id: str, cameras: np.ndarray, points: np.ndarray) -> bytes:
    """The input problem with the refined parameters, as BAL text."""
    from solver import read_bal
    from solver.bal import bal_bytes

    problem = read_bal(store.input_bytes(job_id))
    return bal_bytes(problem.with_solution(cameras, points))


def _attachment(job_id: str, ext: str) -> dict[str, str]:
    return {"Content-Disposition": f'attachment; filename="{job_id}.{ext}"'}
