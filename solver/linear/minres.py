"""`MinresSolver`: the LM step by MINRES on the symmetric augmented (saddle-point) system.

The step d minimizing |J d + r|^2 + |D d|^2 solves, with y = -(r + J d) (Kenens 2022,
section 3.4, eq. 3.15, with the LM diagonal D in place of lambda I):

    A [y; d] = [[I, J], [J^T, -D^2]] [y; d] = [-r; 0].

A is symmetric indefinite, and its condition number grows like kappa(J), not like the
kappa(J)^2 of the normal equations (J^T J + D^2) d = -J^T r. MINRES starts from
[y; d] = [-r; 0], so it solves A [dy; d] = [0; J^T r] for the correction: its residual
starts at [0; J^T r], the gradient, and the forcing term is relative to it.

MINRES needs a symmetric positive definite preconditioner. A = L diag(I, -H) L^T with
H = J^T J + D^2, so the absolute value of that block diagonal, P = diag(I, H~), with H~
an SPD approximation of H, is the natural one (Kenens' regularised LBL^T, at its block
level): `preconditioners.AugmentedBlockJacobiPreconditioner` (H~ = the camera and point
blocks of H) or `preconditioners.AugmentedSchurPreconditioner` (H~ = the block LDL^T of H
with the reduced camera system S replaced by its 9x9 diagonal blocks). With H~ = H the
preconditioned A has its eigenvalues in [-1, (1-sqrt 5)/2] and [1, (1+sqrt 5)/2].

Stopping: |A z - rhs|_{P^-1} <= eta FORCING_FACTOR |J^T r|_{H~^-1} (MINRES' own
recurrence estimate phibar, monotone), after at least `min_linear_iterations`, within
`max_linear_iterations` or until the deadline (the iterate reached is returned). With
e = [e1; e2] that residual, the normal-equations residual is e2 - J^T e1, so in the
H~^-1 norm it is at most (1 + |H~^-1/2 J^T|) times MINRES' residual: a constant near 2
for these preconditioners.

Vectors live in the Jacobian's dtype (float32 or float64); dot products accumulate in
float64 (`base.dot64`) and the scalar recurrences are Python floats. A BAJacobian is
assembled as two CSR matrices (camera and point columns) once per step: its products and
the Schur preconditioner's W products read them.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
import scipy.sparse as sp

from ..jacobian import CAMERA_SIZE, POINT_SIZE, BAJacobian, Jacobian
from ..options import SolverOptions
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
    past,
    time_limit_message,
)
from .blas import single_threaded_blas
from .preconditioners import AugmentedBlockJacobiPreconditioner, AugmentedSchurPreconditioner

# The default preconditioner of BA problems (general ones get the Jacobi one):
# measured in docs/architecture.md ("Step solvers").
DEFAULT_PRECONDITIONER = "schur"
PRECONDITIONERS = ("schur", "block_jacobi")
# MINRES stops at eta * FORCING_FACTOR: its iterates minimize the residual, not the LM
# model, so at the pcg/lsmr forcing term (eta = 0.1) its steps decrease the model less
# and the LM stalled early (docs/precision.md, "Conditioning": 6.9e-4 above C* on the
# far-points problem, against 2.8e-6 with a tenth of eta).
FORCING_FACTOR = 0.1

Apply = Callable[[np.ndarray], np.ndarray]


@dataclass
class MinresResult:
    """One MINRES solve: x, iterations, termination, message, relative residual
    |A x - b|_{M} / |b|_{M} (M the preconditioner) and |b|_{M}."""

    x: Any
    iterations: int
    termination: str
    message: str
    relative_residual: float
    rhs_norm: float


class MinresVectors(Protocol):
    """The vector operations of one preconditioned MINRES solve of A x = b (A symmetric,
    M SPD); the backend holds the vectors x, v, y, r1, r2, w, w1 and does the vector work,
    the loop holds only scalars (as `cg.CGVectors` for CG)."""

    dtype: np.dtype

    def start(self) -> float:
        """x, w, w1 <- 0; r1, r2 <- b; y <- M b; return b.y."""

    def lanczos(self, scale: float, shift: float) -> float:
        """v <- scale y; y <- A v - shift r1 (no subtraction when shift is 0); return v.y."""

    def orthogonalize(self, coefficient: float) -> float:
        """y -= coefficient r2; (r1, r2) <- (r2, y); y <- M r2; return r2.y."""

    def update(self, oldeps: float, delta: float, gamma: float, phi: float) -> None:
        """w1 <- (v - oldeps w1 - delta w) / gamma; (w, w1) <- (w1, w); x += phi w."""

    def solution(self) -> Any:
        """x (an array, or the backend's handle of it)."""


class HostMinresVectors:
    """`MinresVectors` on host arrays of b's dtype: A and M callables; dot products
    accumulate in float64 (`base.dot64`)."""

    def __init__(self, operator: Apply, precondition: Apply, b: np.ndarray) -> None:
        self.operator, self.precondition, self.b = operator, precondition, b
        self.dtype = b.dtype
        self.x = self.w = self.w1 = self.v = self.y = self.r1 = self.r2 = b

    def start(self) -> float:
        b = self.b
        self.x = np.zeros_like(b)
        self.r1 = b.copy()
        self.y = self.precondition(self.r1)
        self.r2 = self.r1.copy()
        self.w = np.zeros_like(b)
        self.w1 = np.zeros_like(b)
        return dot64(self.r1, self.y)

    def lanczos(self, scale: float, shift: float) -> float:
        real = self.dtype.type
        self.v = self.y * real(scale)
        self.y = self.operator(self.v)
        if shift:
            self.y -= real(shift) * self.r1
        return dot64(self.v, self.y)

    def orthogonalize(self, coefficient: float) -> float:
        self.y -= self.dtype.type(coefficient) * self.r2
        self.r1, self.r2 = self.r2, self.y
        self.y = self.precondition(self.r2)
        return dot64(self.r2, self.y)

    def update(self, oldeps: float, delta: float, gamma: float, phi: float) -> None:
        real, w1 = self.dtype.type, self.w1
        w1 *= real(-oldeps)
        w1 -= real(delta) * self.w
        w1 += self.v
        w1 *= real(1.0 / gamma)
        self.w, self.w1 = w1, self.w
        self.x += real(phi) * self.w

    def solution(self) -> np.ndarray:
        return self.x


def minres(operator: Apply, precondition: Apply, b: np.ndarray, eta: float,
           min_iterations: int, cap: int, deadline: float | None = None) -> MinresResult:
    """Preconditioned MINRES (`minres_loop`) on host arrays: A x = b from x = 0, A =
    `operator` symmetric, M = `precondition` SPD."""
    return minres_loop(HostMinresVectors(operator, precondition, b), eta, min_iterations,
                       cap, deadline)


def minres_loop(vectors: MinresVectors, eta: float, min_iterations: int, cap: int,
                deadline: float | None = None) -> MinresResult:
    """Preconditioned MINRES (Paige and Saunders 1975; the recurrences of scipy's and
    Choi's minres) on the backend's symmetric A x = b from x = 0, M SPD.

    Stops when the M-norm residual estimate phibar <= eta |b|_M after at least
    `min_iterations`, at `cap` iterations, at the deadline, or on an exact solve (the
    Lanczos process ends: beta = 0)."""
    beta1_sq = vectors.start()
    if beta1_sq < 0 or not math.isfinite(beta1_sq):
        return MinresResult(vectors.solution(), 0, FAILURE,
                            "the preconditioner is not positive definite", math.nan, math.nan)
    beta1 = math.sqrt(beta1_sq)
    if beta1 == 0.0:
        return MinresResult(vectors.solution(), 0, SUCCESS, "zero right-hand side", 0.0, 0.0)
    tolerance = eta * beta1
    oldb, beta, dbar, epsln, phibar, cs, sn = 0.0, beta1, 0.0, 0.0, beta1, -1.0, 0.0
    tiny = float(np.finfo(vectors.dtype).eps) * beta1
    for iteration in range(1, cap + 1):
        alfa = vectors.lanczos(1.0 / beta, beta / oldb if iteration >= 2 else 0.0)
        oldb = beta
        beta_sq = vectors.orthogonalize(alfa / beta)
        if beta_sq < 0 or not math.isfinite(beta_sq):
            return MinresResult(vectors.solution(), iteration, FAILURE, "the preconditioner "
                                "is not positive definite (r.M r < 0 in MINRES)",
                                phibar / beta1, beta1)
        beta = math.sqrt(beta_sq)
        # The QR factorization of the Lanczos tridiagonal, one plane rotation a step.
        oldeps = epsln
        delta = cs * dbar + sn * alfa
        gbar = sn * dbar - cs * alfa
        epsln = sn * beta
        dbar = -cs * beta
        gamma = max(math.hypot(gbar, beta), tiny)
        cs, sn = gbar / gamma, beta / gamma
        phi = cs * phibar
        phibar = sn * phibar
        vectors.update(oldeps, delta, gamma, phi)
        relative = phibar / beta1
        if beta == 0.0 or (iteration >= min_iterations and phibar <= tolerance):
            return MinresResult(vectors.solution(), iteration, SUCCESS,
                                f"converged: relative residual {relative:.3g}", relative, beta1)
        if past(deadline):
            return MinresResult(vectors.solution(), iteration, TIME_LIMIT,
                                time_limit_message(iteration, relative), relative, beta1)
    return MinresResult(vectors.solution(), cap, MAX_ITERATIONS,
                        f"reached {cap} iterations: relative residual {phibar / beta1:.3g}",
                        phibar / beta1, beta1)


class MinresSolver:
    """Inexact LM steps by MINRES on the augmented system, block-diagonal preconditioned."""

    name = "minres"

    def __init__(self, options: StepSolverOptions | SolverOptions | None = None,
                 preconditioner: str = DEFAULT_PRECONDITIONER) -> None:
        if preconditioner not in PRECONDITIONERS:
            raise ValueError(f"minres preconditioner must be one of {PRECONDITIONERS}, not "
                             f"{preconditioner!r}")
        self.options = StepSolverOptions.of(options)
        self.preconditioner = preconditioner
        self.max_iterations = self.options.max_iterations

    def solve(self, jacobian: Jacobian, residual: np.ndarray,
              per_solve: PerSolveOptions) -> StepSummary:
        """Solve (J^T J + D^2) d = -J^T r through the augmented system, to eta."""
        t0 = time.perf_counter()
        m, n = jacobian.shape
        dtype = np.dtype(jacobian.dtype)
        zero = np.zeros(n, dtype)
        split = SplitJacobian.of(jacobian)
        d = np.asarray(per_solve.D, dtype=np.float64)
        if isinstance(jacobian, BAJacobian) and self.preconditioner == "schur":
            block = AugmentedSchurPreconditioner(dtype)
            ok = block.update(jacobian, split, d)
            if not ok:  # S~ not positive definite: the camera/point blocks still are
                block = AugmentedBlockJacobiPreconditioner(dtype)
                ok = block.update(jacobian, d)
        else:
            block = AugmentedBlockJacobiPreconditioner(dtype)
            ok = block.update(jacobian, d)
        if not ok:
            return failed(zero, "minres: a block of J^T J + D^2 is not positive definite",
                          iterations=0)
        d_sq = np.square(d).astype(dtype)

        def operator(z: np.ndarray) -> np.ndarray:
            out = np.empty_like(z)
            out[:m] = split.matvec(z[m:])
            out[:m] += z[:m]
            out[m:] = split.rmatvec(z[:m])
            out[m:] -= d_sq * z[m:]
            return out

        def precondition(z: np.ndarray) -> np.ndarray:
            out = np.empty_like(z)
            out[:m] = z[:m]
            out[m:] = block.apply(z[m:])
            return out

        rhs = np.zeros(m + n, dtype)
        rhs[m:] = split.rmatvec(np.asarray(residual, dtype=dtype))
        t1 = time.perf_counter()
        with single_threaded_blas():
            result = minres(operator, precondition, rhs, per_solve.eta * FORCING_FACTOR,
                            self.options.min_linear_iterations, self.max_iterations,
                            per_solve.deadline)
        timings = {"build_s": t1 - t0, "minres": time.perf_counter() - t1}
        step = result.x[m:].copy()
        if result.termination != FAILURE and not np.all(np.isfinite(step)):
            return failed(zero, "minres: the step is not finite", iterations=result.iterations)
        if result.termination == FAILURE:
            return failed(zero, f"minres: {result.message}", iterations=max(result.iterations, 1))
        return StepSummary(step, iterations=max(result.iterations, 1),
                           termination=result.termination, message=result.message,
                           relative_residual=result.relative_residual,
                           rhs_norm=result.rhs_norm, timings=timings)


class SplitJacobian:
    """J as CSR matrices for a BAJacobian: J and J^T for the products, and its camera and
    point columns for the Schur preconditioner's W products; any other Jacobian's own
    products otherwise. J^T is stored as CSR too, so that both products are row-wise."""

    def __init__(self, jacobian: Jacobian) -> None:
        self.jacobian = jacobian
        self.camera: sp.csr_matrix | None = None
        self.point: sp.csr_matrix | None = None
        self.num_camera_params = 0
        self._full: sp.csr_matrix | None = None
        self._full_t: sp.csr_matrix | None = None
        if isinstance(jacobian, BAJacobian):
            self.camera, self.point = camera_csr(jacobian), point_csr(jacobian)
            self.num_camera_params = jacobian.num_camera_params
            self._full = sp.hstack([self.camera, self.point], format="csr")
            self._full_t = self._full.T.tocsr()

    @classmethod
    def of(cls, jacobian: Jacobian) -> SplitJacobian:
        return cls(jacobian)

    def matvec(self, x: np.ndarray) -> np.ndarray:
        """J x."""
        return self.jacobian.matvec(x) if self._full is None else self._full @ x

    def rmatvec(self, y: np.ndarray) -> np.ndarray:
        """J^T y."""
        return self.jacobian.rmatvec(y) if self._full_t is None else self._full_t @ y


def camera_csr(jacobian: BAJacobian) -> sp.csr_matrix:
    """The camera columns of a BAJacobian as CSR (2 nobs x 9 n_cameras), no sorting."""
    nobs = len(jacobian.camera_index)
    cols = (CAMERA_SIZE * jacobian.camera_index[:, None, None]
            + np.arange(CAMERA_SIZE)).astype(np.int32)
    return _rows_csr(jacobian.camera_blocks, np.broadcast_to(cols, (nobs, 2, CAMERA_SIZE)),
                     CAMERA_SIZE, jacobian.num_camera_params)


def point_csr(jacobian: BAJacobian) -> sp.csr_matrix:
    """The point columns of a BAJacobian as CSR (2 nobs x 3 n_points)."""
    nobs = len(jacobian.point_index)
    cols = (POINT_SIZE * jacobian.point_index[:, None, None]
            + np.arange(POINT_SIZE)).astype(np.int32)
    return _rows_csr(jacobian.point_blocks, np.broadcast_to(cols, (nobs, 2, POINT_SIZE)),
                     POINT_SIZE, POINT_SIZE * jacobian.num_points)


def _rows_csr(blocks: np.ndarray, cols: np.ndarray, width: int, ncols: int) -> sp.csr_matrix:
    rows = 2 * len(blocks)
    indptr = np.arange(0, rows * width + 1, width, dtype=np.int32)
    return sp.csr_matrix((blocks.reshape(-1), cols.reshape(-1), indptr), shape=(rows, ncols))
