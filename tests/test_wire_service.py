"""The wire contract against real processes (redis-server, `python -m service`, workers):
the service's job objects, listings, events and stream messages validate as the contract's
models with no field outside them, its OpenAPI names JobView, and the client raises the
catalogue's exceptions for the service's problems."""

from __future__ import annotations

import pytest
from conftest import (
    DUBROVNIK,
    accepted_id,
    fixed_iterations,
    submit_multipart,
    wait_terminal,
    ws_messages,
)

import client as faisceau
from client import wire
from client.stream import follow_messages

pytestmark = pytest.mark.integration


@pytest.fixture(scope="module")
def finished(api, worker_pool) -> str:
    """A job of 3 iterations on Dubrovnik, succeeded."""
    worker_pool.ensure(2)
    job_id = accepted_id(submit_multipart(api, DUBROVNIK.read_bytes(), fixed_iterations(3),
                                          filename="dubrovnik-wire.txt.bz2"))
    assert wait_terminal(api, job_id)["status"] == "succeeded"
    return job_id


def test_the_job_object_is_a_job_view(api, finished):
    body = api.get(f"/v1/jobs/{finished}").json()
    assert set(body) <= set(wire.JobView.model_fields), set(body) - set(wire.JobView.model_fields)
    view = wire.JobView.model_validate(body)
    assert view.status is wire.JobStatus.SUCCEEDED and view.name == "dubrovnik-wire.txt.bz2"
    assert view.iterations == 3 and view.result_kind == "final" and not view.partial
    assert view.problem.num_cameras == 3 and view.problem.num_observations == 19
    assert view.summary.final_cost == pytest.approx(view.final_cost)
    assert view.progress.iteration == 3 and view.links.self == f"/v1/jobs/{finished}"


def test_the_listing_and_events_are_the_contracts(api, finished):
    listing = wire.JobList.model_validate(api.get("/v1/jobs", params={"limit": 200}).json())
    mine = next(j for j in listing.jobs if j.id == finished)
    assert mine.summary is None and mine.final_cost is not None and mine.iterations == 3
    events = wire.EventList.model_validate(api.get(f"/v1/jobs/{finished}/events").json())
    assert [e.iteration for e in events.events] == [0, 1, 2, 3]


def test_the_stream_sends_only_the_contracts_messages(service_url, finished):
    messages, code = ws_messages(service_url, finished, strict=True)
    parsed = [wire.parse_message(m) for m in messages]
    assert not any(isinstance(m, wire.OtherMessage) for m in parsed)
    kinds = [m.type for m in parsed]
    assert kinds == ["iteration"] * 4 + ["summary", "solution", "end"] and code == 1000
    assert parsed[-1].status is wire.JobStatus.SUCCEEDED


def test_the_client_follows_the_stream_as_models(service_url, finished):
    with faisceau.Client(service_url) as c:
        messages = list(follow_messages(c.ws_connect, c.base_url, finished,
                                        headers=c.auth_headers, after=1))
    assert [type(m) for m in messages] == [wire.IterationMessage, wire.IterationMessage,
                                           wire.SummaryMessage, wire.SolutionMessage,
                                           wire.EndMessage]
    assert [m.iteration for m in messages[:2]] == [2, 3]
    assert len(messages[3].cameras) == 3 and len(messages[3].points) == 7


def test_openapi_of_the_service_documents_job_view(api):
    schema = api.get("/openapi.json").json()
    ok = schema["paths"]["/v1/jobs/{job_id}"]["get"]["responses"]["200"]
    assert ok["content"]["application/json"]["schema"]["$ref"].endswith("/JobView")
    fields = schema["components"]["schemas"]["JobView"]["properties"]
    for name in ("name", "final_cost", "iterations", "duration_s", "termination",
                 "result_kind", "partial", "restarted_from", "resumed_from_iteration",
                 "queue_position", "webhook"):
        assert name in fields, name


def test_client_errors_come_from_the_slug(service_url, finished):
    with faisceau.Client(service_url) as c:
        with pytest.raises(faisceau.JobNotFound) as missing:
            c.job("0" * 32).status()
        assert isinstance(missing.value, faisceau.NotFound) and missing.value.status == 404
        assert missing.value.type == wire.PROBLEM_BASE + "job-not-found"
        with pytest.raises(faisceau.AlreadyFinished) as done:
            c.job(finished).cancel()
        assert done.value.status == 409 and done.value.extras["job_status"] == "succeeded"
        with pytest.raises(faisceau.DeviceUnavailable) as device:
            c.submit(DUBROVNIK, device="opencl:9:9")
        assert device.value.status == 422 and not isinstance(device.value,
                                                             faisceau.InvalidOptions)
        with pytest.raises(faisceau.JobNotFound):
            list(c.job("0" * 32).stream())
