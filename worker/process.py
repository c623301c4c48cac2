"""The worker process: an RQ SimpleWorker on the configured queue, plus its presence beat
and a watchdog. SimpleWorker runs each job in this process, so a SIGKILL stops the solve
and its heartbeat together, and the watchdog elsewhere can recover the job."""

from __future__ import annotations

import logging
import os
import signal
import socket
import time
from contextlib import suppress
from typing import Any

from redis import Redis
from redis.exceptions import ConnectionError as RedisConnectionError
from redis.exceptions import TimeoutError as RedisTimeoutError
from rq import Queue, SimpleWorker
from rq.timeouts import TimerDeathPenalty
from rq.utils import as_text, utcformat

from .devices import local_devices, worker_queues
from .presence import Presence
from .queue import ClaimingQueue, rq_queue
from .registration import take_name
from .settings import Settings
from .store import JobStore
from .watchdog import Watchdog

log = logging.getLogger(__name__)


class FaisceauWorker(SimpleWorker):
    """SimpleWorker that can also run in a thread (embedded mode): timer-based time limits
    and no signal handlers there. On several queues it pops runs into their intermediate
    lists (`ClaimingQueue`) and so takes them out again when it starts one. A worker whose
    name another worker took over (it was stopped long enough to look dead) is
    `displaced`: it stops, and leaves the successor's registration alone."""

    in_thread = False
    command_poll_s = 1.0
    queue_class = ClaimingQueue

    def __init__(self, queues: list[Queue | str], *args: Any, **kwargs: Any) -> None:
        super().__init__([ClaimingQueue(q.name, connection=q.connection)
                          if isinstance(q, Queue) and not isinstance(q, ClaimingQueue) else q
                          for q in queues], *args, **kwargs)

    def prepare_job_execution(self, job: Any, remove_from_intermediate_queue: bool = False
                              ) -> None:
        super().prepare_job_execution(job, remove_from_intermediate_queue=True)

    def displaced(self) -> bool:
        """Whether RQ's registration under this name is another worker's now (a later
        birth: `registration.take_name` in a worker started under this name)."""
        if self.birth_date is None:
            return False
        birth = self.connection.hget(self.key, "birth")
        return birth is not None and as_text(birth) != utcformat(self.birth_date)

    def register_death(self) -> None:
        """RQ's death mark, on this worker's own registration only (never a successor's)."""
        if not self.displaced():
            super().register_death()

    def _install_signal_handlers(self) -> None:
        if not self.in_thread:
            super()._install_signal_handlers()

    def subscribe(self) -> None:
        """RQ's command channel, polled every second rather than every 60 s: after a Redis
        restart the lost subscription leaves RQ's thread waiting a whole poll, and a
        shutdown joins that thread."""
        self.pubsub = self.connection.pubsub()
        self.pubsub.subscribe(**{self.pubsub_channel_name: self.handle_payload})
        self.pubsub_thread = self.pubsub.run_in_thread(
            sleep_time=self.command_poll_s, daemon=True,
            exception_handler=self._pubsub_exception_handler)


class ThreadWorker(FaisceauWorker):
    in_thread = True
    death_penalty_class = TimerDeathPenalty


def default_name() -> str:
    return f"{socket.gethostname()}.{os.getpid()}"


def describe(worker: SimpleWorker) -> dict[str, Any]:
    """State, current job (our id, not the RQ run id), queues and OpenCL devices for the
    presence record."""
    try:
        rq_id = worker.get_current_job_id()
        state = worker.get_state()
    except Exception:
        rq_id, state = None, "unknown"
    job = rq_id.rsplit("-", 1)[0] if rq_id else None
    return {"state": str(getattr(state, "value", state)), "current_job": job,
            "queues": worker.queue_names(), "devices": list(local_devices())}


def build(connection: Redis, settings: Settings, *, name: str | None = None,
          in_thread: bool = False) -> tuple[SimpleWorker, Presence, Watchdog]:
    """A worker on the settings' queue (and its device queue when it has an OpenCL
    device) with its presence and watchdog (not started)."""
    queue = rq_queue(connection, settings)
    cls = ThreadWorker if in_thread else FaisceauWorker
    worker = cls(worker_queues(connection, settings), connection=connection,
                 name=name or settings.worker_name or default_name())
    presence = Presence(connection, JobStore(connection, settings.queue).keys, worker.name,
                        settings.heartbeat_s, lambda: describe(worker))
    presence.displaced = lambda: _displaced(worker)
    watchdog = Watchdog(JobStore(connection, settings.queue), queue, settings)
    return worker, presence, watchdog


def serve(settings: Settings) -> None:
    """Run a worker until SIGINT/SIGTERM (`python -m worker`). A dead worker's registration
    under the same name is taken over first (`registration.take_name`)."""
    if not settings.redis_url:
        raise SystemExit("python -m worker needs FAISCEAU_REDIS_URL (the queue's Redis)")
    connection = Redis.from_url(settings.redis_url)
    preload_solver()
    worker, presence, watchdog = build(connection, settings)
    take_name(connection, presence.keys, worker.name,
              wait_s=settings.heartbeat_ttl_s + settings.heartbeat_s)
    presence.start()
    watchdog.start()
    log.info("worker %s on %s, queue %s", worker.name, settings.redis_url, settings.queue)
    try:
        while True:
            try:
                worker.work(with_scheduler=False, logging_level=settings.log_level.upper())
            except (RedisConnectionError, RedisTimeoutError) as exc:
                log.warning("worker %s lost Redis: %s", worker.name, exc)
            if _stopping(worker) or not _await_redis(connection, worker):
                break
            worker = _rebuilt(connection, settings, worker)
            presence.describe = lambda w=worker: describe(w)
            presence.displaced = lambda w=worker: _displaced(w)
    finally:
        watchdog.stop()
        with suppress(RedisConnectionError, RedisTimeoutError):
            presence.stop()


def preload_solver() -> None:
    """Import the solver (numpy, scipy, CHOLMOD) and load its compiled kernels now rather
    than inside the first job, where they would add some 0.3 s (imports), 0.5 s (kernels
    from numba's cache) or seconds (compiling them on an empty cache) to its time."""
    from solver import bundle  # noqa: F401

    with suppress(ImportError):  # a worker without CHOLMOD still runs the other solvers
        from solver.linear import cholmod  # noqa: F401
    from solver.backends.kernel_load import load_kernels

    # The compiled kernels load (or compile, on an empty cache) here, not in a first job.
    load = load_kernels()
    if load is not None:
        log.info("%s", load.describe())


def _await_redis(connection: Redis, worker: SimpleWorker, interval_s: float = 0.5) -> bool:
    """Wait until Redis answers again (RQ's loop quits when Redis vanishes mid-job);
    False when a stop was requested meanwhile."""
    while not _stopping(worker):
        try:
            connection.ping()
            return True
        except (RedisConnectionError, RedisTimeoutError):
            time.sleep(interval_s)
    return False


def _displaced(worker: FaisceauWorker) -> bool:
    """Whether another worker took `worker`'s name over; if so, this process stops as on
    SIGTERM: at once when idle, else after its current run (which, fenced, stops at its
    next write); before RQ set its handlers, SIGTERM's default action ends it, which
    writes nothing either."""
    if not worker.displaced():
        return False
    log.warning("worker %s: another worker took this name over; stopping", worker.name)
    if not worker.in_thread:
        os.kill(os.getpid(), signal.SIGTERM)
    return True


def _stopping(worker: SimpleWorker) -> bool:
    """Whether SIGINT/SIGTERM asked this worker to stop (RQ marks an idle worker's stop
    only by the request date)."""
    return worker._stop_requested or worker._shutdown_requested_date is not None


def _rebuilt(connection: Redis, settings: Settings, old: SimpleWorker) -> SimpleWorker:
    """A fresh RQ worker under the same name, after marking the old registration dead."""
    with suppress(RedisConnectionError, RedisTimeoutError):
        old.register_death()
    log.info("worker %s reconnected to Redis; working again", old.name)
    return FaisceauWorker(worker_queues(connection, settings), connection=connection,
                          name=old.name)
