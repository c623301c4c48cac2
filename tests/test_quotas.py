"""Quotas and limits through real processes: redis-server and `python -m service` with
keys and small limits, and no worker, so submitted jobs stay queued. Each test uses its
own key, since quotas are per key. The retention test runs the real job function on the
real Redis and watches the finished job's keys expire."""

from __future__ import annotations

import bz2
import json
import secrets
import time
from collections.abc import Iterator

import httpx
import pytest
from conftest import DUBROVNIK, accepted_id, base_env, free_port, start_service, stop_process
from redis import Redis

from worker.apikeys import hash_key, owner_id
from worker.jobs import JobRun
from worker.keys import Keys
from worker.settings import Settings
from worker.store import JobStore

pytestmark = pytest.mark.integration

QUEUE = "faisceau-quota"
KEYS = {name: f"fsk-{name}-" + secrets.token_hex(8)
        for name in ("active", "rate", "other", "counts", "bytes", "wall", "ttl")}
LIMITS = {"FAISCEAU_MAX_ACTIVE_JOBS_PER_KEY": "2", "FAISCEAU_MAX_SUBMISSIONS_PER_MINUTE": "3",
          "FAISCEAU_MAX_CAMERAS": "10", "FAISCEAU_MAX_POINTS": "100",
          "FAISCEAU_MAX_OBSERVATIONS": "1000", "FAISCEAU_MAX_UPLOAD_BYTES": str(32 * 1024),
          "FAISCEAU_MAX_DECOMPRESSED_BYTES": str(512 * 1024), "FAISCEAU_JOB_TIMEOUT_S": "600",
          "FAISCEAU_RESULT_TTL_S": "2", "FAISCEAU_API_KEYS": ",".join(KEYS.values())}


@pytest.fixture(scope="module")
def quota_env(redis_url) -> dict[str, str]:
    return base_env(FAISCEAU_REDIS_URL=redis_url, FAISCEAU_QUEUE=QUEUE, **LIMITS)


def start(env: dict[str, str], log) -> tuple[str, object]:
    port = free_port()
    return f"http://127.0.0.1:{port}", start_service(env, port, log, "/openapi.json")


@pytest.fixture(scope="module")
def service(quota_env, tmp_path_factory) -> Iterator[str]:
    url, proc = start(quota_env, tmp_path_factory.mktemp("quota") / "service.log")
    yield url
    stop_process(proc)


def api(url: str, name: str) -> httpx.Client:
    return httpx.Client(base_url=url, headers={"X-API-Key": KEYS[name]}, timeout=30)


def submit(client: httpx.Client, data: bytes | None = None, **options) -> httpx.Response:
    files = {"file": ("p.txt.bz2", DUBROVNIK.read_bytes() if data is None else data)}
    return client.post("/v1/jobs", files=files, data={"options": json.dumps(options)})


def problem(response: httpx.Response, status: int, slug: str) -> dict:
    assert response.status_code == status, response.text
    assert response.headers["content-type"] == "application/problem+json"
    body = response.json()
    assert body["type"].endswith("/" + slug), body
    return body


def test_active_job_quota(service):
    with api(service, "active") as client:
        first, second = accepted_id(submit(client)), accepted_id(submit(client))
        refused = submit(client)
        body = problem(refused, 429, "too-many-active-jobs")
        assert int(refused.headers["retry-after"]) >= 1
        assert body["limit"] == 2 and body["limit_name"] == "max_active_jobs_per_key"
        assert "already has 2 queued or running jobs" in body["detail"]
        assert client.post(f"/v1/jobs/{first}/cancel").json()["status"] == "cancelled"
        third = accepted_id(submit(client))
        problem(submit(client), 429, "too-many-active-jobs")
        for job_id in (second, third):
            assert client.post(f"/v1/jobs/{job_id}/cancel").status_code == 202


def test_submission_rate_is_shared_by_api_processes(service, quota_env, tmp_path):
    with api(service, "rate") as client:
        for _ in range(3):
            job_id = accepted_id(submit(client))
            assert client.post(f"/v1/jobs/{job_id}/cancel").json()["status"] == "cancelled"
        refused = submit(client)
        body = problem(refused, 429, "rate-limited")
        retry = int(refused.headers["retry-after"])
        assert 1 <= retry <= 60 and body["retry_after_s"] == retry
        assert "may submit 3 jobs per minute" in body["detail"]
    second_url, second = start(quota_env, tmp_path / "second.log")
    try:
        with api(second_url, "rate") as elsewhere:
            problem(submit(elsewhere), 429, "rate-limited")
    finally:
        stop_process(second)
    with api(service, "other") as other:
        job_id = accepted_id(submit(other))
        assert other.post(f"/v1/jobs/{job_id}/cancel").status_code == 202


def test_camera_point_and_observation_limits_from_the_header(service):
    with api(service, "counts") as client:
        for header, name, value, limit in ((b"11 5 5\n", "cameras", 11, 10),
                                           (b"2 101 5\n", "points", 101, 100),
                                           (b"2 5 1001\n", "observations", 1001, 1000)):
            body = problem(submit(client, header), 413, "problem-too-large")
            assert body["limit_name"] == f"max_{name}"
            assert (body["value"], body["limit"]) == (value, limit)
            assert f"has {value} {name}, more than this service's limit of {limit}" in body[
                "detail"]
        assert client.get("/v1/jobs").json()["total"] == 0


def test_upload_and_decompressed_size_limits(service):
    with api(service, "bytes") as client:
        body = problem(submit(client, secrets.token_bytes(40 * 1024)), 413, "upload-too-large")
        assert body["limit"] == 32 * 1024
        assert body["detail"] == "The upload is larger than the limit of 32768 bytes."
        bomb = bz2.compress(b"1 1 1\n" + b" " * (1024 * 1024))
        body = problem(submit(client, bomb), 413, "decompressed-too-large")
        assert body["limit"] == 512 * 1024 and "524288 bytes" in body["detail"]


def test_max_wall_time_is_capped_by_the_job_time_limit(service):
    with api(service, "wall") as client:
        for options, notices, stored in (
                ({"max_wall_time_s": 1e6}, ["max_wall_time_s was lowered from 1e+06 to 600 s, "
                                            "this service's time limit per job "
                                            "(job_timeout_s)."], 600),
                ({}, None, 600), ({"max_wall_time_s": 30}, None, 30)):
            response = submit(client, **options)
            job_id = accepted_id(response)
            assert response.json().get("notices") == notices
            assert client.get(f"/v1/jobs/{job_id}").json()["options"]["max_wall_time_s"] == stored
            assert client.post(f"/v1/jobs/{job_id}/cancel").status_code == 202


def test_finished_job_keys_expire_after_result_ttl(service, redis_url):
    keys = Keys(QUEUE)
    with api(service, "ttl") as client:
        job_id = accepted_id(submit(client, max_iterations=3))
        redis = Redis.from_url(redis_url)
        settings = Settings(redis_url=redis_url, queue=QUEUE, result_ttl_s=2, heartbeat_s=0.2)
        assert JobRun(JobStore(redis, QUEUE), settings, job_id, "ttl-test").run() == "succeeded"
        for key in (keys.job(job_id), keys.input(job_id), keys.events(job_id),
                    keys.result(job_id)):
            assert 0 < redis.pttl(key) <= 2000, key
        assert not [k for k in keys.per_job(job_id) if redis.exists(k) and redis.ttl(k) < 0]
        owner = owner_id(hash_key(KEYS["ttl"]))
        assert redis.zscore(keys.owner_jobs(owner), job_id) is not None
        assert redis.zscore(keys.owner_active(owner), job_id) is None
        record = client.get(f"/v1/jobs/{job_id}")
        assert record.status_code == 200 and record.json()["status"] == "succeeded"
        assert client.get(f"/v1/jobs/{job_id}/result").status_code == 200
        time.sleep(2.2)
        assert not any(redis.exists(k) for k in keys.per_job(job_id))
        problem(client.get(f"/v1/jobs/{job_id}"), 404, "job-not-found")
        assert client.get("/v1/jobs").json() == {"jobs": [], "total": 0, "limit": 20,
                                                 "offset": 0}
        assert redis.zscore(keys.owner_jobs(owner), job_id) is None
        redis.close()
