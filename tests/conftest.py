"""Shared fixtures: a real redis-server on a free port, a real `python -m service` under
uvicorn, real `python -m worker` processes, each started here and killed at the end."""

from __future__ import annotations

import os
import shutil
import signal
import socket
import subprocess
import sys
import time
import uuid
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT / "tests" / "data"
LADYBUG = DATA / "ladybug-problem-49-7776-pre.txt.bz2"
DUBROVNIK = DATA / "fixture-gtsam-dubrovnik-3-7-pre.txt.bz2"

# Short heartbeats so a killed worker's job is recovered within seconds; a small
# validation limit so some format errors are seen only by the worker.
INTEGRATION_SETTINGS = {
    "FAISCEAU_HEARTBEAT_S": "0.4",
    "FAISCEAU_MAX_ATTEMPTS": "2",
    "FAISCEAU_MAX_UPLOAD_BYTES": str(4 * 1024 * 1024),
    "FAISCEAU_MAX_DECOMPRESSED_BYTES": str(16 * 1024 * 1024),
    "FAISCEAU_VALIDATE_MAX_BYTES": str(256 * 1024),
    "FAISCEAU_UPLOAD_CHUNK_BYTES": str(64 * 1024),
    "FAISCEAU_LOG_LEVEL": "warning",
    "FAISCEAU_CHECKPOINT_S": "0.2",
}


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_until(predicate, timeout: float, interval: float = 0.05, what: str = "condition"):
    """Poll `predicate` until it returns a truthy value; fail the test after `timeout`."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(interval)
    raise AssertionError(f"timed out after {timeout} s waiting for {what}")


def stop_process(proc: subprocess.Popen, sig: int = signal.SIGTERM) -> None:
    if proc.poll() is None:
        proc.send_signal(sig)
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=10)


def base_env(**extra: str) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("FAISCEAU_")}
    env.update(INTEGRATION_SETTINGS)
    env.update(extra)
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    return env


def start_service(env: dict[str, str], port: int, log: Path,
                  ready_path: str = "/v1/info") -> subprocess.Popen:
    """`python -m service` on `port`; returns once `ready_path` answers 200 (a service
    with API keys: pass an open path such as /openapi.json). Without a Redis URL or a data
    directory in `env`, its embedded store lives beside `log` (never in the user's)."""
    if "FAISCEAU_REDIS_URL" not in env and "FAISCEAU_DATA_DIR" not in env:
        env = {**env, "FAISCEAU_DATA_DIR": str(log.parent / f"{log.stem}-data")}
    proc = subprocess.Popen([sys.executable, "-m", "service"], cwd=ROOT,
                            env={**env, "FAISCEAU_PORT": str(port)},
                            stdout=log.open("wb"), stderr=subprocess.STDOUT)
    url = f"http://127.0.0.1:{port}"

    def up() -> bool:
        if proc.poll() is not None:
            raise AssertionError(f"service exited: {log.read_text()[-2000:]}")
        try:
            return httpx.get(url + ready_path, timeout=1).status_code == 200
        except httpx.HTTPError:
            return False

    wait_until(up, 60, 0.1, "the service to start")
    return proc


class RedisServer:
    """A private redis-server on a free port, stoppable and restartable on that port.

    `appendonly` keeps an append-only file in `workdir`, as a durable deployment would.
    """

    def __init__(self, workdir: Path, appendonly: bool = False) -> None:
        self.workdir, self.port, self.appendonly = workdir, free_port(), appendonly
        self.proc: subprocess.Popen | None = None

    @property
    def url(self) -> str:
        return f"redis://127.0.0.1:{self.port}/0"

    def start(self) -> None:
        import redis

        binary = shutil.which("redis-server")
        if binary is None:
            pytest.skip("redis-server is not installed")
        durability = (["--appendonly", "yes", "--appendfsync", "always"] if self.appendonly
                      else ["--appendonly", "no"])
        self.proc = subprocess.Popen(
            [binary, "--port", str(self.port), "--bind", "127.0.0.1", "--save", "",
             *durability, "--dir", str(self.workdir)],
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        client = redis.Redis(port=self.port)

        def pong() -> bool:
            try:
                return bool(client.ping())
            except redis.ConnectionError:
                return False

        wait_until(pong, 20, 0.05, "redis-server")

    def stop(self) -> None:
        if self.proc is not None:
            stop_process(self.proc, signal.SIGTERM)


@pytest.fixture(scope="session")
def redis_url(tmp_path_factory) -> Iterator[str]:
    """A private redis-server (no persistence) on a free port."""
    server = RedisServer(tmp_path_factory.mktemp("redis"))
    server.start()
    yield server.url
    server.stop()


class Workers:
    """The `python -m worker` processes of the integration service.

    Names carry a per-pool tag: RQ refuses a second live worker of the same name on one
    Redis, so two pools on one server must not both start `test-worker-0`.
    """

    def __init__(self, env: dict[str, str], api: httpx.Client, logdir: Path) -> None:
        self.env, self.api, self.logdir = env, api, logdir
        self.procs: list[subprocess.Popen] = []
        self.tag = uuid.uuid4().hex[:6]

    def alive(self) -> list[subprocess.Popen]:
        return [p for p in self.procs if p.poll() is None]

    def ensure(self, n: int) -> None:
        """Start workers until `n` run, and wait until the service counts them."""
        while len(self.alive()) < n:
            name = f"test-worker-{self.tag}-{len(self.procs)}"
            log = (self.logdir / f"{name}.log").open("wb")
            self.procs.append(subprocess.Popen(
                [sys.executable, "-m", "worker"], cwd=ROOT,
                env={**self.env, "FAISCEAU_WORKER_NAME": name},
                stdout=log, stderr=subprocess.STDOUT))

        def counted() -> bool:
            r = self.api.get("/v1/health")
            return r.status_code == 200 and r.json()["workers"] == n

        wait_until(counted, 60, 0.1, f"{n} workers to register")

    def by_name(self, name: str) -> subprocess.Popen:
        index = int(name.rsplit("-", 1)[1])
        return self.procs[index]

    def stop(self) -> None:
        for proc in self.procs:
            stop_process(proc)


class Keyed:
    """A service run with API keys: its URL, its log file and clients for each key."""

    def __init__(self, url: str, log: Path) -> None:
        self.url, self.log = url, log

    def client(self, key: str | None = None, header: str = "bearer") -> httpx.Client:
        headers = {}
        if key is not None:
            headers = ({"Authorization": f"Bearer {key}"} if header == "bearer"
                       else {"X-API-Key": key})
        return httpx.Client(base_url=self.url, headers=headers, timeout=30)

    def finished_job(self, key: str) -> str:
        """The id of a job of `key`'s (Dubrovnik, 5 iterations) once it has succeeded."""
        import json

        with self.client(key) as client:
            job_id = accepted_id(client.post(
                "/v1/jobs", files={"file": ("p.bz2", DUBROVNIK.read_bytes())},
                data={"options": json.dumps({"max_iterations": 5})}))
            wait_until(lambda: client.get(f"/v1/jobs/{job_id}").json()["status"]
                       == "succeeded", 60, 0.05, "the job to succeed")
        return job_id


def keyed_service(redis_url: str, queue: str, keys: str, logdir: Path) -> Iterator[Keyed]:
    """`python -m service` with FAISCEAU_API_KEYS=`keys`, access logs on, one worker; for
    a module fixture to yield from."""
    env = base_env(FAISCEAU_REDIS_URL=redis_url, FAISCEAU_QUEUE=queue)
    port = free_port()
    proc = start_service({**env, "FAISCEAU_API_KEYS": keys, "FAISCEAU_LOG_LEVEL": "info"},
                         port, logdir / "service.log", "/openapi.json")
    url = f"http://127.0.0.1:{port}"
    with httpx.Client(base_url=url, timeout=30) as open_api:
        pool = Workers(env, open_api, logdir)
        try:
            pool.ensure(1)
            yield Keyed(url, logdir / "service.log")
        finally:
            pool.stop()
            stop_process(proc)


@pytest.fixture(scope="session")
def integration_env(redis_url: str) -> dict[str, str]:
    return base_env(FAISCEAU_REDIS_URL=redis_url, FAISCEAU_QUEUE="faisceau-test")


@pytest.fixture(scope="session")
def service_url(integration_env, tmp_path_factory) -> Iterator[str]:
    """A real `python -m service` on the test Redis."""
    port = free_port()
    logdir = tmp_path_factory.mktemp("service")
    proc = start_service(integration_env, port, logdir / "service.log")
    yield f"http://127.0.0.1:{port}"
    stop_process(proc)


@pytest.fixture(scope="session")
def api(service_url) -> Iterator[httpx.Client]:
    with httpx.Client(base_url=service_url, timeout=60) as client:
        yield client


@pytest.fixture(scope="session")
def worker_pool(integration_env, api, tmp_path_factory) -> Iterator[Workers]:
    pool = Workers(integration_env, api, tmp_path_factory.mktemp("workers"))
    pool.ensure(2)
    yield pool
    pool.stop()


@pytest.fixture
def workers(worker_pool: Workers) -> Workers:
    """Two live workers (restarted if a test killed one)."""
    worker_pool.ensure(2)
    return worker_pool


# -- helpers for the integration tests ------------------------------------------------------

TERMINAL = ("succeeded", "failed", "cancelled")


@pytest.fixture
def fake_stack():
    """(JobStore, RQ queue, Settings) on a fresh fakeredis: job-function unit tests."""
    import fakeredis

    from worker.queue import rq_queue
    from worker.settings import Settings
    from worker.store import JobStore

    redis = fakeredis.FakeRedis()
    settings = Settings(heartbeat_s=0.2, redis_url=None)
    return JobStore(redis, settings.queue), rq_queue(redis, settings), settings


def submit_fake(stack, data: bytes, **options) -> str:
    """Store `data` as a new job of `stack` (see fake_stack) and enqueue it; its id."""
    from worker.queue import enqueue

    store, queue, settings = stack
    job_id = store.new_id()
    store.append_input(job_id, data)
    store.create_job(job_id, {}, options, len(data))
    enqueue(queue, store, job_id, settings)
    return job_id


def fixed_iterations(n: int) -> dict:
    """Options that make a solve run exactly `n` iterations (every tolerance off)."""
    return {"max_iterations": n, "function_tolerance": 0, "gradient_tolerance": 0,
            "parameter_tolerance": 0}


def bal_cost(problem, cameras, points) -> float:
    """The BAL cost 0.5 sum |r|^2 of `problem`'s observations at the given parameters."""
    import numpy as np

    from solver.camera import residuals

    r = residuals(np.asarray(cameras), np.asarray(points), problem.camera_index,
                  problem.point_index, problem.observations)
    return 0.5 * float(np.sum(r ** 2))


def result_cost(api: httpx.Client, job_id: str, problem) -> float:
    """The BAL cost of a finished job's JSON result on `problem`."""
    body = api.get(f"/v1/jobs/{job_id}/result").json()
    return bal_cost(problem, body["cameras"], body["points"])


def submit_raw(api: httpx.Client, data: bytes, **options) -> httpx.Response:
    return api.post("/v1/jobs", content=data, params=options,
                    headers={"Content-Type": "application/octet-stream"})


def submit_multipart(api: httpx.Client, data: bytes, options: dict | None = None,
                     filename: str = "problem.txt.bz2") -> httpx.Response:
    import json

    fields = {"options": json.dumps(options)} if options is not None else None
    return api.post("/v1/jobs", files={"file": (filename, data)}, data=fields)


def accepted_id(response: httpx.Response) -> str:
    assert response.status_code == 202, response.text
    return response.json()["id"]


def wait_terminal(api: httpx.Client, job_id: str, timeout: float = 120) -> dict:
    def done():
        job = api.get(f"/v1/jobs/{job_id}").json()
        return job if job["status"] in TERMINAL else None

    return wait_until(done, timeout, 0.1, f"job {job_id} to finish")


def ws_url(base_url: str, job_id: str, **params) -> str:
    query = "&".join(f"{k}={v}" for k, v in params.items())
    return base_url.replace("http://", "ws://") + f"/v1/jobs/{job_id}/stream" + (
        f"?{query}" if query else "")


def _refuse_constant(name: str):
    raise AssertionError(f"{name} in a websocket message")


def ws_messages(base_url: str, job_id: str, stop_after_iteration: int | None = None,
                *, strict: bool = False, **params) -> tuple[list[dict], int | None]:
    """Messages of one websocket session (until it closes, or until the iteration
    `stop_after_iteration` arrived), and the close code; `strict`: fail on NaN or
    Infinity in a message, as a browser's JSON.parse does."""
    import json

    from websockets.exceptions import ConnectionClosed
    from websockets.sync.client import connect

    messages: list[dict] = []
    with connect(ws_url(base_url, job_id, **params), open_timeout=10,
                 max_size=None) as ws:
        try:
            while True:
                message = json.loads(ws.recv(timeout=60),
                                     parse_constant=_refuse_constant if strict else None)
                messages.append(message)
                if (stop_after_iteration is not None and message.get("type") == "iteration"
                        and message["iteration"] >= stop_after_iteration):
                    return messages, None
        except ConnectionClosed:
            pass
        return messages, ws.protocol.close_code
