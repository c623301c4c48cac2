"""Embedded mode: `python -m service` with no FAISCEAU_REDIS_URL runs the whole service
(its own redis-server, an in-process worker running the same job function) with nothing
else started. Restarts and the data directory: tests/test_embedded_store.py."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import (
    LADYBUG,
    accepted_id,
    base_env,
    free_port,
    start_service,
    stop_process,
    submit_multipart,
    wait_terminal,
    ws_messages,
)

from solver import SolverOptions, read_bal, solve

pytestmark = pytest.mark.integration

OPTIONS = {"max_iterations": 6}


@pytest.fixture(scope="module")
def embedded_url(tmp_path_factory):
    port = free_port()
    proc = start_service(base_env(), port, tmp_path_factory.mktemp("embedded") / "service.log")
    yield f"http://127.0.0.1:{port}"
    stop_process(proc)


def test_embedded_end_to_end(embedded_url):
    import httpx

    with httpx.Client(base_url=embedded_url, timeout=60) as api:
        health = api.get("/v1/health")
        assert health.status_code == 200 and health.json()["workers"] == 1
        assert api.get("/v1/info").json()["embedded"] is True
        job_id = accepted_id(submit_multipart(api, LADYBUG.read_bytes(), OPTIONS))
        messages, code = ws_messages(embedded_url, job_id)
        job = wait_terminal(api, job_id)
    assert job["status"] == "succeeded", job["error"]
    assert code == 1000 and messages[-1] == {"type": "end", "status": "succeeded"}
    iterations = [m["iteration"] for m in messages if m["type"] == "iteration"]
    assert iterations == list(range(job["summary"]["iterations"] + 1))
    direct = solve(read_bal(LADYBUG), SolverOptions(**OPTIONS))
    summary = next(m for m in messages if m["type"] == "summary")
    assert summary["final_cost"] == pytest.approx(direct.final_cost, rel=1e-9)
    solution = next(m for m in messages if m["type"] == "solution")
    np.testing.assert_allclose(solution["points"], direct.points, rtol=1e-9, atol=1e-12)
