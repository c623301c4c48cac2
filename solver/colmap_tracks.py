"""The observations of a COLMAP model, as arrays: every track element of points3D in file
order (each track in its order), with the image it names and that keypoint's pixels.
Both conversions of a model into a problem (`colmap_convert`, `colmap_model`) read them."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .colmap_format import ColmapModel, check_model

__all__ = ["ModelTracks", "model_tracks"]


@dataclass
class ModelTracks:
    """Per observation: its point's position in `model.points`, its image's position in
    `model.images`, the track element (IMAGE_ID, POINT2D_IDX) and the keypoint (x, y)."""

    point_index: np.ndarray
    image_index: np.ndarray
    image_ids: np.ndarray
    point2D_idxs: np.ndarray
    xys: np.ndarray


def _concatenate(arrays: list[np.ndarray]) -> np.ndarray:
    return (np.concatenate(arrays) if arrays else np.zeros(0)).astype(np.int64)


def model_tracks(model: ColmapModel) -> ModelTracks:
    """The observations of `model`'s tracks. The keypoints are gathered image by image
    (no copy of every image's keypoints at once). A track naming an image or a keypoint
    the model lacks is `check_model`'s ColmapFormatError."""
    images = list(model.images.values())
    points = list(model.points.values())
    lengths = np.fromiter((len(p.image_ids) for p in points), np.int64, len(points))
    point_index = np.repeat(np.arange(len(points), dtype=np.int64), lengths)
    track_images = _concatenate([p.image_ids for p in points])
    track_idxs = _concatenate([p.point2D_idxs for p in points])
    ids = np.fromiter((im.image_id for im in images), np.int64, len(images))
    counts = np.fromiter((len(im.xys) for im in images), np.int64, len(images))
    by_id = np.argsort(ids, kind="stable")
    at = np.minimum(np.searchsorted(ids[by_id], track_images), max(len(images) - 1, 0))
    image_index = by_id[at] if len(images) else np.zeros(len(track_images), np.int64)
    if len(track_images) and not (
            len(images) and np.all(ids[image_index] == track_images)
            and np.all((track_idxs >= 0) & (track_idxs < counts[image_index]))):
        check_model(model)  # raises: it names the first track element that is wrong
        raise ValueError("a track names an image or keypoint the model lacks")
    xys = np.empty((len(track_images), 2))
    by_image = np.argsort(image_index, kind="stable")
    bounds = np.searchsorted(image_index[by_image], np.arange(len(images) + 1))
    for i, im in enumerate(images):
        rows = by_image[bounds[i]:bounds[i + 1]]
        if len(rows):
            xys[rows] = im.xys[track_idxs[rows]]
    return ModelTracks(point_index, image_index, track_images, track_idxs, xys)
