"""Parameters held constant: `fixed_cameras`, `fixed_points` and the `refine_*` options.

A fixed parameter keeps its column of the Jacobian at zero (`FixedParameters.apply`, run on
every linearization the LM driver sees). Its gradient entry and every product with its
column are then exactly zero, its LM diagonal is `min_lm_diagonal` (positive), and each
step solver's step for it comes out exactly zero: the reduced camera system has a zero row
and column there but for the diagonal, which Cholesky, CG and LSMR all carry through
exactly. The parameter therefore never moves, bit for bit; the solution also copies the
input values back (`restore`), so that a float32 solve, which works on rounded copies,
returns them unrounded.

BAL cameras are [angle-axis (3), translation (3), f, k1, k2]: `refine_focal_length=False`
fixes index 6 of every camera, `refine_extra_params=False` indices 7 and 8.
`refine_principal_point` applies to camera models with a principal point; the BAL camera
has none, so it changes nothing there.

Indices are the problem's own (the file's numbering of points); `for_solver` maps them to
the renumbering `solver.ordering` applies inside `solve`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .errors import SolverError
from .jacobian import CAMERA_SIZE, POINT_SIZE, BAJacobian
from .options import SolverOptions

FOCAL_LENGTH = (6,)
EXTRA_PARAMS = (7, 8)


def check_indices(options: SolverOptions, num_cameras: int, num_points: int) -> None:
    """A SolverError naming the option when an index is not one of the problem's."""
    for name, values, count, what in (("fixed_cameras", options.fixed_cameras, num_cameras,
                                       "cameras"),
                                      ("fixed_points", options.fixed_points, num_points,
                                       "points")):
        bad = [i for i in values if i >= count]
        if bad:
            raise SolverError(
                f"{name}: index {bad[0]} is out of range: the problem has {count} {what} "
                f"(indices 0 to {count - 1})" if count else
                f"{name}: index {bad[0]} is out of range: the problem has no {what}")


@dataclass(frozen=True)
class FixedParameters:
    """Which parameters are held constant, in one problem's numbering.

    `cameras`: bool (n,) of wholly fixed cameras; `columns`: camera parameter indices fixed
    in every camera (from the refine_* options); `points`: bool (m,) of fixed points.
    """

    cameras: np.ndarray
    columns: tuple[int, ...]
    points: np.ndarray

    @classmethod
    def from_options(cls, options: SolverOptions, num_cameras: int,
                     num_points: int) -> FixedParameters | None:
        """The fixed parameters `options` name (indices checked), or None if there are none."""
        columns = tuple(sorted(
            (() if options.refine_focal_length else FOCAL_LENGTH)
            + (() if options.refine_extra_params else EXTRA_PARAMS)))
        if not (options.fixed_cameras or options.fixed_points or columns):
            return None
        check_indices(options, num_cameras, num_points)
        cameras = np.zeros(num_cameras, dtype=bool)
        cameras[list(options.fixed_cameras)] = True
        points = np.zeros(num_points, dtype=bool)
        points[list(options.fixed_points)] = True
        return cls(cameras, columns, points)

    def renumbered(self, point_order: np.ndarray | None) -> FixedParameters:
        """The same parameters after a point renumbering (`PointOrder.points`: the file's
        index of each new point)."""
        if point_order is None:
            return self
        return FixedParameters(self.cameras, self.columns, self.points[point_order])

    @property
    def camera_mask(self) -> np.ndarray:
        """bool (n, 9): which camera parameters are fixed."""
        mask = np.repeat(self.cameras[:, None], CAMERA_SIZE, axis=1)
        mask[:, list(self.columns)] = True
        return mask

    @property
    def parameter_mask(self) -> np.ndarray:
        """bool over the parameter vector (cameras, then points): True where fixed."""
        return np.concatenate([self.camera_mask.ravel(),
                               np.repeat(self.points, POINT_SIZE)])

    @property
    def num_fixed(self) -> int:
        """How many scalar parameters are fixed."""
        return int(self.camera_mask.sum()) + POINT_SIZE * int(self.points.sum())

    def observations(self, camera_index: np.ndarray, point_index: np.ndarray
                     ) -> ObservationMask:
        """The per-observation form `apply` uses, for one problem's observations."""
        return ObservationMask(np.flatnonzero(self.cameras[camera_index]), self.columns,
                               np.flatnonzero(self.points[point_index]))

    def restore(self, cameras: np.ndarray, points: np.ndarray, original_cameras: np.ndarray,
                original_points: np.ndarray) -> None:
        """Write the original values of the fixed parameters into cameras and points."""
        mask = self.camera_mask
        cameras[mask] = np.asarray(original_cameras)[mask]
        points[self.points] = np.asarray(original_points)[self.points]


@dataclass(frozen=True)
class ObservationMask:
    """Fixed parameters as the Jacobian blocks see them: observations of fixed cameras,
    camera columns fixed everywhere, observations of fixed points."""

    camera_observations: np.ndarray
    columns: tuple[int, ...]
    point_observations: np.ndarray

    def apply(self, jacobian: BAJacobian) -> None:
        """Zero the Jacobian columns of the fixed parameters, in place."""
        jc, jp = jacobian.camera_blocks, jacobian.point_blocks
        if len(self.camera_observations):
            jc[self.camera_observations] = 0
        if self.columns:
            jc[:, :, list(self.columns)] = 0
        if len(self.point_observations):
            jp[self.point_observations] = 0
