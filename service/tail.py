"""One XREAD BLOCK for every job stream this API process is watching.

Websockets and long-polls wait for new events here instead of each blocking a pooled Redis
connection: however many streams are open, waiting costs this one connection, and the
request pool stays free for ordinary requests. A waiter wakes when its stream gains an entry
after its cursor, or at its timeout (it then reads the stream itself, so an entry the tail
missed while Redis was away only costs that timeout)."""

from __future__ import annotations

import asyncio
import logging
from contextlib import suppress

from redis.asyncio import Redis as AsyncRedis
from redis.exceptions import RedisError

log = logging.getLogger(__name__)

BLOCK_MS = 250
RETRY_S = 1.0
# How long a stream or long-poll waits here before it reads its job's status anyway.
RECHECK_S = 2.0

StreamId = tuple[int, int]


def parse_id(entry_id: str | bytes) -> StreamId:
    """A stream entry id (`<ms>-<seq>`) as a comparable pair."""
    text = entry_id.decode() if isinstance(entry_id, bytes) else entry_id
    ms, _, seq = text.partition("-")
    return int(ms), int(seq or 0)


class EventTail:
    """Waiters per stream key, woken by one background XREAD over all of them."""

    def __init__(self, redis: AsyncRedis, block_ms: int = BLOCK_MS) -> None:
        self._redis, self._block_ms = redis, block_ms
        self._waiters: dict[str, dict[asyncio.Future[None], StreamId]] = {}
        self._wake: asyncio.Event | None = None
        self._task: asyncio.Task[None] | None = None

    async def wait(self, key: str, after: str | bytes, timeout: float) -> bool:
        """Wait until stream `key` has an entry after id `after`, at most `timeout` s;
        whether one arrived (False on timeout: the caller reads the stream anyway)."""
        future: asyncio.Future[None] = asyncio.get_running_loop().create_future()
        self._waiters.setdefault(key, {})[future] = parse_id(after)
        self._start()
        try:
            done, _ = await asyncio.wait({future}, timeout=timeout)
            return bool(done)
        finally:
            self._forget(key, future)

    async def aclose(self) -> None:
        task, self._task = self._task, None
        if task is not None and task.get_loop() is asyncio.get_running_loop():
            task.cancel()
            with suppress(asyncio.CancelledError):
                await task
        await self._redis.aclose()

    def _start(self) -> None:
        """Wake the reader, or start it (again, if the app now runs on another loop)."""
        loop = asyncio.get_running_loop()
        wake = self._wake
        if (wake is None or self._task is None or self._task.done()
                or self._task.get_loop() is not loop):
            wake = self._wake = asyncio.Event()
            self._task = loop.create_task(self._run(wake), name="event-tail")
        wake.set()

    def _forget(self, key: str, future: asyncio.Future[None]) -> None:
        waiters = self._waiters.get(key)
        if waiters is not None:
            waiters.pop(future, None)
            if not waiters:
                del self._waiters[key]

    async def _run(self, wake: asyncio.Event) -> None:
        while True:
            if not self._waiters:
                wake.clear()
                await wake.wait()
                continue
            streams = {key: "{}-{}".format(*min(w.values())) for key, w in self._waiters.items()}
            try:
                found = await self._redis.xread(streams, block=self._block_ms, count=1)
            except RedisError as exc:
                log.warning("event tail: Redis error, retrying in %.0f s: %s", RETRY_S, exc)
                await asyncio.sleep(RETRY_S)
                continue
            for raw_key, entries in found or ():
                self._wake_after(raw_key.decode() if isinstance(raw_key, bytes) else raw_key,
                                 parse_id(entries[0][0]))

    def _wake_after(self, key: str, first: StreamId) -> None:
        """Wake (and drop) the waiters of `key` whose cursor is before entry `first`."""
        waiters = self._waiters.get(key, {})
        for future, cursor in list(waiters.items()):
            if cursor < first:
                if not future.done():
                    future.set_result(None)
                del waiters[future]
        if not waiters:
            self._waiters.pop(key, None)
