"""Schur-complement machinery shared by the `cholmod` and `pcg` step solvers.

With H = J^T J + D^2 = [[U, W], [W^T, V]] (U: 9x9 camera blocks, V: 3x3 point blocks, W:
camera-point blocks) the points are eliminated: S = U - W V^-1 W^T, b = -g_c + W V^-1 g_p,
then d_p = V^-1 (-g_p - W^T d_c).

Everything is written with the per-observation factor Zt_k = L_p^-1 W_k^T (3x9), where
V_p = L_p L_p^T (closed-form batched 3x3 Cholesky): then W V^-1 W^T = sum Zt_a^T Zt_b over
pairs (a, b) of observations of one point. `SchurStructure` precomputes, once per solve,
those observation pairs sorted by their target 9x9 block of S and cut into chunks
(`PairReducer`), so one iteration is a few gathers and batched matmuls per chunk: no
Python loop over points or camera pairs, temporaries bounded by the chunk size and
reused. Per-observation work (`SchurStep`) runs in cache-sized chunks of whole points.

S is stored as its lower block triangle (block (i, j) with i >= j), the half CHOLMOD reads.
"""

from __future__ import annotations

from functools import cached_property
from typing import TYPE_CHECKING

import numpy as np

from ..jacobian import CAMERA_SIZE, POINT_SIZE, BAJacobian
from ..parallel import balanced_ranges, distinct_sorted, run_parts
from .block_products import (
    LOWER,
    lower_grams,
    lower_times_transposed,
    outer_sum,
    times_vector,
    transposed_times_vector,
)

if TYPE_CHECKING:
    import scipy.sparse as sp

BLOCK = CAMERA_SIZE * CAMERA_SIZE
DEFAULT_CHUNK = 1 << 13
OBSERVATION_CHUNK = 1 << 13
# From this many observations per camera on average, `ImplicitSchurOperator` multiplies by
# Zt camera by camera (`CameraMajorZ`) and `SchurStep.camera_hessian` sums U by one Gram
# product per camera; with fewer, the BLAS calls per camera cost more than they save and
# BSR products (`BlockSparseZ`) and the `PairReducer` are used. Measured on 3e5
# observations: camera-major is faster from ~50 per camera in float32, ~150 in float64.
CAMERA_MAJOR_MIN_OBSERVATIONS = 100
# Padding `CameraMajorZ` may add to a camera's observations to batch it with others.
CAMERA_GROUP_WASTE = 0.05
# How many pieces per thread `CameraMajorZ` cuts its products into (`run_parts`).
PIECES_PER_THREAD = 4


def summation_matrix(index: np.ndarray, n: int, dtype: np.dtype,
                      columns: np.ndarray | None = None, width: int | None = None
                      ) -> sp.csr_matrix:
    """R (n x len(index)) with R[index[k], k] = 1: R @ values sums rows of values by index.

    With `columns` (and `width`), item k is row columns[k] of a `width`-row values array.
    """
    import scipy.sparse as sp

    order = np.argsort(index, kind="stable")
    cols = order if columns is None else np.asarray(columns)[order]
    indptr = np.zeros(n + 1, dtype=np.int32)
    np.cumsum(np.bincount(index, minlength=n), out=indptr[1:])
    return sp.csr_matrix((np.ones(len(index), dtype=dtype), cols.astype(np.int32), indptr),
                         shape=(n, len(index) if width is None else width))


class PairReducer:
    """Sums X_left[a]^T X_right[b] (9x9) over item pairs (a, b) into targets, in chunks.

    Pairs are sorted by target once and each target's run is padded to whole units of
    `unit` pairs; one unit is then a single (9 x q*unit) @ (q*unit x 9) product, so the
    summing happens inside matmul rather than over 81-wide per-pair products. A chunk of
    units covers a contiguous range of targets; its unit sums are added into that range by
    a sparse matrix of ones. Padding slots gather item 0 and are zeroed after the gather.
    Items are gathered into buffers of the output's dtype (so float64 items can feed a
    float32 sum without a whole copy), and once when every pair is (a, a).
    """

    def __init__(self, left: np.ndarray, right: np.ndarray, target: np.ndarray,
                 num_targets: int, chunk: int = DEFAULT_CHUNK) -> None:
        # Order within a target only changes rounding, so no stable sort is needed.
        order = None if np.all(target[1:] >= target[:-1]) else np.argsort(target)
        if order is not None:
            left, right, target = left[order], right[order], target[order]
        self.num_pairs = len(target)
        self.num_targets = num_targets
        counts = np.bincount(target, minlength=num_targets)
        self.unit = unit = choose_unit(counts)
        units = -(-counts // unit)
        unit_start = np.cumsum(units) - units
        pair_start = np.cumsum(counts) - counts
        slot = unit_start[target] * unit + (np.arange(self.num_pairs) - pair_start[target])
        slots = int(units.sum()) * unit
        self.left = np.zeros(slots, dtype=np.int32)
        self.right = np.zeros(slots, dtype=np.int32)
        self.left[slot] = left
        self.right[slot] = right
        self.symmetric = bool(np.array_equal(left, right))
        is_pad = np.ones(slots, dtype=bool)
        is_pad[slot] = False
        unit_target = np.repeat(np.arange(num_targets), units)
        self.units_per_chunk = max(1, chunk // unit)
        self._chunks: list[tuple[int, int, int, int, np.ndarray, np.ndarray]] = []
        for u0 in range(0, len(unit_target), self.units_per_chunk):
            u1 = min(u0 + self.units_per_chunk, len(unit_target))
            t0 = int(unit_target[u0])
            local = unit_target[u0:u1] - t0
            nloc = int(local[-1]) + 1
            indptr = np.zeros(nloc + 1, dtype=np.int32)
            np.cumsum(np.bincount(local, minlength=nloc), out=indptr[1:])
            pads = np.flatnonzero(is_pad[u0 * unit:u1 * unit])
            self._chunks.append((u0, u1, t0, nloc, indptr, pads))
        self._buffers: dict[tuple[np.dtype, int], tuple[np.ndarray, ...]] = {}

    def _buffers_for(self, dtype: np.dtype, q: int) -> tuple[np.ndarray, ...]:
        key = (np.dtype(dtype), q)
        if key not in self._buffers:
            nu = self.units_per_chunk
            n = nu * self.unit
            # Zeroed: a take into a buffer of another dtype casts the buffer's old contents
            # too, and uninitialized bits warned "invalid value encountered in cast".
            self._buffers[key] = (
                np.zeros((n, q, CAMERA_SIZE), dtype), np.zeros((n, q, CAMERA_SIZE), dtype),
                np.empty((nu, CAMERA_SIZE, CAMERA_SIZE), dtype), np.ones(nu, dtype),
                np.arange(nu, dtype=np.int32))
        return self._buffers[key]

    def accumulate(self, x_left: np.ndarray, x_right: np.ndarray, out: np.ndarray,
                   sign: float = 1.0) -> None:
        """out[t] += sign * sum over pairs of target t of x_left[a]^T x_right[b].

        x_left, x_right: items x q x 9 (contiguous); out: num_targets x 81, whose dtype the
        products are formed in.
        """
        import scipy.sparse as sp

        q = x_left.shape[1]
        a_buf, b_buf, p_buf, ones, cols = self._buffers_for(out.dtype, q)
        same = self.symmetric and x_left is x_right
        unit = self.unit
        for u0, u1, t0, nloc, indptr, pads in self._chunks:
            nu, s, e = u1 - u0, u0 * unit, u1 * unit
            # mode="wrap": with out= and the default mode numpy buffers the gather (2x).
            a = np.take(x_left, self.left[s:e], axis=0, out=a_buf[:e - s], mode="wrap")
            a[pads] = 0
            b = a if same else np.take(x_right, self.right[s:e], axis=0, out=b_buf[:e - s],
                                       mode="wrap")
            p = np.matmul(a.reshape(nu, unit * q, CAMERA_SIZE).transpose(0, 2, 1),
                          b.reshape(nu, unit * q, CAMERA_SIZE), out=p_buf[:nu])
            reduce = sp.csr_matrix((ones[:nu], cols[:nu], indptr), shape=(nloc, nu))
            sums = reduce @ p.reshape(nu, BLOCK)
            if sign == 1.0:
                out[t0:t0 + nloc] += sums
            else:
                out[t0:t0 + nloc] -= sums


def choose_unit(counts: np.ndarray, max_waste: float = 1.2) -> int:
    """The largest pairs-per-unit in 16, 8, 4, 2, 1 whose padding stays under max_waste."""
    total = max(int(counts.sum()), 1)
    for unit in (16, 8, 4, 2):
        if int((-(-counts // unit)).sum()) * unit <= max_waste * total:
            return unit
    return 1


class SchurStructure:
    """Index structure of the reduced camera system, computed once per solve.

    Per-step arrays are kept in point-major observation order (`point_order`), so V's
    sums are contiguous and Zt is directly the data of the points x cameras BSR matrix.
    `pairs=True` builds every observation pair of every point (the full S pattern, for
    cholmod); `pairs=False` only the pairs that land on diagonal blocks (the Schur-Jacobi
    preconditioner of pcg). `threads`: how many CPU threads its per-step loops (the point
    elimination, U, the camera-major products) run in (`solver.parallel`).
    """

    def __init__(self, camera_index: np.ndarray, point_index: np.ndarray, num_cameras: int,
                 num_points: int, *, pairs: bool = True, chunk: int = DEFAULT_CHUNK,
                 threads: int = 1) -> None:
        self.threads = max(1, int(threads))
        self.camera_index = np.ascontiguousarray(camera_index, dtype=np.intp)
        self.point_index = np.ascontiguousarray(point_index, dtype=np.intp)
        self.num_cameras = int(num_cameras)
        self.num_points = int(num_points)
        self.num_observations = len(self.camera_index)
        self._check_indices()
        order = np.argsort(self.point_index, kind="stable")
        self.point_order = None if np.array_equal(order, np.arange(len(order))) else order
        # Point-major input (as the solver's locality order makes it) is used as it is.
        in_place = self.point_order is None
        self.sorted_camera = self.camera_index if in_place else self.camera_index[order]
        self.sorted_point = self.point_index if in_place else self.point_index[order]
        self.point_indptr = np.zeros(self.num_points + 1, dtype=np.int32)
        np.cumsum(np.bincount(self.point_index, minlength=self.num_points),
                  out=self.point_indptr[1:])
        self._chunk = chunk
        if pairs:
            self.schur_pairs = self._full_pattern(*self._observation_pairs(True))
        else:  # the diagonal blocks alone; their pairs are built on first use
            self.block_rows = self.block_cols = np.arange(self.num_cameras)
            self.num_blocks = self.num_cameras
            self.diagonal_block = np.arange(self.num_cameras)
        self.camera_major = np.argsort(self.sorted_camera, kind="stable")
        self.camera_indptr = np.zeros(self.num_cameras + 1, dtype=np.int32)
        np.cumsum(np.bincount(self.camera_index, minlength=self.num_cameras),
                  out=self.camera_indptr[1:])
        # Camera ranges of about equal observation counts, one per thread.
        self.camera_parts = balanced_ranges(self.camera_indptr, self.threads)
        self.camera_major_products = (self.num_observations
                                      >= CAMERA_MAJOR_MIN_OBSERVATIONS * max(self.num_cameras, 1))
        # Observations (in the Jacobian's order) camera by camera, for per-camera Gram sums.
        self.camera_observations = (self.camera_major if self.point_order is None
                                    else self.point_order[self.camera_major])
        self.observation_chunks = self._point_aligned_chunks(OBSERVATION_CHUNK)
        # Runs of whole chunks of about equal observation counts, one per thread.
        chunk_ends = np.r_[0, [e for _, e, _, _ in self.observation_chunks]]
        self.chunk_parts = balanced_ranges(chunk_ends, self.threads)
        self._workspaces: dict[np.dtype, dict[str, object]] = {}

    def _full_pattern(self, a: np.ndarray, b: np.ndarray) -> PairReducer:
        """Set the stored blocks of S from every observation pair (a, b) and return their
        `PairReducer`."""
        # Block (row i, column j), i >= j, keyed column-major: the CSC order of S's lower half.
        keys = self.sorted_camera[b] * self.num_cameras + self.sorted_camera[a]
        order = np.argsort(keys)
        a, b, keys = a[order], b[order], keys[order]
        del order
        diag_keys = np.arange(self.num_cameras) * (self.num_cameras + 1)
        unique = np.union1d(keys[np.r_[True, keys[1:] != keys[:-1]]], diag_keys)
        self.block_rows = unique % self.num_cameras
        self.block_cols = unique // self.num_cameras
        self.num_blocks = len(unique)
        self.diagonal_block = np.searchsorted(unique, diag_keys)
        return PairReducer(a, b, np.searchsorted(unique, keys), self.num_blocks, self._chunk)

    @cached_property
    def schur_pairs(self) -> PairReducer:
        """The observation pairs summed into S's stored blocks (set at construction with
        `pairs=True`; otherwise those of the diagonal blocks, built when first needed: `pcg`
        on many observations per camera never needs them, and they took ~0.5 s to build at
        3.6e6 observations)."""
        a, b = self._observation_pairs(False)
        return PairReducer(a, b, self.sorted_camera[a], self.num_cameras, self._chunk)

    @cached_property
    def camera_pairs(self) -> PairReducer:
        """Each observation with itself, by camera: U's sums where cameras have few
        observations (`SchurStep.camera_hessian`)."""
        obs = np.arange(self.num_observations)
        return PairReducer(obs, obs, self.camera_index, self.num_cameras, self._chunk)

    def _point_aligned_chunks(self, size: int) -> list[tuple[int, int, int, int]]:
        """(first obs, end obs, first point, end point) ranges of about `size` point-major
        observations, cut at point boundaries so each chunk holds whole points."""
        cuts = np.searchsorted(self.point_indptr, np.arange(0, self.num_observations, size))
        bounds = distinct_sorted(np.r_[cuts, self.num_points])
        ptr = self.point_indptr
        return [(int(ptr[p0]), int(ptr[p1]), int(p0), int(p1))
                for p0, p1 in zip(bounds[:-1], bounds[1:], strict=True)]

    @cached_property
    def zp_columns(self) -> np.ndarray:
        """Block columns (cameras) of Zt's point-major rows, int32 (numpy path only)."""
        return self.sorted_camera.astype(np.int32)

    @cached_property
    def zc_columns(self) -> np.ndarray:
        """Block columns (points) of Zt's camera-major rows, int32 (numpy path only)."""
        return self.sorted_point[self.camera_major].astype(np.int32)

    def _check_indices(self) -> None:
        for name, index, n in (("camera", self.camera_index, self.num_cameras),
                               ("point", self.point_index, self.num_points)):
            if len(index) and (index.min() < 0 or index.max() >= n):
                raise ValueError(f"{name} index out of range [0, {n})")
        if len(self.point_index) != self.num_observations:
            raise ValueError("camera_index and point_index differ in length")

    def _observation_pairs(self, pairs: bool) -> tuple[np.ndarray, np.ndarray]:
        """Pairs (a, b) of point-major positions of one point with camera[a] >= camera[b].

        Same-camera pairs of distinct observations (a point seen twice by one camera)
        appear in both orders, so each such block gets Zt_a^T Zt_b + Zt_b^T Zt_a.
        """
        n = self.num_observations
        counts = np.diff(self.point_indptr).astype(np.intp)
        if not pairs:
            a = b = np.arange(n)
        else:
            pos = np.arange(n) - np.repeat(self.point_indptr[:-1], counts)
            partners = np.repeat(counts, counts) - pos
            a = np.repeat(np.arange(n), partners)
            b = a + (np.arange(len(a)) - np.repeat(np.cumsum(partners) - partners, partners))
            del pos, partners
            ca, cb = self.sorted_camera[a], self.sorted_camera[b]
            swap = ca < cb
            a, b = np.where(swap, b, a), np.where(swap, a, b)
            del ca, cb, swap
        dup_a, dup_b = self._duplicate_pairs(pairs)
        return np.concatenate([a, dup_a]), np.concatenate([b, dup_b])

    def _duplicate_pairs(self, reversed_only: bool) -> tuple[np.ndarray, np.ndarray]:
        """Pairs of distinct point-major positions sharing camera and point (usually none):
        both orders, or with `reversed_only` only those the pair generation did not make."""
        key = self.sorted_camera * self.num_points + self.sorted_point
        order = np.argsort(key, kind="stable")
        sorted_key = key[order]
        starts = np.flatnonzero(np.r_[True, sorted_key[1:] != sorted_key[:-1]])
        lengths = np.diff(np.r_[starts, len(key)])
        pairs = [(x, y) for s, n in zip(starts[lengths > 1], lengths[lengths > 1], strict=True)
                 for x in order[s:s + n] for y in order[s:s + n]
                 if (x > y if reversed_only else x != y)]
        if not pairs:
            empty = np.empty(0, dtype=np.intp)
            return empty, empty
        a, b = np.array(pairs, dtype=np.intp).T
        return a, b

    @staticmethod
    def _scratch(width: int, dtype: np.dtype) -> dict[str, object]:
        """One thread's chunk-sized buffers (see `workspace`): the gathered inputs and the
        per-observation products in `dtype`, the elimination's float64 terms."""
        wide = None if dtype == np.float64 else {
            "jp": np.empty((width, 2, POINT_SIZE)),
            "r": np.empty((width, 2)),
        }
        return {"jc": np.empty((width, 2, CAMERA_SIZE), dtype),
                "jp": np.empty((width, 2, POINT_SIZE), dtype),
                "r": np.empty((width, 2), dtype),
                "a": np.empty((width, POINT_SIZE, 2), dtype),
                "zt": np.empty((width, POINT_SIZE, CAMERA_SIZE), dtype),
                "terms": np.empty((width, CAMERA_SIZE), dtype),
                "grams": np.empty((width, len(LOWER))),
                "g": np.empty((width, POINT_SIZE)),
                "y": np.empty((width, 2)),
                "wide": wide}

    def workspace(self, dtype: np.dtype) -> dict[str, object]:
        """Per-dtype buffers and per-chunk summation matrices reused by every step (the
        buffers' contents are valid until the next step).

        A step takes "zt" (and the operator's products) from its own dtype's workspace and
        the chunk-sized input buffers ("scratch", one set per thread) from its Jacobian's.
        The summation matrices are float64 (one set, shared by every dtype), and a
        scratch's "wide" holds float64 copies of a chunk's point blocks and residuals for a
        float32 Jacobian (None for float64): the per-point elimination accumulates in
        float64 whatever the dtypes (`SchurStep`).
        """
        dtype = np.dtype(dtype)
        if dtype not in self._workspaces:
            n = self.num_observations
            chunk_sums = next((ws["chunk_sums"] for ws in self._workspaces.values()), None)
            if chunk_sums is None:
                chunk_sums = [
                    (summation_matrix(self.sorted_point[s:e] - p0, p1 - p0, np.float64),
                     summation_matrix(self.sorted_camera[s:e], self.num_cameras, np.float64),
                     self.sorted_point[s:e] - p0)
                    for s, e, p0, p1 in self.observation_chunks]
            width = max((e - s for s, e, _, _ in self.observation_chunks), default=0)
            self._workspaces[dtype] = {
                "zt": np.empty((n, POINT_SIZE, CAMERA_SIZE), dtype),
                "scratch": [self._scratch(width, dtype) for _ in self.chunk_parts],
                "chunk_sums": chunk_sums,
            }
        return self._workspaces[dtype]


def batched_cholesky_inverse(v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(L^-1, ok) for a stack of symmetric 3x3 matrices V = L L^T, in closed form.

    About 20x faster than np.linalg.inv on many tiny matrices; `ok[p]` is False where V_p
    is not numerically positive definite (its rows of L^-1 are then not finite). Computed
    and returned in float64 for any input: the closed form loses cond(V_p) digits (up to
    ~3e4 on Ladybug), which float32 cannot spare, so float32 callers round the result.
    """
    a = v.reshape(-1, 9).astype(np.float64, copy=False)
    with np.errstate(invalid="ignore", divide="ignore"):
        l00 = np.sqrt(a[:, 0])
        l10 = a[:, 3] / l00
        l20 = a[:, 6] / l00
        l11 = np.sqrt(a[:, 4] - l10 * l10)
        l21 = (a[:, 7] - l20 * l10) / l11
        l22 = np.sqrt(a[:, 8] - l20 * l20 - l21 * l21)
        inv = np.zeros_like(a)
        inv[:, 0] = 1 / l00
        inv[:, 4] = 1 / l11
        inv[:, 8] = 1 / l22
        inv[:, 3] = -l10 * inv[:, 0] * inv[:, 4]
        inv[:, 7] = -l21 * inv[:, 4] * inv[:, 8]
        inv[:, 6] = -(l20 * inv[:, 0] + l21 * inv[:, 3]) * inv[:, 8]
    ok = np.isfinite(inv).all(axis=1) & (a[:, 0] > 0)
    return inv.reshape(-1, 3, 3), ok


class SchurStep:
    """What one LM step's Schur elimination needs, computed from the Jacobian blocks.

    Holds L_p^-1 (point blocks), Zt (point-major observations x 3 x 9, in the structure's
    reused buffer: valid until the next step), the reduced right-hand side and the damped
    camera diagonal; builds S blocks, applies S, back-substitutes the points. When a point
    block is not positive definite (`points_ok` False) it stops there.

    `dtype` is the step's type (what CG streams; the Jacobian's by default). A float64
    Jacobian with dtype float32 (the `mixed` pcg) gives the float32 step of its rounded
    blocks, to float32 rounding, without a float32 copy of J: the per-point algebra reads
    the float64 blocks and only the results are rounded.
    """

    def __init__(self, structure: SchurStructure, jacobian: BAJacobian, residual: np.ndarray,
                 diagonal: np.ndarray, dtype: np.dtype | None = None) -> None:
        self.structure = st = structure
        self.jacobian = jacobian
        self.dtype = dtype = np.dtype(jacobian.dtype if dtype is None else dtype)
        nc = CAMERA_SIZE * st.num_cameras
        d2 = np.square(np.asarray(diagonal, dtype=jacobian.dtype))
        self.camera_d2 = d2[:nc].reshape(-1, CAMERA_SIZE).astype(dtype, copy=False)
        point_d2 = d2[nc:].reshape(-1, POINT_SIZE)
        ws = st.workspace(jacobian.dtype)
        self.zt = st.workspace(dtype)["zt"]
        self.point_inverse = np.empty((st.num_points, POINT_SIZE, POINT_SIZE), dtype)
        self.scaled_gp = np.empty((st.num_points, POINT_SIZE), dtype)
        r2 = np.asarray(residual, dtype=jacobian.dtype).reshape(-1, 2)
        chunks = list(zip(st.observation_chunks, ws["chunk_sums"], strict=True))

        def eliminate(i: int, part: tuple[int, int]) -> tuple[int, np.ndarray]:
            """Chunks part[0]..part[1]-1 with thread i's buffers: (bad points, its rhs)."""
            scratch, narrow = ws["scratch"][i], st.workspace(dtype)["scratch"][i]
            rhs, bad = np.zeros((st.num_cameras, CAMERA_SIZE)), 0
            # Chunks of whole points, small enough to stay in cache: V, L^-1, Zt, rhs in
            # one pass.
            with np.errstate(invalid="ignore", divide="ignore"):
                for (s, e, p0, p1), sums in chunks[part[0]:part[1]]:
                    jc, jp, r = self._chunk_inputs(jacobian, r2, s, e, scratch)
                    bad += self._eliminate_chunk(jc, jp, r, point_d2[p0:p1], sums,
                                                 slice(s, e), slice(p0, p1), rhs, scratch,
                                                 narrow)
            return bad, rhs

        parts = run_parts(eliminate, st.chunk_parts)
        self.num_bad_points = sum(bad for bad, _ in parts)
        rhs = parts[0][1]
        for _, more in parts[1:]:
            rhs += more
        self.points_ok = self.num_bad_points == 0
        self.exact_camera_hessian: np.ndarray | None = None   # set by camera_hessian
        self.rhs = rhs.ravel().astype(dtype, copy=False)
        import scipy.sparse as sp

        self.zp = sp.bsr_matrix((self.zt, st.zp_columns, st.point_indptr),
                                shape=(POINT_SIZE * st.num_points, nc))

    def _chunk_inputs(self, jacobian: BAJacobian, r2: np.ndarray, s: int, e: int,
                      scratch: dict) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The chunk's Jacobian blocks and residuals in point-major order (views if the
        observations already are point-major, as BAL files are)."""
        order = self.structure.point_order
        if order is None:
            return jacobian.camera_blocks[s:e], jacobian.point_blocks[s:e], r2[s:e]
        idx, n = order[s:e], e - s
        return (np.take(jacobian.camera_blocks, idx, axis=0, out=scratch["jc"][:n],
                        mode="wrap"),
                np.take(jacobian.point_blocks, idx, axis=0, out=scratch["jp"][:n], mode="wrap"),
                np.take(r2, idx, axis=0, out=scratch["r"][:n], mode="wrap"))

    def _eliminate_chunk(self, jc: np.ndarray, jp: np.ndarray, r: np.ndarray,
                         point_d2: np.ndarray, sums: tuple, obs: slice, points: slice,
                         rhs: np.ndarray, scratch: dict, narrow: dict) -> int:
        """Fill L^-1, scaled g_p and Zt of the chunk's points, add its part of the reduced
        right-hand side -g_c + W V^-1 g_p (float64 `rhs`); return how many of its V_p are
        not SPD. `scratch`, `narrow`: the calling thread's buffers in the Jacobian's and the
        step's dtype. Products of the per-observation blocks are `block_products`' (no
        stacked matmul: see there).

        V_p, L_p^-1, g_p, L_p^-1 g_p and the right-hand side are computed in float64 for any
        step dtype, as mixed-precision solvers do: they cost little next to the CG
        iterations, while in float32 they lose cond(V_p) digits and b cancels (on Ladybug,
        float32 arithmetic is 1e-4 off for L^-1 and 1e-5 for b). Only what CG streams is
        rounded to the step's dtype: L^-1, L^-1 g_p and Zt, the last formed from the
        rounded L^-1 and blocks, as the OpenCL kernels do.
        """
        point_sum, camera_sum, local = sums
        n = len(jp)
        wide = scratch["wide"]
        if wide is None:
            jp_w, r_w = jp, r
        else:  # float64 copies: mixed-dtype products would cast inside, 3x slower
            jp_w, r_w = wide["jp"][:n], wide["r"][:n]
            np.copyto(jp_w, jp)
            np.copyto(r_w, r)
        v = np.zeros((len(point_d2), POINT_SIZE * POINT_SIZE))
        v[:, LOWER] = point_sum @ lower_grams(jp_w, scratch["grams"][:n])
        v[:, ::4] += point_d2
        linv, ok = batched_cholesky_inverse(v)
        self.point_inverse[points] = linv
        g_p = point_sum @ transposed_times_vector(jp_w, r_w, scratch["g"][:n])
        sgp = np.einsum("kij,kj->ki", linv, g_p)
        self.scaled_gp[points] = sgp
        # Zt_k = (L_p^-1 Jp_k^T) Jc_k in the step's dtype, from the rounded L^-1 and blocks.
        dtype = self.dtype
        lower = self.point_inverse[points].reshape(-1, POINT_SIZE * POINT_SIZE)[local]
        jp_s, jc_s = jp, jc
        if jp.dtype != dtype:
            jp_s, jc_s = narrow["jp"][:n], narrow["jc"][:n]
            np.copyto(jp_s, jp)
            np.copyto(jc_s, jc)
        a = lower_times_transposed(lower, jp_s, narrow["a"][:n])
        outer_sum(a, jc_s, self.zt[obs], narrow["zt"][:n])
        # Per observation Zt_k^T (L_p^-1 g_p) - Jc_k^T r_k = Jc_k^T (Jp_k u_p - r_k) with
        # u_p = V_p^-1 g_p: 2-vectors instead of 3x9 blocks, then summed by camera. y_k,
        # where the terms cancel, is float64; its product with Jc_k is formed in the
        # Jacobian's dtype (as the kernels form their terms) and summed in float64.
        u = np.einsum("kji,kj->ki", linv, sgp)
        y = times_vector(jp_w, u[local], scratch["y"][:n])
        y -= r_w
        terms = transposed_times_vector(jc, y.astype(jc.dtype, copy=False),
                                        scratch["terms"][:n])
        rhs += camera_sum @ terms
        return int((~ok).sum())

    def camera_hessian(self) -> np.ndarray:
        """U + D_c^2 as num_cameras x 81 (each row a 9x9 block), in the step's dtype (from
        the Jacobian's blocks, rounded as they are gathered).

        A float32 step of float32 blocks with camera-major products also keeps U + D_c^2
        summed in float64 (`exact_camera_hessian`): the Schur-Jacobi blocks U - sum Zt^T Zt
        cancel, and the kernels sum them in double too.
        """
        st = self.structure
        jc = self.jacobian.camera_blocks
        self.exact_camera_hessian = None
        if st.camera_major_products:
            exact = self.dtype == np.float32 and jc.dtype == np.float32
            u_acc = self._camera_grams(jc, np.float64 if exact else None)
            if exact:
                self.exact_camera_hessian = u_acc.copy()
                self.exact_camera_hessian[:, ::CAMERA_SIZE + 1] += self.camera_d2
            u = u_acc.astype(self.dtype, copy=False)
        else:
            u = np.zeros((st.num_cameras, BLOCK), dtype=self.dtype)
            st.camera_pairs.accumulate(jc, jc, u)
        u[:, ::CAMERA_SIZE + 1] += self.camera_d2
        return u

    def _camera_grams(self, jc: np.ndarray, dtype: np.dtype | None = None) -> np.ndarray:
        """U_c = Jc_c^T Jc_c per camera (num_cameras x 81, in the Jacobian's dtype or
        `dtype`): the camera's 2x9 blocks gathered into one 2n_c x 9 array, one BLAS Gram
        product."""
        st = self.structure
        ptr = st.camera_indptr
        rows = jc.reshape(len(jc), 2 * CAMERA_SIZE)
        u = np.empty((st.num_cameras, CAMERA_SIZE, CAMERA_SIZE), dtype or jc.dtype)

        def grams(_: int, part: tuple[int, int]) -> None:
            lo, hi = part
            width = int(np.diff(ptr[lo:hi + 1]).max(initial=0))
            gathered = np.empty((width, 2 * CAMERA_SIZE), jc.dtype)
            for c in range(lo, hi):
                a, b = int(ptr[c]), int(ptr[c + 1])
                g = np.take(rows, st.camera_observations[a:b], axis=0, out=gathered[:b - a],
                            mode="wrap").reshape(-1, CAMERA_SIZE).astype(u.dtype, copy=False)
                np.dot(g.T, g, out=u[c])

        run_parts(grams, st.camera_parts)
        return u.reshape(st.num_cameras, BLOCK)

    def schur_blocks(self, camera_hessian: np.ndarray | None = None) -> np.ndarray:
        """The stored blocks of S (num_blocks x 81, block [r, c] = S[9i + r, 9j + c]).

        `camera_hessian` is U + D_c^2 when the caller already has it.
        """
        st = self.structure
        blocks = np.zeros((st.num_blocks, BLOCK), dtype=self.dtype)
        st.schur_pairs.accumulate(self.zt, self.zt, blocks, sign=-1.0)
        if camera_hessian is None:
            camera_hessian = self.camera_hessian()
        blocks[st.diagonal_block] += camera_hessian
        return blocks

    def reduced_operator(self, camera_hessian: np.ndarray) -> ImplicitSchurOperator:
        """S as an operator that never forms S (for CG)."""
        return ImplicitSchurOperator(self, camera_hessian)

    def _point_sums(self, xc: np.ndarray) -> np.ndarray:
        """sum over observations k of point p of Zt_k x_c[camera k] = L_p^-1 (W^T x)_p."""
        return (self.zp @ xc.ravel()).reshape(-1, POINT_SIZE)

    def back_substitute(self, camera_step: np.ndarray,
                        operator: ImplicitSchurOperator | None = None) -> np.ndarray:
        """Full step [d_c, d_p] with d_p = V^-1 (-g_p - W^T d_c).

        With `operator` (this step's) its point sums W^T d_c are used: camera-major
        products are faster than the BSR one.
        """
        if operator is None:
            sums = self._point_sums(camera_step.reshape(-1, CAMERA_SIZE))
        else:
            sums = operator.point_sums(camera_step).reshape(-1, POINT_SIZE)
        y = sums + self.scaled_gp
        point_step = -np.einsum("kji,kj->ki", self.point_inverse, y)   # -L^-T y
        return np.concatenate([camera_step.ravel(), point_step.ravel()]).astype(
            self.dtype, copy=False)




class ImplicitSchurOperator:
    """x -> S x = (U + D_c^2) x - Zc (Zp x), O(nobs) per product, S never formed.

    Zp x sums Zt_k x_c[camera k] by point (the 3-vectors L_p^-1 (W^T x)_p); Zc y sums
    Zt_k^T y[point k] by camera. Both are computed by a `CameraMajorZ` when cameras have
    many observations on average, else by a `BlockSparseZ`; it is built once per structure
    and dtype (in its workspace) and loaded with each step's Zt, so an operator is valid
    until the next step of its structure.
    """

    def __init__(self, step: SchurStep, camera_hessian: np.ndarray) -> None:
        st = self.structure = step.structure
        ws = st.workspace(step.dtype)
        if "z_products" not in ws:
            products = CameraMajorZ if st.camera_major_products else BlockSparseZ
            ws["z_products"] = products(st, step.dtype)
        self.z = ws["z_products"]
        self.z.load(step)
        self.dtype = step.dtype
        self._step, self._camera_hessian = step, camera_hessian
        nc = CAMERA_SIZE * st.num_cameras
        diag = np.arange(st.num_cameras + 1, dtype=np.int32)
        import scipy.sparse as sp

        self.hessian = sp.bsr_matrix(
            (camera_hessian.reshape(-1, CAMERA_SIZE, CAMERA_SIZE), diag[:-1], diag),
            shape=(nc, nc))

    def diagonal_blocks(self) -> np.ndarray:
        """The 9x9 diagonal blocks of S, num_cameras x 81 (the Schur-Jacobi preconditioner):
        U_c + D_c^2 - sum over the camera's observations of Zt_k^T Zt_k, one Gram product
        Z_c Z_c^T per camera where the camera-major copy allows it."""
        exact = self._step.exact_camera_hessian
        if exact is not None:
            gram = self.z.gram_blocks(exact.dtype)
            if gram is not None:
                return exact - gram
        gram = self.z.gram_blocks()
        if gram is None:
            st = self.structure
            return self._step.schur_blocks(self._camera_hessian)[st.diagonal_block]
        return self._camera_hessian - gram

    def point_sums(self, x: np.ndarray) -> np.ndarray:
        """Zp x (3 per point) for a camera vector x."""
        return self.z.point_sums(np.asarray(x, self.dtype))

    def camera_sums(self, y: np.ndarray) -> np.ndarray:
        """Zc y (9 per camera) for a point vector y."""
        return self.z.camera_sums(np.asarray(y, self.dtype))

    def matvec(self, x: np.ndarray) -> np.ndarray:
        x = np.asarray(x, self.dtype)
        return self.hessian @ x - self.z.camera_sums(self.z.point_sums(x))


class BlockSparseZ:
    """Zp and Zc as scipy BSR matrices: Zp (3x9 blocks) is the step's point-major Zt as is,
    Zc (9x3 blocks Zt_k^T) one transposing gather per step. Their products are scalar loops
    over the blocks, in float32 only ~15 % faster than in float64."""

    def __init__(self, structure: SchurStructure, dtype: np.dtype) -> None:
        self.structure = structure
        self._zc = np.empty((structure.num_observations, CAMERA_SIZE, POINT_SIZE), dtype)

    def load(self, step: SchurStep) -> None:
        st = self.structure
        self.by_point = step.zp
        np.take(step.zt.transpose(0, 2, 1), st.camera_major, axis=0, out=self._zc, mode="wrap")
        import scipy.sparse as sp

        self.by_camera = sp.bsr_matrix((self._zc, st.zc_columns, st.camera_indptr),
                                       shape=(CAMERA_SIZE * st.num_cameras,
                                              POINT_SIZE * st.num_points))

    def gram_blocks(self, dtype: np.dtype | None = None) -> None:
        """Not computed here: `SchurStep.schur_blocks` sums them."""
        return None

    def point_sums(self, x: np.ndarray) -> np.ndarray:
        return self.by_point @ x

    def camera_sums(self, y: np.ndarray) -> np.ndarray:
        return self.by_camera @ y


class CameraMajorZ:
    """Zt copied once per step camera by camera into zero-padded groups: cameras sorted by
    observation count are cut into groups whose counts differ by at most
    `CAMERA_GROUP_WASTE`, and group g is one (cameras x 9 x 3W_g) array, W_g its largest
    count; column 3j + i of a camera's 9 x 3W_g slice is row i of Zt for its j-th
    observation, and the columns past its own count stay zero.

    Then each half of S x is one batched matmul per group and thread, memory-bound BLAS on
    contiguous memory (in float32 half the float64 time): the per-observation rows of Zp x
    are x_c^T Z_c, summed by point (a sparse product: index-bound, serial), and (Zc y)_c is
    Z_c y_c with y gathered per observation. One call per group rather than one BLAS call
    per camera keeps the threads from handing the GIL to each other a thousand times a
    product: with per-camera calls a second thread made S x slower on a 2-core VM.
    """

    def __init__(self, structure: SchurStructure, dtype: np.dtype) -> None:
        st = self.structure = structure
        self.dtype = np.dtype(dtype)
        counts = np.diff(st.camera_indptr).astype(np.intp)
        self.camera_order = np.argsort(counts, kind="stable")
        self.groups = camera_groups(counts[self.camera_order], CAMERA_GROUP_WASTE)
        widths = np.repeat([w for _, _, w in self.groups],
                           [b - a for a, b, _ in self.groups]).astype(np.intp)
        first_row = np.r_[0, np.cumsum(widths)]       # padded rows, in camera_order
        total = int(first_row[-1])
        block = POINT_SIZE * CAMERA_SIZE
        flat = np.zeros(total * block, dtype)
        self._rows = np.zeros((total, POINT_SIZE), dtype)
        self._camera_out = np.empty((st.num_cameras, CAMERA_SIZE), dtype)
        rows = self._rows.ravel()
        self._z, self._row_groups, self._out_groups = [], [], []
        for a, b, w in self.groups:
            lo, hi = int(first_row[a]), int(first_row[b])
            self._z.append(flat[block * lo:block * hi].reshape(b - a, CAMERA_SIZE, POINT_SIZE * w))
            self._row_groups.append(rows[POINT_SIZE * lo:POINT_SIZE * hi].reshape(b - a, 1, -1))
            self._out_groups.append(self._camera_out[a:b].reshape(b - a, CAMERA_SIZE, 1))
        # The padded row of each camera-major observation, and each padded row's point.
        rank = np.empty_like(self.camera_order)
        rank[self.camera_order] = np.arange(len(rank))
        self.points = st.sorted_point[st.camera_major]
        cameras = st.sorted_camera[st.camera_major]
        padded = first_row[rank[cameras]] + (np.arange(len(cameras))
                                              - st.camera_indptr[cameras])
        self.row_points = np.zeros(total, np.intp)
        self.row_points[padded] = self.points
        point_sum = summation_matrix(self.points, st.num_points, dtype, columns=padded,
                                     width=total)
        # Point ranges of about equal observation counts, one product each (scipy's sparse
        # products release the GIL: 27 -> 19 ms in float32 on two threads at 3.6e6 rows).
        self._point_sums = [(a, b, point_sum[a:b]) for a, b in
                            balanced_ranges(point_sum.indptr, st.threads)]
        # Pieces for `run_parts`: (group, first, end) camera slices and padded row ranges,
        # several per thread so that a late thread's share is taken by the others.
        pieces = PIECES_PER_THREAD * st.threads
        self._load_pieces = balanced_ranges(first_row, pieces)   # cameras, in camera_order
        self._pieces = [(g, max(lo, a) - a, min(hi, b) - a) for lo, hi in self._load_pieces
                        for g, (a, b, _) in enumerate(self.groups) if max(lo, a) < min(hi, b)]
        self._row_pieces = balanced_ranges(np.arange(total + 1), pieces)
        self._camera_slices = [(self._z[g][j, :, :POINT_SIZE * (e - s)], s, e)
                               for g, (a, b, _) in enumerate(self.groups)
                               for j, (s, e) in enumerate(
                                   (int(st.camera_indptr[c]), int(st.camera_indptr[c + 1]))
                                   for c in self.camera_order[a:b])]
        self._gathered = [np.empty((int(counts.max(initial=0)), block), dtype)
                          for _ in self._load_pieces]
        # A camera seeing a point twice adds cross terms Zt_a^T Zt_b to its diagonal block of
        # S (within a camera the observations are in point order).
        self.distinct = not np.any((self.points[1:] == self.points[:-1])
                                   & (cameras[1:] == cameras[:-1]))

    def load(self, step: SchurStep) -> None:
        zt = step.zt.reshape(len(self.points), -1)
        order = self.structure.camera_major

        def copy(i: int, part: tuple[int, int]) -> None:
            lo, hi = part
            for z, a, b in self._camera_slices[lo:hi]:
                rows = np.take(zt, order[a:b], axis=0, out=self._gathered[i][:b - a],
                               mode="wrap")
                np.copyto(z, rows.reshape(-1, CAMERA_SIZE).T)

        run_parts(copy, self._load_pieces, self.structure.threads)

    def gram_blocks(self, dtype: np.dtype | None = None) -> np.ndarray | None:
        """Per camera sum of Zt_k^T Zt_k (num_cameras x 81; summed in `dtype` if given), or
        None where a camera sees a point more than once."""
        if not self.distinct:
            return None
        dtype = self.dtype if dtype is None else np.dtype(dtype)
        gram = np.empty((self.structure.num_cameras, CAMERA_SIZE, CAMERA_SIZE), dtype)
        inner = self._z[0].dtype != dtype

        def grams(_: int, piece: tuple[int, int, int]) -> None:
            g, j0, j1 = piece
            a = self.groups[g][0]
            out = gram[a + j0:a + j1]
            if inner:  # per camera: a whole group's cast would be a large temporary
                for z, o in zip(self._z[g][j0:j1], out, strict=True):
                    z = z.astype(dtype)
                    np.dot(z, z.T, out=o)
            else:
                z = self._z[g][j0:j1]
                np.matmul(z, z.transpose(0, 2, 1), out=out)

        run_parts(grams, self._pieces, self.structure.threads)
        result = np.empty_like(gram)
        result[self.camera_order] = gram
        return result.reshape(len(gram), -1)

    def point_sums(self, x: np.ndarray) -> np.ndarray:
        xs = x.reshape(-1, CAMERA_SIZE)[self.camera_order]

        def rows(_: int, piece: tuple[int, int, int]) -> None:
            g, j0, j1 = piece
            a = self.groups[g][0]
            np.matmul(xs[a + j0:a + j1, None, :], self._z[g][j0:j1],
                      out=self._row_groups[g][j0:j1])

        out = np.empty((self.structure.num_points, POINT_SIZE), self.dtype)

        def sums(_: int, part: tuple[int, int, sp.csr_matrix]) -> None:
            a, b, matrix = part
            out[a:b] = matrix @ self._rows

        run_parts(rows, self._pieces, self.structure.threads)
        run_parts(sums, self._point_sums, self.structure.threads)
        return out.ravel()

    def camera_sums(self, y: np.ndarray) -> np.ndarray:
        y3 = y.reshape(-1, POINT_SIZE)

        def gather(_: int, part: tuple[int, int]) -> None:
            a, b = part
            np.take(y3, self.row_points[a:b], axis=0, out=self._rows[a:b], mode="wrap")

        def sums(_: int, piece: tuple[int, int, int]) -> None:
            g, j0, j1 = piece
            np.matmul(self._z[g][j0:j1], self._row_groups[g][j0:j1].transpose(0, 2, 1),
                      out=self._out_groups[g][j0:j1])

        run_parts(gather, self._row_pieces, self.structure.threads)
        run_parts(sums, self._pieces, self.structure.threads)
        out = np.empty_like(self._camera_out)
        out[self.camera_order] = self._camera_out
        return out.ravel()


def camera_groups(sorted_counts: np.ndarray, waste: float) -> list[tuple[int, int, int]]:
    """(first, end, width) runs of ascending observation counts where every count is within
    a factor 1 + waste of the run's first (its padding), width the run's largest."""
    groups, i, n = [], 0, len(sorted_counts)
    while i < n:
        limit = int(max(sorted_counts[i], 1) * (1 + waste))
        j = max(int(np.searchsorted(sorted_counts, limit, side="right")), i + 1)
        groups.append((i, j, int(sorted_counts[j - 1])))
        i = j
    return groups
