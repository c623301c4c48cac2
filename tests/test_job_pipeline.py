"""The one-way job pipeline: the input is parsed once and every later reader (the worker's
later attempts, the result formats, `/scene`, a restart) loads the stored parsed form; the
time limit has one rule, which the API and the worker both apply; the API's async store
answers as the sync one does."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from conftest import submit_fake, wait_terminal

import solver.bal
from solver import SolverOptions, read_bal
from worker import jobs, time_limit
from worker.job_io import problem_from_npz, problem_npz, read_job_problem
from worker.jobs import JobRun
from worker.settings import Settings

DATA = Path(__file__).parent / "data"
DUBROVNIK = DATA / "fixture-gtsam-dubrovnik-3-7-pre.txt.bz2"
LADYBUG = DATA / "ladybug-problem-49-7776-pre.txt.bz2"


@pytest.fixture
def parses(monkeypatch):
    """Every call of the BAL parser (`solver.read_bal`, as `job_io` imports it)."""
    calls: list[int] = []
    real = solver.bal.read_bal

    def counted(*args, **kwargs):
        calls.append(1)
        return real(*args, **kwargs)

    monkeypatch.setattr(solver, "read_bal", counted)
    return calls


def test_the_parsed_form_holds_the_problem_value_for_value():
    problem = read_bal(LADYBUG)
    npz = problem_npz(problem)
    back = problem_from_npz(npz)
    for name in ("cameras", "points", "camera_index", "point_index", "observations"):
        np.testing.assert_array_equal(getattr(back, name), getattr(problem, name))
        assert getattr(back, name).dtype == getattr(problem, name).dtype
    assert back.observation_sigma is None and back.observation_covariance is None
    assert solver.bal.bal_bytes(back) == solver.bal.bal_bytes(problem)
    assert len(npz) < LADYBUG.stat().st_size * 1.1


def test_the_parsed_form_keeps_observation_sigmas():
    problem = read_bal(DUBROVNIK)
    sigma = np.linspace(0.5, 2.0, len(problem.observations))
    with_sigma = solver.bal.BALProblem(problem.cameras, problem.points, problem.camera_index,
                                       problem.point_index, problem.observations,
                                       observation_sigma=sigma)
    np.testing.assert_array_equal(problem_from_npz(problem_npz(with_sigma)).observation_sigma,
                                  sigma)


def test_a_job_input_is_parsed_once_for_the_worker_the_results_and_a_restart(
        fake_stack, parses):
    from service.results import result_response
    from service.routes_web import scene_view

    store, _, settings = fake_stack
    job_id = submit_fake(fake_stack, DUBROVNIK.read_bytes(), max_iterations=2)
    assert JobRun(store, settings, job_id, "w").run() == "succeeded"
    assert len(parses) == 1
    assert store.redis.exists(store.keys.problem(job_id))
    record = store.get_job(job_id)
    cameras, points = store.load_result(job_id)
    bodies = {fmt: result_response(store, record, cameras, points, fmt).body
              for fmt in ("bal", "bal.gz", "colmap-text", "ply")}
    problem = read_job_problem(store, job_id, settings.max_decompressed_bytes,
                               mapping=False)[0]
    scene_view(problem.cameras, problem.points, problem.camera_index, problem.point_index,
               problem.observations, 100)
    assert len(parses) == 1
    expected = read_bal(DUBROVNIK).with_solution(cameras, points)
    assert bodies["bal"] == solver.bal.bal_bytes(expected)
    # A restart's copy carries the parsed form: its run does not parse either.
    again = store.new_id()
    assert store.copy_input(job_id, again) == DUBROVNIK.stat().st_size
    store.create_job(again, {}, {"max_iterations": 1}, DUBROVNIK.stat().st_size)
    parses.clear()
    assert JobRun(store, settings, again, "w").run() == "succeeded"
    assert parses == []


def test_a_bad_input_fails_its_job_with_the_parser_message_and_stores_no_parsed_form(
        fake_stack):
    store, _, settings = fake_stack
    job_id = submit_fake(fake_stack, b"1 1 1\n0 0 1.0\n", max_iterations=2)
    assert JobRun(store, settings, job_id, "w").run() == "failed"
    assert store.get_job(job_id)["error"].startswith("invalid BAL file: line 2:")
    assert not store.redis.exists(store.keys.problem(job_id))


def test_the_parsed_form_expires_with_the_input_and_goes_with_a_deleted_job(fake_stack):
    store, _, settings = fake_stack
    job_id = submit_fake(fake_stack, DUBROVNIK.read_bytes())
    store.redis.expire(store.keys.input(job_id), 100)
    read_job_problem(store, job_id, settings.max_decompressed_bytes)
    assert 0 < store.redis.ttl(store.keys.problem(job_id)) <= 100
    store.delete_job(job_id)
    assert not store.redis.exists(store.keys.problem(job_id))
    # Once the blob is gone nothing is stored beside it (the job was deleted).
    from worker.job_io import save_parsed

    save_parsed(store, job_id, b"npz")
    assert not store.redis.exists(store.keys.problem(job_id))


# -- the time limit: one rule ----------------------------------------------------------------


def test_the_wall_time_cap_rule():
    cap = time_limit.wall_time_cap
    assert cap(1e9, 600.0) == 600.0          # the job's default is lowered to the limit
    assert cap(3.0, 600.0) == 3.0            # a smaller request stands
    assert cap(1e9, -4.0) == time_limit.MIN_SOLVE_BUDGET_S  # out of time: the least
    assert cap(1e-4, -4.0) == 1e-4           # unless the job asked for less still
    settings = Settings(redis_url=None, job_timeout_s=10.0)
    assert time_limit.capped_options(SolverOptions(), settings, 4.0).max_wall_time_s == 6.0
    assert time_limit.ignored_limit(11.5, settings) and not time_limit.ignored_limit(10.5,
                                                                                     settings)


def test_the_api_and_the_worker_cap_the_wall_time_by_the_same_rule(fake_stack, monkeypatch):
    """Both caps go through `time_limit.wall_time_cap`: replacing it changes both."""
    import solver as solver_module
    from service import quotas

    monkeypatch.setattr(time_limit, "wall_time_cap", lambda requested, remaining: 7.25)
    settings = Settings(redis_url=None, heartbeat_s=0.2, job_timeout_s=600.0)
    options, notices = quotas.cap_wall_time(SolverOptions(max_wall_time_s=1e6), settings)
    assert options.max_wall_time_s == 7.25 and "to 7.25 s" in notices[0]
    seen = []
    real_solve = solver_module.solve

    def spy(problem, options, *args, **kwargs):
        seen.append(options.max_wall_time_s)
        return real_solve(problem, options, *args, **kwargs)

    monkeypatch.setattr(solver_module, "solve", spy)
    store, _, _ = fake_stack
    job_id = submit_fake(fake_stack, DUBROVNIK.read_bytes(), max_iterations=1)
    assert JobRun(store, settings, job_id, "w").run() == "succeeded"
    assert seen == [7.25]
    assert jobs.within_budget is time_limit.within_budget


# -- one store: the API's async store answers as the sync one ---------------------------------


def test_the_async_store_reads_what_the_sync_store_wrote():
    import asyncio

    import fakeredis

    from service.job_store import AsyncJobStore
    from worker.queue import rq_queue
    from worker.store import JobStore

    server = fakeredis.FakeServer()
    settings = Settings(heartbeat_s=0.2, redis_url=None)
    redis = fakeredis.FakeRedis(server=server)
    stack = JobStore(redis, settings.queue), rq_queue(redis, settings), settings
    store, queue, _ = stack
    job_id = submit_fake(stack, DUBROVNIK.read_bytes(), max_iterations=3)
    queued = store.get_job(job_id)

    async def reads(stage: str) -> dict:
        astore = AsyncJobStore(fakeredis.FakeAsyncRedis(server=server), store.keys, queue)
        events, last = await astore.events_after(job_id, 0)
        return {"record": await astore.get_job(job_id), "status": await astore.status(job_id),
                "owner": await astore.status_and_owner(job_id),
                "position": await astore.queue_position(await astore.get_job(job_id)),
                "events": events, "last": last, "result": await astore.load_result(job_id),
                "entries": [e for _, e in await astore.entries(job_id)],
                "missing": await astore.get_job(store.new_id())}

    before = asyncio.run(reads("queued"))
    assert before["record"] == queued and before["status"] == "queued"
    assert before["position"] == 0 and before["events"] == [] and before["last"] == "0-0"
    assert before["result"] is None and before["missing"] is None
    assert JobRun(store, settings, job_id, "w").run() == "succeeded"
    after = asyncio.run(reads("succeeded"))
    assert after["record"] == store.get_job(job_id)
    assert after["owner"] == ("succeeded", None) and after["position"] is None
    assert after["events"] == store.events(job_id, 0) and len(after["events"]) >= 1
    assert after["entries"] == store.raw_events(job_id)
    for mine, theirs in zip(after["result"], store.load_result(job_id), strict=True):
        np.testing.assert_array_equal(mine, theirs)


def test_routes_and_the_stream_build_no_redis_key_and_call_no_raw_client():
    """Every read of the routes and the stream goes through a store's methods."""
    service = Path(__file__).resolve().parents[1] / "service"
    for name in ("routes_jobs.py", "routes_web.py", "stream.py", "deps.py", "job_layer.py"):
        text = (service / name).read_text()
        assert ".keys." not in text and "aredis" not in text, name


def _solved(client, content: bytes, content_type: str, max_iterations: int) -> str:
    """Submit `content` as a raw body to the in-process app; its job id, once succeeded."""
    response = client.post("/v1/jobs", content=content,
                           headers={"Content-Type": content_type},
                           params={"max_iterations": max_iterations})
    assert response.status_code == 202, response.text
    job_id = response.json()["id"]
    assert wait_terminal(client, job_id)["status"] == "succeeded"
    return job_id


def test_the_api_answers_the_same_views_through_its_async_store(tmp_path):
    """Route level, in-process: the job object, its events and its result as the sync
    store and the views compute them from the stored record."""
    from fastapi.testclient import TestClient

    from service import create_app
    from service.views import job_view

    app = create_app(Settings(redis_url=None, heartbeat_s=0.2, data_dir=tmp_path))
    with TestClient(app) as client:
        job_id = _solved(client, DUBROVNIK.read_bytes(), "application/octet-stream", 3)
        store = app.state.backend.store
        body = client.get(f"/v1/jobs/{job_id}").json()
        expected = job_view(store.get_job(job_id), None)
        assert {k: v for k, v in body.items() if k != "duration_s"} == {
            k: v for k, v in expected.items() if k != "duration_s"}
        events = client.get(f"/v1/jobs/{job_id}/events", params={"after": 0}).json()
        assert events == {"id": job_id, "status": "succeeded",
                          "events": store.events(job_id, 0)}
        cameras, points = store.load_result(job_id)
        result = client.get(f"/v1/jobs/{job_id}/result").json()
        assert result["cameras"] == cameras.tolist() and result["points"] == points.tolist()
        bal = client.get(f"/v1/jobs/{job_id}/result", params={"format": "bal"})
        assert bal.content == solver.bal.bal_bytes(
            read_bal(DUBROVNIK).with_solution(cameras, points))
        assert store.redis.exists(store.keys.problem(job_id))
        missing = client.get(f"/v1/jobs/{store.new_id()}")
        assert missing.status_code == 404
        assert missing.json()["type"].endswith("/job-not-found")


def test_a_colmap_upload_is_stored_parsed_by_the_api_and_not_read_again(tmp_path,
                                                                        monkeypatch):
    """The API's check reads a COLMAP model whole: it stores that problem, the worker and
    the BAL result load it, and only the colmap-text result reads the model again (for
    what of the model the BAL problem lacks)."""
    import io
    import zipfile

    from fastapi.testclient import TestClient

    import solver.colmap
    from service import create_app
    from solver.colmap_convert import bal_to_colmap
    from solver.colmap_format import model_bytes

    problem = read_bal(DUBROVNIK)
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w", compression=zipfile.ZIP_DEFLATED) as archive:
        for kind, data in model_bytes(bal_to_colmap(problem), "text").items():
            archive.writestr(f"sparse/0/{kind}.txt", data)
    reads: list[int] = []
    real = solver.colmap.read_problem_zip

    def counted(*args, **kwargs):
        reads.append(1)
        return real(*args, **kwargs)

    monkeypatch.setattr(solver.colmap, "read_problem_zip", counted)  # the worker's
    app = create_app(Settings(redis_url=None, heartbeat_s=0.2, data_dir=tmp_path))
    with TestClient(app) as client:
        job_id = _solved(client, buffer.getvalue(), "application/zip", 2)
        store = app.state.backend.store
        stored = problem_from_npz(store.redis.get(store.keys.problem(job_id)))
        np.testing.assert_array_equal(stored.observations, real(buffer.getvalue())[0]
                                      .observations)
        assert client.get(f"/v1/jobs/{job_id}/result", params={"format": "bal"}
                          ).status_code == 200
        assert reads == []
        assert client.get(f"/v1/jobs/{job_id}/result", params={"format": "colmap-text"}
                          ).status_code == 200
        assert reads == [1]


def test_the_store_answers_owners_and_clears_a_late_cancel(fake_stack):
    store, _, _ = fake_stack
    mine, theirs = store.new_id(), store.new_id()
    store.create_job(mine, {}, {}, 0, owner="alice")
    store.create_job(theirs, {}, {}, 0)
    assert store.owners([mine, theirs, store.new_id()]) == ["alice", None, None]
    store.request_cancel(mine, 60)
    assert store.cancel_requested(mine)
    store.clear_cancel(mine)
    assert not store.cancel_requested(mine)
