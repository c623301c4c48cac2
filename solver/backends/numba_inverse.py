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
where forming the columns of A^-1 by solves costs a factor solve per column.
`solver.covariance` uses it for the blocks of S^-1 that the covariance reads; the
solve-based computation there is the reference the tests compare it with.

`point_inner_blocks` sums, for each point, Zt_a X Zt_b^T over the pairs of its
observations (X the block of S^-1 of their cameras, Zt_k = A_k Jc_k from the compiled Schur
step's factors), as `solver.covariance._point_blocks` does with numpy (the reference):
each unordered pair once, its transpose added for a != b.
"""

from __future__ import annotations

import numpy as np

from .compiled import kernel


@kernel
def selected_inverse(indptr, indices, ld, z, acc):
    """z[p] = Z[indices[p], j] for every stored entry p of column j of `ld` (CHOLMOD's LD
    form: D on the diagonal, L below it), `acc` a work array as long as `ld`. Returns -1,
    or the first column whose pattern is not closed (an entry Z_ik missing: the caller
    falls back to solves)."""
    n = len(indptr) - 1
    for j in range(n - 1, -1, -1):
        d = indptr[j]
        s, e = d + 1, indptr[j + 1]
        for a in range(s, e):
            acc[a] = 0.0
        for b in range(s, e):
            rb = indices[b]
            lb = ld[b]
            acc[b] += lb * z[indptr[rb]]
            q, qe = indptr[rb] + 1, indptr[rb + 1]
            for a in range(b + 1, e):
                ra = indices[a]
                while q < qe and indices[q] < ra:
                    q += 1
                if q == qe or indices[q] != ra:
                    return j
                zab = z[q]
                acc[a] += lb * zab
                acc[b] += ld[a] * zab
        diagonal = 1.0 / ld[d]
        for a in range(s, e):
            z[a] = -acc[a]
            diagonal -= ld[a] * z[a]
        z[d] = diagonal
    return -1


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
    selected_inverse(indptr, indices, ld, np.empty(3), np.empty(3))
    two = np.array([0, 1], dtype=np.int64)
    point_inner_blocks(np.zeros((2, 3, 2)), np.zeros((2, 2, 9)), two, two,
                       np.array([0, 2], dtype=np.int64), np.array([0, 2, 3], dtype=np.int64),
                       np.array([0, 1, 2], dtype=np.int64), np.zeros((3, 9, 9)), 2,
                       np.empty((2, 3, 9)), np.empty((1, 3, 3)), 0, 1)
