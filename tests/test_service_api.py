"""Unit tests of the API in-process: the embedded app (its own redis-server in a temporary
data directory, and a worker thread) under Starlette's TestClient."""

from __future__ import annotations

import asyncio

import fakeredis
import numpy as np
import pytest
from conftest import DUBROVNIK, wait_terminal
from fastapi.testclient import TestClient

from service import create_app
from service.ingest import UploadSink, receive_multipart
from service.stream import solution_parts
from worker.settings import Settings

RAW = {"Content-Type": "application/octet-stream"}


@pytest.fixture(scope="module")
def client(tmp_path_factory):
    app = create_app(Settings(redis_url=None, heartbeat_s=0.2, max_upload_bytes=200_000,
                              data_dir=tmp_path_factory.mktemp("store")))

    async def boom() -> None:
        raise RuntimeError("unexpected")

    app.add_api_route("/boom", boom)
    with TestClient(app, raise_server_exceptions=False) as client:
        yield client


def problem(response, status: int) -> dict:
    assert response.status_code == status, response.text
    assert response.headers["content-type"] == "application/problem+json"
    body = response.json()
    assert body["status"] == status and body["type"].startswith("https://faisceau.dev/problems/")
    return body


def test_framework_errors_are_problem_json(client):
    assert "nothing at /v1/nope" in problem(client.get("/v1/nope"), 404)["detail"]
    assert "PUT is not allowed" in problem(client.put("/v1/health"), 405)["detail"]
    body = problem(client.get("/v1/jobs", params={"limit": 0}), 422)
    assert body["errors"][0]["field"] == "limit"
    body = problem(client.get("/boom"), 500)
    assert body["instance"] == "/boom" and "logged" in body["detail"]


@pytest.mark.parametrize("method,path", [
    ("get", "/v1/jobs/abc"), ("get", "/v1/jobs/abc/events"), ("get", "/v1/jobs/abc/result"),
    ("delete", "/v1/jobs/abc")])
def test_unknown_job_is_404(client, method, path):
    body = problem(getattr(client, method)(path), 404)
    assert "'abc'" in body["detail"] and body["instance"] == path


def test_unknown_job_stream_closes_with_4404(client):
    from starlette.websockets import WebSocketDisconnect

    with client.websocket_connect("/v1/jobs/abc/stream") as ws:
        assert ws.receive_json()["type"] == "error"
        with pytest.raises(WebSocketDisconnect) as closed:
            ws.receive_json()
    assert closed.value.code == 4404


def test_upload_cap_is_413(client):
    body = problem(client.post("/v1/jobs", content=b"1" * 300_000, headers=RAW), 413)
    assert "200000 bytes" in body["detail"]
    assert client.get("/v1/health").status_code == 200


def test_job_lifecycle_events_points_and_metrics(client):
    response = client.post("/v1/jobs", content=DUBROVNIK.read_bytes(), headers=RAW,
                           params={"max_iterations": 4, "function_tolerance": 0})
    assert response.status_code == 202
    job_id = response.json()["id"]
    polled = client.get(f"/v1/jobs/{job_id}/events", params={"wait": 10}).json()
    assert polled["events"] and polled["events"][0]["iteration"] == 0
    job = wait_terminal(client, job_id)
    assert job["status"] == "succeeded" and job["attempts"] == 1
    assert job["options"]["function_tolerance"] == 0
    with client.websocket_connect(f"/v1/jobs/{job_id}/stream?points_every=1") as ws:
        messages = []
        while not messages or messages[-1]["type"] != "end":
            messages.append(ws.receive_json())
    kinds = [m["type"] for m in messages]
    assert kinds[-3:] == ["summary", "solution", "end"]
    assert kinds.count("iteration") == job["summary"]["iterations"] + 1
    result = client.get(f"/v1/jobs/{job_id}/result").json()
    assert messages[-2]["points"] == result["points"]
    metrics = client.get("/metrics").text
    assert 'faisceau_jobs{status="succeeded"} 1' in metrics
    assert f"faisceau_iterations_total {job['summary']['iterations']}" in metrics
    assert "faisceau_job_duration_seconds_count 1" in metrics
    assert client.delete(f"/v1/jobs/{job_id}").status_code == 204
    problem(client.get(f"/v1/jobs/{job_id}"), 404)


def test_health_is_503_without_a_worker(tmp_path):
    app = create_app(Settings(redis_url=None, data_dir=tmp_path))
    body = problem(TestClient(app).get("/v1/health"), 503)
    app.state.backend.close()
    assert "No worker" in body["detail"] and body["workers"] == 0


def test_multipart_parser_streams_small_chunks():
    boundary = "XyZ"
    payload = bytes(range(256)) * 40
    body = (f"--{boundary}\r\nContent-Disposition: form-data; name=\"options\"\r\n\r\n"
            '{"max_iterations": 2}\r\n'
            f"--{boundary}\r\nContent-Disposition: form-data; name=\"file\"; "
            "filename=\"p.bin\"\r\nContent-Type: application/octet-stream\r\n\r\n").encode()
    body += payload + f"\r\n--{boundary}--\r\n".encode()
    redis = fakeredis.FakeAsyncRedis()
    sink = UploadSink(redis, "in", Settings(upload_chunk_bytes=1000, redis_url=None))

    async def chunks():
        for i in range(0, len(body), 7):
            yield body[i:i + 7]

    async def go():
        options = await receive_multipart(
            chunks(), f"multipart/form-data; boundary={boundary}", sink)
        return options, await redis.lrange("in", 0, -1)

    options, stored = asyncio.run(go())
    assert options == '{"max_iterations": 2}'
    assert b"".join(stored) == payload and max(len(c) for c in stored) == 1000


def test_solution_parts_split_points_and_send_cameras_once():
    cameras, points = np.zeros((2, 9)), np.arange(21.0).reshape(7, 3)
    parts = solution_parts(cameras, points, part_points=3)
    assert [(p["part"], p["parts"], p["point_offset"]) for p in parts] == [
        (0, 3, 0), (1, 3, 3), (2, 3, 6)]
    assert [len(p["points"]) for p in parts] == [3, 3, 1]
    assert [len(p["cameras"]) for p in parts] == [2, 0, 0]
    assert parts[2]["points"] == [[18.0, 19.0, 20.0]]
