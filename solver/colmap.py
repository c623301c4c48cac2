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
from .colmap_convert import ColmapMapping, apply_solution, bal_to_colmap, colmap_to_bal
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
    "read_model",
    "read_model_zip",
    "read_problem",
    "read_problem_zip",
    "read_shared_problem",
    "solution_model",
    "write_model",
    "write_model_zip",
]

MAX_ZIP_BYTES = 2**31  # most decompressed bytes read from an archive's three files


def read_problem(folder: str | os.PathLike) -> tuple[BALProblem, ColmapMapping]:
    """The BAL problem of the COLMAP model in `folder`, and the mapping to write its
    solution back (errors name the file and line inside `folder`)."""
    model = read_model(folder)
    try:
        return colmap_to_bal(model)
    except ColmapFormatError as err:
        raise err.within(folder) from None


def read_shared_problem(folder: str | os.PathLike) -> tuple[ModelProblem, ModelMapping]:
    """The COLMAP model in `folder` as a ModelProblem whose shared cameras stay shared
    (`solver.colmap_model`; solve it with `solver.model_problem.solve_model`, write it back
    with `model_to_colmap` and `write_model`)."""
    from .colmap_model import colmap_to_model  # scipy.sparse: only where it is needed

    model = read_model(folder)
    try:
        return colmap_to_model(model)
    except ColmapFormatError as err:
        raise err.within(folder) from None


def read_problem_zip(source: bytes | str | os.PathLike, *,
                     max_bytes: int = MAX_ZIP_BYTES) -> tuple[BALProblem, ColmapMapping]:
    """The BAL problem of the COLMAP model in a .zip (see read_model_zip), and the mapping
    to write its solution back."""
    model = read_model_zip(source, max_bytes=max_bytes)
    name = "the archive" if isinstance(source, bytes | bytearray) else str(source)
    try:
        return colmap_to_bal(model)
    except ColmapFormatError as err:
        raise ColmapFormatError(f"{name}:{err.file}", err.line, err.reason) from None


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
    name = "the archive" if isinstance(source, bytes | bytearray) else str(source)
    try:
        archive = zipfile.ZipFile(io.BytesIO(bytes(source)) if isinstance(
            source, bytes | bytearray) else Path(source))
    except (zipfile.BadZipFile, OSError) as err:
        raise ColmapFormatError(name, 0, f"not a readable .zip archive: {err}") from None
    with archive:
        folder, fmt, members = _find_model(archive, name)
        total = sum(m.file_size for m in members.values())
        if total > max_bytes:
            raise ColmapFormatError(name, 0, f"the model's files hold {total} bytes "
                                    f"decompressed, more than the limit of {max_bytes}")
        try:
            data = {kind: archive.read(member) for kind, member in members.items()}
        except (zipfile.BadZipFile, OSError, NotImplementedError, RuntimeError) as err:
            raise ColmapFormatError(name, 0, f"cannot extract the model: {err}") from None
    try:
        return parse_model(data, fmt)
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
