"""Camera models with shared intrinsics: Jacobians, ModelProblem, its solve and COLMAP I/O."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

import solver
from solver.camera_models import CAMERA_MODELS, camera_model, project, project_jacobian
from solver.colmap_format import (
    ColmapCamera,
    ColmapFormatError,
    ColmapModel,
    read_model,
    write_model,
)
from solver.colmap_model import colmap_to_model, model_to_colmap
from solver.errors import SolverError
from solver.model_problem import ModelEvaluator, ModelProblem, fixed_mask, solve_model
from solver.synthetic import synthetic_model

PARAMS = {
    "SIMPLE_PINHOLE": [500.0, 320.0, 240.0],
    "PINHOLE": [510.0, 490.0, 320.0, 240.0],
    "SIMPLE_RADIAL": [500.0, 320.0, 240.0, -0.08],
    "RADIAL": [500.0, 320.0, 240.0, -0.08, 0.02],
    "OPENCV": [510.0, 490.0, 320.0, 240.0, -0.08, 0.02, 0.003, -0.002],
}


def _relative_error(analytic: np.ndarray, numeric: np.ndarray) -> float:
    return float(np.max(np.abs(analytic - numeric)) / np.max(np.abs(numeric)))


@pytest.mark.parametrize("name", list(CAMERA_MODELS))
def test_model_jacobians_match_finite_differences(name):
    rng = np.random.default_rng(1)
    model = camera_model(name)
    n = 200
    params = np.tile(PARAMS[name], (n, 1)) * (1 + 0.05 * rng.standard_normal((n, model.num_params)))
    pc = np.column_stack([rng.uniform(-1, 1, (n, 2)), rng.uniform(2, 5, n)])
    _, j_point, j_params = project_jacobian(model, params, pc)
    for which, base, analytic in (("point", pc, j_point), ("params", params, j_params)):
        for col in range(base.shape[1]):
            h = 1e-6 * np.maximum(1.0, np.abs(base[:, col]))
            plus, minus = base.copy(), base.copy()
            plus[:, col] += h
            minus[:, col] -= h
            args = (params, plus) if which == "point" else (plus, pc)
            args_m = (params, minus) if which == "point" else (minus, pc)
            numeric = (project(model, *args) - project(model, *args_m)) / (2 * h[:, None])
            assert _relative_error(analytic[:, :, col], numeric) < 1e-6, (which, col)


def test_projection_is_colmaps_opencv_formula():
    p = PARAMS["OPENCV"]
    fx, fy, cx, cy, k1, k2, p1, p2 = p
    x, y = 0.3 / 2.0, -0.2 / 2.0
    r2 = x * x + y * y
    radial = k1 * r2 + k2 * r2 * r2
    du = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    dv = y * radial + 2 * p2 * x * y + p1 * (r2 + 2 * y * y)
    expected = [fx * (x + du) + cx, fy * (y + dv) + cy]
    got = project(camera_model("OPENCV"), np.array([p]), np.array([[0.3, -0.2, 2.0]]))
    np.testing.assert_allclose(got[0], expected, rtol=1e-15)


def test_unknown_model_and_wrong_parameter_count_are_clear_errors():
    with pytest.raises(SolverError, match="FOV is not supported"):
        camera_model("FOV")
    with pytest.raises(SolverError, match="RADIAL takes 5 parameters"):
        ModelProblem([("RADIAL", [1.0, 2.0])], np.zeros((1, 6)), [0], np.zeros((0, 3)),
                     [], [], np.zeros((0, 2)))


def test_evaluator_jacobian_matches_finite_differences():
    _, start = synthetic_model(images=6, points=30)
    evaluator = ModelEvaluator(start)
    x = start.x0()
    _, _, jacobian = evaluator.linearize(x)
    dense = jacobian.toarray()
    for col in range(start.num_parameters):
        h = 1e-6 * max(1.0, abs(x[col]))
        e = np.zeros_like(x)
        e[col] = h
        numeric = (evaluator.residuals(x + e) - evaluator.residuals(x - e)).ravel() / (2 * h)
        if np.max(np.abs(numeric)) > 0:
            assert _relative_error(dense[:, col], numeric) < 1e-6, col


@pytest.mark.parametrize("linear_solver", ["dense_schur", "cholmod"])
def test_shared_intrinsics_come_back_to_the_noise_level(linear_solver):
    truth, start = synthetic_model()
    options = solver.SolverOptions(linear_solver=linear_solver, max_iterations=100,
                                   fixed_cameras=(0,), refine_principal_point=True)
    truth_cost = ModelEvaluator(truth).cost(truth.x0())
    summary = solve_model(start, options)
    assert summary.converged, summary.message
    assert summary.linear_solver == linear_solver
    assert summary.initial_cost > 100 * truth_cost
    # The noise level: the truth's cost is 0.5 sigma^2 (2 nobs); the optimum's, with the
    # free parameters fitted away, 0.5 sigma^2 (2 nobs - free parameters).
    assert summary.final_cost <= truth_cost
    expected = 0.5 * 0.5**2 * summary.degrees_of_freedom
    assert summary.final_cost == pytest.approx(expected, rel=0.1)
    assert summary.rms_reprojection_error_px < 0.6
    refined = summary.problem
    assert len(refined.cameras) == 2 and [c for c, _ in refined.cameras] == [
        "OPENCV", "SIMPLE_RADIAL"]
    np.testing.assert_allclose(refined.cameras[0][1][:2], PARAMS["OPENCV"][:2], rtol=2e-3)
    np.testing.assert_allclose(refined.cameras[1][1][0], PARAMS["SIMPLE_RADIAL"][0], rtol=2e-3)
    np.testing.assert_array_equal(refined.poses[0], start.poses[0])


def test_fixed_intrinsics_and_points_do_not_move_bit_for_bit():
    _, start = synthetic_model(images=10, points=120)
    options = solver.SolverOptions(max_iterations=10, fixed_points=(3, 7), fixed_cameras=(1,),
                                   refine_focal_length=False)
    summary = solve_model(start, options, fixed_intrinsics=(1,))
    refined = summary.problem
    assert summary.final_cost < summary.initial_cost
    np.testing.assert_array_equal(refined.cameras[1][1], start.cameras[1][1])
    opencv, original = refined.cameras[0][1], start.cameras[0][1]
    np.testing.assert_array_equal(opencv[:4], original[:4])  # focal; principal point default
    assert not np.array_equal(opencv[4:], original[4:])
    np.testing.assert_array_equal(refined.points[[3, 7]], start.points[[3, 7]])
    np.testing.assert_array_equal(refined.poses[1], start.poses[1])
    assert not np.array_equal(refined.poses[2], start.poses[2])
    with pytest.raises(SolverError, match="fixed_cameras: index 10 is out of range"):
        solve_model(start, solver.SolverOptions(fixed_cameras=(10,)))


@pytest.mark.parametrize("update, message", [
    ({"device": "opencl"}, "device='opencl' does not run"),
    ({"precision": "float32"}, "precision='float32' does not run"),
    ({"linear_solver": "pcg"}, "linear_solver='pcg' does not run"),
])
def test_backends_without_these_models_are_clear_errors(update, message):
    _, start = synthetic_model(images=6, points=20)
    with pytest.raises(SolverError, match=message):
        solve_model(start, solver.SolverOptions(**update))


def test_bal_problem_as_one_radial_camera_per_image_agrees_with_the_bal_path():
    problem = solver.read_bal("tests/data/trafalgar-problem-21-11315-pre.txt.bz2")
    mapped = ModelProblem.from_bal(problem)
    options = solver.SolverOptions(cpu_kernels="numpy", linear_solver="dense_schur",
                                   max_iterations=100, function_tolerance=1e-14,
                                   parameter_tolerance=1e-14)
    bal = solver.solve(problem, options)
    model = solve_model(mapped, options)
    assert model.initial_cost == pytest.approx(bal.initial_cost, rel=1e-12)
    assert bal.converged and model.converged
    assert model.final_cost == pytest.approx(bal.final_cost, rel=1e-8)
    np.testing.assert_allclose(mapped.to_bal_cameras(), problem.cameras, rtol=0, atol=1e-13)


def _shared_colmap(truth: ModelProblem, start: ModelProblem) -> ColmapModel:
    from solver.colmap_convert import angle_axis_to_quaternion
    from solver.colmap_format import ColmapImage, ColmapPoint

    cameras = {c + 1: ColmapCamera(c + 1, name, 640, 480, p.copy())
               for c, (name, p) in enumerate(start.cameras)}
    q = angle_axis_to_quaternion(start.poses[:, :3])
    keypoints = [[] for _ in range(start.num_images)]
    tracks = [([], []) for _ in range(start.num_points)]
    for k, (i, j) in enumerate(zip(start.image_index, start.point_index, strict=True)):
        tracks[j][0].append(i + 1)
        tracks[j][1].append(len(keypoints[i]))
        keypoints[i].append((start.observations[k], j + 1))
    images = {}
    for i in range(start.num_images):
        xys = np.array([kp[0] for kp in keypoints[i]]).reshape(-1, 2)
        ids = np.array([kp[1] for kp in keypoints[i]], dtype=np.int64)
        images[i + 1] = ColmapImage(i + 1, q[i], start.poses[i, 3:].copy(),
                                    int(start.image_camera[i]) + 1, f"im{i}.png", xys, ids)
    points = {j + 1: ColmapPoint(j + 1, start.points[j].copy(), np.array([1, 2, 3], np.uint8),
                                 0.0, np.array(tracks[j][0], dtype=np.int64),
                                 np.array(tracks[j][1], dtype=np.int64))
              for j in range(start.num_points)}
    return ColmapModel(cameras, images, points, "text")


@pytest.mark.parametrize("fmt", ["text", "binary"])
def test_colmap_model_solves_with_shared_cameras_kept_shared(tmp_path, fmt):
    truth, start = synthetic_model(images=12, points=200)
    write_model(_shared_colmap(truth, start), tmp_path / "in", fmt)
    problem, mapping = colmap_to_model(read_model(tmp_path / "in"))
    assert problem.num_cameras == 2 and problem.num_images == 12
    np.testing.assert_allclose(problem.x0(), start.x0(), rtol=0, atol=1e-12)
    assert ModelEvaluator(problem).cost(problem.x0()) == pytest.approx(
        ModelEvaluator(start).cost(start.x0()), rel=1e-10)
    # Nothing solved: written back bit for bit.
    unchanged = model_to_colmap(mapping, problem)
    write_model(unchanged, tmp_path / "same", fmt)
    for name in ("cameras", "images"):
        suffix = ".txt" if fmt == "text" else ".bin"
        assert (tmp_path / "same" / (name + suffix)).read_bytes() == (
            tmp_path / "in" / (name + suffix)).read_bytes()
    summary = solve_model(problem, solver.SolverOptions(max_iterations=50, fixed_cameras=(0,)))
    assert summary.converged
    write_model(model_to_colmap(mapping, summary.problem), tmp_path / "out", fmt)
    back = read_model(tmp_path / "out")
    assert sorted(back.cameras) == [1, 2]
    assert [im.camera_id for im in back.images.values()] == [i % 2 + 1 for i in range(12)]
    again, _ = colmap_to_model(back)
    assert ModelEvaluator(again).cost(again.x0()) == pytest.approx(summary.final_cost,
                                                                    rel=1e-9)


def test_unsupported_colmap_camera_is_a_clear_error():
    truth, start = synthetic_model(images=6, points=20)
    model = _shared_colmap(truth, start)
    model.cameras[2] = ColmapCamera(2, "FOV", 640, 480, np.array([500.0, 320, 240, 0.1]))
    with pytest.raises(ColmapFormatError, match="camera 2 has camera model FOV"):
        colmap_to_model(model)


def test_fixing_every_image_of_a_camera_holds_its_intrinsics():
    problem = solver.read_bal("tests/data/fixture-gtsam-dubrovnik-3-7-pre.txt.bz2")
    mapped = ModelProblem.from_bal(problem)
    summary = solve_model(mapped, solver.SolverOptions(max_iterations=5, fixed_cameras=(0,)))
    refined = summary.problem
    np.testing.assert_array_equal(refined.cameras[0][1], mapped.cameras[0][1])
    np.testing.assert_array_equal(refined.poses[0], mapped.poses[0])
    assert not np.array_equal(refined.cameras[1][1], mapped.cameras[1][1])


def test_robust_whitened_linearization_with_fixed_columns():
    """A robust loss, per-observation sigmas and fixed parameters together: the evaluator's
    Jacobian is the trivial-loss one with Ceres' correction applied block by block, and
    fixed columns are zero; the residual is corrected the same way."""
    from solver.loss import correct, make_loss
    from solver.model_problem import fixed_mask

    _, start = synthetic_model(images=8, points=60)
    sigma = np.random.default_rng(5).uniform(0.5, 2.0, start.num_observations)
    start = dataclasses.replace(start, observation_sigma=sigma)
    robust = solver.SolverOptions(loss="cauchy:2", fixed_cameras=(0,), fixed_points=(4,))
    plain = robust.model_copy(update={"loss": "trivial"})
    fixed = fixed_mask(start, robust)
    x = start.x0()
    cost, r, jac = ModelEvaluator(start, robust, fixed).linearize(x)
    _, r0, jac0 = ModelEvaluator(start, plain, fixed).linearize(x)
    r0 = r0.reshape(-1, 2)
    blocks = jac0.toarray().reshape(-1, 2, start.num_parameters)
    s = np.einsum("ki,ki->k", r0, r0)
    loss = make_loss("cauchy:2")
    _, rho1, rho2 = loss.evaluate(s)
    correct(r0, (blocks,), s, rho1, rho2)
    assert cost == pytest.approx(0.5 * loss.rho(s).sum(), rel=1e-14)
    np.testing.assert_allclose(r.reshape(-1, 2), r0, rtol=1e-13, atol=0)
    dense = jac.toarray()
    np.testing.assert_allclose(dense, blocks.reshape(dense.shape), rtol=1e-12, atol=1e-12)
    assert not dense[:, fixed].any() and dense[:, ~fixed].any(axis=0).sum() > 0


def every_model_problem(sigma: bool) -> ModelProblem:
    """One camera of each COLMAP model, shared in turn by 15 images (the synthetic ring)."""
    from solver.synthetic import MODEL_PARAMS

    _, start = synthetic_model(images=15, points=120, cameras=3)
    cams = [(name, np.array(params) * 1.01) for name, params in MODEL_PARAMS.items()]
    sigmas = (np.random.default_rng(3).uniform(0.5, 2.0, start.num_observations)
              if sigma else None)
    return ModelProblem(cams, start.poses, np.arange(15) % 5, start.points,
                        start.image_index, start.point_index, start.observations, sigmas)


@pytest.mark.parametrize("loss", ["trivial", "huber:1.5"])
@pytest.mark.parametrize("sigma", [False, True], ids=["unit", "sigmas"])
def test_compiled_projection_matches_numpy(loss, sigma):
    """`numba_model.project_models` against the numpy evaluator, for every camera model at
    once (padded camera blocks), whitened and robust: residuals, cost and Jacobian to
    1e-12, and a fixed column zero on both paths."""
    problem = every_model_problem(sigma)
    options = {name: solver.SolverOptions(cpu_kernels=name, loss=loss, fixed_points=(2,))
               for name in ("numpy", "compiled")}
    fixed = fixed_mask(problem, options["numpy"])
    numpy_path, compiled = (ModelEvaluator(problem, options[k], fixed) for k in options)
    assert compiled.compiled and not numpy_path.compiled
    x = problem.x0() * (1 + 1e-3 * np.random.default_rng(1).standard_normal(
        problem.num_parameters))
    np.testing.assert_allclose(compiled.residuals(x), numpy_path.residuals(x), rtol=1e-12,
                               atol=1e-9)
    assert compiled.cost(x) == pytest.approx(numpy_path.cost(x), rel=1e-12)
    (c1, r1, j1), (c2, r2, j2) = compiled.linearize(x), numpy_path.linearize(x)
    assert c1 == pytest.approx(c2, rel=1e-12)
    np.testing.assert_allclose(r1, r2, rtol=1e-12, atol=1e-9)
    dense1, dense2 = j1.toarray(), j2.toarray()
    np.testing.assert_allclose(dense1, dense2, rtol=1e-12, atol=1e-12 * np.abs(dense2).max())
    assert not dense1[:, fixed].any() and np.abs(dense1).sum(axis=0)[~fixed].min() > 0
