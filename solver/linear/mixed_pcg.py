"""`pcg` in mixed precision on the CPU: float32 Schur and PCG, the step refined in float64.

The LM driver hands a float64 Jacobian and residual. The point elimination reads the
float64 blocks and writes a float32 step (`SchurStep` with dtype float32: Zt, U + D^2, the
reduced right-hand side), which feeds the implicit Schur product and the Schur-Jacobi
preconditioner (half the bytes moved per CG iteration); no float32 copy of J is made. CG
runs in float32 to the forcing tolerance. The
step is then checked in float64 against the full normal equations,
(J^T J + D^2) d = -J^T r, and corrected by float32 solves of the same system with the
float64 defect as right-hand side (iterative refinement) until |defect| <= eta |b|, b the
reduced right-hand side: the forcing rule of the float64 pcg (with exact point
back-substitution the full defect is the reduced one). At most `max_refinements`
corrections. The OpenCL counterpart is `opencl_pcg.MixedPrecisionPCGSolver`.
"""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np

from ..jacobian import BAJacobian, Jacobian
from .base import (
    MAX_ITERATIONS,
    SUCCESS,
    TIME_LIMIT,
    PerSolveOptions,
    StepSummary,
    failed,
    past,
    terms_of_product,
)
from .blas import single_threaded_blas
from .cg import CGResult
from .pcg import ImplicitSchurPCGSolver
from .schur import CAMERA_SIZE, POINT_SIZE, ImplicitSchurOperator, SchurStep


def normal_equations_defect(jacobian: Jacobian, residual: np.ndarray, d2: np.ndarray,
                            step: np.ndarray) -> tuple[np.ndarray, tuple[float, float]]:
    """(-J^T r - (J^T J + D^2) step, the LM model terms of step: -(J step).r and
    |J step|^2), in the Jacobian's precision (float64 here); a device Jacobian computes
    them with J step and r + J step kept on the device (its own method).

    Written -J^T (r + J step) - D^2 step: one product with J and one with J^T (a fused
    single pass over the blocks measured no faster: the per-observation einsums, not the
    memory traffic, take most of the ~120 ms on 10^6 observations).
    """
    own = getattr(jacobian, "normal_equations_defect", None)
    if own is not None:
        return own(residual, d2, step)
    jd = jacobian.matvec(step)
    return -jacobian.rmatvec(residual + jd) - d2 * step, terms_of_product(jd, residual)


Correction = Callable[[np.ndarray, float, int], CGResult]


def refine_in_float64(jacobian: Jacobian, residual: np.ndarray, diagonal: np.ndarray,
                      step: np.ndarray, b_norm: float, eta: float, correct: Correction,
                      max_refinements: int, iterations: int, budget: int,
                      deadline: float | None = None) -> tuple[StepSummary, int]:
    """Iterative refinement of a float32 step in float64, shared by the CPU and OpenCL
    mixed solvers: (summary, with the float64 relative residual; corrections made).

    Checks `step` (float64, updated in place) against the full normal equations and adds
    `correct(-defect, inner_eta, cap)` (a float32 CG solve of the same system in at most
    `cap` iterations, its x the full correction; None on failure) until
    |defect| <= eta |b|, `max_refinements`, the solve's `deadline`, or `budget` CG
    iterations in all (`iterations` so far). The budget is the float64 pcg's iteration
    cap: where CG stops at the cap, the float64 solve returns its capped iterate too, so
    corrections, each a CG solve, would only multiply the work of the hardest steps.
    """
    r64 = np.asarray(residual, np.float64)
    d2 = np.square(np.asarray(diagonal, np.float64))
    refinements = 0
    while True:
        defect, terms = normal_equations_defect(jacobian, r64, d2, step)
        defect_norm = float(np.linalg.norm(defect))
        relative = defect_norm / b_norm if b_norm > 0 else 0.0
        spent = iterations >= budget
        if (defect_norm <= eta * b_norm or refinements == max_refinements or past(deadline)
                or spent):
            break
        refinements += 1
        correction = correct(-defect, min(0.5, eta * b_norm / defect_norm),
                             budget - iterations)
        iterations += correction.iterations
        if correction.x is None:
            return (failed(np.zeros_like(step), correction.message, iterations=iterations,
                           relative_residual=relative, rhs_norm=b_norm), refinements)
        step += correction.x
    termination, state = (SUCCESS, "converged") if defect_norm <= eta * b_norm else (
        (TIME_LIMIT, "stopped at the solve's time limit") if past(deadline) else
        (MAX_ITERATIONS, f"stopped at {iterations} CG iterations (the cap)") if spent else
        (MAX_ITERATIONS, f"stopped after {refinements} refinements"))
    return StepSummary(step, iterations=iterations, termination=termination,
                       model_terms=terms, relative_residual=relative, rhs_norm=b_norm,
                       message=f"{state}: float64 relative residual {relative:.3g} "
                       f"({refinements} float32 corrections)"), refinements


class MixedImplicitSchurPCGSolver(ImplicitSchurPCGSolver):
    """Inexact LM steps: float32 implicit-Schur PCG, float64 iterative refinement."""

    max_refinements = 4

    def solve(self, jacobian: BAJacobian, residual: np.ndarray,
              per_solve: PerSolveOptions) -> StepSummary:
        """Solve (J^T J + D^2) d = -J^T residual (float64 in and out)."""
        eta, deadline, diagonal = per_solve.eta, per_solve.deadline, per_solve.D
        t0 = time.perf_counter()
        zero = np.zeros(jacobian.shape[1], np.float64)
        prepared = self._prepare(jacobian, residual, diagonal, zero, " (float32)",
                                 np.float32)
        if isinstance(prepared, StepSummary):
            return prepared
        step, preconditioner, operator = prepared
        t1 = time.perf_counter()
        cg = self._cg(operator, step.rhs, preconditioner, eta, deadline)
        if cg.x is None:
            return cg.summary(zero, {"build_s": t1 - t0, "cg": time.perf_counter() - t1})
        b_norm = float(np.linalg.norm(step.rhs.astype(np.float64)))
        with single_threaded_blas():
            d = step.back_substitute(cg.x, operator).astype(np.float64)

        def correct(gradient: np.ndarray, inner_eta: float, cap: int) -> CGResult:
            reduced = _set_gradient(step, operator, gradient.astype(np.float32))
            correction = self._cg(operator, reduced, preconditioner, inner_eta, deadline, cap)
            if correction.x is not None:
                with single_threaded_blas():
                    correction.x = step.back_substitute(correction.x, operator)
            return correction

        t2 = time.perf_counter()
        result, refinements = refine_in_float64(
            jacobian, residual, diagonal, d, b_norm, eta, correct, self.max_refinements,
            cg.iterations, self.max_iterations, deadline)
        result.timings = {"build_s": t1 - t0, "cg": t2 - t1,
                          "refine": time.perf_counter() - t2, "refinements": refinements}
        return result


def _set_gradient(step: SchurStep, operator: ImplicitSchurOperator,
                  gradient: np.ndarray) -> np.ndarray:
    """Make -gradient the step's right-hand side (the matrix is kept); return the reduced
    one, -g_c + W V^-1 g_p = -g_c + Zc (L^-1 g_p), and reset the back-substitution's L^-1 g_p.
    """
    nc = CAMERA_SIZE * step.structure.num_cameras
    g_p = gradient[nc:].reshape(-1, POINT_SIZE)
    scaled = np.einsum("kij,kj->ki", step.point_inverse, g_p)
    step.scaled_gp = scaled
    return operator.camera_sums(scaled.ravel()) - gradient[:nc]

