"""Jacobian objects the LM driver and step solvers share.

The driver only needs the `Jacobian` protocol (products, column norms, column scaling);
step solvers that exploit bundle-adjustment structure accept `BAJacobian`, whose blocks
are kept per observation: 2x9 for the camera, 2x3 for the point. Parameter order is
all cameras (9 each, camera-major) then all points (3 each); residual order is
observation-major (u0, v0, u1, v1, ...).
"""

from __future__ import annotations

import sys
from collections.abc import Callable
from typing import TYPE_CHECKING, Protocol, runtime_checkable

import numpy as np

from .parallel import balanced_ranges, run_parts

if TYPE_CHECKING:
    import scipy.sparse as sp

    from .backends.numba_jacobian import JacobianKernels


def _is_sparse(matrix: object) -> bool:
    """Whether `matrix` is a scipy sparse matrix, without importing scipy.sparse (~0.1 s):
    where it is not imported, nothing is one."""
    sp = sys.modules.get("scipy.sparse")
    return sp is not None and sp.issparse(matrix)

CAMERA_SIZE = 9
POINT_SIZE = 3


@runtime_checkable
class Jacobian(Protocol):
    """What the LM driver needs of a Jacobian J (m residuals x n parameters)."""

    shape: tuple[int, int]
    dtype: np.dtype

    def matvec(self, x: np.ndarray) -> np.ndarray:
        """J @ x."""

    def rmatvec(self, r: np.ndarray) -> np.ndarray:
        """J.T @ r."""

    def column_norms_sq(self) -> np.ndarray:
        """diag(J.T @ J)."""

    def scale_columns(self, s: np.ndarray) -> None:
        """J <- J @ diag(s), in place."""


class MatrixJacobian:
    """A general Jacobian held as a dense array or a scipy sparse matrix."""

    def __init__(self, matrix: np.ndarray | sp.spmatrix | sp.sparray) -> None:
        self.matrix = matrix.tocsr() if _is_sparse(matrix) else np.asarray(matrix)
        self.shape = self.matrix.shape
        self.dtype = self.matrix.dtype

    def matvec(self, x: np.ndarray) -> np.ndarray:
        return self.matrix @ x

    def rmatvec(self, r: np.ndarray) -> np.ndarray:
        return self.matrix.T @ r

    def column_norms_sq(self) -> np.ndarray:
        if _is_sparse(self.matrix):
            return np.asarray(self.matrix.multiply(self.matrix).sum(axis=0)).ravel()
        return np.einsum("ij,ij->j", self.matrix, self.matrix)

    def scale_columns(self, s: np.ndarray) -> None:
        if _is_sparse(self.matrix):
            import scipy.sparse as sp

            self.matrix = (self.matrix @ sp.diags(s.astype(self.dtype))).tocsr()
        else:
            self.matrix = self.matrix * s.astype(self.dtype)[None, :]

    def toarray(self) -> np.ndarray:
        return self.matrix.toarray() if _is_sparse(self.matrix) else self.matrix


# Observations per pass of BAJacobian's products and reductions: their per-observation
# temporaries (chunk x 9) stay in cache and are reused across calls. Whole-Jacobian ones
# (72 MB in float64 for 10^6 observations) are mapped afresh and page-fault on every call:
# on the 2-core VM that made one J^T r of 10^6 observations take ~270 ms instead of ~60 ms.
CHUNK = 1 << 14


class _ChunkSum:
    """Sums the per-observation rows of one chunk into their groups (cameras or points)."""

    def __init__(self, index: np.ndarray) -> None:
        groups, local = np.unique(index, return_inverse=True)
        contiguous = len(groups) > 0 and groups[-1] - groups[0] + 1 == len(groups)
        # A slice where the chunk's groups are a range (points of point-major data).
        self.groups = slice(int(groups[0]), int(groups[-1]) + 1) if contiguous else groups
        order = np.argsort(local, kind="stable").astype(np.int32)
        indptr = np.zeros(len(groups) + 1, dtype=np.int32)
        np.cumsum(np.bincount(local, minlength=len(groups)), out=indptr[1:])
        self._pattern = (order, indptr, (len(groups), len(index)))
        self._by_dtype: dict[np.dtype, sp.csr_matrix] = {}

    def add(self, out: np.ndarray, rows: np.ndarray) -> None:
        """out[group] += the sum of the chunk's rows of that group."""
        dtype = rows.dtype
        if dtype not in self._by_dtype:
            order, indptr, shape = self._pattern
            import scipy.sparse as sp

            self._by_dtype[dtype] = sp.csr_matrix((np.ones(len(order), dtype), order, indptr),
                                                  shape=shape)
        out[self.groups] += self._by_dtype[dtype] @ rows


class ObservationGrouping:
    """The observations cut into chunks, with what sums each chunk's rows by camera and by
    point, and reusable chunk-sized buffers. Built once per problem (the group counts are
    implied by the indices: each chunk sums into the groups it sees).

    `parts`: runs of chunks, one per thread (`solver.parallel`), each with its own buffers.
    """

    def __init__(self, camera_index: np.ndarray, point_index: np.ndarray,
                 num_cameras: int, num_points: int, chunk: int = CHUNK,
                 threads: int = 1) -> None:
        nobs = len(camera_index)
        self.bounds = [(s, min(s + chunk, nobs)) for s in range(0, nobs, chunk)]
        self.chunk = min(chunk, nobs)
        self.parts = balanced_ranges(np.arange(len(self.bounds) + 1), threads)
        self.camera_sums = [_ChunkSum(camera_index[s:e]) for s, e in self.bounds]
        self.point_sums = [_ChunkSum(point_index[s:e]) for s, e in self.bounds]
        self._buffers: dict[tuple[str, int, np.dtype, int], np.ndarray] = {}

    def buffer(self, name: str, width: int, dtype: np.dtype, thread: int = 0) -> np.ndarray:
        """A reused chunk x width array of one thread (contents valid until its next call
        naming it)."""
        key = (name, width, np.dtype(dtype), thread)
        if key not in self._buffers:
            self._buffers[key] = np.empty((self.chunk, width), dtype)
        return self._buffers[key]

    def zeroed(self, size: int, dtype: np.dtype, thread: int) -> np.ndarray:
        """A reused zero vector of one thread (a fresh one page-faults on first touch)."""
        key = ("zeroed", size, np.dtype(dtype), thread)
        if key not in self._buffers:
            self._buffers[key] = np.zeros(size, dtype)
        else:
            self._buffers[key].fill(0)
        return self._buffers[key]

    def for_chunks(self, body: Callable[[int, int, int], None]) -> None:
        """body(start, end, thread) for every chunk, the runs of chunks on threads at once
        (`body` writes only its rows, or thread's buffers)."""
        def run(thread: int, part: tuple[int, int]) -> None:
            for s, e in self.bounds[part[0]:part[1]]:
                body(s, e, thread)

        run_parts(run, self.parts)


class BAJacobian:
    """Bundle-adjustment Jacobian in per-observation blocks.

    `camera_blocks[k]` is d r_k / d camera[camera_index[k]] (2x9) and `point_blocks[k]`
    is d r_k / d point[point_index[k]] (2x3).

    `grouping` (or a function returning it, called on first use) serves the numpy
    products; with `kernels` (`solver.backends.numba_jacobian.JacobianKernels`) the
    products, column norms and scaling run compiled instead and the grouping is built
    only if something asks for it.
    """

    def __init__(
        self,
        camera_blocks: np.ndarray,
        point_blocks: np.ndarray,
        camera_index: np.ndarray,
        point_index: np.ndarray,
        num_cameras: int,
        num_points: int,
        grouping: ObservationGrouping | Callable[[], ObservationGrouping] | None = None,
        kernels: JacobianKernels | None = None,
    ) -> None:
        self.camera_blocks = camera_blocks
        self.point_blocks = point_blocks
        self.camera_index = camera_index
        self.point_index = point_index
        self.num_cameras = num_cameras
        self.num_points = num_points
        self.dtype = camera_blocks.dtype
        self._grouping = grouping
        self.kernels = kernels
        self.num_camera_params = CAMERA_SIZE * num_cameras
        self.shape = (2 * len(camera_index), self.num_camera_params + POINT_SIZE * num_points)

    @property
    def grouping(self) -> ObservationGrouping:
        """The chunked camera and point sums of the numpy products (built on first use)."""
        if not isinstance(self._grouping, ObservationGrouping):
            self._grouping = (self._grouping() if callable(self._grouping) else
                              ObservationGrouping(self.camera_index, self.point_index,
                                                  self.num_cameras, self.num_points))
        return self._grouping

    def _compiled(self, dtype: np.dtype) -> bool:
        """Whether a product with a vector of `dtype` runs the compiled kernels."""
        return self.kernels is not None and self.kernels.supports(self.dtype, dtype)

    def split(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Views of a parameter vector as (cameras n x 9, points m x 3)."""
        c = self.num_camera_params
        return x[:c].reshape(-1, CAMERA_SIZE), x[c:].reshape(-1, POINT_SIZE)

    def matvec(self, x: np.ndarray) -> np.ndarray:
        if self._compiled(x.dtype):
            return self.kernels.matvec(self.camera_blocks, self.point_blocks, x)
        out = np.empty((len(self.camera_index), 2), np.result_type(self.dtype, x.dtype))
        self.grouping.for_chunks(lambda s, e, t: self._chunk_matvec(x, s, e, out[s:e], t))
        return out.ravel()

    def _chunk_matvec(self, x: np.ndarray, s: int, e: int, out: np.ndarray,
                      thread: int = 0) -> np.ndarray:
        """Rows [s, e) of J x, as (e - s) x 2, written into `out` (thread's buffers)."""
        xc, xp = self.split(x)
        g, n = self.grouping, e - s
        # mode="wrap": with out= and the default mode numpy buffers the gather.
        c = np.take(xc, self.camera_index[s:e], axis=0, mode="wrap",
                    out=g.buffer("x", CAMERA_SIZE, x.dtype, thread)[:n])
        np.einsum("kij,kj->ki", self.camera_blocks[s:e], c, out=out)
        p = np.take(xp, self.point_index[s:e], axis=0, mode="wrap",
                    out=g.buffer("x", POINT_SIZE, x.dtype, thread)[:n])
        out += np.einsum("kij,kj->ki", self.point_blocks[s:e], p,
                         out=g.buffer("jx", 2, out.dtype, thread)[:n])
        return out

    def _sums(self, terms: Callable[[int, int, np.ndarray, np.ndarray],
                                    tuple[np.ndarray, np.ndarray]],
              dtype: np.dtype) -> np.ndarray:
        """A parameter vector: per camera and per point, the sum over its observations of a
        per-observation term. terms(s, e, out_c, out_p) gives the terms of observations
        [s, e) of the camera and of the point blocks (chunk x 9, chunk x 3, written into
        the buffers it is handed). Each thread sums into its own vector; they are added
        at the end."""
        g = self.grouping
        totals = [np.zeros(self.shape[1], dtype)] + [g.zeroed(self.shape[1], dtype, t)
                                                      for t in range(1, len(g.parts))]

        def add(s: int, e: int, thread: int) -> None:
            k = s // g.chunk
            out_c, out_p = self.split(totals[thread])
            term_c, term_p = terms(s, e, g.buffer("sum", CAMERA_SIZE, dtype, thread)[:e - s],
                                   g.buffer("sum", POINT_SIZE, dtype, thread)[:e - s])
            g.camera_sums[k].add(out_c, term_c)
            g.point_sums[k].add(out_p, term_p)

        g.for_chunks(add)
        out = totals[0]
        for more in totals[1:]:
            out += more
        return out

    def _transposed(self, s: int, e: int, r: np.ndarray, out_c: np.ndarray,
                    out_p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Per observation k in [s, e): (Jc_k^T r_k, Jp_k^T r_k), r the chunk's 2-vectors."""
        return (np.einsum("kij,ki->kj", self.camera_blocks[s:e], r, out=out_c),
                np.einsum("kij,ki->kj", self.point_blocks[s:e], r, out=out_p))

    def rmatvec(self, r: np.ndarray) -> np.ndarray:
        if self._compiled(r.dtype):
            return self.kernels.rmatvec(self.camera_blocks, self.point_blocks, r)
        r2 = r.reshape(-1, 2)
        return self._sums(lambda s, e, oc, op: self._transposed(s, e, r2[s:e], oc, op),
                          np.result_type(self.dtype, r.dtype))

    def column_norms_sq(self) -> np.ndarray:
        cb, pb = self.camera_blocks, self.point_blocks
        if self._compiled(self.dtype):
            return self.kernels.column_norms_sq(cb, pb)
        return self._sums(lambda s, e, oc, op: (
            np.einsum("kij,kij->kj", cb[s:e], cb[s:e], out=oc),
            np.einsum("kij,kij->kj", pb[s:e], pb[s:e], out=op)), self.dtype)

    def scale_columns(self, s: np.ndarray) -> None:
        if self._compiled(self.dtype):
            self.kernels.scale_columns(self.camera_blocks, self.point_blocks, s)
            return
        sc, spt = self.split(s.astype(self.dtype, copy=False))
        g = self.grouping

        def scale(a: int, b: int, thread: int) -> None:
            for blocks, factors, index in ((self.camera_blocks, sc, self.camera_index),
                                           (self.point_blocks, spt, self.point_index)):
                rows = g.buffer("x", factors.shape[1], self.dtype, thread)
                gathered = np.take(factors, index[a:b], axis=0, out=rows[:b - a],
                                   mode="wrap")
                blocks[a:b] *= gathered[:, None, :]

        g.for_chunks(scale)

    def to_sparse(self) -> sp.csr_matrix:
        """The assembled sparse matrix (for tests and general solvers)."""
        nobs = len(self.camera_index)
        rows = np.arange(2 * nobs).reshape(nobs, 2)
        cam_cols = CAMERA_SIZE * self.camera_index[:, None] + np.arange(CAMERA_SIZE)
        pt_cols = (self.num_camera_params + POINT_SIZE * self.point_index[:, None]
                   + np.arange(POINT_SIZE))
        r = np.concatenate([
            np.repeat(rows[:, :, None], CAMERA_SIZE, axis=2).ravel(),
            np.repeat(rows[:, :, None], POINT_SIZE, axis=2).ravel(),
        ])
        c = np.concatenate([
            np.broadcast_to(cam_cols[:, None, :], (nobs, 2, CAMERA_SIZE)).ravel(),
            np.broadcast_to(pt_cols[:, None, :], (nobs, 2, POINT_SIZE)).ravel(),
        ])
        v = np.concatenate([self.camera_blocks.ravel(), self.point_blocks.ravel()])
        import scipy.sparse as sp

        return sp.csr_matrix((v, (r, c)), shape=self.shape)

