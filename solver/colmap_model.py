"""COLMAP model <-> ModelProblem: shared cameras stay shared, in COLMAP's own frame.

Unlike `solver.colmap_convert` (one BAL camera per image), every COLMAP camera is one
camera of the problem with its model and parameters (`solver.camera_models`), and every
image refers to it; poses are COLMAP's world-to-camera ones (the quaternion as angle-axis),
observations its keypoints in pixels. Writing back keeps every camera, image and point
id, and every value the solve left bit-identical as it was read.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .camera_models import CAMERA_MODELS
from .colmap_convert import angle_axis_to_quaternion, quaternion_to_angle_axis
from .colmap_format import (
    ColmapCamera,
    ColmapFormatError,
    ColmapImage,
    ColmapModel,
    ColmapPoint,
)
from .colmap_tracks import model_tracks
from .model_problem import ModelEvaluator, ModelProblem

__all__ = ["ModelMapping", "colmap_to_model", "model_to_colmap", "problem_to_colmap"]


@dataclass(eq=False)
class ModelMapping:
    """How a ModelProblem made by `colmap_to_model` relates to its model: camera c is
    ``camera_ids[c]``, image i ``image_ids[i]``, point j ``point_ids[j]``, observation k
    keypoint ``keypoints[k]`` = (image id, point2D idx); `initial` is the problem as read
    (to tell what a solve left unchanged)."""

    model: ColmapModel
    camera_ids: np.ndarray
    image_ids: np.ndarray
    point_ids: np.ndarray
    initial: ModelProblem
    keypoints: np.ndarray | None = None


def colmap_to_model(model: ColmapModel) -> tuple[ModelProblem, ModelMapping]:
    """The ModelProblem of a COLMAP model (cameras, images and points in file order,
    observations in points3D order, each track in its order) and the mapping back; a
    camera model Faisceau lacks is a ColmapFormatError naming the camera."""
    cams = list(model.cameras.values())
    for cam in cams:
        if cam.model not in CAMERA_MODELS:
            raise ColmapFormatError(
                model.file_name("cameras"), cam.line, f"camera {cam.camera_id} has camera "
                f"model {cam.model}, which Faisceau cannot refine: it takes "
                f"{', '.join(CAMERA_MODELS)}")
    camera_index = {cam.camera_id: c for c, cam in enumerate(cams)}
    images = list(model.images.values())
    poses = np.zeros((len(images), 6))
    if images:
        poses[:, :3] = quaternion_to_angle_axis(np.array([im.qvec for im in images]))
        poses[:, 3:] = np.array([im.tvec for im in images])
    points = list(model.points.values())
    tracks = model_tracks(model)
    problem = ModelProblem(
        [(cam.model, cam.params) for cam in cams], poses,
        [camera_index[im.camera_id] for im in images],
        np.array([p.xyz for p in points]).reshape(-1, 3), tracks.image_index,
        tracks.point_index, tracks.xys)
    mapping = ModelMapping(model, np.array([c.camera_id for c in cams], dtype=np.int64),
                           np.array([im.image_id for im in images], dtype=np.int64),
                           np.array([p.point3D_id for p in points], dtype=np.uint64),
                           problem,
                           np.column_stack([tracks.image_ids, tracks.point2D_idxs]))
    return problem, mapping


def model_to_colmap(mapping: ModelMapping, solution: ModelProblem) -> ColmapModel:
    """The model of `mapping` with `solution` (a ModelProblem of the same structure)
    written in: each camera keeps its id and model (shared cameras stay shared), values the
    solve left bit-identical keep their original form (quaternion included), and each
    point's ERROR becomes the mean reprojection error (pixels) of its track."""
    model, initial = mapping.model, mapping.initial
    if (solution.poses.shape != initial.poses.shape
            or solution.points.shape != initial.points.shape
            or len(solution.cameras) != len(initial.cameras)):
        raise ValueError("the solution does not have the model's cameras, images and points")
    new_cameras: dict[int, ColmapCamera] = {}
    for c, cam in enumerate(model.cameras.values()):
        params = solution.cameras[c][1]
        same = np.array_equal(params, initial.cameras[c][1])
        new_cameras[cam.camera_id] = cam if same else ColmapCamera(
            cam.camera_id, cam.model, cam.width, cam.height, params.copy(), cam.line)
    q = angle_axis_to_quaternion(solution.poses[:, :3])
    new_images: dict[int, ColmapImage] = {}
    for i, im in enumerate(model.images.values()):
        same = np.array_equal(solution.poses[i], initial.poses[i])
        qvec, tvec = (im.qvec, im.tvec) if same else (q[i].copy(), solution.poses[i, 3:].copy())
        new_images[im.image_id] = ColmapImage(im.image_id, qvec, tvec, im.camera_id, im.name,
                                              im.xys, im.point3D_ids, im.line)
    errors = _track_errors(solution)
    new_points: dict[int, ColmapPoint] = {}
    for j, p in enumerate(model.points.values()):
        xyz = p.xyz if np.array_equal(solution.points[j], p.xyz) else solution.points[j].copy()
        new_points[p.point3D_id] = ColmapPoint(p.point3D_id, xyz, p.rgb, float(errors[j]),
                                               p.image_ids, p.point2D_idxs, p.line)
    return ColmapModel(new_cameras, new_images, new_points, model.format, list(model.comments))


def _track_errors(problem: ModelProblem) -> np.ndarray:
    """Mean reprojection error (pixels) of every point's track; 0 for an empty track."""
    m = problem.num_points
    if not problem.num_observations:
        return np.zeros(m)
    r = ModelEvaluator(problem).residuals(problem.x0())
    norms = np.hypot(r[:, 0], r[:, 1])
    sums = np.bincount(problem.point_index, weights=norms, minlength=m)
    return sums / np.maximum(np.bincount(problem.point_index, minlength=m), 1)


def problem_to_colmap(problem: ModelProblem, fmt: str = "text", width: int = 640,
                      height: int = 480) -> ColmapModel:
    """A new COLMAP model holding `problem`: camera c is camera c + 1 (its model and
    parameters, `width` x `height`), image i is image i + 1 named ``image-{i}.png`` with
    the keypoints of its observations in observation order, point j is point j + 1, grey,
    its track in observation order. `colmap_to_model` reads it back as `problem`, up to
    the rounding of angle-axis through the quaternion."""
    cameras = {c + 1: ColmapCamera(c + 1, name, width, height, p.copy())
               for c, (name, p) in enumerate(problem.cameras)}
    q = angle_axis_to_quaternion(problem.poses[:, :3])
    n, m = problem.num_images, problem.num_points
    order = np.argsort(problem.image_index, kind="stable")
    starts = np.searchsorted(problem.image_index[order], np.arange(n + 1))
    position = np.empty(problem.num_observations, dtype=np.int64)  # keypoint index
    position[order] = np.arange(problem.num_observations) - np.repeat(
        starts[:n], np.diff(starts))
    images = {}
    for i in range(n):
        mine = order[starts[i]:starts[i + 1]]
        images[i + 1] = ColmapImage(i + 1, q[i].copy(), problem.poses[i, 3:].copy(),
                                    int(problem.image_camera[i]) + 1, f"image-{i}.png",
                                    problem.observations[mine].reshape(-1, 2),
                                    problem.point_index[mine] + 1)
    by_point = np.argsort(problem.point_index, kind="stable")
    bounds = np.searchsorted(problem.point_index[by_point], np.arange(m + 1))
    grey = np.array([128, 128, 128], dtype=np.uint8)
    points = {}
    for j in range(m):
        track = by_point[bounds[j]:bounds[j + 1]]
        points[j + 1] = ColmapPoint(j + 1, problem.points[j].copy(), grey, 0.0,
                                    problem.image_index[track] + 1, position[track])
    return ColmapModel(cameras, images, points, "binary" if fmt == "binary" else "text")
