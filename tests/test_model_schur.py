"""The shared-intrinsics step (`ModelSchurSolver` over `solver.linear.model_pairs`): its
compiled pair sums against the numpy reference, and its steps against the dense normal
equations, on models with one camera model and with several (padded camera blocks)."""

from __future__ import annotations

import numpy as np
import pytest

import solver
from solver.linear import model_pairs
from solver.linear.base import PerSolveOptions
from solver.linear.model_pairs import pair_sums_reference
from solver.linear.model_schur import ModelSchurSolver
from solver.model_problem import ModelEvaluator, ModelJacobian, ModelProblem
from solver.synthetic import synthetic_model


def test_pair_sums_reference_matches_a_loop():
    rng = np.random.default_rng(4)
    items, pairs, targets = 50, 400, 17
    left = rng.integers(0, items, pairs)
    right = rng.integers(0, items, pairs)
    target = np.sort(rng.integers(0, targets, pairs))
    ptr = np.r_[0, np.cumsum(np.bincount(target, minlength=targets))].astype(np.int64)
    x = rng.standard_normal((items, 3, 11))
    start = rng.standard_normal((targets, 11, 11))
    by_hand = start.copy()
    for p in range(pairs):
        by_hand[target[p]] -= x[left[p]].T @ x[right[p]]
    pair_sums_reference(left, right, ptr, x, start, -1.0)
    np.testing.assert_allclose(start, by_hand, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("dense", [True, False], ids=["dense", "cholmod"])
@pytest.mark.parametrize("rank_max", [model_pairs.RANK_MAX_ENTRIES, 0], ids=["mark", "sort"])
def test_compiled_reduced_system_matches_the_reference(dense, rank_max, monkeypatch):
    """The fused kernel on two threads' parts against the numpy pair sums and scatter, on
    camera blocks of two widths (OPENCV and SIMPLE_RADIAL images)."""
    monkeypatch.setattr(model_pairs, "RANK_MAX_ENTRIES", rank_max)
    _, problem = synthetic_model(images=10, points=200)
    evaluator = ModelEvaluator(problem)
    _, r, jac = evaluator.linearize(evaluator.x0())
    diagonal = np.linspace(0.5, 1.5, jac.nc)
    got = []
    for compiled in (False, True):
        pairs = model_pairs.ModelPairs(jac.camera_side, problem.point_index,
                                       problem.num_points, dense, compiled, threads=2)
        assert not pairs.uniform and pairs.width == 6 + 8
        jc = pairs.camera_blocks(jac.camera_side.data)
        rows = np.random.default_rng(2).standard_normal((problem.num_observations, 2, 3))
        got.append(pairs.reduced(jc, rows, diagonal))
    # Entrywise, relative to S's largest entry: the sums run in another order.
    np.testing.assert_allclose(got[1], got[0], rtol=0, atol=1e-12 * np.abs(got[0]).max())
    if dense:
        a = jac.camera_side.toarray()
        expected = np.tril(a.T @ a + np.diag(diagonal))
        without_points = pairs.reduced(jc, np.zeros_like(rows), diagonal)
        np.testing.assert_allclose(np.tril(without_points), expected, rtol=0,
                                   atol=1e-12 * np.abs(expected).max())


@pytest.mark.parametrize("dense", [True, False], ids=["dense", "cholmod"])
def test_compiled_scatter_matches_the_reference(dense):
    """Where each block entry goes in S and its weight: the kernel against numpy, entry
    for entry (two camera widths, images sharing a camera in off-diagonal blocks)."""
    _, problem = synthetic_model(images=10, points=200)
    _, _, jac = ModelEvaluator(problem).linearize(ModelEvaluator(problem).x0())
    built = [model_pairs.ModelPairs(jac.camera_side, problem.point_index, problem.num_points,
                                    dense, compiled, threads=1) for compiled in (False, True)]
    reference, compiled = built
    assert np.array_equal(compiled.weight, reference.weight)
    assert np.array_equal(compiled.dest, reference.dest)
    assert set(np.unique(reference.weight)) == {0, 1, 2}
    if not dense:
        assert np.array_equal(compiled.indptr, reference.indptr)
        assert np.array_equal(compiled.indices, reference.indices)


def test_compiled_jacobian_products_match_numpy():
    """The shared path's column norms, column scaling and padded camera blocks: kernels
    against numpy on camera blocks of two widths."""
    _, problem = synthetic_model(images=10, points=200)
    evaluator = ModelEvaluator(problem, solver.SolverOptions(cpu_kernels="numpy"))
    one = evaluator.linearize(evaluator.x0())[2]
    jacobians = [ModelJacobian(one.camera_side.copy(), one.points.copy(), compiled)
                 for compiled in (False, True)]
    reference, fast = jacobians
    assert fast.compiled and not reference.compiled
    norms = reference.column_norms_sq()
    np.testing.assert_allclose(fast.column_norms_sq(), norms, rtol=1e-12)
    a = reference.camera_side.toarray()
    assert np.allclose(norms[:reference.nc], (a * a).sum(axis=0), rtol=1e-12)
    scale = np.random.default_rng(3).uniform(0.5, 2.0, len(norms))
    for jac in jacobians:
        jac.scale_columns(scale)
    np.testing.assert_allclose(fast.toarray(), reference.toarray(), rtol=1e-12, atol=0)
    blocks = []
    for compiled, jac in zip((False, True), jacobians, strict=True):
        pairs = model_pairs.ModelPairs(jac.camera_side, problem.point_index,
                                       problem.num_points, True, compiled, threads=1)
        assert not pairs.uniform
        blocks.append(pairs.camera_blocks(jac.camera_side.data))
    np.testing.assert_allclose(blocks[1], blocks[0], rtol=1e-12, atol=0)


def one_model_problem(images: int = 9, points: int = 150) -> ModelProblem:
    """Every image on one SIMPLE_RADIAL camera: camera blocks all of one width."""
    _, start = synthetic_model(images=images, points=points)
    cams = [start.cameras[1]]
    return ModelProblem(cams, start.poses, np.zeros(images, dtype=int), start.points,
                        start.image_index, start.point_index, start.observations)


def dense_step(evaluator: ModelEvaluator, x: np.ndarray, d: np.ndarray) -> np.ndarray:
    _, r, jac = evaluator.linearize(x)
    j = jac.toarray()
    return np.linalg.solve(j.T @ j + np.diag(d * d), -j.T @ r)


@pytest.mark.parametrize("linear_solver", ["dense_schur", "cholmod"])
@pytest.mark.parametrize("cpu_kernels", ["numpy", "compiled"])
@pytest.mark.parametrize("shape", ["two camera models", "one camera model"])
def test_steps_match_the_dense_normal_equations(linear_solver, cpu_kernels, shape):
    problem = (synthetic_model(images=9, points=150)[1] if shape == "two camera models"
               else one_model_problem())
    options = solver.SolverOptions(linear_solver=linear_solver, cpu_kernels=cpu_kernels)
    evaluator = ModelEvaluator(problem, options)
    x = evaluator.x0()
    _, r, jac = evaluator.linearize(x)
    d = np.random.default_rng(1).uniform(0.1, 2.0, jac.shape[1])
    step_solver = ModelSchurSolver(problem.num_camera_parameters, problem.point_index,
                                   problem.num_points, options)
    assert step_solver.name == linear_solver
    got = step_solver.solve(jac, r, PerSolveOptions(D=d)).step
    np.testing.assert_allclose(got, dense_step(evaluator, x, d), rtol=1e-9, atol=1e-11)
    again = step_solver.solve(*evaluator.linearize(x)[2:0:-1], PerSolveOptions(D=d)).step
    np.testing.assert_array_equal(again, got)


def test_compiled_and_numpy_solves_agree_to_1e12():
    _, start = synthetic_model(images=12, points=300)
    summaries = [solver.model_problem.solve_model(start, solver.SolverOptions(
        cpu_kernels=kernels, max_iterations=8)) for kernels in ("numpy", "compiled")]
    numpy_run, compiled_run = summaries
    assert compiled_run.iterations == numpy_run.iterations
    assert compiled_run.final_cost == pytest.approx(numpy_run.final_cost, rel=1e-12)
    np.testing.assert_allclose(compiled_run.points, numpy_run.points, rtol=0, atol=1e-9)


def test_pairs_made_in_small_chunks_are_the_same(monkeypatch):
    """Every ordered pair of one point's observations with the first's image >= the
    second's, however many pairs are made at a time."""
    rng = np.random.default_rng(8)
    point_index = rng.integers(0, 40, 300)
    image = rng.integers(0, 12, 300)
    whole = model_pairs._lower_pairs(point_index, 40, image)
    monkeypatch.setattr(model_pairs, "PAIR_CHUNK", 7)
    chunked = model_pairs._lower_pairs(point_index, 40, image)
    expected = {(a, b) for a in range(300) for b in range(300)
                if point_index[a] == point_index[b] and image[a] >= image[b]}
    for left, right in (whole, chunked):
        assert len(left) == len(expected)
        assert set(zip(left.tolist(), right.tolist(), strict=True)) == expected


@pytest.mark.parametrize("cpu_kernels", ["numpy", "compiled"])
def test_a_point_seen_twice_by_one_image_steps_as_the_normal_equations(cpu_kernels):
    """Two observations of one point in one image (a COLMAP track may hold two keypoints
    of an image): their pair falls in that image's diagonal block, in both orders."""
    _, start = synthetic_model(images=9, points=150)
    twice = np.flatnonzero(start.point_index < 20)[::6]
    problem = ModelProblem(
        start.cameras, start.poses, start.image_camera, start.points,
        np.r_[start.image_index, start.image_index[twice]],
        np.r_[start.point_index, start.point_index[twice]],
        np.r_[start.observations, start.observations[twice] + 0.7])
    options = solver.SolverOptions(linear_solver="dense_schur", cpu_kernels=cpu_kernels)
    evaluator = ModelEvaluator(problem, options)
    x = evaluator.x0()
    _, r, jac = evaluator.linearize(x)
    d = np.full(jac.shape[1], 0.3)
    step_solver = ModelSchurSolver(problem.num_camera_parameters, problem.point_index,
                                   problem.num_points, options)
    got = step_solver.solve(jac, r, PerSolveOptions(D=d)).step
    np.testing.assert_allclose(got, dense_step(evaluator, x, d), rtol=1e-9, atol=1e-11)


@pytest.mark.parametrize("min_fill, expected", [(0.5, "dense_schur"), (1.01, "cholmod")])
def test_auto_picks_dense_for_a_full_reduced_system(min_fill, expected, monkeypatch):
    """Past the dense limit, auto decides at the first step from S's fill (every pair of
    these 9 images shares points, so S is full)."""
    from solver.linear import model_schur

    monkeypatch.setattr(model_schur, "AUTO_DENSE_MAX_PARAMETERS", 10)
    monkeypatch.setattr(model_schur, "AUTO_DENSE_MIN_FILL", min_fill)
    problem = synthetic_model(images=9, points=150)[1]
    evaluator = ModelEvaluator(problem)
    x = evaluator.x0()
    _, r, jac = evaluator.linearize(x)
    step_solver = ModelSchurSolver(problem.num_camera_parameters, problem.point_index,
                                   problem.num_points)
    assert step_solver.name == "cholmod"
    d = np.full(jac.shape[1], 0.5)
    got = step_solver.solve(jac, r, PerSolveOptions(D=d)).step
    assert step_solver.name == expected
    np.testing.assert_allclose(got, dense_step(evaluator, x, d), rtol=1e-9, atol=1e-11)
