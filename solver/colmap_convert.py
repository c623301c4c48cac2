"""COLMAP model <-> BAL problem: the change of frame, the camera models, and writing a
solution back into the model it came from.

COLMAP: ``P = R_c X + t_c`` (R_c from the Hamilton quaternion qvec = w, x, y, z, world to
camera), the camera looks down +z with y down the image, ``(x, y) = P[:2] / P[2]``, then for
RADIAL ``u = f (1 + k1 r^2 + k2 r^4) x + cx`` and the same for v with cy.
BAL: ``Q = R(w) X + t``, the camera looks down -z, ``p = -Q[:2] / Q[2]`` and
``p' = f (1 + k1 |p|^2 + k2 |p|^4) p`` compared with observations centred on the principal
point, y up.

With ``D = diag(1, -1, -1)`` (a half turn about x): ``R_bal = D R_c``, ``t_bal = D t_c``, so
``Q = D P`` and ``p = (x, -y)``; the observations are ``(u - cx, -(v - cy))``. The two
residuals are then the same numbers up to the sign of y, so a model and its BAL problem have
the same cost. In quaternions D is (0, 1, 0, 0) and ``q_bal = D q_c`` only permutes and
negates components: the frame change itself is exact; only angle-axis <-> quaternion
rounds (a few ulps).

Camera models: SIMPLE_PINHOLE (k1 = k2 = 0), PINHOLE (only with fx = fy), SIMPLE_RADIAL
(k2 = 0) and RADIAL map onto BAL's f, k1, k2; the principal point stays at its value. Every
image becomes its own BAL camera (see `apply_solution` for shared COLMAP cameras).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .bal import BALProblem
from .camera import project, rotation_matrices
from .colmap_format import (
    ColmapCamera,
    ColmapFormatError,
    ColmapImage,
    ColmapModel,
    ColmapPoint,
)
from .colmap_tracks import model_tracks

__all__ = [
    "SUPPORTED_MODELS",
    "ColmapMapping",
    "angle_axis_to_quaternion",
    "apply_solution",
    "bal_to_colmap",
    "behind_camera",
    "colmap_to_bal",
    "quaternion_to_angle_axis",
]

SUPPORTED_MODELS = ("SIMPLE_PINHOLE", "PINHOLE", "SIMPLE_RADIAL", "RADIAL")
_FLIP = np.array([1.0, -1.0, -1.0])


def angle_axis_to_quaternion(w: np.ndarray) -> np.ndarray:
    """Unit quaternions (n x 4, w x y z) of angle-axis rows (n x 3); Ceres' formula, exact
    in the limit of small angles."""
    w = np.asarray(w, dtype=np.float64).reshape(-1, 3)
    theta2 = np.sum(w * w, axis=1)
    theta = np.sqrt(theta2)
    big = theta2 > 0
    safe = np.where(big, theta, 1.0)
    k = np.where(big, np.sin(0.5 * safe) / safe, 0.5)
    return np.column_stack([np.where(big, np.cos(0.5 * theta), 1.0), w * k[:, None]])


def quaternion_to_angle_axis(q: np.ndarray) -> np.ndarray:
    """Angle-axis rows (n x 3, angle in [0, pi]) of quaternions (n x 4, w x y z, any
    non-zero norm: the angle comes from atan2, so the scale drops out); Ceres' formula."""
    q = np.asarray(q, dtype=np.float64).reshape(-1, 4)
    v = q[:, 1:]
    sin2 = np.sum(v * v, axis=1)
    sin_theta = np.sqrt(sin2)
    cos_theta = q[:, 0]
    two_theta = 2.0 * np.where(cos_theta < 0, np.arctan2(-sin_theta, -cos_theta),
                               np.arctan2(sin_theta, cos_theta))
    big = sin2 > 0
    k = np.where(big, two_theta / np.where(big, sin_theta, 1.0), 2.0)
    return v * k[:, None]


def _flip_quaternion(q: np.ndarray) -> np.ndarray:
    """(0, 1, 0, 0) * q, the half turn about x applied after q: exact (a permutation)."""
    q = np.asarray(q, dtype=np.float64).reshape(-1, 4)
    return np.column_stack([-q[:, 1], q[:, 0], -q[:, 3], q[:, 2]])


def _unflip_quaternion(q: np.ndarray) -> np.ndarray:
    """The inverse of _flip_quaternion (the same rotation, the sign of q kept)."""
    q = np.asarray(q, dtype=np.float64).reshape(-1, 4)
    return np.column_stack([q[:, 1], -q[:, 0], q[:, 3], -q[:, 2]])


@dataclass(eq=False)
class ColmapMapping:
    """How a BAL problem made by colmap_to_bal relates to its model: BAL camera i is
    image ``image_ids[i]`` with principal point ``principal_points[i]``; BAL point j is
    ``point_ids[j]``; observation k is keypoint ``keypoints[k]`` = (image id, point2D idx).
    ``initial_cameras`` are the BAL cameras as read, to tell what a solve left unchanged;
    the observations and their indices are the BAL problem's."""

    model: ColmapModel
    image_ids: np.ndarray
    point_ids: np.ndarray
    principal_points: np.ndarray
    keypoints: np.ndarray
    initial_cameras: np.ndarray
    camera_index: np.ndarray = field(repr=False)
    point_index: np.ndarray = field(repr=False)
    observations: np.ndarray = field(repr=False)


def _where(model: ColmapModel, camera: ColmapCamera) -> tuple[str, int]:
    return model.file_name("cameras"), camera.line


def _intrinsics(model: ColmapModel, camera: ColmapCamera) -> tuple[float, ...]:
    """(f, k1, k2, cx, cy) of a COLMAP camera, or a clear error for a model BAL lacks."""
    p = camera.params.tolist()
    if camera.model == "SIMPLE_PINHOLE":
        return p[0], 0.0, 0.0, p[1], p[2]
    if camera.model == "PINHOLE":
        if p[0] != p[1]:
            raise ColmapFormatError(
                *_where(model, camera), f"camera {camera.camera_id} is PINHOLE with fx "
                f"{p[0]!r} != fy {p[1]!r}: Faisceau's camera has one focal length (use "
                "SIMPLE_PINHOLE, or a model with fx = fy)")
        return p[0], 0.0, 0.0, p[2], p[3]
    if camera.model == "SIMPLE_RADIAL":
        return p[0], p[3], 0.0, p[1], p[2]
    if camera.model == "RADIAL":
        return p[0], p[3], p[4], p[1], p[2]
    raise ColmapFormatError(
        *_where(model, camera), f"camera {camera.camera_id} has camera model "
        f"{camera.model}, which Faisceau cannot refine: it takes {', '.join(SUPPORTED_MODELS)}")


def colmap_to_bal(model: ColmapModel) -> tuple[BALProblem, ColmapMapping]:
    """The BAL problem of a COLMAP model (one BAL camera per image, in file order; points
    and observations in points3D order, each track in its order) and the mapping back."""
    intrinsics = {cid: _intrinsics(model, cam) for cid, cam in model.cameras.items()}
    images = list(model.images.values())
    n = len(images)
    cameras = np.zeros((n, 9))
    principal = np.zeros((n, 2))
    if n:
        q = np.array([im.qvec for im in images])
        cameras[:, :3] = quaternion_to_angle_axis(_unflip_quaternion(q))
        cameras[:, 3:6] = np.array([im.tvec for im in images]) * _FLIP
        f_k = np.array([intrinsics[im.camera_id] for im in images])
        cameras[:, 6:9] = f_k[:, :3]
        principal = f_k[:, 3:5]
    points = list(model.points.values())
    tracks = model_tracks(model)
    camera_index, point_index, uv = tracks.image_index, tracks.point_index, tracks.xys
    pp = principal[camera_index]
    observations = np.column_stack([uv[:, 0] - pp[:, 0], -(uv[:, 1] - pp[:, 1])])
    xyz = np.array([p.xyz for p in points]).reshape(-1, 3)
    problem = BALProblem(cameras, xyz, camera_index, point_index, observations)
    mapping = ColmapMapping(
        model, np.array([im.image_id for im in images], dtype=np.int64),
        np.array([p.point3D_id for p in points], dtype=np.uint64), principal,
        np.column_stack([tracks.image_ids, tracks.point2D_idxs]),
        cameras.copy(), camera_index, point_index, observations)
    return problem, mapping


def behind_camera(problem: BALProblem, cameras: np.ndarray | None = None,
                  points: np.ndarray | None = None) -> np.ndarray:
    """Per observation, whether its point lies behind its camera (BAL: ``Q_z >= 0``;
    COLMAP: depth <= 0), where COLMAP zeroes the residual and BAL does not."""
    cams = problem.cameras if cameras is None else np.asarray(cameras)
    pts = problem.points if points is None else np.asarray(points)
    if not problem.num_observations:
        return np.zeros(0, dtype=bool)
    rotations = rotation_matrices(cams[:, :3])
    ci, pi = problem.camera_index, problem.point_index
    depth = np.einsum("nj,nj->n", rotations[ci, 2], pts[pi]) + cams[ci, 5]
    return depth >= 0


def _written_camera(original: ColmapCamera, f: float, k1: float, k2: float, cx: float,
                    cy: float) -> tuple[str, np.ndarray]:
    """The COLMAP model and parameters holding BAL's (f, k1, k2) at principal point (cx,
    cy): the original model where it can hold them, else the next one up that can
    (SIMPLE_RADIAL for k1 != 0, RADIAL for k2 != 0), so that no refined value is lost."""
    model = original.model
    if model == "RADIAL" or k2 != 0.0:
        return "RADIAL", np.array([f, cx, cy, k1, k2])
    if model == "SIMPLE_RADIAL" or k1 != 0.0:
        return "SIMPLE_RADIAL", np.array([f, cx, cy, k1])
    if model == "PINHOLE":
        return "PINHOLE", np.array([f, f, cx, cy])
    return "SIMPLE_PINHOLE", np.array([f, cx, cy])


def apply_solution(mapping: ColmapMapping, cameras: np.ndarray,
                   points: np.ndarray) -> ColmapModel:
    """The model of `mapping` with a solution of its BAL problem written in, everything the
    solve did not change kept as it was (ids, names, colours, keypoints, tracks; the pose,
    camera or point of a block the solve left bit-identical keeps its original values).

    Each point's ERROR becomes the mean reprojection error (pixels) of its track at the
    solution. A COLMAP camera shared by several images stays one camera when the solve
    left its images with identical intrinsics (all unchanged, or refined alike); otherwise
    it is split, one camera per image: the first image (file order) keeps the camera id,
    the others get new ids above the largest one, and a comment line in cameras.txt says
    so (`ColmapModel.comments`)."""
    model = mapping.model
    cameras = np.asarray(cameras, dtype=np.float64)
    points = np.asarray(points, dtype=np.float64)
    images = list(model.images.values())
    if cameras.shape != (len(images), 9) or points.shape != (len(model.points), 3):
        raise ValueError(f"solution shapes {cameras.shape}, {points.shape} do not match the "
                         f"model's {len(images)} images and {len(model.points)} points")
    pose_same = np.all(cameras[:, :6] == mapping.initial_cameras[:, :6], axis=1)
    q = _flip_quaternion(angle_axis_to_quaternion(cameras[:, :3]))
    t = cameras[:, 3:6] * _FLIP

    new_cameras: dict[int, ColmapCamera] = {}
    camera_of: dict[int, int] = {}  # image index -> written camera id
    comments = list(model.comments)
    next_id = max(model.cameras, default=0) + 1
    groups: dict[int, list[int]] = {}
    for i, im in enumerate(images):
        groups.setdefault(im.camera_id, []).append(i)
    for camera_id, original in model.cameras.items():
        members = groups.get(camera_id, [])
        if all(np.array_equal(cameras[i, 6:], mapping.initial_cameras[i, 6:])
               for i in members):
            new_cameras[camera_id] = original
            camera_of.update({i: camera_id for i in members})
            continue
        distinct = {tuple(cameras[i, 6:].tolist()) for i in members}
        ids = [camera_id] + list(range(next_id, next_id + len(members) - 1))
        if len(distinct) > 1:
            next_id += len(members) - 1
            if next_id - 1 > 2**31 - 1:
                raise ValueError("no camera ids left below 2^31 to split shared cameras")
            comments.append(
                f"camera {camera_id} was shared by images "
                f"{', '.join(str(images[i].image_id) for i in members)}; their intrinsics "
                f"were refined apart, so they are now cameras {', '.join(map(str, ids))}")
        else:
            ids = [camera_id] * len(members)
        for i, cid in zip(members, ids, strict=True):
            if cid in new_cameras:
                camera_of[i] = cid
                continue
            f, k1, k2 = cameras[i, 6:].tolist()
            cx, cy = mapping.principal_points[i].tolist()
            name, params = _written_camera(original, f, k1, k2, cx, cy)
            new_cameras[cid] = ColmapCamera(cid, name, original.width, original.height,
                                            params, original.line)
            camera_of[i] = cid

    new_images: dict[int, ColmapImage] = {}
    for i, im in enumerate(images):
        qvec, tvec = (im.qvec, im.tvec) if pose_same[i] else (q[i].copy(), t[i].copy())
        new_images[im.image_id] = ColmapImage(im.image_id, qvec, tvec, camera_of[i], im.name,
                                              im.xys, im.point3D_ids, im.line)

    errors = _track_errors(mapping, cameras, points)
    new_points: dict[int, ColmapPoint] = {}
    for j, p in enumerate(model.points.values()):
        xyz = p.xyz if np.array_equal(points[j], p.xyz) else points[j].copy()
        new_points[p.point3D_id] = ColmapPoint(p.point3D_id, xyz, p.rgb, float(errors[j]),
                                               p.image_ids, p.point2D_idxs, p.line)
    return ColmapModel(new_cameras, new_images, new_points, model.format, comments)


def _track_errors(mapping: ColmapMapping, cameras: np.ndarray,
                  points: np.ndarray) -> np.ndarray:
    """Mean reprojection error (pixels) of every point's track; 0 for an empty track."""
    num_points = len(mapping.point_ids)
    if not len(mapping.camera_index):
        return np.zeros(num_points)
    predicted = project(cameras, points, mapping.camera_index, mapping.point_index)
    norms = np.hypot(*(predicted - mapping.observations).T)
    sums = np.bincount(mapping.point_index, weights=norms, minlength=num_points)
    return sums / np.maximum(np.bincount(mapping.point_index, minlength=num_points), 1)


def bal_to_colmap(problem: BALProblem, *, fmt: str = "text") -> ColmapModel:
    """A COLMAP model holding a BAL problem exactly: BAL camera i is image i + 1 named
    ``bal-camera-{i}`` with its own RADIAL camera i + 1 (f, cx = 0, cy = 0, k1, k2), so
    that u = x and v = -y with no rounding; BAL point j is point j + 1, grey, its track
    in observation order. WIDTH and HEIGHT (which BAL lacks) are twice the largest
    |coordinate| the camera observes, rounded up: the observations lie inside the image
    when its principal point is taken at the centre."""
    n = problem.num_cameras
    q = _flip_quaternion(angle_axis_to_quaternion(problem.cameras[:, :3]))
    t = problem.cameras[:, 3:6] * _FLIP
    extent = np.zeros(n)
    np.maximum.at(extent, problem.camera_index, np.abs(problem.observations).max(axis=1)
                  if problem.num_observations else np.zeros(0))
    sizes = np.maximum(2 * np.ceil(extent), 1).astype(np.int64)
    order = np.argsort(problem.camera_index, kind="stable")
    # Keypoint k of image i is the k-th observation of camera i in file order.
    position = np.empty(problem.num_observations, dtype=np.int64)
    starts = np.searchsorted(problem.camera_index[order], np.arange(n + 1))
    position[order] = np.arange(problem.num_observations) - np.repeat(
        starts[:n], np.bincount(problem.camera_index, minlength=n))
    cams: dict[int, ColmapCamera] = {}
    images: dict[int, ColmapImage] = {}
    for i in range(n):
        f, k1, k2 = problem.cameras[i, 6:].tolist()
        size = int(sizes[i])
        cams[i + 1] = ColmapCamera(i + 1, "RADIAL", size, size,
                                   np.array([f, 0.0, 0.0, k1, k2]))
        mine = order[starts[i]:starts[i + 1]]
        xys = np.column_stack([problem.observations[mine, 0], -problem.observations[mine, 1]])
        images[i + 1] = ColmapImage(i + 1, q[i].copy(), t[i].copy(), i + 1,
                                    f"bal-camera-{i}", xys.reshape(-1, 2),
                                    problem.point_index[mine] + 1)
    by_point = np.argsort(problem.point_index, kind="stable")
    bounds = np.searchsorted(problem.point_index[by_point], np.arange(problem.num_points + 1))
    predicted = project(problem.cameras, problem.points, problem.camera_index,
                        problem.point_index) if problem.num_observations else np.zeros((0, 2))
    norms = np.hypot(*(predicted - problem.observations).T)
    points: dict[int, ColmapPoint] = {}
    for j in range(problem.num_points):
        track = by_point[bounds[j]:bounds[j + 1]]
        error = float(norms[track].mean()) if len(track) else 0.0
        points[j + 1] = ColmapPoint(j + 1, problem.points[j].copy(),
                                    np.array([128, 128, 128], dtype=np.uint8), error,
                                    problem.camera_index[track] + 1, position[track])
    return ColmapModel(cams, images, points, "binary" if fmt == "binary" else "text")
