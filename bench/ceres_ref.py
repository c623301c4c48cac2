"""Ceres' bundle adjustment through pycolmap, configured like Ceres' own `bundle_adjuster`.

A BAL problem maps onto a `pycolmap.Reconstruction` (DESIGN.md, "Ceres as a side-by-side
reference"): one RADIAL camera (f, cx=0, cy=0, k1, k2) and one trivial rig/frame per BAL
camera, `R' = F·R`, `t' = F·t` with `F = diag(1, -1, -1)`, observed y negated. COLMAP
projects `u = X'/Z'`, `v = Y'/Z'`, which is BAL's `-P/P.z` with y flipped, so residuals
agree up to the sign of y.

Differences from `bundle_adjuster` that remain (measured and reported, not hidden):
COLMAP rotates by a quaternion (its own manifold), not angle-axis, so iterates differ a
little; COLMAP's cost functor zeroes the residual of an observation whose point is behind
its camera (BAL evaluates it anyway). `ceres_cost_of_bal` evaluates the BAL cost with the
same zeroing so the initial cost can be checked exactly, and the final solution is mapped
back and evaluated with the real BAL cost.

Per-iteration cost and cumulative time (Ceres' `cumulative_time_in_seconds`, which counts
from the start of `Solve()`, preprocessing included) come from Ceres' own progress lines
(`minimizer_progress_to_stdout`), captured at the file-descriptor level.
"""

from __future__ import annotations

import os
import re
import sys
import tempfile
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from bench.bal_arrays import BALArrays, angle_axis_to_matrix, bal_cost, residuals, rotate

FLIP = np.diag([1.0, -1.0, -1.0])

_PROGRESS = re.compile(
    r"^\s*(?P<iter>\d+)\s+(?P<cost>[-+0-9.e]+)\s+(?P<change>[-+0-9.e]+)\s+(?P<grad>[-+0-9.e]+)"
    r"\s+(?P<step>[-+0-9.e]+)\s+(?P<ratio>[-+0-9.e]+)\s+(?P<radius>[-+0-9.e]+)\s+"
    r"(?P<ls>\d+)\s+(?P<itime>[-+0-9.e]+)\s+(?P<total>[-+0-9.e]+)\s*$")


MIN_RELATIVE_DECREASE = 1e-3  # Solver::Options::min_relative_decrease: steps above it are kept


@dataclass(frozen=True)
class CeresIteration:
    """One line of Ceres' progress log. `cost` is the candidate's cost: on a rejected step
    Ceres prints the cost of the step it rejected, not the cost it keeps."""

    iteration: int
    cost: float
    cost_change: float
    gradient_max_norm: float
    step_norm: float
    relative_decrease: float
    trust_region_radius: float
    linear_solver_iterations: int
    iteration_time_s: float
    wall_time_s: float

    @property
    def accepted(self) -> bool:
        """Whether Ceres kept this step (iteration 0 is the start, always kept)."""
        return self.iteration == 0 or self.relative_decrease > MIN_RELATIVE_DECREASE


def behind_camera(bal: BALArrays) -> np.ndarray:
    """Mask of observations whose point is behind its BAL camera (P.z >= 0 before -P/P.z)."""
    cams = bal.cameras[bal.camera_index]
    p = rotate(bal.points[bal.point_index], cams[:, :3]) + cams[:, 3:6]
    return p[:, 2] >= -np.finfo(np.float64).eps


def ceres_cost_of_bal(bal: BALArrays) -> float:
    """BAL cost with behind-camera residuals zeroed, as COLMAP's cost functor evaluates it."""
    r = residuals(bal)
    r[behind_camera(bal)] = 0.0
    return 0.5 * float(np.dot(r.ravel(), r.ravel()))


def to_reconstruction(bal: BALArrays) -> Any:
    """Build the pycolmap Reconstruction of a BAL problem (image/camera id = BAL index + 1)."""
    import pycolmap

    n, m, _ = bal.sizes
    rec = pycolmap.Reconstruction()
    rotations = FLIP[None] @ angle_axis_to_matrix(bal.cameras[:, :3])
    translations = bal.cameras[:, 3:6] @ FLIP
    keypoints = bal.observations * np.array([1.0, -1.0])
    order = np.argsort(bal.camera_index, kind="stable")
    starts = np.searchsorted(bal.camera_index[order], np.arange(n + 1))
    point2d_idx = np.empty(len(order), dtype=np.int64)
    for i in range(n):
        rows = order[starts[i]:starts[i + 1]]
        point2d_idx[rows] = np.arange(len(rows))
        f, k1, k2 = bal.cameras[i, 6:9]
        camera = pycolmap.Camera(model="RADIAL", width=1, height=1,
                                 params=[f, 0.0, 0.0, k1, k2], camera_id=i + 1)
        rec.add_camera_with_trivial_rig(camera)
        image = pycolmap.Image(name=f"{i}", keypoints=keypoints[rows], camera_id=i + 1,
                               image_id=i + 1)
        pose = pycolmap.Rigid3d(np.hstack([rotations[i], translations[i][:, None]]))
        rec.add_image_with_trivial_frame(image, pose)
    by_point = np.argsort(bal.point_index, kind="stable")
    pstarts = np.searchsorted(bal.point_index[by_point], np.arange(m + 1))
    images = bal.camera_index + 1
    for j in range(m):
        rows = by_point[pstarts[j]:pstarts[j + 1]]
        track = pycolmap.Track([pycolmap.TrackElement(int(images[r]), int(point2d_idx[r]))
                                for r in rows])
        if rec.add_point3D(bal.points[j], track) != j + 1:
            raise RuntimeError("pycolmap did not number 3D points 1..m in insertion order")
    return rec


def from_reconstruction(rec: Any, bal: BALArrays) -> BALArrays:
    """Map a refined Reconstruction back to BAL cameras and points (inverse of the mapping)."""
    from scipy.spatial.transform import Rotation

    n, m, _ = bal.sizes
    cameras = np.empty((n, 9))
    for i in range(n):
        pose = rec.image(i + 1).cam_from_world()
        matrix = FLIP @ pose.matrix()
        cameras[i, :3] = Rotation.from_matrix(matrix[:, :3]).as_rotvec()
        cameras[i, 3:6] = matrix[:, 3]
        f, _, _, k1, k2 = rec.camera(i + 1).params
        cameras[i, 6:9] = f, k1, k2
    points = np.array([rec.point3D(j + 1).xyz for j in range(m)])
    return BALArrays(cameras, points, bal.camera_index, bal.point_index, bal.observations)


def bundle_adjuster_options(max_iterations: int, num_threads: int = 2,
                            time_limit_s: float = 1e9) -> Any:
    """BundleAdjustmentOptions matching Ceres' `bundle_adjuster` example's defaults."""
    import pycolmap

    options = pycolmap.BundleAdjustmentOptions()
    options.print_summary = False
    options.refine_focal_length = True
    options.refine_principal_point = False
    options.refine_extra_params = True
    options.min_track_length = 0
    ceres = options.ceres
    ceres.loss_function_type = pycolmap.LossFunctionType.TRIVIAL
    ceres.use_gpu = False
    ceres.auto_select_solver_type = False
    ceres.min_num_residuals_for_cpu_multi_threading = 0
    so = ceres.solver_options
    pc = pycolmap._core.pyceres
    so.minimizer_type = pc.MinimizerType.TRUST_REGION
    so.trust_region_strategy_type = pc.TrustRegionStrategyType.LEVENBERG_MARQUARDT
    so.linear_solver_type = pc.LinearSolverType.SPARSE_SCHUR
    so.sparse_linear_algebra_library_type = pc.SparseLinearAlgebraLibraryType.SUITE_SPARSE
    so.use_explicit_schur_complement = False
    so.use_inner_iterations = False
    so.use_nonmonotonic_steps = False
    so.jacobi_scaling = True
    so.function_tolerance = 1e-6
    so.gradient_tolerance = 1e-10
    so.parameter_tolerance = 1e-8
    so.max_num_iterations = max_iterations
    so.max_solver_time_in_seconds = time_limit_s
    so.max_linear_solver_iterations = 500
    so.num_threads = num_threads
    so.logging_type = pc.LoggingType.PER_MINIMIZER_ITERATION
    so.minimizer_progress_to_stdout = True
    return options


def parse_progress(text: str) -> list[CeresIteration]:
    """The iteration lines of Ceres' progress log (header and other lines skipped)."""
    out = []
    for line in text.splitlines():
        match = _PROGRESS.match(line)
        if match:
            out.append(CeresIteration(
                iteration=int(match["iter"]), cost=float(match["cost"]),
                cost_change=float(match["change"]), gradient_max_norm=float(match["grad"]),
                step_norm=float(match["step"]), relative_decrease=float(match["ratio"]),
                trust_region_radius=float(match["radius"]),
                linear_solver_iterations=int(match["ls"]),
                iteration_time_s=float(match["itime"]), wall_time_s=float(match["total"])))
    return out


def accepted_trace(iterations: list[CeresIteration]) -> list[list[float]]:
    """[cost kept after the iteration, cumulative seconds] per progress line: a rejected
    step leaves the previous cost (its printed cost is the rejected candidate's)."""
    trace: list[list[float]] = []
    for it in iterations:
        cost = it.cost if it.accepted or not trace else trace[-1][0]
        trace.append([cost, it.wall_time_s])
    return trace


class _CapturedStdout:
    """Redirect file descriptor 1 (where Ceres' C++ code prints) into a temporary file."""

    def __enter__(self) -> _CapturedStdout:
        sys.stdout.flush()
        self._file = tempfile.TemporaryFile(mode="w+b")
        self._saved = os.dup(1)
        os.dup2(self._file.fileno(), 1)
        return self

    def __exit__(self, *exc: object) -> None:
        sys.stdout.flush()
        os.dup2(self._saved, 1)
        os.close(self._saved)
        self._file.seek(0)
        self.text = self._file.read().decode(errors="replace")
        self._file.close()


def run(bal: BALArrays, max_iterations: int = 100, num_threads: int = 2,
        time_limit_s: float = 1e9) -> dict[str, Any]:
    """Solve with Ceres SPARSE_SCHUR through pycolmap; returns a JSON-ready record."""
    import pycolmap

    rec = to_reconstruction(bal)
    options = bundle_adjuster_options(max_iterations, num_threads, time_limit_s)
    config = pycolmap.BundleAdjustmentConfig()
    for image_id in range(1, bal.sizes[0] + 1):
        config.add_image(image_id)
    adjuster = pycolmap.create_default_ceres_bundle_adjuster(options, config, rec)
    start = time.perf_counter()
    with _CapturedStdout() as captured:
        summary = adjuster.solve()
    outer_wall = time.perf_counter() - start
    cs = summary.ceres_summary
    iterations = parse_progress(captured.text)
    solution = from_reconstruction(rec, bal)
    return {
        "solver": "ceres_sparse_schur",
        "status": str(cs.termination_type).split(".")[-1].lower(),
        "message": cs.message,
        "initial_cost": cs.initial_cost,
        "final_cost_ceres": cs.final_cost,
        "final_cost": bal_cost(solution),
        "bal_initial_cost": bal_cost(bal),
        "expected_initial_cost": ceres_cost_of_bal(bal),
        "behind_camera_initial": int(behind_camera(bal).sum()),
        "behind_camera_final": int(behind_camera(solution).sum()),
        "iterations": cs.num_successful_steps + cs.num_unsuccessful_steps,
        "successful_iterations": cs.num_successful_steps,
        "wall_time_s": cs.total_time_in_seconds,
        "outer_wall_time_s": outer_wall,
        "stages": {
            "preprocessing": cs.preprocessor_time_in_seconds,
            "residual": cs.residual_evaluation_time_in_seconds,
            "jacobian": cs.jacobian_evaluation_time_in_seconds,
            "linear": cs.linear_solver_time_in_seconds,
        },
        "num_threads_used": cs.num_threads_used,
        "linear_solver_used": str(cs.linear_solver_type_used).split(".")[-1],
        "num_parameters": cs.num_parameters,
        "num_effective_parameters": cs.num_effective_parameters,
        "num_residuals": cs.num_residuals,
        "trace": accepted_trace(iterations),
        "versions": {"pycolmap": pycolmap.__version__,
                     "ceres": getattr(pycolmap, "__ceres_version__", "?")},
    }
