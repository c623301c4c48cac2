"""The BAL (Snavely) camera: predicted pixels, residuals and analytic Jacobian blocks.

Camera parameters (9): angle-axis w (3), translation t (3), focal f, radial k1, k2.
Model: ``Q = R(w) X + t``, ``p = -Q[:2] / Q[2]``, ``p' = f (1 + k1 |p|^2 + k2 |p|^4) p``,
residual ``p' - observed``.

Why it is fast: everything that depends on a camera only (the rotation matrix R and the
left Jacobian of SO(3), Jl) is computed once per camera, then gathered per observation;
per-observation work is a fixed set of elementwise formulas on contiguous 1-D arrays.
The rotation derivative uses ``d(R(w) X)/dw = -[R X]_x Jl(w)`` (exact, no einsum).

dtype: per-camera tables are computed in float64 (n cameras, negligible work, best
accuracy) and cast to the working dtype; all per-observation arrays are in the working
dtype (``result_type(cameras, points)``), so float32 in gives float32 out.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from .parallel import balanced_ranges, run_parts

# Columns of the per-camera table: R (row-major), t, f, k1, k2, then Jl (row-major).
_R, _T, _F, _K1, _K2, _JL = 0, 9, 12, 13, 14, 15
_TABLE_RES = 15
_TABLE_JAC = 24
_SERIES_THETA = 0.3


def rotation_coefficients(theta2: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(sin t / t, (1 - cos t) / t^2, (t - sin t) / t^3) of t = sqrt(theta2), in float64.

    Below t = 0.3 a Taylor series replaces the closed forms (exact at t = 0; truncation
    error < 1e-16 relative); the closed form of the last loses about eps / t^2 to
    cancellation, 2e-14 relative at the switch, so both sides agree there.
    """
    t2 = np.asarray(theta2, dtype=np.float64)
    theta = np.sqrt(t2)
    small = theta < _SERIES_THETA
    safe = np.where(small, 1.0, theta)
    s = np.sin(safe)
    h = np.sin(0.5 * safe)
    a = np.where(small, 1 - t2 / 6 * (1 - t2 / 20 * (1 - t2 / 42 * (1 - t2 / 72 * (
        1 - t2 / 110)))), s / safe)
    b = np.where(small, 0.5 * (1 - t2 / 12 * (1 - t2 / 30 * (1 - t2 / 56 * (1 - t2 / 90 * (
        1 - t2 / 132))))), 2 * h * h / (safe * safe))
    e = np.where(small, (1 - t2 / 20 * (1 - t2 / 42 * (1 - t2 / 72 * (1 - t2 / 110 * (
        1 - t2 / 156))))) / 6, (safe - s) / (safe * safe * safe))
    return a, b, e


def _skew_terms(w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """[w]_x and [w]_x^2 as n x 3 x 3 arrays."""
    n = len(w)
    wx = np.zeros((n, 3, 3))
    wx[:, 0, 1], wx[:, 0, 2] = -w[:, 2], w[:, 1]
    wx[:, 1, 0], wx[:, 1, 2] = w[:, 2], -w[:, 0]
    wx[:, 2, 0], wx[:, 2, 1] = -w[:, 1], w[:, 0]
    wx2 = w[:, :, None] * w[:, None, :]
    wx2[:, [0, 1, 2], [0, 1, 2]] -= np.sum(w * w, axis=1)[:, None]
    return wx, wx2


def rotation_matrices(w: np.ndarray) -> np.ndarray:
    """R(w) = I + a [w]_x + b [w]_x^2 (Rodrigues) for angle-axis rows w (n x 3), float64."""
    w = np.asarray(w, dtype=np.float64).reshape(-1, 3)
    a, b, _ = rotation_coefficients(np.sum(w * w, axis=1))
    wx, wx2 = _skew_terms(w)
    return np.eye(3) + a[:, None, None] * wx + b[:, None, None] * wx2


def camera_table(cameras: np.ndarray, dtype: np.dtype, jacobian: bool) -> np.ndarray:
    """Per-camera table (n x 15, or n x 24 with the left Jacobian Jl) in `dtype`."""
    cams = np.asarray(cameras, dtype=np.float64).reshape(-1, 9)
    w = cams[:, :3]
    a, b, e = rotation_coefficients(np.sum(w * w, axis=1))
    wx, wx2 = _skew_terms(w)
    eye = np.eye(3)
    table = np.empty((len(cams), _TABLE_JAC if jacobian else _TABLE_RES), dtype=dtype)
    table[:, _R:_T] = (eye + a[:, None, None] * wx + b[:, None, None] * wx2).reshape(-1, 9)
    table[:, _T:_F] = cams[:, 3:6]
    table[:, _F:_TABLE_RES] = cams[:, 6:9]
    if jacobian:
        table[:, _JL:] = (eye + b[:, None, None] * wx + e[:, None, None] * wx2).reshape(-1, 9)
    return table


CHUNK = 16384


class CameraWorkspace:
    """Scratch buffers for chunks of up to `chunk` observations in one dtype, reused.

    Rows are per-observation quantities (structure of arrays), so every elementwise
    operation runs on contiguous memory; results are transposed into the caller's
    (nobs x 2 x 9) layout chunk by chunk. Chunking bounds the scratch memory (about
    70 rows x chunk values, whatever the problem size) and keeps it in cache.
    """

    _ROWS = {"cam": _TABLE_JAC, "pt": 3, "tmp": 19, "jac": 24}

    def __init__(self, num_observations: int, dtype: np.dtype, chunk: int = CHUNK,
                 threads: int = 1) -> None:
        self.dtype = np.dtype(dtype)
        self.capacity = max(1, min(int(num_observations), int(chunk)))
        # One set of buffers per thread (`solver.parallel`), for as many chunks as it gets.
        chunks = -(-max(int(num_observations), 1) // self.capacity)
        self.threads = max(1, min(int(threads), chunks))
        self._flat = [{name: np.empty(rows * self.capacity, dtype=self.dtype)
                       for name, rows in self._ROWS.items()} for _ in range(self.threads)]

    def fits(self, dtype: np.dtype) -> bool:
        return np.dtype(dtype) == self.dtype

    def views(self, length: int, thread: int = 0) -> dict[str, np.ndarray]:
        """Contiguous (rows x length) views of thread's buffers, length <= capacity."""
        return {name: flat[:rows * length].reshape(rows, length)
                for (name, rows), flat in zip(self._ROWS.items(), self._flat[thread].values(),
                                              strict=True)}


def _workspace(ws: CameraWorkspace | None, nobs: int, dtype: np.dtype) -> CameraWorkspace:
    return ws if ws is not None and ws.fits(dtype) else CameraWorkspace(nobs, dtype)


def _working_dtype(cameras: np.ndarray, points: np.ndarray) -> np.dtype:
    dtype = np.result_type(cameras, points)
    return dtype if np.issubdtype(dtype, np.floating) else np.dtype(np.float64)


def check_indices(index: np.ndarray, size: int, what: str) -> np.ndarray:
    """`index` as intp after checking 0 <= index < size (IndexError otherwise)."""
    index = np.asarray(index, dtype=np.intp)
    if index.size and (index.min() < 0 or index.max() >= size):
        raise IndexError(f"{what} index out of range [0, {size})")
    return index


class _Inputs:
    """Transposed per-camera table and points, and checked indices, for one call."""

    def __init__(self, cameras, points, camera_index, point_index, dtype, jacobian, check):
        points = np.asarray(points).reshape(-1, 3)
        table = camera_table(cameras, dtype, jacobian)
        if check:
            camera_index = check_indices(camera_index, len(table), "camera")
            point_index = check_indices(point_index, len(points), "point")
        self.table_t = np.ascontiguousarray(table.T)
        self.points_t = np.ascontiguousarray(points.T, dtype=dtype)
        self.camera_index = np.asarray(camera_index, dtype=np.intp)
        self.point_index = np.asarray(point_index, dtype=np.intp)
        self.num_observations = len(self.camera_index)

    def for_chunks(self, ws: CameraWorkspace,
                   body: Callable[[slice, dict[str, np.ndarray]], None]) -> None:
        """body(slice, buffers) for every chunk, the camera rows and points gathered into
        the buffers; the workspace's runs of chunks run on threads at once (`body` must
        write only its slice).

        `take(mode="clip")` skips numpy's per-element bounds check (about 2x faster); the
        indices were checked once (or by the caller, `check=False`).
        """
        n, size = self.num_observations, ws.capacity
        parts = balanced_ranges(np.arange(-(-n // size) + 1), ws.threads)

        def run(thread: int, part: tuple[int, int]) -> None:
            for k in range(*part):
                sl = slice(k * size, min((k + 1) * size, n))
                buf = ws.views(sl.stop - sl.start, thread)
                buf["cam"] = cam = buf["cam"][:len(self.table_t)]
                np.take(self.table_t, self.camera_index[sl], axis=1, out=cam, mode="clip")
                np.take(self.points_t, self.point_index[sl], axis=1, out=buf["pt"],
                        mode="clip")
                body(sl, buf)

        run_parts(run, parts)


def _project_soa(cam: np.ndarray, pt: np.ndarray, tmp: np.ndarray) -> tuple[np.ndarray, ...]:
    """Q = R X + t, p = -Q_xy / Q_z, |p|^2 and the radial factor L, as rows of `tmp`.

    Returns (qx, qy, qz, px, py, r2, L), views of tmp rows 0..6; row 7 is scratch.
    """
    x, y, z = pt
    q = tmp[0:3]
    row = tmp[7]
    for i in range(3):
        np.multiply(cam[_R + 3 * i], x, out=q[i])
        np.multiply(cam[_R + 3 * i + 1], y, out=row)
        q[i] += row
        np.multiply(cam[_R + 3 * i + 2], z, out=row)
        q[i] += row
        q[i] += cam[_T + i]
    qx, qy, qz = q
    px, py, r2, lf = tmp[3], tmp[4], tmp[5], tmp[6]
    np.divide(-1.0, qz, out=row)
    np.multiply(qx, row, out=px)
    np.multiply(qy, row, out=py)
    np.multiply(px, px, out=r2)
    np.multiply(py, py, out=row)
    r2 += row
    np.multiply(cam[_K2], r2, out=lf)
    lf += cam[_K1]
    lf *= r2
    lf += 1
    return qx, qy, qz, px, py, r2, lf


def project(
    cameras: np.ndarray,
    points: np.ndarray,
    camera_index: np.ndarray,
    point_index: np.ndarray,
    *,
    out: np.ndarray | None = None,
    workspace: CameraWorkspace | None = None,
    check: bool = True,
) -> np.ndarray:
    """Predicted pixel positions (nobs x 2) of every observation.

    `out` receives the result; `workspace` supplies scratch buffers; `check=False` skips
    the index range check (for callers that validated the indices once).
    """
    dtype = _working_dtype(cameras, points)
    inputs = _Inputs(cameras, points, camera_index, point_index, dtype, False, check)
    ws = _workspace(workspace, inputs.num_observations, dtype)
    out = np.empty((inputs.num_observations, 2), dtype=dtype) if out is None else out

    def body(sl: slice, buf: dict[str, np.ndarray]) -> None:
        *_, px, py, _, lf = _project_soa(buf["cam"], buf["pt"], buf["tmp"])
        lf *= buf["cam"][_F]
        np.multiply(lf, px, out=out[sl, 0])
        np.multiply(lf, py, out=out[sl, 1])

    inputs.for_chunks(ws, body)
    return out


def residuals(
    cameras: np.ndarray,
    points: np.ndarray,
    camera_index: np.ndarray,
    point_index: np.ndarray,
    observations: np.ndarray,
    *,
    out: np.ndarray | None = None,
    workspace: CameraWorkspace | None = None,
    check: bool = True,
) -> np.ndarray:
    """Reprojection residuals p' - observed (nobs x 2); keywords as in `project`."""
    r = project(cameras, points, camera_index, point_index, out=out, workspace=workspace,
                check=check)
    r -= observations
    return r


def residuals_and_jacobian(
    cameras: np.ndarray,
    points: np.ndarray,
    camera_index: np.ndarray,
    point_index: np.ndarray,
    observations: np.ndarray,
    *,
    out: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
    workspace: CameraWorkspace | None = None,
    check: bool = True,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Residuals (nobs x 2) and analytic Jacobian blocks d r / d camera (nobs x 2 x 9) and
    d r / d point (nobs x 2 x 3). `out` = (r, Jc, Jp) buffers to fill; other keywords as
    in `project`."""
    dtype = _working_dtype(cameras, points)
    inputs = _Inputs(cameras, points, camera_index, point_index, dtype, True, check)
    nobs = inputs.num_observations
    ws = _workspace(workspace, nobs, dtype)
    if out is None:
        out = (np.empty((nobs, 2), dtype=dtype), np.empty((nobs, 2, 9), dtype=dtype),
               np.empty((nobs, 2, 3), dtype=dtype))
    r, jc, jp = out

    def body(sl: slice, buf: dict[str, np.ndarray]) -> None:
        _jacobian_chunk(buf["cam"], buf["pt"], buf["tmp"], buf["jac"], r[sl])
        length = sl.stop - sl.start
        jc[sl] = buf["jac"][:18].reshape(2, 9, length).transpose(2, 0, 1)
        jp[sl] = buf["jac"][18:].reshape(2, 3, length).transpose(2, 0, 1)

    inputs.for_chunks(ws, body)
    r -= observations
    return r, jc, jp


def _jacobian_chunk(cam: np.ndarray, pt: np.ndarray, tmp: np.ndarray, jac: np.ndarray,
                    r: np.ndarray) -> None:
    """Predictions into r (length x 2) and Jacobian rows into jac (24 x length):
    rows 0-8 d u / d camera, 9-17 d v / d camera, 18-20 d u / d point, 21-23 d v / d point."""
    qx, qy, qz, px, py, r2, lf = _project_soa(cam, pt, tmp)
    f, row = cam[_F], tmp[7]
    ju, jv = jac[0:9], jac[9:18]
    # Intrinsics columns: d/df = L p, d/dk1 = f r2 p, d/dk2 = f r2^2 p.
    np.multiply(lf, px, out=ju[6])
    np.multiply(lf, py, out=jv[6])
    np.multiply(f, r2, out=row)
    np.multiply(row, px, out=ju[7])
    np.multiply(row, py, out=jv[7])
    row *= r2
    np.multiply(row, px, out=ju[8])
    np.multiply(row, py, out=jv[8])
    np.multiply(ju[6], f, out=r[:, 0])
    np.multiply(jv[6], f, out=r[:, 1])
    # D = d p'/d p = f (L I + g p p^T) with g = 2 (k1 + 2 k2 r2);
    # A = d p'/d Q = -D [[1, 0, px], [0, 1, py]] / qz = d r / d t (translation columns).
    g, iz, d00, d01, d11 = tmp[8], tmp[9], tmp[10], tmp[11], tmp[12]
    np.multiply(cam[_K2], r2, out=g)
    g *= 2
    g += cam[_K1]
    g *= 2
    g *= f
    lf *= f
    np.multiply(g, px, out=row)
    np.multiply(row, py, out=d01)
    np.multiply(row, px, out=d00)
    d00 += lf
    np.multiply(g, py, out=row)
    np.multiply(row, py, out=d11)
    d11 += lf
    np.divide(-1.0, qz, out=iz)
    # Point block: A R.  Rotation block: B Jl with B_i = (R X) x A_i, as
    # d(R X)/dw = -[R X]_x Jl(w) and -v^T [u]_x = (u x v)^T.
    rx = tmp[13:16]
    np.subtract(tmp[0:3], cam[_T:_F], out=rx)
    b = tmp[16:19]
    for i, (di0, di1) in enumerate(((d00, d01), (d01, d11))):
        a = jac[9 * i + 3:9 * i + 6]
        np.multiply(di0, iz, out=a[0])
        np.multiply(di1, iz, out=a[1])
        np.multiply(a[0], px, out=a[2])
        np.multiply(a[1], py, out=row)
        a[2] += row
        _matmul_rows(a, cam, _R, jac[18 + 3 * i:21 + 3 * i], row)
        for k in range(3):
            k1, k2 = (k + 1) % 3, (k + 2) % 3
            np.multiply(rx[k1], a[k2], out=b[k])
            np.multiply(rx[k2], a[k1], out=row)
            b[k] -= row
        _matmul_rows(b, cam, _JL, jac[9 * i:9 * i + 3], row)


def _matmul_rows(v: np.ndarray, cam: np.ndarray, col: int, out: np.ndarray,
                 row: np.ndarray) -> None:
    """out[j] = sum_k v[k] * M[k, j] for the 3x3 table block M starting at column `col`."""
    for j in range(3):
        np.multiply(v[0], cam[col + j], out=out[j])
        for k in (1, 2):
            np.multiply(v[k], cam[col + 3 * k + j], out=row)
            out[j] += row
