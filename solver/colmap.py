"""COLMAP models as the CLI and the service take them: a folder or a .zip of one, read into
a BAL problem with its mapping, and a solution written back as a model, a folder or a .zip.

The file format is `solver.colmap_format`, the change of frame `solver.colmap_convert`;
docs/colmap.md is the user's description.
"""

from __future__ import annotations

import io
import os
import posixpath
import zipfile
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from .bal import BALProblem
from .colmap_convert import (
    SUPPORTED_MODELS,
    ColmapMapping,
    apply_solution,
    bal_to_colmap,
    colmap_to_bal,
)
from .colmap_format import (
    FILES,
    SUFFIX,
    ColmapFormatError,
    ColmapModel,
    ModelFormat,
    model_bytes,
    parse_model,
    read_model,
    write_model,
)

if TYPE_CHECKING:
    from .colmap_model import ModelMapping
    from .model_problem import ModelProblem

__all__ = [
    "ColmapFormatError",
    "ColmapMapping",
    "ColmapModel",
    "SIGMA_FILE",
    "read_model",
    "read_observation_sigmas",
    "read_model_zip",
    "read_problem",
    "read_problem_zip",
    "read_shared_problem",
    "shared_intrinsics_reason",
    "solution_model",
    "write_model",
    "write_model_zip",
]

MAX_ZIP_BYTES = 2**31  # most decompressed bytes read from an archive's three files


SIGMA_FILE = "observation_sigmas.txt"  # optional per-observation sigmas beside a model


def read_problem(folder: str | os.PathLike, observation_sigma_px: float = 1.0, *,
                 model: ColmapModel | None = None) -> tuple[BALProblem, ColmapMapping]:
    """The BAL problem of the COLMAP model in `folder`, one BAL camera per image, and the
    mapping to write its solution back (errors name the file and line inside `folder`).
    With an `observation_sigmas.txt` in `folder` (`read_observation_sigmas`) the problem
    holds per-observation sigmas, `observation_sigma_px` for the observations it omits.
    `model` is the model of `folder` where it has been read already."""
    model = model or read_model(folder)
    try:
        problem, mapping = colmap_to_bal(model)
    except ColmapFormatError as err:
        raise err.within(folder) from None
    sigma = read_observation_sigmas(folder, mapping.keypoints, observation_sigma_px)
    if sigma is not None:
        problem = BALProblem(problem.cameras, problem.points, problem.camera_index,
                             problem.point_index, problem.observations, sigma)
    return problem, mapping


def read_shared_problem(folder: str | os.PathLike, observation_sigma_px: float = 1.0, *,
                        model: ColmapModel | None = None
                        ) -> tuple[ModelProblem, ModelMapping]:
    """The COLMAP model in `folder` as a ModelProblem whose shared cameras stay shared
    (`solver.colmap_model`; solve it with `solver.model_problem.solve_model`, write it back
    with `model_to_colmap` and `write_model`); sigmas and `model` as for `read_problem`."""
    from .colmap_model import colmap_to_model  # scipy.sparse: only where it is needed

    model = model or read_model(folder)
    try:
        problem, mapping = colmap_to_model(model)
    except ColmapFormatError as err:
        raise err.within(folder) from None
    sigma = read_observation_sigmas(folder, mapping.keypoints, observation_sigma_px)
    if sigma is not None:
        problem.observation_sigma = sigma
        mapping.initial.observation_sigma = sigma
    return problem, mapping


def shared_intrinsics_reason(model: ColmapModel) -> str | None:
    """Why `model` needs the shared-intrinsics path (`read_shared_problem`), or None when
    one BAL camera per image (`read_problem`) holds it exactly: a camera shared by several
    images, or a camera model BAL's camera lacks (PINHOLE with fx != fy, OPENCV, ...)."""
    counts: dict[int, int] = {}
    for image in model.images.values():
        counts[image.camera_id] = counts.get(image.camera_id, 0) + 1
    for cam in model.cameras.values():
        if counts.get(cam.camera_id, 0) > 1:
            return f"camera {cam.camera_id} is shared by {counts[cam.camera_id]} images"
    for cam in model.cameras.values():
        if cam.model not in SUPPORTED_MODELS:
            return f"camera {cam.camera_id} is {cam.model}"
        if cam.model == "PINHOLE" and cam.params[0] != cam.params[1]:
            return f"camera {cam.camera_id} is PINHOLE with fx != fy"
    return None


def read_observation_sigmas(folder: str | os.PathLike, keypoints: np.ndarray,
                            default: float = 1.0) -> np.ndarray | None:
    """Per-observation sigmas (pixels) from `folder`/observation_sigmas.txt, or None when
    there is no such file. Each line is ``IMAGE_ID POINT2D_IDX SIGMA_PX`` (the keypoint
    as images.txt numbers it, from 0), ``#`` starts a comment; observation k is keypoint
    ``keypoints[k]`` = (image id, point2D idx). Observations the file omits get `default`.
    A line that is not three numbers, a sigma that is not positive and finite, a keypoint
    that observes no point of the model, or one given twice is a ColmapFormatError naming
    the file and the line."""
    path = Path(folder) / SIGMA_FILE
    if not path.is_file():
        return None
    return parse_observation_sigmas(path.read_bytes(), str(path), keypoints, default)


def parse_observation_sigmas(data: bytes, name: str, keypoints: np.ndarray,
                             default: float = 1.0) -> np.ndarray:
    """`read_observation_sigmas` of the side file's bytes; `name` names it in errors. A
    NaN `default` marks the observations the file omits, for `fill_omitted_sigmas`."""
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as err:
        raise ColmapFormatError(name, 0, f"not a UTF-8 text file: {err}") from None
    keys = np.asarray(keypoints, dtype=np.int64).reshape(-1, 2)
    index = {(i, k): n for n, (i, k) in enumerate(keys.tolist())}
    images = {i for i, _ in keys.tolist()}
    sigma = np.full(len(keys), float(default))
    given: dict[int, int] = {}
    for number, line in enumerate(text.splitlines(), 1):
        fields = line.split("#", 1)[0].split()
        if not fields:
            continue
        if len(fields) != 3:
            raise ColmapFormatError(name, number, "expected 3 fields 'IMAGE_ID "
                                    f"POINT2D_IDX SIGMA_PX', found {len(fields)}")
        try:
            image_id, idx = int(fields[0]), int(fields[1])
        except ValueError:
            raise ColmapFormatError(name, number, "IMAGE_ID and POINT2D_IDX must be "
                                    f"integers, found {fields[0]!r} {fields[1]!r}") from None
        try:
            value = float(fields[2])
        except ValueError:
            raise ColmapFormatError(name, number, "SIGMA_PX is not a number: "
                                    f"{fields[2]!r}") from None
        if not (np.isfinite(value) and value > 0):
            raise ColmapFormatError(name, number, "SIGMA_PX must be positive and "
                                    f"finite, found {fields[2]}")
        k = index.get((image_id, idx))
        if k is None:
            reason = (f"image {image_id} has no observation in the model (no such image, "
                      "or none of its keypoints observes a 3D point)" if image_id not in images
                      else f"keypoint {idx} of image {image_id} observes no 3D point")
            raise ColmapFormatError(name, number, reason)
        if k in given:
            raise ColmapFormatError(name, number, f"keypoint {idx} of image "
                                    f"{image_id} was already given on line {given[k]}")
        given[k] = number
        sigma[k] = value
    return sigma


def read_problem_zip(source: bytes | str | os.PathLike, *, max_bytes: int = MAX_ZIP_BYTES,
                     observation_sigma_px: float = 1.0) -> tuple[BALProblem, ColmapMapping]:
    """The BAL problem of the COLMAP model in a .zip (see read_model_zip), and the mapping
    to write its solution back; with an `observation_sigmas.txt` beside the model's files,
    its sigmas (`observation_sigma_px` for the observations it omits)."""
    model, side = _read_zip(source, max_bytes)
    name = "the archive" if isinstance(source, bytes | bytearray) else str(source)
    try:
        problem, mapping = colmap_to_bal(model)
        if side is not None:
            sigma = parse_observation_sigmas(side[1], side[0], mapping.keypoints,
                                             observation_sigma_px)
            problem = BALProblem(problem.cameras, problem.points, problem.camera_index,
                                 problem.point_index, problem.observations, sigma)
    except ColmapFormatError as err:
        raise ColmapFormatError(f"{name}:{err.file}", err.line, err.reason) from None
    return problem, mapping


def fill_omitted_sigmas(problem: BALProblem, default: float) -> BALProblem:
    """`problem` with the sigmas a side file omitted (NaN: `parse_observation_sigmas`
    with a NaN default) set to `default`; `problem` itself when there are none."""
    sigma = problem.observation_sigma
    if sigma is None or not np.isnan(sigma).any():
        return problem
    return BALProblem(problem.cameras, problem.points, problem.camera_index,
                      problem.point_index, problem.observations,
                      np.where(np.isnan(sigma), float(default), sigma))


def solution_model(problem: BALProblem, cameras: np.ndarray, points: np.ndarray,
                   mapping: ColmapMapping | None = None,
                   fmt: ModelFormat = "text") -> ColmapModel:
    """The COLMAP model of a solution: written into the model it came from when there is
    a `mapping`, else a new model holding the BAL problem (`bal_to_colmap`)."""
    if mapping is not None:
        model = apply_solution(mapping, cameras, points)
    else:
        model = bal_to_colmap(problem.with_solution(cameras, points))
    model.format = fmt
    return model


def read_model_zip(source: bytes | str | os.PathLike, *,
                   max_bytes: int = MAX_ZIP_BYTES) -> ColmapModel:
    """The COLMAP model in a .zip (bytes or a path): its three files at the top or in one
    folder (e.g. sparse/0/), binary preferred over text in the same folder. An archive
    with no complete model, or several, is an error that says what it holds; so is one
    whose three files would decompress to more than `max_bytes`."""
    return _read_zip(source, max_bytes)[0]


def _read_zip(source: bytes | str | os.PathLike, max_bytes: int
              ) -> tuple[ColmapModel, tuple[str, bytes] | None]:
    """The model in the archive, and (path, bytes) of the sigma side file beside its files
    (None when there is none); the side file counts against `max_bytes` too."""
    name = "the archive" if isinstance(source, bytes | bytearray) else str(source)
    try:
        archive = zipfile.ZipFile(io.BytesIO(bytes(source)) if isinstance(
            source, bytes | bytearray) else Path(source))
    except (zipfile.BadZipFile, OSError) as err:
        raise ColmapFormatError(name, 0, f"not a readable .zip archive: {err}") from None
    with archive:
        folder, fmt, members = _find_model(archive, name)
        side_path = posixpath.join(folder, SIGMA_FILE)
        side_info = next((i for i in archive.infolist() if i.filename == side_path), None)
        total = sum(m.file_size for m in members.values()) + (
            side_info.file_size if side_info is not None else 0)
        if total > max_bytes:
            raise ColmapFormatError(name, 0, f"the model's files hold {total} bytes "
                                    f"decompressed, more than the limit of {max_bytes}")
        try:
            data = {kind: archive.read(member) for kind, member in members.items()}
            side = None if side_info is None else (side_path, archive.read(side_info))
        except (zipfile.BadZipFile, OSError, NotImplementedError, RuntimeError) as err:
            raise ColmapFormatError(name, 0, f"cannot extract the model: {err}") from None
    try:
        return parse_model(data, fmt), side
    except ColmapFormatError as err:
        raise ColmapFormatError(f"{name}:{posixpath.join(folder, err.file)}", err.line,
                                err.reason) from None


def _find_model(archive: zipfile.ZipFile, name: str
                ) -> tuple[str, ModelFormat, dict[str, zipfile.ZipInfo]]:
    """The folder inside the archive that holds a complete model, its format, its files."""
    folders: dict[str, dict[str, zipfile.ZipInfo]] = {}
    for info in archive.infolist():
        path = info.filename
        if info.is_dir() or path.startswith("__MACOSX/"):
            continue
        folders.setdefault(posixpath.dirname(path), {})[posixpath.basename(path)] = info
    found = []
    for folder, files in sorted(folders.items()):
        for fmt in ("binary", "text"):
            names = [kind + SUFFIX[fmt] for kind in FILES]
            if all(n in files for n in names):
                found.append((folder, fmt, {kind: files[n] for kind, n in
                                            zip(FILES, names, strict=True)}))
                break
    if len(found) == 1:
        return found[0]
    if not found:
        listed = ", ".join(i.filename for i in archive.infolist()[:10]) or "nothing"
        raise ColmapFormatError(
            name, 0, "the archive holds no COLMAP model (cameras, images and points3D, all "
            f".txt or all .bin, in one folder); it holds {listed}")
    raise ColmapFormatError(
        name, 0, f"the archive holds {len(found)} COLMAP models, in "
        f"{', '.join(repr(f or '.') + '/' for f, _, _ in found)}: send one")


def write_model_zip(model: ColmapModel, fmt: ModelFormat | None = None,
                    folder: str = "") -> bytes:
    """A .zip holding the three files of `model` in `fmt` (its own format by default),
    inside `folder` of the archive (the top by default)."""
    fmt = fmt or model.format
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w", compression=zipfile.ZIP_DEFLATED) as archive:
        for kind, data in model_bytes(model, fmt).items():
            archive.writestr(posixpath.join(folder, kind + SUFFIX[fmt]), data)
    return buffer.getvalue()
