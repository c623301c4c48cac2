"""A worker that dies after taking a run off the queue and before claiming the job: the job
is `queued`, its run in no queue. The watchdog puts the run back (same run id, front of the
queue), leaves runs of live workers alone, acts once, and fails a device job that no live
worker can run.

The dead worker is a real RQ `SimpleWorker` that dequeues and starts the run through RQ's
own API and then stops (no presence beat: as after a SIGKILL); everything runs on the
session's real redis-server, each test on its own queue.
"""

from __future__ import annotations

import time
import uuid

import httpx
import pytest
import redis
from conftest import (
    DUBROVNIK,
    Workers,
    accepted_id,
    base_env,
    fixed_iterations,
    free_port,
    result_cost,
    start_service,
    stop_process,
    submit_raw,
    wait_terminal,
    wait_until,
)
from rq import Queue, SimpleWorker
from rq.job import Job

from worker import watchdog
from worker.devices import device_queue
from worker.presence import Presence
from worker.queue import dequeued_runs, enqueue, queue_position, rq_queue
from worker.settings import Settings
from worker.store import JobStore
from worker.watchdog import requeue_dequeued_jobs, watch_once

PROBLEM = {"num_cameras": 1, "num_points": 1, "num_observations": 1}
POCL = {"spec": "opencl:0:0", "platform_index": 0, "platform": "Portable Computing Language",
        "device_index": 0, "device": "pthread-cpu", "type": "cpu", "fp64": True}
# How far a dying worker got: popped (BLMOVE into the intermediate list), prepared (RQ
# execution created, in the StartedJobRegistry), started (RQ job status `started`, the job
# function about to run `JobStore.claim`).
STAGES = ("popped", "prepared", "started")


@pytest.fixture
def stack(redis_url):
    """(JobStore, RQ queue, Settings) on a fresh queue of the real Redis."""
    name = f"dq-{uuid.uuid4().hex[:8]}"
    connection = redis.Redis.from_url(redis_url)
    settings = Settings(queue=name, heartbeat_s=0.2, max_attempts=2, redis_url=None)
    return JobStore(connection, name), rq_queue(connection, settings), settings


def new_job(stack, options: dict | None = None) -> str:
    store, queue, settings = stack
    job_id = store.new_id()
    store.create_job(job_id, PROBLEM, options or {}, 6)
    enqueue(queue, store, job_id, settings)
    return job_id


def take(queues: list[Queue], name: str, stage: str,
         worker_class: type[SimpleWorker] = SimpleWorker) -> SimpleWorker:
    """An RQ worker called `name` takes the first run of `queues` up to `stage`, then stops
    doing anything (its RQ registration stays, as after a SIGKILL)."""
    worker = worker_class(queues, connection=queues[0].connection, name=name)
    worker.register_birth()
    taken = worker.dequeue_job_and_maintain_ttl(timeout=None)
    assert taken is not None
    job, _ = taken
    if stage in ("prepared", "started"):
        worker.prepare_execution(job)
    if stage == "started":
        worker.prepare_job_execution(job, remove_from_intermediate_queue=len(queues) == 1)
    return worker


def beat_presence(store: JobStore, name: str, devices: list | None = None) -> None:
    """A live presence record for `name`, as a running `python -m worker` keeps."""
    Presence(store.redis, store.keys, name, 5.0, lambda: {"devices": devices or []}).beat()


def age_first_seen(queue: Queue, rq_id: str, seconds: float) -> None:
    """Make RQ's first-seen mark of an intermediate-list entry `seconds` old."""
    queue.connection.set(queue.intermediate_queue.get_first_seen_key(rq_id),
                         time.time() - seconds)


def assert_waiting_again(stack, job_id: str, queue: Queue | None = None) -> None:
    """The job is queued with its original run id, that run is waiting, the dead run's
    RQ bookkeeping is gone and no event was added."""
    store, base, _ = stack
    queue = queue or base
    rq_id = f"{job_id}-1"
    record = store.get_job(job_id)
    assert record["status"] == "queued" and record["attempts"] == 0
    assert record["rq_id"] == rq_id
    assert queue.connection.lpos(queue.key, rq_id) is not None
    assert queue.started_job_registry.get_job_ids(cleanup=False) == []
    assert queue.intermediate_queue.get_job_ids() == []
    assert not queue.connection.exists(queue.intermediate_queue.get_first_seen_key(rq_id))
    rq_job = Job.fetch(rq_id, connection=queue.connection)
    assert rq_job.get_status() == "queued" and rq_job.worker_name is None
    assert rq_job.get_executions() == []
    assert store.raw_events(job_id) == []


@pytest.mark.parametrize("stage", STAGES)
def test_run_of_a_dead_worker_is_queued_again_once(stack, stage):
    store, queue, settings = stack
    job_id, behind = new_job(stack), new_job(stack)
    take([queue], f"dead-{uuid.uuid4().hex[:6]}", stage)
    assert queue.job_ids == [f"{behind}-1"]
    if stage == "popped":
        # No worker is named yet: a live one starts the run within milliseconds, so the
        # run counts as lost only once it stayed in the intermediate list a heartbeat TTL.
        assert requeue_dequeued_jobs(store, queue, settings) == []
        assert queue.intermediate_queue.get_job_ids() == [f"{job_id}-1"]
        age_first_seen(queue, f"{job_id}-1", 2 * settings.heartbeat_ttl_s)

    assert requeue_dequeued_jobs(store, queue, settings) == [job_id]
    assert_waiting_again(stack, job_id)
    assert queue.job_ids == [f"{job_id}-1", f"{behind}-1"]  # back where it was
    assert queue_position(queue, store.get_job(job_id)) == 0

    store.redis.delete(store.keys.reap_lock(job_id))
    assert requeue_dequeued_jobs(store, queue, settings) == []
    assert queue.job_ids == [f"{job_id}-1", f"{behind}-1"]
    assert store.claim(job_id, "w2", settings.heartbeat_ttl_s) == 1


@pytest.mark.parametrize("stage", ("prepared", "started"))
def test_run_held_by_a_live_worker_is_left_alone(stack, stage):
    store, queue, settings = stack
    job_id = new_job(stack)
    name = f"live-{uuid.uuid4().hex[:6]}"
    beat_presence(store, name)
    take([queue], name, stage)
    for _ in range(2):
        assert requeue_dequeued_jobs(store, queue, settings) == []
    assert queue.job_ids == []
    assert queue.started_job_registry.get_job_ids(cleanup=False) == [f"{job_id}-1"]
    assert store.get_job(job_id)["status"] == "queued"
    assert store.claim(job_id, name, settings.heartbeat_ttl_s) == 1


def test_worker_started_again_under_the_same_name_does_not_hold_the_old_run(stack):
    """A worker rebuilt under its name (after a Redis outage: `worker.process`) is live,
    but the run its predecessor took before dying is not its own."""
    store, queue, settings = stack
    job_id = new_job(stack)
    name = f"again-{uuid.uuid4().hex[:6]}"
    beat_presence(store, name)
    old = take([queue], name, "started")
    old.register_death()
    time.sleep(0.01)
    SimpleWorker([queue], connection=store.redis, name=name).register_birth()
    assert requeue_dequeued_jobs(store, queue, settings) == [job_id]
    assert_waiting_again(stack, job_id)


def test_a_watchdog_holding_the_lock_acts_alone(stack):
    store, queue, settings = stack
    job_id = new_job(stack)
    take([queue], f"dead-{uuid.uuid4().hex[:6]}", "started")
    store.redis.set(store.keys.reap_lock(job_id), 1, px=60_000)  # another process acts
    assert requeue_dequeued_jobs(store, queue, settings) == []
    assert queue.job_ids == []
    store.redis.delete(store.keys.reap_lock(job_id))
    assert requeue_dequeued_jobs(store, queue, settings) == [job_id]
    assert_waiting_again(stack, job_id)


def test_a_watchdog_acting_on_a_stale_view_does_nothing(stack, monkeypatch):
    """A second watchdog that read the dead run before the first one replaced it (and
    takes the lock after the first let it go) must not touch the fresh run, which a live
    worker may hold by then."""
    store, queue, settings = stack
    job_id = new_job(stack)
    take([queue], f"dead-{uuid.uuid4().hex[:6]}", "started")
    stale = dequeued_runs([queue, device_queue(queue)])
    assert requeue_dequeued_jobs(store, queue, settings) == [job_id]
    store.redis.delete(store.keys.reap_lock(job_id))
    live = f"live-{uuid.uuid4().hex[:6]}"
    beat_presence(store, live)
    take([queue], live, "prepared")
    monkeypatch.setattr(watchdog, "dequeued_runs", lambda queues: stale)
    assert requeue_dequeued_jobs(store, queue, settings) == []
    assert queue.job_ids == []
    (execution,) = Job.fetch(f"{job_id}-1", connection=store.redis).get_executions()
    assert execution.worker_name == live
    assert store.claim(job_id, live, settings.heartbeat_ttl_s) == 1


def test_a_late_claim_by_the_presumed_dead_worker_wins(stack):
    """A worker that claims the job after all (it was only slow) keeps it: the watchdog's
    swap is a transaction on the record at the same attempt."""
    store, queue, settings = stack
    job_id = new_job(stack)
    name = f"slow-{uuid.uuid4().hex[:6]}"
    take([queue], name, "started")
    assert store.claim(job_id, name, settings.heartbeat_ttl_s) == 1
    assert requeue_dequeued_jobs(store, queue, settings) == []
    assert queue.job_ids == [] and store.get_job(job_id)["status"] == "running"


@pytest.mark.parametrize("capable", (False, True))
def test_device_job_of_a_dead_worker_is_failed_or_queued_again(stack, capable):
    store, queue, settings = stack
    job_id = new_job(stack, {"device": "opencl"})
    devices = device_queue(queue)
    assert devices.job_ids == [f"{job_id}-1"]
    beat_presence(store, "cpu-worker")
    if capable:
        beat_presence(store, "other-opencl-worker", [POCL])
    take([devices, queue], f"dead-opencl-{uuid.uuid4().hex[:6]}", "started")
    watch_once(store, queue, settings)
    record = store.get_job(job_id)
    if capable:
        assert_waiting_again(stack, job_id, devices)
        assert devices.job_ids == [f"{job_id}-1"]
    else:
        assert record["status"] == "failed", record
        assert "no live worker has the device 'opencl'" in record["error"]
        assert record["error"].endswith("the job cannot run")
        assert devices.job_ids == []
        assert devices.started_job_registry.get_job_ids(cleanup=False) == []


# -- a worker on two queues (an OpenCL worker: device queue, then CPU queue) -----------------

@pytest.mark.parametrize("device_job", (False, True))
def test_two_queue_worker_killed_after_the_pop_leaves_a_run_the_watchdog_finds(stack,
                                                                               device_job):
    """`FaisceauWorker` pops from either queue into that queue's intermediate list (RQ's
    own multi-queue pop, BLPOP, left the run nowhere): the watchdog puts it back."""
    from worker.process import FaisceauWorker

    store, queue, settings = stack
    devices = device_queue(queue)
    job_id = new_job(stack, {"device": "opencl"} if device_job else None)
    source = devices if device_job else queue
    beat_presence(store, "other-opencl-worker", [POCL])
    take([devices, queue], f"dead-opencl-{uuid.uuid4().hex[:6]}", "popped", FaisceauWorker)
    assert source.job_ids == []
    assert source.intermediate_queue.get_job_ids() == [f"{job_id}-1"]
    assert requeue_dequeued_jobs(store, queue, settings) == []  # not yet a heartbeat TTL
    age_first_seen(source, f"{job_id}-1", 2 * settings.heartbeat_ttl_s)
    assert requeue_dequeued_jobs(store, queue, settings) == [job_id]
    assert_waiting_again(stack, job_id, source)


def test_two_queue_worker_takes_the_device_queue_first_and_empties_the_lists(stack):
    from worker.process import FaisceauWorker

    store, queue, settings = stack
    devices = device_queue(queue)
    cpu_job = new_job(stack)
    device_job = new_job(stack, {"device": "opencl"})
    take([devices, queue], f"w-{uuid.uuid4().hex[:6]}", "started", FaisceauWorker)
    assert devices.job_ids == [] and devices.intermediate_queue.get_job_ids() == []
    assert devices.started_job_registry.get_job_ids(cleanup=False) == [f"{device_job}-1"]
    assert queue.job_ids == [f"{cpu_job}-1"]
    take([devices, queue], f"w-{uuid.uuid4().hex[:6]}", "started", FaisceauWorker)
    assert queue.job_ids == [] and queue.intermediate_queue.get_job_ids() == []
    assert queue.started_job_registry.get_job_ids(cleanup=False) == [f"{cpu_job}-1"]


def test_two_queue_worker_waiting_on_the_device_queue_takes_a_later_cpu_run(stack):
    """Blocked on its first queue, the worker still sees a run pushed to its second one
    within `ClaimingQueue.poll_s`; with nothing to take it raises RQ's DequeueTimeout."""
    import threading

    from rq.exceptions import DequeueTimeout

    from worker.queue import ClaimingQueue

    store, queue, settings = stack
    devices = device_queue(queue)
    with pytest.raises(DequeueTimeout):
        ClaimingQueue.dequeue_any([devices, queue], 1, connection=store.redis)
    timer = threading.Timer(0.3, new_job, (stack,))
    timer.start()
    t0 = time.monotonic()
    job, source = ClaimingQueue.dequeue_any([devices, queue], 10, connection=store.redis)
    timer.join()
    assert source.name == queue.name and job.id.endswith("-1")
    assert time.monotonic() - t0 < 0.3 + ClaimingQueue.poll_s + 1
    assert queue.intermediate_queue.get_job_ids() == [job.id]


# -- end to end: a real service and a real `python -m worker` ---------------------------------

OPTIONS = fixed_iterations(8)


@pytest.mark.integration
def test_real_worker_runs_the_job_a_dead_worker_took(redis_url, tmp_path):
    """The service's watchdog puts the run back; a worker started afterwards runs it to
    the direct solve's result, as attempt 1."""
    from solver import SolverOptions, read_bal, solve

    name = f"faisceau-dq-{uuid.uuid4().hex[:6]}"
    env = base_env(FAISCEAU_REDIS_URL=redis_url, FAISCEAU_QUEUE=name)
    port = free_port()
    service = start_service(env, port, tmp_path / "service.log")
    connection = redis.Redis.from_url(redis_url)
    queue = Queue(name, connection=connection)
    store = JobStore(connection, name)
    try:
        with httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=60) as api:
            job_id = accepted_id(submit_raw(api, DUBROVNIK.read_bytes(), **OPTIONS))
            rq_id = f"{job_id}-1"
            take([queue], f"{name}-dead", "prepared")
            assert store.get_job(job_id)["status"] == "queued"
            wait_until(lambda: queue.job_ids == [rq_id], 20, 0.05, "the run to be queued again")
            assert api.get(f"/v1/jobs/{job_id}").json()["queue_position"] == 0
            workers = Workers(env, api, tmp_path)
            try:
                workers.ensure(1)
                job = wait_terminal(api, job_id, timeout=120)
                assert job["status"] == "succeeded", job
                assert job["attempts"] == 1
                problem = read_bal(DUBROVNIK)
                expected = solve(problem, SolverOptions(**OPTIONS)).final_cost
                assert result_cost(api, job_id, problem) == pytest.approx(expected, rel=1e-9)
            finally:
                workers.stop()
    finally:
        stop_process(service)
