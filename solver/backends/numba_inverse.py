"""The covariance's compiled parts: selected inversion, the entries of A^-1 on the pattern
of A's sparse Cholesky factor from the factor alone (Takahashi, Fagan & Chen, 1973;
Erisman & Tinney, 1975), and the point blocks of H^-1 from S^-1's blocks.

With P A P^T = L D L^T (L unit lower triangular, CSC, each column's row indices sorted and
its diagonal first) and Z = (P A P^T)^-1, for each column j from the last to the first
and every i > j in the pattern of L's column j:

    Z_ij = -sum over k in pattern(j), k > j, of L_kj Z_ik
    Z_jj = 1 / D_j - sum over k in pattern(j), k > j, of L_kj Z_kj

Every Z_ik needed lies on the pattern of L again (the rows of a column of a Cholesky
factor form a clique in the filled graph), so the whole computation stays on that
pattern: about sum over j of |pattern(j)| x |pattern of the columns it names| operations,
where forming the columns of A^-1 by solves costs a factor solve per column. A run J of
consecutive columns whose patterns below the diagonal are one set P (a supernode: the 9
columns of a camera block at least) goes at once: Y = -Z_PP L_PJ, Z_PJ from
Z_PJ L_JJ = Y, then Z_JJ by the recurrence inside J, so each entry of Z_PP is looked up
once for the run instead of once per column.
`solver.covariance` uses it for the blocks of S^-1 that the covariance reads; the
solve-based computation there is the reference the tests compare it with.

`point_inner_blocks` sums, for each point, Zt_a X Zt_b^T over the pairs of its
observations (X the block of S^-1 of their cameras, Zt_k = A_k Jc_k from the compiled Schur
step's factors), as `solver.covariance._point_blocks` does with numpy (the reference):
each unordered pair once, its transpose added for a != b.
"""

from __future__ import annotations

import numpy as np

from .compiled import helper, kernel


@kernel
def selected_inverse(indptr, indices, ld, z, max_width):
    """z[p] = Z[indices[p], j] for every stored entry p of column j of `ld` (CHOLMOD's LD
    form: D on the diagonal, L below it), by supernodes of at most `max_width` columns (1:
    column by column). Returns -1, or a column whose pattern is not closed (an entry Z_ik
    missing: the caller falls back to solves)."""
    starts = supernodes(indptr, indices, max_width)
    ns = len(starts) - 1
    size, width = 1, 1
    for s in range(ns):
        w = starts[s + 1] - starts[s]
        m = indptr[starts[s + 1]] - indptr[starts[s + 1] - 1] - 1
        size, width = max(size, m * w), max(width, w)
    lp, y, x = np.empty(size), np.empty(size), np.empty(size)
    t, zj = np.empty(width * width), np.empty(width * width)
    for s in range(ns - 1, -1, -1):
        j0, j1 = starts[s], starts[s + 1]
        w = j1 - j0
        pb = indptr[j1 - 1] + 1
        m = indptr[j1] - pb
        # L_PJ, row-major m x w: column c's rows below the supernode start at j1 - c.
        for ci in range(w):
            off = indptr[j0 + ci] + (j1 - j0 - ci)
            for a in range(m):
                lp[a * w + ci] = ld[off + a]
        # Y = -Z_PP L_PJ, from the lower half of Z_PP (already on the columns of P).
        for a in range(m * w):
            y[a] = 0.0
        for q in range(m):
            r = indices[pb + q]
            pos, pe = indptr[r], indptr[r + 1]
            zd = z[pos]
            for ci in range(w):
                y[q * w + ci] -= zd * lp[q * w + ci]
            pos += 1
            for a in range(q + 1, m):
                ra = indices[pb + a]
                while pos < pe and indices[pos] < ra:
                    pos += 1
                if pos == pe or indices[pos] != ra:
                    return j1 - 1
                zz = z[pos]
                for ci in range(w):
                    y[a * w + ci] -= zz * lp[q * w + ci]
                    y[q * w + ci] -= zz * lp[a * w + ci]
        # Z_PJ = X with X L_JJ = Y (L_JJ unit lower triangular).
        for ci in range(w - 1, -1, -1):
            base = indptr[j0 + ci] - ci
            for a in range(m):
                acc = y[a * w + ci]
                for k in range(ci + 1, w):
                    acc -= x[a * w + k] * ld[base + k]
                x[a * w + ci] = acc
        # T = Z_PJ^T L_PJ, then Z_JJ column by column from the last.
        for a in range(w * w):
            t[a] = 0.0
        for a in range(m):
            for i in range(w):
                xi = x[a * w + i]
                for c in range(w):
                    t[i * w + c] += xi * lp[a * w + c]
        for ci in range(w - 1, -1, -1):
            base = indptr[j0 + ci] - ci
            for i in range(ci + 1, w):
                acc = -t[i * w + ci]
                for k in range(ci + 1, w):
                    acc -= ld[base + k] * zj[i * w + k]
                zj[i * w + ci] = acc
                zj[ci * w + i] = acc
            diagonal = 1.0 / ld[base + ci] - t[ci * w + ci]
            for k in range(ci + 1, w):
                diagonal -= ld[base + k] * zj[k * w + ci]
            zj[ci * w + ci] = diagonal
        for ci in range(w):
            base = indptr[j0 + ci] - ci
            for k in range(ci, w):
                z[base + k] = zj[k * w + ci]
            off = base + (j1 - j0)
            for a in range(m):
                z[off + a] = x[a * w + ci]
    return -1


@helper
def supernodes(indptr, indices, max_width):
    """Starts of runs of at most `max_width` consecutive columns whose patterns below the
    diagonal are the next column's with the diagonal (one pattern P below each run), and n
    at the end."""
    n = len(indptr) - 1
    starts = np.empty(n + 1, dtype=np.int64)
    count, j = 0, 0
    while j < n:
        starts[count] = j
        count += 1
        e = j + 1
        while e < n and e - j < max_width:
            c = e - 1
            size = indptr[c + 1] - indptr[c]
            if size < 2 or indices[indptr[c] + 1] != e or indptr[e + 1] - indptr[e] != size - 1:
                break
            same = True
            for k in range(size - 2):
                if indices[indptr[c] + 2 + k] != indices[indptr[e] + 1 + k]:
                    same = False
                    break
            if not same:
                break
            e += 1
        j = e
    starts[count] = n
    return starts[:count + 1]


@kernel
def point_inner_blocks(za, jc, order, camera, point_ptr, keys, key_block, stored, num_cameras,
                       work, inner, first, last):
    """inner[p - first] = sum over observation pairs (a, b) of point p of
    Zt_a X[c_a, c_b] Zt_b^T (3x3), for p in first..last-1, with Zt_k = A_k Jc_k formed in
    `work` (at least the longest track x 3 x 9): za nobs x 3 x 2 point-major, jc the
    Jacobian's camera blocks (row order[k] for observation k), camera[k] its camera,
    X[i, j] (i >= j) = stored[key_block[t]] where keys[t] = i * num_cameras + j (sorted),
    X[j, i] = X[i, j]^T. Returns -1, or the first point one of whose camera pairs `keys`
    lacks."""
    t = np.empty((3, 9))
    for p in range(first, last):
        s, e = point_ptr[p], point_ptr[p + 1]
        for a in range(s, e):
            aa, ja, z = za[a], jc[order[a]], work[a - s]
            for r in range(3):
                for c in range(9):
                    z[r, c] = aa[r, 0] * ja[0, c] + aa[r, 1] * ja[1, c]
        out = inner[p - first]
        for r in range(3):
            for c in range(3):
                out[r, c] = 0.0
        for a in range(s, e):
            zta = work[a - s]
            for b in range(a, e):
                ca, cb = camera[a], camera[b]
                hi, lo = (ca, cb) if ca >= cb else (cb, ca)
                key = hi * num_cameras + lo
                at = np.searchsorted(keys, key)
                if at == len(keys) or keys[at] != key:
                    return p
                x = stored[key_block[at]]
                # t = Zt_a X[c_a, c_b] (3 x 9); X[c_a, c_b] = x, or x^T where c_a < c_b.
                for r in range(3):
                    for c in range(9):
                        acc = 0.0
                        if ca >= cb:
                            for k in range(9):
                                acc += zta[r, k] * x[k, c]
                        else:
                            for k in range(9):
                                acc += zta[r, k] * x[c, k]
                        t[r, c] = acc
                ztb = work[b - s]
                for r in range(3):
                    for c in range(3):
                        acc = 0.0
                        for k in range(9):
                            acc += t[r, k] * ztb[c, k]
                        out[r, c] += acc
                        if b != a:
                            out[c, r] += acc
    return -1


def warm_up() -> None:
    """The kernels once, in the types the covariance calls them with."""
    indptr = np.array([0, 2, 3], dtype=np.int64)
    indices = np.array([0, 1, 1], dtype=np.int64)
    ld = np.array([4.0, 0.5, 2.0])
    selected_inverse(indptr, indices, ld, np.empty(3), 2)
    two = np.array([0, 1], dtype=np.int64)
    point_inner_blocks(np.zeros((2, 3, 2)), np.zeros((2, 2, 9)), two, two,
                       np.array([0, 2], dtype=np.int64), np.array([0, 2, 3], dtype=np.int64),
                       np.array([0, 1, 2], dtype=np.int64), np.zeros((3, 9, 9)), 2,
                       np.empty((2, 3, 9)), np.empty((1, 3, 3)), 0, 1)
