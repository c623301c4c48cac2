"""The block structure of the shared-intrinsics reduced system (`ModelSchurSolver`).

An observation's camera-side Jacobian rows touch its image's pose (6 columns) and its
camera's intrinsics (k columns): together the image's "virtual camera" of w = 6 + k
columns, padded to the widest w. In that virtual numbering the reduced system is BAL's,

    S_v = sum_k Jc_k^T Jc_k - sum over pairs (a, b) of one point's observations of Zt_a^T Zt_b,

with one w x w block per pair of co-observing images (the lower ones, image a >= image b),
and the real S over [poses | shared intrinsics] is P^T S_v P, P the map from virtual to
real columns: an image's intrinsics columns are its camera's, so blocks of images sharing
a camera add up. `ModelPairs` finds, once per solve and from the Jacobian's fixed
pattern, the observation pairs sorted by block and where each entry of a block goes in the
lower triangle of S (dense, or CHOLMOD's compressed columns). Per step one compiled kernel
(`solver.backends.numba_model.reduced_values`) sums the blocks and adds them into S, or
the numpy reference below forms them with batched products and scatters them with one
`np.bincount`.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from ..errors import SolverError
from ..parallel import balanced_ranges, run_parts

POSE_SIZE = 6
# Pairs per numpy product in `pair_sums_reference`; blocks per pass of `_scatter`.
REFERENCE_CHUNK = 1 << 14
SCATTER_CHUNK = 1 << 12
# Ordered observation pairs made at a time by `_lower_pairs`.
PAIR_CHUNK = 1 << 20
# Entries of S (n x n) up to which the sparse pattern is ranked through a mark per entry
# (a byte and an int32 each: 80 MB at most) rather than a sort, ~15x faster.
RANK_MAX_ENTRIES = 1 << 24


def pair_sums_reference(left: np.ndarray, right: np.ndarray, target_ptr: np.ndarray,
                        x: np.ndarray, out: np.ndarray, sign: float) -> None:
    """out[t] += sign * sum over the pairs p of target t of x[left[p]]^T x[right[p]], for
    every target: the block sums of the numpy reference."""
    num_targets, w = out.shape[0], out.shape[1]
    target = np.repeat(np.arange(num_targets), np.diff(target_ptr))
    for s in range(0, len(left), REFERENCE_CHUNK):
        e = min(s + REFERENCE_CHUNK, len(left))
        products = np.einsum("pir,pic->prc", x[left[s:e]], x[right[s:e]])
        t0, t1 = int(target[s]), int(target[e - 1]) + 1
        summed = sp.csr_matrix((np.ones(e - s), (target[s:e] - t0, np.arange(e - s))),
                               shape=(t1 - t0, e - s)) @ products.reshape(e - s, w * w)
        out[t0:t1] += sign * summed.reshape(-1, w, w)


class ModelPairs:
    """Pairs, targets and the scatter of S_v into S, from the camera-side Jacobian's
    pattern (rows 2k and 2k+1 are observation k's) and each observation's point. S is
    dense, or CHOLMOD's lower triangle; `dense` None: dense where at least `dense_min_fill`
    of its image-pair blocks are there."""

    def __init__(self, camera_side: sp.csr_matrix, point_index: np.ndarray, num_points: int,
                 dense: bool | None, compiled: bool, threads: int,
                 dense_min_fill: float = 1.0) -> None:
        nc = camera_side.shape[1]
        indptr = camera_side.indptr.astype(np.int64)
        nobs = len(point_index)
        starts, widths = indptr[0:-1:2], indptr[1::2] - indptr[0:-1:2]
        if nobs == 0:
            raise SolverError("the problem has no observations: there is nothing to solve")
        if not np.array_equal(indptr[2::2] - indptr[1::2], widths):
            raise SolverError("internal: the two camera-side rows of an observation differ")
        self.width = w = int(widths.max())
        self.nc, self.nobs = nc, nobs
        slot = np.arange(w)
        inside = slot[None, :] < widths[:, None]
        position = np.where(inside, starts[:, None] + slot, -1)
        cols = np.where(inside, camera_side.indices[np.maximum(position, 0)], -1)
        second = np.where(inside, position + widths[:, None], -1)
        if not np.array_equal(np.where(inside, camera_side.indices[np.maximum(second, 0)],
                                       -1), cols):
            raise SolverError("internal: the two camera-side rows of an observation differ")
        image = cols[:, 0] // POSE_SIZE
        num_images = int(image.max()) + 1
        first_of = np.full(num_images, -1)
        first_of[image[::-1]] = np.arange(nobs)[::-1]
        seen = first_of >= 0
        colmap = np.full((num_images, w), -1)
        colmap[seen] = cols[first_of[seen]]
        if not np.array_equal(colmap[image], cols):
            raise SolverError("internal: observations of one image touch different columns")
        # The Jacobian's values of observation k, rows 0 and 1, padded with a zero slot.
        # (Only where camera models differ in width; otherwise the values are a reshape.)
        self.uniform = bool(np.all(widths == w))
        self.compiled = compiled
        self._indptr = camera_side.indptr
        self._padded: np.ndarray | None = None
        self._partials: list[np.ndarray] | None = None
        if not self.uniform and not compiled:
            self.gather = np.stack([np.where(inside, position, len(camera_side.data)),
                                    np.where(inside, second, len(camera_side.data))], axis=1)
            self._extended = np.zeros(len(camera_side.data) + 1)

        a, b = _lower_pairs(point_index, num_points, image)
        keys = image[a] * num_images + image[b]
        by_target = np.argsort(keys, kind="stable")
        self.left, self.right, keys = a[by_target], b[by_target], keys[by_target]
        starts = np.flatnonzero(np.r_[True, keys[1:] != keys[:-1]])
        target_keys = keys[starts]
        self.num_targets = len(target_keys)
        self.target_ptr = np.r_[starts, len(keys)].astype(np.int64)
        diagonal = np.searchsorted(target_keys, image * num_images + image)
        by_diagonal = np.argsort(diagonal, kind="stable")
        self.own = by_diagonal.astype(np.int64)
        self.own_ptr = np.zeros(self.num_targets + 1, dtype=np.int64)
        np.cumsum(np.bincount(diagonal, minlength=self.num_targets), out=self.own_ptr[1:])
        self.parts = balanced_ranges(self.target_ptr, max(1, threads) * 2)
        self.threads = threads
        if dense is None:
            blocks = num_images * (num_images + 1) // 2
            dense = self.num_targets >= dense_min_fill * blocks
        self._scatter(target_keys // num_images, target_keys % num_images, colmap, dense)

    def _scatter(self, rows_image: np.ndarray, cols_image: np.ndarray, colmap: np.ndarray,
                 dense: bool) -> None:
        """Where each entry of S_v goes in S's lower triangle (`dest`) and how many times
        (`weight`): 0 for padding and entries above the diagonal, 2 for the diagonal of an
        intrinsics block two images of one camera share in an off-diagonal block (it comes
        with its transpose), 1 otherwise."""
        nc = self.nc
        self.dense = dense
        if self.compiled:
            from ..backends.numba_camera import kernel_array
            from ..backends.numba_model import scatter_keys

            size = self.num_targets * colmap.shape[1] ** 2
            # Keys below nc^2 in S's index type: the dense case's keys are its dest.
            key = np.empty(size, dtype=np.int32 if nc * nc < 2 ** 31 - 1 else np.int64)
            self.weight = np.empty(size, dtype=np.int8)
            scatter_keys(kernel_array(rows_image, np.int64), kernel_array(cols_image, np.int64),
                         kernel_array(colmap, np.int64), int(nc), bool(dense), key, self.weight)
        else:
            key, self.weight = self._scatter_reference(rows_image, cols_image, colmap, dense)
        self._place(key, dense)

    def _scatter_reference(self, rows_image: np.ndarray, cols_image: np.ndarray,
                           colmap: np.ndarray, dense: bool) -> tuple[np.ndarray, np.ndarray]:
        """`_scatter`'s keys and weights by numpy, `SCATTER_CHUNK` blocks at a time (the
        reference of `numba_model.scatter_keys`)."""
        nc = self.nc
        keys, weights = [], []
        for t0 in range(0, self.num_targets, SCATTER_CHUNK):
            ri, ci = rows_image[t0:t0 + SCATTER_CHUNK], cols_image[t0:t0 + SCATTER_CHUNK]
            r, c = colmap[ri][:, :, None], colmap[ci][:, None, :]
            off = (ri != ci)[:, None, None]
            valid = (r >= 0) & (c >= 0) & (off | (r >= c))
            hi, lo = np.maximum(r, c), np.minimum(r, c)
            # Row-major for the dense lower triangle, column-major for CHOLMOD's.
            key = hi * nc + lo if dense else lo * nc + hi
            keys.append(np.where(valid, key, 0).ravel())
            weights.append((valid * (1 + (off & (r == c)))).astype(np.int8).ravel())
        return np.concatenate(keys), np.concatenate(weights)

    def _place(self, key: np.ndarray, dense: bool) -> None:
        """Each entry's destination in S's values (`dest`) and S's pattern, from its key."""
        nc = self.nc
        if dense:
            self.size = nc * nc
            self.diagonal = np.arange(nc) * (nc + 1)
            dest = key
        else:
            self.diagonal, dest, pattern = _lower_pattern(key, self.weight > 0, nc)
            self.size = len(pattern)
            self.indices = (pattern % nc).astype(np.int32)
            self.indptr = np.zeros(nc + 1, dtype=np.int32)
            np.cumsum(np.bincount(pattern // nc, minlength=nc), out=self.indptr[1:])
        self.dest = dest.astype(np.int32 if self.size < 2 ** 31 - 1 else np.int64, copy=False)

    def camera_blocks(self, data: np.ndarray) -> np.ndarray:
        """The camera-side values per observation, nobs x 2 x w (zero padding)."""
        if self.uniform:
            return data.reshape(self.nobs, 2, self.width)
        if self.compiled:
            from ..backends.numba_model import padded_blocks

            if self._padded is None:            # one buffer for the solve's steps
                self._padded = np.empty((self.nobs, 2, self.width))
            padded_blocks(self._indptr, data, self._padded)
            return self._padded
        self._extended[:-1] = data
        return self._extended[self.gather]

    def reduced(self, jc: np.ndarray, rows: np.ndarray, diagonal: np.ndarray
                ) -> np.ndarray:
        """S's lower triangle (dense nc x nc, or CHOLMOD's values in `indices`/`indptr`'s
        pattern) of sum Jc^T Jc - sum Zt_a^T Zt_b + diag(`diagonal`), Zt_k = B~_k^T Jc_k
        (`rows`: B~, nobs x 2 x 3). On the compiled path the array is this object's until
        the next call, which the caller may overwrite (a factorization in place)."""
        if self.compiled:
            from ..backends.numba_model import reduced_values

            # One values array per part, kept for the solve (S is dense: nc^2 each).
            if self._partials is None:
                self._partials = [np.zeros(self.size) for _ in self.parts]
            else:
                for array in self._partials:
                    array.fill(0.0)
            partial = self._partials

            def run(i: int, part: tuple[int, int]) -> None:
                reduced_values(self.own, self.own_ptr, jc, rows, self.left, self.right,
                               self.target_ptr, self.dest, self.weight, partial[i], *part)

            run_parts(run, self.parts, self.threads)
            values = partial[0]
            for more in partial[1:]:
                values += more
        else:
            w = self.width
            blocks = np.zeros((self.num_targets, w, w))
            zt = np.matmul(rows.transpose(0, 2, 1), jc)
            pair_sums_reference(self.own, self.own, self.own_ptr, jc, blocks, 1.0)
            pair_sums_reference(self.left, self.right, self.target_ptr, zt, blocks, -1.0)
            values = np.bincount(self.dest, blocks.ravel() * self.weight, minlength=self.size)
        values[self.diagonal] += diagonal
        return values.reshape(self.nc, self.nc) if self.dense else values


def _lower_pairs(point_index: np.ndarray, num_points: int, image: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Every ordered pair (a, b) of observations of one point with image[a] >= image[b],
    point by point, made `PAIR_CHUNK` pairs at a time (a point's c observations give c^2
    ordered pairs, so the temporaries stay bounded whatever the tracks' lengths)."""
    order = np.argsort(point_index, kind="stable")
    counts = np.bincount(point_index, minlength=num_points).astype(np.int64)
    point_start = np.cumsum(counts) - counts
    sq = counts * counts
    ends = np.cumsum(sq)
    lefts, rights = [], []
    p0 = 0
    while p0 < num_points:
        done = int(ends[p0 - 1]) if p0 else 0
        p1 = min(num_points, max(p0 + 1, int(np.searchsorted(ends, done + PAIR_CHUNK,
                                                                  side="right"))))
        total = int(ends[p1 - 1]) - done
        point = np.repeat(np.arange(p0, p1), sq[p0:p1])
        q = np.arange(total) - np.repeat(ends[p0:p1] - sq[p0:p1] - done, sq[p0:p1])
        per = counts[point]
        a = order[point_start[point] + q // per]
        b = order[point_start[point] + q % per]
        lower = image[a] >= image[b]
        lefts.append(a[lower])
        rights.append(b[lower])
        p0 = p1
    if not lefts:
        return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
    return np.concatenate(lefts), np.concatenate(rights)


def _lower_pattern(key: np.ndarray, valid: np.ndarray, nc: int
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The sorted distinct keys (column-major) of S's lower triangle, the diagonal always
    among them: (the diagonal's positions, each key's position, the pattern). Ranks from a
    mark per entry of S where that fits in `RANK_MAX_ENTRIES`, else a sort."""
    diagonal_keys = np.arange(nc) * (nc + 1)
    if nc * nc <= RANK_MAX_ENTRIES:
        mark = np.zeros(nc * nc, dtype=bool)
        mark[key[valid]] = True
        mark[diagonal_keys] = True
        rank = np.cumsum(mark, dtype=np.int64 if nc * nc >= 2 ** 31 else np.int32) - 1
        return rank[diagonal_keys], np.where(valid, rank[key], 0), np.flatnonzero(mark)
    pattern, inverse = np.unique(np.concatenate([key[valid], diagonal_keys]),
                                 return_inverse=True)
    dest = np.zeros(len(key), dtype=np.int64)
    dest[valid] = inverse[:-nc]
    return inverse[-nc:], dest, pattern
