"""Preconditioners of the CG step solvers, as classes of their own (Ceres' preconditioner.h).

Each has Ceres' two operations: `update(...) -> bool` rebuilds M for one LM step (False:
M cannot be built, e.g. a block is not positive definite) and `apply(r[, z])` computes
z = M r. The host ones return z; the device one writes into the named buffer.

- `JacobiPreconditioner`: the inverse of the k x k diagonal blocks of a matrix (k = 1: the
  diagonal); given the blocks.
- `SchurJacobiPreconditioner`: the inverse of the 9x9 camera blocks of the reduced camera
  system S (Ceres' SCHUR_JACOBI), read from the implicit-Schur operator: the numpy operator
  hands the blocks, the compiled one their inverses (`compiled_schur`).
- `DeviceSchurJacobiPreconditioner`: the same on an OpenCL device, M kept in the step's
  buffers (the fused CG update applies it too).

Cluster-Jacobi and visibility-based preconditioners (Ceres' CLUSTER_JACOBI,
CLUSTER_TRIDIAGONAL) fit the same interface: their `update` reads the operator's camera
blocks by cluster.
"""

from __future__ import annotations

from typing import Any, Protocol

import numpy as np

from ..jacobian import CAMERA_SIZE


class Preconditioner(Protocol):
    """M ~ S^-1 for CG, rebuilt once per LM step."""

    def update(self, source: Any) -> bool:
        """Rebuild M for this step; False when it cannot be built."""

    def apply(self, r: Any, out: Any = None) -> Any:
        """z = M r."""


def block_jacobi_inverse(blocks: np.ndarray, size: int = CAMERA_SIZE) -> np.ndarray | None:
    """Inverses of the size x size blocks (n x size^2 rows, or n x size x size), or None
    when one is not positive definite."""
    b = blocks.reshape(-1, size, size)
    try:
        chol = np.linalg.cholesky(b)
    except np.linalg.LinAlgError:
        return None
    eye = np.broadcast_to(np.eye(size, dtype=b.dtype), b.shape)
    chol_inv = np.linalg.solve(chol, eye)
    inverse = np.matmul(chol_inv.transpose(0, 2, 1), chol_inv)
    return inverse if np.all(np.isfinite(inverse)) else None


class JacobiPreconditioner:
    """M = inverse of the block diagonal (blocks of `block_size`), stored in `dtype`
    (the blocks' by default)."""

    def __init__(self, block_size: int = 1, dtype: np.dtype | None = None) -> None:
        self.block_size = block_size
        self._dtype = None if dtype is None else np.dtype(dtype)
        self.inverse: np.ndarray | None = None

    @property
    def dtype(self) -> np.dtype:
        return self.inverse.dtype

    def set_inverse(self, inverse: np.ndarray | None) -> bool:
        """Take M's blocks as computed elsewhere (None: not positive definite)."""
        if inverse is not None and self._dtype is not None:
            inverse = inverse.astype(self._dtype, copy=False)
        self.inverse = inverse
        return inverse is not None

    def update(self, blocks: np.ndarray) -> bool:
        """M from the diagonal blocks (n x block_size^2, or n x block_size x block_size)."""
        return self.set_inverse(block_jacobi_inverse(blocks, self.block_size))

    def apply(self, r: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        k = self.block_size
        z = np.matmul(self.inverse, r.reshape(-1, k, 1)).ravel()
        if out is None:
            return z
        out[:] = z
        return out


class SchurJacobiPreconditioner(JacobiPreconditioner):
    """M = inverse of the 9x9 diagonal blocks of S, from the implicit-Schur operator."""

    def __init__(self, dtype: np.dtype | None = None) -> None:
        super().__init__(CAMERA_SIZE, dtype)

    def update(self, operator: Any) -> bool:
        """M for the operator's step: the inverses it computes itself (`preconditioner()`,
        the compiled kernels) or those of its `diagonal_blocks()`."""
        own = getattr(operator, "preconditioner", None)
        if own is not None:
            return self.set_inverse(own())
        return super().update(operator.diagonal_blocks())


class DeviceSchurJacobiPreconditioner:
    """SCHUR_JACOBI on an OpenCL device: M in the step's buffer "m"."""

    def __init__(self) -> None:
        self.step: Any = None

    def update(self, step: Any) -> bool:
        """Invert the Schur diagonal blocks of a `DeviceSchurStep` on the device."""
        self.step = step
        return bool(step.invert_preconditioner())

    def apply(self, r: str, out: str = "z") -> str:
        """Device buffer `out` <- M buffer `r`."""
        self.step.precondition(r, out)
        return out
