"""OpenCL BAL camera: residuals and analytic Jacobian blocks on a device.

The kernel source is written once for any `real` type (the host prepends the typedef).
One work-item per camera tabulates its rotation R(w) and the factor Jl(w) of its
derivative (Rodrigues with the same Taylor series below theta = 0.3 as `solver.camera`,
so w = 0 is exact); then one work-item per observation evaluates the model and writes the
residual and the 2 x 9 / 2 x 3 blocks, optionally whitened by a per-observation weight
1/sigma_k, into the buffers of a `DeviceJacobian` (`BAJacobian` layout), where they stay
for the solve.
"""

from __future__ import annotations

import numpy as np

from ..jacobian import CAMERA_SIZE, POINT_SIZE
from .device_jacobian import DeviceJacobian, ObservationLayout, round_up
from .opencl import DeviceContext, _cl

LOCAL_SIZE = 64
TABLE_SIZE = 18  # reals per camera in `camera_table`'s output: R, then Jl

CAMERA_SOURCE = r"""
/* (sin t / t, (1 - cos t) / t^2, (t - sin t) / t^3) as in solver.camera. */
static void rotation_coefficients(real t2, real *a, real *b, real *e)
{
    real t = sqrt(t2);
    if (t < (real)0.3) {
        *a = 1 - t2 / 6 * (1 - t2 / 20 * (1 - t2 / 42 * (1 - t2 / 72 * (1 - t2 / 110))));
        *b = (real)0.5 * (1 - t2 / 12 * (1 - t2 / 30 * (1 - t2 / 56 * (1 - t2 / 90 * (
            1 - t2 / 132)))));
        *e = (1 - t2 / 20 * (1 - t2 / 42 * (1 - t2 / 72 * (1 - t2 / 110 * (
            1 - t2 / 156))))) / 6;
    } else {
        real s = sin(t), h = sin((real)0.5 * t);
        *a = s / t;
        *b = 2 * h * h / (t * t);
        *e = (t - s) / (t * t * t);
    }
}

/* M = I + c1 [w]x + c2 [w]x^2, row-major. */
static void rodrigues(const real *w, real c1, real c2, real *m)
{
    real t2 = w[0] * w[0] + w[1] * w[1] + w[2] * w[2];
    real wx[9] = {0, -w[2], w[1], w[2], 0, -w[0], -w[1], w[0], 0};
    for (int i = 0; i < 3; ++i)
        for (int j = 0; j < 3; ++j)
            m[3 * i + j] = (i == j) + c1 * wx[3 * i + j]
                + c2 * (w[i] * w[j] - (i == j) * t2);
}

/* Per camera: its rotation R(w) and the Jacobian factor Jl(w) of d(R X)/dw, 18 reals
   (row-major R, then Jl): computed once per camera, not once per observation. */
__kernel void camera_table(const int num_cameras, __global const real *cameras,
                           __global real *table)
{
    int j = get_global_id(0);
    if (j >= num_cameras) return;
    __global const real *c = cameras + 9 * (long)j;
    real w[3] = {c[0], c[1], c[2]};
    real ca, cb, ce, m[9];
    rotation_coefficients(w[0] * w[0] + w[1] * w[1] + w[2] * w[2], &ca, &cb, &ce);
    rodrigues(w, ca, cb, m);
    for (int i = 0; i < 9; ++i) table[18 * (long)j + i] = m[i];
    rodrigues(w, cb, ce, m);
    for (int i = 0; i < 9; ++i) table[18 * (long)j + 9 + i] = m[i];
}

/* Residual (and blocks when jc != 0) of observation k, times weight[k] when weight != 0;
   R and Jl from `camera_table`. */
static void observe(int k, __global const int *obs_camera, __global const int *obs_point,
                    __global const real *obs, __global const real *cameras,
                    __global const real *table, __global const real *points,
                    __global const real *weight, __global real *res, __global jac_real *jc,
                    __global jac_real *jp)
{
    __global const real *c = cameras + 9 * (long)obs_camera[k];
    __global const real *rot = table + 18 * (long)obs_camera[k];
    __global const real *jl = rot + 9;
    __global const real *x = points + 3 * (long)obs_point[k];
    real rx[3], q[3];
    for (int i = 0; i < 3; ++i) {
        rx[i] = rot[3 * i] * x[0] + rot[3 * i + 1] * x[1] + rot[3 * i + 2] * x[2];
        q[i] = rx[i] + c[3 + i];
    }
    real f = c[6], k1 = c[7], k2 = c[8];
    real iz = -1 / q[2];
    real px = q[0] * iz, py = q[1] * iz;
    real r2 = px * px + py * py;
    real lf = 1 + r2 * (k1 + k2 * r2);
    real wk = weight ? weight[k] : 1;
    res[2 * (long)k] = (f * lf * px - obs[2 * (long)k]) * wk;
    res[2 * (long)k + 1] = (f * lf * py - obs[2 * (long)k + 1]) * wk;
    if (!jc) return;
    __global jac_real *ju = jc + 18 * (long)k;
    __global jac_real *pu = jp + 6 * (long)k;
    real p[2] = {px * wk, py * wk};
    real g = 2 * f * (k1 + 2 * k2 * r2);
    real d00 = (g * px * px + f * lf) * wk, d01 = g * px * py * wk;
    real d11 = (g * py * py + f * lf) * wk;
    real dd[4] = {d00, d01, d01, d11};
    for (int i = 0; i < 2; ++i) {
        __global jac_real *row = ju + 9 * i;
        row[6] = lf * p[i];
        row[7] = f * r2 * p[i];
        row[8] = f * r2 * r2 * p[i];
        real a[3] = {dd[2 * i] * iz, dd[2 * i + 1] * iz, 0};
        a[2] = a[0] * px + a[1] * py;
        real b[3];
        for (int m = 0; m < 3; ++m) {
            int m1 = (m + 1) % 3, m2 = (m + 2) % 3;
            b[m] = rx[m1] * a[m2] - rx[m2] * a[m1];
        }
        for (int j = 0; j < 3; ++j) {
            row[3 + j] = a[j];
            pu[3 * i + j] = a[0] * rot[j] + a[1] * rot[3 + j] + a[2] * rot[6 + j];
            row[j] = b[0] * jl[j] + b[1] * jl[3 + j] + b[2] * jl[6 + j];
        }
    }
}

__kernel void camera_residuals(
    const int num_obs, __global const int *obs_camera, __global const int *obs_point,
    __global const real *obs, __global const real *cameras, __global const real *table,
    __global const real *points, __global const real *weight, __global real *res)
{
    int k = get_global_id(0);
    if (k < num_obs)
        observe(k, obs_camera, obs_point, obs, cameras, table, points, weight, res, 0, 0);
}

__kernel void camera_jacobian(
    const int num_obs, __global const int *obs_camera, __global const int *obs_point,
    __global const real *obs, __global const real *cameras, __global const real *table,
    __global const real *points, __global const real *weight, __global real *res,
    __global jac_real *jc, __global jac_real *jp)
{
    int k = get_global_id(0);
    if (k < num_obs)
        observe(k, obs_camera, obs_point, obs, cameras, table, points, weight, res, jc, jp);
}
"""


class DeviceCamera:
    """One problem's observations on a device: residuals and Jacobian blocks.

    Indices, observations and the weights (1/sigma per observation, or None) are uploaded
    once; each call uploads the parameters. `linearize` leaves the blocks in `jacobian`
    (a `DeviceJacobian`) and the residual in the device buffer `residual`; `residuals`
    (cost evaluations) writes its own buffer, so that one stays the linearization's.
    """

    def __init__(self, ctx: DeviceContext, camera_index: np.ndarray, point_index: np.ndarray,
                 observations: np.ndarray, dtype: np.dtype, *, num_cameras: int | None = None,
                 num_points: int | None = None, weights: np.ndarray | None = None,
                 block_dtype: np.dtype | None = None) -> None:
        cl = _cl()
        self.queue, self.dtype = ctx.queue, np.dtype(dtype)
        program = ctx.program(CAMERA_SOURCE, self.dtype, block_dtype)   # first: fp64 check
        self.layout = layout = ObservationLayout(ctx, camera_index, point_index, num_cameras,
                                                 num_points)
        self.num_observations = nobs = layout.num_observations
        self.num_cameras, self.num_points = layout.num_cameras, layout.num_points
        self.kernels = {name: cl.Kernel(program, name)
                        for name in ("camera_table", "camera_residuals", "camera_jacobian")}
        self.observations = layout.upload(
            np.asarray(observations, dtype=self.dtype).reshape(nobs, 2))
        self.weights = None if weights is None else layout.upload(
            np.broadcast_to(np.asarray(weights, dtype=self.dtype), (nobs,)))
        self.cameras = layout.allocate(CAMERA_SIZE * self.num_cameras, self.dtype)
        self.table = layout.allocate(TABLE_SIZE * max(self.num_cameras, 1), self.dtype)
        self.points = layout.allocate(POINT_SIZE * self.num_points, self.dtype)
        self.residual = layout.allocate(2 * nobs, self.dtype)
        self.trial_residual = layout.allocate(2 * nobs, self.dtype)
        self.jacobian = DeviceJacobian(layout, self.dtype, block_dtype)
        limit = min(ctx.device.max_work_group_size, self.kernels["camera_jacobian"]
                    .get_work_group_info(cl.kernel_work_group_info.WORK_GROUP_SIZE, ctx.device))
        self.local = min(LOCAL_SIZE, limit)

    def _read(self, residual: object) -> np.ndarray:
        return self.layout.read(residual, (self.num_observations, 2), self.dtype)

    def _launch(self, name: str, cameras: np.ndarray, points: np.ndarray, whiten: bool,
                residual: object, *blocks: object) -> None:
        write = self.layout.write
        write(self.cameras, cameras, self.dtype, CAMERA_SIZE * self.num_cameras, "cameras")
        write(self.points, points, self.dtype, POINT_SIZE * self.num_points, "points")
        n = self.num_observations
        if n == 0:
            return
        ix = self.layout.index
        nc = self.num_cameras
        self.kernels["camera_table"](self.queue, (round_up(nc, self.local),), (self.local,),
                                     np.int32(nc), self.cameras, self.table)
        self.kernels[name](self.queue, (round_up(n, self.local),), (self.local,), np.int32(n),
                           ix["obs_camera"], ix["obs_point"], self.observations, self.cameras,
                           self.table, self.points, self.weights if whiten else None,
                           residual, *blocks)

    def residuals(self, cameras: np.ndarray, points: np.ndarray) -> np.ndarray:
        """Unweighted reprojection residuals (nobs x 2) of `cameras` (n x 9) and `points`
        (m x 3)."""
        self._launch("camera_residuals", cameras, points, False, self.trial_residual)
        return self._read(self.trial_residual)

    def linearize(self, cameras: np.ndarray, points: np.ndarray) -> np.ndarray:
        """Weighted residuals (nobs x 2, also left in `residual`) and blocks, left in
        `jacobian`."""
        j = self.jacobian
        j.detach_residual()
        self._launch("camera_jacobian", cameras, points, True, self.residual, j.jc, j.jp)
        return self._read(self.residual)

    def residuals_and_jacobian(self, cameras: np.ndarray, points: np.ndarray
                               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Unweighted residuals (nobs x 2) and blocks d r / d camera (nobs x 2 x 9),
        d r / d point (nobs x 2 x 3) as host copies, as `solver.camera.
        residuals_and_jacobian` computes them."""
        j = self.jacobian
        j.detach_residual()
        self._launch("camera_jacobian", cameras, points, False, self.residual, j.jc, j.jp)
        return self._read(self.residual), j.camera_blocks, j.point_blocks
