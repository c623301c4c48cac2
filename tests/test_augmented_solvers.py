"""The augmented-system step solvers, minres and sparse_qr: their steps against a dense
solve of (J^T J + D^2) d = -J^T r, their forcing term and deadline, whole solves against
cholmod's minimum, and their factory keys."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest
import scipy.sparse as sp

import solver
from solver.backends.registry import NUMPY, OPENCL
from solver.errors import SolverError
from solver.jacobian import BAJacobian, MatrixJacobian
from solver.linear.base import FAILURE, SUCCESS, TIME_LIMIT, PerSolveOptions
from solver.linear.factory import make_step_solver, step_solver_class
from solver.linear.minres import MinresSolver
from solver.linear.sparse_qr import SparseQRSolver
from solver.options import SolverOptions
from solver.synthetic import make_synthetic

DATA = Path(__file__).parent / "data"


def ba_step_problem(seed: int = 4, num_cameras: int = 4, num_points: int = 30,
                    num_obs: int = 100) -> tuple[BAJacobian, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    cam = rng.integers(0, num_cameras, num_obs)
    pt = np.concatenate([np.arange(num_points),
                         rng.integers(0, num_points, num_obs - num_points)])
    jac = BAJacobian(rng.standard_normal((num_obs, 2, 9)), rng.standard_normal((num_obs, 2, 3)),
                     cam, pt, num_cameras, num_points)
    return jac, rng.standard_normal(2 * num_obs), rng.uniform(0.1, 1.0, jac.shape[1])


def dense_step(jac: BAJacobian | MatrixJacobian, r: np.ndarray, d: np.ndarray) -> np.ndarray:
    j = jac.to_sparse().toarray() if isinstance(jac, BAJacobian) else jac.toarray()
    return np.linalg.solve(j.T @ j + np.diag(d * d), -j.T @ r)


def relative_error(x: np.ndarray, y: np.ndarray) -> float:
    return float(np.linalg.norm(x - y) / np.linalg.norm(y))


@pytest.mark.parametrize("preconditioner", ["schur", "block_jacobi"])
def test_minres_step_matches_a_dense_solve(preconditioner):
    jac, r, d = ba_step_problem()
    result = MinresSolver(SolverOptions(max_linear_iterations=1000), preconditioner).solve(
        jac, r, PerSolveOptions(d, 1e-13))
    assert result.termination == SUCCESS
    assert relative_error(result.step, dense_step(jac, r, d)) <= 1e-8


def test_minres_on_a_general_sparse_jacobian():
    jac, r, d = ba_step_problem(seed=5)
    matrix = MatrixJacobian(jac.to_sparse())
    result = MinresSolver(SolverOptions(max_linear_iterations=1000)).solve(
        matrix, r, PerSolveOptions(d, 1e-13))
    assert result.termination == SUCCESS
    assert relative_error(result.step, dense_step(matrix, r, d)) <= 1e-8


def test_sparse_qr_step_matches_a_dense_solve_and_keeps_its_analysis():
    jac, r, d = ba_step_problem(seed=6)
    qr = SparseQRSolver()
    for scale in (1.0, 0.1, 3.0):  # new D (and values) each step: one symbolic analysis
        result = qr.solve(jac, r, PerSolveOptions(scale * d))
        assert result.success
        assert relative_error(result.step, dense_step(jac, r, scale * d)) <= 1e-8
    assert qr.symbolic_analyses == 1
    other, r2, d2 = ba_step_problem(seed=7)
    assert relative_error(qr.solve(other, r2, PerSolveOptions(d2)).step,
                          dense_step(other, r2, d2)) <= 1e-8
    assert qr.symbolic_analyses == 2


def test_sparse_qr_on_a_general_sparse_jacobian():
    jac, r, d = ba_step_problem(seed=8)
    matrix = MatrixJacobian(sp.csr_matrix(jac.to_sparse()))
    result = SparseQRSolver().solve(matrix, r, PerSolveOptions(d))
    assert relative_error(result.step, dense_step(matrix, r, d)) <= 1e-8


def test_float32_steps_stay_float32():
    jac, r, d = ba_step_problem(seed=9)
    exact = dense_step(jac, r, d)
    j32 = BAJacobian(jac.camera_blocks.astype(np.float32), jac.point_blocks.astype(np.float32),
                     jac.camera_index, jac.point_index, jac.num_cameras, jac.num_points)
    for step_solver in (MinresSolver(SolverOptions(max_linear_iterations=1000)),
                        SparseQRSolver()):
        result = step_solver.solve(j32, r.astype(np.float32),
                                   PerSolveOptions(d.astype(np.float32), 1e-6))
        assert result.step.dtype == np.float32
        assert relative_error(result.step.astype(np.float64), exact) <= 1e-4


@pytest.mark.parametrize("eta", [0.1, 1e-3])
def test_minres_stops_at_the_forcing_term(eta):
    jac, r, d = ba_step_problem(seed=10, num_cameras=6, num_points=80, num_obs=300)
    d = d * 1e-2
    loose = MinresSolver(SolverOptions()).solve(jac, r, PerSolveOptions(d, eta))
    assert loose.termination == SUCCESS and loose.relative_residual <= eta
    tight = MinresSolver(SolverOptions()).solve(jac, r, PerSolveOptions(d, eta / 100))
    assert tight.iterations > loose.iterations


def test_minres_respects_the_iteration_cap():
    jac, r, d = ba_step_problem(seed=11)
    result = MinresSolver(SolverOptions(max_linear_iterations=3)).solve(
        jac, r, PerSolveOptions(d * 1e-3, 1e-14))
    assert result.iterations == 3 and result.success
    assert "reached 3 iterations" in result.message


def test_minres_stops_at_the_deadline():
    jac, r, d = ba_step_problem(seed=12)
    result = MinresSolver(SolverOptions(max_linear_iterations=1000)).solve(
        jac, r, PerSolveOptions(d * 1e-3, 1e-14, deadline=time.perf_counter()))
    assert result.termination == TIME_LIMIT and result.iterations == 1
    assert "time limit" in result.message


def test_minres_reports_a_block_that_is_not_positive_definite():
    jac, r, d = ba_step_problem(seed=13)
    jac.point_blocks[jac.point_index == 0] = 0.0
    d[jac.num_camera_params:jac.num_camera_params + 3] = 0.0
    result = MinresSolver(SolverOptions()).solve(jac, r, PerSolveOptions(d))
    assert result.termination == FAILURE and "not positive definite" in result.message


def test_a_solve_past_its_wall_time_stops_with_each_solver():
    problem = make_synthetic(6, 200, observations_per_point=3, seed=2).problem
    for name in ("minres", "sparse_qr"):
        summary = solver.solve(problem, SolverOptions(linear_solver=name, max_wall_time_s=1e-9))
        assert summary.status == "max_wall_time", name


def _cholmod_minimum(problem) -> float:
    tight = SolverOptions(linear_solver="cholmod", function_tolerance=1e-14,
                          gradient_tolerance=1e-16, parameter_tolerance=1e-14,
                          max_iterations=200)
    return solver.solve(problem, tight).final_cost


@pytest.mark.parametrize("name", ["minres", "sparse_qr"])
@pytest.mark.parametrize("source", ["synthetic", "dubrovnik-3-7"])
def test_solves_reach_cholmods_minimum(name, source):
    if source == "synthetic":
        problem = make_synthetic(10, 400, observations_per_point=4, seed=3).problem
    else:
        problem = solver.read_bal(DATA / "fixture-gtsam-dubrovnik-3-7-pre.txt.bz2")
    best = _cholmod_minimum(problem)
    tight = SolverOptions(linear_solver=name, function_tolerance=1e-14,
                          gradient_tolerance=1e-16, parameter_tolerance=1e-14,
                          max_iterations=200, eta=1e-6)
    summary = solver.solve(problem, tight)
    assert summary.linear_solver == name
    assert summary.final_cost <= best * (1 + 1e-8) + 1e-20
    if source == "synthetic":  # the fixture's minimum is 0: no ratio to reach in float32
        float32 = solver.solve(problem, SolverOptions(linear_solver=name, precision="float32"))
        assert float32.final_cost <= best * 1.001


@pytest.mark.parametrize("name", ["minres", "sparse_qr"])
@pytest.mark.parametrize("precision", ["float64", "float32", "mixed"])
def test_factory_builds_them_on_the_cpu(name, precision):
    built = make_step_solver(SolverOptions(linear_solver=name, cpu_kernels="numpy"),
                             None, precision)
    assert built.name == name
    assert step_solver_class(name, NUMPY, precision) is type(built)


def test_sparse_qr_does_not_run_on_an_opencl_device():
    with pytest.raises(SolverError, match="runs only linear_solver='minres', 'pcg', not "
                       "'sparse_qr'"):
        step_solver_class("sparse_qr", OPENCL, "float64")
