"""`LSMRSolver`: the LM step by LSMR on the augmented Jacobian A = [J; diag(d)].

The normal equations are never formed (Kenens 2022, section 3.3): scipy's LSMR works on a
LinearOperator for the stacked (m+n) x n matrix, so it needs only J @ v and J.T @ u and
serves any `Jacobian` (general sparse or bundle-adjustment blocks). LSMR's `damp` is one
scalar and cannot carry the per-column LM diagonal, hence the explicit stacking.

Right preconditioning by the block diagonal of A.T A (Kenens 3.3 names the camera and
point blocks as the natural choice; it is also what Ceres' CGNR uses): with L L.T the
Cholesky factor of each 9x9 camera / 3x3 point block (or of each diagonal entry for a
general Jacobian), LSMR solves min |A L^-T y - b| and x = L^-T y. Then every column of
A L^-T has unit norm, so |A L^-T|_F = sqrt(n).

Stopping follows the forcing term eta on the preconditioned normal equations:
|L^-1 A.T (b - A x)| <= eta |L^-1 A.T b|. LSMR's own test is scale-free,
|A.T r_k| <= atol |A|_k |r_k|, with |A|_k its running norm estimate (at most |A|_F in exact
arithmetic) and |r_k| <= |b|; so atol = eta |A.T b| / (|A|_F |b|) stops at or below the
target. Should LSMR stop short of it (its estimates drift in floating point), it restarts
from x with the same rule, within `max_linear_iterations` counted over restarts.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from scipy.sparse.linalg import LinearOperator, lsmr

from ..jacobian import CAMERA_SIZE, POINT_SIZE, BAJacobian, Jacobian, MatrixJacobian
from ..options import SolverOptions
from .base import (
    MAX_ITERATIONS,
    SUCCESS,
    PerSolveOptions,
    StepSolverOptions,
    StepSummary,
    failed,
    past,
)
from .blas import single_threaded_blas

# Restarts are a safety net, not the method: cap them so a stagnating LSMR does not loop.
MAX_RESTARTS = 4
# A BAJacobian is assembled (to_sparse) once per solve: CSR products were measured 4x
# faster than the per-observation block products (Ladybug 49: 1.4 ms against 6 ms per
# J/J.T pair; assembly 28 ms, repaid within ~7 iterations). Above this many nonzeros
# (12 bytes each) the memory is not worth it.
ASSEMBLE_MAX_NONZEROS = 50_000_000
# Observations per chunk when summing the 9x9 camera blocks (81 floats per observation).
CAMERA_BLOCK_CHUNK = 100_000

Apply = Callable[[np.ndarray], np.ndarray]


class _PastDeadline(Exception):
    """Raised by `augmented_operator`'s products once the solve's deadline has passed."""


def augmented_operator(jacobian: Jacobian, diagonal: np.ndarray,
                       precondition: Apply | None = None,
                       precondition_t: Apply | None = None,
                       deadline: float | None = None) -> LinearOperator:
    """[J; diag(d)] @ P as a LinearOperator (P = I by default, else P = L^-T, P.T = L^-1).

    Products run in the Jacobian's dtype; inputs and outputs are float64 so that LSMR's
    vectors and scalar recurrences (norm and condition estimates, which overflow in
    float32) run in double precision. Past `deadline` a product raises `_PastDeadline`:
    scipy's lsmr takes no callback, and its iterations are where a step spends its time.
    """
    m, n = jacobian.shape
    dtype = np.dtype(jacobian.dtype)
    d = diagonal.astype(dtype, copy=False)

    def matvec(v: np.ndarray) -> np.ndarray:
        if past(deadline):
            raise _PastDeadline
        v = np.asarray(v, dtype=dtype).ravel()
        if precondition is not None:
            v = precondition(v)
        out = np.empty(m + n)
        out[:m] = jacobian.matvec(v)
        out[m:] = d * v
        return out

    def rmatvec(u: np.ndarray) -> np.ndarray:
        u = np.asarray(u, dtype=dtype).ravel()
        g = jacobian.rmatvec(u[:m]) + d * u[m:]
        if precondition_t is not None:
            g = precondition_t(g)
        return np.asarray(g, dtype=np.float64)

    return LinearOperator((m + n, n), matvec=matvec, rmatvec=rmatvec, dtype=np.float64)


def _camera_blocks_sq(jacobian: BAJacobian) -> np.ndarray:
    """Sum over observations of C_k.T C_k per camera (n_cameras x 9 x 9), chunked."""
    out = np.zeros((jacobian.num_cameras, CAMERA_SIZE * CAMERA_SIZE))
    flat = np.arange(CAMERA_SIZE * CAMERA_SIZE)
    for s in range(0, len(jacobian.camera_index), CAMERA_BLOCK_CHUNK):
        c = jacobian.camera_blocks[s:s + CAMERA_BLOCK_CHUNK]
        per_obs = np.einsum("kij,kil->kjl", c, c).reshape(len(c), -1)
        idx = (jacobian.camera_index[s:s + CAMERA_BLOCK_CHUNK, None] * flat.size + flat)
        out += np.bincount(idx.ravel(), weights=per_obs.ravel(),
                           minlength=out.size).reshape(out.shape)
    return out.reshape(-1, CAMERA_SIZE, CAMERA_SIZE)


def _point_blocks_sq(jacobian: BAJacobian) -> np.ndarray:
    """Sum over observations of P_k.T P_k per point (n_points x 3 x 3)."""
    p = jacobian.point_blocks
    per_obs = np.einsum("kij,kil->kjl", p, p).reshape(len(p), -1)
    w = POINT_SIZE * POINT_SIZE
    idx = jacobian.point_index[:, None] * w + np.arange(w)
    out = np.bincount(idx.ravel(), weights=per_obs.ravel(), minlength=jacobian.num_points * w)
    return out.reshape(-1, POINT_SIZE, POINT_SIZE)


def _inverse_factors(blocks: np.ndarray, diagonal_sq: np.ndarray) -> np.ndarray | None:
    """L^-1 for L L.T = block + diag(d^2), batched; None if a block is not positive."""
    k = blocks.shape[1]
    blocks = blocks + diagonal_sq.reshape(-1, k)[:, :, None] * np.eye(k)
    try:
        factors = np.linalg.cholesky(blocks)
    except np.linalg.LinAlgError:
        return None
    return np.linalg.inv(factors)


def preconditioner(jacobian: Jacobian, original: Jacobian, diagonal: np.ndarray
                   ) -> tuple[Apply, Apply]:
    """(v -> L^-T v, g -> L^-1 g): block Jacobi for a BAJacobian, Jacobi otherwise."""
    dtype = np.dtype(jacobian.dtype)
    d_sq = np.square(diagonal, dtype=np.float64)
    if isinstance(original, BAJacobian):
        c = original.num_camera_params
        cams = _inverse_factors(_camera_blocks_sq(original), d_sq[:c])
        pts = _inverse_factors(_point_blocks_sq(original), d_sq[c:])
        if cams is not None and pts is not None:
            cams, pts = cams.astype(dtype), pts.astype(dtype)

            def apply(v: np.ndarray, subscripts: str) -> np.ndarray:
                out = np.empty_like(v)
                out[:c] = np.einsum(subscripts, cams, v[:c].reshape(-1, CAMERA_SIZE)).ravel()
                out[c:] = np.einsum(subscripts, pts, v[c:].reshape(-1, POINT_SIZE)).ravel()
                return out

            return (lambda v: apply(v, "kji,kj->ki")), (lambda g: apply(g, "kij,kj->ki"))
    norms = np.sqrt(jacobian.column_norms_sq().astype(np.float64) + d_sq)
    scale = (1.0 / np.where(norms > 0, norms, 1.0)).astype(dtype)
    return (lambda v: scale * v), (lambda g: scale * g)


class LSMRSolver:
    """Inexact LM steps by block-Jacobi preconditioned LSMR, stopped by the forcing term."""

    name = "lsmr"

    def __init__(self, options: StepSolverOptions | SolverOptions | None = None) -> None:
        self.options = StepSolverOptions.of(options)
        self.max_iterations = self.options.max_linear_iterations

    def solve(self, jacobian: Jacobian, residual: np.ndarray,
              per_solve: PerSolveOptions) -> StepSummary:
        """Approximately solve (J.T J + diag(d)^2) x = -J.T r to relative residual eta
        The solve's `deadline` interrupts LSMR; its iterate is lost (scipy's lsmr keeps
        it), so a step cut short is an unsuccessful one and the LM stops at its time
        limit with the last accepted solution."""
        diagonal, eta, deadline = per_solve.D, per_solve.eta, per_solve.deadline
        m, n = jacobian.shape
        dtype = np.dtype(jacobian.dtype)
        products = _assembled(jacobian)
        precondition, precondition_t = preconditioner(products, jacobian, diagonal)
        operator = augmented_operator(products, diagonal, precondition, precondition_t,
                                      deadline)
        b = np.zeros(m + n)
        b[:m] = -residual
        target = eta * float(np.linalg.norm(operator.rmatvec(b)))
        norm_a = float(np.sqrt(n))
        y = np.zeros(n)
        normr, normar, total, istop = float(np.linalg.norm(b)), np.inf, 0, 0
        with single_threaded_blas():
            for _ in range(MAX_RESTARTS):
                if normr == 0.0 or target == 0.0:
                    break
                atol = min(eta, target / (norm_a * normr))
                try:
                    out = lsmr(operator, b, atol=atol, btol=0.0, conlim=0.0,
                               maxiter=self.max_iterations - total, x0=y if total else None)
                except _PastDeadline:
                    return failed(np.zeros(n, dtype), "lsmr: stopped at the solve's time "
                                  "limit", iterations=max(total, 1))
                y, istop, itn, normr, normar = out[0], out[1], out[2], out[3], out[4]
                total += itn
                if normar <= target or total >= self.max_iterations or istop in (0, 4, 5, 6):
                    break
        step = precondition(y.astype(dtype)).astype(dtype, copy=False)
        if not np.all(np.isfinite(step)):
            return failed(step, "lsmr: the step is not finite", iterations=total)
        reached = normar <= target or target == 0.0
        message = "" if reached else (
            f"lsmr: relative normal-equations residual {eta * normar / target:.2e}"
            f" > eta {eta:.2e} after {total} iterations (istop {istop})")
        return StepSummary(step, iterations=max(total, 1),
                           termination=SUCCESS if reached else MAX_ITERATIONS, message=message,
                           relative_residual=eta * normar / target if target else 0.0)


def _assembled(jacobian: Jacobian) -> Jacobian:
    """A BAJacobian as a CSR MatrixJacobian when within budget; others unchanged."""
    if not isinstance(jacobian, BAJacobian):
        return jacobian
    if jacobian.camera_blocks.size + jacobian.point_blocks.size > ASSEMBLE_MAX_NONZEROS:
        return jacobian
    return MatrixJacobian(jacobian.to_sparse())
