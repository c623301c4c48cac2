"""Products of stacks of tiny blocks (2x3, 3x3, 2x9 per observation) without `np.matmul`.

numpy's stacked matmul pays a call per block (a BLAS call for float32/float64): at
3.6·10⁶ observations each product of the point elimination took ~0.5 s on one thread, and
run from two threads at once it got 3-4x slower in total, so the threaded elimination
was slower than the serial one. Written instead as a few whole-column multiply-adds
(the contraction index looped in Python, 2 or 3 terms), they are several times faster
and keep their speed when two threads run them.
"""

from __future__ import annotations

import numpy as np

# Positions of the lower triangle of a row-major 3x3 block (00, 10, 11, 20, 21, 22): what
# a symmetric block's Cholesky factor reads, and the non-zeros of L^-1.
LOWER = (0, 3, 4, 6, 7, 8)
_LOWER_PAIRS = ((0, 0), (1, 0), (1, 1), (2, 0), (2, 1), (2, 2))


def lower_grams(jp: np.ndarray, out: np.ndarray) -> np.ndarray:
    """The lower triangles of Jp_k^T Jp_k (n x 2 x 3 blocks) as n x 6 (`LOWER` order)."""
    for column, (i, j) in enumerate(_LOWER_PAIRS):
        o = out[:, column]
        np.multiply(jp[:, 0, i], jp[:, 0, j], out=o)
        o += jp[:, 1, i] * jp[:, 1, j]
    return out


def transposed_times_vector(a: np.ndarray, r: np.ndarray, out: np.ndarray) -> np.ndarray:
    """A_k^T r_k for n x 2 x m blocks A and n x 2 vectors r (n x m)."""
    np.multiply(a[:, 0, :], r[:, 0, None], out=out)
    out += a[:, 1, :] * r[:, 1, None]
    return out


def lower_times_transposed(lower: np.ndarray, jp: np.ndarray, out: np.ndarray
                           ) -> np.ndarray:
    """L_k Jp_k^T for lower-triangular 3x3 L (n x 9, row-major) and n x 2 x 3 Jp (n x 3 x 2)."""
    for i in range(3):
        for a in range(2):
            o = out[:, i, a]
            np.multiply(lower[:, 3 * i], jp[:, a, 0], out=o)
            for j in range(1, i + 1):
                o += lower[:, 3 * i + j] * jp[:, a, j]
    return out


def times_vector(a: np.ndarray, x: np.ndarray, out: np.ndarray) -> np.ndarray:
    """A_k x_k for n x 2 x m blocks A and n x m vectors x (n x 2)."""
    for row in range(2):
        o = out[:, row]
        np.multiply(a[:, row, 0], x[:, 0], out=o)
        for j in range(1, a.shape[2]):
            o += a[:, row, j] * x[:, j]
    return out


def outer_sum(a: np.ndarray, b: np.ndarray, out: np.ndarray, scratch: np.ndarray
              ) -> np.ndarray:
    """A_k B_k for n x m x 2 blocks A and n x 2 x p blocks B (n x m x p): the two outer
    products of A's columns with B's rows. `scratch` is an n x m x p buffer."""
    np.multiply(a[:, :, 0, None], b[:, None, 0, :], out=out)
    np.multiply(a[:, :, 1, None], b[:, None, 1, :], out=scratch)
    out += scratch
    return out
