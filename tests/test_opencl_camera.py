"""The OpenCL BAL camera kernels against the numpy model (`solver.camera`) and the
gradient of the blocks they leave on the device (`DeviceJacobian.rmatvec`) against
`BAJacobian.rmatvec`, on random problems and on Ladybug and Trafalgar.

float32 runs are compared with the numpy model evaluated in float64 on the same float32
inputs: the rounding of the inputs themselves moves the Jacobian by about 2e-5 on Ladybug,
which is not the kernel's error. Skipped with a reason without an OpenCL device.
"""

from __future__ import annotations

from functools import cache

import numpy as np
import pytest
from test_opencl import FP64, LADYBUG, TRAFALGAR, needs_opencl

from solver import read_bal
from solver.bal import BALProblem
from solver.camera import residuals_and_jacobian
from solver.jacobian import BAJacobian

PRECISIONS = [pytest.param(np.float64, 1e-12, marks=pytest.mark.skipif(
    not FP64, reason="no OpenCL device with cl_khr_fp64")), (np.float32, 1e-5)]
pytestmark = needs_opencl


def rel(a: np.ndarray, b: np.ndarray) -> float:
    """Norm-wise relative difference."""
    return float(np.linalg.norm(np.asarray(a, np.float64) - b) / np.linalg.norm(b))


@cache
def problem(name: str) -> BALProblem:
    return read_bal({"ladybug": LADYBUG, "trafalgar": TRAFALGAR}[name])


def random_problem(seed: int) -> BALProblem:
    """Cameras with w = 0, |w| ~ 1e-9, |w| near the series switch (0.3) and large |w|;
    points near the origin, 8 to 12 units in front of every camera."""
    rng = np.random.default_rng(seed)
    n, m, nobs = 12, 60, 400
    axes = rng.normal(size=(n, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    angles = np.array([0, 0, 1e-9, 3e-9, 0.29, 0.3, 0.31, 1e-4, 0.7, 1.5, 2.5, 3.1])
    cameras = np.empty((n, 9))
    cameras[:, :3] = axes * angles[:, None]
    cameras[:, 3:5] = rng.uniform(-0.5, 0.5, size=(n, 2))
    cameras[:, 5] = -10.0
    cameras[:, 6] = rng.uniform(400, 900, size=n)
    cameras[:, 7] = rng.uniform(-0.1, 0.1, size=n)
    cameras[:, 8] = rng.uniform(-0.01, 0.01, size=n)
    points = rng.uniform(-1, 1, size=(m, 3))
    camera_index = np.r_[np.arange(n), rng.integers(0, n, size=nobs - n)]
    point_index = np.r_[np.arange(m), rng.integers(0, m, size=nobs - m)]
    observations = rng.uniform(-50, 50, size=(nobs, 2))
    return BALProblem(cameras, points, camera_index, point_index, observations)


def device_camera(p: BALProblem, dtype: np.dtype):
    from solver.backends.camera_kernels import DeviceCamera
    from solver.backends.opencl import get_context
    return DeviceCamera(get_context("opencl"), p.camera_index, p.point_index, p.observations,
                        dtype, num_cameras=p.num_cameras, num_points=p.num_points)


def reference(p: BALProblem, dtype: np.dtype) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """numpy residuals and blocks in float64 of the inputs rounded to `dtype`."""
    def rounded(a: np.ndarray) -> np.ndarray:
        return a.astype(dtype).astype(np.float64)
    return residuals_and_jacobian(rounded(p.cameras), rounded(p.points), p.camera_index,
                                  p.point_index, rounded(p.observations))


def check_agreement(p: BALProblem, dtype: np.dtype, tol: float) -> None:
    dc = device_camera(p, dtype)
    cams, pts = p.cameras.astype(dtype), p.points.astype(dtype)
    r, jc, jp = dc.residuals_and_jacobian(cams, pts)
    want = reference(p, dtype)
    assert (r.dtype, jc.shape, jp.shape) == (np.dtype(dtype), (len(r), 2, 9), (len(r), 2, 3))
    for got, expected in zip((r, jc, jp), want, strict=True):
        assert rel(got, expected) < tol
    assert rel(dc.residuals(cams, pts), want[0]) < tol


@pytest.mark.parametrize("dtype, tol", PRECISIONS)
@pytest.mark.parametrize("seed", [0, 1])
def test_random_problems_agree_with_numpy(seed, dtype, tol):
    check_agreement(random_problem(seed), dtype, tol)


@pytest.mark.parametrize("dtype, tol", PRECISIONS)
def test_zero_and_tiny_rotations_agree_per_camera(dtype, tol):
    """Every camera's own observations agree, including w = 0 and |w| ~ 1e-9."""
    p = random_problem(2)
    r, jc, _ = device_camera(p, dtype).residuals_and_jacobian(p.cameras.astype(dtype),
                                                              p.points.astype(dtype))
    want_r, want_jc, _ = reference(p, dtype)
    assert np.all(np.isfinite(jc))
    for c in (0, 1, 2, 3):
        own = p.camera_index == c
        assert rel(r[own], want_r[own]) < tol
        assert rel(jc[own], want_jc[own]) < tol


@pytest.mark.parametrize("dtype, tol", PRECISIONS)
@pytest.mark.parametrize("name", ["ladybug", "trafalgar"])
def test_real_problems_agree_with_numpy(name, dtype, tol):
    check_agreement(problem(name), dtype, tol)


@pytest.mark.parametrize("dtype, tol", PRECISIONS)
def test_ladybug_start_cost(dtype, tol):
    p = problem("ladybug")
    r = device_camera(p, dtype).residuals(p.cameras.astype(dtype), p.points.astype(dtype))
    cost = 0.5 * float(np.sum(np.square(r, dtype=np.float64)))
    # The published value has 7 digits; float32 rounding of the inputs moves the cost ~6e-7.
    assert cost == pytest.approx(8.509125e5, rel=max(1e-6, tol))


@pytest.mark.parametrize("dtype, tol", PRECISIONS)
@pytest.mark.parametrize("name", ["random", "ladybug"])
def test_gradient_matches_rmatvec(name, dtype, tol):
    p = random_problem(3) if name == "random" else problem("ladybug")
    dc = device_camera(p, dtype)
    r, jc, jp = dc.residuals_and_jacobian(p.cameras.astype(dtype), p.points.astype(dtype))
    g = dc.jacobian.rmatvec(r.ravel())
    jac = BAJacobian(jc.astype(np.float64), jp.astype(np.float64), p.camera_index,
                     p.point_index, p.num_cameras, p.num_points)
    want = jac.rmatvec(r.astype(np.float64).ravel())
    assert g.shape == (9 * p.num_cameras + 3 * p.num_points,) and g.dtype == np.dtype(dtype)
    assert rel(g[:9 * p.num_cameras], want[:9 * p.num_cameras]) < tol
    assert rel(g[9 * p.num_cameras:], want[9 * p.num_cameras:]) < tol


def test_gradient_of_an_unobserved_point_and_camera_is_zero():
    """Sizes larger than the indices reach: the extra camera and point get zero gradient."""
    p = random_problem(4)
    from solver.backends.camera_kernels import DeviceCamera
    from solver.backends.opencl import get_context
    dtype = np.float64 if FP64 else np.float32
    dc = DeviceCamera(get_context("opencl"), p.camera_index, p.point_index, p.observations,
                      dtype, num_cameras=p.num_cameras + 1, num_points=p.num_points + 1)
    cams = np.vstack([p.cameras, p.cameras[:1]]).astype(dtype)
    pts = np.vstack([p.points, p.points[:1]]).astype(dtype)
    r, _, _ = dc.residuals_and_jacobian(cams, pts)
    g = dc.jacobian.rmatvec(r.ravel())
    gc, gp = g[:9 * len(cams)].reshape(-1, 9), g[9 * len(cams):].reshape(-1, 3)
    assert np.all(gc[-1] == 0) and np.all(gp[-1] == 0)
    assert np.linalg.norm(gc[:-1]) > 0
    assert np.all(dc.jacobian.column_norms_sq()[[9 * len(cams) - 1, -1]] == 0)


def test_wrong_sizes_and_indices_are_rejected():
    p = random_problem(5)
    dc = device_camera(p, np.float32)
    with pytest.raises(ValueError, match="cameras has 99 values, expected 108"):
        dc.residuals(np.zeros((11, 9)), p.points)
    from solver.backends.camera_kernels import DeviceCamera
    from solver.backends.opencl import get_context
    with pytest.raises(IndexError, match=r"point index out of range \[0, 5\)"):
        DeviceCamera(get_context("opencl"), p.camera_index, p.point_index, p.observations,
                     np.float32, num_points=5)
