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
- `AugmentedBlockJacobiPreconditioner`, `AugmentedSchurPreconditioner`: the H~^-1 of the
  block-diagonal preconditioner diag(I, H~) of MINRES on the augmented system
  (`linear.minres`), H~ an SPD approximation of H = J^T J + D^2: its camera and point
  blocks, or its block LDL^T with the reduced camera system replaced by its 9x9 diagonal
  blocks. They act on the n-vector part; the identity block is MINRES'.

Cluster-Jacobi and visibility-based preconditioners (Ceres' CLUSTER_JACOBI,
CLUSTER_TRIDIAGONAL) fit the same interface: their `update` reads the operator's camera
blocks by cluster.
"""

from __future__ import annotations

from typing import Any, Protocol

import numpy as np

from ..jacobian import CAMERA_SIZE, POINT_SIZE, BAJacobian, Jacobian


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


# Observations per chunk when summing the Schur-Jacobi blocks (a few 9x9 temporaries each).
SCHUR_BLOCK_CHUNK = 1 << 14


def _apply_blocks(inverse: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Each k x k block of `inverse` times its k entries of v."""
    k = inverse.shape[1]
    return np.einsum("bij,bj->bi", inverse, v.reshape(-1, k)).ravel()


class AugmentedBlockJacobiPreconditioner:
    """H~^-1 with H~ the 9x9 camera and 3x3 point blocks of J^T J + D^2 (a BAJacobian),
    or its diagonal (any other Jacobian); blocks summed and inverted in float64, stored
    in `dtype`."""

    def __init__(self, dtype: np.dtype = np.float64) -> None:
        self.dtype = np.dtype(dtype)
        self.cameras: np.ndarray | None = None
        self.points: np.ndarray | None = None
        self.diagonal: np.ndarray | None = None
        self.num_camera_params = 0

    def update(self, jacobian: Jacobian, d: np.ndarray) -> bool:
        """H~ for this step's J and LM diagonal d; False if a block is not positive."""
        from .lsmr import _camera_blocks_sq, _point_blocks_sq

        d_sq = np.square(np.asarray(d, dtype=np.float64))
        if isinstance(jacobian, BAJacobian):
            c = self.num_camera_params = jacobian.num_camera_params
            cameras = _camera_blocks_sq(jacobian)
            cameras[:, range(CAMERA_SIZE), range(CAMERA_SIZE)] += d_sq[:c].reshape(-1, 9)
            points = _point_blocks_sq(jacobian)
            points[:, range(POINT_SIZE), range(POINT_SIZE)] += d_sq[c:].reshape(-1, 3)
            cams = block_jacobi_inverse(cameras, CAMERA_SIZE)
            pts = block_jacobi_inverse(points, POINT_SIZE)
            if cams is None or pts is None:
                return False
            self.cameras, self.points = cams.astype(self.dtype), pts.astype(self.dtype)
            return True
        diagonal = np.asarray(jacobian.column_norms_sq(), dtype=np.float64) + d_sq
        if not np.all(diagonal > 0):
            return False
        self.diagonal = (1.0 / diagonal).astype(self.dtype)
        return True

    def apply(self, g: np.ndarray) -> np.ndarray:
        """H~^-1 g."""
        if self.diagonal is not None:
            return self.diagonal * g
        c = self.num_camera_params
        return np.concatenate([_apply_blocks(self.cameras, g[:c]),
                               _apply_blocks(self.points, g[c:])])


class AugmentedSchurPreconditioner:
    """H~^-1 with H~ = [[I, W V^-1], [0, I]] diag(S~, V) [[I, 0], [V^-1 W^T, I]], the
    block LDL^T of H = [[U, W], [W^T, V]] (D^2 included) with S = U - W V^-1 W^T replaced
    by S~, its 9x9 diagonal blocks (Ceres' SCHUR_JACOBI). H~ is SPD when S~ and V are.

    S~_i = U_i - sum over the camera's observations k of Q_k V_p^-1 Q_k^T, Q_k = C_k^T P_k
    (each camera sees a point once in BAL files; a camera seeing a point twice loses the
    cross terms of its block, which only changes the approximation). Applying it costs the
    point-block solves and one product by W = J_c^T J_p and one by W^T, through the
    camera and point CSR matrices of `split` (`minres.SplitJacobian`).
    """

    def __init__(self, dtype: np.dtype = np.float64) -> None:
        self.dtype = np.dtype(dtype)
        self.split: Any = None
        self.cameras: np.ndarray | None = None
        self.points: np.ndarray | None = None
        self.num_camera_params = 0

    def update(self, jacobian: BAJacobian, split: Any, d: np.ndarray) -> bool:
        """H~ for this step; False if V or S~ has a block that is not positive definite."""
        from .lsmr import _camera_blocks_sq, _point_blocks_sq

        d_sq = np.square(np.asarray(d, dtype=np.float64))
        c = self.num_camera_params = jacobian.num_camera_params
        points = _point_blocks_sq(jacobian)
        points[:, range(POINT_SIZE), range(POINT_SIZE)] += d_sq[c:].reshape(-1, 3)
        v_inverse = block_jacobi_inverse(points, POINT_SIZE)
        if v_inverse is None:
            return False
        schur = _camera_blocks_sq(jacobian).reshape(-1, CAMERA_SIZE * CAMERA_SIZE)
        schur[:, ::CAMERA_SIZE + 1] += d_sq[:c].reshape(-1, 9)
        flat = np.arange(CAMERA_SIZE * CAMERA_SIZE)
        for s in range(0, len(jacobian.camera_index), SCHUR_BLOCK_CHUNK):
            e = s + SCHUR_BLOCK_CHUNK
            q = np.einsum("kai,kaj->kij", jacobian.camera_blocks[s:e],
                          jacobian.point_blocks[s:e], dtype=np.float64)
            t = np.matmul(q, v_inverse[jacobian.point_index[s:e]])
            per_obs = np.matmul(t, q.transpose(0, 2, 1)).reshape(len(q), -1)
            idx = jacobian.camera_index[s:e, None] * flat.size + flat
            schur -= np.bincount(idx.ravel(), weights=per_obs.ravel(),
                                 minlength=schur.size).reshape(schur.shape)
        s_inverse = block_jacobi_inverse(schur, CAMERA_SIZE)
        if s_inverse is None:
            return False
        self.split = split
        self.cameras, self.points = s_inverse.astype(self.dtype), v_inverse.astype(self.dtype)
        return True

    def apply(self, g: np.ndarray) -> np.ndarray:
        """H~^-1 g: t = V^-1 g_p, x_c = S~^-1 (g_c - W t), x_p = t - V^-1 W^T x_c."""
        c = self.num_camera_params
        camera, point = self.split.camera, self.split.point
        t = _apply_blocks(self.points, g[c:])
        x_c = _apply_blocks(self.cameras, g[:c] - camera.T @ (point @ t))
        x_p = t - _apply_blocks(self.points, point.T @ (camera @ x_c))
        return np.concatenate([x_c, x_p])
