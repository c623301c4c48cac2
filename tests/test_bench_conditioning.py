"""bench.conditioning: its ill-conditioned problems are valid BAL problems of the intended
shape, and its command prints one table per problem."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from bench.conditioning import far_points_problem, main, telephoto_problem


def camera_depths(problem) -> np.ndarray:
    """z of each observed point in its camera's frame (BAL cameras look down -z)."""
    rot = Rotation.from_rotvec(problem.cameras[:, :3]).as_matrix()
    frame = (np.einsum("kij,kj->ki", rot[problem.camera_index],
                       problem.points[problem.point_index])
             + problem.cameras[problem.camera_index, 3:6])
    return frame[:, 2]


def test_far_points_lie_in_front_and_far_away():
    problem = far_points_problem(100, 400, 0.3, decades=3)
    assert np.all(camera_depths(problem) < 0)
    distance = np.linalg.norm(problem.points, axis=1)
    radius = np.linalg.norm(problem.cameras[:, 3:6], axis=1).mean()
    far = distance > 5 * radius
    assert 0.2 < far.mean() < 0.4
    assert distance.max() > 100 * radius
    assert np.all(np.abs(problem.observations) < 5000)


def test_far_points_refuse_a_ring_too_small_for_them():
    with pytest.raises(ValueError, match="behind one of its cameras"):
        far_points_problem(30, 2000, 0.3)


def test_telephoto_cameras_keep_the_image_size():
    near, far = telephoto_problem(40, 300, 1.0), telephoto_problem(40, 300, 100.0)
    assert np.all(camera_depths(far) < 0)
    assert np.allclose(far.cameras[:, 6], 100 * near.cameras[:, 6])
    spread = [np.percentile(np.abs(p.observations), 95) for p in (near, far)]
    assert 0.5 < spread[1] / spread[0] < 1.5


def test_the_command_prints_a_table_per_problem(capsys):
    assert main(["--far", "100", "200", "0.3", "--telephoto", "40", "200", "10",
                 "--solvers", "cholmod", "--precisions", "float64"]) == 0
    out = capsys.readouterr().out
    assert out.count("| cholmod | float64 |") == 2
    assert "far points 100x200" in out and "telephoto 40x200, factor 10" in out
