"""A worker SIGKILLed mid-job: the job is re-run by the other worker within a bounded
time, never left `running`, a live stream says the attempt restarted, the new attempt
resumes from the dead one's last checkpoint, and the result is the direct solve's (running
out of attempts is covered by the watchdog's unit tests)."""

from __future__ import annotations

import json
import signal
import threading
import time

import pytest
import redis
from conftest import (
    LADYBUG,
    accepted_id,
    fixed_iterations,
    result_cost,
    submit_raw,
    wait_terminal,
    wait_until,
    ws_messages,
    ws_url,
)

from solver import SolverOptions, read_bal, solve
from worker.store import JobStore

pytestmark = pytest.mark.integration

# Long enough that a kill just after the first checkpoint (0.2 s) finds it running:
# 300 Ladybug iterations take ~1.5 s here.
OPTIONS = fixed_iterations(300)


def follow(base_url: str, job_id: str, into: list[dict]) -> None:
    """Append each message of one websocket session to `into` as it arrives."""
    from websockets.exceptions import ConnectionClosed
    from websockets.sync.client import connect

    with connect(ws_url(base_url, job_id), open_timeout=10, max_size=None) as ws:
        try:
            while True:
                into.append(json.loads(ws.recv(timeout=60)))
        except ConnectionClosed:
            return


def test_sigkilled_worker_job_is_rerun(api, workers, service_url, redis_url):
    job_id = accepted_id(submit_raw(api, LADYBUG.read_bytes(), **OPTIONS))
    store = JobStore(redis.Redis.from_url(redis_url), "faisceau-test")
    wait_until(lambda: store.load_checkpoint(job_id), 60, 0.02,
               "the job to store a checkpoint (FAISCEAU_CHECKPOINT_S=0.2)")

    def runner() -> str | None:
        for worker in api.get("/v1/info").json()["workers"]:
            if worker["current_job"] == job_id:
                return worker["name"]
        return None

    name = wait_until(runner, 10, 0.05, "the worker running the job")
    live: list[dict] = []
    watcher = threading.Thread(target=follow, args=(service_url, job_id, live))
    watcher.start()
    wait_until(lambda: live, 10, 0.05, "the live stream to replay")
    workers.by_name(name).send_signal(signal.SIGKILL)
    killed_at = time.monotonic()
    checkpoint = store.load_checkpoint(job_id)  # the dead attempt's last one
    assert api.get(f"/v1/jobs/{job_id}").json()["status"] == "running"
    assert 0 < checkpoint.iteration < OPTIONS["max_iterations"]

    job = wait_terminal(api, job_id, timeout=90)
    assert time.monotonic() - killed_at < 90
    # max_attempts is 2 and the other worker is alive, so the job is re-run there
    assert job["status"] == "succeeded", job["error"]
    assert job["attempts"] == 2
    summary = job["summary"]
    assert summary["resumed_from_iteration"] == checkpoint.iteration
    assert summary["initial_cost"] == pytest.approx(checkpoint.initial_cost, rel=1e-12)
    assert summary["iterations"] == OPTIONS["max_iterations"]
    messages, code = ws_messages(service_url, job_id)
    iterations = [m["iteration"] for m in messages if m["type"] == "iteration"]
    # The resumed attempt's reports go on from the checkpoint.
    assert iterations == list(range(checkpoint.iteration, OPTIONS["max_iterations"] + 1))
    assert code == 1000
    assert not store.redis.exists(store.keys.checkpoint(job_id))  # gone with the job

    watcher.join(timeout=60)
    kinds = [m["type"] for m in live]
    assert kinds.count("restart") == 1, kinds
    after_restart = live[kinds.index("restart") + 1:]
    assert live[kinds.index("restart")]["attempt"] == 2
    assert [m["iteration"] for m in after_restart if m["type"] == "iteration"] == iterations
    problem = read_bal(LADYBUG)
    direct = solve(problem, SolverOptions(**OPTIONS))
    assert summary["initial_cost"] == pytest.approx(direct.initial_cost, rel=1e-12)
    # The resumed LM keeps the checkpoint's trust-region radius and the Jacobi scaling of
    # the problem's start (solve's resume_from), so it retraces the uninterrupted solve.
    cost = result_cost(api, job_id, problem)
    first = next(m for m in messages if m["type"] == "iteration")
    assert cost < first["cost"]
    assert cost == pytest.approx(direct.final_cost, rel=1e-9)
