"""Compiled (numba) kernels of the shared-intrinsics path (COLMAP camera models):

- `project_models`: every observation's whitened residual and Jacobian, for each COLMAP
  model (the numpy reference: `ModelEvaluator` with cpu_kernels="numpy", over
  `solver.camera_models`);
- `reduced_values`: the reduced camera system S of the step (`solver.linear.model_pairs`,
  whose `ModelPairs.reduced` with compiled=False is the numpy reference), from sums over
  observation pairs, one w x w block per pair of images;
- `padded_blocks`, `compressed_blocks`, `column_sums_sq`, `scale_by_column`: the camera
  side's CSR values as padded per-observation blocks and back, the Jacobian's squared
  column norms and its column scaling (`ModelJacobian`'s, `ModelPairs.camera_blocks`'
  and `ModelEvaluator.linearize`'s numpy forms are the references);
- `scatter_keys`: once per solve, where each entry of those blocks goes in S's lower
  triangle and with what weight (`ModelPairs`' numpy `_scatter` is the reference).

An image's camera side is its pose and its camera's intrinsics, padded to a common width
w (at most 6 + 8); a pair of observations of one point takes Zt_a^T Zt_b from the block of
its two images, an observation alone adds Jc^T Jc to its image's diagonal block. As in
`numba_schur`, Zt = B~^T Jc (3 x w) is never formed: Zt_a^T Zt_b = Jc_a^T (B~_a B~_b^T) Jc_b
has a 2 x 2 core, 2 multiply-adds per entry and pair instead of 3. Pairs
come sorted by block ("target") with `target_ptr` (targets + 1) delimiting each target's
run. The callers run parts (ranges of observations or targets) on threads
(`solver.parallel.run_parts`), `reduced_values` each into its own values array, and the
kernels release the GIL.
"""

from __future__ import annotations

import numpy as np

from .compiled import kernel
from .numba_schur import gram_add

# Observations (own terms) or pairs gathered at a time by `reduced_values`.
GATHER = 64


@kernel
def reduced_values(own, own_ptr, jc, rows, left, right, target_ptr, dest, weight, values,
                   first, last):
    """S's values for targets first..last-1: each target's block
    sum Jc_k^T Jc_k - sum Jc_a^T (B~_a B~_b^T) Jc_b (over its own observations and its
    pairs; Zt_a^T Zt_b with Zt = B~^T Jc, through a 2 x 2 core) added into `values` at
    `dest`, `weight` times (0: an entry S's lower triangle does not hold). jc: nobs x 2 x w,
    rows (B~): nobs x 2 x 3. A part writes a `values` of its own: targets of different
    parts share S's entries. Up to GATHER observations or pairs at a time are gathered as
    the columns of two buffers (Jc_a's rows; Jc_k's, or the core times Jc_b's) and summed
    by `numba_schur.gram_add`'s dot products, the block padded to a multiple of 3."""
    w = jc.shape[2]
    size = (w + 2) // 3 * 3
    acc = np.empty((size, size))
    lbuf = np.zeros((size, 2 * GATHER))
    rbuf = np.zeros((size, 2 * GATHER))
    for t in range(first, last):
        for r in range(size):
            for c in range(size):
                acc[r, c] = 0.0
        s, e = own_ptr[t], own_ptr[t + 1]
        for f in range(s, e, GATHER):
            n = 0
            for p in range(f, min(e, f + GATHER)):
                k = own[p]
                for r in range(w):
                    lbuf[r, n] = jc[k, 0, r]
                    lbuf[r, n + 1] = jc[k, 1, r]
                n += 2
            gram_add(lbuf, lbuf, n, acc, size, False)
        s, e = target_ptr[t], target_ptr[t + 1]
        for f in range(s, e, GATHER):
            n = 0
            for p in range(f, min(e, f + GATHER)):
                a, b = left[p], right[p]
                for i in range(2):
                    m0 = -(rows[a, i, 0] * rows[b, 0, 0] + rows[a, i, 1] * rows[b, 0, 1]
                           + rows[a, i, 2] * rows[b, 0, 2])
                    m1 = -(rows[a, i, 0] * rows[b, 1, 0] + rows[a, i, 1] * rows[b, 1, 1]
                           + rows[a, i, 2] * rows[b, 1, 2])
                    for c in range(w):
                        lbuf[c, n + i] = jc[a, i, c]
                        rbuf[c, n + i] = m0 * jc[b, 0, c] + m1 * jc[b, 1, c]
                n += 2
            gram_add(lbuf, rbuf, n, acc, size, False)
        base = t * w * w
        for r in range(w):
            for c in range(w):
                k = weight[base + r * w + c]
                if k != 0:
                    values[dest[base + r * w + c]] += k * acc[r, c]


@kernel
def scatter_keys(rows_image, cols_image, colmap, nc, dense, key, weight):
    """For entry (a, b) of the block of targets t (images rows_image[t] >= cols_image[t]),
    at t w^2 + a w + b: key = its place in S (row-major lower triangle where `dense`, else
    column-major) and weight 1, 2 for the diagonal of an intrinsics block that an
    off-diagonal block's two images share (it comes with its transpose), 0 (key 0) for
    padding and entries above the diagonal. colmap[i, a]: image i's S column of its slot a
    (-1: padding)."""
    w = colmap.shape[1]
    for t in range(len(rows_image)):
        ri, ci = rows_image[t], cols_image[t]
        off = ri != ci
        for a in range(w):
            r = colmap[ri, a]
            base = (t * w + a) * w
            for b in range(w):
                c = colmap[ci, b]
                if r >= 0 and c >= 0 and (off or r >= c):
                    hi, lo = max(r, c), min(r, c)
                    key[base + b] = hi * nc + lo if dense else lo * nc + hi
                    weight[base + b] = 2 if off and r == c else 1
                else:
                    key[base + b] = 0
                    weight[base + b] = 0


@kernel
def padded_blocks(indptr, data, out):
    """out[k, i, :] = the values of CSR row 2k + i, zero-padded to out.shape[2]."""
    w = out.shape[2]
    for k in range(out.shape[0]):
        for i in range(2):
            s, e = indptr[2 * k + i], indptr[2 * k + i + 1]
            for c in range(w):
                out[k, i, c] = data[s + c] if s + c < e else 0.0


@kernel
def compressed_blocks(indptr, blocks, data):
    """The inverse of `padded_blocks`: CSR row 2k + i's values from blocks[k, i, :]."""
    for k in range(blocks.shape[0]):
        for i in range(2):
            s, e = indptr[2 * k + i], indptr[2 * k + i + 1]
            for c in range(e - s):
                data[s + c] = blocks[k, i, c]


@kernel
def column_sums_sq(indices, data, out):
    """out[j] = sum of data[k]^2 over the entries k of column j (out cleared first)."""
    for j in range(len(out)):
        out[j] = 0.0
    for k in range(len(data)):
        out[indices[k]] += data[k] * data[k]


@kernel
def scale_by_column(indices, data, scale):
    """data[k] *= scale[indices[k]]: a CSR matrix's columns times `scale`."""
    for k in range(len(data)):
        data[k] *= scale[indices[k]]


@kernel
def project_models(x, rot, jl, image, point, model, offset, observed, weight, point_base,
                   r, camera, jpoint, jacobian, first, last):
    """Whitened residuals (and with `jacobian`, their Jacobian) of observations
    first..last-1 of a shared-intrinsics problem: `solver.camera_models`' projection of
    every COLMAP model (`model` holds each observation's model id, `offset` where its
    camera's parameters start in x), as `ModelEvaluator` forms them in numpy.

    x: poses (6 per image: angle-axis, translation), intrinsics, then points from
    `point_base`; rot, jl: each image's rotation and its left Jacobian (images x 3 x 3);
    weight: 1 / sigma per observation. Writes r (nobs x 2), camera (nobs x 2 x (6 + kmax):
    pose columns, then the model's intrinsics; the padding is left as it is) and jpoint
    (nobs x 2 x 3)."""
    jd = np.empty((2, 2))
    je = np.zeros((2, 4))
    jpc = np.empty((2, 3))
    for k in range(first, last):
        i, p, m, o, w = image[k], point[k], model[k], offset[k], weight[k]
        q = point_base + 3 * p
        rx0 = rot[i, 0, 0] * x[q] + rot[i, 0, 1] * x[q + 1] + rot[i, 0, 2] * x[q + 2]
        rx1 = rot[i, 1, 0] * x[q] + rot[i, 1, 1] * x[q + 1] + rot[i, 1, 2] * x[q + 2]
        rx2 = rot[i, 2, 0] * x[q] + rot[i, 2, 1] * x[q + 1] + rot[i, 2, 2] * x[q + 2]
        iz = 1 / (rx2 + x[6 * i + 5])
        xn, yn = (rx0 + x[6 * i + 3]) * iz, (rx1 + x[6 * i + 4]) * iz
        if m == 1 or m == 4:            # PINHOLE, OPENCV: fx fy cx cy ...
            fx, fy, cx, cy, extra = x[o], x[o + 1], x[o + 2], x[o + 3], o + 4
        else:                           # one focal length: f cx cy ...
            fx, fy, cx, cy, extra = x[o], x[o], x[o + 1], x[o + 2], o + 3
        dx = dy = 0.0
        jd[0, 0], jd[0, 1], jd[1, 0], jd[1, 1] = 1.0, 0.0, 0.0, 1.0
        if m >= 2:                      # radial terms (SIMPLE_RADIAL, RADIAL, OPENCV)
            k1 = x[extra]
            k2 = x[extra + 1] if m >= 3 else 0.0
            r2 = xn * xn + yn * yn
            radial = k1 * r2 + k2 * r2 * r2
            g = k1 + 2 * k2 * r2
            dx, dy = xn * radial, yn * radial
            xy2g = 2 * g * xn * yn
            jd[0, 0] = 1 + radial + 2 * g * xn * xn
            jd[0, 1] = xy2g
            jd[1, 0] = xy2g
            jd[1, 1] = 1 + radial + 2 * g * yn * yn
            je[0, 0], je[1, 0] = xn * r2, yn * r2
            je[0, 1], je[1, 1] = xn * r2 * r2, yn * r2 * r2
            if m == 4:
                p1, p2 = x[extra + 2], x[extra + 3]
                xy = xn * yn
                dx = xn * radial + 2 * p1 * xy + p2 * (r2 + 2 * xn * xn)
                dy = yn * radial + 2 * p2 * xy + p1 * (r2 + 2 * yn * yn)
                jd[0, 0] += 2 * p1 * yn + 6 * p2 * xn
                jd[0, 1] += 2 * p1 * xn + 2 * p2 * yn
                jd[1, 0] += 2 * p2 * yn + 2 * p1 * xn
                jd[1, 1] += 2 * p2 * xn + 6 * p1 * yn
                je[0, 2], je[1, 2] = 2 * xy, r2 + 2 * yn * yn
                je[0, 3], je[1, 3] = r2 + 2 * xn * xn, 2 * xy
        xd, yd = xn + dx, yn + dy
        r[k, 0] = (fx * xd + cx - observed[k, 0]) * w
        r[k, 1] = (fy * yd + cy - observed[k, 1]) * w
        if not jacobian:
            continue
        for row in range(2):
            f = fx if row == 0 else fy
            a0, a1 = jd[row, 0] * f, jd[row, 1] * f
            jpc[row, 0] = a0 * iz
            jpc[row, 1] = a1 * iz
            jpc[row, 2] = -(a0 * xn + a1 * yn) * iz
        for row in range(2):
            # d/dw = -(jpc [R X]_x) Jl, d/dt = jpc, d/dX = jpc R.
            s0 = jpc[row, 1] * rx2 - jpc[row, 2] * rx1
            s1 = jpc[row, 2] * rx0 - jpc[row, 0] * rx2
            s2 = jpc[row, 0] * rx1 - jpc[row, 1] * rx0
            for c in range(3):
                camera[k, row, c] = -(s0 * jl[i, 0, c] + s1 * jl[i, 1, c]
                                      + s2 * jl[i, 2, c]) * w
                camera[k, row, 3 + c] = jpc[row, c] * w
                jpoint[k, row, c] = (jpc[row, 0] * rot[i, 0, c] + jpc[row, 1] * rot[i, 1, c]
                                     + jpc[row, 2] * rot[i, 2, c]) * w
        if m == 1 or m == 4:
            camera[k, 0, 6], camera[k, 0, 7] = xd * w, 0.0
            camera[k, 1, 6], camera[k, 1, 7] = 0.0, yd * w
            principal = 8
        else:
            camera[k, 0, 6], camera[k, 1, 6] = xd * w, yd * w
            principal = 7
        camera[k, 0, principal], camera[k, 0, principal + 1] = w, 0.0
        camera[k, 1, principal], camera[k, 1, principal + 1] = 0.0, w
        extras = 0 if m <= 1 else (1 if m == 2 else (2 if m == 3 else 4))
        for e in range(extras):
            camera[k, 0, principal + 2 + e] = fx * je[0, e] * w
            camera[k, 1, principal + 2 + e] = fy * je[1, e] * w


def warm_up() -> None:
    """Call the kernels once on tiny arrays of the types the shared-intrinsics path
    passes, so numba compiles them into its cache (or loads them), and the ahead-of-time
    build records their signatures."""
    index = np.zeros(2, dtype=np.int64)
    ptr = np.array([0, 2], dtype=np.int64)
    for dest_type in (np.int32, np.int64):
        reduced_values(index, ptr, np.ones((1, 2, 2)), np.ones((1, 2, 3)), index, index, ptr,
                       np.zeros(4, dtype=dest_type), np.ones(4, dtype=np.int8), np.zeros(1),
                       0, 1)
    for index_type in (np.int32, np.int64):
        indptr = np.array([0, 2, 4], dtype=index_type)
        indices = np.array([0, 1, 0, 1], dtype=index_type)
        padded_blocks(indptr, np.ones(4), np.empty((1, 2, 3)))
        compressed_blocks(indptr, np.ones((1, 2, 3)), np.empty(4))
        column_sums_sq(indices, np.ones(4), np.empty(2))
        scale_by_column(indices, np.ones(4), np.ones(2))
    colmap = np.array([[0, 1], [2, -1]], dtype=np.int64)
    for dense in (True, False):
        for key_type in (np.int32, np.int64):
            scatter_keys(ptr[:1] + 1, ptr[:1], colmap, 3, dense, np.empty(4, dtype=key_type),
                         np.empty(4, dtype=np.int8))
    x = np.r_[np.zeros(6), 500.0, 500.0, 320.0, 240.0, np.zeros(4), 0.0, 0.0, 2.0]
    rot = np.eye(3)[None].repeat(1, axis=0)
    one = np.zeros(1, dtype=np.int64)
    for jacobian in (False, True):
        project_models(x, rot, rot.copy(), one, one, one + 4, one + 6, np.zeros((1, 2)),
                       np.ones(1), 14, np.empty((1, 2)), np.empty((1, 2, 14)),
                       np.empty((1, 2, 3)), jacobian, 0, 1)
