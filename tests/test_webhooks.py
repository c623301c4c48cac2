"""Webhooks through real processes: redis-server, `python -m service` allowing 127.0.0.1
with a signing key, one `python -m worker`, and a receiver on 127.0.0.1 (an http.server
thread here) that checks nothing itself: the tests verify what it got."""

from __future__ import annotations

import hashlib
import hmac
import json
import threading
import time
from collections.abc import Iterator
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import httpx
import pytest
from conftest import (
    DUBROVNIK,
    LADYBUG,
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

from solver import read_bal

pytestmark = pytest.mark.integration

SECRET = "webhook-test-secret"


class Receiver:
    """An HTTP server on 127.0.0.1 recording every POST (path, headers, body); a path
    `/flaky/N/...` answers 503 to its first N requests, then 200."""

    def __init__(self) -> None:
        self.requests: list[dict] = []
        self.lock = threading.Lock()
        receiver = self

        class Handler(BaseHTTPRequestHandler):
            def do_POST(self) -> None:  # noqa: N802 (http.server's name)
                body = self.rfile.read(int(self.headers.get("Content-Length", 0)))
                with receiver.lock:
                    receiver.requests.append({"path": self.path, "headers": dict(self.headers),
                                              "body": body, "at": time.monotonic()})
                    seen = sum(r["path"] == self.path for r in receiver.requests)
                parts = self.path.split("/")
                failing = len(parts) > 2 and parts[1] == "flaky" and seen <= int(parts[2])
                self.send_response(503 if failing else 200)
                self.send_header("Content-Length", "0")
                self.end_headers()

            def log_message(self, *args) -> None:
                pass

        self.server = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.port = self.server.server_address[1]
        self.thread = threading.Thread(target=self.server.serve_forever, daemon=True)
        self.thread.start()

    def url(self, path: str) -> str:
        return f"http://127.0.0.1:{self.port}{path}"

    def received(self, path_prefix: str, n: int = 1, timeout: float = 60) -> list[dict]:
        """The first `n` requests whose path starts with `path_prefix`, once they came."""
        def got() -> list[dict] | None:
            with self.lock:
                hits = [r for r in self.requests if r["path"].startswith(path_prefix)]
            return hits[:n] if len(hits) >= n else None

        return wait_until(got, timeout, 0.05, f"{n} webhook POSTs to {path_prefix}")

    def close(self) -> None:
        self.server.shutdown()
        self.server.server_close()


@pytest.fixture(scope="module")
def receiver() -> Iterator[Receiver]:
    r = Receiver()
    yield r
    r.close()


@pytest.fixture(scope="module")
def hooked(redis_url, tmp_path_factory) -> Iterator[httpx.Client]:
    """A service that allows webhooks to 127.0.0.1 (any port), with one worker."""
    logdir = tmp_path_factory.mktemp("webhooks")
    env = base_env(FAISCEAU_REDIS_URL=redis_url, FAISCEAU_QUEUE="faisceau-webhooks",
                   FAISCEAU_WEBHOOK_HOSTS="127.0.0.1", FAISCEAU_WEBHOOK_SECRET=SECRET)
    port = free_port()
    proc = start_service(env, port, logdir / "service.log")
    with httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=60) as client:
        pool = Workers(env, client, logdir)
        try:
            pool.ensure(1)
            yield client
        finally:
            pool.stop()
            stop_process(proc)


def verified_body(request: dict) -> dict:
    """The JSON body of a received delivery, once its signature checked out the way
    docs/api.md tells receivers to check it."""
    headers = {k.lower(): v for k, v in request["headers"].items()}
    stamp = headers["x-faisceau-timestamp"]
    expected = "sha256=" + hmac.new(SECRET.encode(), stamp.encode() + b"." + request["body"],
                                    hashlib.sha256).hexdigest()
    assert hmac.compare_digest(headers["x-faisceau-signature"], expected)
    assert abs(time.time() - int(stamp)) < 120
    assert headers["content-type"] == "application/json"
    return json.loads(request["body"])


def webhook_state(api: httpx.Client, job_id: str, state: str) -> dict:
    def reached() -> dict | None:
        hook = api.get(f"/v1/jobs/{job_id}").json()["webhook"]
        return hook if hook and hook["state"] == state else None

    return wait_until(reached, 60, 0.05, f"job {job_id}'s webhook to be {state}")


def problem_of(response: httpx.Response, status: int, slug: str) -> dict:
    assert response.status_code == status, response.text
    assert response.headers["content-type"] == "application/problem+json"
    body = response.json()
    assert body["type"].endswith("/" + slug), body
    return body


def test_a_finished_job_posts_its_signed_view(hooked, receiver):
    url = receiver.url("/done?token=abc123&run=1")
    job_id = accepted_id(hooked.post(
        "/v1/jobs", files={"file": ("dubrovnik.bz2", DUBROVNIK.read_bytes())},
        data={"options": json.dumps({"max_iterations": 5}), "webhook": url}))
    job = wait_terminal(hooked, job_id)
    assert job["status"] == "succeeded", job["error"]
    [request] = receiver.received("/done")
    body = verified_body(request)
    headers = {k.lower(): v for k, v in request["headers"].items()}
    assert headers["x-faisceau-job"] == job_id and headers["x-faisceau-attempt"] == "1"
    assert request["path"] == "/done?token=abc123&run=1"

    # The body is the job's final view: its cost is that of the stored result.
    assert (body["id"], body["status"], body["name"]) == (job_id, "succeeded", "dubrovnik.bz2")
    assert body["final_cost"] == job["final_cost"] == job["summary"]["final_cost"]
    assert body["final_cost"] == pytest.approx(
        result_cost(hooked, job_id, read_bal(DUBROVNIK)), rel=1e-9)
    assert body["final_cost"] < body["summary"]["initial_cost"]
    assert body["summary"]["iterations"] == job["summary"]["iterations"] <= 5
    assert body["webhook"]["url"] == receiver.url("/done?token=[redacted]&run=1")

    hook = webhook_state(hooked, job_id, "delivered")
    assert hook["attempts"] == 1 and hook["last_error"] is None and hook["delivered_at"]
    assert hook["url"] == receiver.url("/done?token=[redacted]&run=1")
    assert "abc123" not in hooked.get("/v1/jobs", params={"limit": 50}).text
    time.sleep(1.0)
    assert len(receiver.received("/done")) == 1
    assert sum(r["path"].startswith("/done") for r in receiver.requests) == 1

    # A restart carries the webhook it is given.
    restarted = hooked.post(f"/v1/jobs/{job_id}/restart",
                            params={"webhook": receiver.url("/again"), "max_iterations": 2})
    assert restarted.status_code == 202, restarted.text
    new_id = restarted.json()["id"]
    assert restarted.json()["webhook"]["state"] == "pending"
    body = verified_body(receiver.received("/again")[0])
    assert (body["id"], body["restarted_from"], body["status"]) == (new_id, job_id,
                                                                    "succeeded")
    assert body["summary"]["iterations"] <= 2


def test_a_failing_receiver_gets_it_on_the_third_try(hooked, receiver):
    job_id = accepted_id(submit_raw(hooked, DUBROVNIK.read_bytes(), max_iterations=3,
                                    webhook=receiver.url("/flaky/2/hook")))
    requests = receiver.received("/flaky/2/hook", 3, timeout=90)
    bodies = [verified_body(r) for r in requests]
    assert [r["headers"]["X-Faisceau-Attempt"] for r in requests] == ["1", "2", "3"]
    assert {b["id"] for b in bodies} == {job_id}
    assert [b["webhook"]["attempts"] for b in bodies] == [1, 2, 3]
    # Backoff: 2 s, then 4 s.
    gaps = [b["at"] - a["at"] for a, b in zip(requests, requests[1:], strict=False)]
    assert 1.5 < gaps[0] < 5 and 3.5 < gaps[1] < 8, gaps
    hook = webhook_state(hooked, job_id, "delivered")
    assert hook["attempts"] == 3 and hook["last_error"] is None
    assert bodies[-1]["final_cost"] == hooked.get(f"/v1/jobs/{job_id}").json()["final_cost"]


def test_cancelled_jobs_post_too_running_and_queued(hooked, receiver):
    # One worker: the first job runs, the second waits behind it.
    running = accepted_id(submit_raw(hooked, LADYBUG.read_bytes(), **fixed_iterations(100_000),
                                     webhook=receiver.url("/running")))
    queued = accepted_id(submit_raw(hooked, DUBROVNIK.read_bytes(),
                                    webhook=receiver.url("/queued")))
    wait_until(lambda: hooked.get(f"/v1/jobs/{running}/events",
                                  params={"after": 1, "wait": 5}).json()["events"],
               60, 0.05, "iteration 2")
    assert hooked.get(f"/v1/jobs/{queued}").json()["status"] == "queued"
    # Ended by the API, not by a worker: the deliverer's sweep finds it.
    assert hooked.post(f"/v1/jobs/{queued}/cancel").json()["status"] == "cancelled"
    body = verified_body(receiver.received("/queued")[0])
    assert (body["id"], body["status"], body["result_kind"]) == (queued, "cancelled", None)

    assert hooked.post(f"/v1/jobs/{running}/cancel").status_code == 202
    body = verified_body(receiver.received("/running")[0])
    job = wait_terminal(hooked, running)
    assert (body["status"], body["partial"], body["termination"]) == (
        "cancelled", True, "cancelled")
    assert body["final_cost"] == job["final_cost"]
    assert body["final_cost"] < 0.5 * body["summary"]["initial_cost"]


@pytest.mark.parametrize("url", ["http://localhost:9/x", "http://10.0.0.1/x",
                                 "https://hooks.example.com/x"])
def test_a_host_not_allowed_is_refused_at_submit(hooked, url):
    before = hooked.get("/v1/jobs").json()["total"]
    body = problem_of(hooked.post("/v1/jobs", files={"file": ("p.bz2", DUBROVNIK.read_bytes())},
                                  data={"webhook": url}), 422, "webhook-refused")
    assert "is not allowed on this service" in body["detail"]
    assert "FAISCEAU_WEBHOOK_HOSTS (now 127.0.0.1)" in body["detail"]
    assert body["errors"] == [{"field": "webhook", "message": body["detail"]}]
    problem_of(submit_raw(hooked, DUBROVNIK.read_bytes(), webhook=url), 422, "webhook-refused")
    assert hooked.get("/v1/jobs").json()["total"] == before


def test_bad_webhook_urls_are_refused(hooked):
    for url, words in [("ftp://127.0.0.1/x", "absolute http:// or https:// URL"),
                       ("127.0.0.1:9/x", "absolute http:// or https:// URL")]:
        body = problem_of(submit_raw(hooked, DUBROVNIK.read_bytes(), webhook=url), 422,
                          "webhook-refused")
        assert words in body["detail"]


def test_without_the_setting_webhooks_are_refused(api, receiver):
    url = receiver.url("/never")
    body = problem_of(submit_raw(api, DUBROVNIK.read_bytes(), webhook=url), 422,
                      "webhook-refused")
    assert body["detail"] == (
        "Webhooks are off on this service: FAISCEAU_WEBHOOK_HOSTS allows no host. An "
        f"administrator can allow this one by setting FAISCEAU_WEBHOOK_HOSTS=127.0.0.1:"
        f"{receiver.port}.")
    # Without a webhook, the same service takes the job, and its view says it has none.
    job_id = accepted_id(submit_raw(api, DUBROVNIK.read_bytes(), max_iterations=1))
    assert api.get(f"/v1/jobs/{job_id}").json()["webhook"] is None
    assert api.delete(f"/v1/jobs/{job_id}").status_code == 204


def test_a_job_that_ends_while_no_api_runs_is_delivered_by_the_next(redis_url, receiver,
                                                                  tmp_path):
    """Deliveries wait in Redis: the worker finishes the job with the API stopped, and an
    API started afterwards delivers it."""
    import redis

    env = base_env(FAISCEAU_REDIS_URL=redis_url, FAISCEAU_QUEUE="faisceau-webhooks-later",
                   FAISCEAU_WEBHOOK_HOSTS="127.0.0.1", FAISCEAU_WEBHOOK_SECRET=SECRET)
    port = free_port()
    first = start_service(env, port, tmp_path / "first.log")
    client = httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=60)
    pool = Workers(env, client, tmp_path)
    second = None
    try:
        pool.ensure(1)
        # Cancelled once the API is gone: the job ends with no API process running.
        job_id = accepted_id(submit_raw(client, LADYBUG.read_bytes(),
                                        **fixed_iterations(100_000),
                                        webhook=receiver.url("/later")))
        wait_until(lambda: client.get(f"/v1/jobs/{job_id}/events",
                                      params={"after": 1, "wait": 5}).json()["events"],
                   60, 0.05, "iteration 2")
        stop_process(first)
        store = redis.Redis.from_url(redis_url)
        store.set(f"faisceau-webhooks-later:job:{job_id}:cancel", 1, ex=600)
        key = f"faisceau-webhooks-later:job:{job_id}"
        wait_until(lambda: store.hget(key, "status") == b"cancelled", 60, 0.05,
                   "the worker to stop the job")
        time.sleep(1.0)
        assert not [r for r in receiver.requests if r["path"] == "/later"]
        assert store.zscore("faisceau-webhooks-later:webhooks", job_id) <= time.time()

        second = start_service(env, port, tmp_path / "second.log")
        body = verified_body(receiver.received("/later")[0])
        assert (body["id"], body["status"], body["partial"]) == (job_id, "cancelled", True)
        hook = webhook_state(client, job_id, "delivered")
        assert hook["attempts"] == 1
        assert body["final_cost"] == client.get(f"/v1/jobs/{job_id}").json()["final_cost"]
    finally:
        pool.stop()
        stop_process(first)
        if second is not None:
            stop_process(second)
        client.close()
