"""End-to-end solves through `solver.solve`: minima against Ceres' and step-solver agreement."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

import solver
from solver.synthetic import make_synthetic

DATA = Path(__file__).parent / "data"
LADYBUG = DATA / "ladybug-problem-49-7776-pre.txt.bz2"
TRAFALGAR = DATA / "trafalgar-problem-21-11315-pre.txt.bz2"
# Minima Ceres reaches on these problems (shared/DESIGN.md, Ceres 2.1 bundle_adjuster).
CERES_MINIMUM = {LADYBUG.name: 1.334424e4, TRAFALGAR.name: 3.037864e4}


@pytest.fixture(scope="module")
def real_problems() -> dict[str, solver.BALProblem]:
    return {path.name: solver.read_bal(path) for path in (LADYBUG, TRAFALGAR)}


@pytest.mark.parametrize("name", [LADYBUG.name, TRAFALGAR.name])
@pytest.mark.parametrize("linear_solver,max_iterations", [
    ("cholmod", 50), ("dense_schur", 50), ("pcg", 50), ("lsmr", 100)])
def test_reaches_ceres_minimum(real_problems, name, linear_solver, max_iterations):
    options = solver.SolverOptions(linear_solver=linear_solver, max_iterations=max_iterations)
    summary = solver.solve(real_problems[name], options)
    assert summary.linear_solver == linear_solver
    assert summary.status != "failure", summary.message
    assert abs(summary.final_cost - CERES_MINIMUM[name]) <= 1e-4 * CERES_MINIMUM[name], (
        summary.final_cost, summary.status, summary.iterations)


def test_step_solvers_agree_on_synthetic_optimum():
    synthetic = make_synthetic(12, 400, observations_per_point=4, noise_px=0.5, seed=3)
    tight = dict(function_tolerance=1e-14, parameter_tolerance=1e-14, gradient_tolerance=1e-12,
                 max_iterations=200, eta=1e-8, max_linear_iterations=2000)
    costs = {}
    for name in ("cholmod", "dense_schur", "pcg", "lsmr", "dense_qr"):
        summary = solver.solve(synthetic.problem,
                               solver.SolverOptions(linear_solver=name, **tight))
        assert summary.status != "failure", (name, summary.message)
        costs[name] = summary.final_cost
    reference = costs["cholmod"]
    # The noise-only optimum: about 0.5 * sigma^2 * (2 nobs - nparams).
    dof = 2 * synthetic.problem.num_observations - 9 * 12 - 3 * 400
    assert 0.3 * 0.125 * dof < reference < 3 * 0.125 * dof
    for name, cost in costs.items():
        assert abs(cost - reference) <= 1e-6 * reference, (name, costs)


def test_summary_statistics_and_solution(real_problems):
    problem = real_problems[TRAFALGAR.name]
    summary = solver.solve(problem, solver.SolverOptions(max_iterations=10))
    assert summary.initial_cost == pytest.approx(4.413239e6, rel=1e-6)
    assert summary.cameras.shape == (21, 9) and summary.points.shape == (11315, 3)
    assert summary.iterations <= 10
    assert summary.degrees_of_freedom == 2 * 36455 - 9 * 21 - 3 * 11315
    # With unit sigma and the trivial loss, chi2 is twice the cost and RMS follows from it.
    assert summary.chi2 == pytest.approx(2 * summary.final_cost, rel=1e-9)
    assert summary.rms_reprojection_error_px == pytest.approx(
        np.sqrt(2 * summary.final_cost / problem.num_observations), rel=1e-9)
    refined = problem.with_solution(summary.cameras, summary.points)
    again = solver.solve(refined, solver.SolverOptions(max_iterations=0))
    assert again.initial_cost == pytest.approx(summary.final_cost, rel=1e-12)


def test_float32_end_to_end(real_problems):
    problem = real_problems[LADYBUG.name]
    summary = solver.solve(problem, solver.SolverOptions(precision="float32", max_iterations=30))
    assert summary.precision == "float32"
    assert summary.points.dtype == np.float64  # unpacked solution is always float64
    assert abs(summary.final_cost - CERES_MINIMUM[LADYBUG.name]) < 1e-3 * summary.final_cost


def test_callback_sees_every_iteration_and_can_cancel(real_problems):
    seen: list[solver.IterationReport] = []

    def stop_after_three(report: solver.IterationReport) -> bool:
        seen.append(report)
        return report.iteration < 3

    summary = solver.solve(real_problems[LADYBUG.name], None, stop_after_three)
    assert summary.status == "cancelled"
    assert [r.iteration for r in seen] == [0, 1, 2, 3]
    assert seen[0].cost == pytest.approx(8.509125e5, rel=1e-6)
    assert summary.final_cost == pytest.approx(seen[-1].cost, rel=1e-12)


def test_snapshots_carry_current_points(real_problems):
    snapshots = []
    solver.solve(real_problems[TRAFALGAR.name], solver.SolverOptions(max_iterations=4),
                 snapshot_every=2,
                 snapshot_callback=lambda i, cams, pts: snapshots.append((i, pts.copy())))
    assert [i for i, _ in snapshots] == [0, 2, 4]
    assert np.array_equal(snapshots[0][1], real_problems[TRAFALGAR.name].points)
    assert not np.array_equal(snapshots[1][1], snapshots[0][1])


def test_robust_loss_counts_outliers():
    # Robust models are applied near a solution (as after a first plain solve): start close.
    synthetic = make_synthetic(10, 300, observations_per_point=4, noise_px=0.5,
                               outlier_fraction=0.05, outlier_px=40.0, seed=5,
                               camera_noise=1e-4, point_noise=1e-4)
    summary = solver.solve(synthetic.problem, solver.SolverOptions(
        loss="two_gaussian", observation_sigma_px=0.5, max_iterations=100))
    injected = int(synthetic.outlier_mask.sum())
    nobs = synthetic.problem.num_observations
    # Every injected outlier is flagged; inliers past the 99 % chi2 cutoff add about 1 %.
    assert injected <= summary.num_outliers <= injected + 0.03 * nobs
    plain = solver.solve(synthetic.problem, solver.SolverOptions(
        observation_sigma_px=0.5, max_iterations=100))
    assert plain.num_outliers == 0


@pytest.mark.parametrize("precision", ["float64", "mixed"])
def test_max_wall_time_stops_a_long_cg_inside_the_step(precision: str) -> None:
    """CG forced to run 10^5 iterations per step (~100 s here) stops at the solve's time
    limit inside the first step, and the solve ends there with a better cost."""
    problem = solver.read_bal(LADYBUG)
    options = solver.SolverOptions(linear_solver="pcg", precision=precision,
                                   max_wall_time_s=0.5, min_linear_iterations=100_000,
                                   max_linear_iterations=100_000)
    summary = solver.solve(problem, options)
    assert summary.status == "max_wall_time"
    assert summary.wall_time_s < 10.0
    assert summary.final_cost < summary.initial_cost


def test_max_wall_time_stops_lsmr_inside_the_step() -> None:
    """LSMR asked for an unreachable residual (it runs to machine precision: ~10 s here)
    stops at the solve's time limit inside the first step; the step is lost, so the solve
    ends at its start."""
    problem = make_synthetic(100, 60000, observations_per_point=6, seed=1).problem
    options = solver.SolverOptions(linear_solver="lsmr", max_wall_time_s=0.5, eta=1e-30,
                                   max_linear_iterations=100_000)
    reports = []
    summary = solver.solve(problem, options, reports.append)
    assert summary.status == "max_wall_time"
    assert summary.wall_time_s < 10.0
    assert summary.final_cost == summary.initial_cost
    assert [r.step_accepted for r in reports] == [False, False]


@pytest.mark.parametrize("linear_solver", ["dense_schur", "pcg"])
def test_a_solve_resumed_from_an_iterate_goes_on_as_the_uninterrupted_one(real_problems,
                                                                           linear_solver):
    """resume_from keeps the Jacobi scaling of the problem's start: with the iterate's
    trust-region radius the resumed run retraces the uninterrupted one. Restarting the
    problem at that iterate (scaling recomputed there) changes pcg's inexact steps; an
    exact step with diag(J^T J) damping does not depend on column scaling."""
    from dataclasses import replace

    problem = real_problems[LADYBUG.name]
    options = solver.SolverOptions(linear_solver=linear_solver, max_iterations=8)
    reports, snapshots = [], {}
    direct = solver.solve(problem, options, reports.append, snapshot_every=1,
                          snapshot_callback=lambda i, c, p: snapshots.__setitem__(i, (c, p)))
    rest = options.model_copy(update={
        "max_iterations": 4, "initial_trust_region_radius": reports[4].trust_region_radius})
    resumed = solver.solve(problem, rest, resume_from=snapshots[4])
    assert resumed.initial_cost == pytest.approx(reports[4].cost, rel=1e-12)
    assert resumed.final_cost == pytest.approx(direct.final_cost, rel=1e-10)
    restarted = solver.solve(replace(problem, cameras=snapshots[4][0],
                                     points=snapshots[4][1]), rest)
    if linear_solver == "pcg":
        assert abs(restarted.final_cost / direct.final_cost - 1) > 1e-8
    with pytest.raises(ValueError, match="resume_from does not match"):
        solver.solve(problem, rest, resume_from=(snapshots[4][0][:2], snapshots[4][1]))
