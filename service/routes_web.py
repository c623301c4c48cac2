"""The web page: `/` (and `/jobs/{id}` deep links), its assets under `/static/`, and
`GET /v1/jobs/{id}/scene`, the decimated points, camera centres and per-point reprojection
errors its 3D view draws before (the uploaded problem) and after (the solution) a solve."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
from fastapi import APIRouter, FastAPI, Query
from fastapi.responses import FileResponse, JSONResponse
from fastapi.staticfiles import StaticFiles

from .auth import Caller, CallerDep
from .backend import Backend
from .deps import BackendDep, require_job
from .problems import Problem

STATIC = Path(__file__).resolve().parent / "static"
MAX_SCENE_POINTS = 200_000

router = APIRouter()


@router.get("/", include_in_schema=False)
def index() -> FileResponse:
    return FileResponse(STATIC / "index.html", headers={"Cache-Control": "no-cache"})


@router.get("/jobs/{job_id}", include_in_schema=False)
def job_page(job_id: str) -> FileResponse:
    """The same page; its script routes `/jobs/{id}` to the job view."""
    return index()


@router.get("/v1/jobs/{job_id}/scene", tags=["jobs"],
            summary="Points and camera centres for a 3D view, before or after the solve")
def scene(job_id: str, backend: BackendDep, caller: CallerDep,
          source: Literal["initial", "result"] = "initial",
          max_points: Annotated[int, Query(ge=1, le=1_000_000)] = MAX_SCENE_POINTS,
          ) -> JSONResponse:
    """`initial`: the uploaded problem; `result`: the solution of a succeeded job, or the
    partial one of a cancelled solve. Points
    are decimated to every `stride`-th one so at most `max_points` are sent."""
    return JSONResponse(job_scene(backend, job_id, caller, source, max_points))


def job_scene(backend: Backend, job_id: str, caller: Caller, source: str,
              max_points: int) -> dict[str, Any]:
    """The scene of job `job_id`'s input problem (`initial`) or of its solution
    (`result`), from the input's parsed form; 409 when there is none to show."""
    from solver import BALFormatError
    from solver.colmap import ColmapFormatError
    from worker.job_io import read_job_problem

    store = backend.store
    record = require_job(store, job_id, caller)
    try:
        problem = read_job_problem(store, job_id, backend.settings.max_decompressed_bytes,
                                   mapping=False)[0]
    except (BALFormatError, ColmapFormatError) as exc:
        what = "COLMAP model" if isinstance(exc, ColmapFormatError) else "BAL file"
        raise Problem(409, f"Job {job_id}'s input cannot be shown: invalid {what}: {exc}",
                      slug="no-scene", title="No scene") from None
    if source == "result":
        solution = store.load_result(job_id) if record.get("result_kind") else None
        if solution is None:
            raise Problem(409, f"Job {job_id} has no solution to show (it is "
                          f"{record['status']}).", slug="no-result", title="No result",
                          job_status=record["status"])
        problem = problem.with_solution(*solution)
    return {"id": job_id, "source": source,
            **scene_view(problem.cameras, problem.points, problem.camera_index,
                         problem.point_index, problem.observations, max_points)}


def scene_view(cameras: np.ndarray, points: np.ndarray, camera_index: np.ndarray,
               point_index: np.ndarray, observations: np.ndarray,
               max_points: int) -> dict[str, Any]:
    """The JSON body of a scene: every `stride`-th point with its RMS reprojection error in
    pixels (over its observations), the camera centres -Rᵀt, and the mean camera up
    direction (world "height" axis for colouring)."""
    from solver.camera import residuals, rotation_matrices

    r = residuals(cameras, points, camera_index, point_index, observations)
    squared = np.bincount(point_index, np.einsum("ij,ij->i", r, r), minlength=len(points))
    counts = np.bincount(point_index, minlength=len(points))
    errors = np.sqrt(squared / np.maximum(counts, 1))
    rotations = rotation_matrices(cameras[:, :3])
    centres = -np.einsum("nji,nj->ni", rotations, cameras[:, 3:6])
    up = rotations[:, 1, :].sum(axis=0)
    up = up / (np.linalg.norm(up) or 1.0)
    stride = max(1, -(-len(points) // max_points))
    return {"num_points": len(points), "stride": stride,
            "points": points[::stride].tolist(), "errors_px": errors[::stride].tolist(),
            "cameras": centres.tolist(), "up": up.tolist()}


def install(app: FastAPI) -> None:
    """Serve the page and its assets from `app`."""
    app.include_router(router)
    app.mount("/static", StaticFiles(directory=STATIC), name="static")
