"""`ModelSchurSolver`: LM steps for problems whose cameras share intrinsics (`ModelJacobian`).

The parameters are [camera side | points]: the camera side is every image's pose (6) and
every camera's intrinsics (k each), and an intrinsics block couples all the images of its
camera. The points are eliminated with batched 3x3 inverses; the reduced system over the
camera side,

    S = U + Dc^2 - W V^-1 W^T,   U = A^T A,  W = A^T B,  V = B^T B + Dp^2 (3x3 blocks),

(A, B the Jacobian's camera-side and point columns) is summed block by block over pairs of
co-observing images (`solver.linear.model_pairs`: compiled kernels, or their numpy
reference with cpu_kernels="numpy") and factored by dense Cholesky (LAPACK) when it is
small, by CHOLMOD (supernodal, lower half) otherwise. The points follow by
back-substitution, dp = -V^-1 (B^T r + W^T dc).
"""

from __future__ import annotations

import time
import warnings

import numpy as np
import scipy.linalg
import scipy.sparse as sp

from ..backends.compiled import use_compiled
from ..errors import SolverError
from ..options import SolverOptions
from ..parallel import resolve_threads
from .base import PerSolveOptions, StepSolverOptions, StepSummary, failed
from .blas import blas_controller, factorization_blas
from .model_pairs import ModelPairs

# linear_solver="auto": dense Cholesky of S up to this many camera-side parameters, and up
# to the second number (S then takes 128 MB) where at least AUTO_DENSE_MIN_FILL of S's
# image-pair blocks are there (most images see common points): CHOLMOD on a full S costs
# 2-3x LAPACK's dense factorization (300 images: 0.18 s against 0.07 s a step).
AUTO_DENSE_MAX_PARAMETERS = 1500
AUTO_FILLED_DENSE_MAX_PARAMETERS = 4000
AUTO_DENSE_MIN_FILL = 0.5
NAMES = ("auto", "dense_schur", "cholmod")


class ModelSchurSolver:
    """Exact LM steps through the reduced [poses | shared intrinsics] system."""

    def __init__(self, num_camera_parameters: int, point_index: np.ndarray, num_points: int,
                 options: StepSolverOptions | SolverOptions | None = None) -> None:
        options = StepSolverOptions.of(options)
        if options.linear_solver not in NAMES:
            raise SolverError(
                f"linear_solver={options.linear_solver!r} does not run camera models with "
                f"shared intrinsics: use {', '.join(map(repr, NAMES))}")
        self.dense = (options.linear_solver == "dense_schur" or (
            options.linear_solver == "auto"
            and num_camera_parameters <= AUTO_DENSE_MAX_PARAMETERS))
        self.name = "dense_schur" if self.dense else "cholmod"
        # Dense or CHOLMOD is chosen at the first step, from how full S is.
        self._by_fill = (options.linear_solver == "auto" and not self.dense
                         and num_camera_parameters <= AUTO_FILLED_DENSE_MAX_PARAMETERS)
        self.ordering = options.ordering
        self.nc = int(num_camera_parameters)
        self.num_points = int(num_points)
        nobs = len(point_index)
        self._point_index = np.asarray(point_index)
        # Sums per-observation rows by point (m x nobs).
        self._by_point = sp.csr_matrix(
            (np.ones(nobs), (np.asarray(point_index), np.arange(nobs))),
            shape=(self.num_points, nobs))
        self.compiled = use_compiled(options.cpu_kernels)
        self.threads = resolve_threads(options.num_threads)
        # Built at the first step, from the Jacobian's pattern (fixed for the solve).
        self._pairs: ModelPairs | None = None
        if not self.dense:
            import sksparse.cholmod  # noqa: F401 - fail here, not in the first step
        # The libraries just loaded may bring their own BLAS: look again (as factory does).
        blas_controller.cache_clear()
        self._blas = factorization_blas(self.nc // 9)

    def solve(self, jacobian, residual: np.ndarray,
              per_solve: PerSolveOptions) -> StepSummary:
        """Solve (J^T J + D^2) d = -J^T residual (exact: eta and the deadline unused).

        With V = C C^T per point and B~ = B C^-T (row by row), Zt_k = B~_k^T Jc_k gives
        W V^-1 W^T as the sum of Zt_a^T Zt_b over pairs of one point's observations, and
        the right-hand side's W V^-1 B^T r as A^T (B~ C^-1 B^T r): W is never formed."""
        t0 = time.perf_counter()
        a, b = jacobian.camera_side, jacobian.points
        nc, m = self.nc, self.num_points
        n = nc + 3 * m
        d2 = np.asarray(per_solve.D, dtype=np.float64) ** 2
        blocks = jacobian.point_blocks                       # nobs x 2 x 3
        v = (self._by_point @ np.einsum("kri,krj->kij", blocks, blocks).reshape(-1, 9)
             ).reshape(m, 3, 3)
        v[:, [0, 1, 2], [0, 1, 2]] += d2[nc:].reshape(m, 3)
        try:
            c_inv = np.linalg.inv(np.linalg.cholesky(v))     # C^-1, lower triangular
        except np.linalg.LinAlgError:
            return failed(np.zeros(n), "a point block of J^T J + D^2 is not positive definite")
        if self._pairs is None:
            self._pairs = ModelPairs(a, self._point_index, m,
                                     None if self._by_fill else self.dense, self.compiled,
                                     self.threads, AUTO_DENSE_MIN_FILL)
            self.dense = self._pairs.dense
            self.name = "dense_schur" if self.dense else "cholmod"
        pairs = self._pairs
        rows = np.matmul(blocks, c_inv[self._point_index].transpose(0, 2, 1))  # B~
        jc = pairs.camera_blocks(a.data)                     # nobs x 2 x w
        g_p = (b.T @ residual).reshape(m, 3)
        z = np.einsum("kij,kj->ki", c_inv, g_p)              # C^-1 B^T r
        rhs = a.T @ (np.einsum("krj,kj->kr", rows, z[self._point_index]).ravel() - residual)
        s = pairs.reduced(jc, rows, d2[:nc])
        t1 = time.perf_counter()
        with self._blas():
            dc = self._solve_reduced(s, rhs)
        if isinstance(dc, str):
            return failed(np.zeros(n), dc)
        t2 = time.perf_counter()
        y = g_p + (b.T @ (a @ dc)).reshape(m, 3)
        dp = -np.einsum("kji,kj->ki", c_inv, np.einsum("kij,kj->ki", c_inv, y)).ravel()
        step = np.concatenate([dc, dp])
        if not np.all(np.isfinite(step)):
            return failed(np.zeros(n), "the reduced system gave a non-finite step")
        return StepSummary(step, iterations=1, timings={
            "eliminate": t1 - t0, "factorize_solve": t2 - t1,
            "back_substitute": time.perf_counter() - t2})

    def _solve_reduced(self, s: np.ndarray, rhs: np.ndarray) -> np.ndarray | str:
        """S dc = rhs from S's lower triangle (`ModelPairs.reduced`), or a message saying why
        S could not be factored."""
        if self.dense:
            # In place: S's C-order lower triangle is the upper one of its Fortran-order
            # transpose, which LAPACK factors without a copy.
            try:
                factor = scipy.linalg.cho_factor(s.T, lower=False, overwrite_a=True,
                                                 check_finite=False)
            except (np.linalg.LinAlgError, scipy.linalg.LinAlgError):
                return "the reduced camera system is not positive definite"
            return scipy.linalg.cho_solve(factor, rhs, check_finite=False)
        from sksparse.cholmod import CholmodError, CholmodWarning, cholesky

        pairs = self._pairs
        lower = sp.csc_matrix((s, pairs.indices, pairs.indptr), shape=(self.nc, self.nc))
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("error", CholmodWarning)
                factor = cholesky(lower, mode="supernodal", ordering_method=self.ordering)
        except (CholmodError, CholmodWarning) as exc:
            return f"CHOLMOD factorization of the reduced camera system failed: {exc}"
        return factor(rhs)
