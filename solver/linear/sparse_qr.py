"""`SparseQRSolver`: the LM step by SuiteSparseQR on the augmented Jacobian [J; diag(D)].

min |[J; D] d + [r; 0]| is solved by a sparse QR factorization (Angla, Bigeon and Orban
2020): [J; D] = Q R (columns permuted by the fill-reducing ordering), d = -R^-1 Q^T [r; 0].
The normal equations are never formed, so the step's accuracy depends on kappa(J), not
kappa(J)^2.

SuiteSparseQR is called through the `sparseqr` package's cffi bindings (its C API
`SuiteSparseQR_C_symbolic / _numeric / _qmult / _solve`): the symbolic analysis (ordering,
elimination tree, frontal structure) depends only on the sparsity pattern, which is the
same at every LM iteration, so it is computed once per pattern and only the numeric
factorization runs per step. The matrix reaches CHOLMOD as a triplet whose row and column
arrays are written once; a step writes its values (one memmove) and converts it.

SuiteSparseQR factors float64 only: a float32 Jacobian is factored in float64 and the
step returned in float32 (as `cholmod` does). Columns of norm below SuiteSparseQR's
default tolerance are treated as zero (their step entries are 0), as for a camera never
observed and not damped.
"""

from __future__ import annotations

import threading
import time
import weakref
from typing import Any

import numpy as np
import scipy.sparse as sp

from ..errors import SolverError
from ..jacobian import CAMERA_SIZE, POINT_SIZE, BAJacobian, Jacobian
from ..options import SolverOptions
from .base import PerSolveOptions, StepSolverOptions, StepSummary, failed

# sparseqr keeps one cholmod_common (CHOLMOD's workspace) for the process: its calls must
# not overlap, so solves on several threads take turns.
_LOCK = threading.Lock()
# SuiteSparseQR_definitions.h: qmult's Y = Q^T X and solve's X = E (R \ B).
SPQR_QTX = 0
SPQR_RETX_EQUALS_B = 1
# SPQR_ORDERING_COLAMD: on a Ladybug 49-7776 step COLAMD, METIS and SuiteSparseQR's default
# ordering were within noise of each other (`python -m bench.augmented_solvers qr`,
# docs/architecture.md "Step solvers").
DEFAULT_ORDERING = 2


# The bindings (and SuiteSparseQR) load with this module, which the factory imports before
# a solve's clock starts.
try:
    from sparseqr import sparseqr as _sparseqr
except ImportError as _error:  # pragma: no cover - the package is a dependency
    _sparseqr, _import_error = None, _error


def _bindings() -> tuple[Any, Any, Any]:
    """(ffi, lib, cholmod_common) of the `sparseqr` package, or a SolverError."""
    if _sparseqr is None:  # pragma: no cover
        raise SolverError("linear_solver='sparse_qr' needs the sparseqr package (SuiteSparseQR "
                          f"bindings): {_import_error}")
    return _sparseqr.ffi, _sparseqr.lib, _sparseqr.cc


class _Pattern:
    """[J; diag(D)]'s sparsity as a CHOLMOD triplet and its SuiteSparseQR symbolic
    analysis; `factor(values)` runs the numeric factorization for new values."""

    def __init__(self, rows: np.ndarray, cols: np.ndarray, shape: tuple[int, int],
                 ordering: int | None = None) -> None:
        self.ffi, self.lib, self.cc = ffi, lib, cc = _bindings()
        self.shape, self.nnz = shape, len(rows)
        self.triplet = lib.cholmod_l_allocate_triplet(shape[0], shape[1], self.nnz, 0,
                                                      lib.CHOLMOD_REAL, cc)
        if self.triplet == ffi.NULL:
            raise MemoryError("CHOLMOD could not allocate the augmented Jacobian")
        ffi.memmove(self.triplet.i, np.ascontiguousarray(rows, dtype=np.int64), 8 * self.nnz)
        ffi.memmove(self.triplet.j, np.ascontiguousarray(cols, dtype=np.int64), 8 * self.nnz)
        self.triplet.nnz = self.nnz
        matrix = self._sparse(np.ones(self.nnz))
        order = DEFAULT_ORDERING if ordering is None else ordering
        self.qr = lib.SuiteSparseQR_C_symbolic(order, 1, matrix, cc)
        self._free_sparse(matrix)
        if self.qr == ffi.NULL:
            raise MemoryError("SuiteSparseQR's symbolic analysis failed")
        self._finalizer = weakref.finalize(self, _free, lib, ffi, cc, self.qr, self.triplet)

    def _sparse(self, values: np.ndarray) -> Any:
        self.ffi.memmove(self.triplet.x, values, 8 * self.nnz)
        return self.lib.cholmod_l_triplet_to_sparse(self.triplet, self.nnz, self.cc)

    def _free_sparse(self, matrix: Any) -> None:
        holder = self.ffi.new("cholmod_sparse**", matrix)
        self.lib.cholmod_l_free_sparse(holder, self.cc)

    def factor(self, values: np.ndarray) -> bool:
        """The numeric QR of the matrix with these values (in the pattern's order)."""
        matrix = self._sparse(np.ascontiguousarray(values, dtype=np.float64))
        try:
            return bool(self.lib.SuiteSparseQR_C_numeric(self.lib.SPQR_DEFAULT_TOL, matrix,
                                                         self.qr, self.cc))
        finally:
            self._free_sparse(matrix)

    def solve(self, b: np.ndarray) -> np.ndarray | None:
        """x minimizing |A x - b| with the last factorization (None on failure)."""
        ffi, lib, cc = self.ffi, self.lib, self.cc
        b = np.ascontiguousarray(b, dtype=np.float64)
        dense = lib.cholmod_l_allocate_dense(len(b), 1, len(b), lib.CHOLMOD_REAL, cc)
        if dense == ffi.NULL:
            return None
        ffi.memmove(dense.x, b, 8 * len(b))
        qtb = lib.SuiteSparseQR_C_qmult(SPQR_QTX, self.qr, dense, cc)
        _free_dense(ffi, lib, cc, dense)
        if qtb == ffi.NULL:
            return None
        x = lib.SuiteSparseQR_C_solve(SPQR_RETX_EQUALS_B, self.qr, qtb, cc)
        _free_dense(ffi, lib, cc, qtb)
        if x == ffi.NULL:
            return None
        out = np.frombuffer(ffi.buffer(ffi.cast("double*", x.x), 8 * self.shape[1]),
                            dtype=np.float64).copy()
        _free_dense(ffi, lib, cc, x)
        return out


def _free_dense(ffi: Any, lib: Any, cc: Any, dense: Any) -> None:
    lib.cholmod_l_free_dense(ffi.new("cholmod_dense**", dense), cc)


def _free(lib: Any, ffi: Any, cc: Any, qr: Any, triplet: Any) -> None:
    lib.SuiteSparseQR_C_free(ffi.new("SuiteSparseQR_C_factorization**", qr), cc)
    lib.cholmod_l_free_triplet(ffi.new("cholmod_triplet**", triplet), cc)


def augmented_pattern(jacobian: Jacobian) -> tuple[np.ndarray, np.ndarray, Any]:
    """(rows, cols, key) of [J; diag(D)]'s entries; `augmented_values` gives the values
    in the same order. The key tells whether a cached symbolic analysis still applies."""
    m, n = jacobian.shape
    diag_rows, diag_cols = m + np.arange(n), np.arange(n)
    if isinstance(jacobian, BAJacobian):
        nobs = len(jacobian.camera_index)
        rows = np.arange(2 * nobs).reshape(nobs, 2, 1)
        cam_cols = (CAMERA_SIZE * jacobian.camera_index[:, None, None]
                    + np.arange(CAMERA_SIZE))
        pt_cols = (jacobian.num_camera_params + POINT_SIZE * jacobian.point_index[:, None, None]
                   + np.arange(POINT_SIZE))
        r = np.concatenate([np.broadcast_to(rows, (nobs, 2, CAMERA_SIZE)).ravel(),
                            np.broadcast_to(rows, (nobs, 2, POINT_SIZE)).ravel(), diag_rows])
        c = np.concatenate([np.broadcast_to(cam_cols, (nobs, 2, CAMERA_SIZE)).ravel(),
                            np.broadcast_to(pt_cols, (nobs, 2, POINT_SIZE)).ravel(), diag_cols])
        key = ("ba", jacobian.shape, jacobian.camera_index.copy(), jacobian.point_index.copy())
        return r, c, key
    coo = _matrix_of(jacobian).tocoo()
    key = ("matrix", jacobian.shape, coo.row.copy(), coo.col.copy())
    return (np.concatenate([coo.row, diag_rows]), np.concatenate([coo.col, diag_cols]), key)


def _matrix_of(jacobian: Jacobian) -> sp.csr_matrix:
    matrix = getattr(jacobian, "matrix", None)
    if matrix is None:
        raise SolverError("linear_solver='sparse_qr' needs a bundle-adjustment or matrix "
                          "Jacobian")
    return sp.csr_matrix(matrix)


def augmented_values(jacobian: Jacobian, diagonal: np.ndarray) -> np.ndarray:
    """[J; diag(D)]'s entries in `augmented_pattern`'s order, float64."""
    if isinstance(jacobian, BAJacobian):
        parts = [jacobian.camera_blocks.ravel(), jacobian.point_blocks.ravel()]
    else:
        parts = [_matrix_of(jacobian).tocoo().data]
    return np.concatenate([*parts, diagonal]).astype(np.float64, copy=False)


def _same_key(a: Any, b: Any) -> bool:
    return (a is not None and a[0] == b[0] and a[1] == b[1]
            and all(np.array_equal(x, y) for x, y in zip(a[2:], b[2:], strict=True)))


class SparseQRSolver:
    """Exact LM steps by SuiteSparseQR on [J; D], symbolic analysis kept per pattern."""

    name = "sparse_qr"

    def __init__(self, options: StepSolverOptions | SolverOptions | None = None,
                 ordering: int | None = None) -> None:
        self.options = StepSolverOptions.of(options)
        self.ordering = DEFAULT_ORDERING if ordering is None else ordering
        self._key: Any = None
        self._pattern: _Pattern | None = None
        self.symbolic_analyses = 0

    def solve(self, jacobian: Jacobian, residual: np.ndarray,
              per_solve: PerSolveOptions) -> StepSummary:
        """Solve min |J d + r|^2 + |D d|^2 by QR (exact: eta and the deadline unused)."""
        t0 = time.perf_counter()
        m, n = jacobian.shape
        dtype = np.dtype(jacobian.dtype)
        rows, cols, key = augmented_pattern(jacobian)
        values = augmented_values(jacobian, np.asarray(per_solve.D, dtype=np.float64))
        b = np.zeros(m + n)
        b[:m] = -np.asarray(residual, dtype=np.float64)
        with _LOCK:
            if self._pattern is None or not _same_key(self._key, key):
                self._pattern = _Pattern(rows, cols, (m + n, n), self.ordering)
                self._key = key
                self.symbolic_analyses += 1
            t1 = time.perf_counter()
            if not self._pattern.factor(values):
                return failed(np.zeros(n, dtype), "sparse_qr: SuiteSparseQR's factorization "
                              "failed")
            t2 = time.perf_counter()
            step = self._pattern.solve(b)
        timings = {"prepare_s": t1 - t0, "numeric_s": t2 - t1,
                   "solve_s": time.perf_counter() - t2}
        if step is None or not np.all(np.isfinite(step)):
            return failed(np.zeros(n, dtype), "sparse_qr: the step is not finite")
        return StepSummary(step.astype(dtype, copy=False), timings=timings)
