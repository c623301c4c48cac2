"""Compiled selected inversion: the entries of A^-1 on the pattern of A's sparse Cholesky
factor, from the factor alone (Takahashi, Fagan & Chen, 1973; Erisman & Tinney, 1975).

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


def warm_up() -> None:
    """The kernel once, in the types the covariance calls it with."""
    indptr = np.array([0, 2, 3], dtype=np.int64)
    indices = np.array([0, 1, 1], dtype=np.int64)
    ld = np.array([4.0, 0.5, 2.0])
    selected_inverse(indptr, indices, ld, np.empty(3), np.empty(3))
