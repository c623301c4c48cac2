"""API keys and job ownership through real processes: redis-server, a `python -m service`
with FAISCEAU_API_KEYS, one `python -m worker`, real HTTP and websocket clients, the
client library and CLI. Keys must never show up in the service's log or in any body."""

from __future__ import annotations

import json
import os
import secrets
import subprocess
import sys
from collections.abc import Iterator

import pytest
from conftest import (
    DUBROVNIK,
    ROOT,
    Keyed,
    accepted_id,
    keyed_service,
    wait_until,
)
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

from client import Client
from client.errors import NotFound, Unauthorized
from worker.apikeys import hash_key

pytestmark = pytest.mark.integration

ALICE = "fsk-alice-" + secrets.token_hex(12)
BOB = "fsk-bob-" + secrets.token_hex(12)
CAROL = "fsk-carol-" + secrets.token_hex(12)  # configured only as its sha256 digest
WRONG = "fsk-wrong-" + secrets.token_hex(12)
ALL_KEYS = (ALICE, BOB, CAROL, WRONG)
QUEUE = "faisceau-auth"
SMALL = {"max_iterations": 5}


@pytest.fixture(scope="module")
def keyed(redis_url, tmp_path_factory) -> Iterator[Keyed]:
    """`python -m service` with three keys (one pre-hashed), access logs on, one worker."""
    yield from keyed_service(redis_url, QUEUE, f"{ALICE}, {BOB},{hash_key(CAROL)}",
                             tmp_path_factory.mktemp("auth"))


@pytest.fixture(scope="module")
def alice_job(keyed) -> str:
    """A finished job of Alice's."""
    return keyed.finished_job(ALICE)


def endpoints(job_id: str) -> list[tuple[str, str]]:
    base = f"/v1/jobs/{job_id}"
    return [("GET", "/v1/jobs"), ("POST", "/v1/jobs"), ("GET", base), ("GET", base + "/events"),
            ("GET", base + "/result"), ("GET", base + "/scene"), ("DELETE", base),
            ("POST", base + "/cancel"), ("POST", base + "/restart"),
            ("GET", "/v1/info"), ("GET", "/metrics")]


def stream(url: str, job_id: str, headers: dict[str, str] | None = None,
           token: str | None = None) -> tuple[list[dict], int | None]:
    """All messages of one websocket session and its close code."""
    ws_url = url.replace("http://", "ws://") + f"/v1/jobs/{job_id}/stream"
    if token is not None:
        ws_url += f"?after=-1&token={token}"
    messages: list[dict] = []
    with connect(ws_url, additional_headers=headers or {}, open_timeout=10,
                 max_size=None) as ws:
        try:
            while True:
                messages.append(json.loads(ws.recv(timeout=30)))
        except ConnectionClosed:
            pass
        return messages, ws.protocol.close_code


def test_health_is_open_and_every_other_endpoint_needs_a_key(keyed, alice_job):
    with keyed.client() as anonymous:
        health = anonymous.get("/v1/health")
        assert health.status_code == 200 and health.json()["workers"] == 1
        for method, path in endpoints(alice_job):
            r = anonymous.request(method, path)
            assert r.status_code == 401, (method, path, r.text)
            assert r.headers["content-type"] == "application/problem+json"
            assert r.headers["www-authenticate"].startswith("Bearer")
            assert r.json()["type"].endswith("/missing-api-key")
            assert "Authorization: Bearer" in r.json()["detail"]
    for header in ("bearer", "x-api-key"):
        with keyed.client(WRONG, header) as wrong:
            for method, path in endpoints(alice_job):
                r = wrong.request(method, path)
                assert r.status_code == 401, (method, path, r.text)
                assert r.json()["type"].endswith("/invalid-api-key")
                assert 'error="invalid_token"' in r.headers["www-authenticate"]
                assert WRONG not in r.text


def test_bearer_x_api_key_and_prehashed_entries_are_accepted(keyed, alice_job):
    for key, header in ((ALICE, "bearer"), (ALICE, "x-api-key"), (CAROL, "bearer"),
                        (CAROL, "x-api-key")):
        with keyed.client(key, header) as api:
            r = api.get("/v1/jobs")
            assert r.status_code == 200, r.text
            mine = [j["id"] for j in r.json()["jobs"]]
            assert (alice_job in mine) == (key == ALICE)
    with keyed.client(ALICE) as alice:
        assert alice.get("/v1/info").status_code == 200
        assert "faisceau_jobs" in alice.get("/metrics").text


def test_another_key_gets_404_on_every_job_endpoint(keyed, alice_job):
    base = f"/v1/jobs/{alice_job}"
    with keyed.client(BOB, "x-api-key") as bob, keyed.client(ALICE) as alice:
        unknown = bob.get(f"/v1/jobs/{secrets.token_hex(16)}").json()
        for method, path in [("GET", base), ("GET", base + "/events"),
                             ("GET", base + "/result"), ("GET", base + "/result?format=npz"),
                             ("GET", base + "/scene"), ("DELETE", base),
                             ("POST", base + "/cancel"), ("POST", base + "/restart")]:
            r = bob.request(method, path)
            assert r.status_code == 404, (method, path, r.text)
            assert r.json()["type"] == unknown["type"] and r.json()["title"] == unknown["title"]
        listing = bob.get("/v1/jobs").json()
        assert alice_job not in [j["id"] for j in listing["jobs"]]

        job = alice.get(base).json()
        assert job["status"] == "succeeded" and "owner" not in job
        assert len(alice.get(base + "/result").json()["points"]) == 7
        assert alice.get(base + "/events").json()["events"]
        assert alice_job in [j["id"] for j in alice.get("/v1/jobs?limit=200").json()["jobs"]]


def test_websocket_needs_a_key_and_is_owned(keyed, alice_job):
    messages, code = stream(keyed.url, alice_job)
    assert code == 4401 and messages[0]["type"] == "error" and messages[0]["status"] == 401
    messages, code = stream(keyed.url, alice_job, token=WRONG)
    assert code == 4401
    for bob in ({"headers": {"Authorization": f"Bearer {BOB}"}}, {"token": BOB}):
        messages, code = stream(keyed.url, alice_job, **bob)
        assert code == 4404 and messages == [
            {"type": "error", "detail": f"There is no job {alice_job!r}."}]
    for alice in ({"headers": {"X-API-Key": ALICE}}, {"token": ALICE}):
        messages, code = stream(keyed.url, alice_job, **alice)
        assert code == 1000
        kinds = [m["type"] for m in messages]
        assert "iteration" in kinds and kinds[-3:] == ["summary", "solution", "end"]


def test_another_key_cannot_cancel_or_delete(keyed):
    with keyed.client(ALICE) as alice, keyed.client(BOB) as bob:
        job_id = accepted_id(alice.post("/v1/jobs", params=SMALL, content=DUBROVNIK.read_bytes(),
                                        headers={"Content-Type": "application/octet-stream"}))
        assert bob.delete(f"/v1/jobs/{job_id}").status_code == 404
        assert bob.post(f"/v1/jobs/{job_id}/cancel").status_code == 404
        job = wait_until(lambda: (lambda j: j if j["status"] in ("succeeded", "failed",
                                                                  "cancelled") else None)(
            alice.get(f"/v1/jobs/{job_id}").json()), 60, 0.05, "the job to finish")
        assert job["status"] == "succeeded"
        assert bob.delete(f"/v1/jobs/{job_id}").status_code == 404
        assert bob.post(f"/v1/jobs/{job_id}/restart").status_code == 404
        assert alice.delete(f"/v1/jobs/{job_id}").status_code == 204
        assert alice.get(f"/v1/jobs/{job_id}").status_code == 404


def test_client_library_sends_its_key_over_http_and_websocket(keyed):
    with Client(keyed.url, api_key=ALICE) as alice:
        job = alice.submit(DUBROVNIK, **SMALL)
        streamed = list(job.stream())
        assert streamed[-1] == {"type": "end", "status": "succeeded"}
        record = job.wait(progress=False, timeout=60)
        assert record["status"] == "succeeded"
        assert job.result().points.shape == (7, 3)
    with Client(keyed.url, api_key=BOB, max_reconnects=0) as bob:
        with pytest.raises(NotFound):
            bob.job(job.id).status()
        with pytest.raises(NotFound):
            list(bob.job(job.id).stream())
    with Client(keyed.url, api_key="", max_reconnects=0) as nobody:
        with pytest.raises(Unauthorized):
            nobody.jobs()
        with pytest.raises(Unauthorized):
            list(nobody.job(job.id).stream())


def test_cli_takes_the_key_from_the_environment(keyed):
    env = {k: v for k, v in os.environ.items() if not k.startswith("FAISCEAU_")}
    command = [sys.executable, "-m", "client", "submit", str(DUBROVNIK), "--follow",
               "--max-iterations", "3", "--url", keyed.url]
    ok = subprocess.run(command, cwd=ROOT, env={**env, "FAISCEAU_API_KEY": ALICE},
                        capture_output=True, text=True, timeout=60)
    assert ok.returncode == 0, ok.stderr
    refused = subprocess.run(command, cwd=ROOT, env={**env, "FAISCEAU_API_KEY": WRONG},
                             capture_output=True, text=True, timeout=60)
    assert refused.returncode == 2
    assert "not valid" in refused.stderr and WRONG not in refused.stderr + refused.stdout


def test_keys_never_reach_the_log(keyed, alice_job):
    with keyed.client(CAROL) as carol, keyed.client(WRONG) as wrong:
        assert carol.get(f"/v1/jobs/{alice_job}").status_code == 404
        assert wrong.get(f"/v1/jobs/{alice_job}?token={WRONG}").status_code == 401
    assert stream(keyed.url, alice_job, token=ALICE)[1] == 1000
    assert stream(keyed.url, alice_job, token=BOB)[1] == 4404
    line = f"WebSocket /v1/jobs/{alice_job}/stream?after=-1"
    log = wait_until(lambda: (lambda t: t if line in t else None)(keyed.log.read_text()),
                     10, 0.1, "the access log lines")
    assert f'"GET /v1/jobs/{alice_job} HTTP/1.1" 404' in log
    assert "token=" not in log
    for key in ALL_KEYS:
        assert key not in log
        assert hash_key(key) not in log
