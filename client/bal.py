"""BAL text from any problem-like object, without importing the server's solver.

A problem-like object has `cameras` (n×9), `points` (m×3), `camera_index` and
`point_index` (k), and `observations` (k×2), as `solver.BALProblem` does; where it also
has `observation_sigma` (k, pixels) or `observation_covariance` (k×2×2, pixels²) that is
not None, each observation line carries it (5 fields `camera point x y sigma`, or 7
`camera point x y sxx sxy syy`: Faisceau's extension of BAL). Numbers are written with
17 significant digits so the server reads back exactly the same doubles.
"""

from __future__ import annotations

import io
from typing import Any, BinaryIO

import numpy as np

_FIELDS = ("cameras", "points", "camera_index", "point_index", "observations")


def is_problem_like(obj: Any) -> bool:
    """True when `obj` has every attribute a BAL problem needs."""
    return all(hasattr(obj, name) for name in _FIELDS)


def write_bal(problem: Any, out: BinaryIO) -> None:
    """Write `problem` as BAL text (header, observations, cameras, points) to `out`."""
    cameras = np.asarray(problem.cameras, dtype=np.float64).reshape(-1, 9)
    points = np.asarray(problem.points, dtype=np.float64).reshape(-1, 3)
    cam = np.asarray(problem.camera_index).reshape(-1)
    pt = np.asarray(problem.point_index).reshape(-1)
    obs = np.asarray(problem.observations, dtype=np.float64).reshape(-1, 2)
    if not (len(cam) == len(pt) == len(obs)):
        raise ValueError(
            f"camera_index ({len(cam)}), point_index ({len(pt)}) and observations "
            f"({len(obs)}) must have the same length")
    extra = _uncertainty_columns(problem, len(obs))
    text = io.TextIOWrapper(out, encoding="ascii", newline="\n", write_through=True)
    try:
        text.write(f"{len(cameras)} {len(points)} {len(obs)}\n")
        rows = np.empty((len(obs), 4 + extra.shape[1]), dtype=object)
        rows[:, 0] = cam.astype(np.int64)
        rows[:, 1] = pt.astype(np.int64)
        rows[:, 2:4] = obs
        rows[:, 4:] = extra
        np.savetxt(text, rows, fmt=["%d", "%d"] + ["%.17g"] * (2 + extra.shape[1]))
        np.savetxt(text, cameras.reshape(-1, 1), fmt="%.17g")
        np.savetxt(text, points.reshape(-1, 1), fmt="%.17g")
    finally:
        text.detach()


def _uncertainty_columns(problem: Any, nobs: int) -> np.ndarray:
    """The extra fields of each observation line (nobs × 0, 1 or 3): sigma, or the
    covariance's sxx sxy syy."""
    sigma = getattr(problem, "observation_sigma", None)
    covariance = getattr(problem, "observation_covariance", None)
    if sigma is not None and covariance is not None:
        raise ValueError("a problem has observation_sigma or observation_covariance, not both")
    if sigma is not None:
        return np.asarray(sigma, dtype=np.float64).reshape(nobs, 1)
    if covariance is not None:
        cov = np.asarray(covariance, dtype=np.float64).reshape(nobs, 2, 2)
        return np.stack([cov[:, 0, 0], cov[:, 0, 1], cov[:, 1, 1]], axis=1)
    return np.empty((nobs, 0))


def to_bal_bytes(problem: Any) -> bytes:
    """The BAL text of `problem` as bytes."""
    buffer = io.BytesIO()
    write_bal(problem, buffer)
    return buffer.getvalue()
