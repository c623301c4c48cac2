"""Cancel, delete and restart as separate verbs, partial results of stopped solves, and job
names and list columns, through real processes: redis-server, `python -m service`, two
`python -m worker`."""

from __future__ import annotations

import io
import json

import numpy as np
import pytest
from conftest import (
    DUBROVNIK,
    LADYBUG,
    accepted_id,
    bal_cost,
    fixed_iterations,
    result_cost,
    submit_multipart,
    submit_raw,
    wait_terminal,
    wait_until,
    ws_messages,
    ws_url,
)
from websockets.sync.client import connect

from solver import read_bal

pytestmark = pytest.mark.integration

LONG_OPTIONS = fixed_iterations(100_000)


@pytest.fixture(scope="module")
def ladybug():
    return read_bal(LADYBUG)


def problem_body(response, status: int, slug: str) -> dict:
    assert response.status_code == status, response.text
    assert response.headers["content-type"] == "application/problem+json"
    body = response.json()
    assert body["type"].endswith("/" + slug), body
    return body


def running_with_iterations(api, job_id: str, after: int = 2) -> int:
    """Wait until the job reported iteration `after`; the last iteration seen."""
    events = wait_until(lambda: api.get(f"/v1/jobs/{job_id}/events",
                                        params={"after": after - 1, "wait": 5}).json()["events"],
                        60, 0.05, f"iteration {after}")
    return events[-1]["iteration"]


def assert_downloads(api, job_id: str, problem) -> float:
    """Every result format downloads and holds the same solution; its BAL cost."""
    body = api.get(f"/v1/jobs/{job_id}/result").json()
    cost = bal_cost(problem, body["cameras"], body["points"])
    bal = api.get(f"/v1/jobs/{job_id}/result", params={"format": "bal"})
    assert bal.status_code == 200
    refined = read_bal(bal.content)
    np.testing.assert_allclose(refined.points, np.array(body["points"]), rtol=1e-12)
    ply = api.get(f"/v1/jobs/{job_id}/result", params={"format": "ply"})
    assert ply.status_code == 200 and ply.content.startswith(b"ply\n")
    npz = api.get(f"/v1/jobs/{job_id}/result", params={"format": "npz"})
    with np.load(io.BytesIO(npz.content)) as arrays:
        np.testing.assert_array_equal(arrays["points"], np.array(body["points"]))
        np.testing.assert_array_equal(arrays["cameras"], np.array(body["cameras"]))
    return cost


def test_cancel_of_a_finished_job_is_409_and_keeps_its_result(api, workers):
    problem = read_bal(DUBROVNIK)
    job_id = accepted_id(submit_multipart(api, DUBROVNIK.read_bytes(), {"max_iterations": 5}))
    job = wait_terminal(api, job_id)
    assert job["status"] == "succeeded", job["error"]
    assert (job["result_kind"], job["partial"]) == ("final", False)
    before = assert_downloads(api, job_id, problem)

    body = problem_body(api.post(f"/v1/jobs/{job_id}/cancel"), 409, "already-finished")
    assert body["detail"] == (f"Job {job_id} already finished (succeeded); there is nothing "
                              "to cancel. Its result is kept.")
    assert body["job_status"] == "succeeded"
    after = api.get(f"/v1/jobs/{job_id}").json()
    assert after["status"] == "succeeded" and after["summary"] == job["summary"]
    assert assert_downloads(api, job_id, problem) == before
    assert before == pytest.approx(job["summary"]["final_cost"], rel=1e-9)


def test_cancel_of_a_running_job_keeps_its_last_iterate(api, workers, service_url, ladybug):
    job_id = accepted_id(submit_raw(api, LADYBUG.read_bytes(), **LONG_OPTIONS))
    seen = running_with_iterations(api, job_id, 3)
    response = api.post(f"/v1/jobs/{job_id}/cancel")
    assert response.status_code == 202, response.text
    assert response.json()["status"] in ("cancelling", "cancelled")
    job = wait_terminal(api, job_id, timeout=30)
    assert job["status"] == "cancelled"
    assert (job["result_kind"], job["partial"], job["termination"]) == (
        "partial", True, "cancelled")
    summary = job["summary"]
    assert summary["status"] == "cancelled" and seen <= summary["iterations"] <= seen + 3
    cost = assert_downloads(api, job_id, ladybug)
    assert cost == pytest.approx(summary["final_cost"], rel=1e-9)
    # Ladybug starts at 8.509e5; three LM iterations bring it far below.
    assert cost <= summary["initial_cost"] and cost < 0.5 * summary["initial_cost"]
    assert job["final_cost"] == summary["final_cost"]

    messages, code = ws_messages(service_url, job_id)
    kinds = [m["type"] for m in messages]
    assert code == 1000 and kinds[-3:] == ["summary", "solution", "end"]
    assert messages[-1] == {"type": "end", "status": "cancelled"}
    problem_body(api.post(f"/v1/jobs/{job_id}/cancel"), 409, "already-finished")


def test_time_limited_job_keeps_its_last_iterate(api, workers, ladybug):
    job_id = accepted_id(submit_raw(api, LADYBUG.read_bytes(), **LONG_OPTIONS,
                                    max_wall_time_s=1.0))
    job = wait_terminal(api, job_id, timeout=60)
    assert job["status"] == "succeeded", job["error"]
    assert (job["result_kind"], job["partial"], job["termination"]) == (
        "partial", True, "max_wall_time")
    cost = assert_downloads(api, job_id, ladybug)
    assert cost == pytest.approx(job["summary"]["final_cost"], rel=1e-9)
    assert cost <= job["summary"]["initial_cost"]


def test_cancel_queued_then_delete_running_and_finished(api, workers, service_url):
    blockers = [accepted_id(submit_raw(api, LADYBUG.read_bytes(), **LONG_OPTIONS))
                for _ in range(2)]
    queued = accepted_id(submit_raw(api, DUBROVNIK.read_bytes(), max_iterations=5))
    for blocker in blockers:
        running_with_iterations(api, blocker, 1)
    assert api.get(f"/v1/jobs/{queued}").json()["queue_position"] == 0
    with connect(ws_url(service_url, queued), open_timeout=10) as ws:
        assert json.loads(ws.recv(timeout=10)) == {"type": "queued", "position": 0}
    response = api.post(f"/v1/jobs/{queued}/cancel")
    assert response.status_code == 202 and response.json()["status"] == "cancelled"
    job = api.get(f"/v1/jobs/{queued}").json()
    assert job["status"] == "cancelled" and job["result_kind"] is None
    assert job["partial"] is False and job["duration_s"] is None
    body = problem_body(api.get(f"/v1/jobs/{queued}/result"), 409, "no-result")
    assert "was cancelled before its solve began" in body["detail"]

    for blocker in blockers:
        running_with_iterations(api, blocker, 1)
        assert api.delete(f"/v1/jobs/{blocker}").status_code == 204
        problem_body(api.get(f"/v1/jobs/{blocker}"), 404, "job-not-found")
        problem_body(api.get(f"/v1/jobs/{blocker}/result"), 404, "job-not-found")
        problem_body(api.post(f"/v1/jobs/{blocker}/cancel"), 404, "job-not-found")
    # the workers left the deleted solves: a new job runs at once
    follow = accepted_id(submit_raw(api, DUBROVNIK.read_bytes(), max_iterations=5))
    assert wait_terminal(api, follow, timeout=30)["status"] == "succeeded"
    assert api.delete(f"/v1/jobs/{follow}").status_code == 204
    problem_body(api.get(f"/v1/jobs/{follow}"), 404, "job-not-found")
    listed = api.get("/v1/jobs", params={"limit": 200}).json()["jobs"]
    assert not {follow, *blockers} & {j["id"] for j in listed}


def test_restart_runs_the_same_input_with_new_options(api, workers):
    problem = read_bal(DUBROVNIK)
    original = accepted_id(submit_multipart(
        api, DUBROVNIK.read_bytes(), {"max_iterations": 50, "linear_solver": "dense_schur"},
        filename="dubrovnik-3-7.txt.bz2"))
    running_with_iterations(api, original, 0)
    active = api.post(f"/v1/jobs/{original}/restart")
    if active.status_code == 409:
        assert "cancel it first" in problem_body(active, 409, "job-active")["detail"]
    first = wait_terminal(api, original)
    assert first["status"] == "succeeded"

    response = api.post(f"/v1/jobs/{original}/restart", content=json.dumps(
        {"max_iterations": 2, **fixed_iterations(2)}), headers={"Content-Type": "application/json"})
    assert response.status_code == 202, response.text
    view = response.json()
    new = view["id"]
    assert new != original and response.headers["location"] == f"/v1/jobs/{new}"
    assert view["status"] == "queued" and view["restarted_from"] == original
    assert view["name"] == "dubrovnik-3-7.txt.bz2"
    assert view["options"]["linear_solver"] == "dense_schur"
    assert view["options"]["max_iterations"] == 2
    again = wait_terminal(api, new)
    assert again["status"] == "succeeded" and again["summary"]["iterations"] == 2
    assert again["problem"] == first["problem"]
    assert result_cost(api, new, problem) == pytest.approx(again["summary"]["final_cost"],
                                                           rel=1e-9)
    # the original is untouched
    assert api.get(f"/v1/jobs/{original}").json()["summary"] == first["summary"]

    renamed = api.post(f"/v1/jobs/{new}/restart", params={"name": "second try"})
    assert renamed.status_code == 202 and renamed.json()["name"] == "second try"
    assert renamed.json()["options"] == again["options"]
    assert wait_terminal(api, renamed.json()["id"])["status"] == "succeeded"

    body = problem_body(api.post(f"/v1/jobs/{new}/restart", params={"max_iterations": -1}),
                        422, "invalid-options")
    assert "max_iterations" in body["detail"]
    problem_body(api.post(f"/v1/jobs/{new}/restart", content="[1]",
                          headers={"Content-Type": "application/json"}), 422, "invalid-options")


def test_names_and_list_columns(api, workers):
    data = DUBROVNIK.read_bytes()
    by_file = accepted_id(submit_multipart(api, data, fixed_iterations(4),
                                           filename="dubrovnik-3-7.txt.bz2"))
    by_query = accepted_id(api.post("/v1/jobs", params={"name": "from the query"},
                                    files={"file": ("ignored.bz2", data)}))
    by_field = accepted_id(api.post("/v1/jobs", files={"file": ("ignored.bz2", data)},
                                    data={"name": "from\tthe field\n"}))
    raw = accepted_id(submit_raw(api, data, name="raw upload", **fixed_iterations(3)))
    unnamed = accepted_id(submit_raw(api, data, max_iterations=3))
    jobs = {job_id: wait_terminal(api, job_id) for job_id in
            (by_file, by_query, by_field, raw, unnamed)}
    names = {job_id: job["name"] for job_id, job in jobs.items()}
    assert names == {by_file: "dubrovnik-3-7.txt.bz2", by_query: "from the query",
                     by_field: "from the field", raw: "raw upload", unnamed: None}

    listed = {j["id"]: j for j in api.get("/v1/jobs", params={"limit": 50}).json()["jobs"]}
    for job_id, job in jobs.items():
        row = listed[job_id]
        assert row["name"] == names[job_id] and row["status"] == "succeeded"
        assert row["summary"] is None and row["progress"] is None
        assert row["final_cost"] == job["summary"]["final_cost"]
        assert row["iterations"] == job["summary"]["iterations"]
        assert row["problem"] == {"num_cameras": 3, "num_points": 7, "num_observations": 19}
        assert 0 < row["duration_s"] < 60
    assert listed[by_file]["iterations"] == 4 and listed[raw]["iterations"] == 3
