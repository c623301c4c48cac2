"""The locality renumbering of points (`solver.ordering`) and its round trip through solve."""

from __future__ import annotations

import numpy as np
import pytest

import solver
from solver.bal import BALProblem
from solver.evaluator import BundleAdjustmentEvaluator
from solver.ordering import locality_order
from solver.synthetic import make_synthetic


def _first_cameras(problem: BALProblem) -> np.ndarray:
    first = np.full(problem.num_points, np.iinfo(np.int64).max)
    np.minimum.at(first, problem.point_index, problem.camera_index)
    return first


def _shuffled(problem: BALProblem, seed: int) -> BALProblem:
    """The same problem with its observations listed in a random order."""
    order = np.random.default_rng(seed).permutation(problem.num_observations)
    return BALProblem(problem.cameras, problem.points, problem.camera_index[order],
                      problem.point_index[order], problem.observations[order])


@pytest.mark.parametrize("shuffle", [False, True])
def test_points_sorted_by_first_camera_observations_point_major(shuffle: bool) -> None:
    problem = make_synthetic(30, 2000, observations_per_point=4, seed=2).problem
    if shuffle:
        problem = _shuffled(problem, 1)
    order = locality_order(problem)
    internal = order.apply(problem)
    assert np.all(np.diff(_first_cameras(internal)) >= 0)
    assert np.all(np.diff(internal.point_index) >= 0)
    assert np.array_equal(order.points_to_file(internal.points), problem.points)
    assert np.array_equal(order.points_from_file(problem.points), internal.points)
    # The same observations: each (camera, point, pixel) triple maps to one of the file's.
    file_points = order.points[internal.point_index]
    assert np.array_equal(file_points, problem.point_index[order.observations])
    assert np.array_equal(internal.camera_index, problem.camera_index[order.observations])
    assert np.array_equal(internal.observations, problem.observations[order.observations])
    assert locality_order(internal) is None
    # Same cost, to rounding of the summation order.
    costs = [BundleAdjustmentEvaluator(p, solver.SolverOptions()).cost(
        BundleAdjustmentEvaluator(p, solver.SolverOptions()).x0()) for p in (problem, internal)]
    assert costs[1] == pytest.approx(costs[0], rel=1e-12)


def test_ties_keep_the_file_order_and_sigma_follows() -> None:
    # Points 0..3 first seen by cameras 1, 0, 0, 1: new order 1, 2, 0, 3.
    problem = BALProblem(np.zeros((2, 9)), np.arange(12.0).reshape(4, 3),
                         camera_index=[1, 0, 1, 0, 1], point_index=[0, 1, 1, 2, 3],
                         observations=np.arange(10.0).reshape(5, 2),
                         observation_sigma=[1.0, 2.0, 3.0, 4.0, 5.0])
    order = locality_order(problem)
    assert order.points.tolist() == [1, 2, 0, 3]
    internal = order.apply(problem)
    assert internal.point_index.tolist() == [0, 0, 1, 2, 3]
    assert internal.camera_index.tolist() == [0, 1, 0, 1, 1]
    assert internal.observation_sigma.tolist() == [2.0, 3.0, 4.0, 1.0, 5.0]


def test_solve_returns_points_in_the_files_numbering() -> None:
    """A solve of the file's order and of a shuffled copy end at the same points."""
    problem = make_synthetic(12, 600, observations_per_point=4, seed=4).problem
    options = solver.SolverOptions(linear_solver="cholmod", max_iterations=20)
    snapshots = []
    direct = solver.solve(problem, options, snapshot_every=1,
                          snapshot_callback=lambda i, c, p: snapshots.append(p))
    shuffled = solver.solve(_shuffled(problem, 3), options)
    assert locality_order(problem) is not None
    assert np.array_equal(snapshots[0], problem.points)
    assert shuffled.final_cost == pytest.approx(direct.final_cost, rel=1e-9)
    np.testing.assert_allclose(shuffled.points, direct.points, rtol=1e-6, atol=1e-8)
    np.testing.assert_array_equal(snapshots[-1], direct.points)
    refined = problem.with_solution(direct.cameras, direct.points)
    again = solver.solve(refined, solver.SolverOptions(max_iterations=0))
    assert again.initial_cost == pytest.approx(direct.final_cost, rel=1e-12)
