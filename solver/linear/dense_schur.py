"""`dense_schur`: the reduced camera system as a dense matrix, factored by LAPACK Cholesky.

Ceres' DENSE_SCHUR. The same S as `cholmod` (`SchurStep.schur_blocks`), written into a
dense 9n x 9n array instead of a sparse pattern: for a few dozen cameras S is small and
mostly full, and one dense `potrf` (a few blocked BLAS calls) costs less than CHOLMOD's
supernodal machinery around the same arithmetic. Memory grows as (9n)^2, so it is for
small camera counts (`MAX_DENSE_CAMERAS`). The factorization runs in float64 whatever the
precision, like cholmod's, and the camera step is cast back.
"""

from __future__ import annotations

import time

import numpy as np
from scipy.linalg.lapack import dpotrf, dpotrs

from ..backends.compiled import use_compiled
from ..errors import LinearSolverError
from ..jacobian import BAJacobian
from ..options import SolverOptions
from ..parallel import resolve_threads
from .base import PerSolveOptions, StepSolverOptions, StepSummary, failed
from .blas import factorization_blas
from .schur import BLOCK, CAMERA_SIZE, SchurStep, SchurStructure

# 1500 cameras: a 13500 x 13500 float64 S, 1.4 GiB; past that use cholmod or pcg.
MAX_DENSE_CAMERAS = 1500


def dense_positions(structure: SchurStructure) -> np.ndarray:
    """Flat index into a C-ordered 9n x 9n array of every stored block entry.

    `dense.ravel()[positions] = blocks.ravel()` writes the lower block triangle of S.
    """
    n = CAMERA_SIZE * structure.num_cameras
    r = np.arange(CAMERA_SIZE)
    rows = CAMERA_SIZE * structure.block_rows[:, None, None] + r[None, :, None]
    cols = CAMERA_SIZE * structure.block_cols[:, None, None] + r[None, None, :]
    return (rows * n + cols).reshape(-1, BLOCK)


class DenseSchurSolver:
    """Exact LM steps by dense Cholesky of the reduced camera system."""

    name = "dense_schur"

    def __init__(self, camera_index: np.ndarray, point_index: np.ndarray, num_cameras: int,
                 num_points: int, options: StepSolverOptions | SolverOptions) -> None:
        if num_cameras > MAX_DENSE_CAMERAS:
            raise LinearSolverError(
                f"dense_schur holds S densely ({9 * num_cameras}^2 entries); {num_cameras} "
                f"cameras is more than its limit of {MAX_DENSE_CAMERAS}: use cholmod or pcg")
        self.options = options = StepSolverOptions.of(options)
        compiled = use_compiled(options.cpu_kernels)
        self.structure = SchurStructure(camera_index, point_index, num_cameras, num_points,
                                        pairs=not compiled,
                                        threads=resolve_threads(options.num_threads))
        self._layout = None
        if compiled:
            from .compiled_schur import CompiledSchurLayout

            self._layout = CompiledSchurLayout(self.structure)
        else:
            self._positions = dense_positions(self.structure).ravel()
        n = CAMERA_SIZE * self.structure.num_cameras
        self._dense = np.zeros((n, n))
        self._blas = factorization_blas(num_cameras)

    def _failure(self, jacobian: BAJacobian, message: str) -> StepSummary:
        return failed(np.zeros(jacobian.shape[1], jacobian.dtype), message)

    def solve(self, jacobian: BAJacobian, residual: np.ndarray,
              per_solve: PerSolveOptions) -> StepSummary:
        """Solve (J^T J + D^2) d = -J^T residual through S (eta and the deadline unused:
        the solve is exact)."""
        t0 = time.perf_counter()
        step = self._step(jacobian, residual, per_solve.D)
        if not step.points_ok:
            return self._failure(jacobian, f"{step.num_bad_points} point blocks of "
                                 "J^T J + D^2 are not positive definite")
        dense = self._dense
        if self._layout is not None:
            # Every block of the lower block triangle is rewritten, those without a shared
            # point included; the factor leaves the other triangle untouched.
            step.write_dense(dense)
        else:
            blocks = step.schur_blocks()
            # The factor overwrites the array, fill-in included: clear it, write S's lower
            # half.
            dense.fill(0.0)
            dense.ravel()[self._positions] = blocks.ravel()
        t1 = time.perf_counter()
        # C-order lower triangle = Fortran-order upper triangle of the same symmetric S.
        with self._blas():
            factor, info = dpotrf(dense.T, lower=0, clean=0, overwrite_a=1)
        t2 = time.perf_counter()
        if info != 0:
            return self._failure(jacobian, "S is not positive definite (LAPACK potrf: "
                                 f"leading minor {info} of {dense.shape[0]})" if info > 0
                                 else f"LAPACK potrf failed (info {info})")
        camera_step, info = dpotrs(factor, step.rhs.astype(np.float64), lower=0)
        t3 = time.perf_counter()
        if info != 0 or not np.all(np.isfinite(camera_step)):
            return self._failure(jacobian, "dense Cholesky solve gave a non-finite step")
        full = step.back_substitute(camera_step.astype(step.dtype))
        t4 = time.perf_counter()
        return StepSummary(full, iterations=1, timings={
            "build_s": t1 - t0, "factorize": t2 - t1, "solve": t3 - t2,
            "back_substitute": t4 - t3})

    def _step(self, jacobian: BAJacobian, residual: np.ndarray, diagonal: np.ndarray):
        """The step's point elimination: compiled kernels or the numpy `SchurStep`."""
        if self._layout is not None:
            from .compiled_schur import CompiledSchurStep

            return CompiledSchurStep(self._layout, jacobian, residual, diagonal)
        return SchurStep(self.structure, jacobian, residual, diagonal)
