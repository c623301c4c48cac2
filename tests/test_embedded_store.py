"""The embedded store with real processes: `python -m service` without FAISCEAU_REDIS_URL
runs its own redis-server in FAISCEAU_DATA_DIR; jobs and results survive a restart (SIGTERM
or SIGKILL), the server never outlives the service, a job running at the stop is re-run
after the restart, one service at a time owns a data directory, and a missing redis-server
is a sentence saying what to install."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import httpx
import pytest
from conftest import (
    DUBROVNIK,
    LADYBUG,
    ROOT,
    accepted_id,
    base_env,
    fixed_iterations,
    free_port,
    start_service,
    stop_process,
    submit_multipart,
    submit_raw,
    wait_terminal,
    wait_until,
)

from worker.embedded import EmbeddedRedis, EmbeddedStoreError

pytestmark = [
    pytest.mark.integration,
    pytest.mark.skipif(shutil.which("redis-server") is None,
                       reason="redis-server is not installed"),
]


def gone(pid: int) -> bool:
    """Whether no process `pid` runs (a zombie awaiting its reaper counts as gone)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    stat = Path(f"/proc/{pid}/stat")
    return stat.exists() and stat.read_text().rsplit(")", 1)[1].split()[0] == "Z"


class Service:
    """`python -m service` on one data directory, started and stopped at will."""

    def __init__(self, data_dir: Path, logdir: Path) -> None:
        self.data_dir, self.logdir = data_dir, logdir
        self.env = base_env(FAISCEAU_DATA_DIR=str(data_dir))
        self.proc: subprocess.Popen | None = None
        self.starts = 0

    def start(self) -> httpx.Client:
        port = free_port()
        self.starts += 1
        self.proc = start_service(self.env, port, self.logdir / f"service-{self.starts}.log")
        return httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=60)

    def redis_pid(self) -> int:
        return int((self.data_dir / "redis.pid").read_text().split()[0])

    def stop(self, sig: int = signal.SIGTERM) -> int:
        """Stop the service with `sig`; the pid its redis-server had."""
        assert self.proc is not None
        pid = self.redis_pid()
        stop_process(self.proc, sig)
        return pid


@pytest.fixture
def service(tmp_path):
    svc = Service(tmp_path / "data", tmp_path)
    yield svc
    if svc.proc is not None:
        stop_process(svc.proc)


def test_jobs_survive_restarts_one_service_owns_the_directory_the_server_dies_with_it(
        service):
    with service.start() as api:
        assert api.get("/v1/info").json()["embedded"] is True
        job_id = accepted_id(submit_multipart(api, DUBROVNIK.read_bytes(),
                                              {"max_iterations": 5}))
        job = wait_terminal(api, job_id, timeout=60)
        assert job["status"] == "succeeded", job["error"]
        result = api.get(f"/v1/jobs/{job_id}/result").json()
        bal = api.get(f"/v1/jobs/{job_id}/result", params={"format": "bal"}).content
    assert (service.data_dir / "appendonlydir").is_dir()

    redis_pid = service.stop(signal.SIGTERM)
    # uvicorn shuts the app down (its lifespan stops the server), then re-raises the signal.
    assert service.proc.returncode == -signal.SIGTERM
    assert gone(redis_pid), "redis-server outlived the service"
    assert not (service.data_dir / "redis.sock").exists()

    with service.start() as api:
        again = api.get(f"/v1/jobs/{job_id}").json()
        assert again["status"] == "succeeded" and again["summary"] == job["summary"]
        assert api.get(f"/v1/jobs/{job_id}/result").json() == result
        assert api.get(f"/v1/jobs/{job_id}/result", params={"format": "bal"}).content == bal
        assert job_id in [j["id"] for j in api.get("/v1/jobs").json()["jobs"]]
        assert api.get("/v1/health").json()["workers"] == 1
        second = subprocess.run(
            [sys.executable, "-m", "service"], cwd=ROOT, capture_output=True, text=True,
            env={**service.env, "FAISCEAU_PORT": str(free_port())}, timeout=60)
        assert second.returncode == 1
        assert (f"the data directory {service.data_dir} is in use by another Faisceau "
                f"service (pid {service.proc.pid})") in second.stderr
        assert "Traceback" not in second.stderr
        health = api.get("/v1/health")
        assert health.status_code == 200 and health.json()["workers"] == 1

    # A SIGKILLed service cannot stop its server: the kernel sends it SIGTERM instead.
    redis_pid = service.stop(signal.SIGKILL)
    wait_until(lambda: gone(redis_pid), 10, 0.05, "redis-server to exit after its service")
    with service.start() as api:
        assert api.get(f"/v1/jobs/{job_id}/result").json() == result


def test_a_job_running_at_the_stop_is_rerun_after_the_restart(service):
    # Long enough to be still running when the stop comes (~1.5 s here).
    options = fixed_iterations(300)
    with service.start() as api:
        job_id = accepted_id(submit_raw(api, LADYBUG.read_bytes(), **options))

        def running_past_a_checkpoint() -> bool:
            job = api.get(f"/v1/jobs/{job_id}").json()
            return job["status"] == "running" and (job["progress"] or {}).get(
                "iteration", 0) >= 3

        wait_until(running_past_a_checkpoint, 60, 0.02, "the job to run a few iterations")
    redis_pid = service.stop(signal.SIGINT)  # Ctrl-C
    assert gone(redis_pid), "redis-server outlived the service"

    with service.start() as api:
        assert api.get(f"/v1/jobs/{job_id}").json()["attempts"] == 1
        job = wait_terminal(api, job_id, timeout=120)
    assert job["status"] == "succeeded", job["error"]
    assert job["attempts"] == 2
    assert job["summary"]["iterations"] == options["max_iterations"]
    assert job["summary"].get("resumed_from_iteration", 0) > 0


def test_missing_redis_server_is_a_clear_error(tmp_path):
    empty = tmp_path / "bin"
    empty.mkdir()
    run = subprocess.run(
        [sys.executable, "-m", "service"], cwd=ROOT, capture_output=True, text=True,
        env=base_env(PATH=str(empty), FAISCEAU_DATA_DIR=str(tmp_path / "data"),
                     FAISCEAU_PORT=str(free_port())), timeout=60)
    assert run.returncode == 1
    assert "redis-server was not found on PATH" in run.stderr
    assert "Install the redis-server package" in run.stderr
    assert "set FAISCEAU_REDIS_URL" in run.stderr and "Traceback" not in run.stderr


def test_a_server_left_running_on_the_directory_is_stopped_before_a_new_one(tmp_path):
    first = EmbeddedRedis(tmp_path).start()
    first.client().set("kept", "yes")
    with pytest.raises(EmbeddedStoreError, match="in use by another Faisceau service"):
        EmbeddedRedis(tmp_path).start()
    # As if its service had died without taking it along: the server runs on, unowned.
    orphan, first.proc = first.proc, None
    first.stop()
    second = EmbeddedRedis(tmp_path).start()
    try:
        assert orphan.wait(timeout=10) == 0
        assert second.client().get("kept") == b"yes"
    finally:
        second.stop()


def test_a_stop_stores_the_running_jobs_checkpoint_and_the_restart_resumes_from_it(tmp_path):
    """Checkpoints an hour apart: the only one is the stop's, taken at the job's next
    accepted iteration, so the restart goes on from where the stop found the job."""
    service = Service(tmp_path / "data", tmp_path)
    service.env["FAISCEAU_CHECKPOINT_S"] = "3600"
    options = fixed_iterations(300)
    try:
        with service.start() as api:
            job_id = accepted_id(submit_raw(api, LADYBUG.read_bytes(), **options))

            def iteration() -> int:
                job = api.get(f"/v1/jobs/{job_id}").json()
                running = job["status"] == "running"
                return (job["progress"] or {}).get("iteration", 0) if running else 0

            seen = wait_until(lambda: iteration() >= 5 and iteration(), 60, 0.02,
                              "the job to run a few iterations")
        service.stop(signal.SIGINT)
        log = (tmp_path / "service-1.log").read_text()
        assert f"stopping while job {job_id} runs, its checkpoint stored" in log
        with service.start() as api:
            job = wait_terminal(api, job_id, timeout=120)
    finally:
        if service.proc is not None:
            stop_process(service.proc)
    assert job["status"] == "succeeded", job["error"]
    assert job["attempts"] == 2
    assert job["summary"]["iterations"] == options["max_iterations"]
    assert job["summary"]["resumed_from_iteration"] >= seen
