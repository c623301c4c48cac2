"""Compiled (numba) camera model: cost, and residual + Jacobian + whitening + robust
correction fused in one pass per observation. The whitening is 1/sigma per observation
or the lower-triangular inverse Cholesky factor of a 2x2 covariance (`solver.bal.whitening`).

The numpy reference is `solver.camera` (model and operation order), `solver.loss` (losses
and Ceres' Corrector) and `solver.evaluator` (whitening, cost). Every formula here is
written in the reference's order of operations, so in float64 the results agree to the
last bits. Arithmetic is float64 throughout; float32 inputs are read as float64 and the
outputs rounded once on store (at least as accurate as the float32 reference).

Threading: the kernels are serial, compiled with `nogil`, and run on disjoint ranges of
observations at once from `solver.parallel` threads. `parallel=True` with `prange` was
tried first: the same kernels took 2.4x the compile time (30 s against 13 s of CPU for
every signature, on the 2-core VM), which a cold start pays. The cost is summed per fixed
chunk of `CHUNK` observations and the chunks in order, so it does not depend on the
thread count. The per-camera table (R, Jl, t, f, k1, k2) is computed first, once per
camera per call, into a buffer the caller owns.
"""

from __future__ import annotations

import math

import numpy as np

from ..loss import Loss
from ..parallel import run_parts
from .compiled import helper, kernel

CHUNK = 2048
_SERIES_THETA = 0.3
# Columns of the per-camera table: R (row-major), t, f, k1, k2, then Jl (row-major).
_R, _T, _F, _K1, _K2, _JL = 0, 9, 12, 13, 14, 15
TABLE_WIDTH = 24
# Loss codes of the kernels.
_LOSS_CODES = {"trivial": 0, "huber": 1, "cauchy": 2, "soft_l1": 3, "two_gaussian": 4}


def loss_parameters(loss: Loss) -> tuple[int, float, float]:
    """(code, p1, p2) of a `solver.loss` loss for the kernels: huber (a, a^2), cauchy and
    soft_l1 (b, 1/b), two_gaussian (1/K, chi2_cutoff); trivial (0, 0)."""
    code = _LOSS_CODES[loss.name]
    if code == 1:
        return code, float(loss.a), float(loss.b)
    if code in (2, 3):
        return code, float(loss.b), 1.0 / float(loss.b)
    if code == 4:
        return code, 1.0 / float(loss.k), float(loss.chi2_cutoff)
    return code, 0.0, 0.0


@helper
def _rho(code, s, p1, p2, tiny):
    """(rho, rho', rho'') of the loss `code` at s, as `solver.loss` evaluates them."""
    if code == 1:
        if s > p2:
            root = math.sqrt(s)
            rho1 = p1 / root
            if rho1 < tiny:
                rho1 = tiny
            return 2.0 * p1 * root - p2, rho1, -rho1 / (2.0 * s)
        return s, 1.0, 0.0
    if code == 2:
        inv = 1.0 / (1.0 + s * p2)
        rho1 = tiny if inv < tiny else inv
        return p1 * math.log1p(s * p2), rho1, -p2 * inv * inv
    if code == 3:
        total = 1.0 + s * p2
        root = math.sqrt(total)
        rho1 = 1.0 / root
        if rho1 < tiny:
            rho1 = tiny
        return 2.0 * p1 * (s * p2) / (root + 1.0), rho1, -(p2 * rho1) / (2.0 * total)
    if code == 4:
        if s > p2:
            return s * p1 + (1.0 - p1) * p2, p1, 0.0
        return s, 1.0, 0.0
    return s, 1.0, 0.0


@helper
def _corrector(s, rho1, rho2):
    """Ceres' Corrector: (sqrt(rho'), residual scaling, alpha / s), as `loss.corrector`."""
    sqrt_rho1 = math.sqrt(rho1)
    if s > 0.0 and rho2 > 0.0:
        alpha = 1.0 - math.sqrt(1.0 + 2.0 * s * rho2 / rho1)
        return sqrt_rho1, sqrt_rho1 / (1.0 - alpha), alpha / s
    return sqrt_rho1, sqrt_rho1, 0.0


@helper
def _correct_row(r, jc, jp, i, r0, r1, factor, scaling, alpha_sq):
    """Observation i's corrected blocks and residual (`loss.correct`): J <- sqrt(rho')
    (J - alpha/s r r^T J) with the uncorrected r = (r0, r1), then r <- scaling r."""
    if alpha_sq != 0.0:
        for p in range(jc.shape[2]):
            rtj = r0 * jc[i, 0, p] + r1 * jc[i, 1, p]
            jc[i, 0, p] = jc[i, 0, p] - alpha_sq * r0 * rtj
            jc[i, 1, p] = jc[i, 1, p] - alpha_sq * r1 * rtj
        for p in range(jp.shape[2]):
            rtj = r0 * jp[i, 0, p] + r1 * jp[i, 1, p]
            jp[i, 0, p] = jp[i, 0, p] - alpha_sq * r0 * rtj
            jp[i, 1, p] = jp[i, 1, p] - alpha_sq * r1 * rtj
    for d in range(2):
        for p in range(jc.shape[2]):
            jc[i, d, p] = jc[i, d, p] * factor
        for p in range(jp.shape[2]):
            jp[i, d, p] = jp[i, d, p] * factor
    r[i, 0] = r0 * scaling
    r[i, 1] = r1 * scaling


@kernel
def fill_table(cameras, table):
    """The per-camera table in float64, as `camera.camera_table(..., jacobian=True)`."""
    for c in range(cameras.shape[0]):
        w0, w1, w2 = np.float64(cameras[c, 0]), np.float64(cameras[c, 1]), np.float64(cameras[c, 2])
        t2 = w0 * w0 + w1 * w1 + w2 * w2
        theta = math.sqrt(t2)
        if theta < _SERIES_THETA:
            a = 1 - t2 / 6 * (1 - t2 / 20 * (1 - t2 / 42 * (1 - t2 / 72 * (1 - t2 / 110))))
            b = 0.5 * (1 - t2 / 12 * (1 - t2 / 30 * (1 - t2 / 56 * (1 - t2 / 90 * (
                1 - t2 / 132)))))
            e = (1 - t2 / 20 * (1 - t2 / 42 * (1 - t2 / 72 * (1 - t2 / 110 * (
                1 - t2 / 156))))) / 6
        else:
            s = math.sin(theta)
            h = math.sin(0.5 * theta)
            a = s / theta
            b = 2 * h * h / (theta * theta)
            e = (theta - s) / (theta * theta * theta)
        wx = ((0.0, -w2, w1), (w2, 0.0, -w0), (-w1, w0, 0.0))
        w = (w0, w1, w2)
        for i in range(3):
            for j in range(3):
                wx2 = w[i] * w[j] - t2 if i == j else w[i] * w[j]
                eye = 1.0 if i == j else 0.0
                table[c, _R + 3 * i + j] = eye + a * wx[i][j] + b * wx2
                table[c, _JL + 3 * i + j] = eye + b * wx[i][j] + e * wx2
        for k in range(3):
            table[c, _T + k] = cameras[c, 3 + k]
        table[c, _F] = cameras[c, 6]
        table[c, _K1] = cameras[c, 7]
        table[c, _K2] = cameras[c, 8]


@kernel
def evaluate_kernel(table, points, camera_index, point_index, observations, whitening,
                    code, p1, p2, tiny, partial, first, last, jacobian, r, jc, jp):
    """Chunks [first, last) of `CHUNK` observations: partial[k] = sum of rho(s) over chunk
    k, where s = |W r|^2 is the squared whitened residual. `whitening` (1-D, so that one
    signature serves every form) holds nothing (W = I), 1/sigma per observation
    (length nobs: W = I / sigma) or (w00, w10, w11) per observation (length 3 nobs: the
    lower-triangular W of a 2x2 covariance, `solver.bal.whitening`). With `jacobian` also
    fills r (nobs x 2), jc (nobs x 2 x 9), jp (nobs x 2 x 3) with the whitened and
    robustly corrected residuals and blocks; without it writes neither (the cost path
    forms the prediction as `camera.project` does, the other as `residuals_and_jacobian`).
    """
    nobs = camera_index.shape[0]
    full = nobs > 0 and whitening.shape[0] == 3 * nobs
    weighted = not full and whitening.shape[0] > 0
    for k in range(first, last):
        total = 0.0
        for i in range(k * CHUNK, min(nobs, (k + 1) * CHUNK)):
            c, p = camera_index[i], point_index[i]
            x, y, z = np.float64(points[p, 0]), np.float64(points[p, 1]), np.float64(points[p, 2])
            # Q = R X + t in the reference's order: R0 x, + R1 y, + R2 z, + t.
            qx = table[c, 0] * x + table[c, 1] * y + table[c, 2] * z + table[c, 9]
            qy = table[c, 3] * x + table[c, 4] * y + table[c, 5] * z + table[c, 10]
            qz = table[c, 6] * x + table[c, 7] * y + table[c, 8] * z + table[c, 11]
            f, k1, k2 = table[c, _F], table[c, _K1], table[c, _K2]
            row = -1.0 / qz
            px, py = qx * row, qy * row
            r2 = px * px + py * py
            lf = (k2 * r2 + k1) * r2 + 1.0
            w = np.float64(whitening[i]) if weighted else 1.0
            if not jacobian:
                r0 = (lf * f) * px - observations[i, 0]
                r1 = (lf * f) * py - observations[i, 1]
                if weighted:
                    r0, r1 = r0 * w, r1 * w
                elif full:
                    r0, r1 = (np.float64(whitening[3 * i]) * r0,
                              np.float64(whitening[3 * i + 1]) * r0
                              + np.float64(whitening[3 * i + 2]) * r1)
                s = r0 * r0 + r1 * r1
                total += s if code == 0 else _rho(code, s, p1, p2, tiny)[0]
                continue
            # Intrinsics columns: d/df = L p, d/dk1 = f r2 p, d/dk2 = f r2^2 p.
            fr2 = f * r2
            fr4 = fr2 * r2
            u6, v6 = lf * px, lf * py
            r0 = u6 * f - observations[i, 0]
            r1 = v6 * f - observations[i, 1]
            # D = f (L I + g p p^T); A = -D [[1, 0, px], [0, 1, py]] / qz.
            g = ((k2 * r2) * 2.0 + k1) * 2.0 * f
            lff = lf * f
            d01 = g * px * py
            d00 = g * px * px + lff
            d11 = g * py * py + lff
            iz = -1.0 / qz
            rx0, rx1, rx2 = qx - table[c, 9], qy - table[c, 10], qz - table[c, 11]
            for d in range(2):
                di0 = d00 if d == 0 else d01
                di1 = d01 if d == 0 else d11
                pd = px if d == 0 else py
                a0 = di0 * iz
                a1 = di1 * iz
                a2 = a0 * px + a1 * py
                # Point block A R; rotation block B Jl with B_k = (R X) x A_k.
                for j in range(3):
                    jp[i, d, j] = (a0 * table[c, j] + a1 * table[c, 3 + j]
                                   + a2 * table[c, 6 + j]) * w
                b0 = rx1 * a2 - rx2 * a1
                b1 = rx2 * a0 - rx0 * a2
                b2 = rx0 * a1 - rx1 * a0
                for j in range(3):
                    jc[i, d, j] = (b0 * table[c, _JL + j] + b1 * table[c, _JL + 3 + j]
                                   + b2 * table[c, _JL + 6 + j]) * w
                jc[i, d, 3] = a0 * w
                jc[i, d, 4] = a1 * w
                jc[i, d, 5] = a2 * w
                jc[i, d, 6] = (u6 if d == 0 else v6) * w
                jc[i, d, 7] = fr2 * pd * w
                jc[i, d, 8] = fr4 * pd * w
            if full:
                # The reference whitens the stored blocks: W J row by row, then W r.
                w00 = np.float64(whitening[3 * i])
                w10 = np.float64(whitening[3 * i + 1])
                w11 = np.float64(whitening[3 * i + 2])
                for q in range(jc.shape[2]):
                    v0, v1 = np.float64(jc[i, 0, q]), np.float64(jc[i, 1, q])
                    jc[i, 0, q] = w00 * v0
                    jc[i, 1, q] = w10 * v0 + w11 * v1
                for q in range(jp.shape[2]):
                    v0, v1 = np.float64(jp[i, 0, q]), np.float64(jp[i, 1, q])
                    jp[i, 0, q] = w00 * v0
                    jp[i, 1, q] = w10 * v0 + w11 * v1
                r[i, 0] = w00 * r0
                r[i, 1] = w10 * r0 + w11 * r1
            else:
                r[i, 0] = r0 * w
                r[i, 1] = r1 * w
            # The reference squares and corrects the stored (working-dtype) residual.
            s0, s1 = np.float64(r[i, 0]), np.float64(r[i, 1])
            s = s0 * s0 + s1 * s1
            if code == 0:
                total += s
                continue
            rho, rho1, rho2 = _rho(code, s, p1, p2, tiny)
            total += rho
            factor, scaling, alpha_sq = _corrector(s, rho1, rho2)
            _correct_row(r, jc, jp, i, s0, s1, factor, scaling, alpha_sq)
        partial[k] = total


def num_chunks(num_observations: int) -> int:
    """Length of the kernels' `partial` buffer."""
    return max(1, -(-int(num_observations) // CHUNK))


def kernel_array(a: np.ndarray, dtype: np.dtype | None = None) -> np.ndarray:
    """a as the kernels take it: C-contiguous and writable (numba compiles a separate
    signature for each layout and for read-only arrays), copied only when it is not."""
    return np.require(a, dtype=dtype, requirements=["C", "W"])


class CameraKernels:
    """The compiled cost and linearization of one problem: its indices, observations,
    whitening and loss, the scratch buffers (camera table, cost partials) set up once, and
    the runs of chunks the threads take. `whitening`: None (every sigma 1), 1/sigma per
    observation (nobs,) or the 2x2 whitening (w00, w10, w11) per observation (nobs x 3,
    `solver.bal.whitening`)."""

    def __init__(self, camera_index: np.ndarray, point_index: np.ndarray,
                 observations: np.ndarray, whitening: np.ndarray | None, loss: Loss,
                 num_cameras: int, dtype: np.dtype, threads: int = 1) -> None:
        dtype = np.dtype(dtype)
        self.dtype = dtype
        self.camera_index = kernel_array(camera_index, np.intp)
        self.point_index = kernel_array(point_index, np.intp)
        self.observations = kernel_array(observations, dtype)
        self.whitening = kernel_array(
            np.zeros(0) if whitening is None else np.ravel(whitening), dtype)
        self.code, self.p1, self.p2 = loss_parameters(loss)
        self.tiny = float(np.finfo(dtype).tiny)
        self.table = np.empty((max(int(num_cameras), 1), TABLE_WIDTH))
        chunks = num_chunks(len(self.camera_index))
        self.partial = np.zeros(chunks)
        bounds = np.linspace(0, chunks, min(max(int(threads), 1), chunks) + 1).astype(int)
        self.parts = [(int(a), int(b)) for a, b in zip(bounds[:-1], bounds[1:], strict=True)]
        self._no_blocks = (np.zeros((0, 2), dtype), np.zeros((0, 2, 9), dtype),
                           np.zeros((0, 2, 3), dtype))

    def _run(self, cameras: np.ndarray, points: np.ndarray, jacobian: bool,
             out: tuple[np.ndarray, np.ndarray, np.ndarray]) -> float:
        fill_table(kernel_array(cameras, self.dtype), self.table)
        points = kernel_array(points, self.dtype)
        args = (self.table, points, self.camera_index, self.point_index, self.observations,
                self.whitening, self.code, self.p1, self.p2, self.tiny, self.partial)
        run_parts(lambda _, part: evaluate_kernel(*args, *part, jacobian, *out), self.parts)
        return 0.5 * float(np.sum(self.partial))

    def cost(self, cameras: np.ndarray, points: np.ndarray) -> float:
        """0.5 sum_k rho(s_k) at (cameras n x 9, points m x 3)."""
        return self._run(cameras, points, False, self._no_blocks)

    def linearize(self, cameras: np.ndarray, points: np.ndarray, r: np.ndarray,
                  jc: np.ndarray, jp: np.ndarray) -> float:
        """The cost; r (nobs x 2), jc, jp (C-contiguous, the kernels' dtype) filled with
        the whitened, corrected residual and blocks."""
        return self._run(cameras, points, True, (r, jc, jp))


def warm_up(dtypes: tuple[type, ...] = (np.float64, np.float32)) -> None:
    """Every kernel once in each of `dtypes`, so the disk cache holds each signature (the
    loss and the weighting are run-time arguments: one signature serves all)."""
    from ..loss import make_loss

    cameras = np.array([[0.1, -0.2, 0.05, 0.1, 0.2, -5.0, 500.0, 0.01, -0.001]])
    points = np.array([[0.1, 0.2, 0.3], [-0.2, 0.1, 0.0]])
    ci, pi = np.zeros(2, np.intp), np.arange(2, dtype=np.intp)
    for dtype in dtypes:
        obs = np.zeros((2, 2), dtype)
        r = np.empty((2, 2), dtype)
        jc, jp = np.empty((2, 2, 9), dtype), np.empty((2, 2, 3), dtype)
        for whitening in (None, np.ones(2, dtype), np.ones((2, 3), dtype)):
            kernels = CameraKernels(ci, pi, obs, whitening, make_loss("huber"), 1, dtype)
            kernels.cost(cameras, points)
            kernels.linearize(cameras, points, r, jc, jp)
