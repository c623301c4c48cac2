"""Covariance of a solution, as Ceres' `Covariance` defines it.

C = (J^T J)^-1, J the Jacobian of the whitened residuals at the solution (with a robust
loss, the loss-corrected Jacobian the solver steps with, as Ceres evaluates it), over the
parameters that are not fixed. C is not multiplied by the variance factor
chi^2 / (2 nobs - rank), which is reported beside it: multiply by it for the covariance
implied by the residuals' observed spread instead of the given observation sigmas.

Only the diagonal blocks are returned: one 9x9 block per camera, one 3x3 per point, rows
and columns of fixed parameters zero (fixed blocks are all zero).

How (`covariance_gauge="refuse"`, the default), through the Schur complement of the
Jacobi-scaled system (columns of unit norm), without a dense inverse of the whole
system: with H = [[U, W], [W^T, V]] and S = U - W V^-1 W^T,

- camera blocks are the diagonal blocks of S^-1;
- point blocks are V_p^-1 + V_p^-1 W_p^T S^-1 W_p V_p^-1, which needs S^-1 on the blocks
  of camera pairs that share a point (the pattern of S itself);
- S^-1 comes from a dense eigendecomposition of S up to `MAX_DENSE_CAMERAS` cameras, and
  above from a CHOLMOD factorization of S: by selected inversion of the factor
  (`backends.numba_inverse`, S^-1 on the factor's pattern, which holds S's) where the
  compiled kernels run, else by solves for batches of its block columns, of which only the
  blocks on S's pattern are kept (the reference).

A free gauge (a BAL problem has 7 degrees of freedom: rotation, translation and scale of
the whole scene) makes J^T J singular. It is detected as a reciprocal condition number
below `MIN_RECIPROCAL_CONDITION_NUMBER` (Ceres' `min_reciprocal_condition_number`) of a
point block V_p or of S (scaled): from S's eigenvalues when dense, from the pivots of its
Cholesky factor (CHOLMOD's own rcond estimate) when sparse. Then a `SolverError` says to
fix cameras. `covariance_gauge="pseudo-inverse"` instead returns the minimum-norm
covariance, the Moore-Penrose pseudo-inverse of J^T J dropping eigenvalues below that
threshold times the largest, as Ceres' DENSE_SVD does with automatic truncation; it is
dense, for up to `MAX_PSEUDO_INVERSE_PARAMETERS` free parameters.
"""

from __future__ import annotations

import io
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import scipy.sparse as sp

from .errors import SolverError
from .fixed import FixedParameters
from .jacobian import CAMERA_SIZE, POINT_SIZE, BAJacobian
from .linear.blas import factorization_blas
from .linear.schur import BLOCK, SchurStep, SchurStructure

MIN_RECIPROCAL_CONDITION_NUMBER = 1e-14
# S (9n x 9n) is inverted densely up to this many cameras; above, CHOLMOD is faster (200
# cameras: 3.2 s against 10.8 s for the dense eigh on the 2-core VM).
MAX_DENSE_CAMERAS = 50
# The selected inversion's widest run of columns sharing one pattern (a camera block is 9).
SUPERNODE_WIDTH = 32
# The pseudo-inverse forms and decomposes the dense J^T J of the free parameters
# (5000^2 doubles: 200 MB).
MAX_PSEUDO_INVERSE_PARAMETERS = 5000
# Float64 entries of one batch of S^-1 block columns (9n x 9 per camera): 128 MiB.
SOLVE_BATCH_ENTRIES = 1 << 24
# Observation pairs of one point-covariance chunk (numpy; compiled, between two checks).
PAIR_CHUNK = 1 << 15
COMPILED_PAIR_CHUNK = 1 << 19

GAUGE_ADVICE = (
    "the gauge is free. Fix cameras, e.g. fixed_cameras=0,1 (a BAL problem's gauge has 7 "
    "degrees of freedom, rotation, translation and scale of the whole scene: one camera "
    "held fixed plus one more parameter removes them), or ask for "
    "covariance_gauge='pseudo-inverse' for the minimum-norm covariance")


@dataclass
class Covariance:
    """Diagonal blocks of (J^T J)^-1: `cameras` (n, 9, 9), `points` (m, 3, 3).

    `rank`: rank of J^T J over the free parameters (their count unless the pseudo-inverse
    dropped directions); `degrees_of_freedom`: 2 nobs - rank; `variance_factor`:
    chi^2 / degrees_of_freedom (not applied); `reciprocal_condition_number`: the smallest
    one found (scaled S or point block; the pseudo-inverse: J^T J's own); `method`:
    schur-dense, schur-cholmod or pseudo-inverse.
    """

    cameras: np.ndarray
    points: np.ndarray
    rank: int
    num_free_parameters: int
    degrees_of_freedom: int
    variance_factor: float
    reciprocal_condition_number: float
    method: str
    wall_time_s: float = 0.0
    extra: dict[str, Any] = field(default_factory=dict)

    def camera_std(self) -> np.ndarray:
        """Standard deviation of every camera parameter (n, 9); 0 where fixed."""
        return np.sqrt(np.maximum(np.diagonal(self.cameras, axis1=1, axis2=2), 0.0))

    def point_std(self) -> np.ndarray:
        """Standard deviation of every point coordinate (m, 3); 0 where fixed."""
        return np.sqrt(np.maximum(np.diagonal(self.points, axis1=1, axis2=2), 0.0))

    def record(self) -> dict[str, Any]:
        """The scalar facts, for the solve's summary."""
        return {"method": self.method, "rank": self.rank,
                "num_free_parameters": self.num_free_parameters,
                "degrees_of_freedom": self.degrees_of_freedom,
                "variance_factor": self.variance_factor,
                "reciprocal_condition_number": self.reciprocal_condition_number,
                "wall_time_s": self.wall_time_s}

    def npz_bytes(self) -> bytes:
        """An .npz with `cameras`, `points`, `variance_factor` and `rank`."""
        buffer = io.BytesIO()
        np.savez_compressed(buffer, cameras=self.cameras, points=self.points,
                            variance_factor=np.float64(self.variance_factor),
                            rank=np.int64(self.rank))
        return buffer.getvalue()


def compute_covariance(evaluator: Any, x: np.ndarray, fixed: FixedParameters | None = None,
                       gauge: str = "refuse", chi2: float | None = None,
                       threads: int = 1, check: Callable[[], None] | None = None
                       ) -> Covariance:
    """The covariance of the solution x of `evaluator`'s problem (a float64 CPU
    `BundleAdjustmentEvaluator`), `fixed` in that problem's numbering.

    Raises SolverError when J^T J is singular and `gauge` is "refuse", or when the
    pseudo-inverse is asked of too many parameters; whatever `check` raises (it is called
    between the parts of the work, each CHOLMOD solve batch and point chunk among them, so
    a stop waits at most for one part: `solver.bundle.with_covariance` raises
    CovarianceStopped there).
    """
    t0 = time.perf_counter()
    check = check or _go_on
    x = np.asarray(x, dtype=np.float64)
    n, m = evaluator.num_cameras, evaluator.num_points
    _, _, jacobian = evaluator.linearize(x)
    check()
    fixed_mask = np.zeros(jacobian.shape[1], dtype=bool)
    if fixed is not None:
        fixed.observations(evaluator.camera_index, evaluator.point_index).apply(jacobian)
        fixed_mask = fixed.parameter_mask
    free = ~fixed_mask
    if gauge == "pseudo-inverse":
        cameras, points, rank, rcond = _pseudo_inverse(jacobian, free, n, m)
        method = "pseudo-inverse"
    else:
        cameras, points, rcond, method = _schur_inverse(
            jacobian, free, n, m, threads, check, bool(getattr(evaluator, "compiled", False)))
        rank = int(free.sum())
    if chi2 is None:
        chi2 = float(evaluator.statistics(x)["chi2"])
    dof = 2 * evaluator.num_observations - rank
    return Covariance(cameras, points, rank, int(free.sum()), dof,
                      chi2 / dof if dof > 0 else float("nan"), rcond, method,
                      time.perf_counter() - t0)


def _go_on() -> None:
    """The `check` of a computation nobody stops."""


def _describe(index: int, n: int) -> str:
    """Which parameter a parameter-vector index is, in words."""
    c = CAMERA_SIZE * n
    if index < c:
        return f"parameter {index % CAMERA_SIZE} of camera {index // CAMERA_SIZE}"
    return f"coordinate {(index - c) % POINT_SIZE} of point {(index - c) // POINT_SIZE}"


def _refuse(what: str, rcond: float) -> SolverError:
    return SolverError(
        f"covariance: J^T J is rank deficient ({what}: reciprocal condition number "
        f"{rcond:.1e} < {MIN_RECIPROCAL_CONDITION_NUMBER:g}), so its inverse does not "
        f"exist: {GAUGE_ADVICE}")


def _schur_inverse(jacobian: BAJacobian, free: np.ndarray, n: int, m: int, threads: int,
                   check: Callable[[], None], compiled: bool = False
                   ) -> tuple[np.ndarray, np.ndarray, float, str]:
    """Camera and point blocks of H^-1 through the Schur complement (see the module)."""
    col_sq = jacobian.column_norms_sq().astype(np.float64)
    unseen = np.flatnonzero(free & (col_sq == 0))
    if len(unseen):
        raise _refuse(f"{_describe(int(unseen[0]), n)} has no observation", 0.0)
    scale = np.where(free, 1.0 / np.sqrt(np.where(free, col_sq, 1.0)), 1.0)
    jacobian.scale_columns(scale)
    structure = SchurStructure(jacobian.camera_index, jacobian.point_index, n, m,
                               pairs=not compiled, threads=threads)
    # Fixed parameters get an identity row and column: decoupled, then zeroed.
    diagonal, residual = (~free).astype(np.float64), np.zeros(jacobian.shape[0])
    if compiled:
        from .linear.compiled_schur import CompiledSchurLayout, CompiledSchurStep

        layout = CompiledSchurLayout(structure, pattern=True)
        step = CompiledSchurStep(layout, jacobian, residual, diagonal)
        pattern = layout.pattern()
        diagonal_block = np.flatnonzero(pattern.block_rows == pattern.block_cols)
    else:
        step = SchurStep(structure, jacobian, residual, diagonal)
        pattern, diagonal_block = structure, structure.diagonal_block
    v_rcond = _point_conditions(step.point_inverse) if m else np.ones(0)
    worst = int(np.argmin(v_rcond)) if m else 0
    if m and (not step.points_ok or v_rcond[worst] < MIN_RECIPROCAL_CONDITION_NUMBER):
        bad = np.flatnonzero(~np.isfinite(v_rcond) | (v_rcond < MIN_RECIPROCAL_CONDITION_NUMBER))
        raise _refuse(f"point {int(bad[0])}'s block (too few observations to fix it)",
                      float(np.nan_to_num(v_rcond[bad[0]])))
    blocks = _compiled_blocks(step, pattern) if compiled else step.schur_blocks()
    check()
    free_c = free[:CAMERA_SIZE * n]
    # BLAS threads as the step solvers' factorizations use them (one for small S).
    with factorization_blas(n)():
        if n <= MAX_DENSE_CAMERAS:
            inverse, s_rcond = _dense_inverse_blocks(pattern, blocks, free_c)
            method = "schur-dense"
        else:
            inverse, s_rcond = _cholmod_inverse_blocks(pattern, blocks, free_c, check,
                                                        compiled)
            method = "schur-cholmod"
    if s_rcond < MIN_RECIPROCAL_CONDITION_NUMBER:
        raise _refuse("the reduced camera system S", s_rcond)
    cameras = inverse[diagonal_block].reshape(n, CAMERA_SIZE, CAMERA_SIZE)
    points = _point_blocks(structure, pattern, step, inverse, check, compiled, threads)
    sc = scale[:CAMERA_SIZE * n].reshape(n, CAMERA_SIZE) * free_c.reshape(n, CAMERA_SIZE)
    sp_ = scale[CAMERA_SIZE * n:].reshape(m, POINT_SIZE) * free[CAMERA_SIZE * n:].reshape(
        m, POINT_SIZE)
    cameras = cameras * sc[:, :, None] * sc[:, None, :]
    points = points * sp_[:, :, None] * sp_[:, None, :]
    rcond = float(min(s_rcond, v_rcond.min(initial=1.0)))
    return cameras, points, rcond, method


def _compiled_blocks(step: Any, pattern: Any) -> np.ndarray:
    """S's stored blocks (num_blocks x 81, in `pattern`'s order) from the compiled step."""
    from .linear.cholmod import block_pattern

    matrix, gather = block_pattern(pattern)
    step.write_values(matrix.data)
    blocks = np.empty(pattern.num_blocks * BLOCK)
    blocks[gather] = matrix.data
    return blocks.reshape(-1, BLOCK)


def _point_conditions(point_inverse: np.ndarray) -> np.ndarray:
    """Reciprocal condition number of every V_p = L L^T from L^-1 (NaN where not SPD)."""
    with np.errstate(invalid="ignore"):
        v_inverse = np.einsum("pki,pkj->pij", point_inverse, point_inverse)
        finite = np.isfinite(v_inverse).all(axis=(1, 2))
        out = np.full(len(v_inverse), np.nan)
        if finite.any():
            w = np.linalg.eigvalsh(v_inverse[finite])
            out[finite] = np.where(w[:, -1] > 0, w[:, 0] / w[:, -1], np.nan)
    return out


def _lower_block_keys(structure: SchurStructure) -> tuple[np.ndarray, np.ndarray]:
    """(sorted keys row * n + col of S's stored blocks, the block of each sorted key)."""
    keys = structure.block_rows.astype(np.int64) * structure.num_cameras + structure.block_cols
    order = np.argsort(keys)
    return keys[order], order


def _dense_inverse_blocks(structure: SchurStructure, blocks: np.ndarray, free_c: np.ndarray
                          ) -> tuple[np.ndarray, float]:
    """S^-1 on S's stored blocks (num_blocks x 81) from a dense eigendecomposition of the
    free part of S, and the reciprocal condition number of that part."""
    n9 = CAMERA_SIZE * structure.num_cameras
    dense = np.zeros((n9, n9))
    rows = CAMERA_SIZE * structure.block_rows[:, None, None] + np.arange(CAMERA_SIZE)[:, None]
    cols = CAMERA_SIZE * structure.block_cols[:, None, None] + np.arange(CAMERA_SIZE)
    dense[rows, cols] = blocks.reshape(-1, CAMERA_SIZE, CAMERA_SIZE)
    dense = np.tril(dense) + np.tril(dense, -1).T
    index = np.flatnonzero(free_c)
    inverse = np.zeros_like(dense)
    rcond = 1.0
    if len(index):
        w, q = np.linalg.eigh(dense[np.ix_(index, index)])
        rcond = float(w[0] / w[-1]) if w[-1] > 0 else 0.0
        if rcond < MIN_RECIPROCAL_CONDITION_NUMBER:
            return blocks, rcond
        inverse[np.ix_(index, index)] = (q / w) @ q.T
    return inverse[rows, cols].reshape(-1, BLOCK), rcond


def _cholmod_inverse_blocks(structure: SchurStructure, blocks: np.ndarray, free_c: np.ndarray,
                            check: Callable[[], None], compiled: bool = False
                            ) -> tuple[np.ndarray, float]:
    """S^-1 on S's stored blocks from a CHOLMOD factor of S, and the pivot ratio min/max
    of the factor's D (LDL^T) over free rows. `compiled`: by selected inversion of the
    factor; else (and where that declines) by solves for batches of block columns, the
    reference."""
    from sksparse.cholmod import CholmodError, CholmodNotPositiveDefiniteError, cholesky

    from .linear.cholmod import block_pattern

    n = structure.num_cameras
    n9 = CAMERA_SIZE * n
    matrix, gather = block_pattern(structure)
    matrix.data[:] = blocks.ravel()[gather]
    try:
        factor = cholesky(matrix, mode="supernodal", ordering_method="amd")
    except CholmodNotPositiveDefiniteError:
        return blocks, 0.0
    except CholmodError as exc:
        raise SolverError(f"covariance: CHOLMOD could not factor S: {exc}") from exc
    pivots = factor.D()
    pivots_free = pivots[free_c[factor.P()]]
    if len(pivots_free):
        rcond = float(pivots_free.min() / pivots_free.max()) if pivots_free.max() > 0 else 0.0
        if rcond < MIN_RECIPROCAL_CONDITION_NUMBER:
            return blocks, rcond
    else:
        rcond = 1.0
    if compiled:
        selected = _selected_inverse_blocks(structure, factor)
        if selected is not None:
            return selected, rcond
    inverse = np.zeros((structure.num_blocks, CAMERA_SIZE, CAMERA_SIZE))
    batch = max(1, min(n, SOLVE_BATCH_ENTRIES // (CAMERA_SIZE * n9)))
    by_column = np.argsort(structure.block_cols, kind="stable")
    column_start = np.searchsorted(structure.block_cols[by_column], np.arange(n + 1))
    r9 = np.arange(CAMERA_SIZE)
    for j0 in range(0, n, batch):
        check()
        j1 = min(n, j0 + batch)
        rhs = np.zeros((n9, CAMERA_SIZE * (j1 - j0)))
        rhs[CAMERA_SIZE * j0:CAMERA_SIZE * j1] = np.eye(CAMERA_SIZE * (j1 - j0))
        solved = factor(rhs)
        chosen = by_column[column_start[j0]:column_start[j1]]
        rows = CAMERA_SIZE * structure.block_rows[chosen][:, None, None] + r9[:, None]
        cols = CAMERA_SIZE * (structure.block_cols[chosen][:, None, None] - j0) + r9
        inverse[chosen] = solved[rows, cols]
    return inverse.reshape(-1, BLOCK), rcond


def _selected_inverse_blocks(structure: SchurStructure, factor: Any) -> np.ndarray | None:
    """S^-1 on S's stored blocks (num_blocks x 81) by selected inversion of S's CHOLMOD
    factor (`backends.numba_inverse`): S^-1 on the pattern of the factor, which holds S's
    own pattern; None where that pattern is not closed (the solves then run)."""
    from .backends.numba_camera import kernel_array
    from .backends.numba_inverse import selected_inverse

    ld = factor.LD().tocsc()
    ld.sort_indices()
    indptr, indices = kernel_array(ld.indptr, np.int64), kernel_array(ld.indices, np.int64)
    z = np.empty(ld.nnz)
    if selected_inverse(indptr, indices, kernel_array(ld.data, np.float64), z,
                        SUPERNODE_WIDTH) >= 0:
        return None
    n9 = len(indptr) - 1
    position = np.empty(n9, dtype=np.int64)
    position[factor.P()] = np.arange(n9)
    r9 = np.arange(CAMERA_SIZE)
    rows = position[CAMERA_SIZE * structure.block_rows[:, None, None] + r9[:, None]]
    cols = position[CAMERA_SIZE * structure.block_cols[:, None, None] + r9]
    query = (np.minimum(rows, cols) * n9 + np.maximum(rows, cols)).ravel()
    keys = np.repeat(np.arange(n9, dtype=np.int64) * n9, np.diff(indptr)) + indices
    at = np.minimum(np.searchsorted(keys, query), max(len(keys) - 1, 0))
    if len(query) and not np.array_equal(keys[at], query):
        return None
    return z[at].reshape(-1, BLOCK)


def _point_blocks(structure: SchurStructure, pattern: Any, step: Any, inverse: np.ndarray,
                  check: Callable[[], None], compiled: bool = False,
                  threads: int = 1) -> np.ndarray:
    """V_p^-1 + V_p^-1 W_p^T S^-1 W_p V_p^-1 for every point, scaled space.

    With Zt_k = L_p^-1 W_k^T (`SchurStep.zt`, point-major) this is
    L_p^-T (I + sum over observation pairs (a, b) of p of Zt_a X[c_a, c_b] Zt_b^T) L_p^-1,
    X = S^-1 read from its stored lower blocks (`pattern`'s, transposed for c_a < c_b).
    `compiled`: `step` is a `CompiledSchurStep` and the sums are
    `backends.numba_inverse.point_inner_blocks` on `threads` threads (Zt from its factors),
    else `step` is a `SchurStep` and the sums numpy's (the reference).
    """
    keys, key_block = _lower_block_keys(pattern)
    stored = inverse.reshape(-1, CAMERA_SIZE, CAMERA_SIZE)
    counts = np.diff(structure.point_indptr).astype(np.int64)
    ends = np.cumsum(counts * counts)
    inner = None
    if compiled:
        inner = _point_inner_compiled(structure, step, keys, key_block, stored, ends, check,
                                      threads)
    if inner is None:
        inner = _point_inner_numpy(structure, step.zt, keys, key_block, stored, ends, check)
    inner += np.eye(POINT_SIZE)
    linv = step.point_inverse.astype(np.float64)
    return np.einsum("pki,pkl,plj->pij", linv, inner, linv)


def _chunks(ends: np.ndarray, pairs: int) -> list[tuple[int, int]]:
    """Ranges of points of about `pairs` observation pairs each (`ends`: cumulative pairs)."""
    out, p0, m = [], 0, len(ends)
    while p0 < m:
        done = ends[p0 - 1] if p0 else 0
        p1 = min(m, max(p0 + 1, int(np.searchsorted(ends, done + pairs, side="right"))))
        out.append((p0, p1))
        p0 = p1
    return out


def _point_inner_compiled(structure: SchurStructure, step: Any, keys: np.ndarray,
                          key_block: np.ndarray, stored: np.ndarray, ends: np.ndarray,
                          check: Callable[[], None], threads: int) -> np.ndarray | None:
    """The pair sums of `_point_blocks` by the compiled kernel on the factors of the
    compiled Schur step `step`; None where it declines."""
    from .backends.numba_camera import kernel_array
    from .backends.numba_inverse import point_inner_blocks
    from .parallel import balanced_ranges, run_parts

    m = structure.num_points
    inner = np.zeros((m, POINT_SIZE, POINT_SIZE))
    za, jc, order = step.factors
    point_ptr = kernel_array(structure.point_indptr, np.int64)
    args = (kernel_array(za, np.float64), kernel_array(jc, np.float64),
            kernel_array(order, np.int64), kernel_array(structure.sorted_camera, np.int64),
            point_ptr, kernel_array(keys, np.int64), kernel_array(key_block, np.int64),
            kernel_array(stored, np.float64), int(structure.num_cameras))
    longest = int(np.diff(point_ptr).max(initial=0))
    work = [np.empty((max(longest, 1), POINT_SIZE, CAMERA_SIZE)) for _ in range(threads)]
    weights = np.r_[0, ends]
    for p0, p1 in _chunks(ends, COMPILED_PAIR_CHUNK):
        check()
        parts = [(p0 + a, p0 + b) for a, b in balanced_ranges(weights[p0:p1 + 1], threads)]
        declined = run_parts(
            lambda i, r: point_inner_blocks(*args, work[i], inner[r[0]:r[1]], *r),
            parts, threads)
        if max(declined) >= 0:
            return None
    return inner


def _point_inner_numpy(structure: SchurStructure, zt: np.ndarray, keys: np.ndarray,
                       key_block: np.ndarray, stored: np.ndarray, ends: np.ndarray,
                       check: Callable[[], None]) -> np.ndarray:
    """The pair sums of `_point_blocks` in numpy, PAIR_CHUNK pairs at a time."""
    m, n = structure.num_points, structure.num_cameras
    counts = np.diff(structure.point_indptr).astype(np.int64)
    inner = np.zeros((m, POINT_SIZE, POINT_SIZE))
    camera = structure.sorted_camera
    for p0, p1 in _chunks(ends, PAIR_CHUNK):
        check()
        c = counts[p0:p1]
        total = int((c * c).sum())
        if total:
            point = np.repeat(np.arange(p1 - p0), c * c)
            q = np.arange(total) - np.repeat(np.cumsum(c * c) - c * c, c * c)
            start = structure.point_indptr[p0:p1].astype(np.int64)[point]
            a = start + q // c[point]
            b = start + q % c[point]
            ca, cb = camera[a], camera[b]
            swap = ca < cb
            hi, lo = np.where(swap, cb, ca), np.where(swap, ca, cb)
            block = key_block[np.searchsorted(keys, hi.astype(np.int64) * n + lo)]
            x = stored[block]
            x[swap] = x[swap].transpose(0, 2, 1)
            terms = zt[a] @ x @ zt[b].transpose(0, 2, 1)
            summed = sp.csr_matrix((np.ones(total), (point, np.arange(total))),
                                   shape=(p1 - p0, total)) @ terms.reshape(total, -1)
            inner[p0:p1] = summed.reshape(-1, POINT_SIZE, POINT_SIZE)
    return inner


def _pseudo_inverse(jacobian: BAJacobian, free: np.ndarray, n: int, m: int
                    ) -> tuple[np.ndarray, np.ndarray, int, float]:
    """Camera and point blocks of the minimum-norm (J^T J)^+ over the free parameters, its
    rank and reciprocal condition number (dense)."""
    index = np.flatnonzero(free)
    if len(index) > MAX_PSEUDO_INVERSE_PARAMETERS:
        raise SolverError(
            f"covariance_gauge='pseudo-inverse' decomposes the dense J^T J of the free "
            f"parameters: {len(index)} is more than its limit of "
            f"{MAX_PSEUDO_INVERSE_PARAMETERS}; fix cameras instead (e.g. fixed_cameras=0,1) "
            "and use covariance_gauge='refuse', which works through the Schur complement")
    j = jacobian.to_sparse().tocsc()[:, index]
    h = (j.T @ j).toarray()
    rank, rcond = 0, 1.0
    pinv = np.zeros_like(h)
    if len(index):
        with factorization_blas(n)():
            w, q = np.linalg.eigh(h)
        top = w[-1]
        keep = w > MIN_RECIPROCAL_CONDITION_NUMBER * top if top > 0 else np.zeros_like(w, bool)
        rank = int(keep.sum())
        rcond = float(max(w[0], 0.0) / top) if top > 0 else 0.0
        qk = q[:, keep]
        pinv = (qk / w[keep]) @ qk.T
    position = np.full(len(free), -1)
    position[index] = np.arange(len(index))

    def blocks(offset: int, count: int, size: int) -> np.ndarray:
        pos = position[offset:offset + count * size].reshape(count, size)
        out = pinv[np.maximum(pos, 0)[:, :, None], np.maximum(pos, 0)[:, None, :]] if len(
            index) else np.zeros((count, size, size))
        mask = pos >= 0
        return out * mask[:, :, None] * mask[:, None, :]

    return (blocks(0, n, CAMERA_SIZE), blocks(CAMERA_SIZE * n, m, POINT_SIZE), rank, rcond)
