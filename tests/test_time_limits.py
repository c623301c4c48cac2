"""The job time limit: the solver's own `max_wall_time_s` (what is left of
`FAISCEAU_JOB_TIMEOUT_S`) ends a long solve as `succeeded` with the best solution so far;
the worker fails a job only when the solve ignores that limit. Also the worker's other
per-iteration duties: snapshots only for a watcher, a stream marker at the end, the
queue position by LPOS."""

from __future__ import annotations

import asyncio
import subprocess
import sys
import time
from pathlib import Path

import fakeredis
import httpx
import numpy as np
import pytest
from conftest import (
    LADYBUG,
    ROOT,
    accepted_id,
    bal_cost,
    base_env,
    fixed_iterations,
    free_port,
    start_service,
    stop_process,
    submit_fake,
    submit_raw,
    wait_terminal,
    wait_until,
    ws_messages,
)

from solver import SolverOptions, read_bal
from worker import jobs
from worker.jobs import JobRun, within_budget, within_thread_cap
from worker.queue import queue_position, queue_position_async, rq_queue
from worker.settings import Settings
from worker.store import JobStore

DUBROVNIK = Path(__file__).parent / "data" / "fixture-gtsam-dubrovnik-3-7-pre.txt.bz2"
JOB_TIMEOUT_S = 0.5
ENDLESS = fixed_iterations(1000)


# -- unit tests on fakeredis with the real solver --------------------------------------------


def test_within_budget_lowers_only_a_larger_limit():
    assert within_budget(SolverOptions(), 12.5).max_wall_time_s == 12.5
    assert within_budget(SolverOptions(max_wall_time_s=3.0), 12.5).max_wall_time_s == 3.0
    assert within_budget(SolverOptions(), -4.0).max_wall_time_s == jobs.MIN_SOLVE_BUDGET_S


def test_within_thread_cap_lowers_only_a_larger_count():
    assert within_thread_cap(SolverOptions(), 0).num_threads == 0
    assert within_thread_cap(SolverOptions(), 2).num_threads == 2
    assert within_thread_cap(SolverOptions(num_threads=1), 2).num_threads == 1
    assert within_thread_cap(SolverOptions(num_threads=8), 2).num_threads == 2


def test_a_worker_caps_the_threads_of_its_jobs(fake_stack, monkeypatch):
    """FAISCEAU_MAX_THREADS_PER_JOB reaches the solve; the job itself asked for every CPU."""
    import solver

    store, _, _ = fake_stack
    job_id = submit_fake(fake_stack, DUBROVNIK.read_bytes(), max_iterations=2)
    seen = []
    real_solve = solver.solve

    def spy(problem, options, *args, **kwargs):
        seen.append(options.num_threads)
        return real_solve(problem, options, *args, **kwargs)

    monkeypatch.setattr(solver, "solve", spy)
    monkeypatch.setenv("FAISCEAU_MAX_THREADS_PER_JOB", "1")
    settings = Settings(heartbeat_s=0.2, redis_url=None)
    assert settings.max_threads_per_job == 1
    assert JobRun(store, settings, job_id, "w").run() == "succeeded"
    assert seen == [1]
    assert store.get_job(job_id)["options"] == {"max_iterations": 2}  # the job as submitted


def test_a_job_out_of_time_succeeds_with_its_best_solution(fake_stack):
    store, _, _ = fake_stack
    job_id = submit_fake(fake_stack, DUBROVNIK.read_bytes(), **ENDLESS)
    limited = Settings(heartbeat_s=0.2, redis_url=None, job_timeout_s=1e-9)
    assert JobRun(store, limited, job_id, "w").run() == "succeeded"
    record = store.get_job(job_id)
    summary = record["summary"]
    assert summary["status"] == "max_wall_time" and summary["iterations"] < 1000
    cameras, points = store.load_result(job_id)
    problem = read_bal(DUBROVNIK)
    assert bal_cost(problem, cameras, points) == pytest.approx(summary["final_cost"], rel=1e-12)
    assert [e["iteration"] for e in store.events(job_id)] == list(
        range(summary["iterations"] + 1))


def test_the_worker_fails_a_solve_that_ignores_its_limit(fake_stack, monkeypatch):
    """The backstop: a solve that keeps reporting past the limit is stopped by the worker."""
    store, _, _ = fake_stack
    import solver.bundle

    real_solve = solver.bundle.solve

    def deaf_solve(problem, options, callback, **kwargs):
        def slow(report):
            time.sleep(0.15)
            return callback(report)
        return real_solve(problem, options.model_copy(update={"max_wall_time_s": 1e9}),
                          slow, **kwargs)

    monkeypatch.setattr(solver.bundle, "solve", deaf_solve)
    monkeypatch.setattr(jobs, "BACKSTOP_GRACE_S", 0.05)
    job_id = submit_fake(fake_stack, DUBROVNIK.read_bytes(), **ENDLESS)
    limited = Settings(heartbeat_s=0.2, redis_url=None, job_timeout_s=0.05)
    assert JobRun(store, limited, job_id, "w").run() == "failed"
    record = store.get_job(job_id)
    assert record["error"] == "the job exceeded its time limit of 0.05 s"
    assert [e["iteration"] for e in store.events(job_id)] == [0, 1]


def test_snapshots_are_stored_only_while_a_client_wants_points(fake_stack, monkeypatch):
    store, _, settings = fake_stack
    saved: list[tuple[str, int]] = []
    monkeypatch.setattr(store, "save_snapshot",
                        lambda jid, iteration, _points, _pipe=None: saved.append((jid, iteration)))
    unwatched = submit_fake(fake_stack, DUBROVNIK.read_bytes(), max_iterations=3)
    assert JobRun(store, settings, unwatched, "w").run() == "succeeded"
    assert saved == []

    watched = submit_fake(fake_stack, DUBROVNIK.read_bytes(), max_iterations=3)
    store.redis.set(store.keys.points_wanted(watched), 1, ex=30)
    assert JobRun(store, settings, watched, "w").run() == "succeeded"
    iterations = store.get_job(watched)["summary"]["iterations"]
    assert saved == [(watched, i) for i in range(iterations + 1)]
    assert not store.redis.exists(store.keys.points_wanted(watched))


def test_finishing_marks_the_stream_without_adding_an_iteration(fake_stack):
    store, _, settings = fake_stack
    job_id = submit_fake(fake_stack, DUBROVNIK.read_bytes(), max_iterations=2)
    assert JobRun(store, settings, job_id, "w").run() == "succeeded"
    raw = store.raw_events(job_id)
    assert raw[-1] == {"type": "finished", "status": "succeeded"}
    assert [e["iteration"] for e in store.events(job_id)] == list(range(len(raw) - 1))


def test_queue_position_is_the_place_in_the_queue():
    server = fakeredis.FakeServer()
    settings = Settings(heartbeat_s=0.2, redis_url=None)
    redis = fakeredis.FakeRedis(server=server)
    stack = JobStore(redis, settings.queue), rq_queue(redis, settings), settings
    store, queue, _ = stack
    ids = [submit_fake(stack, DUBROVNIK.read_bytes()) for _ in range(3)]
    records = [store.get_job(i) for i in ids]
    assert [queue_position(queue, r) for r in records] == [0, 1, 2]

    async def positions() -> list[int | None]:
        aredis = fakeredis.FakeAsyncRedis(server=server)
        return [await queue_position_async(aredis, queue, r) for r in records]

    assert asyncio.run(positions()) == [0, 1, 2]
    store.claim(ids[0], "w", settings.heartbeat_ttl_s)
    assert queue_position(queue, store.get_job(ids[0])) is None


# -- real parts: redis-server, `python -m service`, `python -m worker` -----------------------


@pytest.fixture(scope="module")
def limited_service(redis_url, tmp_path_factory):
    """A service and one worker on the test Redis (own queue) with a tiny job time limit."""
    env = base_env(FAISCEAU_REDIS_URL=redis_url, FAISCEAU_QUEUE="faisceau-time-limit",
                   FAISCEAU_JOB_TIMEOUT_S=str(JOB_TIMEOUT_S))
    logdir = tmp_path_factory.mktemp("time-limit")
    port = free_port()
    proc = start_service(env, port, logdir / "service.log")
    url = f"http://127.0.0.1:{port}"
    # Its own worker name: RQ refuses a second worker under a name already registered on
    # this Redis (the session's pool uses test-worker-N).
    worker = subprocess.Popen([sys.executable, "-m", "worker"], cwd=ROOT,
                              env={**env, "FAISCEAU_WORKER_NAME": "time-limit-worker"},
                              stdout=(logdir / "worker.log").open("wb"),
                              stderr=subprocess.STDOUT)
    try:
        with httpx.Client(base_url=url, timeout=60) as api:
            wait_until(lambda: api.get("/v1/health").status_code == 200, 60, 0.1,
                       "the worker to register")
            yield url, api
    finally:
        stop_process(worker)
        stop_process(proc)


@pytest.mark.integration
def test_a_job_at_the_service_time_limit_succeeds_with_max_wall_time(limited_service):
    url, api = limited_service
    submitted = submit_raw(api, LADYBUG.read_bytes(), max_wall_time_s=100, **ENDLESS)
    assert submitted.json()["notices"] == [
        f"max_wall_time_s was lowered from 100 to {JOB_TIMEOUT_S:g} s, this service's time "
        "limit per job (job_timeout_s)."]
    job_id = accepted_id(submitted)
    messages, code = ws_messages(url, job_id)
    job = wait_terminal(api, job_id)
    assert job["status"] == "succeeded", job["error"]
    assert job["options"]["max_wall_time_s"] == JOB_TIMEOUT_S
    summary = job["summary"]
    assert summary["status"] == "max_wall_time"
    assert code == 1000 and messages[-1] == {"type": "end", "status": "succeeded"}
    iterations = [m["iteration"] for m in messages if m["type"] == "iteration"]
    assert iterations == list(range(summary["iterations"] + 1))
    result = api.get(f"/v1/jobs/{job_id}/result").json()
    cameras, points = np.asarray(result["cameras"]), np.asarray(result["points"])
    assert points.shape == (7776, 3) and cameras.shape == (49, 9)
    cost = bal_cost(read_bal(LADYBUG), cameras, points)
    assert cost == pytest.approx(summary["final_cost"], rel=1e-9)
    assert cost <= summary["initial_cost"]
