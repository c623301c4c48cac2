"""`pcg`: conjugate gradients on the implicit reduced camera system, S never formed.

S x = (U + D_c^2) x - sum_k Zt_k^T (sum_{k' of the same point} Zt_k' x), O(nobs) per
product (`schur.ImplicitSchurOperator`). The preconditioner is Schur-Jacobi
(`preconditioners.SchurJacobiPreconditioner`): the 9x9 diagonal blocks of S,
U_ii + D_i^2 - sum_p W_ip V_p^-1 W_ip^T, inverted once per step. CG is
`cg.conjugate_gradients` over host arrays (`cg.HostCGVectors`); stopping follows Ceres'
forcing sequence: |S x - b| <= eta |b| (after at least min_linear_iterations), or
max_linear_iterations.
"""

from __future__ import annotations

import time

import numpy as np

from ..backends.compiled import use_compiled
from ..jacobian import BAJacobian
from ..options import SolverOptions
from ..parallel import resolve_threads
from .base import PerSolveOptions, StepSolverOptions, StepSummary, failed
from .blas import single_threaded_blas
from .cg import CGResult, HostCGVectors, conjugate_gradients
from .preconditioners import SchurJacobiPreconditioner
from .schur import ImplicitSchurOperator, SchurStep, SchurStructure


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
                 ) -> (tuple[SchurStep, SchurJacobiPreconditioner, ImplicitSchurOperator]
                       | StepSummary):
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
        preconditioner = SchurJacobiPreconditioner(step.dtype)
        if self._layout is not None:
            operator = step.reduced_operator()
            ok = preconditioner.update(operator)
        else:
            with single_threaded_blas():  # per-camera BLAS calls (see `_cg`)
                operator = step.reduced_operator(step.camera_hessian())
                ok = preconditioner.update(operator)
        if not ok:
            return failed(zero, "Schur-Jacobi preconditioner: a diagonal block of S is not "
                          f"positive definite{note}", iterations=0)
        return step, preconditioner, operator

    def _cg(self, operator: ImplicitSchurOperator, b: np.ndarray,
            preconditioner: SchurJacobiPreconditioner, eta: float,
            deadline: float | None = None, cap: int | None = None) -> CGResult:
        """PCG (`cg.conjugate_gradients`) on S x = b (x: the camera step, None on failure),
        in at most `cap` iterations (default `max_iterations`).

        With one BLAS thread: the operator's per-camera gemv calls are too small to gain
        from a second one, which on a busy 2-core machine only spins.
        """
        with single_threaded_blas():
            return conjugate_gradients(HostCGVectors(operator, b, preconditioner), eta,
                                       self.options.min_linear_iterations,
                                       cap or self.max_iterations, deadline)
