"""The implicit Schur complement of one LM step on an OpenCL device.

`DeviceSchurStructure` uploads the index structure once per solve (the orderings of
observations by point and by camera) and allocates every buffer once: later steps only
upload the residuals and damping, and the Jacobian blocks when they are on the host (a
`BAJacobian`); a `DeviceJacobian` of the same context and type is read in place, its
buffers passed to the kernels. `DeviceSchurStep` mirrors
`solver.linear.schur.SchurStep` (point elimination, Zt, U + D^2, Schur-Jacobi blocks,
reduced right-hand side, S x, back-substitution) with all arrays kept on the device;
the `*_host` methods copy results back for tests and diagnostics only.
"""

from __future__ import annotations

import numpy as np

from ..errors import SolverError
from ..jacobian import CAMERA_SIZE, POINT_SIZE, BAJacobian
from .device_jacobian import DeviceJacobian, round_up
from .opencl import DeviceContext, _cl
from .schur_kernels import SCHUR_PCG_SOURCE

LOCAL_SIZE = 64
REDUCTION_GROUPS = 64


def _csr_order(index: np.ndarray, n: int, secondary: np.ndarray | None = None
               ) -> tuple[np.ndarray, np.ndarray]:
    """(indptr, observation ids grouped by index[k], ties ordered by `secondary`)."""
    keys = (index,) if secondary is None else (secondary, index)
    order = np.lexsort(keys).astype(np.int32)
    indptr = np.zeros(n + 1, dtype=np.int32)
    np.cumsum(np.bincount(index, minlength=n), out=indptr[1:])
    return indptr, order


class DeviceSchurStructure:
    """Index buffers, work buffers and kernels of one problem structure on one device."""

    def __init__(self, ctx: DeviceContext, camera_index: np.ndarray, point_index: np.ndarray,
                 num_cameras: int, num_points: int, dtype: np.dtype) -> None:
        cl = _cl()
        self.ctx, self.queue = ctx, ctx.queue
        self.dtype = np.dtype(dtype)
        self.num_cameras, self.num_points = int(num_cameras), int(num_points)
        camera_index = np.asarray(camera_index, dtype=np.int64)
        point_index = np.asarray(point_index, dtype=np.int64)
        self.num_observations = nobs = len(camera_index)
        for name, index, n in (("camera", camera_index, num_cameras),
                               ("point", point_index, num_points)):
            if nobs and (index.min() < 0 or index.max() >= n):
                raise ValueError(f"{name} index out of range [0, {n})")
        self.program = ctx.program(SCHUR_PCG_SOURCE, self.dtype)
        # Own kernel objects: their arguments are per instance, so solves never share them.
        self.kernels = {name: cl.Kernel(self.program, name) for name in (
            "eliminate_points", "form_zt", "camera_system", "reduced_rhs", "invert_blocks",
            "point_product", "camera_product", "block_apply", "back_substitute",
            "update_xr", "update_p", "dot_partial", "dot_final", "scale_point_gradient",
            "reduced_rhs_gradient")}
        point_ptr, point_obs = _csr_order(point_index, self.num_points)
        camera_ptr, camera_obs = _csr_order(camera_index, self.num_cameras, point_index)
        # Runs: maximal stretches of camera_obs with one (camera, point) pair.
        keys = camera_index[camera_obs] * self.num_points + point_index[camera_obs]
        run_start = np.flatnonzero(np.r_[True, keys[1:] != keys[:-1]]) if nobs else \
            np.zeros(0, np.int64)
        run_ptr = np.r_[run_start, nobs].astype(np.int32)
        camera_run_ptr = np.searchsorted(run_start, camera_ptr).astype(np.int32)
        mf = cl.mem_flags

        def upload(a: np.ndarray) -> object:
            return cl.Buffer(ctx.context, mf.READ_ONLY | mf.COPY_HOST_PTR,
                             hostbuf=np.ascontiguousarray(a))

        self.index = {
            "point_ptr": upload(point_ptr), "point_obs": upload(point_obs),
            "camera_ptr": upload(camera_ptr), "camera_obs": upload(camera_obs),
            "run_ptr": upload(run_ptr), "camera_run_ptr": upload(camera_run_ptr),
            "obs_camera": upload(camera_index.astype(np.int32)),
            "obs_point": upload(point_index.astype(np.int32)),
        }
        item = self.dtype.itemsize
        nc, npt = CAMERA_SIZE * self.num_cameras, POINT_SIZE * self.num_points
        sizes = {"r": nobs * 2, "dc2": nc, "dp2": npt,
                 "linv": 9 * self.num_points, "sgp": npt, "zt": nobs * 27,
                 "u": 81 * self.num_cameras, "s": 81 * self.num_cameras,
                 "m": 81 * self.num_cameras, "b": nc, "w": npt, "dp": npt,
                 "x": nc, "res": nc, "z": nc, "p": nc, "q": nc, "gc": nc, "gp": npt,
                 "partial": REDUCTION_GROUPS, "scalars": 4}
        self.buffers = {name: cl.Buffer(ctx.context, mf.READ_WRITE, max(1, n) * item)
                        for name, n in sizes.items()}
        self.bad = cl.Buffer(ctx.context, mf.READ_WRITE, 4)
        limit = min(ctx.device.max_work_group_size, self.kernels["dot_partial"]
                    .get_work_group_info(cl.kernel_work_group_info.WORK_GROUP_SIZE, ctx.device))
        self.local = min(LOCAL_SIZE, limit)
        self.reduction_size = 1 << (min(256, limit).bit_length() - 1)
        self.group = min(LOCAL_SIZE, self.reduction_size)
        self.group_scratch = cl.LocalMemory(self.group * CAMERA_SIZE * item)
        self.scalars = np.zeros(4, dtype=self.dtype)
        # Steps whose Jacobian blocks were uploaded from the host (a diagnostic).
        self.block_uploads = 0

    def blocks(self, jacobian: BAJacobian | DeviceJacobian) -> tuple[object, object]:
        """The (jc, jp) device buffers of `jacobian`: its own when it is a DeviceJacobian of
        this context and type, else the blocks uploaded into this structure's buffers."""
        if (isinstance(jacobian, DeviceJacobian) and jacobian.ctx is self.ctx
                and jacobian.dtype == self.dtype):
            return jacobian.jc, jacobian.jp
        cl, item, nobs = _cl(), self.dtype.itemsize, self.num_observations
        for name, width in (("jc", 18), ("jp", 6)):
            if name not in self.buffers:   # allocated only for host Jacobians
                self.buffers[name] = cl.Buffer(self.ctx.context, cl.mem_flags.READ_WRITE,
                                               max(1, nobs * width) * item)
        self.write("jc", jacobian.camera_blocks)
        self.write("jp", jacobian.point_blocks)
        self.block_uploads += 1
        return self.buffers["jc"], self.buffers["jp"]

    # -- launching ------------------------------------------------------------------------

    def run(self, name: str, n: int, *args: object) -> None:
        """Launch kernel `name` over n work items (rounded up to whole work-groups)."""
        if n == 0:
            return
        self.kernels[name](self.queue, (round_up(n, self.local),), (self.local,), np.int32(n),
                           *args)

    def run_per_camera(self, name: str, *args: object) -> None:
        """Launch kernel `name` with one work-group per camera (local scratch last)."""
        if self.num_cameras:
            self.kernels[name](self.queue, (self.num_cameras * self.group,), (self.group,),
                               *args, self.group_scratch)

    def real(self, value: float) -> np.generic:
        return self.dtype.type(value)

    def write(self, name: str, array: np.ndarray) -> None:
        host = np.ascontiguousarray(array, dtype=self.dtype)
        if host.size:
            _cl().enqueue_copy(self.queue, self.buffers[name], host)

    def read(self, name: str, shape: tuple[int, ...]) -> np.ndarray:
        out = np.empty(shape, dtype=self.dtype)
        if out.size:
            _cl().enqueue_copy(self.queue, out, self.buffers[name])
        return out

    def copy(self, src: str, dst: str, n: int) -> None:
        if n:
            _cl().enqueue_copy(self.queue, self.buffers[dst], self.buffers[src],
                               byte_count=n * self.dtype.itemsize)

    def zero(self, name: str, n: int) -> None:
        if n:
            _cl().enqueue_fill_buffer(self.queue, self.buffers[name], self.real(0), 0,
                                      n * self.dtype.itemsize)

    def reset_bad(self) -> None:
        _cl().enqueue_fill_buffer(self.queue, self.bad, np.int32(0), 0, 4)

    def read_bad(self) -> int:
        out = np.zeros(1, dtype=np.int32)
        _cl().enqueue_copy(self.queue, out, self.bad)
        return int(out[0])

    def dot(self, a: str, b: str, n: int, slot: int) -> None:
        """scalars[slot] <- a . b on the device (read with `read_scalars`)."""
        cl = _cl()
        size, buf = self.reduction_size, self.buffers
        groups = max(1, min(REDUCTION_GROUPS, -(-n // size)))
        scratch = cl.LocalMemory(size * self.dtype.itemsize)
        self.kernels["dot_partial"](self.queue, (groups * size,), (size,), np.int32(n),
                                    buf[a], buf[b], buf["partial"], scratch)
        self.kernels["dot_final"](self.queue, (size,), (size,), np.int32(groups),
                                  buf["partial"], buf["scalars"], np.int32(slot), scratch)

    def read_scalars(self, count: int) -> list[float]:
        """The first `count` device scalars (one small blocking transfer)."""
        view = self.scalars[:count]
        _cl().enqueue_copy(self.queue, view, self.buffers["scalars"])
        return [float(v) for v in view]


class DeviceSchurStep:
    """One LM step's elimination on the device: upload, eliminate, build the system."""

    def __init__(self, structure: DeviceSchurStructure, jacobian: BAJacobian | DeviceJacobian,
                 residual: np.ndarray, diagonal: np.ndarray) -> None:
        self.st = st = structure
        if jacobian.shape[0] != 2 * st.num_observations:
            raise SolverError("Jacobian does not match the device structure")
        nc = CAMERA_SIZE * st.num_cameras
        d2 = np.square(np.asarray(diagonal, dtype=np.float64))
        jc, jp = st.blocks(jacobian)
        st.write("r", residual)
        st.write("dc2", d2[:nc])
        st.write("dp2", d2[nc:])
        b, ix = st.buffers, st.index
        st.reset_bad()
        st.run("eliminate_points", st.num_points, ix["point_ptr"], ix["point_obs"], jp,
               b["r"], b["dp2"], b["linv"], b["sgp"], st.bad)
        self.num_bad_points = st.read_bad()
        self.points_ok = self.num_bad_points == 0
        if not self.points_ok:
            return
        st.run("form_zt", st.num_observations, ix["obs_point"], jc, jp, b["linv"], b["zt"])
        st.run_per_camera("camera_system", ix["camera_run_ptr"], ix["run_ptr"],
                          ix["camera_obs"], jc, b["zt"], b["dc2"], b["u"], b["s"])
        st.run_per_camera("reduced_rhs", ix["camera_ptr"], ix["camera_obs"], ix["obs_point"],
                          jc, b["r"], b["zt"], b["sgp"], b["b"])

    def set_gradient(self, gradient: np.ndarray) -> None:
        """Make the system's right-hand side -gradient instead of -J^T r (the matrix is
        kept): for correction solves of iterative refinement."""
        st, b, ix = self.st, self.st.buffers, self.st.index
        nc = CAMERA_SIZE * st.num_cameras
        st.write("gc", gradient[:nc])
        st.write("gp", gradient[nc:])
        st.run("scale_point_gradient", st.num_points, b["linv"], b["gp"], b["sgp"])
        st.run_per_camera("reduced_rhs_gradient", ix["camera_ptr"], ix["camera_obs"],
                          ix["obs_point"], b["zt"], b["sgp"], b["gc"], b["b"])

    def invert_preconditioner(self) -> bool:
        """M = blockwise inverse of the Schur diagonal blocks; False if one is not SPD."""
        st = self.st
        st.reset_bad()
        st.run("invert_blocks", st.num_cameras, st.buffers["s"], st.buffers["m"], st.bad)
        return st.read_bad() == 0

    def apply(self, x: str, y: str) -> None:
        """buffers[y] <- S buffers[x] (uses buffers["w"])."""
        st, b, ix = self.st, self.st.buffers, self.st.index
        st.run("point_product", st.num_points, ix["point_ptr"], ix["point_obs"],
               ix["obs_camera"], b["zt"], b[x], b["w"])
        st.run_per_camera("camera_product", ix["camera_ptr"], ix["camera_obs"],
                          ix["obs_point"], b["zt"], b["u"], b[x], b["w"], b[y])

    def precondition(self, r: str, z: str) -> None:
        """buffers[z] <- M buffers[r]."""
        st = self.st
        st.run("block_apply", CAMERA_SIZE * st.num_cameras, st.buffers["m"], st.buffers[r],
               st.buffers[z])

    def back_substitute(self, x: str = "x") -> np.ndarray:
        """The full step [d_c, d_p] on the host, d_p = V^-1 (-g_p - W^T d_c)."""
        st, b, ix = self.st, self.st.buffers, self.st.index
        st.run("point_product", st.num_points, ix["point_ptr"], ix["point_obs"],
               ix["obs_camera"], b["zt"], b[x], b["w"])
        st.run("back_substitute", st.num_points, b["linv"], b["w"], b["sgp"], b["dp"])
        nc, npt = CAMERA_SIZE * st.num_cameras, POINT_SIZE * st.num_points
        return np.concatenate([st.read(x, (nc,)), st.read("dp", (npt,))])

    # -- host copies (tests, diagnostics) ---------------------------------------------------

    def point_inverse_host(self) -> np.ndarray:
        return self.st.read("linv", (self.st.num_points, 3, 3))

    def zt_host(self) -> np.ndarray:
        """Zt in observation order (nobs x 3 x 9)."""
        return self.st.read("zt", (self.st.num_observations, POINT_SIZE, CAMERA_SIZE))

    def camera_hessian_host(self) -> np.ndarray:
        return self.st.read("u", (self.st.num_cameras, 81))

    def schur_diagonal_host(self) -> np.ndarray:
        return self.st.read("s", (self.st.num_cameras, 81))

    def preconditioner_host(self) -> np.ndarray:
        return self.st.read("m", (self.st.num_cameras, CAMERA_SIZE, CAMERA_SIZE))

    def rhs_host(self) -> np.ndarray:
        return self.st.read("b", (CAMERA_SIZE * self.st.num_cameras,))

    def apply_host(self, x: np.ndarray) -> np.ndarray:
        """S x for a host vector x (through buffers "p" and "q")."""
        self.st.write("p", x)
        self.apply("p", "q")
        return self.st.read("q", (CAMERA_SIZE * self.st.num_cameras,))
