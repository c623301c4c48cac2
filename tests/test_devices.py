"""Device-aware jobs: workers advertise their OpenCL devices, device jobs go to the device
queue that only OpenCL workers take, unknown devices are refused with 422, and a queued
device job fails once no live worker has its device.

Unit tests use fakeredis; the integration tests run a real redis-server, a real service
and two real workers (one made CPU-only with FAISCEAU_DISABLE_OPENCL=1) on their own queue.
"""

from __future__ import annotations

import subprocess
import sys
import time
import uuid
from collections.abc import Iterator

import fakeredis
import httpx
import pytest
import redis
from conftest import (
    DUBROVNIK,
    LADYBUG,
    ROOT,
    accepted_id,
    base_env,
    free_port,
    start_service,
    stop_process,
    submit_raw,
    wait_terminal,
    wait_until,
    ws_messages,
)

from worker import devices as dev
from worker.settings import Settings
from worker.store import JobStore

POCL = {"spec": "opencl:0:0", "platform_index": 0, "platform": "Portable Computing Language",
        "device_index": 0, "device": "pthread-AMD EPYC", "type": "cpu", "fp64": True}
GPU = {"spec": "opencl:1:0", "platform_index": 1, "platform": "NVIDIA CUDA",
       "device_index": 0, "device": "NVIDIA H100", "type": "gpu", "fp64": True}


def has_opencl() -> bool:
    try:
        from solver.backends.opencl import devices
        return bool(devices())
    except Exception:
        return False


# -- units ---------------------------------------------------------------------------------------

@pytest.mark.parametrize("spec,device,expected", [
    ("opencl", POCL, True), ("opencl:0:0", POCL, True), ("opencl:portable:epyc", POCL, True),
    ("opencl:0:1", POCL, False), ("opencl:nvidia:0", POCL, False), ("opencl:1:h100", GPU, True),
    ("cpu", POCL, False), ("opencl:9:9", GPU, False)])
def test_spec_matches_like_select_device(spec, device, expected):
    assert dev.spec_matches(spec, device) is expected


def test_capable_workers_and_the_reason_when_none():
    workers = [{"name": "a", "devices": []}, {"name": "b", "devices": [POCL]},
               {"name": "c", "devices": [POCL, GPU]}]
    assert [w["name"] for w in dev.capable_workers(workers, "opencl")] == ["b", "c"]
    assert [w["name"] for w in dev.capable_workers(workers, "opencl:nvidia:0")] == ["c"]
    assert [w["name"] for w in dev.capable_workers(workers, "cpu")] == ["a", "b", "c"]
    message = dev.unavailable_message("opencl:9:9", workers)
    assert message.startswith("no live worker has the device 'opencl:9:9'")
    assert "opencl:0:0 (pthread-AMD EPYC)" in message and "opencl:1:0 (NVIDIA H100)" in message
    assert dev.unavailable_message("opencl", [{"name": "a"}]).endswith("workers: none)")


def test_devices_summary_groups_workers_by_device():
    workers = [{"name": "a", "hostname": "h", "devices": []},
               {"name": "b", "hostname": "h", "devices": [POCL]},
               {"name": "c", "hostname": "h", "devices": [POCL]}]
    summary = dev.devices_summary(workers)
    assert summary["cpu_workers"] == 3 and summary["opencl_workers"] == 2
    (entry,) = summary["opencl"]
    assert entry["spec"] == "opencl:0:0" and entry["workers"] == ["b", "c"]


def test_job_queue_by_device_and_worker_queues():
    redis = fakeredis.FakeRedis()
    settings = Settings(queue="q")
    base = dev.Queue("q", connection=redis)
    assert dev.job_queue(base, {"options": {"device": "cpu"}}).name == "q"
    assert dev.job_queue(base, {"options": {"device": "opencl:0:0"}}).name == "q-opencl"
    assert dev.job_queue(base, None).name == "q"
    names = [q.name for q in dev.worker_queues(redis, settings, [POCL])]
    assert names == ["q-opencl", "q"]
    assert [q.name for q in dev.worker_queues(redis, settings, [])] == ["q"]


def test_disable_env_makes_a_worker_cpu_only(monkeypatch):
    dev.local_devices.cache_clear()
    monkeypatch.setenv(dev.DISABLE_ENV, "1")
    try:
        assert dev.local_devices() == ()
    finally:
        dev.local_devices.cache_clear()


def test_stranded_device_job_fails_with_the_device_in_the_message():
    redis = fakeredis.FakeRedis()
    settings = Settings(queue="q")
    store = JobStore(redis, "q")
    base = dev.Queue("q", connection=redis)
    from worker.queue import enqueue
    for job_id, device in (("gpujob", "opencl:nvidia:0"), ("cpujob", "cpu")):
        store.create_job(job_id, {"cameras": 1}, {"device": device}, 10)
        enqueue(base, store, job_id, settings)
    redis.set(store.keys.worker("w"), '{"name": "w", "devices": []}')
    redis.zadd(store.keys.workers, {"w": time.time()})
    assert dev.fail_stranded_jobs(store, base, settings) == ["gpujob"]
    record = store.get_job("gpujob")
    assert record["status"] == "failed"
    assert "no live worker has the device 'opencl:nvidia:0'" in record["error"]
    assert dev.Queue("q-opencl", connection=redis).get_job_ids() == []
    assert store.get_job("cpujob")["status"] == "queued"
    assert base.get_job_ids() == ["cpujob-1"]


# -- integration: real redis-server, service and workers ------------------------------------------

needs_opencl = pytest.mark.skipif(not has_opencl(), reason="no OpenCL device (PoCL)")


class DevicePool:
    """A service and workers on their own queue of the test Redis."""

    def __init__(self, env: dict[str, str], logdir) -> None:
        self.env, self.logdir = env, logdir
        self.procs: dict[str, subprocess.Popen] = {}

    def start_worker(self, name: str, cpu_only: bool) -> None:
        env = {**self.env, "FAISCEAU_WORKER_NAME": name}
        if cpu_only:
            env[dev.DISABLE_ENV] = "1"
        log = (self.logdir / f"{name}.log").open("wb")
        self.procs[name] = subprocess.Popen([sys.executable, "-m", "worker"], cwd=ROOT,
                                            env=env, stdout=log, stderr=subprocess.STDOUT)


@pytest.fixture(scope="module")
def device_service(redis_url, tmp_path_factory) -> Iterator[tuple[httpx.Client, str, dict]]:
    """(api client, base url, {role: worker name}) with one CPU-only and one OpenCL worker."""
    queue = f"faisceau-dev-{uuid.uuid4().hex[:6]}"
    env = base_env(FAISCEAU_REDIS_URL=redis_url, FAISCEAU_QUEUE=queue)
    logdir = tmp_path_factory.mktemp("devices")
    port = free_port()
    service = start_service(env, port, logdir / "service.log")
    pool = DevicePool(env, logdir)
    names = {"cpu": f"{queue}-cpu", "opencl": f"{queue}-opencl"}
    pool.start_worker(names["cpu"], cpu_only=True)
    pool.start_worker(names["opencl"], cpu_only=False)
    url = f"http://127.0.0.1:{port}"
    with httpx.Client(base_url=url, timeout=60) as api:
        wait_until(lambda: len(api.get("/v1/info").json()["workers"]) == 2, 60, 0.1,
                   "two workers")
        store = JobStore(redis.Redis.from_url(redis_url), queue)
        yield api, url, {**names, "procs": pool.procs, "store": store}
    for proc in pool.procs.values():
        stop_process(proc)
    stop_process(service)


@needs_opencl
def test_info_lists_each_workers_devices(device_service):
    api, _, names = device_service
    info = api.get("/v1/info").json()
    by_name = {w["name"]: w for w in info["workers"]}
    assert by_name[names["cpu"]]["devices"] == []
    opencl = by_name[names["opencl"]]["devices"]
    from solver.backends.opencl import devices
    assert opencl and opencl[0]["spec"] == devices()[0]["spec"]
    assert by_name[names["opencl"]]["queues"][0].endswith("-opencl")
    assert info["devices"]["opencl_workers"] == 1
    assert info["devices"]["opencl"][0]["workers"] == [names["opencl"]]
    assert list(info["device_queues"]) == [by_name[names["opencl"]]["queues"][0]]


@needs_opencl
def test_opencl_job_runs_on_the_opencl_worker_and_streams(device_service):
    api, url, names = device_service
    job_id = accepted_id(submit_raw(api, DUBROVNIK.read_bytes(), device="opencl",
                                    linear_solver="pcg", max_iterations=5))
    messages, _ = ws_messages(url, job_id)
    iterations = [m["iteration"] for m in messages if m.get("type") == "iteration"]
    assert iterations[:2] == [0, 1]
    assert messages[-1]["type"] != "iteration"
    job = wait_terminal(api, job_id)
    assert job["status"] == "succeeded", job
    assert job["summary"]["linear_solver"] == "pcg"
    assert names["store"].get_job(job_id)["worker"] == names["opencl"]


@needs_opencl
def test_unknown_device_is_refused_with_422(device_service):
    api, _, _ = device_service
    response = submit_raw(api, DUBROVNIK.read_bytes(), device="opencl:9:9",
                          linear_solver="pcg")
    assert response.status_code == 422
    assert response.headers["content-type"].startswith("application/problem+json")
    body = response.json()
    assert body["type"].endswith("device-unavailable") and body["device"] == "opencl:9:9"
    assert "no live worker has the device 'opencl:9:9'" in body["detail"]


@needs_opencl
def test_opencl_worker_also_runs_cpu_jobs_from_its_second_queue(device_service):
    """With the CPU worker paused (SIGSTOP), a CPU job waits on the plain queue while the
    OpenCL worker blocks on its device queue: it takes the job within
    `ClaimingQueue.poll_s` and runs it."""
    import signal

    api, _, names = device_service
    cpu = names["procs"][names["cpu"]]
    cpu.send_signal(signal.SIGSTOP)
    try:
        job_id = accepted_id(submit_raw(api, DUBROVNIK.read_bytes(), linear_solver="pcg",
                                        max_iterations=3))
        job = wait_terminal(api, job_id, timeout=60)
    finally:
        cpu.send_signal(signal.SIGCONT)
    assert job["status"] == "succeeded", job
    assert names["store"].get_job(job_id)["worker"] == names["opencl"]


@needs_opencl
def test_queued_device_job_fails_when_its_last_worker_goes(device_service):
    """Runs last in this module: it kills the OpenCL worker while it runs one device job
    and another waits in the device queue; both end failed, naming the device."""
    api, _, names = device_service
    store = names["store"]
    running = accepted_id(submit_raw(api, LADYBUG.read_bytes(), device="opencl",
                                     linear_solver="pcg", max_iterations=500,
                                     function_tolerance=0, gradient_tolerance=0,
                                     parameter_tolerance=0))
    wait_until(lambda: store.get_job(running)["status"] == "running", 60, 0.05,
               "the device job to start")
    waiting = accepted_id(submit_raw(api, DUBROVNIK.read_bytes(), device="opencl",
                                     linear_solver="pcg", max_iterations=5))
    proc = names["procs"][names["opencl"]]
    proc.kill()
    proc.wait(timeout=10)
    for job_id in (waiting, running):
        job = wait_terminal(api, job_id, timeout=30)
        assert job["status"] == "failed"
        assert "no live worker has the device 'opencl'" in job["error"]
    workers = api.get("/v1/info").json()["workers"]
    assert [w["name"] for w in workers] == [names["cpu"]]


def test_embedded_worker_advertises_its_devices(tmp_path):
    from worker.embedded import EmbeddedBackend

    backend = EmbeddedBackend(Settings(queue="emb", data_dir=tmp_path))
    described = backend.presence.describe()
    backend.close()
    assert described["devices"] == list(dev.local_devices())
    expected = (["emb-opencl"] if dev.local_devices() else []) + ["emb"]
    assert described["queues"] == expected == backend.worker.queue_names()
