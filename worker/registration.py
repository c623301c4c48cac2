"""A worker's name on Redis: taking over the RQ registration that a dead worker of the same
name left behind.

RQ refuses to register a worker whose name has a registration without a death mark, and a
SIGKILLed SimpleWorker leaves one for the job timeout plus two minutes. A worker with a
stable name (FAISCEAU_WORKER_NAME, or the default hostname.pid of a container, where the
pid is 1 at every start) would crash-loop that long. Our presence record (three beats)
tells whether the name's holder is alive; a dead holder's registration is removed with
RQ's own registry clean-up, and the jobs it held are recovered by the watchdog as for any
lost worker (their heartbeats expired with it).
"""

from __future__ import annotations

import json
import logging
import os
import socket
import time

from redis import Redis
from rq import Queue, SimpleWorker
from rq.utils import as_text
from rq.worker_registration import REDIS_WORKER_KEYS, clean_worker_registry

from .keys import Keys

log = logging.getLogger(__name__)


class NameInUse(Exception):
    """A live worker holds the name this one was given."""


def take_name(connection: Redis, keys: Keys, name: str, wait_s: float,
              poll_s: float = 0.1) -> bool:
    """Make `name` free for RQ's registration: True when a dead holder's registration was
    removed, False when there was none. A holder is dead when its presence expired, or
    when its presence names this host and a pid that is gone or is this process. A holder
    with a live presence elsewhere is waited for up to `wait_s` (a stopped process stops
    beating); raises NameInUse if it is still beating then."""
    key = SimpleWorker.redis_worker_namespace_prefix + name
    if not _registered_alive(connection, key):
        return False
    deadline = time.monotonic() + wait_s
    while True:
        holder = _presence(connection, keys, name)
        if holder is None or _gone_from_this_host(holder):
            break
        if time.monotonic() >= deadline:
            raise NameInUse(
                f"a live worker named {name!r} runs as pid {holder.get('pid')} on "
                f"{holder.get('hostname')}: give this worker another name "
                "(FAISCEAU_WORKER_NAME or --name)")
        time.sleep(poll_s)
    _remove_registration(connection, key)
    log.warning("worker %s: took over the registration its dead predecessor left", name)
    return True


def _registered_alive(connection: Redis, key: str) -> bool:
    """Whether RQ holds a registration under `key` with no death mark (RQ's own test)."""
    return bool(connection.exists(key)) and not connection.hexists(key, "death")


def _presence(connection: Redis, keys: Keys, name: str) -> dict | None:
    raw = connection.get(keys.worker(name))
    return json.loads(raw) if raw is not None else None


def _gone_from_this_host(holder: dict) -> bool:
    """Whether a presence record names a process of this host that no longer runs, or this
    very process (a container restarted with the same hostname and pid)."""
    if holder.get("hostname") != socket.gethostname() or not isinstance(holder.get("pid"), int):
        return False
    pid = holder["pid"]
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    except PermissionError:  # another user's process: alive
        return False
    return False


def _remove_registration(connection: Redis, key: str) -> None:
    """Delete RQ's hash and executions set of a dead worker, then drop its key from RQ's
    worker sets (those of the queues it named, and the set of all workers)."""
    queues = [q for q in as_text(connection.hget(key, "queues") or b"").split(",") if q]
    with connection.pipeline() as pipe:
        pipe.delete(key, f"{key}:executions")
        pipe.srem(REDIS_WORKER_KEYS, key)
        pipe.execute()
    for name in queues:
        clean_worker_registry(Queue(name, connection=connection))
