"""The upload check of .zip uploads (COLMAP models), in one process: what it returns for
a good model read whole or counted, and the problems it raises for bombs, bad lines,
archives without a model and models over the limits."""

from __future__ import annotations

import io
import zipfile

import pytest
from conftest import DUBROVNIK, LADYBUG

import solver
from service.ingest import UploadCheck
from service.problems import Problem
from solver.colmap import write_model_zip
from solver.colmap_convert import bal_to_colmap
from solver.colmap_format import model_bytes
from worker.settings import Settings


def check(data: bytes, chunk: int = 4096, **settings) -> dict:
    upload = UploadCheck(Settings(redis_url=None, **settings))
    for start in range(0, len(data), chunk):
        upload.feed(data[start:start + chunk])
    return upload.finish()


def refused(data: bytes, status: int, slug: str, **settings) -> Problem:
    with pytest.raises(Problem) as caught:
        check(data, **settings)
    assert (caught.value.status, caught.value.slug) == (status, slug), caught.value.detail
    return caught.value


def zip_of(files: dict[str, bytes]) -> bytes:
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w", compression=zipfile.ZIP_DEFLATED) as archive:
        for name, data in files.items():
            archive.writestr(name, data)
    return buffer.getvalue()


@pytest.fixture(scope="module")
def model():
    return bal_to_colmap(solver.read_bal(DUBROVNIK))


@pytest.fixture(scope="module")
def ladybug_files():
    return {f"sparse/0/{kind}.txt": data
            for kind, data in model_bytes(bal_to_colmap(solver.read_bal(LADYBUG)),
                                          "text").items()}


@pytest.mark.parametrize("fmt, name", [("text", "colmap-text"), ("binary", "colmap-bin")])
def test_a_model_read_whole_and_one_counted_give_the_same_size(model, fmt, name):
    data = write_model_zip(model, fmt, folder="sparse/0")
    whole = check(data)
    assert whole == {"num_cameras": 3, "num_points": 7, "num_observations": 19,
                     "format": name}
    assert check(data, validate_max_bytes=10) == whole


def test_ladybug_is_counted_as_its_bal_file(ladybug_files):
    size = check(zip_of(ladybug_files), chunk=1 << 16, validate_max_bytes=1000)
    assert size == {"num_cameras": 49, "num_points": 7776, "num_observations": 31843,
                    "format": "colmap-text"}


def test_a_bad_line_names_the_file_inside_the_archive_and_the_line(model):
    files = model_bytes(model, "text")
    lines = files["points3D"].decode().splitlines(keepends=True)
    number = next(i for i, line in enumerate(lines, 1) if not line.startswith("#"))
    fields = lines[number - 1].split()
    fields[4] = "red"
    lines[number - 1] = " ".join(fields) + "\n"
    files["points3D"] = "".join(lines).encode()
    data = zip_of({f"model/{kind}.txt": body for kind, body in files.items()})
    problem = refused(data, 400, "colmap-format")
    assert problem.extra == {"file": "model/points3D.txt", "line": number}
    assert f"model/points3D.txt line {number}: a colour is not an integer: 'red'" in (
        problem.detail)
    assert "/tmp" not in problem.detail


def test_a_zip_bomb_is_refused_before_it_is_inflated():
    data = zip_of({"cameras.txt": b"", "images.txt": b"", "points3D.txt": b"0" * (64 << 20)})
    assert len(data) < 200_000
    problem = refused(data, 400, "zip-bomb")
    assert "points3D.txt" in problem.detail and "zip bomb" in problem.detail


def test_a_model_over_the_decompressed_cap_is_413(ladybug_files):
    refused(zip_of(ladybug_files), 413, "decompressed-too-large",
            max_decompressed_bytes=1 << 20)


def test_a_model_over_the_problem_limits_is_413(ladybug_files, model):
    refused(zip_of(ladybug_files), 413, "problem-too-large", max_cameras=10,
            validate_max_bytes=1000)
    refused(write_model_zip(model), 413, "problem-too-large", max_observations=10)


def test_archives_without_one_model_say_what_they_hold(model):
    problem = refused(zip_of({"notes.txt": b"hello"}), 400, "colmap-format")
    assert "holds no COLMAP model" in problem.detail and "notes.txt" in problem.detail
    two = zip_of({f"{folder}/{kind}.txt": body for folder in ("a", "b")
                  for kind, body in model_bytes(model, "text").items()})
    assert "2 COLMAP models" in refused(two, 400, "colmap-format").detail
    assert "not a readable .zip" in refused(b"PK\x03\x04 broken", 400, "colmap-format").detail


def test_short_and_bal_uploads_still_take_the_bal_check():
    assert check(DUBROVNIK.read_bytes())["num_cameras"] == 3
    refused(b"PK", 400, "bal-format")
