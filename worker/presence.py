"""Worker presence: each worker beats a short-lived record, so `/v1/health` counts only
workers alive now (RQ's own registration outlives a SIGKILLed worker by minutes). A worker
whose name a successor took over stops beating and leaves the successor's record."""

from __future__ import annotations

import json
import os
import socket
import threading
import time
from collections.abc import Callable
from typing import Any

from redis import Redis

from .keys import Keys


class Presence:
    """Beats `name`'s presence every `interval_s` until stopped; `describe` gives the
    worker's current state and job; `displaced`, checked before each later beat, says
    that another worker holds the name now (then the beats end)."""

    def __init__(self, redis: Redis, keys: Keys, name: str, interval_s: float,
                 describe: Callable[[], dict[str, Any]]) -> None:
        self.redis, self.keys, self.name = redis, keys, name
        self.interval_s = interval_s
        self.describe = describe
        self.displaced: Callable[[], bool] = lambda: False
        self._stop = threading.Event()
        self._gone = False
        self._thread = threading.Thread(target=self._run, name=f"presence-{name}", daemon=True)

    def start(self) -> Presence:
        self.beat()
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._gone:
            return
        self.redis.delete(self.keys.worker(self.name))
        self.redis.zrem(self.keys.workers, self.name)

    def beat(self) -> None:
        info = {"name": self.name, "hostname": socket.gethostname(), "pid": os.getpid(),
                **self.describe()}
        ttl_ms = int(3 * self.interval_s * 1000)
        with self.redis.pipeline() as pipe:
            pipe.set(self.keys.worker(self.name), json.dumps(info), px=ttl_ms)
            pipe.zadd(self.keys.workers, {self.name: time.time()})
            pipe.execute()

    def _run(self) -> None:
        while not self._stop.wait(self.interval_s):
            try:
                if self.displaced():
                    self._gone = True
                    return
                self.beat()
            except Exception:  # a Redis hiccup must not stop the beats
                continue


def live_workers(redis: Redis, keys: Keys) -> list[dict[str, Any]]:
    """The workers whose presence has not expired, forgetting those that have."""
    names = [n.decode() for n in redis.zrange(keys.workers, 0, -1)]
    if not names:
        return []
    raws = redis.mget([keys.worker(n) for n in names])
    gone = [n for n, raw in zip(names, raws, strict=True) if raw is None]
    if gone:
        redis.zrem(keys.workers, *gone)
    return [json.loads(raw) for raw in raws if raw is not None]
