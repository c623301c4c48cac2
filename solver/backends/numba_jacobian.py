"""Compiled (numba) products of `solver.jacobian.BAJacobian`: J x, J^T r, diag(J^T J) and
the column scaling, the numpy reference being BAJacobian's own methods.

Kernels are serial and `nogil`; `solver.parallel` threads run them on disjoint ranges at
once. J x and the scaling are per observation (each range writes its rows). The sums over
observations (J^T r, column norms) are race-free without atomics: observations are
visited point by point (CSR by point, the identity permutation when the data are
point-major, as `solver.ordering` leaves them), split into runs of points of about equal
observation counts. Each run writes its points' entries directly and sums its cameras'
terms into its own row of a (runs x 9 n) buffer; the rows are added in run order at the
end. Sums are in float64, stored in the product's dtype. The runs are fixed per problem,
so results do not depend on timing. Blocks and vector of one dtype run compiled (float64,
float32); a mixed pair runs the numpy reference (`JacobianKernels.supports`).
"""

from __future__ import annotations

import numpy as np

from ..parallel import balanced_ranges, run_parts
from .compiled import kernel
from .numba_camera import kernel_array

CAMERA_SIZE = 9
POINT_SIZE = 3


@kernel
def rows_kernel(jc, jp, camera_index, point_index, xc, xp, out, scale, first, last):
    """Rows [first, last) of J x: out[k] = Jc_k xc[camera_index[k]] + Jp_k xp[point_index[k]];
    with `scale` instead J <- J diag(x), each block's columns times its camera's and its
    point's factors (out is not written). One kernel for both per-observation products:
    each compiled function costs a cold start ~0.2 s."""
    for i in range(first, last):
        c, p = camera_index[i], point_index[i]
        for d in range(2):
            if scale:
                for j in range(CAMERA_SIZE):
                    jc[i, d, j] *= xc[c, j]
                for j in range(POINT_SIZE):
                    jp[i, d, j] *= xp[p, j]
                continue
            acc = 0.0
            for j in range(CAMERA_SIZE):
                acc += np.float64(jc[i, d, j]) * np.float64(xc[c, j])
            pacc = 0.0
            for j in range(POINT_SIZE):
                pacc += np.float64(jp[i, d, j]) * np.float64(xp[p, j])
            out[i, d] = acc + pacc


@kernel
def transpose_kernel(jc, jp, order, point_ptr, camera_index, r, square, first, last,
                     acc, out_p):
    """Points [first, last): out_p[p] = sum_k Jp_k^T r_k over p's observations, and
    acc (9 n, float64) = the sum of Jc_k^T r_k over the same observations; with `square`
    the sums of squared block columns instead (r is not read)."""
    acc[:] = 0.0
    for p in range(first, last):
        s0 = s1 = s2 = 0.0
        for k in range(point_ptr[p], point_ptr[p + 1]):
            i = order[k]
            base = CAMERA_SIZE * camera_index[i]
            if square:
                for d in range(2):
                    v0, v1 = np.float64(jp[i, d, 0]), np.float64(jp[i, d, 1])
                    v2 = np.float64(jp[i, d, 2])
                    s0 += v0 * v0
                    s1 += v1 * v1
                    s2 += v2 * v2
                    for j in range(CAMERA_SIZE):
                        v = np.float64(jc[i, d, j])
                        acc[base + j] += v * v
            else:
                r0, r1 = np.float64(r[i, 0]), np.float64(r[i, 1])
                s0 += np.float64(jp[i, 0, 0]) * r0 + np.float64(jp[i, 1, 0]) * r1
                s1 += np.float64(jp[i, 0, 1]) * r0 + np.float64(jp[i, 1, 1]) * r1
                s2 += np.float64(jp[i, 0, 2]) * r0 + np.float64(jp[i, 1, 2]) * r1
                for j in range(CAMERA_SIZE):
                    acc[base + j] += (np.float64(jc[i, 0, j]) * r0
                                      + np.float64(jc[i, 1, j]) * r1)
        out_p[p, 0] = s0
        out_p[p, 1] = s1
        out_p[p, 2] = s2


class JacobianKernels:
    """What the compiled products of one problem's Jacobians share: the CSR-by-point
    visiting order, its runs of points and the runs' camera sums, the runs of
    observations of the per-observation kernels (built once)."""

    def __init__(self, camera_index: np.ndarray, point_index: np.ndarray, num_cameras: int,
                 num_points: int, threads: int = 1) -> None:
        self.camera_index = kernel_array(camera_index, np.intp)
        self.point_index = point_index = kernel_array(point_index, np.intp)
        self.num_cameras, self.num_points = int(num_cameras), int(num_points)
        nobs = len(point_index)
        sorted_ = not np.any(point_index[1:] < point_index[:-1])
        self.order = (np.arange(nobs, dtype=np.intp) if sorted_
                      else np.argsort(point_index, kind="stable").astype(np.intp))
        self.point_ptr = np.zeros(self.num_points + 1, dtype=np.intp)
        np.cumsum(np.bincount(point_index, minlength=self.num_points), out=self.point_ptr[1:])
        self.point_runs = balanced_ranges(self.point_ptr, threads)
        self.partial = np.empty((len(self.point_runs), CAMERA_SIZE * self.num_cameras))
        self.rows = balanced_ranges(np.arange(nobs + 1), threads)
        self._no_r = {np.dtype(t): np.zeros((0, 2), t) for t in (np.float64, np.float32)}

    @staticmethod
    def supports(blocks: np.dtype, vector: np.dtype) -> bool:
        """Whether the kernels take blocks and a vector of these dtypes (else: numpy)."""
        return blocks == vector and blocks in (np.float64, np.float32)

    def _split(self, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        c = CAMERA_SIZE * self.num_cameras
        return v[:c].reshape(-1, CAMERA_SIZE), v[c:].reshape(-1, POINT_SIZE)

    def matvec(self, jc: np.ndarray, jp: np.ndarray, x: np.ndarray) -> np.ndarray:
        xc, xp = self._split(kernel_array(x))
        out = np.empty((len(self.camera_index), 2), jc.dtype)
        run_parts(lambda _, rows: rows_kernel(jc, jp, self.camera_index, self.point_index,
                                              xc, xp, out, False, *rows), self.rows)
        return out.ravel()

    def _sums(self, jc: np.ndarray, jp: np.ndarray, r: np.ndarray, square: bool
              ) -> np.ndarray:
        out = np.empty(CAMERA_SIZE * self.num_cameras + POINT_SIZE * self.num_points,
                       jc.dtype)
        out_c, out_p = self._split(out)
        run_parts(lambda t, run: transpose_kernel(
            jc, jp, self.order, self.point_ptr, self.camera_index, r, square, *run,
            self.partial[t], out_p), self.point_runs)
        out_c.reshape(-1)[:] = self.partial.sum(axis=0) if len(self.partial) > 1 else (
            self.partial[0])
        return out

    def rmatvec(self, jc: np.ndarray, jp: np.ndarray, r: np.ndarray) -> np.ndarray:
        return self._sums(jc, jp, kernel_array(r).reshape(-1, 2), False)

    def column_norms_sq(self, jc: np.ndarray, jp: np.ndarray) -> np.ndarray:
        return self._sums(jc, jp, self._no_r[jc.dtype], True)

    def scale_columns(self, jc: np.ndarray, jp: np.ndarray, s: np.ndarray) -> None:
        sc, sp = self._split(kernel_array(s, jc.dtype))
        run_parts(lambda _, rows: rows_kernel(jc, jp, self.camera_index, self.point_index,
                                              sc, sp, self._no_r[jc.dtype], True, *rows),
                  self.rows)


def warm_up(dtypes: tuple[type, ...] = (np.float64, np.float32)) -> None:
    """Every kernel once in each of `dtypes`."""
    ci, pi = np.array([0, 0, 0], np.intp), np.array([1, 0, 1], np.intp)
    kernels = JacobianKernels(ci, pi, 1, 2, threads=2)
    for dtype in dtypes:
        jc, jp = np.ones((3, 2, 9), dtype), np.ones((3, 2, 3), dtype)
        kernels.matvec(jc, jp, np.ones(15, dtype))
        kernels.rmatvec(jc, jp, np.ones(6, dtype))
        kernels.column_norms_sq(jc, jp)
        kernels.scale_columns(jc, jp, np.ones(15, dtype))
