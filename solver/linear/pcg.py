"""`pcg`: conjugate gradients on the implicit reduced camera system, S never formed.

S x = (U + D_c^2) x - sum_k Zt_k^T (sum_{k' of the same point} Zt_k' x), O(nobs) per
product (`schur.ImplicitSchurOperator`). The preconditioner is Schur-Jacobi: the 9x9 diagonal
blocks of S, U_ii + D_i^2 - sum_p W_ip V_p^-1 W_ip^T, inverted once per step. Stopping
follows Ceres' forcing sequence: |S x - b| <= eta |b| (after at least
min_linear_iterations), or max_linear_iterations.
"""

from __future__ import annotations

import time

import numpy as np

from ..backends.compiled import use_compiled
from ..jacobian import BAJacobian
from ..options import SolverOptions
from ..parallel import resolve_threads
from .base import (
    FAILURE,
    MAX_ITERATIONS,
    SUCCESS,
    TIME_LIMIT,
    PerSolveOptions,
    StepSolverOptions,
    StepSummary,
    dot64,
    failed,
    norm64,
    past,
    time_limit_message,
)
from .blas import single_threaded_blas
from .cg import CGResult
from .schur import CAMERA_SIZE, ImplicitSchurOperator, SchurStep, SchurStructure


def block_jacobi_inverse(blocks: np.ndarray) -> np.ndarray | None:
    """Inverses of the 9x9 blocks (n x 81 rows) or None when one is not positive definite."""
    b = blocks.reshape(-1, CAMERA_SIZE, CAMERA_SIZE)
    try:
        chol = np.linalg.cholesky(b)
    except np.linalg.LinAlgError:
        return None
    eye = np.broadcast_to(np.eye(CAMERA_SIZE, dtype=b.dtype), b.shape)
    chol_inv = np.linalg.solve(chol, eye)
    inverse = np.matmul(chol_inv.transpose(0, 2, 1), chol_inv)
    return inverse if np.all(np.isfinite(inverse)) else None


class ImplicitSchurPCGSolver:
    """Inexact LM steps by preconditioned CG on the implicit Schur complement."""

    name = "pcg"

    def __init__(self, camera_index: np.ndarray, point_index: np.ndarray, num_cameras: int,
                 num_points: int, options: StepSolverOptions | SolverOptions) -> None:
        self.options = options = StepSolverOptions.of(options)
        self.structure = SchurStructure(camera_index, point_index, num_cameras, num_points,
                                        pairs=False, threads=resolve_threads(options.num_threads))
        self._layout = None
        if use_compiled(options.cpu_kernels):
            from .compiled_schur import CompiledSchurLayout

            self._layout = CompiledSchurLayout(self.structure)
        self.max_iterations = options.max_iterations

    def solve(self, jacobian: BAJacobian, residual: np.ndarray,
              per_solve: PerSolveOptions) -> StepSummary:
        """Solve (J^T J + D^2) d = -J^T residual to relative residual eta (CG stops at the
        deadline with its iterate)."""
        t0 = time.perf_counter()
        zero = np.zeros(jacobian.shape[1], jacobian.dtype)
        prepared = self._prepare(jacobian, residual, per_solve.D, zero)
        if isinstance(prepared, StepSummary):
            return prepared
        step, preconditioner, operator = prepared
        t1 = time.perf_counter()
        cg = self._cg(operator, step.rhs, preconditioner, per_solve.eta, per_solve.deadline)
        t2 = time.perf_counter()
        timings = {"build_s": t1 - t0, "cg": t2 - t1}
        if cg.x is None:
            return cg.summary(zero, timings)
        with single_threaded_blas():
            full = step.back_substitute(cg.x, operator)
        timings["back_substitute"] = time.perf_counter() - t2
        return cg.summary(full, timings)

    def _prepare(self, jacobian: BAJacobian, residual: np.ndarray, diagonal: np.ndarray,
                 zero: np.ndarray, note: str = "", dtype: np.dtype | None = None
                 ) -> tuple[SchurStep, np.ndarray, ImplicitSchurOperator] | StepSummary:
        """(Schur step, preconditioner, implicit S) for one LM step, or the failed result;
        `dtype` is the step's (`SchurStep`), the Jacobian's by default; with the compiled
        kernels, a `compiled_schur.CompiledSchurStep` and its operator."""
        if self._layout is not None:
            from .compiled_schur import CompiledSchurStep

            step = CompiledSchurStep(self._layout, jacobian, residual, diagonal, dtype)
        else:
            step = SchurStep(self.structure, jacobian, residual, diagonal, dtype)
        if not step.points_ok:
            return failed(zero, f"{step.num_bad_points} point blocks of J^T J + D^2 are not "
                          f"positive definite{note}", iterations=0)
        if self._layout is not None:
            operator = step.reduced_operator()
            preconditioner = operator.preconditioner()
        else:
            with single_threaded_blas():  # per-camera BLAS calls (see `_cg`)
                operator = step.reduced_operator(step.camera_hessian())
                preconditioner = block_jacobi_inverse(operator.diagonal_blocks())
        if preconditioner is not None:
            preconditioner = preconditioner.astype(step.dtype, copy=False)
        if preconditioner is None:
            return failed(zero, "Schur-Jacobi preconditioner: a diagonal block of S is not "
                          f"positive definite{note}", iterations=0)
        return step, preconditioner, operator

    def _cg(self, operator: ImplicitSchurOperator, b: np.ndarray, preconditioner: np.ndarray,
            eta: float, deadline: float | None = None, cap: int | None = None
            ) -> CGResult:
        """PCG on S x = b (x: the camera step, None on failure), in at most `cap`
        iterations (default `max_iterations`).

        With one BLAS thread: the operator's per-camera gemv calls are too small to gain
        from a second one, which on a busy 2-core machine only spins.
        """
        with single_threaded_blas():
            return self._cg_loop(operator, b, preconditioner, eta, deadline,
                                 cap or self.max_iterations)

    def _cg_loop(self, operator: ImplicitSchurOperator, b: np.ndarray,
                 preconditioner: np.ndarray, eta: float, deadline: float | None, cap: int
                 ) -> CGResult:
        x = np.zeros_like(b)
        b_norm = norm64(b)
        if b_norm == 0.0:
            return CGResult(x, 0, SUCCESS, "zero right-hand side", 0.0, b_norm)
        tolerance = eta * b_norm
        r = b.copy()
        z = self._precondition(preconditioner, r)
        p = z.copy()
        rz = dot64(r, z)
        relative = 1.0
        for iteration in range(1, cap + 1):
            q = operator.matvec(p)
            pq = dot64(p, q)
            if not pq > 0 or not np.isfinite(pq):
                return CGResult(None, iteration, FAILURE, "S is not positive definite "
                                "(p^T S p <= 0 in CG)", relative, b_norm)
            alpha = rz / pq
            x += alpha * p
            r -= alpha * q
            r_norm = norm64(r)
            relative = r_norm / b_norm
            if r_norm <= tolerance and iteration >= self.options.min_linear_iterations:
                return CGResult(x, iteration, SUCCESS, "converged: relative residual "
                                f"{relative:.3g}", relative, b_norm)
            if past(deadline):
                return CGResult(x, iteration, TIME_LIMIT,
                                time_limit_message(iteration, relative), relative, b_norm)
            z = self._precondition(preconditioner, r)
            rz_new = dot64(r, z)
            p *= rz_new / rz
            p += z
            rz = rz_new
        return CGResult(x, cap, MAX_ITERATIONS, f"reached {cap} iterations: relative "
                        f"residual {relative:.3g}", relative, b_norm)

    @staticmethod
    def _precondition(preconditioner: np.ndarray, r: np.ndarray) -> np.ndarray:
        rc = r.reshape(-1, CAMERA_SIZE, 1)
        return np.matmul(preconditioner, rc).ravel()
