"""Fair connection use through real processes: redis-server, `python -m service` with API
keys (and one without), no worker, so submitted jobs stay queued and their streams stay
open. One key's streams are capped (websocket close 4429, long-poll 429 problem+json);
whatever one key does, another key's requests still answer, and many keys' streams together
do not use up the service's Redis connections."""

from __future__ import annotations

import asyncio
import json
import secrets
from collections.abc import Iterator

import httpx
import pytest
from conftest import DUBROVNIK, accepted_id, base_env, free_port, start_service, stop_process
from redis import Redis
from websockets.asyncio.client import ClientConnection, connect
from websockets.exceptions import ConnectionClosed

from worker.store import JobStore

pytestmark = pytest.mark.integration
FILES = {"file": ("p.bz2", DUBROVNIK.read_bytes())}

QUEUE = "faisceau-fair"
CAP = 20
KEYS = {name: f"fsk-{name}-" + secrets.token_hex(8)
        for name in ("flood", "poll", "victim", *(f"crowd{i}" for i in range(6)))}
OPEN_CAP = 3


class Service:
    def __init__(self, url: str, redis_url: str) -> None:
        self.url, self.redis_url = url, redis_url

    def client(self, name: str | None) -> httpx.Client:
        headers = {"X-API-Key": KEYS[name]} if name else {}
        return httpx.Client(base_url=self.url, headers=headers, timeout=60)

    def submit(self, name: str | None) -> str:
        with self.client(name) as api:
            return accepted_id(api.post("/v1/jobs", files=FILES,
                                        data={"options": json.dumps({"max_iterations": 5})}))


def _start(redis_url: str, log, **extra: str) -> tuple[Service, object]:
    env = base_env(FAISCEAU_REDIS_URL=redis_url, FAISCEAU_QUEUE=QUEUE, **extra)
    port = free_port()
    proc = start_service(env, port, log, "/openapi.json")
    return Service(f"http://127.0.0.1:{port}", redis_url), proc


@pytest.fixture(scope="module")
def keyed(redis_url, tmp_path_factory) -> Iterator[Service]:
    service, proc = _start(redis_url, tmp_path_factory.mktemp("fair") / "service.log",
                           FAISCEAU_API_KEYS=",".join(KEYS.values()),
                           FAISCEAU_MAX_STREAMS_PER_KEY=str(CAP))
    yield service
    stop_process(proc)


@pytest.fixture(scope="module")
def open_service(redis_url, tmp_path_factory) -> Iterator[Service]:
    service, proc = _start(redis_url, tmp_path_factory.mktemp("fair-open") / "service.log",
                           FAISCEAU_MAX_STREAMS_PER_KEY=str(OPEN_CAP))
    yield service
    stop_process(proc)


async def _open(url: str, job_id: str, key: str | None,
                local: str = "127.0.0.1") -> tuple[ClientConnection, dict | None, int | None]:
    """One websocket on the job's stream: the connection, and the refusal (its error
    message and close code) when the server closed it within a few seconds."""
    headers = {"X-API-Key": key} if key else {}
    ws = await connect(url.replace("http://", "ws://") + f"/v1/jobs/{job_id}/stream",
                       additional_headers=headers, open_timeout=60, max_size=None,
                       local_addr=(local, 0))
    message = None
    try:
        message = json.loads(await asyncio.wait_for(ws.recv(), 3))
        await asyncio.wait_for(ws.recv(), 10)
    except TimeoutError:
        if message is None:
            return ws, None, None
    except ConnectionClosed:
        pass
    return ws, message, ws.close_code


async def _open_many(url: str, job_id: str, key: str | None, n: int):
    return await asyncio.gather(*(_open(url, job_id, key) for _ in range(n)))


def _refused(results) -> list[tuple[dict, int, str]]:
    return [(m, code, ws.close_reason) for ws, m, code in results if code is not None]


async def _close_all(results) -> None:
    await asyncio.gather(*(ws.close() for ws, _, _ in results))


def _answers(service: Service, name: str, job_id: str, times: int = 20) -> list[int]:
    with service.client(name) as api:
        return [api.get(f"/v1/jobs/{job_id}").status_code for _ in range(times)]


def test_one_key_gets_at_most_the_cap_of_websockets_and_others_keep_working(keyed):
    flood_job, victim_job = keyed.submit("flood"), keyed.submit("victim")

    async def scenario():
        results = await _open_many(keyed.url, flood_job, KEYS["flood"], 150)
        try:
            refused = _refused(results)
            victim = await asyncio.to_thread(_answers, keyed, "victim", victim_job)
            own = await asyncio.to_thread(_answers, keyed, "flood", flood_job, 5)
            return refused, victim, own
        finally:
            await _close_all(results)

    refused, victim, own = asyncio.run(scenario())
    assert len(refused) == 150 - CAP
    for message, code, reason in refused:
        assert message is not None, (code, reason)
        assert code == 4429 and "20 streams" in reason, (code, reason)
        assert message["type"] == "error" and message["status"] == 429
        assert "at most 20" in message["detail"]
    assert victim == [200] * 20
    assert own == [200] * 5


def test_long_polls_share_the_cap_and_past_it_get_429(keyed):
    job_id = keyed.submit("poll")

    async def scenario():
        async with httpx.AsyncClient(base_url=keyed.url, headers={"X-API-Key": KEYS["poll"]},
                                     timeout=60, limits=httpx.Limits(max_connections=200)) as api:
            polls = [asyncio.create_task(api.get(f"/v1/jobs/{job_id}/events",
                                                 params={"wait": 6})) for _ in range(CAP + 15)]
            await asyncio.sleep(3)
            streams = await _open_many(keyed.url, job_id, KEYS["poll"], 2)
            await _close_all(streams)
            victim = await asyncio.to_thread(_answers, keyed, "victim",
                                             keyed.submit("victim"), 5)
            return await asyncio.gather(*polls), streams, victim

    responses, streams, victim = asyncio.run(scenario())
    statuses = sorted(r.status_code for r in responses)
    assert statuses == [200] * CAP + [429] * 15
    refusal = next(r for r in responses if r.status_code == 429)
    assert refusal.headers["content-type"] == "application/problem+json"
    body = refusal.json()
    assert body["type"].endswith("/too-many-streams") and body["limit"] == CAP
    assert body["limit_name"] == "max_streams_per_key" and int(refusal.headers["retry-after"]) >= 1
    assert [code for _, _, code in streams] == [4429, 4429]
    assert victim == [200] * 5
    after = httpx.get(f"{keyed.url}/v1/jobs/{job_id}/events", params={"wait": 0.5},
                      headers={"X-API-Key": KEYS["poll"]}, timeout=30)
    assert after.status_code == 200, "the slots of finished long-polls are given back"


def test_many_keys_streams_together_leave_requests_working_and_all_get_events(keyed):
    """6 keys × 20 streams: more than redis-py's default pool of 100 connections."""
    crowd = [f"crowd{i}" for i in range(6)]
    jobs = {name: keyed.submit(name) for name in crowd}
    victim_job = keyed.submit("victim")
    store = JobStore(Redis.from_url(keyed.redis_url), QUEUE)

    async def receive_iteration(ws: ClientConnection) -> int:
        return json.loads(await asyncio.wait_for(ws.recv(), 30))["iteration"]

    async def scenario():
        results = sum(await asyncio.gather(*(_open_many(keyed.url, jobs[n], KEYS[n], CAP)
                                             for n in crowd)), [])
        try:
            refused = _refused(results)
            victim = await asyncio.to_thread(_answers, keyed, "victim", victim_job)
            for job_id in jobs.values():
                store.append_event(job_id, {"type": "iteration", "iteration": 0, "cost": 1.0},
                                   maxlen=100)
            got = await asyncio.gather(*(receive_iteration(ws) for ws, _, _ in results),
                                       return_exceptions=True)
            return refused, victim, got
        finally:
            await _close_all(results)

    refused, victim, got = asyncio.run(scenario())
    assert refused == []
    assert victim == [200] * 20
    assert got == [0] * (6 * CAP)


def test_without_keys_the_client_address_is_the_key(open_service):
    job_id = open_service.submit(None)

    async def scenario():
        first = await _open_many(open_service.url, job_id, None, OPEN_CAP + 1)
        other = await _open(open_service.url, job_id, None, local="127.0.0.2")
        await _close_all([*first, other])
        await asyncio.sleep(1)
        again = await _open(open_service.url, job_id, None)
        await _close_all([again])
        return first, other, again

    first, other, again = asyncio.run(scenario())
    assert [code for _, _, code in first].count(4429) == 1
    assert other[2] is None, "another address has its own streams"
    assert again[2] is None, "closed streams give their slots back"
