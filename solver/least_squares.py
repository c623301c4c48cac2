"""General (non-BA) nonlinear least squares on the LM driver.

`CallableEvaluator` adapts a residual function and its Jacobian to the `Evaluator`
protocol; `least_squares` is the convenience entry point, in the spirit of
`scipy.optimize.least_squares`: validate, build the pieces, dispatch to `lm.minimize`.
`implicit` does the same for measurements with covariance and implicit constraints
F(x, z) = 0 (errors in variables, orthogonal distance regression; `solver.implicit`).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Literal

import numpy as np
import scipy.sparse as sp

from .implicit import (
    ConstraintFunction,
    ConstraintJacobian,
    ImplicitEvaluator,
    ImplicitResult,
    ModelFunction,
    explicit_model,
)
from .jacobian import MatrixJacobian
from .linear.base import StepSolver
from .lm import IterationCallback, MinimizerResult, minimize
from .options import SolverOptions
from .precision import working_dtype

ResidualFunction = Callable[[np.ndarray], np.ndarray]
JacobianFunction = Callable[[np.ndarray], "np.ndarray | sp.spmatrix | sp.sparray"]


class CallableEvaluator:
    """cost(x) = 0.5 |fun(x)|^2 with J = jac(x) (dense array or scipy sparse matrix).

    The residual of the last `cost` call is kept, so linearizing at an accepted candidate
    (the driver's usual pattern) does not evaluate `fun` twice.
    """

    def __init__(self, fun: ResidualFunction, jac: JacobianFunction, num_parameters: int,
                 dtype: np.dtype | type = np.float64) -> None:
        self.fun = fun
        self.jac = jac
        self.num_parameters = int(num_parameters)
        self.dtype = np.dtype(dtype)
        self._last_x: np.ndarray | None = None
        self._last_r: np.ndarray | None = None

    def residual(self, x: np.ndarray) -> np.ndarray:
        """fun(x) as a flat vector of self.dtype, reusing the last evaluation at x."""
        if self._last_x is not None and np.array_equal(x, self._last_x):
            return self._last_r
        r = np.asarray(self.fun(x), dtype=self.dtype).ravel()
        self._last_x, self._last_r = np.array(x, copy=True), r
        return r

    def cost(self, x: np.ndarray) -> float:
        r = self.residual(x).astype(np.float64, copy=False)
        return 0.5 * float(np.dot(r, r))

    def linearize(self, x: np.ndarray) -> tuple[float, np.ndarray, MatrixJacobian]:
        r = self.residual(x)
        j = self.jac(x)
        j = j.astype(self.dtype, copy=False) if sp.issparse(j) else np.asarray(j, self.dtype)
        if j.shape != (r.size, self.num_parameters):
            raise ValueError(f"jac(x) has shape {j.shape}, expected "
                             f"{(r.size, self.num_parameters)}")
        r64 = r.astype(np.float64, copy=False)
        return 0.5 * float(np.dot(r64, r64)), r, MatrixJacobian(j)


def _step_solver(linear_solver: str, options: SolverOptions) -> StepSolver:
    """The step solver of a general problem: dense QR (small) or LSMR (large, sparse)."""
    if linear_solver == "dense_qr":
        from .linear.dense_qr import DenseQRSolver
        return DenseQRSolver(options)
    if linear_solver == "lsmr":
        from .linear.lsmr import LSMRSolver
        return LSMRSolver(options)
    raise ValueError(f"linear_solver must be 'dense_qr' or 'lsmr', not {linear_solver!r}")


def least_squares(
    fun: ResidualFunction,
    jac: JacobianFunction,
    x0: np.ndarray,
    options: SolverOptions | None = None,
    linear_solver: Literal["dense_qr", "lsmr"] = "dense_qr",
    callback: IterationCallback | None = None,
) -> MinimizerResult:
    """Minimize 0.5 |fun(x)|^2 from x0 by Levenberg-Marquardt.

    The precision comes from `options.precision`; `linear_solver` picks the step solver
    (dense QR for small problems, LSMR for large sparse ones).
    """
    options = options or SolverOptions()
    x0 = np.asarray(x0).ravel()
    evaluator = CallableEvaluator(fun, jac, x0.size, working_dtype(options.precision))
    step_solver = _step_solver(linear_solver, options)
    return minimize(evaluator, x0, step_solver, options, callback)


def implicit(
    fun: ConstraintFunction,
    x0: np.ndarray,
    z: np.ndarray,
    z_cov: np.ndarray,
    jac_x: ConstraintJacobian | None = None,
    jac_z: ConstraintJacobian | None = None,
    options: SolverOptions | None = None,
    linear_solver: Literal["dense_qr", "lsmr"] = "dense_qr",
    callback: IterationCallback | None = None,
) -> ImplicitResult:
    """Fit x to measurements z (m observations of q components, covariance z_cov) that
    satisfy p <= q constraints each, fun(x, z_true) = 0 (Gauss-Helmert model).

    Minimizes 0.5 * sum_i (z_i - ẑ_i)ᵀ z_cov_i⁻¹ (z_i - ẑ_i) over x and the corrected
    measurements ẑ subject to fun(x, ẑ) = 0; ẑ is eliminated observation by observation
    so that LM's normal equations are in x only. `z` is (m, q) or (m,); `z_cov` is
    (q, q) for all observations or (m, q, q); `fun(x, z)` returns (m, p) or (m,);
    `jac_x` (m, p, n) or (m, n), or sparse (m p, n); `jac_z` (m, p, q) or (m, q); a
    missing Jacobian is taken by central differences. Orthogonal distance regression
    y = f(x; beta) is fun(beta, (x, y)) = y - f(x; beta) with z = column_stack([x, y]).
    Shapes are checked before the first iteration (ValueError naming the argument).
    """
    options = options or SolverOptions()
    evaluator = ImplicitEvaluator(fun, x0, z, z_cov, jac_x, jac_z,
                                  working_dtype(options.precision))
    x0 = np.asarray(x0, dtype=np.float64).ravel()
    result = minimize(evaluator, x0, _step_solver(linear_solver, options), options, callback)
    return _implicit_result(evaluator, result)


def odr(
    f: ModelFunction,
    beta0: np.ndarray,
    x: np.ndarray,
    y: np.ndarray,
    cov: np.ndarray,
    jac_beta: ModelFunction | None = None,
    jac_x: ModelFunction | None = None,
    options: SolverOptions | None = None,
    linear_solver: Literal["dense_qr", "lsmr"] = "dense_qr",
    callback: IterationCallback | None = None,
) -> ImplicitResult:
    """Orthogonal distance regression y = f(beta, x) with errors in x and y: `implicit`
    with fun(beta, [x, y]) = y - f(beta, x).

    `x` is (m,) or (m, d), `y` (m,); `cov` is the covariance of one observation's
    [x, y], (d+1, d+1), or of each, (m, d+1, d+1): diag(sx², sy²) is scipy.odr's
    `RealData(x, y, sx, sy)`. `jac_beta(beta, x)` gives ∂f/∂beta (m, n) and
    `jac_x(beta, x)` ∂f/∂x ((m,) or (m, d)); missing ones are central differences. The
    result's `z_hat` holds the corrected [x, y].
    """
    x = np.asarray(x, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    if x.ndim not in (1, 2) or y.ndim != 1 or x.shape[0] != y.shape[0]:
        raise ValueError(f"x has shape {x.shape} and y {y.shape}: expected x (m,) or "
                         "(m, d) and y (m,) for the same m observations")
    d = 1 if x.ndim == 1 else x.shape[1]
    fun, jx, jz = explicit_model(f, d, jac_beta, jac_x)
    z = np.column_stack([x, y])
    return implicit(fun, beta0, z, cov, jx, jz, options, linear_solver, callback)


def _implicit_result(evaluator: ImplicitEvaluator, result: MinimizerResult) -> ImplicitResult:
    """The driver's result with the corrected measurements and the parameter covariance."""
    x = np.asarray(result.x, dtype=np.float64)
    _, _, jacobian = evaluator.linearize(x)
    j = np.asarray(jacobian.toarray(), dtype=np.float64)
    try:
        covariance = np.linalg.inv(j.T @ j)
    except np.linalg.LinAlgError:
        covariance = np.full((x.size, x.size), np.nan)
    projection = evaluator.project(x)
    fields = {name: getattr(result, name) for name in result.__dataclass_fields__}
    return ImplicitResult(
        **fields, z_hat=evaluator.z_hat(x), chi2=2.0 * result.final_cost,
        dof=projection.residual.size - x.size, covariance=covariance,
        projection_converged=projection.converged)
