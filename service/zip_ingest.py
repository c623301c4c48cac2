"""The check of a .zip upload, a COLMAP model (`cameras`, `images`, `points3D` in .txt or
.bin), as `ingest.UploadCheck` hands it over (CPU and disk work: call it from a worker
thread).

The archive's central directory is at its end, so the upload is spooled to a temporary
file (never held in memory) and inspected once it is complete. Before anything is
decompressed, every entry's declared size and compression ratio are checked (a zip bomb
is refused), and so is the declared total of the model's three files against the
decompressed cap; Python's zipfile then never inflates an entry past its declared size (a
lie about it fails its CRC check). A model up to `validate_max_bytes` decompressed is read
whole by the solver's reader, whose errors name the file inside the archive and the line;
a larger one is only counted here, streaming, and read whole by the worker. The problem
read here is kept (`problem`) for the API to store parsed, so the worker does not read
the model again.
"""

from __future__ import annotations

import struct
import tempfile
import zipfile
from typing import IO, Any

from solver import BALProblem
from solver.colmap import ColmapFormatError, read_problem_zip
from solver.colmap import _find_model as find_model
from worker.settings import Settings

from .problems import Problem
from .quotas import check_problem_size

# A COLMAP text model deflates by about 3:1, a binary one by less; an entry inflating by
# more than this, once over MIN_BOMB_BYTES, is refused as a zip bomb.
MAX_RATIO = 100
MIN_BOMB_BYTES = 1 << 20
MAX_ENTRIES = 10_000
MAX_LINE_BYTES = 64 << 20
READ_BYTES = 1 << 20
METHODS = {zipfile.ZIP_STORED, zipfile.ZIP_DEFLATED, zipfile.ZIP_BZIP2, zipfile.ZIP_LZMA}
ARCHIVE = "the archive"


class ZipUploadCheck:
    """Spools a .zip upload to a temporary file; `finish` inspects it and returns the
    problem's size (the `num_*` of a BAL upload, and the model's `format`)."""

    def __init__(self, settings: Settings) -> None:
        self.settings = settings
        self.file: IO[bytes] = tempfile.NamedTemporaryFile(prefix="faisceau-upload-",
                                                           suffix=".zip")
        # The model's BAL problem once `finish` read it whole (up to validate_max_bytes).
        self.problem: BALProblem | None = None

    def feed(self, data: bytes) -> None:
        self.file.write(data)

    def finish(self) -> dict[str, Any]:
        try:
            self.file.flush()
            return self._inspect()
        finally:
            self.close()

    def close(self) -> None:
        self.file.close()

    def _inspect(self) -> dict[str, Any]:
        path = self.file.name
        try:
            archive = zipfile.ZipFile(path)
        except (zipfile.BadZipFile, OSError) as err:
            raise _format_problem(ARCHIVE, 0, f"not a readable .zip archive: {err}") from None
        with archive:
            _refuse_bombs(archive)
            try:
                folder, fmt, members = find_model(archive, ARCHIVE)
            except ColmapFormatError as err:
                raise _format_problem(ARCHIVE, 0, err.reason) from None
            total = sum(m.file_size for m in members.values())
            cap = self.settings.max_decompressed_bytes
            if total > cap:
                raise Problem(413, f"The COLMAP model in the archive holds {total} bytes "
                              f"decompressed, more than the limit of {cap} bytes.",
                              slug="decompressed-too-large",
                              title="Decompressed file too large", limit=cap)
            if total > self.settings.validate_max_bytes:
                size = _count(archive, fmt, members)
        if total <= self.settings.validate_max_bytes:
            size, self.problem = _read_whole(path, cap)
        check_problem_size(size["num_cameras"], size["num_points"], size["num_observations"],
                           self.settings)
        return {**size, "format": "colmap-text" if fmt == "text" else "colmap-bin"}


def _refuse_bombs(archive: zipfile.ZipFile) -> None:
    """400 for an archive with too many entries, an encrypted entry, an unknown
    compression method, or an entry that would inflate past MAX_RATIO."""
    infos = archive.infolist()
    if len(infos) > MAX_ENTRIES:
        raise _format_problem(ARCHIVE, 0, f"it holds {len(infos)} entries, more than "
                              f"{MAX_ENTRIES}; send the model's folder alone")
    for info in infos:
        if info.flag_bits & 0x1:
            raise _format_problem(info.filename, 0, "the entry is encrypted; send an "
                                  "archive without a password")
        if info.compress_type not in METHODS:
            raise _format_problem(info.filename, 0, f"the entry uses compression method "
                                  f"{info.compress_type}, which is not stored, deflate, "
                                  "bzip2 or lzma")
        ratio = info.file_size / max(info.compress_size, 1)
        if info.file_size > MIN_BOMB_BYTES and ratio > MAX_RATIO:
            raise Problem(400, f"The archive's entry {info.filename} declares "
                          f"{info.file_size} bytes decompressed from {info.compress_size} "
                          f"(a ratio of {ratio:.0f}:1, above this service's limit of "
                          f"{MAX_RATIO}:1): it looks like a zip bomb and is refused.",
                          slug="zip-bomb", title="Zip bomb refused", file=info.filename,
                          ratio=round(ratio), limit=MAX_RATIO)


def _read_whole(path: str, cap: int) -> tuple[dict[str, int], BALProblem]:
    """The size of the model, read and checked whole by the solver's reader (400 naming
    the file inside the archive and its line), and its BAL problem."""
    try:
        # Side-file sigmas left NaN where it omits an observation: the job's options
        # give those (`fill_omitted_sigmas`, once the options are read).
        problem = read_problem_zip(path, max_bytes=cap, observation_sigma_px=float("nan"))[0]
    except ColmapFormatError as err:
        inner = err.file.removeprefix(f"{path}:")
        raise _format_problem(ARCHIVE if inner == path else inner, err.line,
                              err.reason.replace(path, ARCHIVE)) from None
    return {"num_cameras": problem.num_cameras, "num_points": problem.num_points,
            "num_observations": problem.num_observations}, problem


def _count(archive: zipfile.ZipFile, fmt: str, members: dict[str, zipfile.ZipInfo]
           ) -> dict[str, int]:
    """Images, points and observations of a model too large to read whole here, counted
    streaming (one line or one record in memory at a time)."""
    try:
        if fmt == "text":
            return _count_text(archive, members)
        return _count_binary(archive, members)
    except (zipfile.BadZipFile, OSError, EOFError, RuntimeError, NotImplementedError,
            ValueError) as err:
        raise _format_problem(ARCHIVE, 0, f"cannot extract the model: {err}") from None


def _lines(archive: zipfile.ZipFile, info: zipfile.ZipInfo) -> Any:
    """(number, content) of the lines of a text entry that are neither empty nor comments,
    and those of the empty lines as (number, b"") (an image's keypoint line may be empty)."""
    with archive.open(info) as handle:
        number = 0
        while line := handle.readline(MAX_LINE_BYTES + 1):
            number += 1
            if len(line) > MAX_LINE_BYTES and not line.endswith(b"\n"):
                raise _format_problem(info.filename, number, f"the line is longer than "
                                      f"{MAX_LINE_BYTES} bytes")
            stripped = line.strip()
            if not stripped.startswith(b"#"):
                yield number, stripped


def _count_text(archive: zipfile.ZipFile, members: dict[str, zipfile.ZipInfo]
                ) -> dict[str, int]:
    images, keypoint_line = 0, False
    for _, text in _lines(archive, members["images"]):
        if keypoint_line:
            keypoint_line = False
        elif text:
            images, keypoint_line = images + 1, True
    points = observations = 0
    for number, text in _lines(archive, members["points3D"]):
        if not text:
            continue
        fields = len(text.split())
        if fields < 8 or (fields - 8) % 2:
            raise _format_problem(members["points3D"].filename, number, "a point line must "
                                  "be 'POINT3D_ID X Y Z R G B ERROR' and (IMAGE_ID "
                                  f"POINT2D_IDX) pairs, found {fields} field(s)")
        points += 1
        observations += (fields - 8) // 2
    return {"num_cameras": images, "num_points": points, "num_observations": observations}


def _count_binary(archive: zipfile.ZipFile, members: dict[str, zipfile.ZipInfo]
                  ) -> dict[str, int]:
    with archive.open(members["images"]) as handle:
        images = _unpack(handle, "<Q", members["images"].filename)[0]
    info = members["points3D"]
    record = struct.Struct("<Q3d3BdQ")
    observations = 0
    with archive.open(info) as handle:
        (points,) = _unpack(handle, "<Q", info.filename)
        if points * record.size > info.file_size:
            raise _format_problem(info.filename, 0, f"it declares {points} points, more "
                                  "than its size can hold")
        for _ in range(points):
            length = _unpack(handle, record.format, info.filename)[-1]
            observations += length
            left = 8 * length
            while left > 0:
                skipped = len(handle.read(min(left, READ_BYTES)))
                if skipped == 0:
                    raise _format_problem(info.filename, 0, "the file ends inside a track")
                left -= skipped
    return {"num_cameras": images, "num_points": points, "num_observations": observations}


def _unpack(handle: IO[bytes], fmt: str, file: str) -> tuple:
    layout = struct.Struct(fmt)
    data = handle.read(layout.size)
    if len(data) != layout.size:
        raise _format_problem(file, 0, "the file ends inside a record: it is truncated or "
                              "not a COLMAP binary file")
    return layout.unpack(data)


def _format_problem(file: str, line: int, reason: str) -> Problem:
    """A 400 naming the file inside the archive (and its line) and what is wrong there."""
    where = {"line": line} if line > 0 else {}
    error = ColmapFormatError(file, line, reason)
    return Problem(400, f"The archive is not a valid COLMAP model: {error}.",
                   slug="colmap-format", title="Invalid COLMAP model", file=file, **where)
