"""Fencing: an attempt writes to its job only while it owns it (the record `running` at its
attempt number). A worker that was only stopped (SIGSTOP) while the watchdog re-queued its
job must not, once continued, go on publishing iterations, progress, checkpoints or its
heartbeat: it stops at its next write, writing nothing, and the job finishes once, with
an event stream that stays strictly increasing after the restart.

Unit tests on fakeredis; the end-to-end test SIGSTOPs and SIGCONTs a real
`python -m worker` on the session's redis-server beside a real `python -m service`.
"""

from __future__ import annotations

import signal
import subprocess
import sys
import uuid

import httpx
import pytest
import redis
from conftest import (
    DUBROVNIK,
    LADYBUG,
    ROOT,
    accepted_id,
    base_env,
    fixed_iterations,
    free_port,
    result_cost,
    start_service,
    stop_process,
    submit_fake,
    submit_raw,
    wait_terminal,
    wait_until,
)

from worker.jobs import JobRun
from worker.store import StaleAttempt
from worker.watchdog import reap_lost_jobs


def test_only_the_owning_attempt_writes(fake_stack):
    store, queue, settings = fake_stack
    job_id = submit_fake(fake_stack, b"1 1 1\n")
    event = {"type": "iteration", "iteration": 0, "cost": 1.0}

    def publish(pipe):
        store.append_event(job_id, event, 100, pipe=pipe)

    with pytest.raises(StaleAttempt, match="now queued at attempt 0"):
        store.owned_write(job_id, 1, publish)  # not claimed yet
    assert store.claim(job_id, "w1", 5) == 1
    store.owned_write(job_id, 1, publish)
    assert store.get_job(job_id)["progress"] == event
    store.redis.delete(store.keys.heartbeat(job_id))
    assert reap_lost_jobs(store, queue, settings) == [(job_id, "queued")]
    for write in (publish, lambda pipe: store.beat(job_id, "w1", 5, pipe)):
        with pytest.raises(StaleAttempt, match="attempt 1 no longer owns the job"):
            store.owned_write(job_id, 1, write)
    assert store.get_job(job_id)["progress"] is None
    assert not store.heartbeat_alive(job_id)
    assert [e["type"] for e in store.raw_events(job_id)] == ["iteration", "restart"]
    assert store.claim(job_id, "w2", 5) == 2
    with pytest.raises(StaleAttempt, match="now running at attempt 2"):
        store.owned_write(job_id, 1, publish)
    store.owned_write(job_id, 2, publish)
    assert not store.finish(job_id, "succeeded", attempt=1)
    assert store.finish(job_id, "succeeded", attempt=2)
    with pytest.raises(StaleAttempt, match="now succeeded"):
        store.owned_write(job_id, 2, publish)


def test_a_run_that_lost_its_job_stops_at_its_next_write(fake_stack):
    """The job is re-queued (as by the watchdog) while attempt 1 solves: the attempt stops
    at its next iteration report, writes no event, progress, checkpoint, heartbeat,
    result or statistics, and its job stays queued for the next attempt."""
    store, queue, settings = fake_stack
    settings = settings.model_copy(update={"checkpoint_s": 1e-9})
    job_id = submit_fake(fake_stack, DUBROVNIK.read_bytes(), **fixed_iterations(10))
    run = JobRun(store, settings, job_id, "stopped-worker")
    owned_write = store.owned_write
    requeued: list[bool] = []

    def requeue_after_iteration_3(jid, attempt, commands):
        """The write, then (once its progress says iteration 3) the watchdog's re-queue;
        the heartbeat thread writes through here too."""
        replies = owned_write(jid, attempt, commands)
        if not requeued and (store.get_job(jid)["progress"] or {}).get("iteration") == 3:
            requeued.append(True)
            store.redis.delete(store.keys.heartbeat(job_id))
            assert reap_lost_jobs(store, queue, settings) == [(job_id, "queued")]
        return replies

    store.owned_write = requeue_after_iteration_3
    assert run.run() == "superseded"
    events = store.raw_events(job_id)
    assert [e.get("iteration", e["type"]) for e in events] == [0, 1, 2, 3, "restart"]
    record = store.get_job(job_id)
    assert record["status"] == "queued" and record["attempts"] == 1
    assert record["progress"] is None and record.get("summary") is None
    assert store.load_checkpoint(job_id).iteration <= 3
    assert not store.heartbeat_alive(job_id)
    assert store.load_result(job_id) is None
    assert store.stats() == {}
    assert requeued == [True]


# -- end to end: SIGSTOP a real worker past its heartbeat, SIGCONT it after the re-queue -----

# Long enough to be running past its first checkpoint (0.2 s) when the worker stops.
OPTIONS = fixed_iterations(300)


def stream(store, job_id: str) -> list[tuple[bytes, dict]]:
    """The job's event stream with entry ids."""
    import json

    return [(entry_id, json.loads(fields[b"data"]))
            for entry_id, fields in store.redis.xrange(store.keys.events(job_id))]


@pytest.mark.integration
def test_a_stopped_worker_continued_after_the_requeue_writes_nothing(redis_url, tmp_path):
    from solver import SolverOptions, read_bal, solve
    from worker.store import JobStore

    queue = f"faisceau-fence-{uuid.uuid4().hex[:6]}"
    env = base_env(FAISCEAU_REDIS_URL=redis_url, FAISCEAU_QUEUE=queue)
    store = JobStore(redis.Redis.from_url(redis_url), queue)
    port = free_port()
    service = start_service(env, port, tmp_path / "service.log")  # its watchdog re-queues
    log = tmp_path / "worker.log"
    worker = subprocess.Popen([sys.executable, "-m", "worker"], cwd=ROOT,
                              env={**env, "FAISCEAU_WORKER_NAME": f"{queue}-w"},
                              stdout=log.open("wb"), stderr=subprocess.STDOUT)
    try:
        with httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=60) as api:
            job_id = accepted_id(submit_raw(api, LADYBUG.read_bytes(), **OPTIONS))
            wait_until(lambda: store.load_checkpoint(job_id), 120, 0.02, "a checkpoint")
            worker.send_signal(signal.SIGSTOP)
            # The only worker is stopped: the service's watchdog re-queues the job once
            # its heartbeat expired (three beats of 0.4 s), and nobody can claim it.
            wait_until(lambda: store.get_job(job_id)["status"] == "queued", 30, 0.05,
                       "the watchdog to re-queue the job")
            before = stream(store, job_id)
            assert before[-1][1]["type"] == "restart"
            checkpoint = store.load_checkpoint(job_id)
            assert 0 < checkpoint.iteration < OPTIONS["max_iterations"]
            stopped_at = max(e["iteration"] for _, e in before if e["type"] == "iteration")

            worker.send_signal(signal.SIGCONT)
            # The stale attempt stops at its next write; the same worker then takes the
            # re-queued run as attempt 2 and resumes from the checkpoint above.
            job = wait_terminal(api, job_id, timeout=120)
            assert "attempt 1 no longer owns the job" in log.read_text()
            polled = api.get(f"/v1/jobs/{job_id}/events").json()
            problem = read_bal(LADYBUG)
            cost = result_cost(api, job_id, problem)
    finally:
        if worker.poll() is None:
            worker.send_signal(signal.SIGCONT)
        stop_process(worker)
        stop_process(service)

    assert job["status"] == "succeeded", job
    assert job["attempts"] == 2
    summary = job["summary"]
    assert summary["resumed_from_iteration"] == checkpoint.iteration  # no later checkpoint
    assert summary["iterations"] == OPTIONS["max_iterations"]
    after = stream(store, job_id)
    assert after[:len(before)] == before
    later = [e for _, e in after[len(before):]]
    # Nothing of attempt 1 after the restart: attempt 2's reports go on from the
    # checkpoint, strictly increasing, then one `finished` marker.
    iterations = [e["iteration"] for e in later if e["type"] == "iteration"]
    assert iterations == list(range(checkpoint.iteration, OPTIONS["max_iterations"] + 1))
    assert [e["type"] for e in later] == ["iteration"] * len(iterations) + ["finished"]
    assert stopped_at >= checkpoint.iteration
    assert [e["iteration"] for e in polled["events"]] == iterations
    direct = solve(problem, SolverOptions(**OPTIONS)).final_cost
    assert cost == pytest.approx(direct, rel=1e-9)
