"""Hostile options against the real service (uvicorn over a socket, redis-server, workers):
non-finite numbers, oversized integers and deep nesting get 422 naming the field; and
whatever a client could get stored reads back from every job endpoint, never as a 500."""

from __future__ import annotations

import bz2
import json

import httpx
import numpy as np
import pytest
import redis
from conftest import DUBROVNIK, accepted_id, submit_raw, wait_terminal, wait_until, ws_messages

import client as faisceau
from worker.store import JobStore

pytestmark = pytest.mark.integration

DATA = DUBROVNIK.read_bytes()
LINES = bz2.decompress(DATA).decode().splitlines()
FOCAL_LINE = 28  # the first camera's focal length in the fixture


def strict_json(text: str):
    """JSON as a strict parser (a browser's) reads it: no NaN or Infinity."""
    def refuse(name: str):
        raise AssertionError(f"{name} in a JSON response")

    return json.loads(text, parse_constant=refuse)


def submit_options_text(api: httpx.Client, text: str) -> httpx.Response:
    return api.post("/v1/jobs", files={"file": ("p.txt.bz2", DATA)}, data={"options": text})


def assert_422(response: httpx.Response, field: str, needle: str) -> None:
    assert response.status_code == 422, response.text
    assert response.headers["content-type"] == "application/problem+json"
    body = strict_json(response.text)
    assert [e["field"] for e in body["errors"]] == [field]
    assert needle.lower() in body["detail"].lower(), body["detail"]


@pytest.mark.parametrize("value", ["inf", "Infinity", "NaN", "-inf", "1e999"])
def test_non_finite_query_option_is_422(api, workers, value):
    assert_422(submit_raw(api, DATA, function_tolerance=value), "function_tolerance", "finite")


@pytest.mark.parametrize("text", ['{"function_tolerance": Infinity}',
                                  '{"function_tolerance": NaN}',
                                  '{"function_tolerance": 1e999}'])
def test_non_finite_multipart_option_is_422(api, workers, text):
    assert_422(submit_options_text(api, text), "function_tolerance", "finite")


@pytest.mark.parametrize("value", [float("inf"), float("nan")])
def test_client_submit_of_a_non_finite_option_is_invalid_options(service_url, workers, value):
    with faisceau.Client(service_url) as client, pytest.raises(faisceau.InvalidOptions) as err:
        client.submit(DATA, eta=0.5, max_wall_time_s=value)
    assert [e["field"] for e in err.value.errors] == ["max_wall_time_s"]


def test_oversized_integer_and_deep_nesting_are_422(api, workers):
    assert_422(submit_options_text(api, '{"max_iterations": ' + "9" * 5000 + "}"),
               "max_iterations", "too large")
    assert_422(submit_raw(api, DATA, min_linear_iterations="9" * 4000),
               "min_linear_iterations", "less than")
    assert_422(submit_options_text(api, "[" * 30_000), "options", "nested")
    assert_422(submit_options_text(api, '{"loss": ' + "[" * 30_000 + "}"), "options", "nested")
    assert_422(submit_options_text(api, "{max_iterations: 3}"), "options", "not valid JSON")
    assert_422(submit_options_text(api, "[1, 2]"), "options", "JSON object")
    assert_422(submit_options_text(api, '{"device": "opencl:\\ud800:x"}'), "device", "device")
    assert api.get("/v1/health").status_code == 200


def read_every_endpoint(api: httpx.Client, base_url: str, job_id: str) -> dict:
    """Every read of one job, each a non-500 answer in strict JSON; the job object."""
    job = strict_json(api.get(f"/v1/jobs/{job_id}").text)
    listed = api.get("/v1/jobs", params={"limit": 200})
    assert listed.status_code == 200
    assert job_id in [j["id"] for j in strict_json(listed.text)["jobs"]]
    for params in ({}, {"after": 0}, {"wait": 0.1}):
        events = api.get(f"/v1/jobs/{job_id}/events", params=params)
        assert events.status_code == 200, events.text
        strict_json(events.text)
    for fmt in ("json", "bal", "ply", "npz"):
        result = api.get(f"/v1/jobs/{job_id}/result", params={"format": fmt})
        assert result.status_code in (200, 409), result.text
        if result.headers["content-type"].startswith("application/problem+json") or fmt == "json":
            strict_json(result.text)
    messages, code = ws_messages(base_url, job_id, strict=True)
    assert messages and messages[-1]["type"] in ("end", "error") and code in (1000, None)
    return job


def test_weird_but_accepted_values_read_back_everywhere(api, service_url, workers):
    """Extreme but valid options, and a file whose cost overflows to infinity: the job
    fails, and every endpoint still answers."""
    lines = list(LINES)
    lines[FOCAL_LINE] = "1e200"
    overflowing = bz2.compress(("\n".join(lines) + "\n").encode())
    extreme = {"function_tolerance": 1.0, "observation_sigma_px": 1e-6,
               "loss": "huber:1e-300", "max_lm_diagonal": 1e300,
               "max_trust_region_radius": 1e300, "initial_trust_region_radius": 1e300,
               "min_trust_region_radius": 1e-300, "small_cost_tolerance": 1e300,
               "gradient_tolerance": 1e300, "max_iterations": 3}
    ids = {"overflowing file": accepted_id(submit_raw(api, overflowing, max_iterations=3)),
           "extreme options": accepted_id(submit_raw(api, DATA, **extreme)),
           "sigma at its floor": accepted_id(submit_raw(
               api, overflowing, observation_sigma_px=1e-6, max_iterations=3))}
    for name, job_id in ids.items():
        wait_terminal(api, job_id)
        job = read_every_endpoint(api, service_url, job_id)
        assert job["status"] in ("succeeded", "failed"), (name, job)
    failed = strict_json(api.get(f"/v1/jobs/{ids['overflowing file']}").text)
    assert failed["status"] == "failed", failed
    assert failed["summary"]["initial_cost"] is None, failed


def test_a_record_with_non_finite_options_reads_back(api, service_url, integration_env):
    """A job stored with `inf` options (as the service once accepted) answers 200, the
    number as null, on every endpoint."""
    store = JobStore(redis.Redis.from_url(integration_env["FAISCEAU_REDIS_URL"]),
                     integration_env["FAISCEAU_QUEUE"])
    job_id = store.new_id()
    store.create_job(job_id, {"num_cameras": 3, "num_points": 7, "num_observations": 19},
                     {"function_tolerance": float("inf"), "loss": "x\ud800",
                      "eta": float("nan")}, 10)
    store.append_event(job_id, {"type": "iteration", "iteration": 0, "cost": float("inf")},
                       maxlen=100)
    store.finish(job_id, "failed", summary={"initial_cost": float("inf"),
                                            "final_cost": float("nan")},
                 error="the solver failed", ttl_s=600)
    job = wait_until(lambda: read_every_endpoint(api, service_url, job_id), 10)
    assert job["options"] == {"function_tolerance": None, "loss": "x\\ud800", "eta": None}
    assert job["summary"] == {"initial_cost": None, "final_cost": None}
    assert job["progress"] == {"type": "iteration", "iteration": 0, "cost": None}
    events = strict_json(api.get(f"/v1/jobs/{job_id}/events").text)["events"]
    assert [e["cost"] for e in events] == [None]


def test_a_succeeded_record_with_a_non_finite_summary_serves_its_result(
        api, service_url, integration_env):
    """The result of a stored success whose summary holds `inf` and `NaN`, in every
    format, as strict JSON where it is JSON."""
    store = JobStore(redis.Redis.from_url(integration_env["FAISCEAU_REDIS_URL"]),
                     integration_env["FAISCEAU_QUEUE"])
    job_id = store.new_id()
    store.append_input(job_id, DATA)
    store.create_job(job_id, {"num_cameras": 3, "num_points": 7, "num_observations": 19},
                     {"max_iterations": 3}, len(DATA))
    cameras, points = np.ones((3, 9)), np.arange(21.0).reshape(7, 3)
    store.finish(job_id, "succeeded", summary={"final_cost": 1.0, "chi2": float("nan"),
                                               "initial_cost": float("inf")},
                 cameras=cameras, points=points, ttl_s=600)
    read_every_endpoint(api, service_url, job_id)
    result = strict_json(api.get(f"/v1/jobs/{job_id}/result").text)
    assert result["points"] == points.tolist() and result["cameras"] == cameras.tolist()
    assert result["summary"] == {"final_cost": 1.0, "chi2": None, "initial_cost": None}
