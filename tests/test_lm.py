"""The LM driver on small hand problems: convergence, every stopping rule, the callback,
Jacobi scaling, backtracking and float32."""

from __future__ import annotations

import numpy as np
import pytest

from solver.least_squares import CallableEvaluator, least_squares
from solver.linear.base import failed
from solver.linear.dense_qr import DenseQRSolver
from solver.lm import MAX_CONSECUTIVE_INVALID_STEPS, minimize
from solver.options import SolverOptions
from solver.report import CONVERGED_STATUSES


def rosenbrock(x):
    return np.array([10 * (x[1] - x[0] ** 2), 1 - x[0]])


def rosenbrock_jac(x):
    return np.array([[-20 * x[0], 10.0], [-1.0, 0.0]])


ROSENBROCK_X0 = np.array([-1.2, 1.0])


def linear_problem(seed=0, m=20, n=5):
    """r(x) = A x - y with a nonzero optimal residual; returns fun, jac, exact solution."""
    rng = np.random.default_rng(seed)
    a = rng.standard_normal((m, n)) * np.logspace(0, 2, n)
    y = rng.standard_normal(m)
    exact = np.linalg.lstsq(a, y, rcond=None)[0]
    return (lambda x: a @ x - y), (lambda x: a), exact


def exp_fit_problem():
    """y = 2 exp(-0.3 t) + noise: a nonzero-residual problem that stops on function tol."""
    rng = np.random.default_rng(3)
    t = np.linspace(0, 10, 40)
    y = 2 * np.exp(-0.3 * t) + 0.01 * rng.standard_normal(t.size)

    def fun(b):
        return b[0] * np.exp(-b[1] * t) - y

    def jac(b):
        e = np.exp(-b[1] * t)
        return np.column_stack([e, -t * b[0] * e])

    return fun, jac, np.array([1.0, 1.0])


def run(fun, jac, x0, **options):
    reports = []
    result = least_squares(fun, jac, x0, SolverOptions(**options),
                           callback=lambda rep: reports.append(rep))
    return result, reports


def test_rosenbrock_reaches_the_minimum():
    result, _ = run(rosenbrock, rosenbrock_jac, ROSENBROCK_X0)
    assert result.status in CONVERGED_STATUSES
    np.testing.assert_allclose(result.x, [1.0, 1.0], atol=1e-8)
    assert result.final_cost < 1e-16
    assert result.initial_cost == pytest.approx(0.5 * (4.4**2 + 2.2**2), rel=1e-12)
    assert 0 < result.successful_iterations <= result.iterations


def test_linear_problem_one_step_with_tiny_damping_is_exact():
    fun, jac, exact = linear_problem()
    x0 = np.zeros(exact.size)
    for solver in ("dense_qr", "lsmr"):
        options = SolverOptions(initial_trust_region_radius=1e16, max_iterations=1,
                                eta=1e-12 if solver == "lsmr" else 0.1)
        result = least_squares(fun, jac, x0, options, linear_solver=solver)
        assert result.status == "max_iterations"
        assert result.successful_iterations == 1
        np.testing.assert_allclose(result.x, exact, rtol=1e-9, atol=1e-12)


def test_gradient_tolerance_after_exact_linear_solve():
    fun, jac, exact = linear_problem(seed=1)
    result, reports = run(fun, jac, np.zeros(exact.size), initial_trust_region_radius=1e16,
                          gradient_tolerance=1e-8)
    assert result.status == "gradient_tolerance"
    assert result.message.startswith("Gradient tolerance reached")
    assert result.final_gradient_max_norm <= 1e-8
    assert reports[-1].step_accepted


def test_relative_gradient_tolerance():
    result, _ = run(rosenbrock, rosenbrock_jac, ROSENBROCK_X0, gradient_tolerance=0.0,
                    relative_gradient_tolerance=1e-3)
    assert result.status == "gradient_tolerance"
    assert "Relative gradient tolerance" in result.message
    assert result.final_gradient_max_norm <= 1e-3 * result.initial_gradient_max_norm


def test_function_tolerance_on_a_nonzero_residual_problem():
    fun, jac, x0 = exp_fit_problem()
    result, reports = run(fun, jac, x0)
    assert result.status == "function_tolerance"
    assert result.message.startswith("Function tolerance reached")
    np.testing.assert_allclose(result.x, [2.0, 0.3], rtol=0.05)
    # The terminal candidate is not accepted, as in Ceres.
    assert not reports[-1].step_accepted
    assert abs(reports[-1].cost_change) <= 1e-6 * reports[-1].cost


def test_parameter_tolerance():
    result, reports = run(rosenbrock, rosenbrock_jac, ROSENBROCK_X0, function_tolerance=0.0,
                          gradient_tolerance=0.0, parameter_tolerance=1e-4)
    assert result.status == "parameter_tolerance"
    assert "Relative step_norm" in result.message
    last = reports[-1]
    assert last.step_norm <= 1e-4 * (np.linalg.norm(result.x) + 1e-4)


def test_small_cost():
    result, _ = run(rosenbrock, rosenbrock_jac, ROSENBROCK_X0, small_cost_tolerance=1e-3)
    assert result.status == "small_cost"
    assert result.final_cost <= 1e-3
    assert result.message.startswith("Small cost reached")


def test_max_iterations_and_zero_iterations():
    result, reports = run(rosenbrock, rosenbrock_jac, ROSENBROCK_X0, max_iterations=3)
    assert result.status == "max_iterations"
    assert result.iterations == 3 and [r.iteration for r in reports] == [0, 1, 2, 3]
    result, reports = run(rosenbrock, rosenbrock_jac, ROSENBROCK_X0, max_iterations=0)
    assert result.status == "max_iterations" and result.iterations == 0
    np.testing.assert_array_equal(result.x, ROSENBROCK_X0)
    assert len(reports) == 1


def test_max_wall_time():
    result, reports = run(rosenbrock, rosenbrock_jac, ROSENBROCK_X0, max_wall_time_s=1e-9)
    assert result.status == "max_wall_time"
    assert result.message.startswith("Maximum solver time reached")
    assert result.iterations == 0 and len(reports) == 1


class _AlwaysWorse:
    """Evaluator whose every candidate costs more than the current point (unit-test fake)."""

    num_parameters = 2
    dtype = np.dtype(np.float64)

    def __init__(self):
        self.inner = CallableEvaluator(rosenbrock, rosenbrock_jac, 2)

    def cost(self, x):
        return self.inner.cost(ROSENBROCK_X0) + 1.0

    def linearize(self, x):
        return self.inner.linearize(x)


def test_min_trust_region_radius():
    options = SolverOptions(initial_trust_region_radius=1.0, min_trust_region_radius=1e-3,
                            parameter_tolerance=0.0)
    reports = []
    result = minimize(_AlwaysWorse(), ROSENBROCK_X0, DenseQRSolver(options), options,
                      reports.append)
    assert result.status == "min_trust_region_radius"
    # Radius 1 / 2 / 4 / 8 / 16: 1 -> 0.5 -> 0.125 -> 0.0156 -> 9.8e-4 after 4 rejections.
    assert result.iterations == 4
    assert [r.trust_region_radius for r in reports] == [1.0, 0.5, 0.125, 0.015625, 0.0009765625]
    assert not any(r.step_accepted for r in reports)
    np.testing.assert_array_equal(result.x, ROSENBROCK_X0)


class _FailingSolver:
    """Step solver that never produces a step (unit-test fake)."""

    name = "failing"

    def solve(self, jacobian, residual, per_solve):
        return failed(np.zeros(jacobian.shape[1]), "nope")


def test_linear_solver_failures_are_rejected_steps_then_failure():
    options = SolverOptions()
    reports = []
    evaluator = CallableEvaluator(rosenbrock, rosenbrock_jac, 2)
    result = minimize(evaluator, ROSENBROCK_X0, _FailingSolver(), options, reports.append)
    assert result.status == "failure"
    assert "nope" in result.message
    assert result.iterations == MAX_CONSECUTIVE_INVALID_STEPS
    radii = [r.trust_region_radius for r in reports]
    assert radii[1] == 1e4 / 2 and radii[2] == 1e4 / 8
    assert all(r.step_norm == 0 and not r.step_accepted for r in reports[1:])


def test_callback_sees_consecutive_iterations_and_false_cancels():
    seen = []

    def callback(report):
        seen.append(report)
        return report.iteration < 2

    result = least_squares(rosenbrock, rosenbrock_jac, ROSENBROCK_X0, callback=callback)
    assert result.status == "cancelled"
    assert result.iterations == 2
    assert [r.iteration for r in seen] == [0, 1, 2]
    first = seen[0]
    assert (first.step_accepted, first.step_norm, first.cost_change,
            first.relative_decrease) == (False, 0.0, 0.0, 0.0)
    assert first.cost == pytest.approx(result.initial_cost)
    assert first.trust_region_radius == 1e4


def test_reports_are_consistent_with_the_result():
    fun, jac, x0 = exp_fit_problem()
    result, reports = run(fun, jac, x0)
    assert [r.iteration for r in reports] == list(range(result.iterations + 1))
    accepted = [r for r in reports if r.step_accepted]
    assert len(accepted) == result.successful_iterations
    for before, after in zip(reports, reports[1:], strict=False):
        if after.step_accepted:
            assert after.cost == pytest.approx(before.cost - after.cost_change, rel=1e-12)
            assert after.relative_decrease > 1e-3
        assert after.wall_time_s >= before.wall_time_s
    assert result.final_cost == pytest.approx(reports[-1].cost)
    assert result.jacobian_time_s >= sum(r.jacobian_time_s for r in reports) * 0.999


class _SpySolver(DenseQRSolver):
    """Records what the driver hands the step solver, with the point it was linearized at
    (unit-test spy)."""

    def __init__(self, points):
        super().__init__()
        self.points = points
        self.calls = []

    def solve(self, jacobian, residual, per_solve):
        self.calls.append((self.points[-1], jacobian.toarray().copy(), per_solve.D.copy()))
        return super().solve(jacobian, residual, per_solve)


class _TrackingEvaluator(CallableEvaluator):
    def __init__(self):
        super().__init__(rosenbrock, rosenbrock_jac, 2)
        self.points = []

    def linearize(self, x):
        self.points.append(x.copy())
        return super().linearize(x)


def test_jacobi_scaling_is_fixed_at_iteration_zero_and_lm_diagonal_follows_ceres():
    evaluator = _TrackingEvaluator()
    spy = _SpySolver(evaluator.points)
    reports = []
    minimize(evaluator, ROSENBROCK_X0, spy, SolverOptions(max_iterations=20), reports.append)
    j0 = rosenbrock_jac(ROSENBROCK_X0)
    scale = 1 / (1 + np.sqrt(np.sum(j0 * j0, axis=0)))
    assert len(evaluator.points) > 3
    for k, (x, j_seen, diagonal) in enumerate(spy.calls):
        np.testing.assert_allclose(j_seen, rosenbrock_jac(x) * scale, rtol=1e-14)
        radius = reports[k].trust_region_radius  # the radius in force when step k+1 is solved
        expected = np.sqrt(np.clip(np.sum(j_seen**2, axis=0), 1e-6, 1e32) / radius)
        np.testing.assert_allclose(diagonal, expected, rtol=1e-12)


def test_step_norm_is_unscaled():
    fun, jac, exact = linear_problem(seed=2)
    result, reports = run(fun, jac, np.zeros(exact.size), initial_trust_region_radius=1e16,
                          max_iterations=1)
    assert reports[1].step_accepted
    assert reports[1].step_norm == pytest.approx(np.linalg.norm(result.x), rel=1e-12)
    assert reports[1].relative_decrease == pytest.approx(1.0, abs=1e-9)


def atan_fun(x):
    return np.arctan(x)


def atan_jac(x):
    return np.array([[1 / (1 + x[0] ** 2)]])


def test_backtracking_accepts_a_shorter_step():
    x0 = np.array([3.0])
    plain, plain_reports = run(atan_fun, atan_jac, x0, max_iterations=1)
    assert not plain_reports[1].step_accepted
    result, reports = run(atan_fun, atan_jac, x0, max_iterations=1, backtracking=True)
    first = reports[1]
    assert first.step_accepted
    full = plain_reports[1].step_norm
    # The full Gauss-Newton-like step overshoots twice: accepted at a quarter of it.
    assert first.step_norm == pytest.approx(full / 4, rel=1e-12)
    assert abs(result.x[0]) < 3.0
    converged, _ = run(atan_fun, atan_jac, x0, backtracking=True)
    assert abs(converged.x[0]) < 1e-6


@pytest.mark.parametrize("solver", ["dense_qr", "lsmr"])
def test_float32_end_to_end(solver):
    reports = []
    result = least_squares(rosenbrock, rosenbrock_jac, ROSENBROCK_X0,
                           SolverOptions(precision="float32"), linear_solver=solver,
                           callback=reports.append)
    assert result.x.dtype == np.float32
    assert result.status in CONVERGED_STATUSES
    np.testing.assert_allclose(result.x, [1.0, 1.0], atol=1e-3)
    assert isinstance(result.final_cost, float) and result.final_cost < 1e-6
    assert all(isinstance(r.cost, float) for r in reports)


def test_non_finite_candidates_are_rejected():
    def fun(x):
        return np.array([np.exp(x[0]) - 1.0, x[0]])

    def jac(x):
        return np.array([[np.exp(x[0])], [1.0]])

    # From x0 = -30 the Gauss-Newton step jumps to ~ +30 ... overflow is possible far out.
    result, reports = run(fun, jac, np.array([-30.0]))
    assert result.status in CONVERGED_STATUSES
    assert abs(result.x[0]) < 1e-6
    assert all(np.isfinite(r.cost_change) and np.isfinite(r.relative_decrease)
               for r in reports)


@pytest.mark.parametrize("solver", ["dense_qr", "lsmr"])
def test_sparse_jacobian_problem(solver):
    import scipy.sparse as sp

    c = np.linspace(1.0, 4.0, 200)

    def fun(x):
        return np.concatenate([x * x - c, 0.1 * (x[1:] - x[:-1])])

    def jac(x):
        n = x.size
        smooth = 0.1 * (sp.eye(n - 1, n, 1) - sp.eye(n - 1, n))
        return sp.vstack([sp.diags(2 * x), smooth]).tocsr()

    options = SolverOptions(function_tolerance=1e-14, eta=1e-6)
    result = least_squares(fun, jac, np.ones(200), options, linear_solver=solver)
    assert result.status in CONVERGED_STATUSES
    gradient = jac(result.x).T @ fun(result.x)
    assert np.max(np.abs(gradient)) < 1e-6
    assert result.final_cost < 0.5 * float(np.sum(fun(np.sqrt(c)) ** 2))
