"""Device-aware jobs: which OpenCL devices a worker has, which queue a job goes to, and
whether any live worker can run a job's `device`.

A job whose `options.device` is not `cpu` goes to the queue `<queue>-opencl`; only
workers with an OpenCL device listen on it (before their CPU queue). Workers advertise
their devices (`solver.backends.opencl.devices()`) in their presence record, so the API
can refuse a device no live worker has, and the watchdog can fail a queued device job
whose last capable worker disappeared. `FAISCEAU_DISABLE_OPENCL=1` makes a worker CPU-only.
"""

from __future__ import annotations

import functools
import logging
import os
from collections.abc import Iterable
from typing import Any

from redis import Redis
from rq import Queue

from .keys import Keys
from .presence import live_workers
from .settings import Settings
from .store import JobStore

log = logging.getLogger(__name__)

DISABLE_ENV = "FAISCEAU_DISABLE_OPENCL"
DEVICE_QUEUE_SUFFIX = "-opencl"
# What a worker advertises of each device (the rest of `devices()` stays local).
ADVERTISED = ("spec", "platform_index", "platform", "device_index", "device", "type",
              "fp64", "global_memory_bytes", "compute_units")


@functools.cache
def local_devices() -> tuple[dict[str, Any], ...]:
    """This process's OpenCL devices (none when disabled, or without pyopencl/ICD)."""
    if os.environ.get(DISABLE_ENV, "").strip().lower() in ("1", "true", "yes"):
        return ()
    try:
        from solver.backends.opencl import devices
        found = devices()
    except Exception as exc:  # a broken ICD must not stop a CPU worker
        log.warning("OpenCL device discovery failed: %s", exc)
        return ()
    return tuple({k: d[k] for k in ADVERTISED if k in d} for d in found)


def device_queue_name(base: str) -> str:
    return base + DEVICE_QUEUE_SUFFIX


def needs_device(options: dict[str, Any] | None) -> bool:
    """Whether a job's options ask for something other than the CPU."""
    return bool(options) and str(options.get("device", "cpu")).strip() != "cpu"


def job_queue(queue: Queue, record: dict[str, Any] | None) -> Queue:
    """The queue a job runs from: `queue`, or its device queue for device jobs."""
    if record is None or not needs_device(record.get("options")):
        return queue
    return Queue(device_queue_name(queue.name), connection=queue.connection)


def worker_queues(connection: Redis, settings: Settings,
                  devices: Iterable[dict[str, Any]] | None = None) -> list[Queue]:
    """The queues a worker listens on: the device queue first when it has a device."""
    devices = local_devices() if devices is None else tuple(devices)
    names = ([device_queue_name(settings.queue)] if devices else []) + [settings.queue]
    return [Queue(name, connection=connection) for name in names]


def _selector_matches(selector: str, index: int, name: str) -> bool:
    """As `solver.backends.opencl.select_device`: an index or a name substring."""
    if selector.isdigit():
        return int(selector) == index
    return selector.lower() in str(name).lower()


def spec_matches(spec: str, device: dict[str, Any]) -> bool:
    """Whether an advertised device satisfies a `device` option value."""
    parts = spec.strip().split(":")
    if parts[0] != "opencl":
        return False
    if len(parts) == 1:
        return True
    return (len(parts) == 3
            and _selector_matches(parts[1], device.get("platform_index", -1),
                                  device.get("platform", ""))
            and _selector_matches(parts[2], device.get("device_index", -1),
                                  device.get("device", "")))


def capable_workers(workers: list[dict[str, Any]], spec: str) -> list[dict[str, Any]]:
    """The live workers (presence records) that can run `device=spec`."""
    if spec.strip() == "cpu":
        return list(workers)
    return [w for w in workers if any(spec_matches(spec, d) for d in w.get("devices") or ())]


def unavailable_message(spec: str, workers: list[dict[str, Any]]) -> str:
    """Why no live worker can run `device=spec`, listing the devices that are live."""
    live = sorted({f"{d.get('spec')} ({d.get('device')})"
                   for w in workers for d in w.get("devices") or ()})
    have = ", ".join(live) if live else "none"
    return f"no live worker has the device {spec!r} (devices of live workers: {have})"


def check_device(redis: Redis, keys: Keys, spec: str) -> str | None:
    """None when a live worker can run `device=spec`, else the reason it cannot."""
    if spec.strip() == "cpu":
        return None
    workers = live_workers(redis, keys)
    return None if capable_workers(workers, spec) else unavailable_message(spec, workers)


def devices_summary(workers: list[dict[str, Any]]) -> dict[str, Any]:
    """For `GET /v1/info`: CPU workers and each distinct OpenCL device with its workers."""
    by_device: dict[tuple[str, str, str], dict[str, Any]] = {}
    for w in workers:
        for d in w.get("devices") or ():
            key = (w.get("hostname") or "", str(d.get("spec")), str(d.get("device")))
            entry = by_device.setdefault(key, {
                "spec": d.get("spec"), "device": d.get("device"),
                "platform": d.get("platform"), "type": d.get("type"), "fp64": d.get("fp64"),
                "hostname": w.get("hostname"), "workers": []})
            entry["workers"].append(w.get("name"))
    opencl = list(by_device.values())
    return {"cpu_workers": len(workers),
            "opencl_workers": sum(1 for w in workers if w.get("devices")),
            "opencl": opencl}


def device_queue(queue: Queue) -> Queue:
    """The device queue that goes with the CPU queue `queue`."""
    return Queue(device_queue_name(queue.name), connection=queue.connection)


def fail_stranded_jobs(store: JobStore, queue: Queue, settings: Settings) -> list[str]:
    """Fail queued device jobs that no live worker can run any more; returns their ids.

    Runs in the watchdog: a job accepted while an OpenCL worker was live must not wait
    forever after that worker (the last one with its device) is gone. A device job whose
    run died with a worker before it was claimed is back in the device queue by then
    (`watchdog.requeue_dequeued_jobs` runs first), so it is seen here too.
    """
    waiting = device_queue(queue)
    rq_ids = waiting.get_job_ids()
    if not rq_ids:
        return []
    workers = live_workers(store.redis, store.keys)
    failed = []
    for rq_id in rq_ids:
        job_id = rq_id.rsplit("-", 1)[0]
        record = store.get_job(job_id)
        if record is None or record.get("status") != "queued":
            continue
        spec = str((record.get("options") or {}).get("device", "cpu"))
        if capable_workers(workers, spec):
            continue
        error = unavailable_message(spec, workers) + "; the job cannot run"
        if store.finish(job_id, "failed", error=error, ttl_s=settings.result_ttl_s,
                        only_from=frozenset({"queued"})):
            waiting.remove(rq_id)
            failed.append(job_id)
            log.warning("job %s failed: %s", job_id, error)
    return failed
