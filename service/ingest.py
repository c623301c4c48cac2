"""Uploads: the body streams into the job's input blob in chunks under the upload cap
(nothing is held whole), and each chunk is checked before it is stored (`UploadCheck`):
decompressed under its cap (bz2/gzip bombs) and read by the solver's incremental BAL reader,
which stores no values: the header and the problem size at once, then the whole body's
layout (fields per line, integer indices, nothing past the declared end, text no longer
than the header allows) and, for the first `validate_max_bytes` of text, its numbers. A
bad body is refused at the chunk that shows it: nothing more is decompressed, parsed or
stored, and the rest of the request is drained (bounded) so the client reads the answer.

An upload that starts with the zip magic bytes is a COLMAP model: `zip_ingest` spools it
to a temporary file (under the same upload cap) and checks it once it is complete."""

from __future__ import annotations

from collections.abc import AsyncIterator, Iterator
from contextlib import asynccontextmanager, contextmanager
from typing import Any

from python_multipart.multipart import MultipartParser, parse_options_header
from redis.asyncio import Redis as AsyncRedis
from starlette.concurrency import run_in_threadpool

from solver import BALFormatError, BALProblem
from solver.bal import BALReader, Decompressor
from worker.job_io import ZIP_MAGIC, is_zip
from worker.settings import Settings

from .problems import Problem
from .quotas import check_problem_size
from .zip_ingest import ZipUploadCheck

MAX_OPTIONS_BYTES = 64 * 1024
DRAIN_LIMIT_BYTES = 64 * 1024 * 1024


class UploadCheck:
    """The BAL check of an upload as it arrives, one stored chunk at a time (CPU work: call
    it from a worker thread), or, for a .zip, the COLMAP check of `zip_ingest` once it is
    complete. Raises the 400/413 problem of the first defect."""

    def __init__(self, settings: Settings) -> None:
        self.settings = settings
        self.decompressor = Decompressor(settings.max_decompressed_bytes)
        self.reader = BALReader(keep=False)
        self.sized = False
        # The first bytes, until there are enough to tell a .zip; then the zip's check.
        self.head: bytes | None = b""
        self.zip: ZipUploadCheck | None = None

    def feed(self, data: bytes) -> None:
        if self.head is not None:
            self.head += data
            if len(self.head) < len(ZIP_MAGIC):
                return
            data = self._told()
        if self.zip is not None:
            self.zip.feed(data)
            return
        with _as_problem(self.settings.max_decompressed_bytes):
            for piece in self.decompressor.feed(data):
                self._read(piece)

    def _told(self) -> bytes:
        """The first bytes, once they tell a .zip from a BAL file (or the upload ended)."""
        data, self.head = self.head or b"", None
        if is_zip(data):
            self.zip = ZipUploadCheck(self.settings)
        return data

    def finish(self) -> dict[str, Any]:
        """The end of the upload: the last checks; returns the problem's size."""
        if self.head is not None:
            self.feed(self._told())
        if self.zip is not None:
            return self.zip.finish()
        with _as_problem(self.settings.max_decompressed_bytes):
            for piece in self.decompressor.close():
                self._read(piece)
            try:
                self.reader.finish()
            finally:
                self._check_size()
        ncam, npts, nobs = self.reader.header or (0, 0, 0)
        return {"num_cameras": ncam, "num_points": npts, "num_observations": nobs}

    @property
    def parsed(self) -> BALProblem | None:
        """After `finish`: the problem, when the check read it whole (a COLMAP model up to
        `validate_max_bytes`), to be stored parsed; None for a BAL file, whose check keeps
        no values."""
        return self.zip.problem if self.zip is not None else None

    def _read(self, piece: bytes) -> None:
        if self.reader.convert and self.decompressor.total > self.settings.validate_max_bytes:
            self.reader.stop_converting()
        try:
            self.reader.feed(piece)
        finally:
            self._check_size()

    def _check_size(self) -> None:
        """A problem over the size limits is refused as such (413), even when the read of
        its header's block also found a format error."""
        if not self.sized and self.reader.header is not None:
            check_problem_size(*self.reader.header, self.settings)
            self.sized = True


class UploadSink:
    """Counts the upload and appends it to the input blob in chunks of the configured size,
    each checked first by `check` (if given)."""

    def __init__(self, aredis: AsyncRedis, key: str, settings: Settings,
                 check: UploadCheck | None = None) -> None:
        self.aredis, self.key = aredis, key
        self.limit = settings.max_upload_bytes
        self.chunk_bytes = settings.upload_chunk_bytes
        self.check = check
        self.buffer = bytearray()
        self.total = 0

    async def write(self, data: bytes) -> None:
        self.total += len(data)
        if self.total > self.limit:
            raise Problem(413, f"The upload is larger than the limit of {self.limit} bytes.",
                          slug="upload-too-large", title="Upload too large",
                          limit=self.limit)
        self.buffer += data
        while len(self.buffer) >= self.chunk_bytes:
            await self._store(bytes(self.buffer[: self.chunk_bytes]))
            del self.buffer[: self.chunk_bytes]

    async def close(self) -> None:
        if self.buffer:
            await self._store(bytes(self.buffer))
            self.buffer.clear()

    async def inspect(self) -> dict[str, int]:
        """After `close`: the check's verdict on the whole upload; the problem's size."""
        if self.check is None:
            raise RuntimeError("inspect() needs an UploadSink with a check")
        return await run_in_threadpool(self.check.finish)

    async def _store(self, chunk: bytes) -> None:
        if self.check is not None:
            await run_in_threadpool(self.check.feed, chunk)
        await self.aredis.rpush(self.key, chunk)


async def receive_raw(chunks: AsyncIterator[bytes], sink: UploadSink) -> None:
    """Store a raw body (application/octet-stream)."""
    async with _drained_on_problem(chunks):
        async for chunk in _capped(chunks, sink):
            await sink.write(chunk)
        await sink.close()


async def receive_multipart(chunks: AsyncIterator[bytes], content_type: str,
                            sink: UploadSink, fields: dict[str, str] | None = None) -> str:
    """Store the `file` part of a multipart body; returns the `options` part's text.
    `fields`, when given, receives the `file` part's `filename` and the `name` and
    `webhook` parts."""
    _, params = parse_options_header(content_type)
    boundary = params.get(b"boundary")
    if not boundary:
        raise Problem(400, "The multipart body has no boundary in its Content-Type.",
                      slug="bad-multipart", title="Malformed multipart body")
    parts = _Parts()
    parser = MultipartParser(boundary, parts.callbacks())
    async with _drained_on_problem(chunks):
        try:
            async for chunk in _capped(chunks, sink):
                parser.write(chunk)
                for piece in parts.take_file_data():
                    await sink.write(piece)
            parser.finalize()
        except Problem:
            raise
        except Exception as exc:
            raise Problem(400, f"The multipart body is malformed: {exc}.", slug="bad-multipart",
                          title="Malformed multipart body") from None
        for piece in parts.take_file_data():
            await sink.write(piece)
        await sink.close()
    if parts.file_parts == 0:
        raise Problem(400, "The multipart body has no `file` part; send the BAL file as "
                      "`file`.", slug="missing-file", title="No file")
    if parts.file_parts > 1:
        raise Problem(400, "The multipart body has more than one `file` part; send one BAL "
                      "file per job.", slug="bad-multipart", title="Malformed multipart body")
    if fields is not None:
        fields["filename"] = parts.filename
        fields["name"] = parts.label.decode("utf-8", errors="replace")
        fields["webhook"] = parts.webhook.decode("utf-8", errors="replace")
    return parts.options.decode("utf-8", errors="replace")


async def _capped(chunks: AsyncIterator[bytes], sink: UploadSink) -> AsyncIterator[bytes]:
    """The body's chunks; 413 past the cap."""
    seen = 0
    async for chunk in chunks:
        seen += len(chunk)
        if seen > sink.limit:
            raise Problem(413, f"The upload is larger than the limit of {sink.limit} bytes.",
                          slug="upload-too-large", title="Upload too large", limit=sink.limit)
        yield chunk


@asynccontextmanager
async def _drained_on_problem(chunks: AsyncIterator[bytes]) -> AsyncIterator[None]:
    """On a problem raised before the body is read (a cap, a bad BAL chunk), read on
    (bounded, storing nothing) before answering, so clients see the problem rather than a
    reset connection."""
    try:
        yield
    except Problem:
        drained = 0
        async for rest in chunks:
            drained += len(rest)
            if drained > DRAIN_LIMIT_BYTES:
                break
        raise


class _Parts:
    """python-multipart callbacks collecting the `file` data and the `options` text."""

    def __init__(self) -> None:
        self.name = ""
        self.field, self.value = bytearray(), bytearray()
        self.headers: dict[bytes, bytes] = {}
        self.file_data: list[bytes] = []
        self.options = bytearray()
        self.file_parts = 0
        self.filename = ""
        self.label = bytearray()
        self.webhook = bytearray()

    def callbacks(self) -> dict[str, Any]:
        return {"on_part_begin": self._begin, "on_header_field": self._field,
                "on_header_value": self._value, "on_header_end": self._header_end,
                "on_headers_finished": self._headers_done, "on_part_data": self._data}

    def take_file_data(self) -> list[bytes]:
        data, self.file_data = self.file_data, []
        return data

    def _begin(self) -> None:
        self.name, self.headers = "", {}

    def _field(self, data: bytes, start: int, end: int) -> None:
        self.field += data[start:end]

    def _value(self, data: bytes, start: int, end: int) -> None:
        self.value += data[start:end]

    def _header_end(self) -> None:
        self.headers[bytes(self.field).lower()] = bytes(self.value)
        self.field, self.value = bytearray(), bytearray()

    def _headers_done(self) -> None:
        _, params = parse_options_header(self.headers.get(b"content-disposition", b""))
        self.name = params.get(b"name", b"").decode("utf-8", errors="replace")
        if self.name == "file":
            self.file_parts += 1
            self.filename = params.get(b"filename", b"").decode("utf-8", errors="replace")

    def _data(self, data: bytes, start: int, end: int) -> None:
        if self.name == "file":
            self.file_data.append(bytes(data[start:end]))
        elif self.name == "options":
            if len(self.options) + end - start > MAX_OPTIONS_BYTES:
                raise Problem(422, "The options field is too long.", slug="invalid-options",
                              title="Invalid solver options",
                              errors=[{"field": "options", "message": "too long"}])
            self.options += data[start:end]
        elif self.name == "name" and len(self.label) < MAX_OPTIONS_BYTES:
            self.label += data[start:end]
        elif self.name == "webhook" and len(self.webhook) < MAX_OPTIONS_BYTES:
            self.webhook += data[start:end]


@contextmanager
def _as_problem(cap: int) -> Iterator[None]:
    """The solver's format errors as 400 problems, its size errors as 413."""
    try:
        yield
    except BALFormatError as exc:
        if exc.line == 0 and "exceeds the limit" in exc.reason:  # Decompressor's cap
            raise Problem(413, f"The decompressed file is larger than the limit of {cap} "
                          "bytes.", slug="decompressed-too-large",
                          title="Decompressed file too large", limit=cap) from None
        if "longer than its header allows" in exc.reason:  # solver.bal.text_budget
            raise Problem(413, f"The decompressed file is too large: {exc}.",
                          slug="decompressed-too-large",
                          title="Decompressed file too large", line=exc.line) from None
        where = {"line": exc.line} if exc.line > 0 else {}
        raise Problem(400, f"The file is not a valid BAL problem: {exc}.", slug="bal-format",
                      title="Invalid BAL file", **where) from None
