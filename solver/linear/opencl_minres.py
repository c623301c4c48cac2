"""`minres` on an OpenCL device: the augmented-system MINRES of `minres.py`, every vector
on the device.

The loop is the host's (`minres.minres_loop`), over the device operations of
`DeviceMinresVectors`. An augmented vector [y; d] is three device buffers: its rows (2
nobs), its camera part and its point part. Per LM step the damping is uploaded once, and
the residual and Jacobian blocks only when they are on the host (a `BAJacobian`; the OpenCL
evaluator's `DeviceJacobian` and the residual it attached are read in place). The step's
`opencl_schur.DeviceSchurStep` builds what the preconditioners need (the point factors
L_p^-1 of V + D^2, U + D^2, Zt and the Schur diagonal blocks S~): the block-diagonal
preconditioner diag(I, H~) is then applied by kernels, with H~ the block LDL^T of
J^T J + D^2 with S replaced by S~ (`schur`, the default, as on the host) or its camera and
point blocks (`block_jacobi`). Each iteration is the augmented product (one kernel for the
rows, J v_d + v_y, and the `device_jacobian` reductions J^T v_y for the columns, then one
kernel for - D^2 v_d), the preconditioner (two kernels for block_jacobi, six for schur),
three vector kernels and two dot products, whose 64 partial sums (acc_real) are read back.
The arithmetic type is the Jacobian's (float64 needs cl_khr_fp64); `mixed` runs the
float64 path, as minres does on the CPU.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from ..backends.device_jacobian import JACOBIAN_SOURCE, DeviceJacobian, ObservationLayout
from ..backends.opencl import _cl, get_context
from ..backends.opencl_schur import DeviceSchurStep, DeviceSchurStructure
from ..jacobian import CAMERA_SIZE, POINT_SIZE, BAJacobian
from ..options import SolverOptions
from .base import FAILURE, PerSolveOptions, StepSolverOptions, StepSummary, failed
from .minres import DEFAULT_PRECONDITIONER, FORCING_FACTOR, PRECONDITIONERS, minres_loop

REDUCTION_GROUPS = 64
VECTORS = ("b", "x", "v", "y", "r1", "r2", "w", "w1", "g")

MINRES_SOURCE = r"""
/* Element i of an augmented vector a given as its three segments a0 (n0 rows), a1 (n1
   camera values) and a2 (n2 point values). */
#define AT(a, i) ((i) < n0 ? a##0 + (i) : (i) < n0 + n1 ? a##1 + ((i) - n0) \
                  : a##2 + ((i) - n0 - n1))
#define SEGMENTS const int n0, const int n1, const int n2
#define VEC(a) __global real *a##0, __global real *a##1, __global real *a##2
#define CVEC(a) __global const real *a##0, __global const real *a##1, \
                __global const real *a##2

/* v <- s y. */
__kernel void aug_scale(SEGMENTS, const real s, CVEC(y), VEC(v))
{
    int i = get_global_id(0);
    if (i >= n0 + n1 + n2) return;
    *AT(v, i) = s * *AT(y, i);
}

/* y <- y + a x. */
__kernel void aug_axpy(SEGMENTS, const real a, CVEC(x), VEC(y))
{
    int i = get_global_id(0);
    if (i >= n0 + n1 + n2) return;
    *AT(y, i) += a * *AT(x, i);
}

/* o <- (v - oldeps o - delta w) / gamma (the next MINRES direction), x <- x + phi o. */
__kernel void minres_update(SEGMENTS, const real oldeps, const real delta,
                            const real inv_gamma, const real phi, CVEC(v), CVEC(w), VEC(o),
                            VEC(x))
{
    int i = get_global_id(0);
    if (i >= n0 + n1 + n2) return;
    __global real *oi = AT(o, i);
    real t = -oldeps * *oi;
    t -= delta * *AT(w, i);
    t += *AT(v, i);
    t *= inv_gamma;
    *oi = t;
    *AT(x, i) += phi * t;
}

/* Per work-group: the partial sum (acc_real) of a . b over the three segments. */
__kernel void aug_dot_partial(SEGMENTS, CVEC(a), CVEC(b), __global acc_real *partial,
                              __local acc_real *scratch)
{
    int lid = get_local_id(0), size = get_local_size(0);
    acc_real acc = 0;
    int lo, hi, stride;
    item_range(0, n0 + n1 + n2, get_global_id(0), get_global_size(0), &lo, &hi, &stride);
    for (int i = lo; i < hi; i += stride) acc += (acc_real)*AT(a, i) * *AT(b, i);
    scratch[lid] = acc;
    barrier(CLK_LOCAL_MEM_FENCE);
    for (int step = size / 2; step > 0; step /= 2) {
        if (lid < step) scratch[lid] += scratch[lid + step];
        barrier(CLK_LOCAL_MEM_FENCE);
    }
    if (lid == 0) partial[get_group_id(0)] = scratch[0];
}

/* The rows of the augmented product, per observation k:
   y_k = (Jc_k vc + Jp_k vp + vt_k) - shift r_k. */
__kernel void augmented_rows(
    const int num_obs, __global const int *obs_camera, __global const int *obs_point,
    __global const jac_real *jc, __global const jac_real *jp, __global const real *vc,
    __global const real *vp, __global const real *vt, __global const real *r,
    const real shift, __global real *y)
{
    int k = get_global_id(0);
    if (k >= num_obs) return;
    __global const real *xc = vc + 9 * (long)obs_camera[k];
    __global const real *xp = vp + 3 * (long)obs_point[k];
    for (int i = 0; i < 2; ++i) {
        __global const jac_real *a = jc + 18 * (long)k + 9 * i;
        __global const jac_real *b = jp + 6 * (long)k + 3 * i;
        real acc = 0;
        for (int j = 0; j < 9; ++j) acc += a[j] * xc[j];
        for (int j = 0; j < 3; ++j) acc += b[j] * xp[j];
        long row = 2 * (long)k + i;
        acc += vt[row];
        y[row] = acc - shift * r[row];
    }
}

/* The columns of the augmented product, y holding J^T v_y: y <- (y - d2 v) - shift r,
   over the camera (the first n - n2) and point (the last n2) values. */
__kernel void augmented_columns(
    const int n, const int n2, __global const real *d2c, __global const real *d2p,
    __global const real *vc, __global const real *vp, __global const real *rc,
    __global const real *rp, const real shift, __global real *yc, __global real *yp)
{
    int i = get_global_id(0), n1 = n - n2;
    if (i < n1) {
        yc[i] = (yc[i] - d2c[i] * vc[i]) - shift * rc[i];
    } else if (i < n) {
        i -= n1;
        yp[i] = (yp[i] - d2p[i] * vp[i]) - shift * rp[i];
    }
}

/* Per point: y_p = (V_p + D_p^2)^-1 z_p = L_p^-T L_p^-1 z_p. */
__kernel void point_block_solve(const int num_points, __global const real *linv,
                                __global const real *z, __global real *y)
{
    int p = get_global_id(0);
    if (p >= num_points) return;
    __global const real *l = linv + 9 * (long)p;
    __global const real *zp = z + 3 * (long)p;
    acc_real a0 = l[0] * (acc_real)zp[0];
    acc_real a1 = l[3] * (acc_real)zp[0] + l[4] * (acc_real)zp[1];
    acc_real a2 = l[6] * (acc_real)zp[0] + l[7] * (acc_real)zp[1] + l[8] * (acc_real)zp[2];
    y[3 * (long)p] = l[0] * a0 + l[3] * a1 + l[6] * a2;
    y[3 * (long)p + 1] = l[4] * a1 + l[7] * a2;
    y[3 * (long)p + 2] = l[8] * a2;
}
"""


class DeviceAugmented:
    """The augmented system's kernels, index buffers and vectors for one problem structure
    and arithmetic type on one device (built once, reused by every step)."""

    def __init__(self, structure: DeviceSchurStructure, camera_index: np.ndarray,
                 point_index: np.ndarray) -> None:
        cl = _cl()
        self.st = st = structure
        self.ctx, self.queue, self.dtype = st.ctx, st.queue, st.dtype
        self.layout = ObservationLayout(st.ctx, camera_index, point_index, st.num_cameras,
                                        st.num_points)
        self.kernels: dict[str, Any] = {}
        for source, names in ((MINRES_SOURCE, ("aug_scale", "aug_axpy", "minres_update",
                                               "aug_dot_partial", "augmented_rows",
                                               "augmented_columns", "point_block_solve")),
                              (JACOBIAN_SOURCE, ("camera_reduce", "point_reduce"))):
            program = st.ctx.program(source, st.dtype, st.jacobian_dtype)
            self.kernels |= {name: cl.Kernel(program, name) for name in names}
        self.sizes = (2 * st.num_observations, CAMERA_SIZE * st.num_cameras,
                      POINT_SIZE * st.num_points)
        self.n = sum(self.sizes)
        self.vectors = {name: tuple(self.layout.allocate(size, st.dtype) for size in self.sizes)
                        for name in VECTORS}
        self.inverse_u = self.layout.allocate(81 * st.num_cameras, st.dtype)
        limit = min(st.ctx.device.max_work_group_size, *(
            self.kernels[name].get_work_group_info(cl.kernel_work_group_info.WORK_GROUP_SIZE,
                                                   st.ctx.device)
            for name in ("aug_dot_partial", "camera_reduce")))
        self.local = min(64, limit)
        self.group = 1 << (self.local.bit_length() - 1)
        self.reduction_size = 1 << (min(256, limit).bit_length() - 1)
        self.acc_dtype = st.acc_dtype
        self.partial = self.layout.allocate(REDUCTION_GROUPS, self.acc_dtype)
        self.partial_host = np.zeros(REDUCTION_GROUPS, self.acc_dtype)
        self.acc_scratch = cl.LocalMemory(self.reduction_size * self.acc_dtype.itemsize)
        self.reduce_scratch = cl.LocalMemory(self.group * CAMERA_SIZE * st.dtype.itemsize)

    def launch(self, name: str, n: int, *args: object) -> None:
        """Kernel `name` over n work items, rounded up to whole work-groups."""
        if n:
            size = -(-n // self.local) * self.local
            self.kernels[name](self.queue, (size,), (self.local,), np.int32(n), *args)

    def segments(self) -> tuple[np.int32, np.int32, np.int32]:
        return tuple(np.int32(n) for n in self.sizes)

    def elementwise(self, name: str, *args: object) -> None:
        """An aug_* kernel over all three segments."""
        if self.n:
            size = -(-self.n // self.local) * self.local
            self.kernels[name](self.queue, (size,), (self.local,), *self.segments(), *args)

    def dot(self, a: tuple[Any, ...], b: tuple[Any, ...]) -> float:
        """a . b for augmented vectors (their three buffers), summed on the device in
        acc_real, its partial sums added on the host."""
        size, groups = self.reduction_size, REDUCTION_GROUPS
        self.kernels["aug_dot_partial"](self.queue, (groups * size,), (size,),
                                        *self.segments(), *a, *b,
                                        self.partial, self.acc_scratch)
        _cl().enqueue_copy(self.queue, self.partial_host, self.partial)
        return float(self.partial_host.sum(dtype=np.float64))

    def transpose_product(self, jc: Any, jp: Any, r: Any, out_c: Any, out_p: Any) -> None:
        """(out_c, out_p) <- J^T r (device buffers)."""
        ix, st = self.layout.index, self.st
        if st.num_cameras:
            self.kernels["camera_reduce"](
                self.queue, (st.num_cameras * self.group,), (self.group,), ix["camera_ptr"],
                ix["camera_obs"], jc, r, out_c, self.reduce_scratch)
        self.launch("point_reduce", st.num_points, ix["point_ptr"], ix["point_obs"], jp, r,
                    np.int32(0), out_p)

    def read(self, buffer: Any, n: int) -> np.ndarray:
        return self.layout.read(buffer, (n,), self.dtype)


class DeviceMinresVectors:
    """`minres.MinresVectors` on a step's device buffers (`DeviceAugmented.vectors`):
    A = [[I, J], [J^T, -D^2]], M = diag(I, H~^-1) with H~ the `preconditioner`'s."""

    def __init__(self, aug: DeviceAugmented, step: DeviceSchurStep, preconditioner: str
                 ) -> None:
        self.aug, self.step, self.st = aug, step, step.st
        self.preconditioner = preconditioner
        self.dtype = aug.dtype
        self.vec = dict(aug.vectors)
        real, b = aug.dtype.type, self.vec["b"]
        _cl().enqueue_fill_buffer(aug.queue, b[0], real(0), 0,
                                  max(1, aug.sizes[0]) * aug.dtype.itemsize)
        aug.transpose_product(step.jc, step.jp, step.r, b[1], b[2])

    def _zero(self, name: str) -> None:
        cl, aug = _cl(), self.aug
        for buffer, n in zip(self.vec[name], aug.sizes, strict=True):
            if n:
                cl.enqueue_fill_buffer(aug.queue, buffer, aug.dtype.type(0), 0,
                                       n * aug.dtype.itemsize)

    def _copy(self, src: str, dst: str) -> None:
        cl, aug = _cl(), self.aug
        for a, b, n in zip(self.vec[src], self.vec[dst], aug.sizes, strict=True):
            if n:
                cl.enqueue_copy(aug.queue, b, a, byte_count=n * aug.dtype.itemsize)

    def _precondition(self, src: str, dst: str) -> None:
        """dst <- diag(I, H~^-1) src."""
        aug, st = self.aug, self.st
        s, d = self.vec[src], self.vec[dst]
        nrows, nc, npt = aug.sizes
        if nrows:
            _cl().enqueue_copy(aug.queue, d[0], s[0], byte_count=nrows * aug.dtype.itemsize)
        b, ix = st.buffers, st.index
        if self.preconditioner == "block_jacobi":
            st.run("block_apply", nc, aug.inverse_u, s[1], d[1])
            aug.launch("point_block_solve", st.num_points, b["linv"], s[2], d[2])
            return
        # H~^-1 [g_c; g_p] = [t; V^-1 (g_p - W^T t)], t = S~^-1 (g_c - W V^-1 g_p): the
        # Schur step's kernels solve it for the negated gradient g = -src (as corrections
        # of the mixed pcg do), into buffers sgp, b and w of the step.
        g = self.vec["g"]
        size = -(-(nc + npt) // aug.local) * aug.local
        if nc + npt:
            aug.kernels["aug_scale"](aug.queue, (size,), (aug.local,), np.int32(0),
                                     np.int32(nc), np.int32(npt), aug.dtype.type(-1), *s, *g)
        st.run("scale_point_gradient", st.num_points, b["linv"], g[2], b["sgp"])
        st.run_per_camera("reduced_rhs_gradient", ix["camera_ptr"], ix["camera_point"],
                          b["zt"], b["sgp"], g[1], b["b"])
        st.run("block_apply", nc, b["m"], b["b"], d[1])
        zt, slot = (b["ztp"], None) if st.point_major_zt else (b["zt"], ix["zt_slot"])
        st.run("point_product", st.num_points, ix["point_ptr"], ix["point_camera"], slot,
               zt, d[1], b["w"])
        st.run("back_substitute", st.num_points, b["linv"], b["w"], b["sgp"], d[2])

    def start(self) -> float:
        for name in ("x", "w", "w1"):
            self._zero(name)
        self._copy("b", "r1")
        self._copy("b", "r2")
        self._precondition("r1", "y")
        return self.aug.dot(self.vec["r1"], self.vec["y"])

    def lanczos(self, scale: float, shift: float) -> float:
        aug, st, vec, real = self.aug, self.st, self.vec, self.dtype.type
        aug.elementwise("aug_scale", real(scale), *vec["y"], *vec["v"])
        v, y, r1 = vec["v"], vec["y"], vec["r1"]
        ix = aug.layout.index
        aug.launch("augmented_rows", st.num_observations, ix["obs_camera"], ix["obs_point"],
                   self.step.jc, self.step.jp, v[1], v[2], v[0], r1[0], real(shift), y[0])
        aug.transpose_product(self.step.jc, self.step.jp, v[0], y[1], y[2])
        nc, npt = aug.sizes[1:]
        b = st.buffers
        aug.launch("augmented_columns", nc + npt, np.int32(npt), b["dc2"], b["dp2"], v[1],
                   v[2], r1[1], r1[2], real(shift), y[1], y[2])
        return aug.dot(vec["v"], vec["y"])

    def orthogonalize(self, coefficient: float) -> float:
        vec = self.vec
        self.aug.elementwise("aug_axpy", self.dtype.type(-coefficient), *vec["r2"], *vec["y"])
        vec["r1"], vec["r2"], vec["y"] = vec["r2"], vec["y"], vec["r1"]
        self._precondition("r2", "y")
        return self.aug.dot(vec["r2"], vec["y"])

    def update(self, oldeps: float, delta: float, gamma: float, phi: float) -> None:
        vec, real = self.vec, self.dtype.type
        self.aug.elementwise("minres_update", real(oldeps), real(delta), real(1.0 / gamma),
                             real(phi), *vec["v"], *vec["w"], *vec["w1"], *vec["x"])
        vec["w"], vec["w1"] = vec["w1"], vec["w"]

    def solution(self) -> str:
        return "x"

    def step_host(self) -> np.ndarray:
        """The d part of x, [d_c; d_p], on the host."""
        x, (_, nc, npt) = self.vec["x"], self.aug.sizes
        return np.concatenate([self.aug.read(x[1], nc), self.aug.read(x[2], npt)])


class OpenCLMinresSolver:
    """Inexact LM steps by MINRES on the augmented system, on an OpenCL device."""

    name = "minres"

    def __init__(self, camera_index: np.ndarray, point_index: np.ndarray, num_cameras: int,
                 num_points: int, options: StepSolverOptions | SolverOptions,
                 preconditioner: str = DEFAULT_PRECONDITIONER) -> None:
        if preconditioner not in PRECONDITIONERS:
            raise ValueError(f"minres preconditioner must be one of {PRECONDITIONERS}, not "
                             f"{preconditioner!r}")
        self.options = options = StepSolverOptions.of(options)
        self.preconditioner = preconditioner
        self.context = get_context(options.device)
        self.device_name = self.context.name
        self._args = (camera_index, point_index, num_cameras, num_points)
        self._systems: dict[tuple[np.dtype, np.dtype], DeviceAugmented] = {}
        self.max_iterations = options.max_iterations
        self.system(np.dtype(np.float32 if options.precision == "float32" else np.float64))

    def system(self, dtype: np.dtype, jacobian_dtype: np.dtype | None = None
               ) -> DeviceAugmented:
        """The device system for `dtype` steps of Jacobians with `jacobian_dtype` blocks
        (`dtype` by default), built (and its kernels compiled) once."""
        key = (np.dtype(dtype), np.dtype(dtype if jacobian_dtype is None else jacobian_dtype))
        if key not in self._systems:
            structure = DeviceSchurStructure(self.context, *self._args, key[0],
                                             jacobian_dtype=key[1], residual_dtype=key[0])
            self._systems[key] = DeviceAugmented(structure, *self._args[:2])
        return self._systems[key]

    def solve(self, jacobian: BAJacobian | DeviceJacobian, residual: np.ndarray,
              per_solve: PerSolveOptions) -> StepSummary:
        """Solve (J^T J + D^2) d = -J^T r through the augmented system, to eta."""
        t0 = time.perf_counter()
        dtype = np.dtype(jacobian.dtype)
        zero = np.zeros(jacobian.shape[1], dtype)
        aug = self.system(dtype, getattr(jacobian, "block_dtype", dtype))
        step = DeviceSchurStep(aug.st, jacobian, np.asarray(residual), per_solve.D)
        if not step.points_ok:
            return failed(zero, "minres: a block of J^T J + D^2 is not positive definite "
                          f"({step.num_bad_points} points)", iterations=0)
        preconditioner = self.preconditioner
        if preconditioner == "schur" and not step.invert_preconditioner():
            preconditioner = "block_jacobi"  # S~ not positive definite: the blocks still are
        if preconditioner == "block_jacobi" and not self._invert_camera_blocks(aug):
            return failed(zero, "minres: a block of J^T J + D^2 is not positive definite",
                          iterations=0)
        vectors = DeviceMinresVectors(aug, step, preconditioner)
        t1 = time.perf_counter()
        result = minres_loop(vectors, per_solve.eta * FORCING_FACTOR,
                             self.options.min_linear_iterations, self.max_iterations,
                             per_solve.deadline)
        t2 = time.perf_counter()
        timings = {"build_s": t1 - t0, "minres": t2 - t1}
        if result.termination == FAILURE:
            return failed(zero, f"minres: {result.message}", iterations=max(result.iterations, 1))
        d = vectors.step_host()
        timings["read_s"] = time.perf_counter() - t2
        if not np.all(np.isfinite(d)):
            return failed(zero, "minres: the step is not finite", iterations=result.iterations)
        return StepSummary(d, iterations=max(result.iterations, 1),
                           termination=result.termination, message=result.message,
                           relative_residual=result.relative_residual,
                           rhs_norm=result.rhs_norm, timings=timings)

    @staticmethod
    def _invert_camera_blocks(aug: DeviceAugmented) -> bool:
        """aug.inverse_u <- the inverses of the camera blocks U + D^2; False if one is not
        positive definite."""
        st = aug.st
        st.reset_bad()
        st.run("invert_blocks", st.num_cameras, st.buffers["u"], aug.inverse_u, st.bad)
        return st.read_bad() == 0
