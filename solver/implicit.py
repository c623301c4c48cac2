"""Implicit observations F(x, z) = 0 with noisy measurements z (Gauss-Helmert model).

Each of the m observations has a measured vector z_i (q components) with covariance N_i,
and p <= q constraints F_i(x, z_t) = 0 that the true measurement z_t satisfies. The
estimate minimizes the Mahalanobis distance between the measurements and their corrected
values ẑ_i, subject to F_i(x, ẑ_i) = 0:

    cost(x) = 0.5 * sum_i (z_i - ẑ_i)ᵀ N_i⁻¹ (z_i - ẑ_i).

McLauchlan's note ("Implicit observations") turns the linearized constraint into an
explicit observation: linearized at a point (x, ẑ) with A = ∂F/∂x, B = ∂F/∂z there, it
has the innovation -(F(x, ẑ) + B (z - ẑ)), the Jacobian A and the covariance B N Bᵀ. Its
whitened residual

    r_i = L_i⁻¹ (F_i(x, ẑ_i) + B_i (z_i - ẑ_i)),   L_i L_iᵀ = B_i N_i B_iᵀ,

and Jacobian L_i⁻¹ A_i are what the LM driver sees, so its normal equations stay in x
(n unknowns, not n + m q). The note linearizes at the measurement itself (ẑ = z); here
the linearization point is the corrected measurement: for each x, ẑ(x) is found by
repeating the same step, ẑ <- z - N Bᵀ (B N Bᵀ)⁻¹ (F + B (z - ẑ)), whose fixed point
satisfies F(x, ẑ) = 0 and the optimality condition of the nearest point. There
|r_i|² = (z_i - ẑ_i)ᵀ N_i⁻¹ (z_i - ẑ_i) exactly and Jᵀ r is the exact gradient of the
cost above, so LM converges to the errors-in-variables (orthogonal distance regression)
minimum, the one ODRPACK (scipy.odr) finds. All per-observation blocks (p x p, p x q,
q x q) are handled in batch by numpy's stacked linear algebra.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from .jacobian import MatrixJacobian
from .lm import MinimizerResult

ConstraintFunction = Callable[[np.ndarray, np.ndarray], np.ndarray]
ConstraintJacobian = Callable[[np.ndarray, np.ndarray], "np.ndarray | sp.spmatrix | sp.sparray"]

# The projection onto F(x, .) = 0 stops when no correction moves by more than this, in
# units of its own Mahalanobis length (plus one standard deviation).
PROJECTION_TOLERANCE = 1e-13
MAX_PROJECTION_ITERATIONS = 100
# Central-difference step (relative) for Jacobians the caller does not give.
_FD_STEP = float(np.finfo(np.float64).eps) ** (1.0 / 3.0)


@dataclass
class ImplicitResult(MinimizerResult):
    """`MinimizerResult` plus what an errors-in-variables fit has besides x.

    `z_hat`: the corrected measurements (shape of z), which satisfy F(x, z_hat) = 0;
    `chi2` = 2 * final_cost = sum of the Mahalanobis distances squared (scipy.odr's
    `sum_square` for ODR); `dof` = m p - n; `covariance`: (Jᵀ J)⁻¹ at x, the parameter
    covariance when z_cov is the true covariance (scipy.odr's `cov_beta`; multiply by
    chi2 / dof for a covariance scaled by the fit's residual variance, its `sd_beta`²);
    `projection_converged`: whether the corrections at x met the projection tolerance.
    """

    z_hat: np.ndarray | None = None
    chi2: float = float("nan")
    dof: int = 0
    covariance: np.ndarray | None = None
    projection_converged: bool = True


@dataclass
class _Projection:
    """The corrected measurements at x and the linearization there."""

    z_hat: np.ndarray      # (m, q)
    residual: np.ndarray   # (m, p): L⁻¹ (F + B (z - ẑ))
    chol: np.ndarray       # (m, p, p): L, L Lᵀ = B N Bᵀ (lower triangular)
    converged: bool
    iterations: int


def _fd_step(v: np.ndarray) -> np.ndarray:
    """Central-difference steps relative to |v| (absolute where v is 0)."""
    a = np.abs(v)
    return _FD_STEP * np.where(a > 0, a, 1.0)


def _shape_error(what: str, got: tuple[int, ...], expected: str) -> ValueError:
    return ValueError(f"{what} has shape {got}, expected {expected}")


def _first_bad(mask: np.ndarray) -> int:
    return int(np.flatnonzero(mask.reshape(mask.shape[0], -1).any(axis=1))[0])


class ImplicitEvaluator:
    """The LM driver's `Evaluator` for F(x, z) = 0 with measured z of covariance N.

    `fun(x, z)` takes z of shape (m, q) and returns (m, p) (or (m,) when p = 1);
    `jac_x(x, z)` returns (m, p, n) (or (m, n) when p = 1, or a scipy sparse matrix of
    m p rows, observation-major); `jac_z(x, z)` returns (m, p, q) (or (m, q) when p = 1).
    Missing Jacobians are taken by central differences (2 n, resp. 2 q, batched calls).
    The corrections are found from the measurements and from those of the last
    linearization (the accepted point): see `project`.
    """

    def __init__(self, fun: ConstraintFunction, x0: np.ndarray, z: np.ndarray,
                 z_cov: np.ndarray, jac_x: ConstraintJacobian | None = None,
                 jac_z: ConstraintJacobian | None = None,
                 dtype: np.dtype | type = np.float64,
                 projection_tolerance: float = PROJECTION_TOLERANCE,
                 max_projection_iterations: int = MAX_PROJECTION_ITERATIONS) -> None:
        self.fun = fun
        self.jac_x_fun = jac_x
        self.jac_z_fun = jac_z
        self.dtype = np.dtype(dtype)
        x0 = np.asarray(x0, dtype=np.float64)
        if x0.ndim != 1 or x0.size == 0:
            raise _shape_error("x0", x0.shape, "a non-empty 1-D parameter vector")
        self.num_parameters = x0.size
        z = np.asarray(z, dtype=np.float64)
        self.z_shape = z.shape
        if z.ndim == 1:
            z = z[:, None]
        if z.ndim != 2 or z.shape[0] == 0 or z.shape[1] == 0:
            raise _shape_error("z", self.z_shape, "(m,) or (m, q) with m, q >= 1")
        if not np.all(np.isfinite(z)):
            raise ValueError(f"z is not finite at observation {_first_bad(~np.isfinite(z))}")
        self.z = z
        m, q = z.shape
        self.cov = self._covariance(z_cov, m, q)
        self._cov_inv = np.linalg.inv(self.cov)
        # What rounding alone moves a correction by: 8 ulps of z, in Mahalanobis length.
        ulps = 8.0 * np.finfo(np.float64).eps * np.abs(z)
        self._rounding = np.sqrt(np.einsum("mq,mqr,mr->m", ulps, self._cov_inv, ulps))
        self.projection_tolerance = float(projection_tolerance)
        self.max_projection_iterations = int(max_projection_iterations)
        # Dimensions of F, checked once at x0 so that the driver never sees a bad shape.
        f0 = self._constraints(x0, z)
        self.num_constraints = f0.shape[1]
        if self.num_constraints > q:
            raise ValueError(
                f"F gives {self.num_constraints} constraints per observation but z has "
                f"only {q} components: B N Bᵀ would be singular (need p <= q)")
        self._last: tuple[np.ndarray, _Projection] | None = None
        self._warm: np.ndarray | None = None

    # -- input checks -----------------------------------------------------------------

    @staticmethod
    def _covariance(z_cov: np.ndarray, m: int, q: int) -> np.ndarray:
        cov = np.asarray(z_cov, dtype=np.float64)
        if cov.shape == (q, q):
            cov = np.broadcast_to(cov, (m, q, q))
        elif cov.shape != (m, q, q):
            raise _shape_error("z_cov", cov.shape, f"({q}, {q}) or ({m}, {q}, {q}) for z "
                               f"of {m} observations of {q} components")
        if not np.all(np.isfinite(cov)):
            raise ValueError(f"z_cov is not finite at observation "
                             f"{_first_bad(~np.isfinite(cov))}")
        asym = np.abs(cov - np.swapaxes(cov, 1, 2)) > 1e-12 * np.abs(cov).max(axis=(1, 2),
                                                                             keepdims=True)
        if asym.any():
            raise ValueError(f"z_cov is not symmetric at observation {_first_bad(asym)}")
        # Cholesky of every block at once; a failure is located by the smallest eigenvalue.
        eig_min = np.linalg.eigvalsh(cov)[:, 0]
        if not np.all(eig_min > 0):
            raise ValueError(f"z_cov is not positive definite at observation "
                             f"{_first_bad(~(eig_min > 0))}")
        return cov

    def _constraints(self, x: np.ndarray, z_hat: np.ndarray) -> np.ndarray:
        f = np.asarray(self.fun(x, z_hat), dtype=np.float64)
        m = z_hat.shape[0]
        if f.ndim == 1 and f.shape[0] == m:
            return f[:, None]
        if f.ndim != 2 or f.shape[0] != m:
            raise _shape_error("F(x, z)", f.shape, f"({m},) or ({m}, p)")
        return f

    def _block(self, what: str, value: np.ndarray, cols: int) -> np.ndarray:
        m, p = self.z.shape[0], self.num_constraints
        a = np.asarray(value, dtype=np.float64)
        if p == 1 and a.shape == (m, cols):
            return a[:, None, :]
        if a.shape != (m, p, cols):
            alt = f"({m}, {cols}) or " if p == 1 else ""
            raise _shape_error(what, a.shape, f"{alt}({m}, {p}, {cols})")
        return a

    # -- Jacobians ---------------------------------------------------------------------

    def jacobian_z(self, x: np.ndarray, z_hat: np.ndarray) -> np.ndarray:
        """B = ∂F/∂z at (x, ẑ), (m, p, q)."""
        q = z_hat.shape[1]
        if self.jac_z_fun is not None:
            return self._block("jac_z(x, z)", self.jac_z_fun(x, z_hat), q)
        cols = []
        for k in range(q):
            h = _fd_step(z_hat[:, k])
            up, down = z_hat.copy(), z_hat.copy()
            up[:, k] += h
            down[:, k] -= h
            diff = self._constraints(x, up) - self._constraints(x, down)
            cols.append(diff / (up[:, k] - down[:, k])[:, None])
        return np.stack(cols, axis=2)

    def jacobian_x(self, x: np.ndarray, z_hat: np.ndarray) -> np.ndarray | sp.csr_array:
        """A = ∂F/∂x at (x, ẑ): (m, p, n), or sparse with m p rows."""
        m, p, n = z_hat.shape[0], self.num_constraints, self.num_parameters
        if self.jac_x_fun is not None:
            a = self.jac_x_fun(x, z_hat)
            if sp.issparse(a):
                if a.shape != (m * p, n):
                    raise _shape_error("jac_x(x, z)", a.shape, f"({m * p}, {n}) (sparse)")
                return sp.csr_array(a, dtype=np.float64)
            return self._block("jac_x(x, z)", a, n)
        cols = []
        for j in range(n):
            h = float(_fd_step(np.asarray(x[j])))
            up, down = x.copy(), x.copy()
            up[j] += h
            down[j] -= h
            diff = self._constraints(up, z_hat) - self._constraints(down, z_hat)
            cols.append(diff / (up[j] - down[j]))
        return np.stack(cols, axis=2)

    # -- the projection ----------------------------------------------------------------

    def _linearized(self, x: np.ndarray, z_hat: np.ndarray
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(c, N Bᵀ, M) at ẑ: c = F + B (z - ẑ) (m, p), N Bᵀ (m, q, p), M = B N Bᵀ."""
        f = self._constraints(x, z_hat)
        b = self.jacobian_z(x, z_hat)
        c = f + np.einsum("mpq,mq->mp", b, self.z - z_hat)
        nbt = np.einsum("mqr,mpr->mqp", self.cov, b)
        return c, nbt, np.einsum("mpq,mqr->mpr", b, nbt)

    @staticmethod
    def _whiten(c: np.ndarray, mm: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(L⁻¹ c, L) with L Lᵀ = M, batched; one constraint is a division.

        Raises numpy's LinAlgError when some M is not positive definite.
        """
        if mm.shape[1] == 1:
            if not np.all(mm > 0):
                raise np.linalg.LinAlgError("B N Bᵀ is not positive definite")
            chol = np.sqrt(mm)
            return c / chol[:, :, 0], chol
        chol = np.linalg.cholesky(mm)
        return np.linalg.solve(chol, c[:, :, None])[:, :, 0], chol

    def _iterate(self, x: np.ndarray, start: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, int]:
        """Repeat ẑ <- z - N Bᵀ M⁻¹ (F + B (z - ẑ)) from `start`, all observations at once.

        Returns ẑ, the whitened residual w = L⁻¹ (F + B (z - ẑ)) and L at the last ẑ,
        which observations converged (their correction moved by no more than the
        tolerance, in its own Mahalanobis length, or than rounding) and the iterations.
        """
        z_hat = start
        e_old = self.z - z_hat
        done = np.zeros(z_hat.shape[0], dtype=bool)
        c, nbt, mm = self._linearized(x, z_hat)
        w, chol = self._whiten(c, mm)
        iterations = 0
        for iterations in range(1, self.max_projection_iterations + 1):  # noqa: B007
            # e = N Bᵀ M⁻¹ c, M⁻¹ c by the two triangular factors.
            mu = (w[:, :, None] / chol if chol.shape[1] == 1 else
                  np.linalg.solve(np.swapaxes(chol, 1, 2), w[:, :, None]))[:, :, 0]
            e_new = np.einsum("mqp,mp->mq", nbt, mu)
            z_hat = self.z - e_new
            # |e_new|_N = |w|, as e_newᵀ N⁻¹ e_new = cᵀ M⁻¹ c.
            length = np.sqrt(np.einsum("mp,mp->m", w, w))
            d = e_new - e_old
            moved = np.sqrt(np.einsum("mq,mqr,mr->m", d, self._cov_inv, d))
            e_old = e_new
            done = moved <= self.projection_tolerance * (1.0 + length) + self._rounding
            if not np.all(np.isfinite(z_hat)):
                break
            c, nbt, mm = self._linearized(x, z_hat)
            w, chol = self._whiten(c, mm)
            if np.all(done):
                break
        return z_hat, w, chol, done & np.all(np.isfinite(w), axis=1), iterations

    def project(self, x: np.ndarray) -> _Projection:
        """ẑ(x): the corrected measurements nearest to z (in N⁻¹) with F(x, ẑ) = 0.

        The iteration runs from the measurements (McLauchlan's linearization point) and,
        once there is one, from the last linearization's corrections; each observation
        keeps the converged result of smaller Mahalanobis length (with none converged,
        the second).
        From z alone, a point far off the constraint (far parameters) converges slowly;
        from the last corrections alone, a point can stay on a far branch of the
        constraint (the other side of a circle) after x has moved. Raises numpy's
        LinAlgError when some B N Bᵀ is singular (F does not depend on z there) and
        FloatingPointError when the corrections are not finite.
        """
        x = np.asarray(x, dtype=np.float64)
        if self._last is not None and np.array_equal(x, self._last[0]):
            return self._last[1]
        with np.errstate(all="ignore"):
            z_hat, w, chol, done, iterations = self._iterate(x, self.z)
            if self._warm is not None:
                z2, w2, chol2, done2, it2 = self._iterate(x, self._warm)
                d1 = np.where(np.isfinite(w).all(axis=1), np.einsum("mp,mp->m", w, w),
                              np.inf)
                d2 = np.where(np.isfinite(w2).all(axis=1), np.einsum("mp,mp->m", w2, w2),
                              np.inf)
                # Unconverged lengths mean nothing: with neither converged, keep the
                # warm start's (the corrections then move continuously with x).
                take = (done2 & ~(done & (d1 <= d2))) | (~done2 & ~done)
                z_hat = np.where(take[:, None], z2, z_hat)
                w = np.where(take[:, None], w2, w)
                chol = np.where(take[:, None, None], chol2, chol)
                done = np.where(take, done2, done)
                iterations = max(iterations, it2)
        if not np.all(np.isfinite(w)):
            raise FloatingPointError("the corrections onto F(x, z) = 0 are not finite")
        projection = _Projection(z_hat, w, chol, bool(np.all(done)), iterations)
        self._last = (x.copy(), projection)
        return projection

    # -- the Evaluator protocol --------------------------------------------------------

    def residual(self, x: np.ndarray) -> np.ndarray:
        """The whitened residuals r (m p,), observation-major, in self.dtype."""
        return self.project(x).residual.ravel().astype(self.dtype)

    def cost(self, x: np.ndarray) -> float:
        """0.5 * sum of the squared Mahalanobis distances of the corrections at x."""
        try:
            r = self.project(x).residual
        except np.linalg.LinAlgError:
            return float("inf")
        return 0.5 * float(np.einsum("mp,mp->", r, r))

    def linearize(self, x: np.ndarray) -> tuple[float, np.ndarray, MatrixJacobian]:
        """Cost, whitened residual and Jacobian L⁻¹ A at x."""
        x64 = np.asarray(x, dtype=np.float64)
        try:
            proj = self.project(x64)
        except np.linalg.LinAlgError:
            bad = self._singular_observation(x64)
            raise ValueError(
                f"B N Bᵀ = (∂F/∂z) z_cov (∂F/∂z)ᵀ is singular at observation {bad}: "
                "F must depend on the measurement there") from None
        a = self.jacobian_x(x64, proj.z_hat)
        if sp.issparse(a):
            m, p = proj.chol.shape[:2]
            inv = np.linalg.inv(proj.chol)
            whiten = sp.bsr_array((inv, np.arange(m), np.arange(m + 1)), shape=(m * p,) * 2)
            j = (whiten @ a).tocsr().astype(self.dtype)
        else:
            j = (a / proj.chol if proj.chol.shape[1] == 1
                 else np.linalg.solve(proj.chol, a)).reshape(-1, self.num_parameters)
            j = j.astype(self.dtype)
        self._warm = proj.z_hat
        r = proj.residual.ravel()
        return 0.5 * float(np.dot(r, r)), r.astype(self.dtype), MatrixJacobian(j)

    def _singular_observation(self, x: np.ndarray) -> int:
        b = self.jacobian_z(x, self.z)
        m = np.einsum("mpq,mqr,msr->mps", b, self.cov, b)
        eig_min = np.linalg.eigvalsh(m)[:, 0]
        scale = np.abs(m).max(axis=(1, 2)) + np.finfo(np.float64).tiny
        bad = ~(eig_min > 1e-14 * scale)
        return _first_bad(bad) if bad.any() else 0

    def z_hat(self, x: np.ndarray) -> np.ndarray:
        """The corrected measurements at x, in the shape z was given."""
        return self.project(x).z_hat.reshape(self.z_shape)


ModelFunction = Callable[[np.ndarray, np.ndarray], np.ndarray]


def explicit_model(f: ModelFunction, num_inputs: int,
                   jac_beta: ModelFunction | None = None,
                   jac_input: ModelFunction | None = None
                   ) -> tuple[ConstraintFunction, ConstraintJacobian | None,
                              ConstraintJacobian | None]:
    """The constraint F(beta, z) = y - f(beta, x) of a regression y = f(beta, x) with
    errors in x and y, z = [x, y] (x's `num_inputs` columns, then y), as `implicit` takes.

    `f(beta, x)` returns (m,) predictions, x being (m,) when num_inputs = 1, else
    (m, num_inputs); `jac_beta(beta, x)` returns ∂f/∂beta (m, n); `jac_input(beta, x)`
    returns ∂f/∂x, (m,) or (m, num_inputs). A Jacobian not given is left to central
    differences (None in the triple).
    """
    d = int(num_inputs)

    def inputs(z: np.ndarray) -> np.ndarray:
        return z[:, 0] if d == 1 else z[:, :d]

    def fun(beta: np.ndarray, z: np.ndarray) -> np.ndarray:
        return z[:, d] - np.asarray(f(beta, inputs(z)))

    def jac_x(beta: np.ndarray, z: np.ndarray) -> np.ndarray:
        return -np.asarray(jac_beta(beta, inputs(z)))

    def jac_z(beta: np.ndarray, z: np.ndarray) -> np.ndarray:
        dfdx = np.asarray(jac_input(beta, inputs(z)), dtype=np.float64).reshape(len(z), d)
        return np.column_stack([-dfdx, np.ones(len(z))])

    return (fun, jac_x if jac_beta is not None else None,
            jac_z if jac_input is not None else None)
