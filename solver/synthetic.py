"""Synthetic bundle-adjustment problems with known truth, of any size, for tests and benchmarks.

Geometry: cameras on a horizontal ring, each looking at the ring's axis (BAL convention: the
camera looks down its -z axis, p = -P_xy / P_z). Every point is seen by
`observations_per_point` cameras drawn from a short window of consecutive cameras, and lies
in front of that window (inside the ring, at a depth a few times the window's width), so the
camera graph is banded like a real sequence, not all-pairs, and triangulation is well
conditioned at any ring size. Everything is vectorized; projection is `solver.camera.project`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from .bal import BALProblem
from .camera import project

_WINDOW_FACTOR = 3  # observing cameras are drawn from this many times as many neighbours
_MAX_HALF_ARC = np.pi / 6  # widest half-angle a window may span on the ring
_PROJECT_BLOCK = 1 << 17  # observations projected per call


@dataclass(eq=False)
class SyntheticProblem:
    """A generated problem: `problem` (perturbed start, noisy observations), `truth` (true
    parameters, noise-free observations) and `outlier_mask` (per observation)."""

    problem: BALProblem
    truth: BALProblem
    outlier_mask: np.ndarray


def make_synthetic(
    num_cameras: int,
    num_points: int,
    *,
    observations_per_point: int = 5,
    noise_px: float = 0.5,
    outlier_fraction: float = 0.0,
    outlier_px: float = 50.0,
    camera_noise: float = 2e-3,
    point_noise: float = 5e-3,
    seed: int = 0,
) -> SyntheticProblem:
    """A ring of `num_cameras` cameras observing `num_points` points.

    noise_px: std dev of the Gaussian pixel noise on every observation; outliers (a random
    `outlier_fraction` of observations) get an extra N(0, outlier_px) per coordinate.
    camera_noise: std dev of the start's rotation error (radians), of its translation error
    and relative focal error (in units of the mean depth / of f); point_noise: std dev of the
    start's point error in units of the mean depth. Same seed, same problem.
    """
    if num_cameras < 1 or num_points < 1:
        raise ValueError("num_cameras and num_points must be positive")
    if not 1 <= observations_per_point <= num_cameras:
        raise ValueError(f"observations_per_point must be in 1..{num_cameras} (num_cameras)")
    if not 0.0 <= outlier_fraction <= 1.0:
        raise ValueError("outlier_fraction must be in [0, 1]")
    rng = np.random.default_rng(seed)
    window = min(num_cameras, _WINDOW_FACTOR * observations_per_point)
    radius = max(10.0, num_cameras / (2 * np.pi))  # about one unit between cameras
    half_arc = min(_MAX_HALF_ARC, np.pi * window / num_cameras)
    width = radius * np.sin(half_arc)  # half-width of the scene a window sees

    cameras = _ring_cameras(num_cameras, radius, rng)
    first = rng.integers(0, num_cameras, size=num_points)
    points, depth = _points_before_windows(first, window, num_cameras, radius, width, rng)
    camera_index, point_index = _observers(first, window, num_cameras, observations_per_point,
                                           rng)
    clean = _projected(cameras, points, camera_index, point_index)
    truth = BALProblem(cameras, points, camera_index, point_index, clean)

    observations = clean + rng.normal(0.0, noise_px, size=clean.shape)
    outliers = rng.random(len(clean)) < outlier_fraction
    observations[outliers] += rng.normal(0.0, outlier_px, size=(int(outliers.sum()), 2))
    scale = float(depth.mean())
    start = BALProblem(
        _perturb_cameras(cameras, camera_noise, scale, rng),
        points + rng.normal(0.0, point_noise * scale, size=points.shape),
        camera_index, point_index, observations,
    )
    return SyntheticProblem(problem=start, truth=truth, outlier_mask=outliers)


def _ring_cameras(n: int, radius: float, rng: np.random.Generator) -> np.ndarray:
    """n x 9 BAL cameras on a ring of `radius`, looking horizontally at its axis."""
    theta = 2 * np.pi * np.arange(n) / n
    centers = np.column_stack([radius * np.cos(theta), radius * np.sin(theta), np.zeros(n)])
    forward = -centers / radius
    up = np.array([0.0, 0.0, 1.0])
    x_axis = np.cross(forward, up)
    z_axis = -forward
    y_axis = np.cross(z_axis, x_axis)
    rot = np.stack([x_axis, y_axis, z_axis], axis=1)  # rows: camera axes in world frame
    cameras = np.empty((n, 9))
    cameras[:, 0:3] = Rotation.from_matrix(rot).as_rotvec()
    cameras[:, 3:6] = -np.einsum("nij,nj->ni", rot, centers)
    cameras[:, 6] = rng.uniform(600.0, 900.0, size=n)
    cameras[:, 7] = rng.uniform(-0.05, 0.05, size=n)
    cameras[:, 8] = rng.uniform(-0.005, 0.005, size=n)
    return cameras


def _points_before_windows(
    first: np.ndarray, window: int, n: int, radius: float, width: float,
    rng: np.random.Generator,
) -> tuple[np.ndarray, np.ndarray]:
    """A point in front of each window of cameras first .. first + window - 1 (mod n), and
    its depth in from the ring.

    It sits on the window's central ray, 2.5 to 5 window half-widths in from the ring (at
    most 0.95 of the radius), with lateral and vertical jitter of half a half-width: so it is
    well inside the ring (in front of every camera) and seen at moderate angles.
    """
    m = len(first)
    phi = 2 * np.pi * (first + (window - 1) / 2) / n
    depth = np.minimum(width * rng.uniform(2.5, 5.0, m), radius * rng.uniform(0.7, 0.95, m))
    lateral = rng.uniform(-0.5, 0.5, m) * width
    rho = radius - depth
    points = np.column_stack([
        rho * np.cos(phi) - lateral * np.sin(phi),
        rho * np.sin(phi) + lateral * np.cos(phi),
        rng.uniform(-0.5, 0.5, m) * width,
    ])
    return points, depth


def _observers(
    first: np.ndarray, window: int, n: int, k: int, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """k distinct cameras per point out of its window; point-major order as in BAL files.

    Sorted draws from 0 .. window - k plus 0 .. k - 1 give k distinct increasing offsets
    (cheaper than a permutation per point).
    """
    m = len(first)
    offsets = np.sort(rng.integers(0, window - k + 1, size=(m, k)), axis=1) + np.arange(k)
    camera_index = ((first[:, None] + offsets) % n).ravel().astype(np.int64)
    point_index = np.repeat(np.arange(m, dtype=np.int64), k)
    return camera_index, point_index


def _projected(
    cameras: np.ndarray, points: np.ndarray, camera_index: np.ndarray, point_index: np.ndarray
) -> np.ndarray:
    """camera.project in blocks of observations, so its scratch memory stays small."""
    out = np.empty((len(camera_index), 2))
    for a in range(0, len(camera_index), _PROJECT_BLOCK):
        b = a + _PROJECT_BLOCK
        project(cameras, points, camera_index[a:b], point_index[a:b], out=out[a:b])
    return out


def _perturb_cameras(
    cameras: np.ndarray, noise: float, depth: float, rng: np.random.Generator
) -> np.ndarray:
    """Rotation, translation and focal errors of relative size `noise`; k1, k2 kept."""
    out = cameras.copy()
    n = len(cameras)
    out[:, 0:3] += rng.normal(0.0, noise, size=(n, 3))
    out[:, 3:6] += rng.normal(0.0, noise * depth, size=(n, 3))
    out[:, 6] *= 1.0 + rng.normal(0.0, noise, size=n)
    return out


# ------------------------------------------------ camera models with shared intrinsics

MODEL_PARAMS = {
    "SIMPLE_PINHOLE": [500.0, 320.0, 240.0],
    "PINHOLE": [510.0, 490.0, 320.0, 240.0],
    "SIMPLE_RADIAL": [500.0, 320.0, 240.0, -0.08],
    "RADIAL": [500.0, 320.0, 240.0, -0.08, 0.02],
    "OPENCV": [510.0, 490.0, 320.0, 240.0, -0.08, 0.02, 0.003, -0.002],
}
"""Plausible parameters of every camera model (640 x 480 pixels), in COLMAP's order."""


def synthetic_model(seed: int = 0, images: int = 24, points: int = 400, noise: float = 0.5,
                    cameras: int = 2):
    """`cameras` (2 or 3) COLMAP cameras, OPENCV, SIMPLE_RADIAL and then RADIAL, shared in
    turn by `images` images on a ring (COLMAP's frame: the camera looks down +z) looking
    at a cloud of points, each seen by 6 images: (truth, start) ModelProblems whose
    observations carry Gaussian `noise` px; the start's intrinsics, poses and points are
    perturbed. Same arguments, same problems."""
    from .colmap_convert import quaternion_to_angle_axis
    from .model_problem import ModelEvaluator, ModelProblem

    if cameras not in (2, 3):
        raise ValueError("synthetic_model makes 2 or 3 cameras")
    rng = np.random.default_rng(seed)
    names = ("OPENCV", "SIMPLE_RADIAL", "RADIAL")[:cameras]
    cams = [(name, np.array(MODEL_PARAMS[name])) for name in names]
    angles = np.linspace(0, 2 * np.pi, images, endpoint=False)
    poses = np.zeros((images, 6))
    for i, a in enumerate(angles):
        centre = np.array([6 * np.cos(a), 6 * np.sin(a), 0.3 * np.sin(3 * a)])
        z = -centre / np.linalg.norm(centre)
        xa = np.cross([0.0, 0.0, 1.0], z)
        xa /= np.linalg.norm(xa)
        rot = np.array([xa, np.cross(z, xa), z])        # world to camera rows
        q = Rotation.from_matrix(rot).as_quat()          # x y z w
        poses[i, :3] = quaternion_to_angle_axis(np.array([[q[3], q[0], q[1], q[2]]]))[0]
        poses[i, 3:] = -rot @ centre
    xyz = rng.uniform(-1.5, 1.5, (points, 3))
    image_camera = np.arange(images) % cameras
    obs_i, obs_j = [], []
    for j in range(points):
        seen = rng.choice(images, size=6, replace=False)
        obs_i += seen.tolist()
        obs_j += [j] * 6
    truth = ModelProblem(cams, poses, image_camera, xyz, obs_i, obs_j,
                         np.zeros((len(obs_i), 2)))
    uv = ModelEvaluator(truth).residuals(truth.x0())    # observations 0: the projections
    observed = uv + noise * rng.standard_normal(uv.shape)
    truth = ModelProblem(cams, poses, image_camera, xyz, obs_i, obs_j, observed)
    start_cams = [(name, p * (1 + np.r_[0.02, 0.02, 0, 0, 0.2, 0.2, 0.2, 0.2][:len(p)]))
                  for name, p in cams]
    start_cams[1] = ("SIMPLE_RADIAL", cams[1][1] * np.array([1.03, 1, 1, 1.3]))
    if cameras == 3:
        start_cams[2] = ("RADIAL", cams[2][1] * np.array([1.03, 1, 1, 1.3, 1.3]))
    start_poses = poses + np.r_[[0.01] * 3, [0.05] * 3] * rng.standard_normal(poses.shape)
    start = ModelProblem(start_cams, start_poses, image_camera,
                         xyz + 0.05 * rng.standard_normal(xyz.shape), obs_i, obs_j, observed)
    return truth, start
