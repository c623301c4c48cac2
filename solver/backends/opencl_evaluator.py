"""`OpenCLEvaluator`: the BA evaluator with the camera model on an OpenCL device.

Same interface and results as `BundleAdjustmentEvaluator` (whitening by 1/sigma, the
robust loss with Ceres' Corrector), but `linearize` runs the camera kernels and returns a
`DeviceJacobian`: the blocks are written on the device, whitened there, corrected there
and never copied to the host. What crosses per linearization is x up, the residual
(2 nobs) down and, with a robust loss, one coefficient per observation and the corrected
residual up: rho and the Corrector's coefficients are computed on the host from
s = |r_k|^2 by the same `solver.loss` code as the host path (one definition of each loss),
then applied to the blocks by a kernel. The returned residual (read-only) is attached to
the Jacobian with its device copy, so J^T r and the Schur step do not upload it again.
`cost` and `statistics` evaluate the residuals on the device (into
another buffer, so the linearization's stays valid).

As in the host evaluator, the returned residual and Jacobian alias buffers that the next
`linearize` overwrites.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from ..evaluator import BundleAdjustmentEvaluator
from ..loss import corrector
from ..options import SolverOptions
from .camera_kernels import DeviceCamera
from .device_jacobian import DeviceJacobian
from .opencl import get_context

if TYPE_CHECKING:
    from ..bal import BALProblem


class OpenCLEvaluator(BundleAdjustmentEvaluator):
    """Cost and linearization of a BAL problem by OpenCL kernels on `options.device`."""

    def __init__(self, problem: BALProblem, options: SolverOptions | None = None,
                 block_dtype: np.dtype | None = None) -> None:
        """`block_dtype`: the Jacobian blocks' type (`DeviceJacobian`), the evaluator's by
        default."""
        super().__init__(problem, options)
        # The host block buffers of the parent are never used here.
        del self._camera_blocks, self._point_blocks
        self.context = get_context(self.options.device)
        self.device = DeviceCamera(
            self.context, self.camera_index, self.point_index, self.observations, self.dtype,
            num_cameras=self.num_cameras, num_points=self.num_points, weights=self.inv_sigma,
            block_dtype=block_dtype)

    def _raw_residuals(self, x: np.ndarray, out: np.ndarray,
                       workspace: object | None = None) -> np.ndarray:
        """The unweighted residuals (nobs x 2) by the device kernel (`out` and `workspace`,
        the host path's buffers, are not used)."""
        cameras, points = self.split(np.asarray(x, dtype=self.dtype))
        return self.device.residuals(cameras, points)

    def linearize(self, x: np.ndarray) -> tuple[float, np.ndarray, DeviceJacobian]:
        """(cost, corrected residual (2 nobs,) on the host, corrected DeviceJacobian) at x."""
        cameras, points = self.split(np.asarray(x, dtype=self.dtype))
        r = self.device.linearize(cameras, points)
        s = self._squared_norms(r)
        cost = self._cost_from(s)
        jacobian = self.device.jacobian
        if not self.loss.is_trivial:
            _, rho1, rho2 = self.loss.evaluate(s)
            factor, scaling, alpha_sq = corrector(s, rho1, rho2)
            jacobian.correct(self.device.residual, factor,
                             alpha_sq if np.any(alpha_sq != 0) else None)
            r *= scaling.astype(self.dtype, copy=False)[:, None]
            # The device copy becomes the corrected residual (the blocks are corrected).
            self.device.layout.write(self.device.residual, r, self.dtype, r.size, "r")
        r = r.reshape(-1)
        jacobian.attach_residual(r, self.device.residual)
        return cost, r, jacobian
