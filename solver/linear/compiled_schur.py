"""The Schur step on the compiled CPU kernels (`solver.backends.numba_schur`).

`CompiledSchurLayout` holds, once per solve, the index arrays the kernels read (built from
a `SchurStructure`: point-major order, camera-major lists, the work split into parts) and
every buffer they write, so a step allocates nothing per observation. `CompiledSchurStep`
and `CompiledSchurOperator` have the interface of `schur.SchurStep` and
`schur.ImplicitSchurOperator` that the step solvers use, and compute the same quantities
(the numpy classes are the reference the tests compare them with).
"""

from __future__ import annotations

from functools import cached_property
from types import SimpleNamespace

import numpy as np

from ..backends import numba_schur as kernels
from ..jacobian import CAMERA_SIZE, POINT_SIZE, BAJacobian
from ..parallel import balanced_ranges, run_parts
from .schur import SchurStructure

# Parts per thread: a thread that runs late leaves its parts to the others.
PARTS_PER_THREAD = 4
# Observation pairs gathered at a time by the S-block kernels (2 x 9 x 512 floats a part).
PAIRS_PER_GATHER = 256
# Extra columns of those buffers: with rows of 2^k floats the nine rows' column n share one
# L1 cache set (4 KiB aliasing), and each gathered pair writes all nine (~7% of S's
# assembly on Ladybug).
GATHER_PAD = 8


def _bounds(indptr: np.ndarray, parts: int) -> np.ndarray:
    """Part boundaries (parts + 1 ascending item indices) of about equal weight."""
    ranges = balanced_ranges(np.asarray(indptr), parts)
    return np.array([a for a, _ in ranges] + [ranges[-1][1]], dtype=np.int64)


class CompiledSchurLayout:
    """Index arrays and buffers of the compiled Schur step for one problem structure.

    `pattern=True` also computes S's block pattern (`block_rows`, `block_cols`,
    `num_blocks` in CHOLMOD's column-major order, as `SchurStructure` with pairs) and where
    each block's entries lie in the values array of `cholmod.block_pattern`.
    """

    def __init__(self, structure: SchurStructure, pattern: bool = False) -> None:
        st = self.structure = structure
        self.num_cameras, self.num_points = st.num_cameras, st.num_points
        self.num_observations = st.num_observations
        nobs = st.num_observations
        self.order = (np.arange(nobs, dtype=np.int64) if st.point_order is None
                      else st.point_order.astype(np.int64, copy=False))
        self.point_ptr = st.point_indptr.astype(np.int64, copy=False)
        self.camera_ptr = st.camera_indptr.astype(np.int64, copy=False)
        self.cam = st.sorted_camera.astype(np.int64, copy=False)
        self.pt = st.sorted_point.astype(np.int64, copy=False)
        self.camera_major = st.camera_major.astype(np.int64, copy=False)
        self.camera_obs = st.camera_observations.astype(np.int64, copy=False)
        self.threads = st.threads
        parts = 1 if st.threads == 1 else st.threads * PARTS_PER_THREAD
        self.parts = parts
        self.point_parts = _bounds(self.point_ptr, parts)
        self.camera_parts = _bounds(self.camera_ptr, parts)
        row_ptr, row_cols, work = kernels.row_pattern(
            self.camera_ptr, self.camera_major, self.point_ptr, self.cam, self.pt,
            self.num_cameras)
        self.row_parts = _bounds(np.r_[0, np.cumsum(work)], parts)
        rows = np.repeat(np.arange(self.num_cameras, dtype=np.int64), np.diff(row_ptr))
        self.row_ptr, self.row_cols = row_ptr, row_cols[np.lexsort((row_cols, rows))]
        self.pattern_built = pattern
        if pattern:
            self._set_pattern()
        self._buffers: dict[tuple[str, np.dtype], np.ndarray] = {}

    def _set_pattern(self) -> None:
        nc = self.num_cameras
        rows = np.repeat(np.arange(nc), np.diff(self.row_ptr))
        cols = self.row_cols
        order = np.argsort(cols * nc + rows, kind="stable")
        self.block_rows, self.block_cols = rows[order], cols[order]
        self.num_blocks = len(order)
        per_col = np.bincount(cols, minlength=nc)
        first = np.cumsum(per_col) - per_col
        rank = np.empty(self.num_blocks, np.int64)      # block's place within its column
        rank[order] = np.arange(self.num_blocks) - first[self.block_cols]
        # Entry (r, c) of row entry t at offset[t] + r + c * stride[t] (`block_pattern`).
        self.row_offset = (CAMERA_SIZE * CAMERA_SIZE * first[cols]
                           + CAMERA_SIZE * rank).astype(np.int64)
        self.row_stride = (CAMERA_SIZE * per_col[cols]).astype(np.int64)

    @cached_property
    def pairs(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(pair_ptr, pair_a, pair_b): observation pairs by block of S's lower triangle, in
        the row pattern's order (`numba_schur.target_pairs`); built on first use."""
        return kernels.target_pairs(self.camera_ptr, self.camera_major, self.point_ptr,
                                    self.cam, self.pt, self.row_ptr, self.row_cols, False)

    @cached_property
    def diagonal_pairs(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The pairs of the diagonal blocks, by camera (the Schur-Jacobi blocks)."""
        return kernels.target_pairs(self.camera_ptr, self.camera_major, self.point_ptr,
                                    self.cam, self.pt, self.row_ptr, self.row_cols, True)

    def gather_buffers(self, pair_ptr: np.ndarray) -> tuple[np.ndarray, ...]:
        """Each part's (left, right, tile) buffers for `numba_schur._pair_sum`."""
        pairs = min(int(np.diff(pair_ptr).max(initial=0)), PAIRS_PER_GATHER)
        columns = 2 * max(pairs, 1) + GATHER_PAD
        shape = (self.parts, CAMERA_SIZE, columns)
        return (self.buffer("left", shape, np.float64), self.buffer("right", shape, np.float64),
                self.buffer("tile", (self.parts, CAMERA_SIZE, CAMERA_SIZE), np.float64))

    def pattern(self) -> SimpleNamespace:
        """The block pattern as `cholmod.block_pattern` reads it from a structure."""
        return SimpleNamespace(block_rows=self.block_rows, block_cols=self.block_cols,
                               num_blocks=self.num_blocks, num_cameras=self.num_cameras)

    def buffer(self, name: str, shape: tuple[int, ...], dtype: np.dtype) -> np.ndarray:
        """A buffer reused by every step (contents valid until the next step writes it)."""
        key = (name, np.dtype(dtype))
        buf = self._buffers.get(key)
        if buf is None or buf.shape != shape:
            buf = self._buffers[key] = np.empty(shape, dtype)
        return buf

    def run(self, kernel, bounds: np.ndarray, *args: object) -> list:
        """kernel(*args, q, q + 1) for each part q of `bounds`, on the layout's threads."""
        count = len(bounds) - 1
        if self.threads == 1 or count == 1:
            return [kernel(*args, 0, count)]
        return run_parts(lambda _, q: kernel(*args, q, q + 1), range(count), self.threads)

    def partial(self) -> np.ndarray:
        """Per-point-part float64 camera sums (point parts x cameras x 9)."""
        return self.buffer("partial", (len(self.point_parts) - 1, self.num_cameras,
                                       CAMERA_SIZE), np.float64)


class CompiledSchurStep:
    """One LM step's Schur elimination on the compiled kernels (`schur.SchurStep`'s
    interface). V_p, L_p^-1, L_p^-1 g_p and the reduced right-hand side are computed in
    float64; L^-1, L^-1 g_p and A = L^-1 Jp^T (`za`, with the Jacobian's camera blocks the
    factors of Zt, `numba_schur`) are stored in the step's `dtype`, U + D_c^2 in float64."""

    def __init__(self, layout: CompiledSchurLayout, jacobian: BAJacobian,
                 residual: np.ndarray, diagonal: np.ndarray, dtype: np.dtype | None = None
                 ) -> None:
        self.layout = lay = layout
        self.structure = layout.structure
        self.jacobian = jacobian
        self.dtype = dtype = np.dtype(jacobian.dtype if dtype is None else dtype)
        nc, npt = lay.num_cameras, lay.num_points
        d2 = np.square(np.asarray(diagonal, dtype=jacobian.dtype)).astype(np.float64)
        self.camera_d2 = d2[:CAMERA_SIZE * nc].reshape(nc, CAMERA_SIZE)
        point_d2 = d2[CAMERA_SIZE * nc:].reshape(npt, POINT_SIZE)
        self.za = lay.buffer("za", (lay.num_observations, POINT_SIZE, 2), dtype)
        self.point_inverse = np.empty((npt, POINT_SIZE, POINT_SIZE), dtype)
        self.scaled_gp = np.empty((npt, POINT_SIZE), dtype)
        r2 = np.asarray(residual, dtype=jacobian.dtype).reshape(-1, 2)
        rhs_parts = lay.partial()
        self.num_bad_points = int(sum(lay.run(
            kernels.eliminate_points, lay.point_parts, jacobian.camera_blocks,
            jacobian.point_blocks, r2, point_d2, lay.order, lay.point_ptr, lay.cam,
            lay.point_parts, self.za, self.point_inverse, self.scaled_gp, rhs_parts)))
        self.points_ok = self.num_bad_points == 0
        self.rhs = rhs_parts.sum(axis=0).ravel().astype(dtype, copy=False)
        self._hessian: np.ndarray | None = None

    @property
    def factors(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(za, camera blocks, order): the kernels' arguments that stand for Zt."""
        return self.za, self.jacobian.camera_blocks, self.layout.order

    @property
    def zt(self) -> np.ndarray:
        """Zt = A Jc per observation, point-major (nobs x 3 x 9, the step's dtype), formed
        on request for inspection: the step itself never stores it."""
        jc = self.jacobian.camera_blocks[self.layout.order].astype(np.float64)
        return np.matmul(self.za.astype(np.float64), jc).astype(self.dtype)

    def camera_hessian(self) -> np.ndarray:
        """U + D_c^2 as cameras x 9 x 9, float64 (computed once per step)."""
        if self._hessian is None:
            lay = self.layout
            self._hessian = lay.buffer("u", (lay.num_cameras, CAMERA_SIZE, CAMERA_SIZE),
                                       np.float64)
            lay.run(kernels.camera_hessian, lay.camera_parts, self.jacobian.camera_blocks,
                    lay.camera_obs, lay.camera_ptr, self.camera_d2, lay.camera_parts,
                    self._hessian)
        return self._hessian

    def _assemble(self, out: np.ndarray, dense_n: int) -> None:
        lay = self.layout
        pair_ptr, pair_a, pair_b = lay.pairs
        left, right, tile = lay.gather_buffers(pair_ptr)
        dummy = np.zeros(1, np.int64)
        lay.run(kernels.assemble_schur, lay.row_parts, *self.factors, self.camera_hessian(),
                lay.row_parts, lay.row_ptr, lay.row_cols, pair_ptr, pair_a, pair_b,
                getattr(lay, "row_offset", dummy), getattr(lay, "row_stride", dummy),
                left, right, tile, dense_n, out)

    def write_dense(self, dense: np.ndarray) -> None:
        """Write S's lower block triangle into the C-ordered float64 9n x 9n `dense` (the
        blocks above the diagonal blocks are not touched)."""
        self._assemble(dense.reshape(-1), dense.shape[0])

    def write_values(self, data: np.ndarray) -> None:
        """Write S into the float64 values array of `cholmod.block_pattern`'s matrix (the
        layout needs `pattern=True`)."""
        self._assemble(data, 0)

    def reduced_operator(self, camera_hessian: np.ndarray | None = None
                         ) -> CompiledSchurOperator:
        """S as an operator that never forms S (for CG)."""
        return CompiledSchurOperator(self)

    def back_substitute(self, camera_step: np.ndarray, operator: object | None = None
                        ) -> np.ndarray:
        """Full step [d_c, d_p] with d_p = V^-1 (-g_p - W^T d_c), in the step's dtype."""
        lay = self.layout
        x = np.ascontiguousarray(camera_step, dtype=self.dtype).ravel()
        full = np.empty(len(x) + POINT_SIZE * lay.num_points, self.dtype)
        full[:len(x)] = x
        lay.run(kernels.point_terms, lay.point_parts, *self.factors, x, self.point_inverse,
                self.scaled_gp, lay.point_ptr, lay.cam, lay.point_parts,
                full[len(x):].reshape(-1, POINT_SIZE))
        return full


class CompiledSchurOperator:
    """x -> S x = (U + D_c^2) x - Zc (Zp x) on the step's Zt (valid until the next step of
    its layout); `schur.ImplicitSchurOperator`'s interface."""

    def __init__(self, step: CompiledSchurStep) -> None:
        self.step = step
        self.layout = step.layout
        self.dtype = step.dtype
        self.hessian = step.camera_hessian()
        # Empty arguments select a kernel's other product (one compiled signature each).
        self._no_camera = np.empty(0, self.dtype)
        self._no_point = np.empty(0, self.dtype)
        self._no_inverse = np.empty((0, POINT_SIZE, POINT_SIZE), self.dtype)
        self._no_gp = np.empty((0, POINT_SIZE), self.dtype)
        self._no_hessian = np.empty((0, CAMERA_SIZE, CAMERA_SIZE))

    def matvec(self, x: np.ndarray) -> np.ndarray:
        lay = self.layout
        x = np.ascontiguousarray(x, self.dtype)
        out = np.empty(CAMERA_SIZE * lay.num_cameras, self.dtype)
        partial = lay.partial()
        lay.run(kernels.camera_terms, lay.point_parts, *self.step.factors, x, self._no_point,
                lay.point_ptr, lay.cam, lay.point_parts, partial)
        kernels.combine_parts(partial, self.hessian, x, out)
        return out

    def point_sums(self, x: np.ndarray) -> np.ndarray:
        """Zp x (3 per point) for a camera vector x."""
        lay = self.layout
        out = np.empty((lay.num_points, POINT_SIZE), self.dtype)
        lay.run(kernels.point_terms, lay.point_parts, *self.step.factors,
                np.ascontiguousarray(x, self.dtype), self._no_inverse, self._no_gp,
                lay.point_ptr, lay.cam, lay.point_parts, out)
        return out.ravel()

    def camera_sums(self, y: np.ndarray) -> np.ndarray:
        """Zc y (9 per camera) for a point vector y."""
        lay = self.layout
        out = np.empty(CAMERA_SIZE * lay.num_cameras, self.dtype)
        partial = lay.partial()
        lay.run(kernels.camera_terms, lay.point_parts, *self.step.factors, self._no_camera,
                np.ascontiguousarray(y, self.dtype).ravel(), lay.point_ptr, lay.cam,
                lay.point_parts, partial)
        kernels.combine_parts(partial, self._no_hessian, out, out)
        return out

    def diagonal_blocks(self) -> np.ndarray:
        """The 9x9 diagonal blocks of S, cameras x 81, float64."""
        return self._schur_jacobi()[0].reshape(self.layout.num_cameras, -1)

    def preconditioner(self) -> np.ndarray | None:
        """Inverses of the diagonal blocks of S (cameras x 9 x 9, the step's dtype), or
        None when one is not positive definite."""
        _, inverse, bad = self._schur_jacobi()
        return None if bad else inverse.astype(self.dtype, copy=False)

    def _schur_jacobi(self) -> tuple[np.ndarray, np.ndarray, int]:
        lay = self.layout
        shape = (lay.num_cameras, CAMERA_SIZE, CAMERA_SIZE)
        blocks, inverse = np.empty(shape), np.empty(shape)
        pair_ptr, pair_a, pair_b = lay.diagonal_pairs
        left, right, _ = lay.gather_buffers(pair_ptr)
        bad = lay.run(kernels.schur_jacobi, lay.camera_parts, *self.step.factors, self.hessian,
                      lay.camera_parts, pair_ptr, pair_a, pair_b, left, right, blocks,
                      lay.buffer("factor", shape, np.float64), inverse)
        return blocks, inverse, int(sum(bad))


# The compiled steps of each Schur solver (`linear_solver` names).
SCHUR_SOLVERS = ("dense_schur", "cholmod", "pcg")


def warm_up_problem(dtypes: tuple[type, ...] = (np.float64, np.float32),
                    solvers: tuple[str, ...] = SCHUR_SOLVERS) -> None:
    """Run the compiled kernels of `solvers` once on a tiny random problem: (blocks, step)
    dtypes (d, d) for each of `dtypes`, and (float64, float32) when both are there."""
    rng = np.random.default_rng(0)
    camera_index = np.array([0, 1, 0, 1, 1, 0])
    point_index = np.array([0, 0, 1, 1, 2, 2])
    structure = SchurStructure(camera_index, point_index, 2, 3, pairs=False)
    layout = CompiledSchurLayout(structure, pattern="cholmod" in solvers)
    wanted = {np.dtype(d) for d in dtypes}
    combos = [(d, d) for d in (np.float64, np.float32) if np.dtype(d) in wanted]
    if len(combos) == 2:
        combos.append((np.float64, np.float32))
    for dtype, step_dtype in combos:
        jac = BAJacobian(rng.standard_normal((6, 2, 9)).astype(dtype),
                         rng.standard_normal((6, 2, 3)).astype(dtype),
                         camera_index, point_index, 2, 3)
        residual = rng.standard_normal(12).astype(dtype)
        diagonal = np.ones(27, dtype)
        step = CompiledSchurStep(layout, jac, residual, diagonal, step_dtype)
        if "dense_schur" in solvers:
            step.write_dense(np.zeros((18, 18)))
            kernels.cholesky_solve(np.eye(18), np.ones(18), np.empty(18))
        if "cholmod" in solvers:
            step.write_values(np.zeros(layout.num_blocks * CAMERA_SIZE * CAMERA_SIZE))
        x = step.rhs
        if "pcg" in solvers:
            operator = step.reduced_operator()
            x = operator.matvec(step.rhs)
            operator.preconditioner()
            operator.camera_sums(operator.point_sums(x))
        step.back_substitute(x)
