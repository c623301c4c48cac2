"""Compiled (numba) kernel of the shared-intrinsics Schur step (`solver.linear.model_pairs`,
whose `ModelPairs.reduced` with compiled=False is the numpy reference): S's values from
sums of X[a]^T X[b] over observation pairs, one w x w block per pair of images.

An image's camera side is its pose and its camera's intrinsics, padded to a common width
w (at most 6 + 8); a pair of observations of one point takes Zt_a^T Zt_b from the block of
its two images, an observation alone adds Jc^T Jc to its image's diagonal block. As in
`numba_schur`, Zt = B~^T Jc (3 x w) is never formed: Zt_a^T Zt_b = Jc_a^T (B~_a B~_b^T) Jc_b
has a 2 x 2 core, 2 multiply-adds per entry and pair instead of 3. Pairs
come sorted by block ("target") with `target_ptr` (targets + 1) delimiting each target's
run. The caller runs parts (ranges of targets) on threads (`solver.parallel.run_parts`),
each into its own values array, and the kernel releases the GIL.
"""

from __future__ import annotations

import numpy as np

from .compiled import kernel


@kernel
def reduced_values(own, own_ptr, jc, rows, left, right, target_ptr, dest, weight, values,
                   first, last):
    """S's values for targets first..last-1: each target's block
    sum Jc_k^T Jc_k - sum Jc_a^T (B~_a B~_b^T) Jc_b (over its own observations and its
    pairs; Zt_a^T Zt_b with Zt = B~^T Jc, through a 2 x 2 core) added into `values` at
    `dest`, `weight` times (0: an entry S's lower triangle does not hold). jc: nobs x 2 x w,
    rows (B~): nobs x 2 x 3. A part writes a `values` of its own: targets of different
    parts share S's entries."""
    w = jc.shape[2]
    acc = np.empty((w, w))
    core_b = np.empty((2, w))
    for t in range(first, last):
        acc[:, :] = 0.0
        for p in range(own_ptr[t], own_ptr[t + 1]):
            k = own[p]
            for i in range(2):
                for r in range(w):
                    x = jc[k, i, r]
                    if x != 0.0:
                        for c in range(w):
                            acc[r, c] += x * jc[k, i, c]
        for p in range(target_ptr[t], target_ptr[t + 1]):
            a, b = left[p], right[p]
            for i in range(2):
                m0 = -(rows[a, i, 0] * rows[b, 0, 0] + rows[a, i, 1] * rows[b, 0, 1]
                       + rows[a, i, 2] * rows[b, 0, 2])
                m1 = -(rows[a, i, 0] * rows[b, 1, 0] + rows[a, i, 1] * rows[b, 1, 1]
                       + rows[a, i, 2] * rows[b, 1, 2])
                for c in range(w):
                    core_b[i, c] = m0 * jc[b, 0, c] + m1 * jc[b, 1, c]
            for i in range(2):
                for r in range(w):
                    x = jc[a, i, r]
                    if x != 0.0:
                        for c in range(w):
                            acc[r, c] += x * core_b[i, c]
        base = t * w * w
        for r in range(w):
            for c in range(w):
                k = weight[base + r * w + c]
                if k != 0:
                    values[dest[base + r * w + c]] += k * acc[r, c]


def warm_up() -> None:
    """Call the kernels once on tiny arrays of the types the step passes, so numba compiles
    them into its cache (or loads them), and the ahead-of-time build records their
    signatures."""
    index = np.zeros(2, dtype=np.int64)
    ptr = np.array([0, 2], dtype=np.int64)
    for dest_type in (np.int32, np.int64):
        reduced_values(index, ptr, np.ones((1, 2, 2)), np.ones((1, 2, 3)), index, index, ptr,
                       np.zeros(4, dtype=dest_type), np.ones(4, dtype=np.int8), np.zeros(1),
                       0, 1)
