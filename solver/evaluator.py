"""`BundleAdjustmentEvaluator`: the BA problem as the LM driver sees it (`Evaluator`).

Residuals are whitened by the observation standard deviation (one value from
`SolverOptions.observation_sigma_px`, or `problem.observation_sigma` per observation when
given), so each observation's s = |r_k / sigma_k|^2 is a chi^2; or, where the problem has
a 2x2 covariance Sigma_k per observation (`problem.observation_covariance`), by
W_k = L_k^-1 with Sigma_k = L_k L_k^T (`solver.bal.whitening`), so that
s = |W_k r_k|^2 = r_k^T Sigma_k^-1 r_k. The Jacobian rows are whitened alike. The robust
loss acts on s and the corrected residual and Jacobian follow Ceres' `Corrector` (see
`solver.loss`). The 2x2 whitening runs on the CPU only (numpy or compiled kernels).

Buffers are allocated once and reused: `cost` and `linearize` each fill their own.
The residual and `BAJacobian` returned by `linearize` alias the linearization buffers, so
they stay valid until the next `linearize` call (the LM driver linearizes only at
accepted iterates and evaluates trial points with `cost`, which does not touch them).

On the CPU, where `solver.backends.compiled.use_compiled(options.cpu_kernels)` holds,
`cost` and `linearize` run the fused numba kernels (`solver.backends.numba_camera`:
projection, Jacobian, whitening and correction in one pass) and the returned Jacobian's
products run compiled too (`solver.backends.numba_jacobian`); the numpy code below is the
reference they are tested against.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np

from .backends.compiled import use_compiled
from .bal import whitening, whitening_is_valid
from .camera import CameraWorkspace, check_indices, residuals, residuals_and_jacobian
from .errors import SolverError
from .jacobian import CAMERA_SIZE, POINT_SIZE, BAJacobian, ObservationGrouping
from .loss import correct, make_loss
from .options import SolverOptions
from .parallel import resolve_threads
from .precision import working_dtype

STATISTICS_CHUNK = 2048  # rows of the one-off numpy buffers of `statistics`

if TYPE_CHECKING:
    from .bal import BALProblem


class BundleAdjustmentEvaluator:
    """Cost, linearization and statistics of a BAL problem at a parameter vector x.

    x is all cameras (9 each) then all points (3 each), in `dtype` (options.precision).
    """

    def __init__(self, problem: BALProblem, options: SolverOptions | None = None) -> None:
        options = options or SolverOptions()
        self.problem = problem
        self.options = options
        self.dtype = working_dtype(options.precision)
        self.loss = make_loss(options.loss)
        self.num_cameras = int(problem.num_cameras)
        self.num_points = int(problem.num_points)
        self.num_observations = int(problem.num_observations)
        self.num_camera_parameters = CAMERA_SIZE * self.num_cameras
        self.num_parameters = self.num_camera_parameters + POINT_SIZE * self.num_points
        self.camera_index = np.ascontiguousarray(
            check_indices(problem.camera_index, self.num_cameras, "camera"))
        self.point_index = np.ascontiguousarray(
            check_indices(problem.point_index, self.num_points, "point"))
        self.threads = threads = resolve_threads(options.num_threads)
        self._grouping: ObservationGrouping | None = None
        self.observations = np.ascontiguousarray(problem.observations, dtype=self.dtype)
        self.inv_sigma = self._inverse_sigma(problem, options)
        self.whitening = self._covariance_whitening(problem, options)
        nobs, dtype = self.num_observations, self.dtype
        self._numpy_buffers: tuple[CameraWorkspace, np.ndarray] | None = None
        self._residual = np.empty((nobs, 2), dtype=dtype)
        self._camera_blocks = np.empty((nobs, 2, CAMERA_SIZE), dtype=dtype)
        self._point_blocks = np.empty((nobs, 2, POINT_SIZE), dtype=dtype)
        self.compiled = options.device == "cpu" and use_compiled(options.cpu_kernels)
        self._camera_kernels = self._jacobian_kernels = None
        if self.compiled:
            from .backends.numba_camera import CameraKernels
            from .backends.numba_jacobian import JacobianKernels

            self._camera_kernels = CameraKernels(
                self.camera_index, self.point_index, self.observations,
                self.inv_sigma if self.whitening is None else self.whitening,
                self.loss, self.num_cameras, dtype, threads)
            self._jacobian_kernels = JacobianKernels(
                self.camera_index, self.point_index, self.num_cameras, self.num_points,
                threads)

    @property
    def _workspace(self) -> CameraWorkspace:
        """The numpy path's chunk buffers, made on first use (compiled kernels need none)."""
        return self._numpy_path_buffers()[0]

    @property
    def _cost_residual(self) -> np.ndarray:
        return self._numpy_path_buffers()[1]

    def _numpy_path_buffers(self) -> tuple[CameraWorkspace, np.ndarray]:
        if self._numpy_buffers is None:
            nobs = self.num_observations
            self._numpy_buffers = (CameraWorkspace(nobs, self.dtype, threads=self.threads),
                                   np.empty((nobs, 2), dtype=self.dtype))
        return self._numpy_buffers

    @property
    def grouping(self) -> ObservationGrouping:
        """The chunked camera and point sums of the host Jacobians, built on first use (an
        OpenCL evaluator never needs them)."""
        if self._grouping is None:
            self._grouping = ObservationGrouping(
                self.camera_index, self.point_index, self.num_cameras, self.num_points,
                threads=self.threads)
        return self._grouping

    def _inverse_sigma(self, problem: Any, options: SolverOptions) -> np.ndarray | None:
        """Per-observation 1/sigma, or None when every sigma is 1 (no whitening needed)."""
        sigma = getattr(problem, "observation_sigma", None)
        if sigma is None:
            if options.observation_sigma_px == 1.0:
                return None
            sigma = np.full(self.num_observations, options.observation_sigma_px)
        sigma = np.asarray(sigma, dtype=np.float64)
        if sigma.shape != (self.num_observations,):
            sigma = np.broadcast_to(sigma, (self.num_observations,))
        if not np.all(np.isfinite(sigma) & (sigma > 0)):
            raise ValueError("observation_sigma must be positive and finite")
        return (1.0 / sigma).astype(self.dtype)

    def _covariance_whitening(self, problem: Any, options: SolverOptions
                              ) -> np.ndarray | None:
        """Per-observation (w00, w10, w11) of the 2x2 whitening (nobs x 3), or None when
        the problem has no covariances."""
        cov = getattr(problem, "observation_covariance", None)
        if cov is None:
            return None
        if options.device != "cpu":
            raise SolverError(
                f"per-observation 2x2 covariances are supported on the CPU only, not on "
                f"device {options.device!r}: solve with device 'cpu', or give one sigma per "
                "observation")
        if getattr(problem, "observation_sigma", None) is not None:
            raise ValueError("give observation_sigma or observation_covariance, not both")
        self.inv_sigma = None  # the covariances replace observation_sigma_px
        cov = np.asarray(cov, dtype=np.float64)
        if cov.shape != (self.num_observations, 2, 2):
            raise ValueError(f"observation_covariance has shape {cov.shape}, expected "
                             f"({self.num_observations}, 2, 2)")
        w = whitening(cov[:, 0, 0], cov[:, 0, 1], cov[:, 1, 1])
        valid = whitening_is_valid(w)
        if not valid.all():
            k = int(np.argmin(valid))
            raise ValueError(f"observation_covariance of observation {k} is not positive "
                             "definite")
        return np.ascontiguousarray(w, dtype=self.dtype)

    def x0(self) -> np.ndarray:
        """The problem's initial cameras and points as one parameter vector in `dtype`."""
        return np.concatenate([
            np.asarray(self.problem.cameras, dtype=self.dtype).ravel(),
            np.asarray(self.problem.points, dtype=self.dtype).ravel(),
        ])

    def split(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Views of x as (cameras n x 9, points m x 3), in the dtype of x."""
        c = self.num_camera_parameters
        return x[:c].reshape(-1, CAMERA_SIZE), x[c:].reshape(-1, POINT_SIZE)

    def unpack(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Copies of x as (cameras n x 9, points m x 3) in float64."""
        cameras, points = self.split(np.asarray(x))
        return cameras.astype(np.float64), points.astype(np.float64)

    def _raw_residuals(self, x: np.ndarray, out: np.ndarray,
                       workspace: CameraWorkspace | None = None) -> np.ndarray:
        cameras, points = self.split(np.asarray(x, dtype=self.dtype))
        return residuals(cameras, points, self.camera_index, self.point_index,
                         self.observations, out=out, check=False,
                         workspace=self._workspace if workspace is None else workspace)

    def _whiten(self, r: np.ndarray) -> np.ndarray:
        if self.inv_sigma is not None:
            r *= self.inv_sigma[:, None]
        elif self.whitening is not None:
            _whiten_rows(self.whitening, r[:, :, None])
        return r

    @staticmethod
    def _squared_norms(r: np.ndarray) -> np.ndarray:
        s = r[:, 0] * r[:, 0]
        s += r[:, 1] * r[:, 1]
        return s

    def _cost_from(self, s: np.ndarray) -> float:
        values = s if self.loss.is_trivial else self.loss.rho(s)
        return 0.5 * float(np.sum(values, dtype=np.float64))

    def cost(self, x: np.ndarray) -> float:
        """0.5 * sum_k rho(|r_k / sigma_k|^2) at x."""
        if self._camera_kernels is not None:
            cameras, points = self.split(np.asarray(x, dtype=self.dtype))
            return self._camera_kernels.cost(cameras, points)
        r = self._whiten(self._raw_residuals(x, self._cost_residual))
        return self._cost_from(self._squared_norms(r))

    def linearize(self, x: np.ndarray) -> tuple[float, np.ndarray, BAJacobian]:
        """(cost, corrected residual (2 nobs,), corrected BAJacobian) at x."""
        cameras, points = self.split(np.asarray(x, dtype=self.dtype))
        if self._camera_kernels is not None:
            r, jc, jp = self._residual, self._camera_blocks, self._point_blocks
            cost = self._camera_kernels.linearize(cameras, points, r, jc, jp)
            jacobian = BAJacobian(jc, jp, self.camera_index, self.point_index,
                                  self.num_cameras, self.num_points, lambda: self.grouping,
                                  self._jacobian_kernels)
            return cost, r.reshape(-1), jacobian
        r, jc, jp = residuals_and_jacobian(
            cameras, points, self.camera_index, self.point_index, self.observations,
            out=(self._residual, self._camera_blocks, self._point_blocks),
            workspace=self._workspace, check=False)
        if self.inv_sigma is not None:
            w = self.inv_sigma
            r *= w[:, None]
            jc *= w[:, None, None]
            jp *= w[:, None, None]
        elif self.whitening is not None:
            for block in (jc, jp, r[:, :, None]):
                _whiten_rows(self.whitening, block)
        s = self._squared_norms(r)
        cost = self._cost_from(s)
        if not self.loss.is_trivial:
            _, rho1, rho2 = self.loss.evaluate(s)
            correct(r, (jc, jp), s, rho1, rho2)
        jacobian = BAJacobian(jc, jp, self.camera_index, self.point_index,
                              self.num_cameras, self.num_points, self.grouping)
        return cost, r.reshape(-1), jacobian

    def statistics(self, x: np.ndarray) -> dict[str, float | int]:
        """Summary statistics at x.

        rms_reprojection_error_px: sqrt(mean_k |r_k|^2) of the raw pixel residuals;
        chi2: sum_k s_k of the whitened residuals; degrees_of_freedom: 2 nobs - nparams;
        num_outliers: as the loss counts them (`Loss.num_outliers`).
        """
        # Once per solve: one-off small numpy buffers, on either path.
        r = self._raw_residuals(x, np.empty((self.num_observations, 2), self.dtype),
                                CameraWorkspace(self.num_observations, self.dtype,
                                                chunk=STATISTICS_CHUNK))
        raw = self._squared_norms(r).astype(np.float64)
        s = raw if self.inv_sigma is None else raw * self.inv_sigma.astype(np.float64) ** 2
        if self.whitening is not None:
            whitened = r.astype(np.float64)
            _whiten_rows(self.whitening.astype(np.float64), whitened[:, :, None])
            s = self._squared_norms(whitened)
        return {
            "cost": self._cost_from(s),
            "rms_reprojection_error_px": float(np.sqrt(np.mean(raw))) if len(raw) else 0.0,
            "chi2": float(np.sum(s)),
            "degrees_of_freedom": 2 * self.num_observations - self.num_parameters,
            "num_outliers": self.loss.num_outliers(s),
        }


def _whiten_rows(w: np.ndarray, block: np.ndarray) -> None:
    """block (nobs x 2 x p) <- W block in place, W per observation the lower-triangular
    (w00, w10, w11) of `w` (nobs x 3): row 0 scaled by w00, row 1 = w10 row 0 + w11 row 1
    (the compiled kernels' order of operations)."""
    row1 = w[:, 1, None] * block[:, 0, :]
    row1 += w[:, 2, None] * block[:, 1, :]
    block[:, 0, :] *= w[:, 0, None]
    block[:, 1, :] = row1
