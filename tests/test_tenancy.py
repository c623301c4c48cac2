"""What one API key can learn of another's jobs, through real processes: redis-server, a
`python -m service` with two keys and access logs on, one `python -m worker`, real HTTP and
websocket clients. Strings that are not job ids name no job (404, never a Redis error);
`/v1/info` shows only the caller's jobs and `/metrics` only aggregates; a key sent in the
websocket query string never reaches the log, however `token` is spelled."""

from __future__ import annotations

import json
import re
import secrets
from collections.abc import Iterator

import httpx
import pytest
from conftest import (
    DUBROVNIK,
    LADYBUG,
    Keyed,
    accepted_id,
    fixed_iterations,
    keyed_service,
    wait_until,
)
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

pytestmark = pytest.mark.integration
FILES = {"file": ("p.bz2", DUBROVNIK.read_bytes())}

ALICE = "fsk-alice-" + secrets.token_hex(12)
BOB = "fsk-bob-" + secrets.token_hex(12)
QUEUE = "faisceau-tenancy"
JOB_ID = re.compile(r"[0-9a-f]{32}")


@pytest.fixture(scope="module")
def keyed(redis_url, tmp_path_factory) -> Iterator[Keyed]:
    yield from keyed_service(redis_url, QUEUE, f"{ALICE},{BOB}",
                             tmp_path_factory.mktemp("tenancy"))


@pytest.fixture(scope="module")
def alice_job(keyed) -> str:
    """A finished job of Alice's (its input, events and result keys all exist)."""
    return keyed.finished_job(ALICE)


def ws_session(url: str, path_and_query: str, headers: dict[str, str] | None = None,
               ) -> tuple[list[dict], int | None]:
    messages: list[dict] = []
    with connect(url.replace("http://", "ws://") + path_and_query, open_timeout=10,
                 additional_headers=headers or {}, max_size=None) as ws:
        try:
            while True:
                messages.append(json.loads(ws.recv(timeout=30)))
        except ConnectionClosed:
            pass
        return messages, ws.protocol.close_code


def test_strings_that_are_not_job_ids_are_404_for_every_key(keyed, alice_job):
    suffixes = (":input", ":events", ":result", ":checkpoint", ":cancel")
    with keyed.client(ALICE) as alice, keyed.client(BOB) as bob:
        unknown = bob.get(f"/v1/jobs/{secrets.token_hex(16)}").json()
        for client in (alice, bob):
            for suffix in suffixes:
                base = f"/v1/jobs/{alice_job}{suffix}"
                for method, path in [("GET", base), ("GET", base + "/events"),
                                     ("GET", base + "/events?wait=1"), ("GET", base + "/result"),
                                     ("GET", base + "/scene"), ("DELETE", base),
                                     ("POST", base + "/cancel"), ("POST", base + "/restart")]:
                    r = client.request(method, path)
                    assert r.status_code == 404, (method, path, r.status_code, r.text)
                    assert r.headers["content-type"] == "application/problem+json"
                    assert r.json()["type"] == unknown["type"], r.text
        for path in ("/v1/jobs/" + alice_job.upper(), "/v1/jobs/" + alice_job[:-1],
                     "/v1/jobs/%2e%2e", "/v1/jobs/" + "a" * 5000):
            assert alice.get(path).status_code == 404, path
        assert alice.get(f"/v1/jobs/{alice_job}").json()["status"] == "succeeded"
        assert len(alice.get(f"/v1/jobs/{alice_job}/result").json()["points"]) == 7
    for key in (ALICE, BOB):
        messages, code = ws_session(keyed.url, f"/v1/jobs/{alice_job}:input/stream",
                                    {"X-API-Key": key})
        assert code == 4404 and messages[0]["type"] == "error"


def test_info_shows_only_the_callers_jobs_and_metrics_only_aggregates(keyed, alice_job):
    with keyed.client(ALICE) as alice, keyed.client(BOB) as bob:
        running = accepted_id(alice.post("/v1/jobs", params=fixed_iterations(100_000),
                                         content=LADYBUG.read_bytes(),
                                         headers={"Content-Type": "application/x-bzip2"}))
        try:
            def busy() -> bool:
                workers = alice.get("/v1/info").json()["workers"]
                return any(w["current_job"] == running for w in workers)

            wait_until(busy, 60, 0.1, "a worker to report Alice's running job")
            info = bob.get("/v1/info")
            assert info.status_code == 200
            assert running not in info.text and alice_job not in info.text
            assert [w["state"] for w in info.json()["workers"]] == ["busy"]
            assert all(w["current_job"] is None for w in info.json()["workers"])
            for client in (alice, bob):
                metrics = client.get("/metrics").text
                assert running not in metrics and alice_job not in metrics
                assert not JOB_ID.search(metrics), "metrics carry no job ids"
                assert 'faisceau_jobs{status="running"} 1' in metrics
        finally:
            alice.post(f"/v1/jobs/{running}/cancel")
            wait_until(lambda: alice.get(f"/v1/jobs/{running}").json()["status"] == "cancelled",
                       60, 0.1, "the running job to be cancelled")


SPELLINGS = ("%74oken", "TOKEN", "Token", "to%6Ben", "%54%4F%4B%45%4E", "%2574oken", "token%20",
             "+token", "tok%65n")


def test_keys_never_reach_the_log_however_token_is_spelled(keyed, alice_job):
    base = f"/v1/jobs/{alice_job}/stream"
    messages, code = ws_session(keyed.url, f"{base}?after=-1&%74oken={ALICE}")
    assert code == 1000 and messages[-1] == {"type": "end", "status": "succeeded"}
    for name in SPELLINGS:
        ws_session(keyed.url, f"{base}?{name}={ALICE}&after=-1")
        ws_session(keyed.url, f"{base}?after=-1&{name}={BOB}")
    ws_session(keyed.url, f"{base}?token={BOB}&token={ALICE}&%74oken={BOB}")
    with httpx.Client(base_url=keyed.url, timeout=30) as anonymous:
        for name in SPELLINGS:
            anonymous.get(f"/v1/jobs/{alice_job}?{name}={ALICE}")
    line = f"WebSocket {base}?after=-1"
    log = wait_until(lambda: (lambda t: t if t.count(line) >= 2 * len(SPELLINGS) else None)(
        keyed.log.read_text()), 10, 0.1, "the access log lines")
    assert ALICE not in log and BOB not in log
    assert ALICE[len("fsk-alice-"):] not in log and BOB[len("fsk-bob-"):] not in log
