"""Solution export formats shared by the CLI and the service: PLY point clouds, NPZ, and
COLMAP models as a .zip."""

from __future__ import annotations

import io
from typing import TYPE_CHECKING

import numpy as np
from scipy.spatial.transform import Rotation

if TYPE_CHECKING:
    from .bal import BALProblem
    from .colmap_convert import ColmapMapping


def camera_centers(cameras: np.ndarray) -> np.ndarray:
    """World positions of BAL cameras: c = -R(w)^T t."""
    rotations = Rotation.from_rotvec(np.asarray(cameras[:, :3], dtype=np.float64))
    return -rotations.inv().apply(np.asarray(cameras[:, 3:6], dtype=np.float64))


def ply_bytes(points: np.ndarray, cameras: np.ndarray | None = None) -> bytes:
    """ASCII PLY: points in grey, camera centres in red (one vertex element, coloured)."""
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    rows = [np.hstack([pts, np.full((len(pts), 3), 200.0)])]
    if cameras is not None and len(cameras):
        centers = camera_centers(np.asarray(cameras).reshape(-1, 9))
        rows.append(np.hstack([centers, np.tile([255.0, 0.0, 0.0], (len(centers), 1))]))
    data = np.vstack(rows)
    header = (
        "ply\nformat ascii 1.0\ncomment faisceau solution: points grey, cameras red\n"
        f"element vertex {len(data)}\nproperty double x\nproperty double y\nproperty double z\n"
        "property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n"
    )
    out = io.StringIO()
    out.write(header)
    np.savetxt(out, data, fmt=["%.17g", "%.17g", "%.17g", "%d", "%d", "%d"])
    return out.getvalue().encode()


def npz_bytes(cameras: np.ndarray, points: np.ndarray) -> bytes:
    """NPZ archive with arrays `cameras` (n x 9) and `points` (m x 3)."""
    buffer = io.BytesIO()
    np.savez_compressed(buffer, cameras=np.asarray(cameras), points=np.asarray(points))
    return buffer.getvalue()


def colmap_zip_bytes(problem: BALProblem, cameras: np.ndarray, points: np.ndarray,
                     fmt: str = "colmap-text", mapping: ColmapMapping | None = None) -> bytes:
    """A .zip holding the solution as a COLMAP model (`fmt` colmap-text or colmap-bin):
    written back into the model it came from when there is a `mapping`, else a new model
    of the BAL problem (docs/colmap.md)."""
    from .colmap import solution_model, write_model_zip

    if fmt not in ("colmap-text", "colmap-bin"):
        raise ValueError(f"unknown COLMAP format {fmt!r}: colmap-text or colmap-bin")
    model_format = "text" if fmt == "colmap-text" else "binary"
    return write_model_zip(solution_model(problem, cameras, points, mapping, model_format))
