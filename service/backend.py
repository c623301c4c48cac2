"""What the routes talk to: the Redis clients (sync and async), the job store (and its async
twin, `job_store.AsyncJobStore`) and the queue,
the event tail and the stream slots. Built once per app and injected into routes. One code
path for both modes: the clients are built from a URL, `FAISCEAU_REDIS_URL`'s or, without
it, that of the embedded store's private redis-server (`worker.embedded`), started here.

The async client's pool is a blocking one: past `ASYNC_POOL_CONNECTIONS` commands in flight,
a request waits (up to `ASYNC_POOL_TIMEOUT_S`) for a connection instead of failing with "Too
many connections". Nothing holds a pooled connection while idle: websockets and long-polls
wait on the event tail's own connection."""

from __future__ import annotations

from dataclasses import dataclass, field

from redis import Redis
from redis.asyncio import BlockingConnectionPool
from redis.asyncio import Redis as AsyncRedis
from rq import Queue

from worker.embedded import EmbeddedBackend
from worker.queue import rq_queue
from worker.settings import Settings, configure
from worker.store import JobStore
from worker.watchdog import Watchdog
from worker.webhooks import Deliverer

from .job_store import AsyncJobStore
from .quotas import StreamSlots
from .tail import EventTail
from .webhooks import start_deliverer

ASYNC_POOL_CONNECTIONS = 100
ASYNC_POOL_TIMEOUT_S = 10.0


@dataclass
class Backend:
    settings: Settings
    redis: Redis
    aredis: AsyncRedis
    store: JobStore
    queue: Queue
    tail: EventTail
    streams: StreamSlots
    embedded: EmbeddedBackend | None = None
    watchdog: Watchdog | None = field(default=None, repr=False)
    deliverer: Deliverer | None = field(default=None, repr=False)
    # The async store of the routes and the stream, on `aredis` under `store`'s keys.
    astore: AsyncJobStore = field(init=False, repr=False)

    def __post_init__(self) -> None:
        self.astore = AsyncJobStore(self.aredis, self.store.keys, self.queue)

    def start(self) -> None:
        """Start the embedded worker, or the API's own watchdog on a real Redis, and the
        webhook deliverer."""
        self.deliverer = start_deliverer(self.store, self.settings)
        if self.embedded is not None:
            self.embedded.start()
        else:
            self.watchdog = Watchdog(self.store, self.queue, self.settings).start()

    async def stop(self) -> None:
        """Stop the worker or watchdog, close the clients, then stop the embedded server."""
        if self.embedded is not None:
            self.embedded.stop()
        if self.watchdog is not None:
            self.watchdog.stop()
        if self.deliverer is not None:
            self.deliverer.stop()
        await self.tail.aclose()
        await self.aredis.aclose()
        self.close()

    def close(self) -> None:
        """Stop the embedded redis-server if it still runs (idempotent): also for an app
        whose lifespan never ran or failed."""
        if self.embedded is not None:
            self.embedded.close()


def open_backend(settings: Settings) -> Backend:
    """A backend on `settings.redis_url`, or on the embedded store when it is unset (its
    redis-server starts now; `EmbeddedStoreError` says why it cannot)."""
    configure(settings)
    embedded = None if settings.redis_url else EmbeddedBackend(settings)
    url = settings.redis_url or embedded.url
    redis = embedded.redis if embedded else Redis.from_url(url, health_check_interval=30)
    aredis = AsyncRedis.from_pool(BlockingConnectionPool.from_url(
        url, max_connections=ASYNC_POOL_CONNECTIONS, timeout=ASYNC_POOL_TIMEOUT_S))
    tail_redis = AsyncRedis.from_url(url)
    store = JobStore(redis, settings.queue)
    return Backend(settings, redis, aredis, store, rq_queue(redis, settings),
                   EventTail(tail_redis), StreamSlots(settings.max_streams_per_key), embedded)
