"""BAL reading, validation and writing (solver.bal)."""

from __future__ import annotations

import bz2
import gzip
import io
import tracemalloc
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from solver.bal import (
    BALFormatError,
    BALProblem,
    bal_bytes,
    detect_compression,
    iter_decompressed,
    parse_header,
    read_bal,
    write_bal,
)
from solver.camera import residuals

DATA = Path(__file__).parent / "data"
LADYBUG = DATA / "ladybug-problem-49-7776-pre.txt.bz2"
TRAFALGAR = DATA / "trafalgar-problem-21-11315-pre.txt.bz2"
FIXTURE = DATA / "fixture-gtsam-dubrovnik-3-7-pre.txt.bz2"
ARRAYS = ("cameras", "points", "camera_index", "point_index", "observations")


def assert_same(a: BALProblem, b: BALProblem) -> None:
    for name in ARRAYS:
        x, y = getattr(a, name), getattr(b, name)
        assert x.dtype == y.dtype and x.shape == y.shape, name
        assert np.array_equal(x, y), name


def cost(p: BALProblem) -> float:
    r = residuals(p.cameras, p.points, p.camera_index, p.point_index, p.observations)
    return 0.5 * float(np.sum(r**2))


# A small valid file. Lines: 1 header, 2-5 observations, 6-23 camera values (9 per camera,
# one per line), 24-32 point values.
OBS = ["0 0 1.5 2.5", "1 0 -3.0 4.0", "0 1 5.0 6.0", "1 2 7.0 8.0"]
CAMS = [f"{0.01 * i:.2f}" for i in range(9)] + [f"{0.02 * i:.2f}" for i in range(9)]
PTS = ["0.1", "0.2", "-5.0", "0.3", "0.4", "-6.0", "0.5", "0.6", "-7.0"]


def small(header: str = "2 3 4", obs=OBS, cams=CAMS, pts=PTS) -> bytes:
    return ("\n".join([header, *obs, *cams, *pts]) + "\n").encode()


def lines(text: bytes, upto: int) -> bytes:
    """The first `upto` lines of text."""
    return b"".join(text.splitlines(keepends=True)[:upto])


def replace_line(number: int, new: str) -> bytes:
    parts = small().decode().split("\n")
    parts[number - 1] = new
    return "\n".join(parts).encode()


# ------------------------------------------------------------------ real files


@pytest.mark.parametrize(
    ("name", "counts"),
    [
        ("ladybug-problem-49-7776-pre.txt.bz2", (49, 7776, 31843)),
        ("trafalgar-problem-21-11315-pre.txt.bz2", (21, 11315, 36455)),
        ("fixture-gtsam-dubrovnik-3-7-pre.txt.bz2", (3, 7, 19)),
        ("fixture-gtsam-dubrovnik-1-1-pre.txt.bz2", (1, 1, 1)),
    ],
)
def test_real_files_parse_with_their_counts(name: str, counts: tuple[int, int, int]) -> None:
    p = read_bal(DATA / name)
    assert (p.num_cameras, p.num_points, p.num_observations) == counts
    assert p.cameras.shape == (counts[0], 9) and p.points.shape == (counts[1], 3)
    assert p.camera_index.dtype == np.int64 and p.observations.dtype == np.float64
    assert p.camera_index.max() < counts[0] and p.point_index.max() < counts[1]


def test_real_values_match_the_text() -> None:
    p = read_bal(DATA / "fixture-gtsam-dubrovnik-3-7-pre.txt.bz2")  # has blank lines
    assert p.camera_index[0] == 0 and p.point_index[0] == 0
    assert p.observations[0].tolist() == [-3.859900e02, 3.871200e02]
    assert p.observations[-1].tolist() == [-5.841998e01, 1.108300e02]
    assert p.cameras[0, 0] == -1.6943983532198115e-02
    assert p.cameras[0, 6] == 1.4300319432711681e03


@pytest.mark.parametrize(("path", "initial_cost"), [(LADYBUG, 8.509125e5), (TRAFALGAR, 4.413239e6)])
def test_real_files_have_the_published_initial_cost(path: Path, initial_cost: float) -> None:
    assert cost(read_bal(path)) == pytest.approx(initial_cost, rel=1e-6)


def test_info_counts_observations_per_camera_and_point() -> None:
    p = read_bal(small())
    info = p.info()
    assert info["num_cameras"] == 2 and info["num_points"] == 3 and info["num_observations"] == 4
    assert info["observations_per_camera"] == {"min": 2, "mean": 2.0, "median": 2.0, "max": 2}
    assert info["observations_per_point"] == {"min": 1, "mean": 4 / 3, "median": 1.0, "max": 2}
    assert read_bal(LADYBUG).info()["observations_per_point"]["min"] >= 1


# ------------------------------------------------------------------ compression, sources


def test_plain_bz2_gzip_and_sources_give_identical_problems(tmp_path: Path) -> None:
    raw = LADYBUG.read_bytes()
    text = bz2.decompress(raw)
    reference = read_bal(text)
    for source in (raw, gzip.compress(text, compresslevel=1), io.BytesIO(raw)):
        assert_same(read_bal(source), reference)
    text = small()
    reference = read_bal(text)
    inputs = [bytearray(text), bz2.compress(text), gzip.compress(text),
              bz2.compress(text[:100]) + bz2.compress(text[100:]),  # multi-stream bz2
              gzip.compress(text[:77]) + gzip.compress(text[77:])]  # multi-member gzip
    misnamed = tmp_path / "really-gzip.txt.bz2"  # the name must not matter
    misnamed.write_bytes(gzip.compress(text))
    inputs += [misnamed, str(misnamed)]
    for source in inputs:
        assert_same(read_bal(source), reference)


def test_detect_compression_by_magic_bytes() -> None:
    assert detect_compression(b"BZh91AY") == "bz2"
    assert detect_compression(b"\x1f\x8b\x08") == "gzip"
    assert detect_compression(b"49 7776 31843\n") == "plain"
    assert detect_compression(b"") == "plain"


def test_iter_decompressed_accepts_tiny_chunks() -> None:
    for raw in (FIXTURE.read_bytes(), gzip.compress(small()), small()):
        chunks = [raw[i : i + 1] for i in range(len(raw))]
        out = b"".join(iter_decompressed(chunks, None))
        assert out == b"".join(iter_decompressed([raw], None))
        assert out.startswith(b"3 7 19\n" if raw[:1] == b"B" else b"2 3 4\n")


@pytest.mark.parametrize("kind", ["bz2", "gzip"])
def test_iter_decompressed_stops_a_compression_bomb(kind: str) -> None:
    zeros = b"0" * 30_000_000
    bomb = bz2.compress(zeros) if kind == "bz2" else gzip.compress(zeros)
    assert len(bomb) < 100_000
    seen = 0
    tracemalloc.start()
    try:
        with pytest.raises(BALFormatError) as info:
            for out in iter_decompressed([bomb], 1_000_000):
                seen += len(out)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert info.value.line == 0
    assert f"decompressed {kind} data exceeds the limit of 1000000 bytes" in str(info.value)
    assert seen <= 1_000_000 and peak < 20_000_000


def test_size_limit_applies_to_read_bal_and_plain_input() -> None:
    with pytest.raises(BALFormatError, match="exceeds the limit of 100 bytes"):
        read_bal(bz2.compress(small()), max_decompressed_bytes=100)
    with pytest.raises(BALFormatError, match="input exceeds the limit of 100 bytes"):
        read_bal(small(), max_decompressed_bytes=100)
    assert read_bal(small(), max_decompressed_bytes=len(small())).num_observations == 4


def test_corrupt_and_truncated_compressed_streams_are_format_errors() -> None:
    packed = LADYBUG.read_bytes()
    broken = bytearray(packed)
    broken[1000:1010] = b"\x00" * 10
    with pytest.raises(BALFormatError, match="corrupt bz2 stream"):
        read_bal(bytes(broken))
    with pytest.raises(BALFormatError, match="truncated bz2 stream") as info:
        read_bal(packed[: len(packed) // 2])
    assert info.value.line == 0
    zipped = gzip.compress(small())
    with pytest.raises(BALFormatError, match="corrupt gzip stream"):
        read_bal(zipped[:12] + b"\xff" * 8 + zipped[20:])
    with pytest.raises(BALFormatError, match="truncated gzip stream"):
        read_bal(zipped[:-12])


class Stream(io.RawIOBase):
    """A binary stream that cannot seek, handing out at most 7 bytes per read."""

    def __init__(self, data: bytes) -> None:
        self.data = io.BytesIO(data)

    def readable(self) -> bool:
        return True

    def readinto(self, buffer) -> int:
        chunk = self.data.read(min(len(buffer), 7))
        buffer[: len(chunk)] = chunk
        return len(chunk)


def test_file_objects_seekable_or_not_and_text_files_refused(tmp_path: Path) -> None:
    reference = read_bal(small())
    packed = bz2.compress(small())
    for data in (small(), packed):
        assert_same(read_bal(Stream(data)), reference)
        seekable = io.BytesIO(b"skip" + data)
        seekable.seek(4)
        assert_same(read_bal(seekable), reference)
    with pytest.raises(BALFormatError, match="input exceeds the limit of 50 bytes"):
        read_bal(Stream(small()), max_decompressed_bytes=50)
    path = tmp_path / "p.bz2"
    path.write_bytes(packed)
    assert_same(read_bal(path, max_decompressed_bytes=len(small())), reference)
    with pytest.raises(BALFormatError, match="decompressed bz2 data exceeds the limit of 150"):
        read_bal(path, max_decompressed_bytes=150)
    one = DATA / "fixture-gtsam-dubrovnik-1-1-pre.txt.bz2"  # 209 bytes packed, 325 unpacked
    with pytest.raises(BALFormatError, match="decompressed bz2 data exceeds the limit of 300"):
        read_bal(one, max_decompressed_bytes=300)
    assert read_bal(one, max_decompressed_bytes=325).num_observations == 1
    with pytest.raises(TypeError, match="binary file"):
        read_bal(io.StringIO(small().decode()))


# ------------------------------------------------------------------ writing


def test_round_trip_is_exact(tmp_path: Path) -> None:
    original = read_bal(LADYBUG)
    assert_same(read_bal(bal_bytes(original)), original)
    rng = np.random.default_rng(1)
    p = read_bal(FIXTURE)
    wild = p.with_solution(
        rng.normal(size=p.cameras.shape) * 10.0 ** rng.integers(-300, 300, p.cameras.shape),
        rng.normal(size=p.points.shape) / 3.0,
    )
    for name in ("p.txt", "p.txt.bz2", "p.bal.gz"):
        write_bal(wild, tmp_path / name)
        assert_same(read_bal(tmp_path / name), wild)
    assert detect_compression((tmp_path / "p.txt.bz2").read_bytes()) == "bz2"
    assert detect_compression((tmp_path / "p.bal.gz").read_bytes()) == "gzip"
    binary, textual = io.BytesIO(), io.StringIO()
    write_bal(wild, binary)
    write_bal(wild, textual)
    assert binary.getvalue() == textual.getvalue().encode() == bal_bytes(wild)
    assert_same(read_bal(binary.getvalue()), wild)


def test_written_text_uses_17_significant_digits() -> None:
    text = bal_bytes(read_bal(small())).decode().splitlines()
    assert text[0] == "2 3 4"
    assert text[1] == "0 0 1.5000000000000000e+00 2.5000000000000000e+00"
    assert text[5] == "0.0000000000000000e+00" and len(text) == 32


def test_with_solution_shares_observations_and_checks_shapes() -> None:
    p = read_bal(small())
    q = p.with_solution(p.cameras + 1.0, p.points * 2.0)
    assert q.observations is p.observations and np.array_equal(q.points, p.points * 2.0)
    with pytest.raises(ValueError, match="do not match"):
        p.with_solution(p.cameras[:1], p.points)
    with pytest.raises(ValueError, match="observations has shape"):
        BALProblem(p.cameras, p.points, p.camera_index, p.point_index, p.observations[:2])


# ------------------------------------------------------------------ malformed input


def test_blank_lines_and_crlf_are_allowed() -> None:
    spaced = ("\n\n" + "\n\n".join(["2 3 4", *OBS, "", *CAMS, "  ", *PTS]) + "\n\n").encode()
    reference = read_bal(small())
    assert_same(read_bal(spaced), reference)
    assert_same(read_bal(small().replace(b"\n", b"\r\n")), reference)
    assert_same(read_bal(small().replace(b" ", b" \t ")), reference)


MALFORMED = [
    ("empty", b"", 1, "empty input"),
    ("only blank", b"\n \n\t\n", 1, "empty input"),
    ("header 2 fields", small("2 3"), 1, "the header must be 3 integers"),
    ("header 4 fields", small("2 3 4 5"), 1, "found 4 field(s)"),
    ("header word", small("2 x 4"), 1, "num_points in the header is not an integer: 'x'"),
    ("header float", small("2 3 4.0"), 1, "num_observations in the header is not an integer"),
    ("header zero", small("0 3 4"), 1, "num_cameras in the header must be positive, found 0"),
    ("header negative", small("2 -3 4"), 1, "num_points in the header must be positive"),
    ("header absurd", small("1000000000 1 1"), 1, "num_cameras in the header is absurdly large"),
    ("header absurd obs", small("2 3 5000000000"), 1, "num_observations in the header is absurd"),
    ("header huge digits", small("2 3 " + "9" * 50), 1, "is absurdly large"),
    ("header later", b"\n\n2 x 4\n", 3, "num_points in the header is not an integer"),
    ("obs 3 fields", replace_line(3, "1 0 -3.0"), 3,
     "must have 4 fields 'camera point x y', found 3"),
    ("obs 5 fields, then 4", replace_line(2, "0 0 1.5 2.5 9"), 3,
     "must have 5 fields 'camera point x y sigma' as the first observation line has, found 4"),
    ("obs 6 fields first", replace_line(2, "0 0 1.5 2.5 9 9"), 2,
     "must have 4 fields 'camera point x y', 5 'camera point x y sigma' or 7"),
    ("obs 5 then 3", small(obs=[OBS[0], OBS[1] + " 0", "1 5.0 6.0", OBS[3]]), 3, "found 5"),
    ("obs 3 then 5", small(obs=[OBS[0], "1 0 -3.0", "4.0 " + OBS[2], OBS[3]]), 3, "found 3"),
    ("last obs 5", replace_line(5, "1 2 7.0 8.0 0.0"), 5, "found 5: '1 2 7.0 8.0 0.0'"),
    ("camera index", replace_line(4, "2 1 5.0 6.0"), 4,
     "camera index 2 is out of range: the header declares 2 cameras (indices 0 to 1)"),
    ("point index", replace_line(5, "1 3 7.0 8.0"), 5, "point index 3 is out of range"),
    ("negative index", replace_line(3, "-1 0 -3.0 4.0"), 3, "camera index -1 is out of range"),
    ("float index", replace_line(2, "0.5 0 1.5 2.5"), 2, "camera index must be an integer: '0.5'"),
    ("nan", replace_line(2, "0 0 nan 2.5"), 2, "observation 0 x is not finite: 'nan'"),
    ("inf", replace_line(12, "inf"), 12, "camera 0 value 6 (f) is not finite: 'inf'"),
    ("neg inf point", replace_line(32, "-inf"), 32, "point 2 z is not finite"),
    ("word", replace_line(25, "abc"), 25, "point 0 y is not a number: 'abc'"),
    ("comma", replace_line(2, "0 0 1,5 2.5"), 2, "observation 0 x is not a number: '1,5'"),
    ("cut in observations", lines(small(), 3), 4,
     "truncated file: the header declares 4 observations, the file ends after 2"),
    ("cut in an observation", lines(small(), 2) + b"1 0 -3.0", 3,
     "the file ends after 1 and 3 field(s) of the next"),
    ("cut in cameras", lines(small(), 10), 11,
     "truncated file: expected 18 camera values (2 cameras x 9), found 5"),
    ("cut in points", lines(small(), 26), 27,
     "truncated file: expected 9 point values (3 points x 3), found 3"),
    ("header only", b"2 3 4\n", 2, "the file ends after 0"),
    ("extra line", small() + b"1.0\n", 33, "extra data after the last point"),
    ("extra on last line", replace_line(32, "-7.0 8.0"), 32, "extra data after the last point"),
    ("binary", b"\x00\x01\x02\x03" * 10, 1, "binary data (byte 0x00 at offset 0)"),
    ("binary later", replace_line(7, "0.0\xff1"), 7, "not a BAL text file"),
    ("control char", replace_line(4, "0 1 5.0\x0c6.0"), 4, "binary data (byte 0x0c"),
]


@pytest.mark.parametrize(("text", "line", "reason"), [c[1:] for c in MALFORMED],
                         ids=[c[0] for c in MALFORMED])
def test_malformed_input_is_rejected_with_line_and_reason(text: bytes, line: int,
                                                          reason: str) -> None:
    with pytest.raises(BALFormatError) as info:
        read_bal(text)
    assert info.value.line == line
    assert reason in info.value.reason
    assert str(info.value) == f"line {line}: {info.value.reason}"
    with pytest.raises(BALFormatError) as packed:  # same answer through compression
        read_bal(bz2.compress(text))
    assert (packed.value.line, packed.value.reason) == (line, info.value.reason)


def test_parse_header_checks_the_header_alone() -> None:
    assert parse_header(b"49 7776 31843\n0 0 -3.3") == (49, 7776, 31843)
    assert parse_header(b"  \n21 11315 36455") == (21, 11315, 36455)
    for bad in (small("2 x 4"), small("0 3 4"), b"\x00\x01 junk", b"2 3\n4 5"):
        with pytest.raises(BALFormatError) as by_header:
            parse_header(bad[:40])
        with pytest.raises(BALFormatError) as by_reader:
            read_bal(bad)
        assert str(by_header.value) == str(by_reader.value)


@pytest.mark.parametrize("header", [b"1000000 1000000 100000000", b"1000000000 1 1",
                                    b"100000000 100000000 1000000000"])
def test_huge_header_on_tiny_input_fails_without_allocating(header: bytes) -> None:
    text = header + b"\n0 0 1.0 2.0\n1 1 3.0 4.0\n"
    tracemalloc.start()
    try:
        with pytest.raises(BALFormatError) as info:
            read_bal(text)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 1_000_000
    assert info.value.line in (1, 4)
    assert "truncated" in info.value.reason or "absurdly large" in info.value.reason


# ------------------------------------------------------------------ fuzzing

VALID = small()
MUTATION = st.tuples(st.integers(0, len(VALID) - 1), st.integers(0, 255),
                     st.sampled_from(["replace", "insert", "delete"]))


def mutate(data: bytes, edits: list[tuple[int, int, str]]) -> bytes:
    out = bytearray(data)
    for position, value, kind in edits:
        position = min(position, max(len(out) - 1, 0))
        if kind == "replace" and out:
            out[position] = value
        elif kind == "insert":
            out.insert(position, value)
        elif out:
            del out[position]
    return bytes(out)


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(edits=st.lists(MUTATION, min_size=1, max_size=6), compress=st.booleans())
def test_mutated_input_gives_a_problem_or_a_format_error(edits, compress: bool) -> None:
    data = mutate(bz2.compress(VALID) if compress else VALID, edits)
    try:
        problem = read_bal(data)
    except BALFormatError as exc:
        assert exc.line >= 0 and exc.reason
    else:
        assert problem.num_observations == len(problem.camera_index)
        assert np.all(problem.camera_index < problem.num_cameras)
        assert np.all(problem.point_index < problem.num_points)
        assert np.isfinite(problem.observations).all()
