"""The client's view of results: result formats and `Result`. Job statuses and the other
shapes of the API's JSON are the wire contract's (`client.wire`), re-exported here."""

from __future__ import annotations

import io
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np

from .wire import TERMINAL_STATUSES, JobStatus, ResultKind

__all__ = ["PARTIAL_TERMINATIONS", "RESULT_FORMATS", "TERMINAL_STATUSES", "JobStatus",
           "Result", "ResultFormat", "ResultKind", "format_from_suffix"]

# Solver terminations whose solution is the last accepted iterate of an interrupted solve.
PARTIAL_TERMINATIONS = frozenset({"cancelled", "max_wall_time"})

ResultFormat = Literal["json", "bal", "ply", "npz", "colmap-text", "colmap-bin", "covariance"]
RESULT_FORMATS: tuple[str, ...] = ("json", "bal", "ply", "npz", "colmap-text", "colmap-bin",
                                   "covariance")
# A .zip is a COLMAP model; `colmap-bin` and the covariance's npz are asked for by name.
_SUFFIX_FORMATS = {".json": "json", ".bal": "bal", ".txt": "bal", ".ply": "ply", ".npz": "npz",
                   ".zip": "colmap-text"}


def format_from_suffix(path: str | Path) -> str:
    """The result format implied by a file name (`out.ply` -> `ply`); ValueError if none."""
    suffix = Path(path).suffix.lower()
    try:
        return _SUFFIX_FORMATS[suffix]
    except KeyError:
        known = ", ".join(sorted(_SUFFIX_FORMATS))
        raise ValueError(
            f"cannot tell the result format from {str(path)!r}: use one of {known}") from None


@dataclass
class Result:
    """The solution of a finished job: cameras (n×9), points (m×3) and the summary record.
    For a cancelled or time-limited solve it is the last accepted iterate (`partial`)."""

    id: str
    cameras: np.ndarray
    points: np.ndarray
    summary: dict[str, Any] | None = field(default=None)

    @property
    def partial(self) -> bool:
        """Whether the solve was stopped early (cancelled, or out of wall time)."""
        return (self.summary or {}).get("status") in PARTIAL_TERMINATIONS

    @classmethod
    def from_json(cls, body: dict[str, Any]) -> Result:
        """From `GET /v1/jobs/{id}/result?format=json`."""
        return cls(
            id=str(body["id"]),
            cameras=np.asarray(body["cameras"], dtype=np.float64).reshape(-1, 9),
            points=np.asarray(body["points"], dtype=np.float64).reshape(-1, 3),
            summary=body.get("summary"),
        )

    @classmethod
    def from_npz(cls, job_id: str, data: bytes, summary: dict[str, Any] | None) -> Result:
        """From `GET /v1/jobs/{id}/result?format=npz` plus the job's summary record."""
        with np.load(io.BytesIO(data), allow_pickle=False) as archive:
            cameras = np.asarray(archive["cameras"], dtype=np.float64).reshape(-1, 9)
            points = np.asarray(archive["points"], dtype=np.float64).reshape(-1, 3)
        return cls(id=job_id, cameras=cameras, points=points, summary=summary)
