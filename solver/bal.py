"""BAL ("Bundle Adjustment in the Large") files: the problem type, reading, checking, writing.

Format: a header ``num_cameras num_points num_observations``; one line ``camera point x y``
per observation; then 9 values per camera (angle-axis rx ry rz, tx ty tz, f, k1, k2) and 3
per point, whitespace separated (one per line in the published files). Blank lines are
allowed anywhere. Input may be plain text, bzip2 or gzip, told apart by magic bytes.

Faisceau's extension: an observation line may carry its uncertainty, ``camera point x y
sigma`` (standard deviation in pixels, the same in x and y) or ``camera point x y sxx sxy
syy`` (a 2x2 covariance in pixels squared). The first observation line decides the form
(4, 5 or 7 fields) for the whole file; a line with another count is an error, as are a
sigma that is not positive and a covariance that is not positive definite.

Reading streams: the decompressed text is parsed block by block as it arrives, so memory
and work follow the sizes the header declares, not the length of the text. A body longer
than its header allows is refused at its first token past the declared end; a number may
have at most MAX_TOKEN_BYTES characters, and the text at most MAX_BYTES_PER_VALUE bytes
per declared value (plus TEXT_SLACK_BYTES), whitespace included.

Why it is fast: each block is converted to numbers in one compiled call (the Eisel–Lemire
conversion of `solver.backends.numba_text` where the ahead-of-time kernels are built, else
``np.fromstring``; both round correctly, so the values are the same) and its layout is
checked on byte masks (token starts, newlines). Only when a check fails is the
offending token looked up, to name its line and the reason.
"""

from __future__ import annotations

import bz2
import gzip
import io
import os
import re
import zlib
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from functools import cache
from pathlib import Path
from typing import Any, BinaryIO, Literal, NoReturn

import numpy as np

from .errors import BALFormatError

__all__ = [
    "BALFormatError",
    "BALProblem",
    "BALReader",
    "Decompressor",
    "bal_bytes",
    "detect_compression",
    "iter_decompressed",
    "parse_header",
    "read_bal",
    "text_budget",
    "whitening",
    "whitening_is_valid",
    "write_bal",
]

MAX_CAMERAS = 10**8
MAX_POINTS = 10**8
MAX_OBSERVATIONS = 10**9

CAMERA_FIELDS = ("rx", "ry", "rz", "tx", "ty", "tz", "f", "k1", "k2")
POINT_FIELDS = ("x", "y", "z")
OBSERVATION_FIELDS = ("camera index", "point index", "x", "y")
# Fields of an observation line by its width: plain BAL, with sigma, with a covariance.
OBSERVATION_FORMS = {4: OBSERVATION_FIELDS, 5: (*OBSERVATION_FIELDS, "sigma"),
                     7: (*OBSERVATION_FIELDS, "sxx", "sxy", "syy")}
_FORM_TEXT = {4: "'camera point x y'", 5: "'camera point x y sigma'",
              7: "'camera point x y sxx sxy syy'"}
_HEADER = (("num_cameras", MAX_CAMERAS), ("num_points", MAX_POINTS),
           ("num_observations", MAX_OBSERVATIONS))
_HEADER_TEXT = "'num_cameras num_points num_observations'"

MAX_TOKEN_BYTES = 1024  # longest number accepted (17 significant digits need about 25)
MAX_BYTES_PER_VALUE = 64  # text allowed per declared value, whitespace included (BAL: ~25)
TEXT_SLACK_BYTES = 1 << 20  # text allowed on top of that (blank lines, a long header line)
_HEADER_MAX = 4096  # longest header line, its newline not yet seen
_FIRST_LINE_MAX = 1 << 20  # longest first observation line, its newline not yet seen
_READ_CHUNK = 1 << 20  # bytes read per call from a file
_OUT_STEP = 1 << 20  # most decompressed bytes produced per decompressor call
_BLOCK = 1 << 18  # bytes of text per block of the parser (about; cut at a line end)
_PARSE_BLOCK = 4096  # tokens per block when looking for an unparsable one
_WRITE_BLOCK = 1 << 16  # rows formatted per %-operation
_NOT_SPACE = re.compile(rb"[^ \t\r\n]")
_TOKEN = re.compile(rb"[^ \t\r\n]+")
_INTEGER = re.compile(rb"[+-]?[0-9]+")

Source = str | os.PathLike | bytes | bytearray | memoryview | BinaryIO | Iterable[bytes]


@dataclass(eq=False)
class BALProblem:
    """A bundle-adjustment problem in BAL conventions (all arrays float64 / int64).

    cameras: n x 9 (angle-axis rx ry rz, translation tx ty tz, focal f, radial k1 k2);
    points: m x 3; camera_index, point_index: per observation; observations: nobs x 2
    pixel coordinates. At most one of: observation_sigma, the per-observation standard
    deviation in pixels (nobs,); observation_covariance, the per-observation 2x2 covariance
    in pixels squared (nobs x 2 x 2, symmetric). Without either every sigma is
    `SolverOptions.observation_sigma_px`.
    """

    cameras: np.ndarray
    points: np.ndarray
    camera_index: np.ndarray
    point_index: np.ndarray
    observations: np.ndarray
    observation_sigma: np.ndarray | None = None
    observation_covariance: np.ndarray | None = None

    def __post_init__(self) -> None:
        self.cameras = np.asarray(self.cameras, dtype=np.float64)
        self.points = np.asarray(self.points, dtype=np.float64)
        self.camera_index = np.asarray(self.camera_index, dtype=np.int64)
        self.point_index = np.asarray(self.point_index, dtype=np.int64)
        self.observations = np.asarray(self.observations, dtype=np.float64)
        if self.observation_sigma is not None:
            self.observation_sigma = np.asarray(self.observation_sigma, dtype=np.float64)
        if self.observation_covariance is not None:
            self.observation_covariance = np.asarray(self.observation_covariance,
                                                     dtype=np.float64)
        self._check_shapes()
        if self.observation_sigma is not None and self.observation_covariance is not None:
            raise ValueError("BALProblem takes observation_sigma or observation_covariance, "
                             "not both")
        cov = self.observation_covariance
        if cov is not None and not np.array_equal(cov[:, 0, 1], cov[:, 1, 0]):
            raise ValueError("BALProblem.observation_covariance must be symmetric")

    def _check_shapes(self) -> None:
        nobs = self.camera_index.shape[0] if self.camera_index.ndim == 1 else -1
        expected = {
            "cameras": (self.cameras, (self.cameras.shape[0], 9)),
            "points": (self.points, (self.points.shape[0], 3)),
            "camera_index": (self.camera_index, (nobs,)),
            "point_index": (self.point_index, (nobs,)),
            "observations": (self.observations, (nobs, 2)),
        }
        if self.observation_sigma is not None:
            expected["observation_sigma"] = (self.observation_sigma, (nobs,))
        if self.observation_covariance is not None:
            expected["observation_covariance"] = (self.observation_covariance, (nobs, 2, 2))
        for name, (array, shape) in expected.items():
            if array.shape != shape:
                raise ValueError(f"BALProblem.{name} has shape {array.shape}, expected {shape}")

    @property
    def num_cameras(self) -> int:
        return int(self.cameras.shape[0])

    @property
    def num_points(self) -> int:
        return int(self.points.shape[0])

    @property
    def num_observations(self) -> int:
        return int(self.observations.shape[0])

    def with_solution(self, cameras: np.ndarray, points: np.ndarray) -> BALProblem:
        """The same observations (shared, not copied) with new camera and point parameters."""
        cameras = np.asarray(cameras, dtype=np.float64)
        points = np.asarray(points, dtype=np.float64)
        if cameras.shape != self.cameras.shape or points.shape != self.points.shape:
            raise ValueError(
                f"solution shapes {cameras.shape}, {points.shape} do not match the problem's "
                f"{self.cameras.shape}, {self.points.shape}"
            )
        return BALProblem(cameras, points, self.camera_index, self.point_index,
                          self.observations, self.observation_sigma,
                          self.observation_covariance)

    @property
    def observation_width(self) -> int:
        """Fields of this problem's BAL observation lines: 4, 5 with sigma, 7 with a
        covariance."""
        if self.observation_covariance is not None:
            return 7
        return 5 if self.observation_sigma is not None else 4

    def info(self) -> dict[str, Any]:
        """Counts, observations-per-camera / per-point statistics and the form of the
        observations' uncertainty (none, sigma or covariance), JSON-ready."""
        per_camera = np.bincount(self.camera_index, minlength=self.num_cameras)
        per_point = np.bincount(self.point_index, minlength=self.num_points)
        return {
            "num_cameras": self.num_cameras,
            "num_points": self.num_points,
            "num_observations": self.num_observations,
            "num_parameters": 9 * self.num_cameras + 3 * self.num_points,
            "observations_per_camera": _count_stats(per_camera),
            "observations_per_point": _count_stats(per_point),
            "observation_uncertainty": {4: "none", 5: "sigma",
                                        7: "covariance"}[self.observation_width],
        }


def _count_stats(counts: np.ndarray) -> dict[str, float]:
    return {"min": int(counts.min()), "mean": float(counts.mean()),
            "median": float(np.median(counts)), "max": int(counts.max())}


# ---------------------------------------------------------------- compression


def detect_compression(first_bytes: bytes) -> Literal["bz2", "gzip", "plain"]:
    """The compression of a stream from its first bytes (magic numbers, not file names)."""
    if first_bytes.startswith(b"BZh"):
        return "bz2"
    if first_bytes.startswith(b"\x1f\x8b"):
        return "gzip"
    return "plain"


def iter_decompressed(
    chunks: Iterable[bytes], max_decompressed_bytes: int | None
) -> Iterator[bytes]:
    """Decompressed text of a chunked stream, sniffed from its first bytes, incrementally.

    Raises BALFormatError(0, ...) as soon as the output passes `max_decompressed_bytes` (the
    guard against bz2/gzip bombs: no call ever produces more than a few MiB), and for corrupt
    or truncated compressed streams.
    """
    decompressor = Decompressor(max_decompressed_bytes)
    for chunk in chunks:
        yield from decompressor.feed(chunk)
    yield from decompressor.close()


class Decompressor:
    """Push-style decompression for a stream that arrives in pieces (an upload): `feed` each
    piece and iterate the text it releases, then `close`. The kind (bz2, gzip, plain) is
    sniffed from the first 3 bytes; concatenated streams (multi-stream bz2, multi-member
    gzip) are read through; no call produces more than _OUT_STEP bytes, and the output is
    refused (BALFormatError(0, ...)) as soon as it passes `max_bytes`."""

    def __init__(self, max_bytes: int | None) -> None:
        self.max_bytes = max_bytes
        self.kind: Literal["bz2", "gzip", "plain"] | None = None
        self.total = 0  # bytes of text produced
        self._head = b""
        self._d: Any = None
        self._fed = False  # whether the current compressed stream has had input

    def feed(self, data: bytes) -> Iterator[bytes]:
        """The text that `data` releases (iterate it before the next feed)."""
        if self.kind is None:
            self._head += data
            if len(self._head) < 3:
                return
            self.kind = detect_compression(self._head)
            data, self._head = self._head, b""
            if self.kind != "plain":
                self._d = self._new()
        yield from self._capped(self._inflate(data) if self._d is not None else [data])

    def close(self) -> Iterator[bytes]:
        """The end of the input: a stream shorter than 3 bytes is plain text; a compressed
        stream must have reached its end-of-stream mark."""
        if self.kind is None:
            self.kind = "plain"
            yield from self._capped([self._head])
        if self._d is not None and self._fed and not self._d.eof:
            raise BALFormatError(
                0, f"truncated {self.kind} stream: it ends before its end-of-stream mark")

    def _new(self) -> Any:
        if self.kind == "bz2":
            return bz2.BZ2Decompressor()
        return zlib.decompressobj(16 + zlib.MAX_WBITS)

    def _capped(self, pieces: Iterable[bytes]) -> Iterator[bytes]:
        what = "input" if self.kind == "plain" else f"decompressed {self.kind} data"
        for out in pieces:
            if not out:
                continue
            self.total += len(out)
            if self.max_bytes is not None and self.total > self.max_bytes:
                raise BALFormatError(0, f"{what} exceeds the limit of {self.max_bytes} bytes")
            yield out

    def _inflate(self, data: bytes) -> Iterator[bytes]:
        d = self._d
        more = True  # whether d may hold output or input not yet processed
        try:
            while True:
                if d.eof:
                    data = d.unused_data + data
                    if not data:
                        break
                    d = self._d = self._new()
                    self._fed = False
                elif not (data or more):
                    break
                self._fed = self._fed or bool(data)
                out = d.decompress(data, _OUT_STEP)
                data = getattr(d, "unconsumed_tail", b"")
                more = len(out) == _OUT_STEP
                yield out
        except (OSError, EOFError, zlib.error) as exc:
            raise BALFormatError(0, f"corrupt {self.kind} stream: {exc}") from None


# ---------------------------------------------------------------- reading


def read_bal(source: Source, *, max_decompressed_bytes: int | None = None) -> BALProblem:
    """Read and validate a BAL problem from a path, bytes, a binary file object or an
    iterable of byte chunks (the raw, possibly compressed, stream).

    Compression (bz2, gzip, none) is detected from the content. The text is parsed as it
    is decompressed (see BALReader). Raises BALFormatError with the 1-based line and the
    reason for anything that is not a well-formed BAL problem.
    """
    reader = BALReader()
    for piece in iter_decompressed(_chunks(source), max_decompressed_bytes):
        reader.feed(piece)
    reader.finish()
    return reader.problem()


def _chunks(source: Source) -> Iterable[bytes]:
    if isinstance(source, (bytes, bytearray, memoryview)):
        return [bytes(source)]
    if isinstance(source, (str, os.PathLike)):
        return _file_chunks(source)
    if hasattr(source, "read"):
        return map(_binary, iter(lambda: source.read(_READ_CHUNK), b""))
    if isinstance(source, Iterable):
        return map(_binary, source)
    raise TypeError(f"read_bal needs a path, bytes or a binary file, not {type(source)}")


def _file_chunks(path: str | os.PathLike) -> Iterator[bytes]:
    with open(path, "rb") as f:
        yield from iter(lambda: f.read(_READ_CHUNK), b"")


def _binary(chunk: bytes) -> bytes:
    if not isinstance(chunk, bytes | bytearray | memoryview):
        raise TypeError("read_bal needs a binary file object (open it with 'rb')")
    return bytes(chunk)


def parse_header(text_prefix: bytes) -> tuple[int, int, int]:
    """(num_cameras, num_points, num_observations) from the start of a decompressed BAL text.

    `text_prefix` must hold at least the whole header line (or be the whole text). Raises
    the same BALFormatError as read_bal, so an upload can be refused before it is stored.
    """
    _check_bytes(np.frombuffer(text_prefix, dtype=np.uint8), text_prefix, 0, 0)
    counts, _ = _header(text_prefix)
    return counts


def text_budget(num_values: int) -> int:
    """Most bytes of decompressed text a BAL file declaring `num_values` values may have
    (whitespace included): beyond it the file is refused as padding, so the work of
    reading a file follows its header, not its length."""
    return MAX_BYTES_PER_VALUE * num_values + TEXT_SLACK_BYTES


def _check_bytes(block: np.ndarray, text: bytes, line_base: int, offset_base: int) -> None:
    """Refuse anything but printable ASCII, space, tab, CR and LF (binary data)."""
    bad = (block > 126) | ((block < 32) & (block != 9) & (block != 10) & (block != 13))
    if bad.any():
        pos = int(np.argmax(bad))
        line = line_base + text.count(b"\n", 0, pos) + 1
        raise BALFormatError(
            line, f"binary data (byte 0x{text[pos]:02x} at offset {offset_base + pos}): "
            "not a BAL text file"
        )


def _header(text: bytes, line_base: int = 0) -> tuple[tuple[int, int, int], int]:
    """Validated header counts and the 1-based header line (`line_base` lines precede
    `text`)."""
    first = _NOT_SPACE.search(text)
    if first is None:
        raise BALFormatError(1, f"empty input: expected the header {_HEADER_TEXT}")
    start = first.start()
    line = line_base + text.count(b"\n", 0, start) + 1
    end = text.find(b"\n", start)
    fields = text[start : end if end >= 0 else len(text)].split()
    if len(fields) != 3:
        raise BALFormatError(
            line, f"the header must be 3 integers {_HEADER_TEXT}, found {len(fields)} "
            f"field(s): {_show(b' '.join(fields))}"
        )
    counts = []
    for (name, limit), field in zip(_HEADER, fields, strict=True):
        if not _INTEGER.fullmatch(field):
            raise BALFormatError(line, f"{name} in the header is not an integer: {_show(field)}")
        value = int(field) if len(field) < 4000 else limit + 1  # int() refuses longer
        if value <= 0:
            raise BALFormatError(line, f"{name} in the header must be positive, found {value}")
        if value > limit:
            raise BALFormatError(
                line, f"{name} in the header is absurdly large: {_show(field)} (limit {limit})"
            )
        counts.append(value)
    return (counts[0], counts[1], counts[2]), line


def _show(token: bytes, limit: int = 40) -> str:
    text = token[:limit].decode("ascii", "replace")
    return f"'{text}...'" if len(token) > limit else f"'{text}'"


def _cut(buf: bytes) -> int:
    """Where a block of `buf` ends: after its last newline (whole lines, unless a line is
    longer than a block), else after its last whitespace; all of `buf` when its last token
    is already too long (the block's checks then refuse it)."""
    newline = buf.rfind(b"\n")
    if newline >= 0 and len(buf) - newline - 1 <= _BLOCK:
        return newline + 1
    end = len(buf)
    while end > 0 and buf[end - 1] > 32:
        end -= 1
        if len(buf) - end > MAX_TOKEN_BYTES:
            return len(buf)
    return end


class _Block:
    """One block of text: token starts, newline positions, and the lookups that name a
    token's line in a message (`line_base` lines precede the block)."""

    def __init__(self, text: bytes, end: int, starts: np.ndarray, newlines: np.ndarray,
                 line_base: int) -> None:
        self.text, self.end = text, end
        self.starts, self.newlines, self.line_base = starts, newlines, line_base

    def line_of(self, position: int) -> int:
        return self.line_base + int(np.searchsorted(self.newlines, position)) + 1

    def token(self, t: int) -> bytes:
        match = _TOKEN.match(self.text, int(self.starts[t]), self.end)
        return match.group() if match else b""

    def token_line(self, t: int) -> int:
        return self.line_of(int(self.starts[t]))

    def line_text(self, line: int) -> bytes:
        """The text of a line (the part of it in this block)."""
        i = line - self.line_base
        begin = int(self.newlines[i - 2]) + 1 if i >= 2 else 0
        end = int(self.newlines[i - 1]) if i - 1 < len(self.newlines) else self.end
        return self.text[begin:end]


class _Growing:
    """An array filled from the front and grown by doubling, never past `length` (a count
    the header declares): memory follows the values read and stays within the header's."""

    def __init__(self, dtype: type, length: int, width: int | None = None) -> None:
        self.length, self.tail = length, () if width is None else (width,)
        self.array = np.empty((0, *self.tail), dtype=dtype)

    def reserve(self, rows: int) -> np.ndarray:
        capacity = len(self.array)
        if rows > capacity:
            grown = np.empty((min(self.length, max(rows, 2 * capacity)), *self.tail),
                             dtype=self.array.dtype)
            grown[:capacity] = self.array
            self.array = grown
        return self.array


class BALReader:
    """An incremental BAL parser: `feed` decompressed text in pieces of any size, then
    `finish` (and `problem()` for the arrays).

    The text is checked and converted block by block (about 1 MiB each, cut at line ends),
    so at most a block of text is held, and the arrays grow as values arrive up to the
    sizes the header declares. Every error is raised at the first block that shows it,
    with its line: a body longer than the header allows ("extra data after the last
    point") before any more is read. The first observation line fixes the fields of every
    observation line (4; 5 with sigma; 7 with a covariance), and with them the values the
    header declares. keep=False checks without storing values; convert=False (or
    `stop_converting()`) checks the layout only (header, printable text, fields per
    observation line, integer indices, token length and count, text size), not the numbers
    (nor the sigmas and covariances).
    """

    def __init__(self, *, keep: bool = True, convert: bool = True) -> None:
        if keep and not convert:
            raise ValueError("a reader that keeps the values must convert them")
        self.keep, self.convert = keep, convert
        self.header: tuple[int, int, int] | None = None
        self._pieces: list[bytes] = []
        self._pending = 0
        self._line = 0  # newlines before the text not yet processed
        self._offset = 0  # bytes before it
        self._count = 0  # body tokens read
        self._newline_after_last = False  # whether a newline follows the last token read
        self._last_line = 0  # line of the last token read (the header's at first)
        self._prev_line = (0, b"")  # that line's number and start, while in observations
        self._width = 4  # fields per observation line
        self._width_known = False  # whether the first observation line has set it
        self._carry = np.zeros(0)  # values of an observation whose covariance is split
        self._finished = False

    def stop_converting(self) -> None:
        """From now on check the layout only (the numbers are left to a later reader)."""
        if self.keep:
            raise ValueError("a reader that keeps the values must convert them")
        self.convert = False

    def feed(self, data: bytes) -> None:
        """Take the next piece of decompressed text; raises BALFormatError at the first
        block with a defect."""
        view = memoryview(data)
        for a in range(0, len(view), _BLOCK):
            piece = bytes(view[a : a + _BLOCK])
            self._pieces.append(piece)
            self._pending += len(piece)
            if self._pending >= _BLOCK:
                rest = self._process(b"".join(self._pieces), final=False)
                self._pieces, self._pending = ([rest] if rest else []), len(rest)

    def finish(self) -> None:
        """The end of the text: the last block, then the check that nothing is missing."""
        buf = b"".join(self._pieces)
        self._pieces, self._pending = [], 0
        self._process(buf, final=True)
        if self._count < self._expected:
            self._truncated()
        self._finished = True

    def problem(self) -> BALProblem:
        """The parsed problem, after `finish` (keep=True only)."""
        if not (self.keep and self._finished):
            raise ValueError("problem() needs a finished reader that keeps the values")
        n = self._num_cameras
        params = self._params.array
        covariance = None
        if self._width == 7:
            xx, xy, yy = self._covariance.array.T
            covariance = np.stack([np.stack([xx, xy], axis=1), np.stack([xy, yy], axis=1)],
                                  axis=1)
        return BALProblem(
            cameras=params[: 9 * n].reshape(n, 9),
            points=params[9 * n :].reshape(self._num_points, 3),
            camera_index=self._camera_index.array,
            point_index=self._point_index.array,
            observations=self._observations.array,
            observation_sigma=self._sigma.array if self._width == 5 else None,
            observation_covariance=covariance,
        )

    # -- blocks ------------------------------------------------------------------------

    def _process(self, buf: bytes, final: bool) -> bytes:
        """Process what `buf` holds of whole tokens; returns the rest to carry over."""
        if self.header is None:
            buf = self._read_header(buf, final)
            if self.header is None or not buf:
                return buf
        if not (final or self._width_known or self._holds_first_line(buf)):
            return buf
        cut = len(buf) if final else _cut(buf)
        if cut:
            self._block(buf, cut)
        return buf[cut:]

    def _holds_first_line(self, buf: bytes) -> bool:
        """Whether `buf` holds the first observation line whole, or no token of it (else
        the text is kept until its end arrives, up to _FIRST_LINE_MAX bytes)."""
        first = _NOT_SPACE.search(buf)
        if first is None or buf.find(b"\n", first.start()) >= 0:
            return True
        if len(buf) - first.start() > _FIRST_LINE_MAX:
            raise BALFormatError(self._line + buf.count(b"\n", 0, first.start()) + 1,
                                 f"the first observation line is longer than "
                                 f"{_FIRST_LINE_MAX} bytes")
        return False

    def _read_header(self, buf: bytes, final: bool) -> bytes:
        """Skip leading blank lines and read the header line; returns the text after it
        (or, before its newline has arrived, the header line so far)."""
        first = _NOT_SPACE.search(buf)
        if first is None:
            if final:
                raise BALFormatError(1, f"empty input: expected the header {_HEADER_TEXT}")
            self._line += buf.count(b"\n")
            self._offset += len(buf)
            return b""
        start = first.start()
        self._line += buf.count(b"\n", 0, start)
        self._offset += start
        end = buf.find(b"\n", start)
        if end < 0 and not final:
            if len(buf) - start > _HEADER_MAX:
                raise BALFormatError(self._line + 1, f"the header line is longer than "
                                     f"{_HEADER_MAX} bytes: expected {_HEADER_TEXT}")
            return buf[start:]
        line = buf[start : end if end >= 0 else len(buf)]
        _check_bytes(np.frombuffer(line, dtype=np.uint8), line, self._line, self._offset)
        self.header, self._last_line = _header(line, self._line)
        self._offset += len(line)
        n, m, k = self.header
        self._num_cameras, self._num_points, self._num_obs = n, m, k
        self._set_width(4)
        self._width_known = k == 0
        if self.keep:
            self._camera_index = _Growing(np.int64, k)
            self._point_index = _Growing(np.int64, k)
            self._observations = _Growing(np.float64, k, 2)
            self._params = _Growing(np.float64, 9 * n + 3 * m)
        return buf[start + len(line) :]

    def _set_width(self, width: int) -> None:
        """Fields per observation line, and with them the values and text the header
        allows."""
        n, m, k = self.header or (0, 0, 0)
        self._width = width
        self._width_known = True
        self._expected = width * k + 9 * n + 3 * m
        self._budget = text_budget(self._expected)
        if self.keep and width == 5:
            self._sigma = _Growing(np.float64, k)
        if self.keep and width == 7:
            self._covariance = _Growing(np.float64, k, 3)

    def _decide_width(self, block: _Block) -> None:
        """The first observation line (token 0 of the block starts it, and the block holds
        it whole unless the text ends within it) holds 4, 5 or 7 fields, and every
        observation line holds as many. A file that ends within it is left to
        `_truncated`."""
        starts, newlines = block.starts, block.newlines
        after = int(np.searchsorted(newlines, starts[0]))
        line = block.token_line(0)
        if after < len(newlines):
            found = int(np.searchsorted(starts, newlines[after]))
        else:
            found = len(starts)
        if found in OBSERVATION_FORMS:
            self._set_width(found)
        elif after == len(newlines) and found < 7:
            self._set_width(min(w for w in OBSERVATION_FORMS if w >= found))
        else:
            raise BALFormatError(
                line, f"an observation line must have 4 fields {_FORM_TEXT[4]}, 5 "
                f"{_FORM_TEXT[5]} or 7 {_FORM_TEXT[7]}, found {found}: "
                f"{_show(self._line_head(block, line).strip())}")

    def _block(self, buf: bytes, cut: int) -> None:
        """Check (and convert, and store) the tokens of buf[:cut], which ends between
        tokens."""
        arr = np.frombuffer(buf, dtype=np.uint8, count=cut)
        newlines = np.flatnonzero(arr == 10)
        # uint8 wrap-around: control bytes and bytes > 126 all land above 94
        unprintable = np.count_nonzero((arr - np.uint8(32)) > 94)
        if unprintable != len(newlines) + np.count_nonzero(arr == 9) + np.count_nonzero(
            arr == 13
        ):
            _check_bytes(arr, buf, self._line, self._offset)
        word = arr > 32
        start = np.empty_like(word)
        start[0] = word[0]
        np.greater(word[1:], word[:-1], out=start[1:])
        starts = np.flatnonzero(start)
        block = _Block(buf, cut, starts, newlines, self._line)
        ntok = len(starts)
        if ntok and not self._width_known:
            self._decide_width(block)
        if ntok:
            self._check_observation_lines(block)
            if self._count + ntok > self._expected:
                self._extra(block)
            gaps = np.diff(starts, append=cut)  # token length plus the whitespace after it
            self._check_token_lengths(block, gaps)
        if self._offset + cut > self._budget:
            raise BALFormatError(
                block.line_of(self._budget - self._offset),
                f"the text is longer than its header allows: {self._expected} values may "
                f"take at most {self._budget} bytes (whitespace included)",
            )
        if ntok:
            values = self._numbers(block) if self.convert else None
            self._check_indices(block, values)
            if values is not None and self._width > 4:
                self._check_uncertainty(block, values)
            if self.keep and values is not None:
                self._store(values)
            if self._count < self._width * self._num_obs + 1:
                line = block.token_line(ntok - 1)
                self._prev_line = (line, self._line_head(block, line))
            self._last_line = block.token_line(ntok - 1)
            self._newline_after_last = bool(len(newlines)) and newlines[-1] > starts[-1]
            self._count += ntok
        else:
            self._newline_after_last |= bool(len(newlines))
        self._line += len(newlines)
        self._offset += cut

    def _check_observation_lines(self, block: _Block) -> None:
        """The first num_observations non-blank lines after the header hold `width` fields
        each: body token k starts a line exactly when k % width == 0, up to the token
        after the last observation. A short last line of the file is left to
        `_truncated`."""
        width = self._width
        j = min(len(block.starts), width * self._num_obs + 1 - self._count)
        if j <= 0:
            return
        starts, newlines = block.starts[:j], block.newlines
        upto = np.searchsorted(newlines, starts[-1])
        first = np.zeros(j, dtype=bool)
        first[np.searchsorted(starts, newlines[:upto])] = True
        first[0] |= self._newline_after_last
        want = np.zeros(j, dtype=bool)
        want[(-self._count) % width :: width] = True
        if np.array_equal(first, want):
            return
        t = int(np.argmax(first != want))
        k = self._count + t
        if first[t]:  # the line of token k - 1 ended early
            line, text = ((block.token_line(t - 1), None) if t else self._prev_line)
            fields = f"{k % width}"
        else:  # the line of tokens k - width .. k goes on
            line, text = block.token_line(t), None
            after = np.searchsorted(newlines, block.starts[t])
            if after < len(newlines):
                fields = (f"{int(np.searchsorted(block.starts, newlines[after])) - t + width}")
            else:
                fields = f"at least {len(block.starts) - t + width}"
        if text is None:
            text = self._line_head(block, line)
        like = "" if width == 4 else " as the first observation line has"
        raise BALFormatError(line, f"an observation line must have {width} fields "
                             f"{_FORM_TEXT[width]}{like}, found {fields}: "
                             f"{_show(text.strip())}")

    def _check_uncertainty(self, block: _Block, values: np.ndarray) -> None:
        """Every sigma positive and every covariance 'sxx sxy syy' positive definite, with
        a finite whitening (`whitening`). An observation whose covariance is split between
        blocks is checked in the block that completes it."""
        count, width = self._count, self._width
        j = min(len(values), width * self._num_obs - count)
        if j <= 0:
            return
        if width == 5:
            tokens = np.arange((4 - count) % 5, j, 5)
            with np.errstate(divide="ignore", over="ignore"):
                bad = ~np.isfinite(1.0 / values[tokens]) | ~(values[tokens] > 0)
            if bad.any():
                t = int(tokens[np.argmax(bad)])
                self._fail(block, t, f"{self._describe(count + t)} must be positive (and "
                           "not so small that 1/sigma overflows)")
            return
        start = count - len(self._carry)  # the body token of combined[0], a line's first
        combined = np.concatenate([self._carry, values[:j]])
        whole = len(combined) // 7
        self._carry = combined[7 * whole :].copy()
        cov = combined[: 7 * whole].reshape(whole, 7)[:, 4:]
        bad = ~whitening_is_valid(whitening(cov[:, 0], cov[:, 1], cov[:, 2]))
        if bad.any():
            row = int(np.argmax(bad))
            t = start + 7 * row + 6 - count  # its syy, in this block
            shown = " ".join(repr(float(v)) for v in cov[row])
            raise BALFormatError(
                block.token_line(t), f"observation {(start + 7 * row) // 7} covariance "
                f"'sxx sxy syy' = '{shown}' is not positive definite")

    def _line_head(self, block: _Block, line: int) -> bytes:
        """The start of a line of the block, the part in earlier blocks included."""
        before = self._prev_line[1] if self._prev_line[0] == line else b""
        return (before + block.line_text(line))[:_HEADER_MAX]

    def _extra(self, block: _Block) -> NoReturn:
        t = self._expected - self._count
        raise BALFormatError(
            block.token_line(t),
            f"extra data after the last point (the header declares {self._num_cameras} "
            f"cameras, {self._num_points} points, {self._num_obs} observations): "
            f"{_show(block.token(t))}",
        )

    def _check_token_lengths(self, block: _Block, gaps: np.ndarray) -> None:
        """No token longer than MAX_TOKEN_BYTES (a number never needs that many characters)."""
        for t in np.flatnonzero(gaps > MAX_TOKEN_BYTES):
            token = block.token(int(t))
            if len(token) > MAX_TOKEN_BYTES:
                self._fail(block, int(t), f"{self._describe(self._count + int(t))} is longer "
                           f"than {MAX_TOKEN_BYTES} characters")

    def _numbers(self, block: _Block) -> np.ndarray:
        values = decimal_numbers(block.text, block.starts, block.end)
        if values is None:
            t = self._first_unparsable(block)
            self._fail(block, t, f"{self._describe(self._count + t)} is not a number")
        finite = np.isfinite(values)
        if not finite.all():
            t = int(np.argmin(finite))
            self._fail(block, t, f"{self._describe(self._count + t)} is not finite")
        return values

    def _first_unparsable(self, block: _Block) -> int:
        """Index of the first token that is not exactly one number to np.fromstring
        (blockwise, then one by one)."""
        starts = block.starts
        for a in range(0, len(starts), _PARSE_BLOCK):
            b = min(a + _PARSE_BLOCK, len(starts))
            end = int(starts[b - 1]) + len(block.token(b - 1))
            if _count_numbers(block.text[int(starts[a]) : end]) != b - a:
                for t in range(a, b):
                    if _count_numbers(block.token(t)) != 1:
                        return t
        raise BALFormatError(0, "could not convert the text to numbers")

    def _check_indices(self, block: _Block, values: np.ndarray | None) -> None:
        """Camera and point indices are integers ([+-]digits, as in the header) and, when
        converted, within the header's counts."""
        starts, count, width = block.starts, self._count, self._width
        j = min(len(starts), width * self._num_obs - count)
        if j <= 0:
            return
        first = (-count) % width  # the block's first camera index (token 0: a point's if
        # first is width - 1)
        if first == 0 and j % width == 0:  # whole observations, the usual block: slices
            tokens = np.arange(j).reshape(-1, width)[:, :2].ravel()
        else:
            cameras = np.arange(first, j, width)
            tokens = np.stack([cameras, cameras + 1], axis=1).ravel()
            if first == width - 1:
                tokens = np.append(0, tokens)
            tokens = tokens[tokens < j]
        is_camera = (tokens - first) % width == 0
        bad = _not_integers(block.text, starts[tokens])
        if values is not None:
            column = values[tokens]
            bad |= (column < 0) | (column >= np.where(is_camera, self._num_cameras,
                                                      self._num_points))
        if not bad.any():
            return
        i = int(np.argmax(bad))
        t = int(tokens[i])
        what, limit = (("camera", self._num_cameras) if is_camera[i]
                       else ("point", self._num_points))
        if not _INTEGER.fullmatch(block.token(t)):
            reason = f"{what} index must be an integer"
        else:
            index = int(values[t]) if values is not None else 0
            reason = (f"{what} index {index} is out of range: the header declares "
                      f"{limit} {what}s (indices 0 to {limit - 1})")
        self._fail(block, t, reason)

    def _store(self, values: np.ndarray) -> None:
        """Put a block's values in place: fields of observations, then parameters."""
        count, nobs, width = self._count, self._num_obs, self._width
        j = max(0, min(len(values), width * nobs - count))
        if j:
            rows = (count + j + width - 1) // width
            columns = [self._camera_index.reserve(rows), self._point_index.reserve(rows),
                       self._observations.reserve(rows)[:, 0],
                       self._observations.array[:, 1]]
            if width == 5:
                columns.append(self._sigma.reserve(rows))
            elif width == 7:
                covariance = self._covariance.reserve(rows)
                columns += [covariance[:, 0], covariance[:, 1], covariance[:, 2]]
            for field, column in enumerate(columns):
                t0 = (field - count) % width
                part = values[t0:j:width]
                r0 = (count + t0) // width
                column[r0 : r0 + len(part)] = part
        if j < len(values):
            p0 = count + j - width * nobs
            self._params.reserve(p0 + len(values) - j)[p0 : p0 + len(values) - j] = values[j:]

    def _truncated(self) -> NoReturn:
        found, nobs, last_line, width = self._count, self._num_obs, self._last_line, self._width
        if found < width * nobs:
            rows, partial = divmod(found, width)
            raise BALFormatError(
                last_line if partial else last_line + 1,
                f"truncated file: the header declares {nobs} observations, the file ends "
                f"after {rows}" + (f" and {partial} field(s) of the next" if partial else ""),
            )
        found_cams = found - width * nobs
        ncam, npts = self._num_cameras, self._num_points
        if found_cams < 9 * ncam:
            raise BALFormatError(
                last_line + 1, f"truncated file: expected {9 * ncam} camera values "
                f"({ncam} cameras x 9), found {found_cams}"
            )
        raise BALFormatError(
            last_line + 1, f"truncated file: expected {3 * npts} point values "
            f"({npts} points x 3), found {found_cams - 9 * ncam}"
        )

    def _describe(self, k: int) -> str:
        """What body token k is, in words: 'observation 3 (x)', 'camera 0 value 6 (f)'."""
        width = self._width
        if k < width * self._num_obs:
            i, j = divmod(k, width)
            return f"observation {i} {OBSERVATION_FORMS[width][j]}"
        k -= width * self._num_obs
        if k < 9 * self._num_cameras:
            i, j = divmod(k, 9)
            return f"camera {i} value {j} ({CAMERA_FIELDS[j]})"
        i, j = divmod(k - 9 * self._num_cameras, 3)
        return f"point {i} {POINT_FIELDS[j]}"

    def _fail(self, block: _Block, t: int, reason: str) -> NoReturn:
        raise BALFormatError(block.token_line(t), f"{reason}: {_show(block.token(t))}")


def decimal_numbers(text: bytes, starts: np.ndarray, end: int | None = None
                    ) -> np.ndarray | None:
    """The float64 values of the whitespace-separated tokens of text[:end], which start at
    `starts` (every token there), by the compiled conversion where its build is current,
    else numpy's; None where one of them is not a number. Correctly rounded either way."""
    end = len(text) if end is None else end
    parse = _compiled_parser()
    values = parse(text, end, starts) if parse is not None else None
    if values is None:
        values = _fromstring(text[int(starts[0]) : end]) if len(starts) else np.empty(0)
    return values if values is not None and len(values) == len(starts) else None


def _fromstring(text: bytes) -> np.ndarray | None:
    """The numbers of whitespace-separated text (numpy's reference conversion), or None
    where numpy refuses it."""
    try:
        return np.fromstring(text, dtype=np.float64, sep=" ")
    except ValueError:
        return None


@cache
def _compiled_parser() -> Callable[[bytes, int, np.ndarray], np.ndarray | None] | None:
    """The compiled decimal conversion where its ahead-of-time build is current (reading
    never waits on numba's JIT), else None: numpy's."""
    from .backends import compiled

    if compiled.aot_manifest() is None:
        return None
    from .backends import numba_text

    return numba_text.parse_numbers


def _count_numbers(text: bytes) -> int:
    """How many numbers np.fromstring reads from `text` (-1 when it stops early)."""
    values = _fromstring(text)
    return -1 if values is None else len(values)


# ---------------------------------------------------------------- writing


def bal_bytes(problem: BALProblem) -> bytes:
    """The problem as plain BAL text, every float with 17 significant digits (exact)."""
    header = f"{problem.num_cameras} {problem.num_points} {problem.num_observations}\n"
    values = np.concatenate([problem.cameras.ravel(), problem.points.ravel()])
    return b"".join([header.encode(), *_observation_lines(problem), *_value_lines(values)])


def _observation_lines(problem: BALProblem) -> Iterator[bytes]:
    """Observation lines in blocks, one %-operation per block (much faster than per row),
    with the problem's sigma or covariance 'sxx sxy syy' when it has one."""
    extra: list[np.ndarray] = []
    if problem.observation_sigma is not None:
        extra = [problem.observation_sigma]
    elif problem.observation_covariance is not None:
        cov = problem.observation_covariance
        extra = [cov[:, 0, 0], cov[:, 0, 1], cov[:, 1, 1]]
    row_format = "%d %d" + " %.16e" * (2 + len(extra)) + "\n"
    for a in range(0, problem.num_observations, _WRITE_BLOCK):
        b = a + _WRITE_BLOCK
        columns = (problem.camera_index[a:b].tolist(), problem.point_index[a:b].tolist(),
                   problem.observations[a:b, 0].tolist(), problem.observations[a:b, 1].tolist(),
                   *(column[a:b].tolist() for column in extra))
        flat = tuple(v for row in zip(*columns, strict=True) for v in row)
        yield ((row_format * len(columns[0])) % flat).encode("ascii")


def _value_lines(values: np.ndarray) -> Iterator[bytes]:
    for a in range(0, len(values), _WRITE_BLOCK):
        block = tuple(values[a : a + _WRITE_BLOCK].tolist())
        yield (("%.16e\n" * len(block)) % block).encode("ascii")


def write_bal(problem: BALProblem, dest: str | os.PathLike | BinaryIO | io.TextIOBase) -> None:
    """Write BAL text to a path (a .bz2 or .gz suffix compresses) or an open file object."""
    data = bal_bytes(problem)
    if isinstance(dest, (str, os.PathLike)):
        with _open_for_writing(Path(dest)) as f:
            f.write(data)
    elif isinstance(dest, io.TextIOBase):
        dest.write(data.decode("ascii"))
    else:
        dest.write(data)


def _open_for_writing(path: Path) -> BinaryIO:
    openers: dict[str, Callable[..., Any]] = {".bz2": bz2.open, ".gz": gzip.open}
    return openers.get(path.suffix.lower(), open)(path, "wb")


def whitening(sxx: np.ndarray, sxy: np.ndarray, syy: np.ndarray) -> np.ndarray:
    """The whitening of 2x2 covariances Sigma = [[sxx, sxy], [sxy, syy]]: per observation
    (w00, w10, w11), the lower-triangular W = L^-1 where Sigma = L L^T (Cholesky), so that
    |W r|^2 = r^T Sigma^-1 r. Sigma = sigma^2 I gives W = I / sigma exactly (the square
    root of a rounded square is exact), the 1-field sigma's whitening. Where Sigma is not
    positive definite an entry is NaN, infinite or a diagonal not positive
    (`whitening_is_valid`)."""
    sxx, sxy, syy = (np.asarray(a, dtype=np.float64) for a in (sxx, sxy, syy))
    with np.errstate(all="ignore"):
        l11 = np.sqrt(sxx)
        l21 = sxy / l11
        l22 = np.sqrt(syy - l21 * l21)
        w00 = 1.0 / l11
        w11 = 1.0 / l22
        w10 = -(l21 * w00) * w11
    return np.stack([w00, w10, w11], axis=-1)


def whitening_is_valid(w: np.ndarray) -> np.ndarray:
    """Per row of `whitening`'s result: whether its covariance was positive definite and
    its whitening finite."""
    return np.isfinite(w).all(axis=-1) & (w[..., 0] > 0) & (w[..., 2] > 0)


def _not_integers(text: bytes, starts: np.ndarray) -> np.ndarray:
    """Per token start in `text` (ASCII only): whether the token is not an integer
    ([+-]digits).

    Fast path: the 8 bytes from each start are read as one little-endian uint64 and tested
    bytewise in its bits: every byte before the first whitespace must be a digit. A token
    it cannot pass (a sign, 8 digits or more, the last 8 bytes of `text`) is matched on
    its own."""
    near_end = starts > len(text) - 8
    at = np.where(near_end, 0, starts)
    words = np.ndarray((max(len(text) - 7, 1),), dtype="<u8", buffer=text.ljust(8),
                       strides=(1,))[at]
    high = np.uint64(0x8080808080808080)
    space = ~(words + np.uint64(0x5F5F5F5F5F5F5F5F)) & high  # bytes <= 32
    before = (space & (~space + np.uint64(1))) - np.uint64(1)  # bits below the first one
    below_0 = ~(words + np.uint64(0x5050505050505050)) & high  # bytes < 48
    above_9 = (words + np.uint64(0x4646464646464646)) & high  # bytes >= 58
    suspect = np.flatnonzero(((below_0 | above_9) & before) | (space == 0) | near_end)
    bad = np.zeros(len(starts), dtype=bool)
    for i in suspect:
        match = _TOKEN.match(text, int(starts[i]))
        bad[i] = not (match and _INTEGER.fullmatch(match.group()))
    return bad
