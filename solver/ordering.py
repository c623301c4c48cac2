"""Renumbering a problem's points for memory locality, and mapping results back.

A BA step's sums run both ways over the observations: per point (the elimination, the
point half of S x) and per camera (J^T r, the camera half of S x). Whatever the order, one
of the two reads its observations' rows scattered. When the points are numbered in the
order of the cameras that see them, each camera's observations cover a short, sliding
range of points and each point's observations sit at nearby positions in its cameras'
ranges, so the scattered reads stay in cache. BAL files and generators need not number
points that way (the synthetic series draws them at random), and at 3.6·10⁶ observations
the difference is 1.5x on S x (docs/architecture.md). The solver therefore works on a
renumbered copy: points sorted by the lowest camera that sees them (ties keep the file's
order), observations point-major, each point's kept in the file's order. Cameras keep
their numbers: in sequences, and in the synthetic ring, neighbouring cameras share points.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .bal import BALProblem


@dataclass(frozen=True)
class PointOrder:
    """points: the file's index of each internal point; observations: the file's index of
    each internal observation. None for an order that leaves everything in place."""

    points: np.ndarray
    observations: np.ndarray

    def apply(self, problem: BALProblem) -> BALProblem:
        """The renumbered copy of `problem` the solver works on (`np.take`: at 3.6e6
        observations 3x faster than fancy indexing on the 2-column observations)."""
        inverse = np.empty_like(self.points)
        inverse[self.points] = np.arange(len(self.points))
        obs = self.observations
        sigma = problem.observation_sigma
        covariance = problem.observation_covariance
        return BALProblem(problem.cameras, np.take(problem.points, self.points, axis=0),
                          np.take(problem.camera_index, obs),
                          np.take(inverse, np.take(problem.point_index, obs)),
                          np.take(problem.observations, obs, axis=0),
                          None if sigma is None else np.take(sigma, obs),
                          None if covariance is None else np.take(covariance, obs, axis=0))

    def points_to_file(self, points: np.ndarray) -> np.ndarray:
        """Internal points (m x 3) in the file's numbering."""
        out = np.empty_like(points)
        out[self.points] = points
        return out

    def points_from_file(self, points: np.ndarray) -> np.ndarray:
        """Points in the file's numbering (m x 3) in the internal one."""
        return np.asarray(points).reshape(-1, 3)[self.points]


def locality_order(problem: BALProblem) -> PointOrder | None:
    """The renumbering described above, or None where the file's order is already it."""
    m = problem.num_points
    point_index, camera_index = problem.point_index, problem.camera_index
    by_point = None
    if np.any(point_index[1:] < point_index[:-1]):
        by_point = np.argsort(point_index, kind="stable")
        point_index, camera_index = point_index[by_point], camera_index[by_point]
    counts = np.bincount(point_index, minlength=m)
    first = np.full(m, np.iinfo(np.int64).max, np.int64)
    seen = counts > 0
    starts = np.r_[0, np.cumsum(counts)[:-1]]
    if len(camera_index):
        first[seen] = np.minimum.reduceat(camera_index, starts[seen])
    points = np.argsort(first, kind="stable")
    # Observations: the points' runs of the point-sorted order, in the new point order.
    lengths = counts[points]
    new_starts = np.cumsum(lengths) - lengths
    observations = (np.repeat(starts[points] - new_starts, lengths)
                    + np.arange(len(point_index)))
    if by_point is not None:
        observations = by_point[observations]
    identity = np.arange(len(observations))
    if np.array_equal(points, np.arange(m)) and np.array_equal(observations, identity):
        return None
    return PointOrder(points, observations)
