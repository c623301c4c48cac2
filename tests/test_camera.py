"""The BAL camera: residual values, analytic Jacobian against finite differences, dtypes."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from solver.bal import read_bal
from solver.camera import (
    CameraWorkspace,
    project,
    residuals,
    residuals_and_jacobian,
    rotation_coefficients,
    rotation_matrices,
)

DATA = Path(__file__).parent / "data"
LADYBUG = DATA / "ladybug-problem-49-7776-pre.txt.bz2"
TRAFALGAR = DATA / "trafalgar-problem-21-11315-pre.txt.bz2"


def load_arrays(path: Path) -> tuple[np.ndarray, ...]:
    """(cameras, points, camera_index, point_index, observations) of a BAL file."""
    p = read_bal(path)
    return p.cameras, p.points, p.camera_index, p.point_index, p.observations


@pytest.fixture(scope="module", params=[LADYBUG, TRAFALGAR], ids=["ladybug", "trafalgar"])
def real(request):
    return load_arrays(request.param)


def random_problem(rng: np.random.Generator, nc: int = 5, npt: int = 40, nobs: int = 150,
                   rotation_scale: float = 1.0):
    """Cameras with random pose and intrinsics, points 2..10 units in front (-z) of the
    camera that observes them, observations = projection + noise."""
    cameras = np.empty((nc, 9))
    cameras[:, :3] = rng.normal(scale=rotation_scale, size=(nc, 3))
    cameras[:, 3:6] = rng.normal(size=(nc, 3))
    cameras[:, 6] = rng.uniform(300, 800, nc)
    cameras[:, 7] = rng.normal(scale=0.1, size=nc)
    cameras[:, 8] = rng.normal(scale=0.01, size=nc)
    owner = rng.integers(0, nc, npt)
    local = np.column_stack([rng.uniform(-1, 1, (npt, 2)), rng.uniform(-10, -2, npt)])
    rotations = rotation_matrices(cameras[:, :3])
    points = np.einsum("kji,kj->ki", rotations[owner], local - cameras[owner, 3:6])
    point_index = np.concatenate([np.arange(npt), rng.integers(0, npt, nobs - npt)])
    camera_index = owner[point_index]
    obs = project(cameras, points, camera_index, point_index) + rng.normal(size=(nobs, 2))
    return cameras, points, camera_index, point_index, obs


def reference_project(cameras, points, camera_index, point_index):
    """Independent evaluation of the BAL model with scipy's rotations."""
    cam = cameras[camera_index]
    q = Rotation.from_rotvec(cam[:, :3]).apply(points[point_index]) + cam[:, 3:6]
    p = -q[:, :2] / q[:, 2:3]
    r2 = np.sum(p * p, axis=1, keepdims=True)
    return cam[:, 6:7] * (1 + cam[:, 7:8] * r2 + cam[:, 8:9] * r2 * r2) * p


def fd_jacobian(cameras, points, ci, pi, obs, h=1e-6):
    """Central differences of the residuals: (nobs x 2 x 9, nobs x 2 x 3)."""
    jc = np.empty((len(ci), 2, 9))
    jp = np.empty((len(ci), 2, 3))
    for j in range(9):
        step = h * np.maximum(1.0, np.abs(cameras[:, j]))
        plus, minus = cameras.copy(), cameras.copy()
        plus[:, j] += step
        minus[:, j] -= step
        jc[:, :, j] = (residuals(plus, points, ci, pi, obs) - residuals(minus, points, ci, pi, obs)
                       ) / (2 * step[ci])[:, None]
    for j in range(3):
        step = h * np.maximum(1.0, np.abs(points[:, j]))
        plus, minus = points.copy(), points.copy()
        plus[:, j] += step
        minus[:, j] -= step
        diff = residuals(cameras, plus, ci, pi, obs) - residuals(cameras, minus, ci, pi, obs)
        jp[:, :, j] = diff / (2 * step[pi])[:, None]
    return jc, jp


def column_relative_error(analytic: np.ndarray, numeric: np.ndarray) -> np.ndarray:
    """Per parameter column: max |difference| / max |analytic| over observations."""
    diff = np.abs(analytic - numeric).max(axis=(0, 1))
    return diff / np.maximum(np.abs(analytic).max(axis=(0, 1)), 1e-300)


def assert_jacobian_matches(problem, tol=1e-6):
    r, jc, jp = residuals_and_jacobian(*problem)
    np.testing.assert_allclose(r, residuals(*problem), rtol=1e-12, atol=1e-9)
    fc, fp = fd_jacobian(*problem)
    assert column_relative_error(jc, fc).max() <= tol
    assert column_relative_error(jp, fp).max() <= tol


def test_initial_cost_ladybug():
    r = residuals(*load_arrays(LADYBUG))
    assert 0.5 * np.sum(r * r) == pytest.approx(8.509125e5, rel=1e-6)


def test_initial_cost_trafalgar():
    r = residuals(*load_arrays(TRAFALGAR))
    assert 0.5 * np.sum(r * r) == pytest.approx(4.413239e6, rel=1e-6)


def test_project_matches_independent_model(real):
    cameras, points, ci, pi, _ = real
    np.testing.assert_allclose(project(cameras, points, ci, pi),
                               reference_project(cameras, points, ci, pi), rtol=1e-10, atol=1e-8)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_jacobian_matches_finite_differences_random(seed):
    assert_jacobian_matches(random_problem(np.random.default_rng(seed)))


def test_jacobian_matches_finite_differences_real(real):
    assert_jacobian_matches(real)


@pytest.mark.parametrize("scale", [0.0, 1e-9, 1e-4, 0.29, 0.31, 3.0])
def test_jacobian_at_and_near_zero_rotation(scale):
    rng = np.random.default_rng(7)
    cameras, points, ci, pi, obs = random_problem(rng, rotation_scale=1.0)
    direction = rng.normal(size=(len(cameras), 3))
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    cameras[:, :3] = scale * direction
    assert_jacobian_matches((cameras, points, ci, pi, obs))


def test_rotation_at_zero_is_identity_and_series_is_continuous():
    np.testing.assert_array_equal(rotation_matrices(np.zeros((1, 3)))[0], np.eye(3))
    theta = np.array([0.0, 1e-9, 0.3 - 1e-12, 0.3 + 1e-12, 1.0])
    a, b, e = rotation_coefficients(theta * theta)
    np.testing.assert_allclose(a, np.sinc(theta / np.pi), rtol=1e-15)
    np.testing.assert_allclose(b[2], b[3], rtol=1e-11)
    np.testing.assert_allclose(e[2], e[3], rtol=1e-11)
    assert (b[0], e[0]) == (0.5, 1 / 6)
    assert e[-1] == pytest.approx(1 - np.sin(1.0), rel=1e-15)


def test_rotation_matches_scipy():
    w = np.random.default_rng(3).normal(size=(20, 3))
    w[0] = 1e-9
    np.testing.assert_allclose(rotation_matrices(w), Rotation.from_rotvec(w).as_matrix(),
                               atol=1e-14)


def test_float32_in_float32_out_and_close_to_float64(real):
    cameras, points, ci, pi, obs = real
    r64, jc64, jp64 = residuals_and_jacobian(cameras, points, ci, pi, obs)
    r32, jc32, jp32 = residuals_and_jacobian(cameras.astype(np.float32), points.astype(np.float32),
                                             ci, pi, obs.astype(np.float32))
    assert r32.dtype == jc32.dtype == jp32.dtype == np.float32
    pred64 = project(cameras, points, ci, pi)
    pred32 = project(cameras.astype(np.float32), points.astype(np.float32), ci, pi)
    assert pred32.dtype == np.float32
    assert np.abs(pred32 - pred64).max() / np.abs(pred64).max() < 1e-5
    assert column_relative_error(jc64, jc32).max() < 1e-3
    assert column_relative_error(jp64, jp32).max() < 1e-3


def test_out_buffers_and_workspace_are_reused():
    cameras, points, ci, pi, obs = random_problem(np.random.default_rng(5))
    nobs = len(ci)
    out = (np.empty((nobs, 2)), np.empty((nobs, 2, 9)), np.empty((nobs, 2, 3)))
    ws = CameraWorkspace(nobs, np.float64)
    first = residuals_and_jacobian(cameras, points, ci, pi, obs, out=out, workspace=ws)
    assert all(a is b for a, b in zip(first, out, strict=True))
    expected = residuals_and_jacobian(cameras, points * 1.01, ci, pi, obs)
    second = residuals_and_jacobian(cameras, points * 1.01, ci, pi, obs, out=out, workspace=ws)
    for got, want in zip(second, expected, strict=True):
        np.testing.assert_array_equal(got, want)
    r = np.empty((nobs, 2))
    assert residuals(cameras, points, ci, pi, obs, out=r, workspace=ws) is r


def test_out_of_range_index_is_an_error():
    cameras, points, ci, pi, _ = random_problem(np.random.default_rng(8))
    bad = ci.copy()
    bad[3] = len(cameras)
    with pytest.raises(IndexError, match=r"camera index out of range \[0, 5\)"):
        project(cameras, points, bad, pi)
    with pytest.raises(IndexError, match="point index out of range"):
        project(cameras, points, ci, -1 - pi)


@pytest.mark.parametrize("threads", [1, 3])
def test_chunked_evaluation_equals_single_chunk(threads: int):
    """Chunks of 7 observations, run by one thread or split over three, give bit for bit
    the single chunk's values (every chunk is computed alike, only by another thread)."""
    cameras, points, ci, pi, obs = random_problem(np.random.default_rng(9), nobs=150)
    whole = residuals_and_jacobian(cameras, points, ci, pi, obs,
                                   workspace=CameraWorkspace(150, np.float64, chunk=150))
    small = CameraWorkspace(150, np.float64, chunk=7, threads=threads)
    assert small.capacity == 7 and small.threads == threads
    chunked = residuals_and_jacobian(cameras, points, ci, pi, obs, workspace=small)
    for got, want in zip(chunked, whole, strict=True):
        np.testing.assert_array_equal(got, want)
    np.testing.assert_array_equal(project(cameras, points, ci, pi, workspace=small),
                                  project(cameras, points, ci, pi))


@pytest.mark.skipif(np.finfo(np.longdouble).eps > 1e-18, reason="no extended long double")
def test_rotation_coefficients_match_extended_precision():
    """Series (below 0.3) and closed forms against long-double closed forms, where the
    long-double reference itself is accurate (theta >= 0.1)."""
    theta = np.array([0.1, 0.2, 0.29, 0.31, 1.0, 3.0], dtype=np.longdouble)
    reference = (np.sin(theta) / theta, (1 - np.cos(theta)) / theta**2,
                 (theta - np.sin(theta)) / theta**3)
    for got, want in zip(rotation_coefficients((theta * theta).astype(np.float64)), reference,
                         strict=True):
        np.testing.assert_allclose(got, want.astype(np.float64), rtol=1e-15)
