"""`DenseQRSolver`: the LM step of a small general problem by Householder QR.

Like Ceres' DENSE_QR, it never forms the normal equations: it solves the augmented
least-squares problem min |[J; diag(d)] x + [r; 0]| by QR of the stacked (m+n) x n
matrix, which is as accurate as the problem's conditioning allows.
"""

from __future__ import annotations

import numpy as np
import scipy.linalg as la
import scipy.sparse as sp

from ..jacobian import Jacobian
from ..options import SolverOptions
from .base import PerSolveOptions, StepSolverOptions, StepSummary, failed


def dense_matrix(jacobian: Jacobian) -> np.ndarray:
    """J as a dense array, whatever its storage (matrix, BA blocks, or products only)."""
    if hasattr(jacobian, "toarray"):
        matrix = jacobian.toarray()
    elif hasattr(jacobian, "to_sparse"):
        matrix = jacobian.to_sparse().toarray()
    else:
        eye = np.eye(jacobian.shape[1], dtype=jacobian.dtype)
        matrix = np.column_stack([jacobian.matvec(e) for e in eye])
    return matrix.toarray() if sp.issparse(matrix) else np.asarray(matrix)


class DenseQRSolver:
    """Exact LM steps by QR of the augmented Jacobian; for problems of a few thousand
    parameters at most (the dense matrix has (m+n) x n entries). As in Ceres, only an
    exactly singular R (a zero pivot) or a non-finite step marks the step invalid: nearly
    singular but damped systems are solved, and the trust region judges the step."""

    name = "dense_qr"

    def __init__(self, options: StepSolverOptions | SolverOptions | None = None) -> None:
        self.options = StepSolverOptions.of(options)

    def solve(self, jacobian: Jacobian, residual: np.ndarray,
              per_solve: PerSolveOptions) -> StepSummary:
        """Solve (J.T J + D^2) x = -J.T r; eta and the deadline are ignored (the solve is
        exact)."""
        diagonal = per_solve.D
        j = dense_matrix(jacobian)
        m, n = j.shape
        dtype = np.result_type(j.dtype, residual.dtype)
        augmented = np.empty((m + n, n), dtype=dtype)
        augmented[:m] = j
        augmented[m:] = np.diag(diagonal.astype(dtype, copy=False))
        q, r = la.qr(augmented, mode="economic", overwrite_a=True, check_finite=False)
        pivots = np.abs(np.diag(r))
        if n and not pivots.min() > np.finfo(dtype).tiny:
            return failed(np.zeros(n, dtype), "dense QR: the augmented Jacobian is rank "
                          "deficient")
        step = la.solve_triangular(r, q[:m].T @ -residual.astype(dtype, copy=False),
                                   check_finite=False)
        if not np.all(np.isfinite(step)):
            return failed(step, "dense QR: the step is not finite")
        return StepSummary(step.astype(dtype, copy=False), iterations=1)
