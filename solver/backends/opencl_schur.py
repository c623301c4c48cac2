"""The implicit Schur complement of one LM step on an OpenCL device.

`DeviceSchurStructure` uploads the index structure once per solve (the orderings of
observations by point and by camera) and allocates every buffer once: later steps only
upload the damping, and the residual and Jacobian blocks when they are on the host; a
`DeviceJacobian` of the same context and type is read in place, its buffers (and the
residual buffer its evaluation attached) passed to the kernels. Zt is formed once a step
in camera order, and by default also in point order (`POINT_MAJOR_ZT`): on PoCL, each
product streaming its own copy made float64 CG iterations 1.5x and float32 ones 1.15x
faster than one copy gathered by the point product. `DeviceSchurStep` mirrors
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
# Whether form_zt also writes a point-major copy of Zt, so that point_product streams it
# as camera_product streams the camera-major one (memory: one more 27 nobs buffer).
POINT_MAJOR_ZT = {np.dtype(np.float32): True, np.dtype(np.float64): True}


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
                 num_cameras: int, num_points: int, dtype: np.dtype,
                 point_major_zt: bool | None = None,
                 jacobian_dtype: np.dtype | None = None,
                 residual_dtype: np.dtype | None = None) -> None:
        cl = _cl()
        self.ctx, self.queue = ctx, ctx.queue
        self.dtype = np.dtype(dtype)
        # The types of the Jacobian blocks and of the residual steps read (`mixed`'s float32
        # structure: float32 blocks of an OpenCL evaluation, float64 ones of a host
        # Jacobian; the residual float64; the kernels round what they read, so no float32
        # copy is made).
        self.jacobian_dtype = self.dtype if jacobian_dtype is None else np.dtype(jacobian_dtype)
        self.residual_dtype = (self.jacobian_dtype if residual_dtype is None
                               else np.dtype(residual_dtype))
        # Accumulations (dot products, their partial sums) are acc_real, as in the kernels.
        self.acc_dtype = np.dtype(np.float64 if ctx.fp64 else self.dtype)
        self.point_major_zt = (POINT_MAJOR_ZT[self.dtype] if point_major_zt is None
                               else bool(point_major_zt))
        self.num_cameras, self.num_points = int(num_cameras), int(num_points)
        camera_index = np.asarray(camera_index, dtype=np.int64)
        point_index = np.asarray(point_index, dtype=np.int64)
        self.num_observations = nobs = len(camera_index)
        for name, index, n in (("camera", camera_index, num_cameras),
                               ("point", point_index, num_points)):
            if nobs and (index.min() < 0 or index.max() >= n):
                raise ValueError(f"{name} index out of range [0, {n})")
        self.program = ctx.program(SCHUR_PCG_SOURCE, self.dtype, self.jacobian_dtype,
                                   self.residual_dtype)
        # Own kernel objects: their arguments are per instance, so solves never share them.
        self.kernels = {name: cl.Kernel(self.program, name) for name in (
            "eliminate_points", "form_zt", "camera_system", "reduced_rhs", "invert_blocks",
            "point_product", "camera_product", "block_apply", "back_substitute",
            "cg_update", "update_p", "dot_partial", "sum_partials", "scale_point_gradient",
            "reduced_rhs_gradient")}
        point_ptr, point_obs = _csr_order(point_index, self.num_points)
        camera_ptr, camera_obs = _csr_order(camera_index, self.num_cameras, point_index)
        # Runs: maximal stretches of camera_obs with one (camera, point) pair.
        keys = camera_index[camera_obs] * self.num_points + point_index[camera_obs]
        run_start = np.flatnonzero(np.r_[True, keys[1:] != keys[:-1]]) if nobs else \
            np.zeros(0, np.int64)
        run_ptr = np.r_[run_start, nobs].astype(np.int32)
        camera_run_ptr = np.searchsorted(run_start, camera_ptr).astype(np.int32)
        # Positions: Zt is stored in camera order (camera_pos[k] = where k is there).
        camera_pos = np.empty(nobs, np.int32)
        camera_pos[camera_obs] = np.arange(nobs, dtype=np.int32)
        self.camera_obs, self.point_order = camera_obs, point_obs
        mf = cl.mem_flags

        def upload(a: np.ndarray) -> object:
            return cl.Buffer(ctx.context, mf.READ_ONLY | mf.COPY_HOST_PTR,
                             hostbuf=np.ascontiguousarray(a))

        self.index = {
            "point_ptr": upload(point_ptr), "point_obs": upload(point_obs),
            "camera_ptr": upload(camera_ptr),
            "run_ptr": upload(run_ptr), "camera_run_ptr": upload(camera_run_ptr),
            # The other index of each position of the camera / point ordering.
            "camera_point": upload(point_index[camera_obs].astype(np.int32)),
            "point_camera": upload(camera_index[point_obs].astype(np.int32)),
            "pos_point": upload(point_index[point_obs].astype(np.int32)),
            "zt_slot": upload(camera_pos[point_obs]),
        }
        item = self.dtype.itemsize
        nc, npt = CAMERA_SIZE * self.num_cameras, POINT_SIZE * self.num_points
        sizes = {"dc2": nc, "dp2": npt,
                 "linv": 9 * self.num_points, "sgp": npt, "zt": nobs * 27,
                 "jcc": nobs * 18, "rc": nobs * 2,
                 "u": 81 * self.num_cameras, "s": 81 * self.num_cameras,
                 "m": 81 * self.num_cameras, "b": nc, "w": npt, "dp": npt,
                 "x": nc, "res": nc, "z": nc, "p": nc, "q": nc, "gc": nc, "gp": npt}
        if self.point_major_zt:
            sizes["ztp"] = nobs * 27
        self.buffers = {name: cl.Buffer(ctx.context, mf.READ_WRITE, max(1, n) * item)
                        for name, n in sizes.items()}
        self.bad = cl.Buffer(ctx.context, mf.READ_WRITE, 4)
        limit = min(ctx.device.max_work_group_size, *(
            self.kernels[name].get_work_group_info(
                cl.kernel_work_group_info.WORK_GROUP_SIZE, ctx.device)
            for name in ("dot_partial", "cg_update", "sum_partials")))
        self.local = min(LOCAL_SIZE, limit)
        self.reduction_size = 1 << (min(256, limit).bit_length() - 1)
        self.group = min(LOCAL_SIZE, self.reduction_size)
        self.group_scratch = cl.LocalMemory(self.group * CAMERA_SIZE * item)
        self.acc_scratch = cl.LocalMemory(self.reduction_size * self.acc_dtype.itemsize)
        self.update_groups = max(1, -(-self.num_cameras // self.group))
        acc_sizes = {"xy": self.num_cameras, "scalars": 4,
                     "partial": max(REDUCTION_GROUPS, 2 * self.update_groups)}
        self.buffers |= {name: cl.Buffer(ctx.context, mf.READ_WRITE,
                                         max(1, n) * self.acc_dtype.itemsize)
                         for name, n in acc_sizes.items()}
        self.scalars = np.zeros(4, dtype=self.acc_dtype)
        # Steps whose Jacobian blocks were uploaded from the host (a diagnostic).
        self.block_uploads = 0

    def blocks(self, jacobian: BAJacobian | DeviceJacobian) -> tuple[object, object]:
        """The (jc, jp) device buffers of `jacobian`: its own when it is a DeviceJacobian of
        this context and `jacobian_dtype`, else the blocks uploaded into this structure's
        buffers."""
        if self._own(jacobian):
            return jacobian.jc, jacobian.jp
        self.block_uploads += 1
        return (self._upload_jacobian("jc", jacobian.camera_blocks),
                self._upload_jacobian("jp", jacobian.point_blocks))

    def residual(self, jacobian: BAJacobian | DeviceJacobian, residual: np.ndarray) -> object:
        """The device buffer holding `residual`: the one `jacobian`'s evaluation left on
        this device in `residual_dtype` when it is that array, else this structure's,
        uploaded."""
        if self._own(jacobian) and jacobian.dtype == self.residual_dtype:
            buffer = jacobian.residual_buffer(residual)
            if buffer is not None:
                return buffer
        return self._upload_jacobian("r", residual, self.residual_dtype)

    def _own(self, jacobian: BAJacobian | DeviceJacobian) -> bool:
        return (isinstance(jacobian, DeviceJacobian) and jacobian.ctx is self.ctx
                and jacobian.block_dtype == self.jacobian_dtype)

    def _upload_jacobian(self, name: str, array: np.ndarray,
                         dtype: np.dtype | None = None) -> object:
        """`array` written, in `dtype` (`jacobian_dtype` by default), into buffer `name`
        (allocated on first use: only host Jacobians need them)."""
        host = np.ascontiguousarray(array, dtype=self.jacobian_dtype if dtype is None
                                    else dtype)
        cl = _cl()
        if name not in self.buffers:
            self.buffers[name] = cl.Buffer(self.ctx.context, cl.mem_flags.READ_WRITE,
                                           max(1, host.nbytes))
        if host.size:
            cl.enqueue_copy(self.queue, self.buffers[name], host)
        return self.buffers[name]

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
        """scalars[slot] <- a . b on the device, summed in acc_real (read with
        `read_scalars`)."""
        size, buf = self.reduction_size, self.buffers
        groups = max(1, min(REDUCTION_GROUPS, -(-n // size)))
        self.kernels["dot_partial"](self.queue, (groups * size,), (size,), np.int32(n),
                                    buf[a], buf[b], buf["partial"], self.acc_scratch)
        self.sum_partials("partial", groups, 1, slot)

    def sum_partials(self, name: str, count: int, width: int, slot: int) -> None:
        """scalars[slot + j] <- sum over i < count of buffers[name][width i + j], j < width."""
        size = self.reduction_size
        self.kernels["sum_partials"](self.queue, (size,), (size,), np.int32(count),
                                     np.int32(width), self.buffers[name],
                                     self.buffers["scalars"], np.int32(slot),
                                     self.acc_scratch)

    def cg_update(self, alpha: float) -> None:
        """x += alpha p, res -= alpha q, z = M res; scalars[0:2] <- (res.res, res.z)."""
        b = self.buffers
        self.kernels["cg_update"](
            self.queue, (self.update_groups * self.group,), (self.group,),
            np.int32(self.num_cameras), self.real(alpha), b["m"], b["p"], b["q"], b["x"],
            b["res"], b["z"], b["partial"], self.group_scratch)
        self.sum_partials("partial", self.update_groups, 2, 0)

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
        r = st.residual(jacobian, residual)
        # The buffers this step reads J and r from (the augmented solvers' products too).
        self.jc, self.jp, self.r = jc, jp, r
        st.write("dc2", d2[:nc])
        st.write("dp2", d2[nc:])
        b, ix = st.buffers, st.index
        st.reset_bad()
        st.run("eliminate_points", st.num_points, ix["point_ptr"], ix["point_obs"], jp,
               r, b["dp2"], b["linv"], b["sgp"], st.bad)
        self.num_bad_points = st.read_bad()
        self.points_ok = self.num_bad_points == 0
        if not self.points_ok:
            return
        ztp = b["ztp"] if st.point_major_zt else None
        st.run("form_zt", st.num_observations, ix["point_obs"], ix["pos_point"],
               ix["zt_slot"], jc, jp, r, b["linv"], b["zt"], ztp, b["jcc"], b["rc"])
        st.run_per_camera("camera_system", ix["camera_run_ptr"], ix["run_ptr"], b["jcc"],
                          b["zt"], b["dc2"], b["u"], b["s"])
        st.run_per_camera("reduced_rhs", ix["camera_ptr"], ix["camera_point"], b["jcc"],
                          b["rc"], b["zt"], b["sgp"], b["b"])

    def set_gradient(self, gradient: np.ndarray) -> None:
        """Make the system's right-hand side -gradient instead of -J^T r (the matrix is
        kept): for correction solves of iterative refinement."""
        st, b, ix = self.st, self.st.buffers, self.st.index
        nc = CAMERA_SIZE * st.num_cameras
        st.write("gc", gradient[:nc])
        st.write("gp", gradient[nc:])
        st.run("scale_point_gradient", st.num_points, b["linv"], b["gp"], b["sgp"])
        st.run_per_camera("reduced_rhs_gradient", ix["camera_ptr"], ix["camera_point"],
                          b["zt"], b["sgp"], b["gc"], b["b"])

    def invert_preconditioner(self) -> bool:
        """M = blockwise inverse of the Schur diagonal blocks; False if one is not SPD."""
        st = self.st
        st.reset_bad()
        st.run("invert_blocks", st.num_cameras, st.buffers["s"], st.buffers["m"], st.bad)
        return st.read_bad() == 0

    def point_product(self, x: str) -> None:
        """buffers["w"] <- L_p^-1 W^T buffers[x], from the point-major Zt when there is one."""
        st, b, ix = self.st, self.st.buffers, self.st.index
        zt, slot = (b["ztp"], None) if st.point_major_zt else (b["zt"], ix["zt_slot"])
        st.run("point_product", st.num_points, ix["point_ptr"], ix["point_camera"], slot,
               zt, b[x], b["w"])

    def apply(self, x: str, y: str) -> None:
        """buffers[y] <- S buffers[x] (uses buffers["w"]); buffers["xy"] gets the per-camera
        terms of x^T S x."""
        st, b, ix = self.st, self.st.buffers, self.st.index
        self.point_product(x)
        st.run_per_camera("camera_product", ix["camera_ptr"], ix["camera_point"], b["zt"],
                          b["u"], b[x], b["w"], b[y], b["xy"])

    def precondition(self, r: str, z: str) -> None:
        """buffers[z] <- M buffers[r]."""
        st = self.st
        st.run("block_apply", CAMERA_SIZE * st.num_cameras, st.buffers["m"], st.buffers[r],
               st.buffers[z])

    def back_substitute(self, x: str = "x") -> np.ndarray:
        """The full step [d_c, d_p] on the host, d_p = V^-1 (-g_p - W^T d_c)."""
        st, b = self.st, self.st.buffers
        self.point_product(x)
        st.run("back_substitute", st.num_points, b["linv"], b["w"], b["sgp"], b["dp"])
        nc, npt = CAMERA_SIZE * st.num_cameras, POINT_SIZE * st.num_points
        return np.concatenate([st.read(x, (nc,)), st.read("dp", (npt,))])

    # -- host copies (tests, diagnostics) ---------------------------------------------------

    def point_inverse_host(self) -> np.ndarray:
        return self.st.read("linv", (self.st.num_points, 3, 3))

    def zt_host(self) -> np.ndarray:
        """Zt in observation order (nobs x 3 x 9), from the camera-major device copy."""
        st = self.st
        out = np.empty((st.num_observations, POINT_SIZE, CAMERA_SIZE), st.dtype)
        out[st.camera_obs] = st.read("zt", out.shape)
        return out

    def point_major_zt_host(self) -> np.ndarray | None:
        """The point-major device copy of Zt in observation order, if there is one."""
        st = self.st
        if not st.point_major_zt:
            return None
        out = np.empty((st.num_observations, POINT_SIZE, CAMERA_SIZE), st.dtype)
        out[st.point_order] = st.read("ztp", out.shape)
        return out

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
