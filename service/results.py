"""A finished job's solution in the formats of `GET /v1/jobs/{id}/result`."""

from __future__ import annotations

import bz2
import gzip
from typing import Any, Literal

import numpy as np
from fastapi.responses import Response

from worker.store import JobStore

from .encoding import SafeJSONResponse, json_safe

ResultFormat = Literal["json", "bal", "bal.gz", "bal.bz2", "ply", "npz"]

# The BAL download compressed (`solver.read_bal` and `python -m solver solve` read both):
# (media type, file name extension, compressor).
COMPRESSED_BAL = {
    "bal.gz": ("application/gzip", "bal.txt.gz",
               lambda data: gzip.compress(data, compresslevel=6, mtime=0)),
    "bal.bz2": ("application/x-bzip2", "bal.txt.bz2",
                lambda data: bz2.compress(data, compresslevel=9)),
}


def result_response(store: JobStore, record: dict[str, Any], cameras: np.ndarray,
                    points: np.ndarray, fmt: ResultFormat) -> Response:
    """The solution as `fmt`: JSON inline, the other formats as a named attachment."""
    job_id = record["id"]
    if fmt == "json":
        return SafeJSONResponse({"id": job_id, "cameras": cameras.tolist(),
                                 "points": points.tolist(),
                                 "summary": json_safe(record.get("summary"))})
    if fmt == "bal":
        return Response(_bal_text(store, job_id, cameras, points), media_type="text/plain",
                        headers=_attachment(job_id, "bal.txt"))
    if fmt in COMPRESSED_BAL:
        media_type, ext, compress = COMPRESSED_BAL[fmt]
        return Response(compress(_bal_text(store, job_id, cameras, points)),
                        media_type=media_type, headers=_attachment(job_id, ext))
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
