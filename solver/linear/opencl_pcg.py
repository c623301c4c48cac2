"""`pcg` on an OpenCL device: the implicit-Schur PCG of `pcg.py`, every vector on the device.

Per LM step the damping is uploaded once, and the residual and Jacobian blocks only when
they are on the host (a `BAJacobian`; the OpenCL evaluator's `DeviceJacobian` and the
residual it attached are read in place); the point elimination, Zt, U + D^2, the Schur-
Jacobi preconditioner and the reduced right-hand side are built by kernels
(`solver.backends.opencl_schur`); each CG iteration is five kernel launches (the point and
camera products, the latter also giving p^T S p by camera; one fused update of x, r, z = M
r with r.r and r.z; the p update) and two sums of partials, with three scalars read back;
dot products sum in acc_real. The loop is the numpy pcg's (`cg.conjugate_gradients`), over
the device operations of `DeviceCGVectors`; so is the stopping rule: |S x - b| <= eta |b|
after at least min_linear_iterations, or max_linear_iterations. The arithmetic type is the
Jacobian's (float64 needs cl_khr_fp64).
"""

from __future__ import annotations

import time

import numpy as np

from ..backends.device_jacobian import DeviceJacobian
from ..backends.opencl import get_context
from ..backends.opencl_schur import DeviceSchurStep, DeviceSchurStructure
from ..jacobian import CAMERA_SIZE, BAJacobian
from ..options import SolverOptions
from .base import PerSolveOptions, StepSolverOptions, StepSummary, failed
from .cg import CGResult, conjugate_gradients
from .mixed_pcg import refine_in_float64
from .preconditioners import DeviceSchurJacobiPreconditioner


class DeviceCGVectors:
    """`cg.CGVectors` on a step's device buffers x, res, z, p, q: each operation is one or
    two kernel launches and at most two scalars read back. The update is one fused kernel
    (x, r, z = M r with r.r and r.z), which applies the Schur-Jacobi M of buffer "m"."""

    def __init__(self, step: DeviceSchurStep,
                 preconditioner: DeviceSchurJacobiPreconditioner) -> None:
        self.step, self.st, self.preconditioner = step, step.st, preconditioner
        self.n = CAMERA_SIZE * step.st.num_cameras

    def rhs_dot(self) -> float:
        st = self.st
        st.zero("x", self.n)
        st.dot("b", "b", self.n, 0)
        return st.read_scalars(1)[0]

    def start(self) -> float:
        st = self.st
        st.copy("b", "res", self.n)
        self.preconditioner.apply("res", "z")
        st.copy("z", "p", self.n)
        st.dot("res", "z", self.n, 0)
        return st.read_scalars(1)[0]

    def matvec(self) -> float:
        st = self.st
        self.step.apply("p", "q")
        st.sum_partials("xy", st.num_cameras, 1, 0)
        return st.read_scalars(1)[0]

    def update(self, alpha: float) -> tuple[float, float]:
        self.st.cg_update(alpha)
        rr, rz = self.st.read_scalars(2)
        return rr, rz

    def update_direction(self, beta: float) -> None:
        st = self.st
        st.run("update_p", self.n, st.real(beta), st.buffers["z"], st.buffers["p"])

    def solution(self) -> str:
        return "x"


class OpenCLSchurPCGSolver:
    """Inexact LM steps by preconditioned CG on the implicit Schur complement, on OpenCL."""

    name = "pcg"

    def __init__(self, camera_index: np.ndarray, point_index: np.ndarray, num_cameras: int,
                 num_points: int, options: StepSolverOptions | SolverOptions) -> None:
        self.options = options = StepSolverOptions.of(options)
        self.context = get_context(options.device)
        self.device_name = self.context.name
        self._args = (camera_index, point_index, num_cameras, num_points)
        self._structures: dict[tuple[np.dtype, ...], DeviceSchurStructure] = {}
        self.max_iterations = options.max_iterations
        self.structure(self.device_dtype, self.jacobian_dtype, self.residual_dtype)

    @property
    def device_dtype(self) -> np.dtype:
        """The arithmetic type the device structure is first built for."""
        return np.dtype(np.float32 if self.options.precision == "float32" else np.float64)

    @property
    def jacobian_dtype(self) -> np.dtype:
        """The type of the Jacobian blocks its steps are given (the evaluator's)."""
        return self.device_dtype

    @property
    def residual_dtype(self) -> np.dtype:
        """The type of the residuals its steps are given (the evaluator's)."""
        return self.jacobian_dtype

    def structure(self, dtype: np.dtype, jacobian_dtype: np.dtype | None = None,
                  residual_dtype: np.dtype | None = None) -> DeviceSchurStructure:
        """The device structure for `dtype` steps of Jacobians with `jacobian_dtype` blocks
        (`dtype` by default) and `residual_dtype` residuals (`jacobian_dtype` by default),
        built (and its kernels compiled) once."""
        blocks = np.dtype(dtype if jacobian_dtype is None else jacobian_dtype)
        key = (np.dtype(dtype), blocks,
               np.dtype(blocks if residual_dtype is None else residual_dtype))
        if key not in self._structures:
            self._structures[key] = DeviceSchurStructure(
                self.context, *self._args, key[0], jacobian_dtype=key[1],
                residual_dtype=key[2])
        return self._structures[key]

    def solve(self, jacobian: BAJacobian | DeviceJacobian, residual: np.ndarray,
              per_solve: PerSolveOptions) -> StepSummary:
        """Solve (J^T J + D^2) d = -J^T residual to relative residual eta (CG stops at the
        deadline with its iterate)."""
        t0 = time.perf_counter()
        zero = np.zeros(jacobian.shape[1], jacobian.dtype)
        prepared = self._prepare(self.structure(jacobian.dtype), jacobian, residual,
                                 per_solve.D, zero)
        if isinstance(prepared, StepSummary):
            return prepared
        step, preconditioner = prepared
        t1 = time.perf_counter()
        cg = self._cg(step, preconditioner, per_solve.eta, per_solve.deadline)
        t2 = time.perf_counter()
        timings = {"build_s": t1 - t0, "cg": t2 - t1}
        if not cg.ok:
            return cg.summary(zero, timings)
        full = step.back_substitute("x").astype(jacobian.dtype, copy=False)
        timings["back_substitute"] = time.perf_counter() - t2
        return cg.summary(full, timings)

    def _prepare(self, structure: DeviceSchurStructure, jacobian: BAJacobian | DeviceJacobian,
                 residual: np.ndarray, diagonal: np.ndarray, zero: np.ndarray, note: str = ""
                 ) -> tuple[DeviceSchurStep, DeviceSchurJacobiPreconditioner] | StepSummary:
        """The step's device system (on `structure`) and its preconditioner, or the failed
        result."""
        step = DeviceSchurStep(structure, jacobian, residual, diagonal)
        if not step.points_ok:
            return failed(zero, f"{step.num_bad_points} point blocks of J^T J + D^2 are not "
                          f"positive definite{note}", iterations=0)
        preconditioner = DeviceSchurJacobiPreconditioner()
        if not preconditioner.update(step):
            return failed(zero, "Schur-Jacobi preconditioner: a diagonal block of S is not "
                          f"positive definite{note}", iterations=0)
        return step, preconditioner

    def _cg(self, step: DeviceSchurStep, preconditioner: DeviceSchurJacobiPreconditioner,
            eta: float, deadline: float | None = None, cap: int | None = None) -> CGResult:
        """PCG (`cg.conjugate_gradients`) on S x = b in the device buffers x, res, z, p, q,
        in at most `cap` iterations (default `max_iterations`); its x is the buffer's name
        ("x")."""
        return conjugate_gradients(DeviceCGVectors(step, preconditioner), eta,
                                   self.options.min_linear_iterations,
                                   cap or self.max_iterations, deadline)


class MixedPrecisionPCGSolver(OpenCLSchurPCGSolver):
    """float32 Schur/PCG on the device for float64 residuals, refined in float64.

    The Jacobian, Schur products and CG run in float32: the OpenCL evaluator stores the
    blocks in float32 beside the float64 residual (`precision.jacobian_block_dtype`), and
    the step's kernels read them and the residual in place (a host `BAJacobian`'s float64
    blocks are uploaded and rounded as they are read), so no float32 copy of J is made;
    the step is then checked in
    float64 against the full normal equations, (J^T J + D^2) d = -J^T r (by the
    Jacobian's own products: kernels for a DeviceJacobian), and
    corrected by float32 solves of the same system with the float64 residual as
    right-hand side (iterative refinement) until |residual| <= eta |b|: with exact point
    back-substitution that residual is the reduced one, b - S d_c, so this is the float64
    pcg's forcing rule (|b| from the device, good to float32 accuracy). At most
    `max_refinements` corrections.
    """

    max_refinements = 4

    @property
    def device_dtype(self) -> np.dtype:
        return np.dtype(np.float32)

    @property
    def jacobian_dtype(self) -> np.dtype:
        """float32 blocks (`precision.jacobian_block_dtype`); host Jacobians' are float64."""
        return np.dtype(np.float32)

    @property
    def residual_dtype(self) -> np.dtype:
        return np.dtype(np.float64)

    def solve(self, jacobian: BAJacobian | DeviceJacobian, residual: np.ndarray,
              per_solve: PerSolveOptions) -> StepSummary:
        """Solve (J^T J + D^2) d = -J^T residual (float64 in and out)."""
        eta, deadline, diagonal = per_solve.eta, per_solve.deadline, per_solve.D
        t0 = time.perf_counter()
        zero = np.zeros(jacobian.shape[1], np.float64)
        structure = self.structure(np.float32, getattr(jacobian, "block_dtype", jacobian.dtype),
                                   jacobian.dtype)
        prepared = self._prepare(structure, jacobian, residual, diagonal, zero, " (float32)")
        if isinstance(prepared, StepSummary):
            return prepared
        step, preconditioner = prepared
        t1 = time.perf_counter()
        cg = self._cg(step, preconditioner, eta, deadline)
        if not cg.ok:
            return cg.summary(zero, {"build_s": t1 - t0, "cg": time.perf_counter() - t1})
        d = step.back_substitute("x").astype(np.float64)

        def correct(gradient: np.ndarray, inner_eta: float, cap: int) -> CGResult:
            step.set_gradient(gradient)
            correction = self._cg(step, preconditioner, inner_eta, deadline, cap)
            correction.x = step.back_substitute("x") if correction.ok else None
            return correction

        t2 = time.perf_counter()
        result, refinements = refine_in_float64(
            jacobian, residual, diagonal, d, cg.rhs_norm, eta, correct, self.max_refinements,
            cg.iterations, self.max_iterations, deadline)
        result.timings = {"build_s": t1 - t0, "cg": t2 - t1,
                          "refine": time.perf_counter() - t2, "refinements": refinements}
        return result
