"""Redis stopped mid-job and restarted on the same port: the API answers 503 problem+json
during the outage and recovers by itself, workers reconnect, the interrupted job is re-run
and every job ends correct; none is lost. The Redis runs with an append-only file, as a
production deployment must (without persistence a restart forgets every job)."""

from __future__ import annotations

import shutil
import time
from collections.abc import Iterator

import httpx
import pytest
import redis
from conftest import (
    DUBROVNIK,
    LADYBUG,
    RedisServer,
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

from solver import SolverOptions, read_bal, solve

pytestmark = pytest.mark.integration

# Long enough to be running when Redis stops (300 Ladybug iterations: ~1.5 s here).
OPTIONS = fixed_iterations(300)
QUEUE = "faisceau-outage"


@pytest.fixture(scope="module")
def outage_stack(tmp_path_factory) -> Iterator[tuple[RedisServer, str, Workers]]:
    if shutil.which("redis-server") is None:
        pytest.skip("redis-server is not installed")
    store = RedisServer(tmp_path_factory.mktemp("redis-aof"), appendonly=True)
    store.start()
    env = base_env(FAISCEAU_REDIS_URL=store.url, FAISCEAU_QUEUE=QUEUE)
    logdir = tmp_path_factory.mktemp("outage")
    port = free_port()
    service = start_service(env, port, logdir / "service.log")
    url = f"http://127.0.0.1:{port}"
    with httpx.Client(base_url=url, timeout=30) as api:
        pool = Workers(env, api, logdir)
        pool.ensure(2)
        try:
            yield store, url, pool
        finally:
            pool.stop()
            stop_process(service)
            store.stop()


def test_redis_restart_mid_job(outage_stack):
    store, url, pool = outage_stack
    ladybug, dubrovnik = read_bal(LADYBUG), read_bal(DUBROVNIK)
    with httpx.Client(base_url=url, timeout=30) as api:
        big = accepted_id(submit_raw(api, LADYBUG.read_bytes(), **OPTIONS))
        small = [accepted_id(submit_raw(api, DUBROVNIK.read_bytes())) for _ in range(3)]
        wait_until(lambda: api.get(f"/v1/jobs/{big}/events",
                                   params={"after": 0, "wait": 5}).json()["events"],
                   60, 0.05, "the big job to run an iteration")

        store.stop()
        for method, path in (("GET", f"/v1/jobs/{big}"), ("GET", "/v1/health"),
                             ("GET", f"/v1/jobs/{big}/events"), ("POST", "/v1/jobs")):
            started = time.monotonic()
            r = api.request(method, path, content=DUBROVNIK.read_bytes() if method == "POST"
                            else None, headers={"Content-Type": "application/octet-stream"})
            assert time.monotonic() - started < 5, f"{method} {path} hung"
            assert r.status_code == 503, (method, path, r.text)
            assert r.headers["content-type"].startswith("application/problem+json")
            assert r.json()["type"].endswith("/redis-unavailable")
        time.sleep(1.0)
        store.start()

        wait_until(lambda: api.get(f"/v1/jobs/{big}").status_code == 200, 15, 0.1,
                   "the API to answer again")
        late = accepted_id(submit_raw(api, DUBROVNIK.read_bytes()))
        job = wait_terminal(api, big, timeout=120)
        assert job["status"] == "succeeded", job.get("error")
        assert job["attempts"] == 2
        raw = redis.Redis(port=store.port).xrange(f"{QUEUE}:job:{big}:events")
        assert any(b'"restart"' in fields[b"data"] for _, fields in raw)
        # The second attempt resumes from the last checkpoint the persisted Redis kept
        # (FAISCEAU_CHECKPOINT_S=0.2), or starts over when the outage came before one.
        resumed = job["summary"].get("resumed_from_iteration", 0)
        events = api.get(f"/v1/jobs/{big}/events").json()["events"]
        assert [e["iteration"] for e in events] == list(
            range(resumed, OPTIONS["max_iterations"] + 1))
        assert job["summary"]["iterations"] == OPTIONS["max_iterations"]

        expected = solve(ladybug, SolverOptions(**OPTIONS)).final_cost
        cost = result_cost(api, big, ladybug)
        if resumed:  # it improves on the checkpoint and retraces the direct solve
            assert cost < events[0]["cost"]
        assert cost == pytest.approx(expected, rel=1e-9)
        direct_small = solve(dubrovnik).final_cost
        for job_id in [*small, late]:
            done = wait_terminal(api, job_id, timeout=60)
            assert done["status"] == "succeeded", done.get("error")
            assert result_cost(api, job_id, dubrovnik) == pytest.approx(direct_small, rel=1e-9)

        assert all(p.poll() is None for p in pool.procs), "a worker exited on the outage"
        wait_until(lambda: api.get("/v1/health").json().get("workers") == 2, 30, 0.2,
                   "both workers to be counted again")
