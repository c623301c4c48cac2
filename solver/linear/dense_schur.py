"""`dense_schur`: the reduced camera system as a dense matrix, factored by LAPACK Cholesky.

Ceres' DENSE_SCHUR. The same S as `cholmod` (`SchurStep.schur_blocks`), written into a
dense 9n x 9n array instead of a sparse pattern: for a few dozen cameras S is small and
mostly full, and one dense `potrf` (a few blocked BLAS calls) costs less than CHOLMOD's
supernodal machinery around the same arithmetic. Memory grows as (9n)^2, so it is for
small camera counts (`MAX_DENSE_CAMERAS`). The factorization runs in float64 whatever the
precision, like cholmod's, and the camera step is cast back.

With the compiled kernels and up to `NUMPY_FACTOR_MAX_CAMERAS` cameras, numpy's LAPACK
factors S (`numpy.linalg.cholesky`, which reads the lower triangle) and a kernel does the
two triangular solves: a solve then loads no scipy (0.1 s and 30 MiB of a process that
only solves). Above that, and on the numpy path, scipy's `potrf` factors S in place
(numpy's copies would triple the memory of a large S).
"""

from __future__ import annotations

import time

import numpy as np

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
# Up to this many cameras (S of order 900, 6.5 MB) numpy's out-of-place Cholesky is used.
NUMPY_FACTOR_MAX_CAMERAS = 100


def lapack_factor(dense: np.ndarray) -> tuple[np.ndarray | None, str]:
    """(L, "") by scipy's LAPACK potrf in place, S being the C-order lower triangle of
    `dense`; (None, why) where S is not positive definite."""
    from scipy.linalg.lapack import dpotrf

    # C-order lower triangle = Fortran-order upper triangle of the same symmetric S.
    factor, info = dpotrf(dense.T, lower=0, clean=0, overwrite_a=1)
    if info == 0:
        return factor, ""
    return None, (f"S is not positive definite (LAPACK potrf: leading minor {info} of "
                  f"{dense.shape[0]})" if info > 0 else f"LAPACK potrf failed (info {info})")


def lapack_solve(factor: np.ndarray, rhs: np.ndarray) -> np.ndarray | None:
    """S^-1 rhs from `lapack_factor`'s factor (potrs); None where LAPACK fails."""
    from scipy.linalg.lapack import dpotrs

    solution, info = dpotrs(factor, rhs, lower=0)
    return solution if info == 0 else None


def numpy_factor(dense: np.ndarray) -> tuple[np.ndarray | None, str]:
    """The same by numpy's LAPACK Cholesky of the lower triangle of `dense`."""
    try:
        return np.linalg.cholesky(dense), ""
    except np.linalg.LinAlgError:
        return None, "S is not positive definite (LAPACK potrf)"


def kernel_solve(factor: np.ndarray, rhs: np.ndarray) -> np.ndarray:
    """S^-1 rhs from `numpy_factor`'s L by the compiled triangular solves."""
    from ..backends.numba_schur import cholesky_solve

    solution = np.empty_like(rhs)
    cholesky_solve(factor, rhs, solution)
    return solution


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
        small = compiled and num_cameras <= NUMPY_FACTOR_MAX_CAMERAS
        self._factor, self._solve = ((numpy_factor, kernel_solve) if small
                                     else (lapack_factor, lapack_solve))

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
        with self._blas():
            factor, why = self._factor(dense)
        t2 = time.perf_counter()
        if factor is None:
            return self._failure(jacobian, why)
        camera_step = self._solve(factor, step.rhs.astype(np.float64))
        t3 = time.perf_counter()
        if camera_step is None or not np.all(np.isfinite(camera_step)):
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
