"""A finished job's solution in the formats of `GET /v1/jobs/{id}/result`: JSON, BAL
(plain or compressed), PLY, NPZ, a COLMAP model as a .zip (text or binary, written back
into the uploaded model, or made from a BAL upload), and the covariance npz."""

from __future__ import annotations

import bz2
import gzip
import io
from typing import Any, Literal

import numpy as np
from fastapi.responses import Response

from worker.job_io import load_covariance, read_job_problem
from worker.settings import get_settings
from worker.store import JobStore

from .encoding import SafeJSONResponse, json_safe
from .problems import Problem

ResultFormat = Literal["json", "bal", "bal.gz", "bal.bz2", "ply", "npz", "colmap-text",
                       "colmap-bin", "covariance"]
COLMAP_FORMATS = ("colmap-text", "colmap-bin")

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
                                 "summary": json_safe(record.get("summary")),
                                 **_covariance_std(store, record)})
    if fmt == "covariance":
        return Response(_covariance_npz(store, record), media_type="application/octet-stream",
                        headers=_attachment(job_id, "npz", "-covariance"))
    if fmt in COLMAP_FORMATS:
        from solver.export import colmap_zip_bytes

        problem, mapping = _input_problem(store, job_id, mapping=True)
        return Response(colmap_zip_bytes(problem, cameras, points, fmt, mapping),
                        media_type="application/zip", headers=_attachment(job_id, "zip", f"-{fmt}"))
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
    """The input problem (a COLMAP upload through its change of frame) with the refined
    parameters, as BAL text."""
    from solver.bal import bal_bytes

    problem = _input_problem(store, job_id)[0]
    return bal_bytes(problem.with_solution(cameras, points))


def _input_problem(store: JobStore, job_id: str, *, mapping: bool = False
                   ) -> tuple[Any, Any]:
    """The job's input problem as stored parsed and, asked for and for a COLMAP upload,
    its mapping back to the model (read from the uploaded model)."""
    return read_job_problem(store, job_id, get_settings().max_decompressed_bytes,
                            mapping=mapping)


def _covariance_npz(store: JobStore, record: dict[str, Any]) -> bytes:
    """The stored covariance npz; 404 saying why there is none."""
    npz = load_covariance(store, record["id"])
    if npz is not None:
        return npz
    job_id = record["id"]
    why = (record.get("summary") or {}).get("covariance_error")
    if why:
        detail = f"Job {job_id} has no covariance. {why}"
    elif not (record.get("options") or {}).get("covariance"):
        detail = (f"Job {job_id} has no covariance: it was not asked for (submit with the "
                  "option covariance: true).")
    else:
        detail = f"Job {job_id} has no covariance: it was not computed."
    raise Problem(404, detail, slug="no-covariance", title="No covariance")


def _covariance_std(store: JobStore, record: dict[str, Any]) -> dict[str, Any]:
    """For a job with a covariance: the standard deviation of every camera parameter
    (n, 9) and point coordinate (m, 3), and the variance factor they are not scaled by."""
    npz = load_covariance(store, record["id"])
    if npz is None:
        return {}
    with np.load(io.BytesIO(npz)) as arrays:
        cameras, points = arrays["cameras"], arrays["points"]
        factor = float(arrays["variance_factor"])
    std = [np.sqrt(np.maximum(np.diagonal(blocks, axis1=1, axis2=2), 0.0)).tolist()
           for blocks in (cameras, points)]
    return {"camera_std": std[0], "point_std": std[1], "variance_factor": json_safe(factor)}


def _attachment(job_id: str, ext: str, tag: str = "") -> dict[str, str]:
    return {"Content-Disposition": f'attachment; filename="{job_id}{tag}.{ext}"'}
