"""`cholmod`: the reduced camera system S assembled explicitly and factored with CHOLMOD.

Once per solve: the camera covisibility pattern of S (9x9 blocks, lower triangle in CSC,
the half scikit-sparse hands to CHOLMOD), the gather that writes block values into that
pattern's data array, and the symbolic analysis (fill-reducing ordering). Per step: the
block values (`SchurStep.schur_blocks`), a numeric factorization reusing the analysis, one
solve, the points by back-substitution. CHOLMOD factors float64 only, so float32 blocks are
cast for the factorization and the step is cast back.
"""

from __future__ import annotations

import time
import warnings

import numpy as np
import scipy.sparse as sp
from sksparse.cholmod import CholmodError, CholmodNotPositiveDefiniteError, CholmodWarning, analyze

from ..backends.compiled import use_compiled
from ..errors import LinearSolverError
from ..jacobian import BAJacobian
from ..options import SolverOptions
from ..parallel import resolve_threads
from .base import PerSolveOptions, StepSolverOptions, StepSummary, failed
from .blas import factorization_blas
from .schur import BLOCK, CAMERA_SIZE, SchurStep, SchurStructure

# CHOLMOD's supernodal factorization reports a non-positive-definite matrix as an error;
# the simplicial LDL^T one would silently factor it, so the mode is fixed.
CHOLMOD_MODE = "supernodal"
ORDERINGS = ("amd", "metis", "nesdis", "colamd", "natural")


def block_pattern(structure: SchurStructure) -> tuple[sp.csc_matrix, np.ndarray]:
    """(S pattern as CSC lower half with full diagonal blocks, gather into its data).

    `data = blocks.ravel()[gather]` writes a num_blocks x 81 block array into the pattern.
    """
    rows, cols = structure.block_rows, structure.block_cols
    n_blocks, n = structure.num_blocks, CAMERA_SIZE * structure.num_cameras
    per_col = np.bincount(cols, minlength=structure.num_cameras)
    first = np.cumsum(per_col) - per_col
    rank = np.arange(n_blocks) - first[cols]
    r = np.arange(CAMERA_SIZE)
    # Position of (block b, row r, column c): 81 first[j] + 9 nb_j c + 9 rank_b + r.
    pos = (BLOCK * first[cols][:, None, None]
           + CAMERA_SIZE * per_col[cols][:, None, None] * r[None, None, :]
           + CAMERA_SIZE * rank[:, None, None] + r[None, :, None])
    gather = np.empty(n_blocks * BLOCK, dtype=np.intp)
    gather[pos.ravel()] = np.arange(n_blocks * BLOCK)
    row_index = np.empty(n_blocks * BLOCK, dtype=np.int32)
    row_index[pos.ravel()] = np.broadcast_to(
        CAMERA_SIZE * rows[:, None, None] + r[None, :, None], pos.shape).ravel()
    indptr = np.empty(n + 1, dtype=np.int32)
    indptr[:-1] = (BLOCK * first[:, None] + CAMERA_SIZE * per_col[:, None] * r[None, :]).ravel()
    indptr[-1] = n_blocks * BLOCK
    data = np.zeros(n_blocks * BLOCK)
    return sp.csc_matrix((data, row_index, indptr), shape=(n, n)), gather


class CholmodSchurSolver:
    """Exact LM steps by sparse Cholesky of the reduced camera system."""

    name = "cholmod"

    def __init__(self, camera_index: np.ndarray, point_index: np.ndarray, num_cameras: int,
                 num_points: int, options: StepSolverOptions | SolverOptions) -> None:
        options = StepSolverOptions.of(options)
        if options.ordering not in ORDERINGS:
            raise LinearSolverError(f"ordering {options.ordering!r} is not supported by "
                                    f"cholmod; use one of {', '.join(ORDERINGS)}")
        self.options = options
        compiled = use_compiled(options.cpu_kernels)
        self.structure = SchurStructure(camera_index, point_index, num_cameras, num_points,
                                        pairs=not compiled,
                                        threads=resolve_threads(options.num_threads))
        self._layout = None
        if compiled:
            from .compiled_schur import CompiledSchurLayout

            self._layout = CompiledSchurLayout(self.structure, pattern=True)
            self.matrix, self._gather = block_pattern(self._layout.pattern())
        else:
            self.matrix, self._gather = block_pattern(self.structure)
        self.matrix.data[:] = 1.0
        try:
            self.factor = analyze(self.matrix, mode=CHOLMOD_MODE,
                                  ordering_method=options.ordering)
        except CholmodError as exc:
            raise LinearSolverError(
                f"CHOLMOD could not analyze S with ordering {options.ordering!r}: {exc}"
            ) from exc
        self._blas = factorization_blas(num_cameras)

    def solve(self, jacobian: BAJacobian, residual: np.ndarray,
              per_solve: PerSolveOptions) -> StepSummary:
        """Solve (J^T J + D^2) d = -J^T residual through S (eta and the deadline unused:
        the solve is exact)."""
        diagonal = per_solve.D
        t0 = time.perf_counter()
        if self._layout is not None:
            from .compiled_schur import CompiledSchurStep

            step = CompiledSchurStep(self._layout, jacobian, residual, diagonal)
        else:
            step = SchurStep(self.structure, jacobian, residual, diagonal)
        if not step.points_ok:
            return failed(np.zeros(jacobian.shape[1], jacobian.dtype),
                          f"{step.num_bad_points} point blocks of J^T J + D^2 are not "
                          "positive definite")
        t_eliminated = time.perf_counter()
        if self._layout is not None:
            step.write_values(self.matrix.data)
        elif (blocks := step.schur_blocks()).dtype == np.float64:
            np.take(blocks.ravel(), self._gather, out=self.matrix.data, mode="wrap")
        else:
            self.matrix.data[:] = blocks.ravel()[self._gather]
        t1 = time.perf_counter()
        try:
            with warnings.catch_warnings(), self._blas():
                warnings.simplefilter("error", CholmodWarning)
                self.factor.cholesky_inplace(self.matrix)
        except CholmodNotPositiveDefiniteError as exc:
            return failed(np.zeros(jacobian.shape[1], jacobian.dtype),
                          f"S is not positive definite (CHOLMOD: {exc})")
        except (CholmodError, CholmodWarning) as exc:
            return failed(np.zeros(jacobian.shape[1], jacobian.dtype),
                          f"CHOLMOD factorization of S failed: {exc}")
        t2 = time.perf_counter()
        camera_step = self.factor(step.rhs.astype(np.float64))
        t3 = time.perf_counter()
        if not np.all(np.isfinite(camera_step)):
            return failed(np.zeros(jacobian.shape[1], jacobian.dtype),
                          "CHOLMOD solve gave a non-finite step")
        full = step.back_substitute(camera_step.astype(step.dtype))
        t4 = time.perf_counter()
        return StepSummary(full, iterations=1, timings={
            "build_s": t1 - t0, "eliminate": t_eliminated - t0, "assemble": t1 - t_eliminated,
            "factorize": t2 - t1, "solve": t3 - t2, "back_substitute": t4 - t3})
