"""Compiled (numba) kernels of the Schur step solvers on the CPU.

The same algebra as `solver.linear.schur` (the numpy reference), fused per point and per
camera: V_p = sum Jp^T Jp + D_p^2, L_p^-1 (closed-form 3x3 Cholesky), L_p^-1 g_p,
A_k = L_p^-1 Jp_k^T and the reduced right-hand side -g_c + W V^-1 g_p in one pass over each
point's observations; S = U - sum Zt_a^T Zt_b written straight into the storage the solver
factors (the dense lower triangle, or CHOLMOD's values array); the implicit product
S x = U x - Zc (Zp x) in one pass over the points; back-substitution; the Schur-Jacobi
blocks and their inverses.

Zt_k = L_p^-1 W_k^T = A_k Jc_k is never stored: an observation has two residuals, so A_k
(3 x 2) and the camera block Jc_k (2 x 9) hold it in 6 values where Zt_k takes 27, and
Zt_a^T Zt_b = Jc_a^T (A_a^T A_b) Jc_b has a 2x2 core. The step keeps 48 bytes per
observation instead of 216 (float64), and S's pair sums do 2 multiply-adds per entry and
pair instead of 3.

Work is cut into `parts` (ranges of points, cameras or block rows of about equal cost); a
kernel call does parts first..last-1 and releases the GIL, so the caller runs the parts on
threads (`solver.parallel.run_parts`, which lets the free threads take a late one's parts:
numba's own `prange` waits for every thread, and on a busy 2-core machine that made steps
several times slower than numpy's). Writes are race-free: a part owns its points' rows, its
cameras' blocks or its block rows of S, and sums over cameras made from points (the
right-hand side, S x, Zc y) go into one partial array per part, added at the end in part
order, so results do not depend on scheduling. Arrays: jc nobs x 2 x 9, jp nobs x 2 x 3,
r nobs x 2 in the Jacobian's order; za nobs x 3 x 2 in point-major order (`order[k]` is
the Jacobian row of point-major position k, `cam[k]`, `pt[k]` its camera and point);
u cameras x 9 x 9. Per-point and per-camera sums accumulate in float64 whatever the
storage type.
"""

from __future__ import annotations

import numpy as np

from .compiled import helper, kernel


@kernel
def eliminate_points(jc, jp, r, point_d2, order, point_ptr, cam, parts, za, linv, sgp,
                     rhs_parts, first, last):
    """Per point: L^-1 (into linv, rounded to its type), L^-1 g_p (sgp), A = L^-1 Jp^T per
    observation (za, formed from the rounded L^-1) and the point's terms of
    -g_c + W V^-1 g_p, summed per camera into rhs_parts[part] (float64). Returns how many
    V_p are not positive definite."""
    nbad = 0
    for q in range(first, last):
        rhs = rhs_parts[q]
        rhs[:, :] = 0.0
        for p in range(parts[q], parts[q + 1]):
            s, e = point_ptr[p], point_ptr[p + 1]
            v00 = v10 = v11 = v20 = v21 = v22 = 0.0
            g0 = g1 = g2 = 0.0
            for k in range(s, e):
                o = order[k]
                for a in range(2):
                    x0 = np.float64(jp[o, a, 0])
                    x1 = np.float64(jp[o, a, 1])
                    x2 = np.float64(jp[o, a, 2])
                    ra = np.float64(r[o, a])
                    v00 += x0 * x0
                    v10 += x1 * x0
                    v11 += x1 * x1
                    v20 += x2 * x0
                    v21 += x2 * x1
                    v22 += x2 * x2
                    g0 += x0 * ra
                    g1 += x1 * ra
                    g2 += x2 * ra
            v00 += point_d2[p, 0]
            v11 += point_d2[p, 1]
            v22 += point_d2[p, 2]
            l00 = np.sqrt(v00)
            l10 = v10 / l00
            l20 = v20 / l00
            l11 = np.sqrt(v11 - l10 * l10)
            l21 = (v21 - l20 * l10) / l11
            l22 = np.sqrt(v22 - l20 * l20 - l21 * l21)
            i00 = 1.0 / l00
            i11 = 1.0 / l11
            i22 = 1.0 / l22
            i10 = -l10 * i00 * i11
            i21 = -l21 * i11 * i22
            i20 = -(l20 * i00 + l21 * i10) * i22
            if not (v00 > 0 and np.isfinite(i00) and np.isfinite(i11) and np.isfinite(i22)
                    and np.isfinite(i10) and np.isfinite(i21) and np.isfinite(i20)):
                nbad += 1
            # L^-1 g_p and u = L^-T L^-1 g_p = V^-1 g_p, in float64.
            s0 = i00 * g0
            s1 = i10 * g0 + i11 * g1
            s2 = i20 * g0 + i21 * g1 + i22 * g2
            u0 = i00 * s0 + i10 * s1 + i20 * s2
            u1 = i11 * s1 + i21 * s2
            u2 = i22 * s2
            lp = linv[p]
            lp[0, 0] = i00
            lp[0, 1] = 0.0
            lp[0, 2] = 0.0
            lp[1, 0] = i10
            lp[1, 1] = i11
            lp[1, 2] = 0.0
            lp[2, 0] = i20
            lp[2, 1] = i21
            lp[2, 2] = i22
            sgp[p, 0] = s0
            sgp[p, 1] = s1
            sgp[p, 2] = s2
            # A from L^-1 as stored (rounded where the step is float32).
            q00 = np.float64(lp[0, 0])
            q10 = np.float64(lp[1, 0])
            q11 = np.float64(lp[1, 1])
            q20 = np.float64(lp[2, 0])
            q21 = np.float64(lp[2, 1])
            q22 = np.float64(lp[2, 2])
            for k in range(s, e):
                o = order[k]
                c = cam[k]
                # A = L^-1 Jp^T (3 x 2); Zt = A Jc.
                z = za[k]
                a00 = q00 * jp[o, 0, 0]
                a01 = q00 * jp[o, 1, 0]
                a10 = q10 * jp[o, 0, 0] + q11 * jp[o, 0, 1]
                a11 = q10 * jp[o, 1, 0] + q11 * jp[o, 1, 1]
                a20 = q20 * jp[o, 0, 0] + q21 * jp[o, 0, 1] + q22 * jp[o, 0, 2]
                a21 = q20 * jp[o, 1, 0] + q21 * jp[o, 1, 1] + q22 * jp[o, 1, 2]
                y0 = (jp[o, 0, 0] * u0 + jp[o, 0, 1] * u1 + jp[o, 0, 2] * u2) - r[o, 0]
                y1 = (jp[o, 1, 0] * u0 + jp[o, 1, 1] * u1 + jp[o, 1, 2] * u2) - r[o, 1]
                z[0, 0] = a00
                z[0, 1] = a01
                z[1, 0] = a10
                z[1, 1] = a11
                z[2, 0] = a20
                z[2, 1] = a21
                for j in range(9):
                    rhs[c, j] += np.float64(jc[o, 0, j]) * y0 + np.float64(jc[o, 1, j]) * y1
    return nbad


# Observations a camera's Gram sum gathers at a time (`camera_hessian`).
HESSIAN_OBSERVATIONS = 64


@kernel
def camera_hessian(jc, camera_obs, camera_ptr, camera_d2, parts, u, first, last):
    """u[c] = sum over camera c's observations of Jc^T Jc, plus D_c^2 on its diagonal
    (float64); camera_obs lists Jacobian rows camera by camera. Up to
    HESSIAN_OBSERVATIONS rows at a time are gathered as the columns of a 9 x 2n buffer
    and summed by `gram_add` (its lower 3x3 groups, then mirrored): 3-4x faster than
    the scalar sum per row, whose gathers from the Jacobian waited on each other."""
    left = np.empty((9, 2 * HESSIAN_OBSERVATIONS))
    for q in range(first, last):
        for c in range(parts[q], parts[q + 1]):
            uc = u[c]
            uc[:, :] = 0.0
            s, e = camera_ptr[c], camera_ptr[c + 1]
            for f in range(s, e, HESSIAN_OBSERVATIONS):
                n = 0
                for t in range(f, min(e, f + HESSIAN_OBSERVATIONS)):
                    o = camera_obs[t]
                    for i in range(9):
                        left[i, n] = jc[o, 0, i]
                        left[i, n + 1] = jc[o, 1, i]
                    n += 2
                gram_add(left, left, n, uc, 9, True)
            for i in range(9):
                uc[i, i] += camera_d2[c, i]
                for j in range(i):
                    uc[j, i] = uc[i, j]


@helper(fastmath={"reassoc", "contract"})
def gram_add(left, right, n, tile, size, lower):
    """tile[r, c] += left[r, :n] . right[c, :n] (size x size, size a multiple of 3) in 3x3
    groups of dot products; `lower`: only the groups on and below the diagonal (a Gram
    matrix's, whose caller mirrors them)."""
    for r0 in range(0, size, 3):
        a0, a1, a2 = left[r0], left[r0 + 1], left[r0 + 2]
        for c0 in range(0, r0 + 3 if lower else size, 3):
            b0, b1, b2 = right[c0], right[c0 + 1], right[c0 + 2]
            s00 = s01 = s02 = s10 = s11 = s12 = s20 = s21 = s22 = 0.0
            for q in range(n):
                x0, x1, x2 = a0[q], a1[q], a2[q]
                y0, y1, y2 = b0[q], b1[q], b2[q]
                s00 += x0 * y0
                s01 += x0 * y1
                s02 += x0 * y2
                s10 += x1 * y0
                s11 += x1 * y1
                s12 += x1 * y2
                s20 += x2 * y0
                s21 += x2 * y1
                s22 += x2 * y2
            tile[r0 + 0, c0 + 0] += s00
            tile[r0 + 0, c0 + 1] += s01
            tile[r0 + 0, c0 + 2] += s02
            tile[r0 + 1, c0 + 0] += s10
            tile[r0 + 1, c0 + 1] += s11
            tile[r0 + 1, c0 + 2] += s12
            tile[r0 + 2, c0 + 0] += s20
            tile[r0 + 2, c0 + 1] += s21
            tile[r0 + 2, c0 + 2] += s22


@helper(fastmath={"reassoc", "contract"})
def _pair_sum(za, jc, order, pair_a, pair_b, start, end, left, right, tile):
    """tile = sum over pairs e in start..end-1 of Zt_a^T Zt_b = Jc_a^T (A_a^T A_b) Jc_b
    (a, b = pair_a[e], pair_b[e]; 9x9, float64): up to left.shape[1] / 2 pairs at a time,
    Jc_a^T (A_a^T A_b) and Jc_b^T gathered as columns of left and right (9 x 2 per pair),
    then tile[r, c] += left[r, :n] . right[c, :n] (`gram_add`). The
    buffers' width bounds their memory and keeps them in cache whatever the number of
    points two cameras share.

    Compiled with reassociation (and fused multiply-adds), as `gram_add` is: numba leaves
    LLVM's SLP vectorizer off, so 9x9 block products compile to scalar code, and strict
    floating point keeps the loop vectorizer from sums. Vectorized dot products over the
    gathered pairs ran 2x faster than one BLAS product per block and ~4x faster than the
    scalar block products. Only the order of the additions changes (no finite-math
    assumptions: NaN and infinities propagate as usual)."""
    for r in range(9):
        for c in range(9):
            tile[r, c] = 0.0
    step = left.shape[1] // 2
    for first in range(start, end, step):
        n = 0
        for e in range(first, min(end, first + step)):
            ka, kb = pair_a[e], pair_b[e]
            aa, ab = za[ka], za[kb]
            # M = A_a^T A_b (2 x 2).
            m00 = (np.float64(aa[0, 0]) * ab[0, 0] + np.float64(aa[1, 0]) * ab[1, 0]
                   + np.float64(aa[2, 0]) * ab[2, 0])
            m01 = (np.float64(aa[0, 0]) * ab[0, 1] + np.float64(aa[1, 0]) * ab[1, 1]
                   + np.float64(aa[2, 0]) * ab[2, 1])
            m10 = (np.float64(aa[0, 1]) * ab[0, 0] + np.float64(aa[1, 1]) * ab[1, 0]
                   + np.float64(aa[2, 1]) * ab[2, 0])
            m11 = (np.float64(aa[0, 1]) * ab[0, 1] + np.float64(aa[1, 1]) * ab[1, 1]
                   + np.float64(aa[2, 1]) * ab[2, 1])
            ja, jb = jc[order[ka]], jc[order[kb]]
            for c in range(9):
                a0, a1 = np.float64(ja[0, c]), np.float64(ja[1, c])
                left[c, n] = a0 * m00 + a1 * m10
                left[c, n + 1] = a0 * m01 + a1 * m11
                right[c, n] = jb[0, c]
                right[c, n + 1] = jb[1, c]
            n += 2
        gram_add(left, right, n, tile, 9, False)


@kernel
def assemble_schur(za, jc, order, u, row_parts, row_ptr, row_cols, pair_ptr, pair_a, pair_b,
                   row_offset, row_stride, lefts, rights, tiles, dense_n, out, first, last):
    """Write S's lower block triangle into the flat float64 array `out`, block row by block
    row: block t = (i, row_cols[t]) of row i is [diagonal] u[i] - sum over its observation
    pairs e in pair_ptr[t]..pair_ptr[t+1] of Zt_{pair_a[e]}^T Zt_{pair_b[e]}.

    dense_n > 0: `out` is a C-ordered dense_n x dense_n array (entry (r, c) of block (i, j)
    at (9i + r) dense_n + 9j + c); row i's blocks, every j <= i, are cleared first. Else
    `out` is the values array of S's CSC lower half, entry (r, c) of block t at
    row_offset[t] + r + c row_stride[t]. lefts, rights, tiles: each part's buffers.
    """
    for q in range(first, last):
        left, right, tile = lefts[q], rights[q], tiles[q]
        for i in range(row_parts[q], row_parts[q + 1]):
            if dense_n > 0:
                for r in range(9):
                    out[(9 * i + r) * dense_n:(9 * i + r) * dense_n + 9 * i] = 0.0
            for t in range(row_ptr[i], row_ptr[i + 1]):
                j = row_cols[t]
                _pair_sum(za, jc, order, pair_a, pair_b, pair_ptr[t], pair_ptr[t + 1], left,
                          right, tile)
                if i == j:
                    for r in range(9):
                        for c in range(9):
                            tile[r, c] = u[i, r, c] - tile[r, c]
                else:
                    for r in range(9):
                        for c in range(9):
                            tile[r, c] = -tile[r, c]
                if dense_n > 0:
                    off = 9 * i * dense_n + 9 * j
                    for r in range(9):
                        for c in range(9):
                            out[off + r * dense_n + c] = tile[r, c]
                else:
                    off, st = row_offset[t], row_stride[t]
                    for c in range(9):
                        for r in range(9):
                            out[off + c * st + r] = tile[r, c]


@kernel
def target_pairs(camera_ptr, camera_major, point_ptr, cam, pt, row_ptr, row_cols, diagonal):
    """(pair_ptr, pair_a, pair_b): the observation pairs (a, b) of one point with
    camera[a] = i, camera[b] = j <= i grouped by block (i, j), in the order of the row
    pattern (row_ptr, row_cols); with `diagonal`, only those of blocks (i, i), by camera."""
    num_cameras = len(camera_ptr) - 1
    targets = num_cameras if diagonal else len(row_cols)
    look = np.zeros(num_cameras, np.int64)
    ptr = np.zeros(targets + 1, np.int64)
    for sweep in range(2):
        if sweep == 1:
            for t in range(targets):
                ptr[t + 1] += ptr[t]
            fill = ptr[:-1].copy()
            pair_a = np.empty(ptr[-1], np.int32)
            pair_b = np.empty(ptr[-1], np.int32)
        for i in range(num_cameras):
            if not diagonal:
                for t in range(row_ptr[i], row_ptr[i + 1]):
                    look[row_cols[t]] = t
            for t in range(camera_ptr[i], camera_ptr[i + 1]):
                ka = camera_major[t]
                p = pt[ka]
                for kb in range(point_ptr[p], point_ptr[p + 1]):
                    j = cam[kb]
                    if j > i or (diagonal and j != i):
                        continue
                    target = i if diagonal else look[j]
                    if sweep == 0:
                        ptr[target + 1] += 1
                    else:
                        pair_a[fill[target]] = ka
                        pair_b[fill[target]] = kb
                        fill[target] += 1
    return ptr, pair_a, pair_b


@kernel
def row_pattern(camera_ptr, camera_major, point_ptr, cam, pt, num_cameras):
    """(row_ptr, row_cols, pairs per row): for each camera i the cameras j <= i that share
    a point with it (i itself first, the others in the order met; the caller sorts
    them), and how many observation pairs row i sums."""
    mark = np.full(num_cameras, -1, np.int64)
    counts = np.zeros(num_cameras, np.int64)
    work = np.zeros(num_cameras, np.int64)
    for i in range(num_cameras):
        mark[i] = i
        counts[i] = 1
        for t in range(camera_ptr[i], camera_ptr[i + 1]):
            p = pt[camera_major[t]]
            for kb in range(point_ptr[p], point_ptr[p + 1]):
                j = cam[kb]
                if j <= i:
                    work[i] += 1
                    if mark[j] != i:
                        mark[j] = i
                        counts[i] += 1
    row_ptr = np.zeros(num_cameras + 1, np.int64)
    for i in range(num_cameras):
        row_ptr[i + 1] = row_ptr[i] + counts[i]
    cols = np.empty(row_ptr[-1], np.int64)
    mark[:] = -1
    for i in range(num_cameras):
        n = row_ptr[i]
        mark[i] = i
        cols[n] = i
        n += 1
        for t in range(camera_ptr[i], camera_ptr[i + 1]):
            p = pt[camera_major[t]]
            for kb in range(point_ptr[p], point_ptr[p + 1]):
                j = cam[kb]
                if j <= i and mark[j] != i:
                    mark[j] = i
                    cols[n] = j
                    n += 1
    return row_ptr, cols, work


@kernel
def camera_terms(za, jc, order, x, y, point_ptr, cam, parts, partial, first, last):
    """partial[part] = sum over the part's points p and their observations k of
    Zt_k^T y_p = Jc_k^T (A_k^T y_p), per camera: with a camera vector x (length > 0)
    y_p = sum_{k' of p} A_k' (Jc_k' x[camera k']) (the Zc (Zp x) half of S x), else
    y_p = y[p] (Zc y)."""
    product = x.shape[0] > 0
    for q in range(first, last):
        acc = partial[q]
        acc[:, :] = 0.0
        for p in range(parts[q], parts[q + 1]):
            s, e = point_ptr[p], point_ptr[p + 1]
            if product:
                y0, y1, y2 = _point_sum(za, jc, order, x, cam, s, e)
            else:
                y0 = np.float64(y[3 * p])
                y1 = np.float64(y[3 * p + 1])
                y2 = np.float64(y[3 * p + 2])
            for k in range(s, e):
                c = cam[k]
                z = za[k]
                t0 = np.float64(z[0, 0]) * y0 + np.float64(z[1, 0]) * y1 + np.float64(z[2, 0]) * y2
                t1 = np.float64(z[0, 1]) * y0 + np.float64(z[1, 1]) * y1 + np.float64(z[2, 1]) * y2
                jo = jc[order[k]]
                for j in range(9):
                    acc[c, j] += np.float64(jo[0, j]) * t0 + np.float64(jo[1, j]) * t1


@helper
def _point_sum(za, jc, order, x, cam, s, e):
    """sum over point-major positions s..e-1 of Zt_k x[camera k] = A_k (Jc_k x_c), float64."""
    y0 = y1 = y2 = 0.0
    for k in range(s, e):
        b = 9 * cam[k]
        jo = jc[order[k]]
        t0 = t1 = 0.0
        for j in range(9):
            xj = np.float64(x[b + j])
            t0 += np.float64(jo[0, j]) * xj
            t1 += np.float64(jo[1, j]) * xj
        z = za[k]
        y0 += np.float64(z[0, 0]) * t0 + np.float64(z[0, 1]) * t1
        y1 += np.float64(z[1, 0]) * t0 + np.float64(z[1, 1]) * t1
        y2 += np.float64(z[2, 0]) * t0 + np.float64(z[2, 1]) * t1
    return y0, y1, y2


@kernel
def combine_parts(partial, u, x, out):
    """out[c] = u[c] x[c] - sum of partial[:, c] (S x), or with an empty u the sum alone
    (Zc y); the parts are added in order."""
    nparts = partial.shape[0]
    for c in range(partial.shape[1]):
        for i in range(9):
            v = 0.0
            for q in range(nparts):
                v += partial[q, c, i]
            if u.shape[0] > 0:
                w = 0.0
                for j in range(9):
                    w += u[c, i, j] * x[9 * c + j]
                v = w - v
            out[9 * c + i] = v


@kernel
def point_terms(za, jc, order, x, linv, sgp, point_ptr, cam, parts, out, first, last):
    """out[p] = sum over point p's observations of Zt_k x[camera k] (Zp x); with linv and
    sgp (length > 0) instead the back-substitution out[p] = -L_p^-T (Zp x + L_p^-1 g_p),
    that is d_p = V^-1 (-g_p - W^T x)."""
    back = linv.shape[0] > 0
    for p in range(parts[first], parts[last]):
        if back:
            y0 = np.float64(sgp[p, 0])
            y1 = np.float64(sgp[p, 1])
            y2 = np.float64(sgp[p, 2])
        else:
            y0 = y1 = y2 = 0.0
        z0, z1, z2 = _point_sum(za, jc, order, x, cam, point_ptr[p], point_ptr[p + 1])
        y0 += z0
        y1 += z1
        y2 += z2
        if back:
            lp = linv[p]
            out[p, 0] = -(lp[0, 0] * y0 + lp[1, 0] * y1 + lp[2, 0] * y2)
            out[p, 1] = -(lp[1, 1] * y1 + lp[2, 1] * y2)
            out[p, 2] = -(lp[2, 2] * y2)
        else:
            out[p, 0] = y0
            out[p, 1] = y1
            out[p, 2] = y2


@kernel
def schur_jacobi(za, jc, order, u, parts, pair_ptr, pair_a, pair_b, lefts, rights, blocks, work,
                 inverse, first, last):
    """The diagonal blocks of S (blocks, float64: u[c] minus the sum over camera c's
    diagonal pairs, `target_pairs` with diagonal, of Zt_a^T Zt_b) and their inverses
    (inverse, by Cholesky in `work`). Returns how many blocks are not positive definite
    (their inverses are then not finite)."""
    nbad = 0
    for q in range(first, last):
        left, right = lefts[q], rights[q]
        for c in range(parts[q], parts[q + 1]):
            m = blocks[c]
            _pair_sum(za, jc, order, pair_a, pair_b, pair_ptr[c], pair_ptr[c + 1], left, right,
                      m)
            w = work[c]
            for r in range(9):
                for k in range(9):
                    m[r, k] = u[c, r, k] - m[r, k]
                    w[r, k] = m[r, k]
            if not _cholesky_inverse(w, inverse[c]):
                nbad += 1
    return nbad


@helper
def _cholesky_inverse(m, out):
    """out = m^-1 for a symmetric positive definite 9x9 m (its lower triangle is read and
    overwritten by L^-1 with m = L L^T); False where m is not positive definite."""
    n = 9
    for j in range(n):
        d = m[j, j]
        for k in range(j):
            d -= m[j, k] * m[j, k]
        if not d > 0:
            out[:, :] = np.nan
            return False
        d = np.sqrt(d)
        m[j, j] = d
        for i in range(j + 1, n):
            v = m[i, j]
            for k in range(j):
                v -= m[i, k] * m[j, k]
            m[i, j] = v / d
    # L^-1 in place (lower triangle), column by column.
    for j in range(n):
        m[j, j] = 1.0 / m[j, j]
        for i in range(j + 1, n):
            v = 0.0
            for k in range(j, i):
                v -= m[i, k] * m[k, j]
            m[i, j] = v / m[i, i]
    # m^-1 = L^-T L^-1.
    for i in range(n):
        for j in range(i + 1):
            v = 0.0
            for k in range(i, n):
                v += m[k, i] * m[k, j]
            out[i, j] = v
            out[j, i] = v
    ok = True
    for i in range(n):
        for j in range(n):
            if not np.isfinite(out[i, j]):
                ok = False
    return ok


@kernel
def cholesky_solve(factor, b, x):
    """x = (L L^T)^-1 b for L the lower triangle of `factor` (n x n, float64), as LAPACK's
    potrs: forward substitution, then back substitution by rows of L (contiguous)."""
    n = b.shape[0]
    for i in range(n):
        total = b[i]
        for j in range(i):
            total -= factor[i, j] * x[j]
        x[i] = total / factor[i, i]
    for i in range(n - 1, -1, -1):
        value = x[i] / factor[i, i]
        x[i] = value
        for j in range(i):
            x[j] -= factor[i, j] * value


def warm_up(dtypes: tuple[type, ...] = (np.float64, np.float32),
            solvers: tuple[str, ...] | None = None) -> None:
    """Call the kernels of `solvers` (Schur `linear_solver` names; None: all) once on a
    tiny problem for each of `dtypes` (and, with both, the mixed pcg's float32 step of
    float64 blocks), so numba compiles them into its cache or loads them from it."""
    from ..linear.compiled_schur import SCHUR_SOLVERS, warm_up_problem

    warm_up_problem(dtypes, SCHUR_SOLVERS if solvers is None else tuple(solvers))
