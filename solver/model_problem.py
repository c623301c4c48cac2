"""Bundle adjustment with camera models whose intrinsics are shared by images.

`ModelProblem` holds COLMAP's structure: cameras (a model from `solver.camera_models` and
its parameters), images (a world-to-camera pose, angle-axis w and translation t, and the
index of their camera), points, and observations (image index, point index, pixels). An
observation's residual is ``project(camera, R(w) X + t) - observed`` in pixels, COLMAP's
convention: the camera looks down +z, ``(x, y) = P[:2] / P[2]``.

The parameter vector is [poses (6 per image) | intrinsics (k per camera) | points (3
each)]. `solve_model` runs it through the one LM driver (`solver.lm.minimize`) with
`ModelSchurSolver` (`solver.linear.model_schur`), which eliminates the points and factors
the reduced system over poses and shared intrinsics.

Fixed parameters, by zeroing their Jacobian columns as `solver.fixed` does for BAL:
`options.fixed_cameras` are image indices and hold the image's pose; the intrinsics of a
camera are held too when every image of that camera is in fixed_cameras (so a problem with
one camera per image, such as a BAL problem, means what it means for BAL), or when the
camera's index is in `fixed_intrinsics`; `fixed_points` are point indices;
`refine_focal_length`, `refine_principal_point` and `refine_extra_params` hold those
parameters of every camera. Fixed values come back bit for bit.

BAL's camera (angle-axis, translation, f, k1, k2 with ``p = -Q[:2] / Q[2]``, no principal
point) is the case of one RADIAL camera per image with cx = cy = 0, after the change of
frame D = diag(1, -1, -1): ``R' = D R``, ``t' = D t`` and the observed y negated
(`ModelProblem.from_bal`); the residuals are BAL's with the sign of y flipped, so the costs
are equal.

Only the numpy path runs these models: `cpu_kernels="compiled"` or an OpenCL device is a
SolverError (`auto` runs numpy), and so is a precision other than float64.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.sparse as sp
from pydantic import Field

from .backends.compiled import use_compiled
from .camera import camera_table
from .camera_models import CameraModel, camera_model, project, project_jacobian
from .errors import SolverError
from .linear.base import StepSolverOptions
from .lm import minimize
from .loss import correct, make_loss
from .options import SolverOptions
from .parallel import balanced_ranges, resolve_threads, run_parts
from .report import CONVERGED_STATUSES, IterationReport, SolveSummary

IterationCallback = Callable[[IterationReport], bool | None]
POSE_SIZE = 6
_FLIP = np.array([1.0, -1.0, -1.0])


def _quaternion_times(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Hamilton products p q of quaternion rows (w, x, y, z)."""
    pw, px, py, pz = p.T
    qw, qx, qy, qz = q.T
    return np.column_stack([pw * qw - px * qx - py * qy - pz * qz,
                            pw * qx + px * qw + py * qz - pz * qy,
                            pw * qy - px * qz + py * qw + pz * qx,
                            pw * qz + px * qy - py * qx + pz * qw])


def _flip_rotations(w: np.ndarray) -> np.ndarray:
    """Angle-axis of D R(w), D = diag(1, -1, -1) (its own inverse)."""
    from .colmap_convert import angle_axis_to_quaternion, quaternion_to_angle_axis

    q = angle_axis_to_quaternion(w)
    d = np.broadcast_to(np.array([0.0, 1.0, 0.0, 0.0]), q.shape)
    return quaternion_to_angle_axis(_quaternion_times(d, q))


@dataclass(eq=False)
class ModelProblem:
    """Images with poses, cameras with shared intrinsics, points and observations.

    cameras: list of (model name, parameters) in `solver.camera_models` order;
    poses: n x 6 (angle-axis, translation; world to camera); image_camera: (n,) camera of
    each image; points: m x 3; image_index, point_index: per observation; observations:
    nobs x 2 pixels; observation_sigma: optional per-observation standard deviation.
    """

    cameras: list[tuple[str, np.ndarray]]
    poses: np.ndarray
    image_camera: np.ndarray
    points: np.ndarray
    image_index: np.ndarray
    point_index: np.ndarray
    observations: np.ndarray
    observation_sigma: np.ndarray | None = None

    def __post_init__(self) -> None:
        self.cameras = [(camera_model(name).name, camera_model(name).check(params))
                        for name, params in self.cameras]
        self.poses = np.asarray(self.poses, dtype=np.float64).reshape(-1, POSE_SIZE)
        self.image_camera = np.asarray(self.image_camera, dtype=np.int64).ravel()
        self.points = np.asarray(self.points, dtype=np.float64).reshape(-1, 3)
        self.image_index = np.asarray(self.image_index, dtype=np.int64).ravel()
        self.point_index = np.asarray(self.point_index, dtype=np.int64).ravel()
        self.observations = np.asarray(self.observations, dtype=np.float64).reshape(-1, 2)
        nobs = len(self.observations)
        if self.observation_sigma is not None:
            self.observation_sigma = np.asarray(self.observation_sigma, np.float64).ravel()
        for name, array, size, length in (
                ("image_camera", self.image_camera, len(self.cameras), len(self.poses)),
                ("image_index", self.image_index, len(self.poses), nobs),
                ("point_index", self.point_index, len(self.points), nobs)):
            if len(array) != length:
                raise ValueError(f"ModelProblem.{name} has {len(array)} entries, "
                                 f"expected {length}")
            if length and (array.min() < 0 or array.max() >= size):
                raise ValueError(f"ModelProblem.{name} holds an index outside 0..{size - 1}")
        if self.observation_sigma is not None and self.observation_sigma.shape != (nobs,):
            raise ValueError(f"ModelProblem.observation_sigma has shape "
                             f"{self.observation_sigma.shape}, expected ({nobs},)")

    @property
    def num_images(self) -> int:
        return len(self.poses)

    @property
    def num_cameras(self) -> int:
        return len(self.cameras)

    @property
    def num_points(self) -> int:
        return len(self.points)

    @property
    def num_observations(self) -> int:
        return len(self.observations)

    @property
    def intrinsics_offsets(self) -> np.ndarray:
        """Where each camera's intrinsics start among the intrinsics (length n_cameras + 1)."""
        sizes = [camera_model(name).num_params for name, _ in self.cameras]
        return np.concatenate([[0], np.cumsum(sizes, dtype=np.int64)]).astype(np.int64)

    @property
    def num_camera_parameters(self) -> int:
        """Poses and intrinsics: the camera side of the reduced system."""
        return POSE_SIZE * self.num_images + int(self.intrinsics_offsets[-1])

    @property
    def num_parameters(self) -> int:
        return self.num_camera_parameters + 3 * self.num_points

    def x0(self) -> np.ndarray:
        """The parameter vector [poses | intrinsics | points]."""
        return np.concatenate([self.poses.ravel()]
                              + [p for _, p in self.cameras] + [self.points.ravel()])

    def unpack(self, x: np.ndarray) -> tuple[np.ndarray, list[np.ndarray], np.ndarray]:
        """(poses n x 6, intrinsics per camera, points m x 3) of a parameter vector."""
        x = np.asarray(x, dtype=np.float64)
        n6, nc = POSE_SIZE * self.num_images, self.num_camera_parameters
        off = self.intrinsics_offsets + n6
        return (x[:n6].reshape(-1, POSE_SIZE).copy(),
                [x[off[c]:off[c + 1]].copy() for c in range(self.num_cameras)],
                x[nc:].reshape(-1, 3).copy())

    def with_solution(self, x: np.ndarray) -> ModelProblem:
        """The same observations with the parameters of x."""
        poses, intrinsics, points = self.unpack(x)
        return ModelProblem([(name, p) for (name, _), p in zip(self.cameras, intrinsics,
                                                                strict=True)],
                            poses, self.image_camera, points, self.image_index,
                            self.point_index, self.observations, self.observation_sigma)

    @classmethod
    def from_bal(cls, problem: Any) -> ModelProblem:
        """A BAL problem as one RADIAL camera (f, 0, 0, k1, k2) per image, in COLMAP's
        frame (R' = D R, t' = D t, observed y negated, D = diag(1, -1, -1))."""
        cams = np.asarray(problem.cameras, dtype=np.float64)
        poses = np.column_stack([_flip_rotations(cams[:, :3]), cams[:, 3:6] * _FLIP])
        cameras = [("RADIAL", np.array([c[6], 0.0, 0.0, c[7], c[8]])) for c in cams]
        obs = np.asarray(problem.observations, dtype=np.float64) * np.array([1.0, -1.0])
        return cls(cameras, poses, np.arange(len(cams)), problem.points, problem.camera_index,
                   problem.point_index, obs, getattr(problem, "observation_sigma", None))

    def behind_camera(self) -> np.ndarray:
        """Per observation, whether its point lies behind its image (depth <= 0), where
        COLMAP zeroes the residual and Faisceau does not."""
        if not self.num_observations:
            return np.zeros(0, dtype=bool)
        w = self.poses[:, :3]
        cams = np.zeros((self.num_images, 9))
        cams[:, :3] = w
        rows = camera_table(cams, np.dtype(np.float64), False)[:, 6:9]  # R's third row
        depth = (np.einsum("kj,kj->k", rows[self.image_index], self.points[self.point_index])
                 + self.poses[self.image_index, 5])
        return depth <= 0

    def bal_poses(self) -> np.ndarray:
        """The images' poses in BAL's frame (n x 6: R' = D R, t' = D t)."""
        return np.column_stack([_flip_rotations(self.poses[:, :3]), self.poses[:, 3:] * _FLIP])

    def info(self) -> dict[str, Any]:
        """Counts and observations per image / per point, JSON-ready (`BALProblem.info`'s
        keys where they apply, with num_images beside num_cameras)."""
        from .bal import _count_stats

        return {
            "camera_models": "shared intrinsics",
            "num_cameras": self.num_cameras,
            "num_images": self.num_images,
            "num_points": self.num_points,
            "num_observations": self.num_observations,
            "num_parameters": self.num_parameters,
            "observations_per_image": _count_stats(
                np.bincount(self.image_index, minlength=self.num_images)),
            "observations_per_point": _count_stats(
                np.bincount(self.point_index, minlength=self.num_points)),
            "observation_uncertainty": "none" if self.observation_sigma is None else "sigma",
        }

    def to_bal(self, camera_ids: Sequence[int] | None = None) -> Any:
        """The per-image BAL problem of this one (each image its own BAL camera with its
        camera's f, k1, k2, observations centred on its principal point, in BAL's frame):
        the same residuals up to the sign of y, so the same cost. A SolverError names the
        first camera BAL cannot hold (OPENCV, PINHOLE with fx != fy), by its index or by
        ``camera_ids[c]`` where given."""
        from .bal import BALProblem

        intrinsics = np.empty((self.num_cameras, 5))  # f, k1, k2, cx, cy
        for c, (name, p) in enumerate(self.cameras):
            if name == "SIMPLE_PINHOLE" or (name == "PINHOLE" and p[0] == p[1]):
                intrinsics[c] = (p[0], 0.0, 0.0, *p[-2:])
            elif name == "SIMPLE_RADIAL":
                intrinsics[c] = (p[0], p[3], 0.0, p[1], p[2])
            elif name == "RADIAL":
                intrinsics[c] = (p[0], p[3], p[4], p[1], p[2])
            else:
                what = "PINHOLE with fx != fy" if name == "PINHOLE" else name
                label = c if camera_ids is None else camera_ids[c]
                raise SolverError(f"camera {label} is {what}, which a BAL camera (one focal "
                                  "length, radial k1 and k2) cannot hold")
        per_image = intrinsics[self.image_camera]
        cams = np.empty((self.num_images, 9))
        cams[:, :6] = self.bal_poses()
        cams[:, 6:] = per_image[:, :3]
        pp = per_image[self.image_index, 3:]
        obs = np.column_stack([self.observations[:, 0] - pp[:, 0],
                               -(self.observations[:, 1] - pp[:, 1])])
        return BALProblem(cams, self.points.copy(), self.image_index.copy(),
                          self.point_index.copy(), obs, self.observation_sigma)

    def to_bal_cameras(self) -> np.ndarray:
        """BAL cameras (n x 9) of a problem with one RADIAL camera per image at cx = cy =
        0 (the inverse of `from_bal`)."""
        out = np.empty((self.num_images, 9))
        out[:, :3] = _flip_rotations(self.poses[:, :3])
        out[:, 3:6] = self.poses[:, 3:6] * _FLIP
        for i, c in enumerate(self.image_camera):
            name, p = self.cameras[c]
            if name != "RADIAL" or p[1] != 0 or p[2] != 0:
                raise ValueError(f"image {i}'s camera is not RADIAL with cx = cy = 0")
            out[i, 6:] = p[[0, 3, 4]]
        return out


class ModelJacobian:
    """The Jacobian as two CSR matrices of fixed pattern: `camera_side` (2 nobs x poses
    and intrinsics) and `points` (2 nobs x 3 m), rows observation-major (u0, v0, u1, ...).
    `point_blocks` (nobs x 2 x 3) views the point matrix's values."""

    def __init__(self, camera_side: sp.csr_matrix, points: sp.csr_matrix,
                 compiled: bool = False) -> None:
        self.camera_side = camera_side
        self.points = points
        # Column norms and scaling by `numba_model`'s kernels; else numpy (the reference).
        self.compiled = compiled
        self.nc = camera_side.shape[1]
        self.shape = (camera_side.shape[0], self.nc + points.shape[1])
        self.dtype = camera_side.dtype

    @property
    def point_blocks(self) -> np.ndarray:
        return self.points.data.reshape(-1, 2, 3)

    def matvec(self, x: np.ndarray) -> np.ndarray:
        return self.camera_side @ x[:self.nc] + self.points @ x[self.nc:]

    def rmatvec(self, r: np.ndarray) -> np.ndarray:
        return np.concatenate([self.camera_side.T @ r, self.points.T @ r])

    def column_norms_sq(self) -> np.ndarray:
        a, b = self.camera_side, self.points
        if self.compiled:
            from .backends.numba_model import column_sums_sq

            out = np.empty(self.shape[1])
            column_sums_sq(a.indices, a.data, out[:self.nc])
            column_sums_sq(b.indices, b.data, out[self.nc:])
            return out
        return np.concatenate([np.bincount(a.indices, a.data * a.data, minlength=a.shape[1]),
                               np.bincount(b.indices, b.data * b.data, minlength=b.shape[1])])

    def scale_columns(self, s: np.ndarray) -> None:
        if self.compiled:
            from .backends.numba_camera import kernel_array
            from .backends.numba_model import scale_by_column

            s = kernel_array(s, np.float64)
            scale_by_column(self.camera_side.indices, self.camera_side.data, s[:self.nc])
            scale_by_column(self.points.indices, self.points.data, s[self.nc:])
            return
        self.camera_side.data *= s[:self.nc][self.camera_side.indices]
        self.points.data *= s[self.nc:][self.points.indices]

    def toarray(self) -> np.ndarray:
        return sp.hstack([self.camera_side, self.points]).toarray()


def fixed_mask(problem: ModelProblem, options: SolverOptions,
               fixed_intrinsics: Sequence[int] = ()) -> np.ndarray | None:
    """bool over the parameter vector, True where fixed (see the module's docstring), or
    None when nothing is; a SolverError for an index out of range."""
    n, m, nk = problem.num_images, problem.num_points, problem.num_cameras
    for name, values, count, what in (("fixed_cameras", options.fixed_cameras, n, "images"),
                                      ("fixed_points", options.fixed_points, m, "points"),
                                      ("fixed_intrinsics", fixed_intrinsics, nk, "cameras")):
        bad = [i for i in values if not 0 <= i < count]
        if bad:
            raise SolverError(f"{name}: index {bad[0]} is out of range: the problem has "
                              f"{count} {what}")
    mask = np.zeros(problem.num_parameters, dtype=bool)
    poses = mask[:POSE_SIZE * n].reshape(n, POSE_SIZE)
    poses[list(options.fixed_cameras)] = True
    images_fixed = np.zeros(n, dtype=bool)
    images_fixed[list(options.fixed_cameras)] = True
    off = problem.intrinsics_offsets + POSE_SIZE * n
    held = set(fixed_intrinsics)
    for c, (name, _) in enumerate(problem.cameras):
        members = problem.image_camera == c
        if c in held or (members.any() and images_fixed[members].all()):
            mask[off[c]:off[c + 1]] = True
        model = camera_model(name)
        for refine, columns in ((options.refine_focal_length, model.focal),
                                (options.refine_principal_point, model.principal),
                                (options.refine_extra_params, model.extra)):
            if not refine:
                mask[off[c] + np.array(columns, dtype=np.int64)] = True
    points = mask[problem.num_camera_parameters:].reshape(m, 3)
    points[list(options.fixed_points)] = True
    return mask if mask.any() else None


class ModelEvaluator:
    """Cost and linearization of a ModelProblem (the LM driver's `Evaluator`).

    Residuals are whitened by the observation sigma (per observation, or
    `options.observation_sigma_px`); the robust loss corrects residual and Jacobian as
    Ceres' Corrector does (`solver.loss.correct`). `fixed` (a parameter mask) zeroes the
    Jacobian columns of fixed parameters on every linearization.
    """

    def __init__(self, problem: ModelProblem, options: SolverOptions | None = None,
                 fixed: np.ndarray | None = None) -> None:
        options = options or SolverOptions()
        self.problem = problem
        self.options = options
        self.fixed = fixed
        self.dtype = np.dtype(np.float64)
        self.loss = make_loss(options.loss)
        self.num_parameters = problem.num_parameters
        self.num_camera_parameters = problem.num_camera_parameters
        self.camera_of = problem.image_camera[problem.image_index]
        sigma = problem.observation_sigma
        if sigma is None and options.observation_sigma_px != 1.0:
            sigma = np.full(problem.num_observations, options.observation_sigma_px)
        if sigma is not None and not np.all(np.isfinite(sigma) & (sigma > 0)):
            raise ValueError("observation_sigma must be positive and finite")
        self.inv_sigma = None if sigma is None else 1.0 / sigma
        # Observations by camera model: (model, observation indices, intrinsics columns
        # of each of them, relative to the intrinsics' start).
        offsets = problem.intrinsics_offsets
        names = [name for name, _ in problem.cameras]
        self.kmax = max((camera_model(n).num_params for n in names), default=0)
        self.groups: list[tuple[CameraModel, np.ndarray, np.ndarray]] = []
        model_of = np.array([camera_model(n).model_id for n in names], dtype=np.int64)
        for name in dict.fromkeys(names):
            model = camera_model(name)
            obs = np.flatnonzero(model_of[self.camera_of] == model.model_id)
            cols = offsets[self.camera_of[obs]][:, None] + np.arange(model.num_params)
            self.groups.append((model, obs, cols))
        self._pattern()
        self.compiled = use_compiled(options.cpu_kernels)
        if self.compiled:
            self._kernel_inputs(model_of, offsets)

    def _pattern(self) -> None:
        """The CSR patterns of both halves of J, fixed for the problem."""
        p, nobs = self.problem, self.problem.num_observations
        n6 = POSE_SIZE * p.num_images
        width = POSE_SIZE + self.kmax
        cols = np.zeros((nobs, width), dtype=np.int64)
        valid = np.zeros((nobs, width), dtype=bool)
        cols[:, :POSE_SIZE] = POSE_SIZE * p.image_index[:, None] + np.arange(POSE_SIZE)
        valid[:, :POSE_SIZE] = True
        for model, obs, intr in self.groups:
            cols[obs, POSE_SIZE:POSE_SIZE + model.num_params] = n6 + intr
            valid[obs, POSE_SIZE:POSE_SIZE + model.num_params] = True
        self._valid = np.repeat(valid[:, None, :], 2, axis=1).ravel()
        counts = np.repeat(valid.sum(axis=1), 2)
        self._a_indptr = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
        self._a_indices = np.repeat(cols[:, None, :], 2, axis=1).ravel()[self._valid]
        self._b_indices = np.broadcast_to(
            (3 * p.point_index[:, None, None] + np.arange(3)), (nobs, 2, 3)).ravel().copy()
        self._b_indptr = np.arange(0, 6 * nobs + 1, 3, dtype=np.int64)
        self._all_valid = bool(self._valid.all())
        # In the index type scipy keeps for these shapes, so that building the two CSR
        # matrices at each linearization copies no index array.
        index = np.int32 if max(len(self._a_indices), len(self._b_indices),
                                self.num_camera_parameters, 3 * p.num_points) < 2 ** 31 - 1 \
            else np.int64
        for name in ("_a_indptr", "_a_indices", "_b_indices", "_b_indptr"):
            setattr(self, name, getattr(self, name).astype(index))
        if self.fixed is not None:
            nc = self.num_camera_parameters
            self._fixed_a = np.flatnonzero(self.fixed[:nc][self._a_indices])
            self._fixed_b = np.flatnonzero(self.fixed[nc:][self._b_indices])

    def _kernel_inputs(self, model_of: np.ndarray, offsets: np.ndarray) -> None:
        """The per-observation arrays of `numba_model.project_models`, and its parts."""
        p, nobs = self.problem, self.problem.num_observations
        self._image = p.image_index.astype(np.int64)
        self._point = p.point_index.astype(np.int64)
        self._model = model_of[self.camera_of].astype(np.int64)
        self._offset = (POSE_SIZE * p.num_images + offsets[self.camera_of]).astype(np.int64)
        self._observed = np.array(p.observations, dtype=np.float64, order="C")
        self._ones = np.ones(nobs)
        self._weight = self._ones if self.inv_sigma is None else np.ascontiguousarray(
            self.inv_sigma, dtype=np.float64)
        self._threads = resolve_threads(self.options.num_threads)
        self._parts = balanced_ranges(np.arange(nobs + 1), 4 * self._threads)
        self._blocks: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None

    def _project_compiled(self, x: np.ndarray, weight: np.ndarray, jacobian: bool
                          ) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
        """(r, camera-side values, point values) from the compiled kernel: r whitened by
        `weight`, the Jacobian's values only with `jacobian`."""
        from .backends.numba_model import project_models

        if not (x.flags.c_contiguous and x.flags.writeable):
            x = np.array(x)                 # the kernel's one type of x
        p, nobs = self.problem, self.problem.num_observations
        n6 = POSE_SIZE * p.num_images
        cams = np.zeros((p.num_images, 9))
        cams[:, :6] = x[:n6].reshape(-1, POSE_SIZE)
        table = camera_table(cams, np.dtype(np.float64), jacobian)
        rot = np.ascontiguousarray(table[:, :9]).reshape(-1, 3, 3)
        jl = np.ascontiguousarray(table[:, 15:24]).reshape(-1, 3, 3) if jacobian else rot
        r = np.empty((nobs, 2))
        width = POSE_SIZE + self.kmax
        if jacobian:
            # Kept for the solve, as the BAL evaluator keeps its blocks: a linearization's
            # Jacobian replaces the one before, and fresh arrays of this size cost their
            # pages again each time. The kernel never writes the padding, which stays 0.
            if self._blocks is None:
                self._blocks = (np.zeros((nobs, 2, width)), np.empty((nobs, 2, 3)),
                                np.empty(len(self._a_indices)))
            camera, jpoint = self._blocks[0], self._blocks[1]
        else:
            camera, jpoint = np.empty((0, 2, width)), np.empty((0, 2, 3))

        def run(_: int, part: tuple[int, int]) -> None:
            project_models(x, rot, jl, self._image, self._point, self._model, self._offset,
                           self._observed, weight, self.num_camera_parameters, r, camera,
                           jpoint, jacobian, *part)

        run_parts(run, self._parts, self._threads)
        return r, (camera if jacobian else None), (jpoint if jacobian else None)

    def x0(self) -> np.ndarray:
        return self.problem.x0()

    def _camera_points(self, x: np.ndarray, jacobian: bool):
        """Points in each observation's camera frame, and what the Jacobian needs."""
        p = self.problem
        n6, nc = POSE_SIZE * p.num_images, self.num_camera_parameters
        poses = x[:n6].reshape(-1, POSE_SIZE)
        cams = np.zeros((len(poses), 9))
        cams[:, :6] = poses
        table = camera_table(cams, np.dtype(np.float64), jacobian)
        rot = table[:, :9].reshape(-1, 3, 3)[p.image_index]
        pts = x[nc:].reshape(-1, 3)[p.point_index]
        rx = np.einsum("kij,kj->ki", rot, pts)
        pc = rx + poses[p.image_index, 3:]
        jl = table[:, 15:24].reshape(-1, 3, 3)[p.image_index] if jacobian else None
        return pc, rx, rot, jl

    def _params(self, x: np.ndarray, cols: np.ndarray) -> np.ndarray:
        return x[POSE_SIZE * self.problem.num_images + cols]

    def residuals(self, x: np.ndarray) -> np.ndarray:
        """Raw pixel residuals (nobs x 2)."""
        x = np.asarray(x, dtype=np.float64)
        if self.compiled:
            return self._project_compiled(x, self._ones, False)[0]
        pc, *_ = self._camera_points(x, False)
        r = np.empty((self.problem.num_observations, 2))
        for model, obs, cols in self.groups:
            r[obs] = project(model, self._params(x, cols), pc[obs])
        r -= self.problem.observations
        return r

    def _cost_from(self, r: np.ndarray) -> float:
        s = np.einsum("ki,ki->k", r, r)
        values = s if self.loss.is_trivial else self.loss.rho(s)
        return 0.5 * float(np.sum(values))

    def cost(self, x: np.ndarray) -> float:
        r = self.residuals(x)
        if self.inv_sigma is not None:
            r *= self.inv_sigma[:, None]
        return self._cost_from(r)

    def linearize(self, x: np.ndarray) -> tuple[float, np.ndarray, ModelJacobian]:
        """(cost, corrected residual (2 nobs,), corrected ModelJacobian) at x."""
        x = np.asarray(x, dtype=np.float64)
        p, nobs = self.problem, self.problem.num_observations
        if self.compiled:
            r, camera, j_point = self._project_compiled(x, self._weight, True)
        else:
            r, camera, j_point = self._project_numpy(x)
        s = np.einsum("ki,ki->k", r, r)
        cost = 0.5 * float(np.sum(s if self.loss.is_trivial else self.loss.rho(s)))
        if not self.loss.is_trivial:
            _, rho1, rho2 = self.loss.evaluate(s)
            correct(r, (camera, j_point), s, rho1, rho2)
        if self._all_valid:
            data = camera.ravel()
        elif self.compiled:
            from .backends.numba_model import compressed_blocks

            data = self._blocks[2]
            compressed_blocks(self._a_indptr, camera, data)
        else:
            data = camera.ravel()[self._valid]
        a = sp.csr_matrix((data, self._a_indices, self._a_indptr),
                          shape=(2 * nobs, self.num_camera_parameters))
        b = sp.csr_matrix((j_point.ravel(), self._b_indices, self._b_indptr),
                          shape=(2 * nobs, 3 * p.num_points))
        jacobian = ModelJacobian(a, b, self.compiled)
        if self.fixed is not None:
            a.data[self._fixed_a] = 0
            b.data[self._fixed_b] = 0
        return cost, r.ravel(), jacobian

    def _project_numpy(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(whitened r, camera-side values, point values) in numpy: the reference of
        `numba_model.project_models`."""
        p, nobs = self.problem, self.problem.num_observations
        pc, rx, rot, jl = self._camera_points(x, True)
        r = np.empty((nobs, 2))
        j_pc = np.empty((nobs, 2, 3))
        # The camera side's values, [pose | intrinsics] per row, as its CSR rows hold them
        # (padded where a camera model has fewer intrinsics than the widest).
        camera = (np.empty if self._all_valid else np.zeros)((nobs, 2, POSE_SIZE + self.kmax))
        j_pose, j_intr = camera[:, :, :POSE_SIZE], camera[:, :, POSE_SIZE:]
        for model, obs, cols in self.groups:
            r[obs], j_pc[obs], j_intr[obs, :, :model.num_params] = project_jacobian(
                model, self._params(x, cols), pc[obs])
        r -= p.observations
        # dP/dw = -[R X]_x Jl(w), dP/dt = I, dP/dX = R.
        skew = np.zeros((nobs, 3, 3))
        skew[:, 0, 1], skew[:, 0, 2] = -rx[:, 2], rx[:, 1]
        skew[:, 1, 0], skew[:, 1, 2] = rx[:, 2], -rx[:, 0]
        skew[:, 2, 0], skew[:, 2, 1] = -rx[:, 1], rx[:, 0]
        j_pose[:, :, :3] = -np.matmul(np.matmul(j_pc, skew), jl)
        j_pose[:, :, 3:] = j_pc
        j_point = np.matmul(j_pc, rot)
        if self.inv_sigma is not None:
            w = self.inv_sigma
            r *= w[:, None]
            for block in (camera, j_point):
                block *= w[:, None, None]
        return r, camera, j_point

    def statistics(self, x: np.ndarray) -> dict[str, float | int]:
        """rms_reprojection_error_px (raw pixels), chi2 (whitened) and degrees of freedom
        (2 nobs minus the free parameters)."""
        r = self.residuals(x)
        raw = np.einsum("ki,ki->k", r, r)
        s = raw if self.inv_sigma is None else raw * self.inv_sigma ** 2
        free = self.num_parameters - (0 if self.fixed is None else int(self.fixed.sum()))
        return {"rms_reprojection_error_px": float(np.sqrt(np.mean(raw))) if len(raw) else 0.0,
                "chi2": float(np.sum(s)),
                "degrees_of_freedom": 2 * self.problem.num_observations - free,
                "num_outliers": self.loss.num_outliers(s)}


class ModelSolveSummary(SolveSummary):
    """A SolveSummary (the same JSON record) whose solution is a ModelProblem: `cameras`
    holds the poses (n x 6), `intrinsics` each camera's parameters, `problem` the refined
    ModelProblem."""

    intrinsics: Any = Field(default=None, exclude=True, repr=False)
    problem: Any = Field(default=None, exclude=True, repr=False)


def check_model_options(options: SolverOptions) -> None:
    """A SolverError for what the shared-intrinsics path does not run: OpenCL devices,
    precisions other than float64, the covariance."""
    if options.device != "cpu":
        raise SolverError(f"device={options.device!r} does not run camera models with "
                          "shared intrinsics (COLMAP models): solve with device='cpu'")
    if options.precision != "float64":
        raise SolverError(f"precision={options.precision!r} does not run camera models "
                          "with shared intrinsics (COLMAP models): use precision='float64'")
    if options.covariance:
        raise SolverError("the covariance is not computed for camera models with shared "
                          "intrinsics (COLMAP models) yet: solve without covariance")


def check_model_solve(problem: ModelProblem, options: SolverOptions,
                      fixed_intrinsics: Sequence[int] = ()) -> None:
    """The SolverError `solve_model` would raise before its first iteration, raised now:
    options this path does not run, a step solver it lacks, an index out of range."""
    from .linear.model_schur import ModelSchurSolver

    check_model_options(options)
    fixed_mask(problem, options, fixed_intrinsics)
    ModelSchurSolver(problem.num_camera_parameters, problem.point_index, problem.num_points,
                     StepSolverOptions.of(options))


def solve_model(problem: ModelProblem, options: SolverOptions | None = None,
                callback: IterationCallback | None = None, *,
                fixed_intrinsics: Sequence[int] = ()) -> ModelSolveSummary:
    """Refine poses, shared intrinsics and points of `problem` by Levenberg-Marquardt.

    The one LM driver (`solver.lm.minimize`) with `ModelSchurSolver`; `callback` receives
    every IterationReport (False cancels). `fixed_intrinsics` are camera indices whose
    intrinsics are held (beside the options' fixed parameters, see the module's
    docstring). Raises SolverError for options this path does not run
    (`check_model_options`) or an index out of range.
    """
    from .linear.model_schur import ModelSchurSolver

    options = options or SolverOptions()
    check_model_options(options)
    start = time.perf_counter()
    fixed = fixed_mask(problem, options, fixed_intrinsics)
    evaluator = ModelEvaluator(problem, options, fixed)
    step_solver = ModelSchurSolver(problem.num_camera_parameters, problem.point_index,
                                   problem.num_points, StepSolverOptions.of(options))
    preprocessing = time.perf_counter() - start
    x0 = evaluator.x0()
    result = minimize(evaluator, x0, step_solver, options, callback, start_time=start)
    x = np.array(result.x, dtype=np.float64)
    if fixed is not None:
        x[fixed] = x0[fixed]
    solution = problem.with_solution(x)
    stats = evaluator.statistics(x)
    return ModelSolveSummary(
        status=result.status, message=result.message,
        converged=result.status in CONVERGED_STATUSES,
        initial_cost=result.initial_cost, final_cost=result.final_cost,
        iterations=result.iterations, successful_iterations=result.successful_iterations,
        wall_time_s=time.perf_counter() - start,
        rms_reprojection_error_px=stats["rms_reprojection_error_px"], chi2=stats["chi2"],
        degrees_of_freedom=stats["degrees_of_freedom"], num_outliers=stats["num_outliers"],
        linear_solver=step_solver.name, precision=options.precision,
        preprocessing_time_s=preprocessing, residual_time_s=result.residual_time_s,
        jacobian_time_s=result.jacobian_time_s,
        linear_solver_time_s=result.linear_solver_time_s,
        num_cameras=problem.num_images, num_points=problem.num_points,
        num_observations=problem.num_observations,
        cameras=solution.poses, points=solution.points,
        intrinsics=[p for _, p in solution.cameras], problem=solution)
