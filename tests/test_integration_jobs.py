"""End to end through real processes: redis-server, `python -m service`, two
`python -m worker`, a real websocket client."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import (
    DUBROVNIK,
    LADYBUG,
    accepted_id,
    bal_cost,
    fixed_iterations,
    submit_multipart,
    submit_raw,
    wait_terminal,
    wait_until,
    ws_messages,
)

from solver import SolverOptions, read_bal, solve

pytestmark = pytest.mark.integration

LADYBUG_OPTIONS = {"max_iterations": 8}
LONG_OPTIONS = fixed_iterations(400)


@pytest.fixture(scope="module")
def ladybug_direct():
    problem = read_bal(LADYBUG)
    return problem, solve(problem, SolverOptions(**LADYBUG_OPTIONS))


@pytest.mark.parametrize("upload", ["multipart", "raw"])
def test_ladybug_end_to_end(api, workers, service_url, ladybug_direct, upload):
    data = LADYBUG.read_bytes()
    response = (submit_multipart(api, data, LADYBUG_OPTIONS) if upload == "multipart"
                else submit_raw(api, data, **LADYBUG_OPTIONS))
    job_id = accepted_id(response)
    assert response.headers["location"] == f"/v1/jobs/{job_id}"
    assert response.json()["links"]["stream"] == f"/v1/jobs/{job_id}/stream"

    messages, code = ws_messages(service_url, job_id)
    job = wait_terminal(api, job_id)
    assert job["status"] == "succeeded", job["error"]
    assert job["problem"] == {"num_cameras": 49, "num_points": 7776, "num_observations": 31843}
    assert job["options"]["max_iterations"] == LADYBUG_OPTIONS["max_iterations"]
    assert code == 1000
    kinds = [m["type"] for m in messages]
    assert kinds.index("iteration") < kinds.index("summary")
    assert kinds[-1] == "end" and messages[-1]["status"] == "succeeded"
    iterations = [m["iteration"] for m in messages if m["type"] == "iteration"]
    assert iterations == list(range(job["summary"]["iterations"] + 1))

    problem, direct = ladybug_direct
    solution = [m for m in messages if m["type"] == "solution"]
    assert [s["part"] for s in solution] == [0]
    points = np.array(solution[0]["points"])
    cameras = np.array(solution[0]["cameras"])
    assert points.shape == (7776, 3) and cameras.shape == (49, 9)
    cost = bal_cost(problem, cameras, points)
    assert cost == pytest.approx(direct.final_cost, rel=1e-9)
    assert job["summary"]["final_cost"] == pytest.approx(direct.final_cost, rel=1e-9)
    assert job["progress"]["iteration"] == iterations[-1]

    result = api.get(f"/v1/jobs/{job_id}/result").json()
    np.testing.assert_array_equal(np.array(result["points"]), points)


def test_reconnect_misses_nothing(api, workers, service_url):
    options = {**LONG_OPTIONS, "max_iterations": 25}
    job_id = accepted_id(submit_raw(api, LADYBUG.read_bytes(), **options))
    first, _ = ws_messages(service_url, job_id, stop_after_iteration=3, points_every=2)
    snapshots = [m for m in first if m["type"] == "points"]
    assert snapshots and all(len(m["points"]) == 7776 for m in snapshots)
    assert [m["iteration"] for m in snapshots] == sorted({m["iteration"] for m in snapshots})
    last_seen = max(m["iteration"] for m in first if m["type"] == "iteration")
    rest, code = ws_messages(service_url, job_id, after=last_seen)
    assert code == 1000
    iterations = [m["iteration"] for m in first + rest if m["type"] == "iteration"]
    assert iterations == list(range(options["max_iterations"] + 1))

    polled = api.get(f"/v1/jobs/{job_id}/events", params={"after": 20}).json()
    assert polled["status"] == "succeeded"
    assert [e["iteration"] for e in polled["events"]] == list(range(21, 26))


def test_cancel_running_job_then_worker_takes_next(api, workers):
    job_id = accepted_id(submit_raw(api, LADYBUG.read_bytes(), **LONG_OPTIONS))
    polled = wait_until(lambda: api.get(f"/v1/jobs/{job_id}/events",
                                        params={"after": 1, "wait": 5}).json()["events"],
                        60, 0.05, "two iterations")
    response = api.post(f"/v1/jobs/{job_id}/cancel")
    assert response.status_code == 202
    assert response.json()["status"] == "cancelling"
    at_cancel = polled[-1]["iteration"]
    job = wait_terminal(api, job_id, timeout=30)
    assert job["status"] == "cancelled"
    assert job["summary"]["status"] == "cancelled"
    last = api.get(f"/v1/jobs/{job_id}/events").json()["events"][-1]["iteration"]
    # the events poll may lag the solve by one iteration; the solve then stops at the next
    assert last <= at_cancel + 3
    # the last accepted iterate is kept as a partial result
    assert job["result_kind"] == "partial"
    assert api.get(f"/v1/jobs/{job_id}/result").status_code == 200

    follow = accepted_id(submit_raw(api, DUBROVNIK.read_bytes(), max_iterations=5))
    assert wait_terminal(api, follow, timeout=30)["status"] == "succeeded"


def test_cancel_queued_and_delete_finished(api, workers):
    blockers = [accepted_id(submit_raw(api, LADYBUG.read_bytes(), **LONG_OPTIONS))
                for _ in range(2)]
    queued = accepted_id(submit_raw(api, DUBROVNIK.read_bytes()))
    job = api.get(f"/v1/jobs/{queued}").json()
    assert job["status"] == "queued" and job["queue_position"] is not None
    response = api.post(f"/v1/jobs/{queued}/cancel")
    assert response.json()["status"] == "cancelled"
    for blocker in blockers:
        api.post(f"/v1/jobs/{blocker}/cancel")
    for blocker in blockers:
        assert wait_terminal(api, blocker, timeout=30)["status"] == "cancelled"
    assert api.get(f"/v1/jobs/{queued}").json()["status"] == "cancelled"
    assert api.delete(f"/v1/jobs/{queued}").status_code == 204
    missing = api.get(f"/v1/jobs/{queued}")
    assert missing.status_code == 404
    assert missing.headers["content-type"] == "application/problem+json"


def test_twenty_jobs_two_workers(api, workers):
    data = DUBROVNIK.read_bytes()
    problem = read_bal(data)
    ids = {accepted_id(submit_raw(api, data, max_iterations=k)): k for k in range(1, 21)}
    for job_id, k in ids.items():
        job = wait_terminal(api, job_id, timeout=120)
        assert job["status"] == "succeeded", job["error"]
        direct = solve(problem, SolverOptions(max_iterations=k))
        result = api.get(f"/v1/jobs/{job_id}/result").json()
        assert result["summary"]["final_cost"] == pytest.approx(direct.final_cost, rel=1e-9)
        np.testing.assert_allclose(result["points"], direct.points, rtol=1e-9, atol=1e-12)
    runners = {api.get(f"/v1/jobs/{i}").json()["attempts"] for i in ids}
    assert runners == {1}


def test_listing_info_metrics_and_formats(api, workers):
    job_id = accepted_id(submit_raw(api, DUBROVNIK.read_bytes(), max_iterations=3))
    assert wait_terminal(api, job_id)["status"] == "succeeded"
    listing = api.get("/v1/jobs", params={"limit": 2}).json()
    assert listing["limit"] == 2 and listing["total"] >= 1 and len(listing["jobs"]) <= 2
    assert listing["jobs"][0]["id"] == job_id
    info = api.get("/v1/info").json()
    assert info["embedded"] is False and len(info["workers"]) == 2
    assert set(info["queues"]) == {"faisceau-test"}
    metrics = api.get("/metrics").text
    assert "faisceau_workers 2" in metrics
    assert 'faisceau_jobs{status="succeeded"}' in metrics

    bal = api.get(f"/v1/jobs/{job_id}/result", params={"format": "bal"})
    refined = read_bal(bal.content)
    result = api.get(f"/v1/jobs/{job_id}/result").json()
    np.testing.assert_allclose(refined.points, result["points"], rtol=1e-12)
    ply = api.get(f"/v1/jobs/{job_id}/result", params={"format": "ply"}).text
    assert ply.startswith("ply\n") and "element vertex 10" in ply
    npz = api.get(f"/v1/jobs/{job_id}/result", params={"format": "npz"})
    import io

    arrays = np.load(io.BytesIO(npz.content))
    np.testing.assert_array_equal(arrays["points"], result["points"])
    bad = api.get(f"/v1/jobs/{job_id}/result", params={"format": "obj"})
    assert bad.status_code == 422 and bad.json()["errors"][0]["field"] == "format"


def test_cancel_while_the_covariance_is_computed_keeps_the_final_solution(api, workers):
    """The solve is done; its covariance (several seconds on 400 cameras) stops at the
    cancel: the job ends cancelled, its solution final and kept, the summary says why."""
    import gzip

    from solver.bal import bal_bytes
    from solver.synthetic import make_synthetic

    problem = make_synthetic(400, 24000, seed=3).problem
    options = {**fixed_iterations(1), "covariance": True, "fixed_cameras": "0,1"}
    job_id = accepted_id(submit_raw(api, gzip.compress(bal_bytes(problem)), **options))
    wait_until(lambda: api.get(f"/v1/jobs/{job_id}/events",
                               params={"after": 0, "wait": 5}).json()["events"],
               120, 0.02, "the solve's last iteration")
    assert api.post(f"/v1/jobs/{job_id}/cancel").status_code == 202
    job = wait_terminal(api, job_id, timeout=60)
    assert job["status"] == "cancelled"
    assert job["result_kind"] == "final"
    assert job["summary"]["status"] == "max_iterations"
    assert job["summary"]["covariance_error"] == (
        "The covariance was not computed: the covariance computation was cancelled.")
    result = api.get(f"/v1/jobs/{job_id}/result").json()
    assert np.array(result["points"]).shape == (24000, 3)
    missing = api.get(f"/v1/jobs/{job_id}/result", params={"format": "covariance"})
    assert missing.status_code == 404
    assert missing.headers["content-type"] == "application/problem+json"
    assert "computation was cancelled" in missing.json()["detail"]
