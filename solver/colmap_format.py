"""COLMAP sparse models: the file format of `cameras`, `images` and `points3D`, text and binary.

Written from COLMAP's documented output format (https://colmap.github.io/format.html), so
the solver needs no pycolmap. This module only reads and writes: it keeps every value of a
model as it is (ids, names, colours, keypoints without a 3D point, tracks and their
`POINT2D_IDX`), and checks that the three files agree with each other. Turning a model into
a bundle-adjustment problem is `solver.colmap_convert`.

Text (`.txt`): `#` starts a comment line; `cameras.txt` has one line per camera
``CAMERA_ID MODEL WIDTH HEIGHT PARAMS[]``; `images.txt` two lines per image,
``IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME`` then ``X Y POINT3D_ID`` repeated (-1: the
keypoint has no 3D point; the line may be empty); `points3D.txt` one line per point
``POINT3D_ID X Y Z R G B ERROR (IMAGE_ID POINT2D_IDX)...``. Floats are written with
Python's shortest exact representation, so text round-trips bit for bit.

Binary (`.bin`, little endian): each file starts with a uint64 count; a camera is int32 id,
int32 model id, uint64 width, uint64 height, float64 params; an image int32 id, 4+3
float64 (qvec, tvec), int32 camera id, the NUL-terminated name, uint64 count and
(float64 x, float64 y, int64 point3D id) per keypoint; a point uint64 id, 3 float64,
3 uint8 colour, float64 error, uint64 track length and (int32 image id, int32 point2D
index) per track element.
"""

from __future__ import annotations

import os
import struct
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np

from .bal import decimal_numbers
from .errors import SolverError

__all__ = [
    "CAMERA_MODELS",
    "ColmapCamera",
    "ColmapFormatError",
    "ColmapImage",
    "ColmapModel",
    "ColmapPoint",
    "ModelFormat",
    "check_model",
    "model_files",
    "parse_model",
    "read_model",
    "write_model",
]

ModelFormat = Literal["text", "binary"]
FILES = ("cameras", "images", "points3D")
SUFFIX = {"text": ".txt", "binary": ".bin"}

# COLMAP's camera models: name -> (model id, number of parameters).
CAMERA_MODELS: dict[str, tuple[int, int]] = {
    "SIMPLE_PINHOLE": (0, 3),
    "PINHOLE": (1, 4),
    "SIMPLE_RADIAL": (2, 4),
    "RADIAL": (3, 5),
    "OPENCV": (4, 8),
    "OPENCV_FISHEYE": (5, 8),
    "FULL_OPENCV": (6, 12),
    "FOV": (7, 5),
    "SIMPLE_RADIAL_FISHEYE": (8, 4),
    "RADIAL_FISHEYE": (9, 5),
    "THIN_PRISM_FISHEYE": (10, 12),
    "RAD_TAN_THIN_PRISM_FISHEYE": (11, 16),
}
_MODEL_BY_ID = {model_id: name for name, (model_id, _) in CAMERA_MODELS.items()}
_KEYPOINT = np.dtype([("x", "<f8"), ("y", "<f8"), ("point3D_id", "<i8")])
_INT32 = (-(2**31), 2**31 - 1)


class ColmapFormatError(SolverError, ValueError):
    """A COLMAP model that cannot be read: `file` is the file's name (cameras.txt, ...),
    `line` the 1-based line of a text file (0 when no line applies)."""

    def __init__(self, file: str, line: int, reason: str) -> None:
        self.file = file
        self.line = line
        self.reason = reason
        where = f"{file} line {line}" if line > 0 else file
        super().__init__(f"{where}: {reason}")

    def within(self, folder: str | os.PathLike) -> ColmapFormatError:
        """The same error with the file named inside `folder` (for messages)."""
        return ColmapFormatError(str(Path(folder) / self.file), self.line, self.reason)


@dataclass(eq=False)
class ColmapCamera:
    """One COLMAP camera (intrinsics, possibly shared by several images)."""

    camera_id: int
    model: str
    width: int
    height: int
    params: np.ndarray
    line: int = field(default=0, compare=False)  # its line in cameras.txt (0: binary)


@dataclass(eq=False)
class ColmapImage:
    """One registered image: world-to-camera pose (Hamilton quaternion w, x, y, z and
    translation), its camera, its name and its keypoints (n x 2 pixels, n point3D ids)."""

    image_id: int
    qvec: np.ndarray
    tvec: np.ndarray
    camera_id: int
    name: str
    xys: np.ndarray
    point3D_ids: np.ndarray
    line: int = field(default=0, compare=False)


@dataclass(eq=False)
class ColmapPoint:
    """One 3D point, its colour, its mean reprojection error (pixels) and its track."""

    point3D_id: int
    xyz: np.ndarray
    rgb: np.ndarray
    error: float
    image_ids: np.ndarray
    point2D_idxs: np.ndarray
    line: int = field(default=0, compare=False)


@dataclass(eq=False)
class ColmapModel:
    """A sparse model; each dict keeps the order of its file. `comments` are extra comment
    lines written at the top of cameras.txt (the writer's own notes, e.g. split cameras)."""

    cameras: dict[int, ColmapCamera]
    images: dict[int, ColmapImage]
    points: dict[int, ColmapPoint]
    format: ModelFormat = "text"
    comments: list[str] = field(default_factory=list)

    def file_name(self, kind: str) -> str:
        """The name of one of its files in its own format (e.g. 'images.bin')."""
        return kind + SUFFIX[self.format]


# ---------------------------------------------------------------- finding the files


def model_files(folder: str | os.PathLike) -> tuple[ModelFormat, dict[str, Path]]:
    """The format of the model in `folder` and its three files. Binary wins when both
    are complete (COLMAP's rule); a folder with neither set is an error naming what is
    missing."""
    folder = Path(folder)
    if not folder.is_dir():
        raise ColmapFormatError(str(folder), 0, "not a folder holding a COLMAP model")
    found: dict[ModelFormat, dict[str, Path]] = {
        fmt: {kind: folder / (kind + suffix) for kind in FILES}
        for fmt, suffix in (("binary", ".bin"), ("text", ".txt"))
    }
    for fmt in ("binary", "text"):
        if all(p.is_file() for p in found[fmt].values()):
            return fmt, found[fmt]
    partial = [p.name for paths in found.values() for p in paths.values() if p.is_file()]
    have = f" (it holds only {', '.join(partial)})" if partial else ""
    raise ColmapFormatError(
        str(folder), 0, "a COLMAP model needs cameras, images and points3D, all .txt or "
        f"all .bin{have}")


def read_model(folder: str | os.PathLike) -> ColmapModel:
    """Read the COLMAP model in `folder` (.bin preferred over .txt, as COLMAP does)."""
    fmt, paths = model_files(folder)
    try:
        return parse_model({kind: path.read_bytes() for kind, path in paths.items()}, fmt)
    except ColmapFormatError as err:
        raise err.within(folder) from None


def parse_model(data: dict[str, bytes], fmt: ModelFormat) -> ColmapModel:
    """A model from the bytes of its three files (keys 'cameras', 'images', 'points3D'),
    checked for consistency: every image's camera exists, every track element names an
    existing keypoint that names the point back, and every keypoint's point lists it."""
    if fmt == "text":
        model = ColmapModel(_cameras_text(data["cameras"]), _images_text(data["images"]),
                            _points_text(data["points3D"]), "text")
    else:
        model = ColmapModel(_cameras_binary(data["cameras"]), _images_binary(data["images"]),
                            _points_binary(data["points3D"]), "binary")
    check_model(model)
    return model


def write_model(model: ColmapModel, folder: str | os.PathLike,
                fmt: ModelFormat | None = None) -> list[Path]:
    """Write the three files of `model` into `folder` (created if needed) in `fmt` (the
    model's own format by default); returns their paths. Refuses a folder that holds a
    model in the other format, which COLMAP (binary first) or this reader could read
    instead of the new one."""
    fmt = fmt or model.format
    folder = Path(folder)
    other = "text" if fmt == "binary" else "binary"
    stale = [kind + SUFFIX[other] for kind in FILES if (folder / (kind + SUFFIX[other])).exists()]
    if stale:
        raise ColmapFormatError(
            str(folder), 0, f"the folder already holds {', '.join(stale)}: a reader could "
            f"take those instead of the new {fmt} model; write to another folder")
    folder.mkdir(parents=True, exist_ok=True)
    paths = []
    for kind, data in model_bytes(model, fmt).items():
        path = folder / (kind + SUFFIX[fmt])
        path.write_bytes(data)
        paths.append(path)
    return paths


def model_bytes(model: ColmapModel, fmt: ModelFormat | None = None) -> dict[str, bytes]:
    """The bytes of the three files of `model` in `fmt`, keyed 'cameras', 'images',
    'points3D'."""
    fmt = fmt or model.format
    check_model(model)
    if fmt == "text":
        return {"cameras": _cameras_text_bytes(model), "images": _images_text_bytes(model),
                "points3D": _points_text_bytes(model)}
    return {"cameras": _cameras_binary_bytes(model), "images": _images_binary_bytes(model),
            "points3D": _points_binary_bytes(model)}


# ---------------------------------------------------------------- text


def _text_lines(data: bytes, file: str) -> list[str]:
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as err:
        line = data.count(b"\n", 0, err.start) + 1
        raise ColmapFormatError(file, line, f"not UTF-8 text (byte {err.start})") from None
    return text.splitlines()


def _content(line: str) -> bool:
    stripped = line.strip()
    return bool(stripped) and not stripped.startswith("#")


def _integer(token: str, what: str, file: str, line: int, low: int, high: int) -> int:
    try:
        value = int(token)
    except ValueError:
        raise ColmapFormatError(file, line, f"{what} is not an integer: {token!r}") from None
    if not low <= value <= high:
        raise ColmapFormatError(file, line, f"{what} {value} is out of range [{low}, {high}]")
    return value


def _int_array(tokens: list[str], what: str, file: str, line: int, low: int,
               high: int) -> np.ndarray:
    """Integers in [low, high] (high < 2^63) as int64, in one numpy call; on a bad token,
    the error of the first one."""
    try:
        values = np.array(tokens, dtype=np.int64)
    except (ValueError, OverflowError):
        values = None
    if values is None or (len(values) and (values.min() < low or values.max() > high)):
        for token in tokens:
            _integer(token, what, file, line, low, high)
    return values


def _floats(tokens: list[str], what: str, file: str, line: int) -> np.ndarray:
    try:
        return np.array([float(t) for t in tokens], dtype=np.float64)
    except ValueError:
        bad = next(t for t in tokens if not _is_float(t))
        raise ColmapFormatError(file, line, f"{what} is not a number: {bad!r}") from None


def _is_float(token: str) -> bool:
    try:
        float(token)
    except ValueError:
        return False
    return True


def _unique(items: dict, key: int, what: str, file: str, line: int) -> None:
    if key in items:
        raise ColmapFormatError(file, line, f"{what} {key} appears twice")


def _cameras_text(data: bytes) -> dict[int, ColmapCamera]:
    file = "cameras.txt"
    cameras: dict[int, ColmapCamera] = {}
    for number, text in enumerate(_text_lines(data, file), start=1):
        if not _content(text):
            continue
        fields = text.split()
        if len(fields) < 4:
            raise ColmapFormatError(
                file, number, "a camera line must be 'CAMERA_ID MODEL WIDTH HEIGHT "
                f"PARAMS[]', found {len(fields)} field(s)")
        camera_id = _integer(fields[0], "CAMERA_ID", file, number, *_INT32)
        model = fields[1]
        if model not in CAMERA_MODELS:
            raise ColmapFormatError(file, number, f"unknown camera model {model!r}")
        expected = CAMERA_MODELS[model][1]
        if len(fields) - 4 != expected:
            raise ColmapFormatError(
                file, number, f"camera model {model} has {expected} parameters, found "
                f"{len(fields) - 4}")
        width = _integer(fields[2], "WIDTH", file, number, 0, 2**64 - 1)
        height = _integer(fields[3], "HEIGHT", file, number, 0, 2**64 - 1)
        _unique(cameras, camera_id, "CAMERA_ID", file, number)
        cameras[camera_id] = ColmapCamera(camera_id, model, width, height,
                                          _floats(fields[4:], "a parameter", file, number),
                                          number)
    return cameras


def _keypoints(line: str) -> tuple[np.ndarray, np.ndarray] | None:
    """(xys, point3D_ids) of a keypoint line from one conversion of its numbers, or None
    where the line-by-line checks must say what is wrong with it (or it has none)."""
    tokens = _decimal_tokens(line)
    if tokens is None or not len(tokens[0]) or len(tokens[0]) % 3:
        return None
    values, _, not_integer = tokens
    table = values.reshape(-1, 3)
    ids = table[:, 2]
    if not_integer[2::3].any() or np.any((ids < -1) | (ids >= 2.0**53)):
        return None
    return table[:, :2].copy(), ids.astype(np.int64)


def _images_text(data: bytes) -> dict[int, ColmapImage]:
    file = "images.txt"
    lines = _text_lines(data, file)
    images: dict[int, ColmapImage] = {}
    i = 0
    while i < len(lines):
        text = lines[i]
        i += 1
        if not _content(text):
            continue
        number = i
        fields = text.split()
        if len(fields) < 10:
            raise ColmapFormatError(
                file, number, "an image line must be 'IMAGE_ID QW QX QY QZ TX TY TZ "
                f"CAMERA_ID NAME', found {len(fields)} field(s)")
        image_id = _integer(fields[0], "IMAGE_ID", file, number, *_INT32)
        pose = _floats(fields[1:8], "a pose value", file, number)
        camera_id = _integer(fields[8], "CAMERA_ID", file, number, *_INT32)
        name = " ".join(fields[9:])
        # The keypoint line follows the image line directly, and may be empty.
        keypoint_line = lines[i] if i < len(lines) else ""
        i += 1
        fast = _keypoints(keypoint_line)
        if fast is not None:
            _unique(images, image_id, "IMAGE_ID", file, number)
            images[image_id] = ColmapImage(image_id, pose[:4], pose[4:], camera_id, name,
                                           *fast, number)
            continue
        keypoints = keypoint_line.split()
        if len(keypoints) % 3:
            raise ColmapFormatError(
                file, number + 1, "the keypoint line of an image must be 'X Y POINT3D_ID' "
                f"repeated, found {len(keypoints)} fields (not a multiple of 3)")
        ids = _int_array(keypoints[2::3], "POINT3D_ID", file, number + 1, -1, 2**63 - 1)
        try:
            xys = np.array(keypoints, dtype=np.float64).reshape(-1, 3)[:, :2].copy()
        except ValueError:
            xys = _floats([t for k, t in enumerate(keypoints) if k % 3 != 2],
                          "a keypoint coordinate", file, number + 1)
        _unique(images, image_id, "IMAGE_ID", file, number)
        images[image_id] = ColmapImage(image_id, pose[:4], pose[4:], camera_id, name, xys,
                                       ids, number)
    return images


def _points_text(data: bytes) -> dict[int, ColmapPoint]:
    """points3D.txt's points: converted all at once where every field is well formed
    (`_points_columns`), else read line by line, whose error names the first bad line."""
    lines = _text_lines(data, "points3D.txt")
    points = _points_columns(lines)
    return _points_text_lines(lines) if points is None else points


_POINT_FIELDS = 8  # POINT3D_ID X Y Z R G B ERROR, then the track's pairs
_DIGITS = np.zeros(256, dtype=bool)
_DIGITS[list(b"0123456789+-")] = True
_NUMBER_BYTES = _DIGITS.copy()
_NUMBER_BYTES[list(b".eEnaifNAIFty \t\n")] = True


def _decimal_tokens(text: str) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """Every whitespace-separated token of `text` (lines of numbers, no comments) as
    float64 (`bal.decimal_numbers`), with the line of each token and whether it is more
    than an optional sign and digits (not an integer); None where a byte is outside decimal
    numbers or a token is not a number."""
    try:
        raw = text.encode("ascii")
    except UnicodeEncodeError:
        return None
    byte = np.frombuffer(raw, dtype=np.uint8)
    if not _NUMBER_BYTES[byte].all():
        return None
    space = byte <= 32  # space, tab or newline: the only such bytes _NUMBER_BYTES lets by
    starts = np.flatnonzero(~space[1:] & space[:-1]) + 1
    if len(byte) and not space[0]:
        starts = np.r_[0, starts]
    values = decimal_numbers(raw, starts)
    if values is None:
        return None
    token_line = np.searchsorted(np.flatnonzero(byte == 10), starts)
    not_integer = np.zeros(len(values), dtype=bool)
    not_integer[np.searchsorted(starts, np.flatnonzero(~_DIGITS[byte] & ~space),
                                side="right") - 1] = True
    return values, token_line, not_integer


def _points_columns(lines: list[str]) -> dict[int, ColmapPoint] | None:
    """The points of points3D.txt's `lines` from one numpy conversion of all their numbers
    (100 000 points: ~0.4 s, line by line ~2.3 s), or None where any line breaks a rule
    `_points_text_lines` checks, which then reads the file and says which: a field count,
    a byte outside decimal numbers, an integer field with more than digits and a sign, a
    value out of its range, an id given twice or past 2^53."""
    numbers = [n for n, line in enumerate(lines, start=1)
               if (text := line.lstrip()) and not text.startswith("#")]
    numbers_of = _decimal_tokens("\n".join(lines[n - 1] for n in numbers))
    if numbers_of is None:
        return None
    values, token_line, not_integer = numbers_of
    counts = np.bincount(token_line, minlength=len(numbers))
    if len(counts) != len(numbers) or np.any(counts < _POINT_FIELDS) or np.any(counts % 2):
        return None
    field = np.arange(len(values)) - (np.cumsum(counts) - counts)[token_line]
    integer = (field == 0) | ((field >= 4) & (field <= 6)) | (field >= _POINT_FIELDS)
    if (integer & not_integer).any():
        return None
    table = values[field < _POINT_FIELDS].reshape(-1, _POINT_FIELDS)
    track = values[field >= _POINT_FIELDS].reshape(-1, 2)
    ids, rgb = table[:, 0], table[:, 4:7]
    low, high = _INT32
    if (np.any((ids < 0) | (ids >= 2.0**53)) or np.any((rgb < 0) | (rgb > 255))
            or np.any((track < low) | (track > high))):
        return None
    id_list = ids.astype(np.int64).tolist()
    if len(set(id_list)) != len(id_list):
        return None
    xyz, colours, error = table[:, 1:4].copy(), rgb.astype(np.uint8), table[:, 7].tolist()
    image_ids = track[:, 0].astype(np.int64)
    point2d = track[:, 1].astype(np.int64)
    ends = np.cumsum((counts - _POINT_FIELDS) // 2).tolist()
    points: dict[int, ColmapPoint] = {}
    first = 0
    for k, (number, end) in enumerate(zip(numbers, ends, strict=True)):
        points[id_list[k]] = ColmapPoint(id_list[k], xyz[k], colours[k], error[k],
                                         image_ids[first:end], point2d[first:end], number)
        first = end
    return points


def _points_text_lines(lines: list[str]) -> dict[int, ColmapPoint]:
    """points3D.txt read one line at a time, each field checked (the first bad one is the
    error)."""
    file = "points3D.txt"
    points: dict[int, ColmapPoint] = {}
    for number, text in enumerate(lines, start=1):
        if not _content(text):
            continue
        fields = text.split()
        if len(fields) < 8 or (len(fields) - 8) % 2:
            raise ColmapFormatError(
                file, number, "a point line must be 'POINT3D_ID X Y Z R G B ERROR' and "
                f"(IMAGE_ID POINT2D_IDX) pairs, found {len(fields)} field(s)")
        point_id = _integer(fields[0], "POINT3D_ID", file, number, 0, 2**64 - 1)
        xyz = _floats(fields[1:4], "a coordinate", file, number)
        rgb = np.array([_integer(t, "a colour", file, number, 0, 255) for t in fields[4:7]],
                       dtype=np.uint8)
        error = float(_floats(fields[7:8], "ERROR", file, number)[0])
        track = _int_array(fields[8:], "a track entry", file, number, *_INT32)
        _unique(points, point_id, "POINT3D_ID", file, number)
        points[point_id] = ColmapPoint(point_id, xyz, rgb, error, track[0::2].copy(),
                                       track[1::2].copy(), number)
    return points


def _num(value: float) -> str:
    return repr(float(value))


def _cameras_text_bytes(model: ColmapModel) -> bytes:
    out = ["# Camera list with one line of data per camera:",
           "#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]",
           f"# Number of cameras: {len(model.cameras)}",
           *(f"# {comment}" for comment in model.comments)]
    for c in model.cameras.values():
        out.append(" ".join([str(c.camera_id), c.model, str(c.width), str(c.height),
                             *map(_num, c.params.tolist())]))
    return ("\n".join(out) + "\n").encode()


def _images_text_bytes(model: ColmapModel) -> bytes:
    count = sum(len(im.point3D_ids) for im in model.images.values())
    mean = count / len(model.images) if model.images else 0.0
    out = ["# Image list with two lines of data per image:",
           "#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME",
           "#   POINTS2D[] as (X, Y, POINT3D_ID)",
           f"# Number of images: {len(model.images)}, mean observations per image: {mean}"]
    for im in model.images.values():
        out.append(" ".join([str(im.image_id), *map(_num, im.qvec.tolist()),
                             *map(_num, im.tvec.tolist()), str(im.camera_id), im.name]))
        out.append(" ".join(f"{x!r} {y!r} {p}" for (x, y), p in
                            zip(im.xys.tolist(), im.point3D_ids.tolist(), strict=True)))
    return ("\n".join(out) + "\n").encode()


def _points_text_bytes(model: ColmapModel) -> bytes:
    lengths = sum(len(p.image_ids) for p in model.points.values())
    mean = lengths / len(model.points) if model.points else 0.0
    out = ["# 3D point list with one line of data per point:",
           "#   POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)",
           f"# Number of points: {len(model.points)}, mean track length: {mean}"]
    for p in model.points.values():
        track = " ".join(f"{i} {k}" for i, k in
                         zip(p.image_ids.tolist(), p.point2D_idxs.tolist(), strict=True))
        out.append(" ".join([str(p.point3D_id), *map(_num, p.xyz.tolist()),
                             *map(str, p.rgb.tolist()), _num(p.error), track]).rstrip())
    return ("\n".join(out) + "\n").encode()


# ---------------------------------------------------------------- binary


class _Cursor:
    """Reads little-endian records from the bytes of one binary file; a short read is a
    ColmapFormatError naming the file, the record and the byte offset."""

    def __init__(self, data: bytes, file: str) -> None:
        self.raw = bytes(data)
        self.data = memoryview(self.raw)
        self.file = file
        self.at = 0
        self.record = "the header"

    def take(self, size: int) -> memoryview:
        if size < 0 or self.at + size > len(self.data):
            self.fail(f"the file ends inside {self.record}, at byte {len(self.data)}: it is "
                      "truncated or not a COLMAP binary file")
        view = self.data[self.at:self.at + size]
        self.at += size
        return view

    def unpack(self, fmt: str) -> tuple:
        layout = struct.Struct("<" + fmt)
        return layout.unpack(self.take(layout.size))

    def array(self, dtype: np.dtype | str, count: int) -> np.ndarray:
        dtype = np.dtype(dtype)
        if count > (len(self.data) - self.at) // dtype.itemsize:
            self.take(count * dtype.itemsize)  # fails with the truncation message
        return np.frombuffer(self.take(count * dtype.itemsize), dtype=dtype).copy()

    def name(self) -> str:
        end = self.raw.find(b"\0", self.at)
        if end < 0:
            self.fail(f"the name of {self.record} has no terminating NUL byte")
        raw = bytes(self.take(end + 1 - self.at)[:-1])
        try:
            return raw.decode("utf-8")
        except UnicodeDecodeError:
            self.fail(f"the name of {self.record} is not UTF-8: {raw[:60]!r}")

    def done(self) -> None:
        if self.at != len(self.data):
            self.fail(f"{len(self.data) - self.at} bytes follow the last record (byte "
                      f"{self.at}): the count at the start does not match the content")

    def fail(self, reason: str):
        raise ColmapFormatError(self.file, 0, reason)


def _cameras_binary(data: bytes) -> dict[int, ColmapCamera]:
    cur = _Cursor(data, "cameras.bin")
    (count,) = cur.unpack("Q")
    cameras: dict[int, ColmapCamera] = {}
    for k in range(count):
        cur.record = f"camera {k} (byte {cur.at})"
        camera_id, model_id, width, height = cur.unpack("iiQQ")
        model = _MODEL_BY_ID.get(model_id)
        if model is None:
            cur.fail(f"camera {camera_id} has an unknown camera model id {model_id}")
        if camera_id in cameras:
            cur.fail(f"CAMERA_ID {camera_id} appears twice")
        params = cur.array("<f8", CAMERA_MODELS[model][1])
        cameras[camera_id] = ColmapCamera(camera_id, model, width, height, params)
    cur.done()
    return cameras


def _images_binary(data: bytes) -> dict[int, ColmapImage]:
    cur = _Cursor(data, "images.bin")
    (count,) = cur.unpack("Q")
    images: dict[int, ColmapImage] = {}
    for k in range(count):
        cur.record = f"image {k} (byte {cur.at})"
        image_id, *pose, camera_id = cur.unpack("i7di")
        name = cur.name()
        (num_keypoints,) = cur.unpack("Q")
        keypoints = cur.array(_KEYPOINT, num_keypoints)
        if image_id in images:
            cur.fail(f"IMAGE_ID {image_id} appears twice")
        xys = np.column_stack([keypoints["x"], keypoints["y"]]).reshape(-1, 2)
        images[image_id] = ColmapImage(image_id, np.array(pose[:4]), np.array(pose[4:]),
                                       camera_id, name, xys,
                                       keypoints["point3D_id"].astype(np.int64))
    cur.done()
    return images


# Track entries gathered at a time (an index of 64 bytes each while they are).
TRACK_CHUNK = 1 << 18
# A points3D.bin record's fixed part: POINT3D_ID, X Y Z, R G B, ERROR, track length.
_POINT_HEAD = np.dtype([("id", "<u8"), ("xyz", "<f8", (3,)), ("rgb", "u1", (3,)),
                        ("error", "<f8"), ("length", "<u8")])


def _points_binary(data: bytes) -> dict[int, ColmapPoint]:
    """The points of points3D.bin: one walk over the records' track lengths finds where
    each starts, then numpy reads every fixed part and track at once."""
    cur = _Cursor(data, "points3D.bin")
    (count,) = cur.unpack("Q")
    raw, head, size = cur.raw, _POINT_HEAD.itemsize, len(cur.raw)
    # A count larger than the records that fit ends in the truncation message below.
    starts = np.empty(min(count, (size - cur.at) // head + 1), dtype=np.int64)
    length_at = struct.Struct("<Q").unpack_from
    at = cur.at
    for k in range(count):
        if at + head > size:
            cur.at, cur.record = at, f"point {k} (byte {at})"
            cur.take(head)
        starts[k] = at
        at += head + 8 * length_at(raw, at + head - 8)[0]
        if at > size:
            cur.at, cur.record = starts[k], f"point {k} (byte {starts[k]})"
            cur.take(at - starts[k])
    cur.at = at
    cur.done()
    starts = starts[:count]
    byte = np.frombuffer(raw, dtype=np.uint8)
    fixed = byte[starts[:, None] + np.arange(head)].view(_POINT_HEAD).ravel()
    lengths = fixed["length"].astype(np.int64)
    ends = np.cumsum(lengths)
    first = ends - lengths
    entry = np.arange(int(ends[-1]) if count else 0) - np.repeat(first, lengths)
    offsets = np.repeat(starts + head, lengths) + 8 * entry
    track = np.empty((len(offsets), 2), dtype=np.int64)
    for e0 in range(0, len(offsets), TRACK_CHUNK):
        chunk = offsets[e0:e0 + TRACK_CHUNK]
        track[e0:e0 + len(chunk)] = byte[chunk[:, None] + np.arange(8)].view("<i4")
    ids = fixed["id"]
    if len(np.unique(ids)) < count:
        seen: set[int] = set()
        for point_id in ids.tolist():
            if point_id in seen:
                cur.fail(f"POINT3D_ID {point_id} appears twice")
            seen.add(point_id)
    xyz, rgb, error = fixed["xyz"].copy(), fixed["rgb"].copy(), fixed["error"].tolist()
    images, keypoints = track[:, 0].copy(), track[:, 1].copy()
    bounds = np.r_[0, ends].tolist()
    return {point_id: ColmapPoint(point_id, xyz[k], rgb[k], error[k],
                                  images[bounds[k]:bounds[k + 1]],
                                  keypoints[bounds[k]:bounds[k + 1]])
            for k, point_id in enumerate(ids.tolist())}


def _cameras_binary_bytes(model: ColmapModel) -> bytes:
    out = [struct.pack("<Q", len(model.cameras))]
    for c in model.cameras.values():
        out.append(struct.pack("<iiQQ", c.camera_id, CAMERA_MODELS[c.model][0], c.width,
                               c.height))
        out.append(np.asarray(c.params, dtype="<f8").tobytes())
    return b"".join(out)


def _images_binary_bytes(model: ColmapModel) -> bytes:
    out = [struct.pack("<Q", len(model.images))]
    for im in model.images.values():
        out.append(struct.pack("<i7di", im.image_id, *im.qvec.tolist(), *im.tvec.tolist(),
                               im.camera_id))
        out.append(im.name.encode("utf-8") + b"\0")
        keypoints = np.empty(len(im.point3D_ids), dtype=_KEYPOINT)
        keypoints["x"], keypoints["y"] = im.xys[:, 0], im.xys[:, 1]
        keypoints["point3D_id"] = im.point3D_ids
        out.append(struct.pack("<Q", len(keypoints)) + keypoints.tobytes())
    return b"".join(out)


def _points_binary_bytes(model: ColmapModel) -> bytes:
    out = [struct.pack("<Q", len(model.points))]
    for p in model.points.values():
        out.append(struct.pack("<Q3d3BdQ", p.point3D_id, *p.xyz.tolist(), *p.rgb.tolist(),
                               p.error, len(p.image_ids)))
        out.append(np.column_stack([p.image_ids, p.point2D_idxs]).astype("<i4").tobytes())
    return b"".join(out)


# ---------------------------------------------------------------- consistency


def _where(model: ColmapModel, kind: str, line: int) -> tuple[str, int]:
    return model.file_name(kind), line


def check_model(model: ColmapModel) -> None:
    """The cross-file checks of parse_model (also run before writing), on arrays: every
    track element is a keypoint (in range) that names the point back, no keypoint is in
    two tracks, and every keypoint that names a point is in that point's track."""
    for im in model.images.values():
        if im.camera_id not in model.cameras:
            raise ColmapFormatError(*_where(model, "images", im.line),
                                    f"image {im.image_id} names camera {im.camera_id}, "
                                    f"which {model.file_name('cameras')} does not hold")
        if im.name == "" or "\0" in im.name or "\n" in im.name:
            raise ColmapFormatError(*_where(model, "images", im.line),
                                    f"image {im.image_id} has an invalid name {im.name!r}")
    images = list(model.images.values())
    points = list(model.points.values())
    counts = np.array([len(im.point3D_ids) for im in images], dtype=np.int64)
    offsets = np.concatenate([[0], np.cumsum(counts)])
    keypoint_ids = (np.concatenate([im.point3D_ids for im in images]) if images
                    else np.zeros(0, dtype=np.int64))
    order = np.argsort([im.image_id for im in images]).astype(np.int64)
    sorted_ids = np.array([im.image_id for im in images], dtype=np.int64)[order]
    lengths = np.array([len(p.image_ids) for p in points], dtype=np.int64)
    owner = np.repeat(np.arange(len(points)), lengths)
    track_images = (np.concatenate([p.image_ids for p in points]) if points
                    else np.zeros(0, dtype=np.int64)).astype(np.int64)
    track_idxs = (np.concatenate([p.point2D_idxs for p in points]) if points
                  else np.zeros(0, dtype=np.int64)).astype(np.int64)
    point_ids = np.array([p.point3D_id for p in points], dtype=np.uint64)[owner]

    at = np.minimum(np.searchsorted(sorted_ids, track_images), max(len(images) - 1, 0))
    known = (sorted_ids[at] == track_images) if len(images) else np.zeros(len(owner), bool)
    image_pos = np.where(known, order[at] if len(images) else 0, 0)
    in_range = known & (track_idxs >= 0) & (track_idxs < counts[image_pos] if len(images)
                                            else False)
    flat = np.where(in_range, offsets[image_pos] + track_idxs, 0)
    names_back = in_range & (keypoint_ids[flat].astype(np.uint64) == point_ids
                             if len(keypoint_ids) else False)
    first = np.zeros(len(flat), dtype=bool)
    if len(flat):
        _, first_at = np.unique(np.where(names_back, flat, -1 - np.arange(len(flat))),
                                return_index=True)
        first[first_at] = True
    bad = ~names_back | ~first
    if bad.any():
        k = int(np.argmax(bad))
        image_id, idx = int(track_images[k]), int(track_idxs[k])
        if not known[k]:
            what = f"image {image_id}, which {model.file_name('images')} does not hold"
        elif not in_range[k]:
            what = (f"keypoint {idx} of image {image_id}, which has "
                    f"{counts[image_pos[k]]} keypoints")
        elif not names_back[k]:
            what = (f"keypoint {idx} of image {image_id}, whose POINT3D_ID is "
                    f"{keypoint_ids[flat[k]]}")
        else:
            what = f"keypoint {idx} of image {image_id} twice"
        point = points[owner[k]]
        raise ColmapFormatError(*_where(model, "points3D", point.line),
                                f"the track of point {point.point3D_id} names {what}")
    covered = np.zeros(len(keypoint_ids), dtype=bool)
    covered[flat] = True
    missing = (keypoint_ids != -1) & ~covered
    if missing.any():
        k = int(np.argmax(missing))
        pos = int(np.searchsorted(offsets, k, side="right") - 1)
        im, idx, point_id = images[pos], k - int(offsets[pos]), int(keypoint_ids[k])
        raise ColmapFormatError(
            *_where(model, "images", im.line + 1 if im.line else 0),
            f"keypoint {idx} of image {im.image_id} names point {point_id}, whose "
            f"track in {model.file_name('points3D')} does not list it"
            + ("" if point_id in model.points else " (there is no such point)"))
