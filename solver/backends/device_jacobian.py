"""The bundle-adjustment Jacobian kept on an OpenCL device: `DeviceJacobian`.

The camera kernels (`camera_kernels.DeviceCamera`) write the 2 x 9 / 2 x 3 blocks into
device buffers in the `BAJacobian` layout (row-major nobs x 2 x 9, nobs x 2 x 3); here
they stay. The LM driver's products (J x, J^T r), the column norms, the Jacobi column
scaling and the robust-loss correction are kernels on those buffers, so only vectors
cross to the host; the Schur/PCG step (`opencl_schur.DeviceSchurStep`) reads the buffers
directly. Under `mixed` the blocks are stored in float32 (`block_dtype`) beside the
float64 residual and vectors. Sums over a camera's or a
point's observations are segmented reductions over orderings computed once on the host
(`ObservationLayout`): no float atomics, results independent of scheduling.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ..jacobian import CAMERA_SIZE, POINT_SIZE, BAJacobian, ObservationGrouping
from .opencl import DeviceContext, _cl

LOCAL_SIZE = 64
# Work-groups of the model-term reduction (the host sums their partial sums).
REDUCTION_GROUPS = 64

JACOBIAN_SOURCE = r"""
/* Per observation: y_k = Jc_k x_c(k) + Jp_k x_p(k); x holds the points from offset on. */
__kernel void jacobian_matvec(
    const int num_obs, __global const int *obs_camera, __global const int *obs_point,
    __global const jac_real *jc, __global const jac_real *jp, __global const real *x,
    const int offset, __global real *y)
{
    int k = get_global_id(0);
    if (k >= num_obs) return;
    __global const real *xc = x + 9 * (long)obs_camera[k];
    __global const real *xp = x + offset + 3 * (long)obs_point[k];
    for (int i = 0; i < 2; ++i) {
        __global const jac_real *a = jc + 18 * (long)k + 9 * i;
        __global const jac_real *b = jp + 6 * (long)k + 3 * i;
        real acc = 0;
        for (int j = 0; j < 9; ++j) acc += a[j] * xc[j];
        for (int j = 0; j < 3; ++j) acc += b[j] * xp[j];
        y[2 * (long)k + i] = acc;
    }
}

/* The LM model terms of y = J d over n rows: per work-group partial sums of y.r and y.y
   (acc_real), and s = r + y where s is not null (s may be r itself). */
__kernel void model_partials(
    const int n, __global const real *y, __global const real *r, __global real *s,
    __global acc_real *partials, __local acc_real *scratch)
{
    int lid = get_local_id(0), size = get_local_size(0);
    acc_real a = 0, b = 0;
    int lo, hi, stride;
    item_range(0, n, get_global_id(0), get_global_size(0), &lo, &hi, &stride);
    for (int i = lo; i < hi; i += stride) {
        real yi = y[i], ri = r[i];
        a += (acc_real)yi * ri;
        b += (acc_real)yi * yi;
        if (s) s[i] = ri + yi;
    }
    scratch[2 * lid] = a;
    scratch[2 * lid + 1] = b;
    barrier(CLK_LOCAL_MEM_FENCE);
    for (int step = size / 2; step > 0; step /= 2) {
        if (lid < step) {
            scratch[2 * lid] += scratch[2 * (lid + step)];
            scratch[2 * lid + 1] += scratch[2 * (lid + step) + 1];
        }
        barrier(CLK_LOCAL_MEM_FENCE);
    }
    if (lid == 0) {
        partials[2 * get_group_id(0)] = scratch[0];
        partials[2 * get_group_id(0) + 1] = scratch[1];
    }
}

/* Column j of observation k's 2 x w block a: a_j . r_k, or |a_j|^2 when r is null. */
static real column_term(__global const jac_real *a, __global const real *r, long k, int j,
                        int w)
{
    real a0 = a[j], a1 = a[w + j];
    if (r) return a0 * r[2 * k] + a1 * r[2 * k + 1];
    return a0 * a0 + a1 * a1;
}

/* One work-group per camera: out_c = sum Jc_k^T r_k (or the column norms squared) over
   its observations, tree-reduced in local memory. */
__kernel void camera_reduce(
    __global const int *camera_ptr, __global const int *camera_obs,
    __global const jac_real *jc, __global const real *r, __global real *out,
    __local real *scratch)
{
    int c = get_group_id(0), lid = get_local_id(0), size = get_local_size(0);
    real s[9] = {0, 0, 0, 0, 0, 0, 0, 0, 0};
    int lo, hi, stride;
    item_range(camera_ptr[c], camera_ptr[c + 1], lid, size, &lo, &hi, &stride);
    for (int t = lo; t < hi; t += stride) {
        long k = camera_obs[t];
        for (int j = 0; j < 9; ++j) s[j] += column_term(jc + 18 * k, r, k, j, 9);
    }
    for (int j = 0; j < 9; ++j) scratch[9 * lid + j] = s[j];
    barrier(CLK_LOCAL_MEM_FENCE);
    for (int step = size / 2; step > 0; step /= 2) {
        if (lid < step)
            for (int j = 0; j < 9; ++j) scratch[9 * lid + j] += scratch[9 * (lid + step) + j];
        barrier(CLK_LOCAL_MEM_FENCE);
    }
    if (lid < 9) out[9 * (long)c + lid] = scratch[lid];
}

/* One work-item per point: out_p = sum Jp_k^T r_k (or the column norms squared), written
   from offset on. */
__kernel void point_reduce(
    const int num_points, __global const int *point_ptr, __global const int *point_obs,
    __global const jac_real *jp, __global const real *r, const int offset, __global real *out)
{
    int p = get_global_id(0);
    if (p >= num_points) return;
    real s[3] = {0, 0, 0};
    for (int t = point_ptr[p]; t < point_ptr[p + 1]; ++t) {
        long k = point_obs[t];
        for (int j = 0; j < 3; ++j) s[j] += column_term(jp + 6 * k, r, k, j, 3);
    }
    for (int j = 0; j < 3; ++j) out[offset + 3 * (long)p + j] = s[j];
}

/* Per observation: J_k <- J_k diag(s) (Jacobi scaling; s holds the points from offset). */
__kernel void scale_blocks(
    const int num_obs, __global const int *obs_camera, __global const int *obs_point,
    __global const real *s, const int offset, __global jac_real *jc, __global jac_real *jp)
{
    int k = get_global_id(0);
    if (k >= num_obs) return;
    __global const real *sc = s + 9 * (long)obs_camera[k];
    __global const real *sp = s + offset + 3 * (long)obs_point[k];
    for (int i = 0; i < 2; ++i) {
        for (int j = 0; j < 9; ++j) jc[18 * (long)k + 9 * i + j] *= sc[j];
        for (int j = 0; j < 3; ++j) jp[6 * (long)k + 3 * i + j] *= sp[j];
    }
}

/* Ceres' Corrector on observation k's 2 x w block a:
   a <- factor (a - alpha_sq r r^T a), with the uncorrected residual r. */
static void correct_block(__global jac_real *a, const real r0, const real r1,
                          const real factor, const real alpha_sq, const int w)
{
    for (int j = 0; j < w; ++j) {
        real a0 = a[j], a1 = a[w + j];
        if (alpha_sq != 0) {
            real rta = r0 * a0 + r1 * a1;
            a0 -= alpha_sq * r0 * rta;
            a1 -= alpha_sq * r1 * rta;
        }
        a[j] = a0 * factor;
        a[w + j] = a1 * factor;
    }
}

/* Per observation: the robust-loss correction of its blocks (alpha_sq may be null). */
__kernel void correct_blocks(
    const int num_obs, __global const real *r, __global const real *factor,
    __global const real *alpha_sq, __global jac_real *jc, __global jac_real *jp)
{
    int k = get_global_id(0);
    if (k >= num_obs) return;
    real r0 = r[2 * (long)k], r1 = r[2 * (long)k + 1];
    real f = factor[k], a = alpha_sq ? alpha_sq[k] : 0;
    correct_block(jc + 18 * (long)k, r0, r1, f, a, 9);
    correct_block(jp + 6 * (long)k, r0, r1, f, a, 3);
}

"""


def round_up(n: int, m: int) -> int:
    """n rounded up to a whole number (at least one) of work-groups of m items."""
    return max(m, -(-n // m) * m)


def _csr_order(index: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """(indptr, observation ids grouped by index[k], in observation order within a group)."""
    order = np.argsort(index, kind="stable").astype(np.int32)
    indptr = np.zeros(n + 1, dtype=np.int32)
    np.cumsum(np.bincount(index, minlength=n), out=indptr[1:])
    return indptr, order


class ObservationLayout:
    """One problem's observation indices on a device, uploaded once and shared by every
    DeviceJacobian (any dtype) and the camera kernels of that problem."""

    def __init__(self, ctx: DeviceContext, camera_index: np.ndarray, point_index: np.ndarray,
                 num_cameras: int | None = None, num_points: int | None = None) -> None:
        self.ctx, self.queue = ctx, ctx.queue
        camera_index = np.asarray(camera_index, dtype=np.int64)
        point_index = np.asarray(point_index, dtype=np.int64)
        self.num_observations = nobs = len(camera_index)
        self.num_cameras = int(camera_index.max() + 1 if num_cameras is None and nobs
                               else num_cameras or 0)
        self.num_points = int(point_index.max() + 1 if num_points is None and nobs
                              else num_points or 0)
        for name, index, n in (("camera", camera_index, self.num_cameras),
                               ("point", point_index, self.num_points)):
            if nobs and (index.min() < 0 or index.max() >= n):
                raise IndexError(f"{name} index out of range [0, {n})")
        self.camera_index, self.point_index = camera_index, point_index
        camera_ptr, camera_obs = _csr_order(camera_index, self.num_cameras)
        point_ptr, point_obs = _csr_order(point_index, self.num_points)
        self.index = {
            "obs_camera": self.upload(camera_index.astype(np.int32)),
            "obs_point": self.upload(point_index.astype(np.int32)),
            "camera_ptr": self.upload(camera_ptr), "camera_obs": self.upload(camera_obs),
            "point_ptr": self.upload(point_ptr), "point_obs": self.upload(point_obs),
        }
        self.num_camera_params = CAMERA_SIZE * self.num_cameras
        self.num_parameters = self.num_camera_params + POINT_SIZE * self.num_points
        self._grouping: ObservationGrouping | None = None

    def upload(self, array: np.ndarray) -> Any:
        """A read-only device copy of `array` (one element when it is empty)."""
        cl = _cl()
        host = np.ascontiguousarray(array)
        return cl.Buffer(self.ctx.context, cl.mem_flags.READ_ONLY | cl.mem_flags.COPY_HOST_PTR,
                         hostbuf=host if host.size else np.zeros(1, host.dtype))

    def allocate(self, size: int, dtype: np.dtype) -> Any:
        """A read-write device buffer of `size` values of `dtype` (at least one)."""
        cl = _cl()
        return cl.Buffer(self.ctx.context, cl.mem_flags.READ_WRITE,
                         max(1, size) * np.dtype(dtype).itemsize)

    def write(self, buffer: Any, array: np.ndarray, dtype: np.dtype, size: int,
              name: str) -> None:
        """Upload `array` (checked to hold `size` values) into `buffer` as `dtype`."""
        host = np.ascontiguousarray(array, dtype=dtype).ravel()
        if host.size != size:
            raise ValueError(f"{name} has {host.size} values, expected {size}")
        if size:
            _cl().enqueue_copy(self.queue, buffer, host)

    def read(self, buffer: Any, shape: tuple[int, ...], dtype: np.dtype) -> np.ndarray:
        """Download `buffer` into a new host array (blocking)."""
        out = np.empty(shape, dtype=dtype)
        if out.size:
            _cl().enqueue_copy(self.queue, out, buffer)
        return out

    @property
    def grouping(self) -> ObservationGrouping:
        """The host `ObservationGrouping`, built on first use (host consumers only)."""
        if self._grouping is None:
            self._grouping = ObservationGrouping(self.camera_index, self.point_index,
                                                 self.num_cameras, self.num_points)
        return self._grouping


class DeviceJacobian:
    """A BA Jacobian whose blocks live in device buffers; the `Jacobian` protocol by kernels.

    `matvec`/`rmatvec` take and return host vectors; `camera_blocks`/`point_blocks` are
    downloaded on each access (for host consumers: no solve path reads them).
    """

    def __init__(self, layout: ObservationLayout, dtype: np.dtype,
                 block_dtype: np.dtype | None = None) -> None:
        cl = _cl()
        self.layout, self.ctx, self.queue = layout, layout.ctx, layout.queue
        # `dtype`: the vectors' (x, J x, J^T r) and the residual's; `block_dtype`: the
        # stored blocks' (float32 under `mixed`: half the bytes every kernel here and the
        # Schur step read), `dtype` by default. Products accumulate in `dtype`.
        self.dtype = np.dtype(dtype)
        self.block_dtype = self.dtype if block_dtype is None else np.dtype(block_dtype)
        self.camera_index, self.point_index = layout.camera_index, layout.point_index
        self.num_cameras, self.num_points = layout.num_cameras, layout.num_points
        self.num_camera_params = layout.num_camera_params
        nobs = layout.num_observations
        self.shape = (2 * nobs, layout.num_parameters)
        program = self.ctx.program(JACOBIAN_SOURCE, self.dtype, self.block_dtype)
        # Own kernel objects: their arguments are per instance, so Jacobians never share them.
        self.kernels = {name: cl.Kernel(program, name) for name in (
            "jacobian_matvec", "camera_reduce", "point_reduce", "scale_blocks",
            "correct_blocks", "model_partials")}
        self.jc = layout.allocate(18 * nobs, self.block_dtype)
        self.jp = layout.allocate(6 * nobs, self.block_dtype)
        self.rows = layout.allocate(2 * nobs, self.dtype)
        self.columns = layout.allocate(self.shape[1], self.dtype)
        limit = min(self.ctx.device.max_work_group_size, self.kernels["camera_reduce"]
                    .get_work_group_info(cl.kernel_work_group_info.WORK_GROUP_SIZE,
                                         self.ctx.device))
        self.local = min(LOCAL_SIZE, limit)
        self.group = 1 << (self.local.bit_length() - 1)
        self._coefficients: tuple[Any, Any] | None = None
        # (host residual, device buffer holding it): see `attach_residual`.
        self._residual: tuple[np.ndarray, Any] | None = None
        # A 2 nobs buffer for r + J d and an uploaded residual; the model partial sums.
        self._spare: Any | None = None
        self._partials: Any | None = None

    # -- transfers --------------------------------------------------------------------------

    def _write(self, buffer: Any, array: np.ndarray, size: int, name: str) -> None:
        self.layout.write(buffer, array, self.dtype, size, name)

    def _read(self, buffer: Any, shape: tuple[int, ...]) -> np.ndarray:
        return self.layout.read(buffer, shape, self.dtype)

    def _per_observation(self, name: str, *args: object) -> None:
        n = self.layout.num_observations
        if n:
            self.kernels[name](self.queue, (round_up(n, self.local),), (self.local,),
                               np.int32(n), *args)

    @property
    def grouping(self) -> ObservationGrouping:
        return self.layout.grouping

    @property
    def camera_blocks(self) -> np.ndarray:
        """d r_k / d camera (nobs x 2 x 9), downloaded: writes do not reach the device."""
        return self.layout.read(self.jc, (self.layout.num_observations, 2, CAMERA_SIZE),
                                self.block_dtype)

    @property
    def point_blocks(self) -> np.ndarray:
        """d r_k / d point (nobs x 2 x 3), downloaded: writes do not reach the device."""
        return self.layout.read(self.jp, (self.layout.num_observations, 2, POINT_SIZE),
                                self.block_dtype)

    def to_host(self) -> BAJacobian:
        """A host BAJacobian with copies of the blocks."""
        return BAJacobian(self.camera_blocks, self.point_blocks, self.camera_index,
                          self.point_index, self.num_cameras, self.num_points, self.grouping)

    def write_blocks(self, camera_blocks: np.ndarray, point_blocks: np.ndarray) -> None:
        """Upload host blocks (tests; the camera kernels write them in a solve)."""
        n = self.layout.num_observations
        self.layout.write(self.jc, camera_blocks, self.block_dtype, 18 * n, "camera_blocks")
        self.layout.write(self.jp, point_blocks, self.block_dtype, 6 * n, "point_blocks")

    # -- the Jacobian protocol --------------------------------------------------------------

    def _matvec_on_device(self, x: np.ndarray) -> None:
        """rows <- J @ x, left on the device."""
        self._write(self.columns, x, self.shape[1], "x")
        ix = self.layout.index
        self._per_observation("jacobian_matvec", ix["obs_camera"], ix["obs_point"], self.jc,
                              self.jp, self.columns, np.int32(self.num_camera_params),
                              self.rows)

    def matvec(self, x: np.ndarray) -> np.ndarray:
        """J @ x."""
        self._matvec_on_device(x)
        return self._read(self.rows, (self.shape[0],))

    def _spare_rows(self) -> Any:
        """The spare 2 nobs buffer (r + J d, or an uploaded residual), made on first use."""
        if self._spare is None:
            self._spare = self.layout.allocate(self.shape[0], self.dtype)
        return self._spare

    def _residual_on_device(self, residual: np.ndarray) -> Any:
        """The attached buffer of `residual`, or the spare buffer with it uploaded."""
        buffer = self.residual_buffer(residual)
        if buffer is not None:
            return buffer
        self._write(self._spare_rows(), residual, self.shape[0], "r")
        return self._spare

    def _model(self, r: Any, shifted: Any | None) -> tuple[float, float]:
        """(-y.r, y.y) for y = rows on the device, r a device buffer; shifted <- r + y."""
        cl, groups = _cl(), REDUCTION_GROUPS
        acc = np.dtype(np.float64 if self.ctx.fp64 else self.dtype)  # acc_real
        if self._partials is None:
            self._partials = self.layout.allocate(2 * groups, acc)
        scratch = cl.LocalMemory(2 * self.group * acc.itemsize)
        self.kernels["model_partials"](
            self.queue, (groups * self.group,), (self.group,), np.int32(self.shape[0]),
            self.rows, r, shifted, self._partials, scratch)
        sums = self.layout.read(self._partials, (groups, 2), acc).sum(axis=0, dtype=np.float64)
        return -float(sums[0]), float(sums[1])

    def model_terms(self, step: np.ndarray, residual: np.ndarray) -> tuple[float, float]:
        """(-(J step).r, |J step|^2), the LM model's terms, with J step kept on the device
        (two scalars cross instead of 2 nobs values)."""
        self._matvec_on_device(step)
        return self._model(self._residual_on_device(residual), None)

    def normal_equations_defect(self, residual: np.ndarray, d2: np.ndarray,
                                step: np.ndarray) -> tuple[np.ndarray, tuple[float, float]]:
        """(-J^T r - (J^T J + D^2) step, model terms), as
        `mixed_pcg.normal_equations_defect`, with J step and r + J step on the device."""
        self._matvec_on_device(step)
        r = self._residual_on_device(residual)
        shifted = self._spare_rows()
        terms = self._model(r, shifted)
        return -self._reduce(shifted) - d2 * step, terms

    def _reduce(self, r: Any) -> np.ndarray:
        """J^T r (r a device buffer) or, with r None, diag(J^T J), as a host vector."""
        ix, cl = self.layout.index, _cl()
        if self.num_cameras:
            scratch = cl.LocalMemory(self.group * CAMERA_SIZE * self.dtype.itemsize)
            self.kernels["camera_reduce"](
                self.queue, (self.num_cameras * self.group,), (self.group,), ix["camera_ptr"],
                ix["camera_obs"], self.jc, r, self.columns, scratch)
        if self.num_points:
            self.kernels["point_reduce"](
                self.queue, (round_up(self.num_points, self.local),), (self.local,),
                np.int32(self.num_points), ix["point_ptr"], ix["point_obs"], self.jp, r,
                np.int32(self.num_camera_params), self.columns)
        return self._read(self.columns, (self.shape[1],))

    def rmatvec(self, r: np.ndarray) -> np.ndarray:
        """J.T @ r (r not uploaded when it is the attached residual)."""
        buffer = self.residual_buffer(r)
        if buffer is None:
            self._write(self.rows, r, self.shape[0], "r")
            buffer = self.rows
        return self._reduce(buffer)

    def column_norms_sq(self) -> np.ndarray:
        """diag(J.T @ J)."""
        return self._reduce(None)

    def scale_columns(self, s: np.ndarray) -> None:
        """J <- J @ diag(s), in place on the device."""
        self._write(self.columns, s, self.shape[1], "s")
        ix = self.layout.index
        self._per_observation("scale_blocks", ix["obs_camera"], ix["obs_point"], self.columns,
                              np.int32(self.num_camera_params), self.jc, self.jp)

    # -- evaluator and mixed-precision support ----------------------------------------------

    def attach_residual(self, residual: np.ndarray, buffer: Any) -> None:
        """Record that device `buffer` holds host `residual` (the evaluator's, which it
        made read-only), so `rmatvec` and the Schur step given that very array read the
        buffer instead of uploading it again."""
        residual.flags.writeable = False
        self._residual = (residual, buffer)

    def detach_residual(self) -> None:
        """Forget the attached residual (its buffer is about to be overwritten)."""
        self._residual = None

    def residual_buffer(self, residual: np.ndarray) -> Any | None:
        """The device buffer attached to `residual` (by identity), or None."""
        if self._residual is not None and residual is self._residual[0]:
            return self._residual[1]
        return None

    def correct(self, residual: Any, factor: np.ndarray, alpha_sq: np.ndarray | None) -> None:
        """Ceres' Corrector on the blocks: J_k <- factor_k (J_k - alpha_sq_k r_k r_k^T J_k),
        with `residual` the device buffer of the uncorrected residual (`solver.loss.correct`
        is the host version)."""
        n = self.layout.num_observations
        if self._coefficients is None:
            self._coefficients = (self.layout.allocate(n, self.dtype),
                                  self.layout.allocate(n, self.dtype))
        factor_buffer, alpha_buffer = self._coefficients
        self._write(factor_buffer, factor, n, "factor")
        if alpha_sq is not None:
            self._write(alpha_buffer, alpha_sq, n, "alpha_sq")
        self._per_observation("correct_blocks", residual, factor_buffer,
                              None if alpha_sq is None else alpha_buffer, self.jc, self.jp)
