"""A worker started again under the name of one that died (SIGKILL, a container restarted
with the same hostname and pid 1) takes over the dead one's RQ registration instead of
failing with RQ's "There exists an active worker named ... already"; the job the dead one
held is still recovered. A name that a live worker holds is refused with a sentence.

The name-taking rules run against the session's real redis-server with RQ's own
registration; the end-to-end test SIGKILLs a real `python -m worker` and starts another
under its name at once.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
import uuid
from pathlib import Path

import httpx
import pytest
import redis
from conftest import (
    LADYBUG,
    ROOT,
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

from worker.presence import Presence, live_workers
from worker.registration import NameInUse, take_name
from worker.store import JobStore

OPTIONS = fixed_iterations(60)


@pytest.fixture
def store(redis_url) -> JobStore:
    return JobStore(redis.Redis.from_url(redis_url), f"wr-{uuid.uuid4().hex[:8]}")


def registered(store: JobStore, name: str, queues: list[str] | None = None) -> SimpleWorker:
    """An RQ registration of `name` left behind as by a SIGKILL (no death recorded)."""
    names = queues or [store.keys.prefix]
    worker = SimpleWorker([Queue(q, connection=store.redis) for q in names],
                          connection=store.redis, name=name)
    worker.register_birth()
    return worker


def present(store: JobStore, name: str, interval_s: float, **info) -> None:
    """A presence record of `name`, as a running worker beats, with `info` overriding its
    host and pid."""
    presence = Presence(store.redis, store.keys, name, interval_s, lambda: {})
    presence.beat()
    key = store.keys.worker(name)
    record = {**json.loads(store.redis.get(key)), **info}
    store.redis.set(key, json.dumps(record), px=int(3 * interval_s * 1000))


def assert_free(store: JobStore, name: str, queues: list[str]) -> None:
    """No registration of `name` is left, in RQ's hash or its sets; RQ accepts it again."""
    key = SimpleWorker.redis_worker_namespace_prefix + name
    assert not store.redis.exists(key)
    assert not store.redis.exists(key + ":executions")
    for q in queues:
        assert key.encode() not in store.redis.smembers(f"rq:workers:{q}")
    assert key.encode() not in store.redis.smembers("rq:workers")
    registered(store, name, queues)


def test_a_registration_without_presence_is_taken_over(store):
    name = f"gone-{uuid.uuid4().hex[:6]}"
    queues = [store.keys.prefix, f"{store.keys.prefix}:opencl"]
    registered(store, name, queues)
    with pytest.raises(ValueError, match="There exists an active worker"):
        registered(store, name)
    assert take_name(store.redis, store.keys, name, wait_s=5) is True
    assert_free(store, name, queues)


def test_a_registration_of_a_dead_process_on_this_host_is_taken_over_at_once(store):
    name = f"killed-{uuid.uuid4().hex[:6]}"
    registered(store, name)
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    present(store, name, 30.0, pid=dead.pid)  # its presence has not expired yet
    t0 = time.monotonic()
    assert take_name(store.redis, store.keys, name, wait_s=30) is True
    assert time.monotonic() - t0 < 2
    assert_free(store, name, [store.keys.prefix])


def test_a_registration_that_names_this_very_process_is_taken_over(store):
    """A container restarted with the same hostname: the new worker is pid 1 again."""
    name = f"pid1-{uuid.uuid4().hex[:6]}"
    registered(store, name)
    present(store, name, 30.0, pid=os.getpid())
    assert take_name(store.redis, store.keys, name, wait_s=30) is True
    assert_free(store, name, [store.keys.prefix])


def test_a_worker_elsewhere_that_stops_beating_is_taken_over_when_its_presence_expires(store):
    name = f"elsewhere-{uuid.uuid4().hex[:6]}"
    registered(store, name)
    present(store, name, 0.2, hostname="another-host")
    t0 = time.monotonic()
    assert take_name(store.redis, store.keys, name, wait_s=5) is True
    assert 0.3 < time.monotonic() - t0 < 3
    assert_free(store, name, [store.keys.prefix])


def test_a_name_a_live_worker_holds_is_refused_with_a_sentence(store):
    name = f"live-{uuid.uuid4().hex[:6]}"
    registered(store, name)
    present(store, name, 30.0, hostname="another-host", pid=4242)
    with pytest.raises(NameInUse) as caught:
        take_name(store.redis, store.keys, name, wait_s=0.3)
    message = str(caught.value)
    assert f"a live worker named '{name}'" in message
    assert "pid 4242 on another-host" in message and "FAISCEAU_WORKER_NAME" in message
    key = SimpleWorker.redis_worker_namespace_prefix + name
    assert store.redis.exists(key) and not store.redis.hexists(key, "death")


def test_a_free_name_needs_nothing(store):
    name = f"free-{uuid.uuid4().hex[:6]}"
    assert take_name(store.redis, store.keys, name, wait_s=5) is False
    old = registered(store, name)
    old.register_death()
    assert take_name(store.redis, store.keys, name, wait_s=5) is False


# -- end to end: SIGKILL a real `python -m worker`, start another under its name --------------

def start_worker(env: dict[str, str], name: str, log: Path) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "worker"], cwd=ROOT,
                            env={**env, "FAISCEAU_WORKER_NAME": name},
                            stdout=log.open("ab"), stderr=subprocess.STDOUT)


def presence_of(store: JobStore, name: str) -> dict | None:
    return next((w for w in live_workers(store.redis, store.keys) if w["name"] == name), None)


@pytest.mark.integration
def test_sigkilled_worker_restarts_under_its_name_and_its_job_is_recovered(redis_url,
                                                                           tmp_path):
    from solver import SolverOptions, read_bal, solve

    queue = f"faisceau-wr-{uuid.uuid4().hex[:6]}"
    env = base_env(FAISCEAU_REDIS_URL=redis_url, FAISCEAU_QUEUE=queue)
    store = JobStore(redis.Redis.from_url(redis_url), queue)
    port = free_port()
    service = start_service(env, port, tmp_path / "service.log")
    name = f"{queue}-w1"
    log = tmp_path / "worker.log"
    procs: list[subprocess.Popen] = []
    try:
        with httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=60) as api:
            procs.append(start_worker(env, name, log))
            wait_until(lambda: presence_of(store, name), 60, 0.05, "the worker to beat")
            job_id = accepted_id(submit_raw(api, LADYBUG.read_bytes(), **OPTIONS))
            wait_until(lambda: store.load_checkpoint(job_id), 60, 0.02, "a checkpoint")
            procs[0].send_signal(signal.SIGKILL)
            procs[0].wait(timeout=10)
            time.sleep(0.3)  # Redis may still apply what the dead process had sent
            checkpoint = store.load_checkpoint(job_id)
            assert store.get_job(job_id)["status"] == "running"

            procs.append(start_worker(env, name, log))  # at once, as a container restart
            wait_until(lambda: (presence_of(store, name) or {}).get("pid") == procs[1].pid,
                       60, 0.05, "the new worker to beat under the same name")
            time.sleep(1.0)
            assert procs[1].poll() is None, log.read_text()[-3000:]
            assert "There exists an active worker" not in log.read_text()
            rq_key = SimpleWorker.redis_worker_namespace_prefix + name
            assert not store.redis.hexists(rq_key, "death")

            job = wait_terminal(api, job_id, timeout=120)
            assert job["status"] == "succeeded", job
            assert job["attempts"] == 2 and store.get_job(job_id)["worker"] == name
            assert job["summary"]["resumed_from_iteration"] == checkpoint.iteration
            problem = read_bal(LADYBUG)
            direct = solve(problem, SolverOptions(**OPTIONS)).final_cost
            assert result_cost(api, job_id, problem) == pytest.approx(direct, rel=1e-9)
            assert procs[1].poll() is None
    finally:
        for proc in procs:
            stop_process(proc)
        stop_process(service)


@pytest.mark.integration
def test_a_stopped_worker_whose_name_was_taken_over_steps_aside(redis_url, tmp_path):
    """SIGSTOP a worker until its presence expires, start another under its name, SIGCONT
    the first: it exits and leaves the successor's RQ registration and presence alone
    (its RQ teardown would mark the successor dead); the successor runs the next job."""
    from worker.queue import enqueue, rq_queue
    from worker.settings import Settings

    queue = f"faisceau-wr-{uuid.uuid4().hex[:6]}"
    env = base_env(FAISCEAU_REDIS_URL=redis_url, FAISCEAU_QUEUE=queue)
    store = JobStore(redis.Redis.from_url(redis_url), queue)
    name = f"{queue}-w1"
    rq_key = SimpleWorker.redis_worker_namespace_prefix + name
    first = start_worker(env, name, tmp_path / "first.log")
    second = None
    try:
        wait_until(lambda: presence_of(store, name), 60, 0.05, "the first worker to beat")
        wait_until(lambda: store.redis.hget(rq_key, "state") == b"idle", 60, 0.05,
                   "its RQ worker to wait for runs (its signal handlers set)")
        first.send_signal(signal.SIGSTOP)
        second = start_worker(env, name, tmp_path / "second.log")
        wait_until(lambda: (presence_of(store, name) or {}).get("pid") == second.pid, 60, 0.05,
                   "the second worker to take the name over")
        first.send_signal(signal.SIGCONT)
        wait_until(lambda: first.poll() is not None, 20, 0.1, "the displaced worker to exit")
        assert first.returncode == 0
        assert "another worker took this name over" in (tmp_path / "first.log").read_text()
        time.sleep(1.0)  # beats of the second worker, none of the first
        assert second.poll() is None
        assert not store.redis.hexists(rq_key, "death")
        assert presence_of(store, name)["pid"] == second.pid

        settings = Settings(queue=queue, redis_url=redis_url)
        job_id = store.new_id()
        data = (ROOT / "tests" / "data" / "fixture-gtsam-dubrovnik-3-7-pre.txt.bz2").read_bytes()
        store.append_input(job_id, data)
        store.create_job(job_id, {}, fixed_iterations(3), len(data))
        enqueue(rq_queue(store.redis, settings), store, job_id, settings)
        wait_until(lambda: store.get_job(job_id)["status"] == "succeeded", 60, 0.1,
                   "the successor to run a job")
        assert store.get_job(job_id)["worker"] == name
    finally:
        if first.poll() is None:
            first.send_signal(signal.SIGCONT)
        stop_process(first)
        if second is not None:
            stop_process(second)
