"""The wire contract (`client.wire`) without servers: the catalogue of problem slugs holds
every slug the service's code raises, the client maps errors by slug, the stream messages
mirror the solver's records, the job view's keys are JobView's fields, the OpenAPI names
JobView, and the web page's constants are the contract's."""

from __future__ import annotations

import ast
import json
import re
import shutil
import subprocess
from pathlib import Path

import httpx
import numpy as np
import pytest
from conftest import ROOT

import client as faisceau
from client import errors, wire
from client.errors import error_class
from client.wire import (
    DEFAULT_SLUGS,
    PROBLEM_TYPES,
    EndMessage,
    IterationMessage,
    JobStatus,
    JobView,
    OtherMessage,
    SolutionMessage,
    SummaryMessage,
    parse_message,
)

SERVICE = ROOT / "service"
STATIC = SERVICE / "static"


# --- the error catalogue ----------------------------------------------------------------

def raised_problems() -> list[tuple[str, int, str]]:
    """(where, status, slug) of every `Problem(...)` built in service/: the slug given, or
    the default slug of its status; a call whose status or slug is not a literal is
    listed with status 0 and its slug (or '?')."""
    found = []
    for path in sorted(SERVICE.rglob("*.py")):
        tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
        # Module constants (`SLUG = "webhook-refused"`) stand for their value.
        names = {t.id: n.value.value for n in tree.body if isinstance(n, ast.Assign)
                 and isinstance(n.value, ast.Constant) for t in n.targets
                 if isinstance(t, ast.Name)}
        for node in ast.walk(tree):
            if not (isinstance(node, ast.Call) and getattr(node.func, "id", None) == "Problem"):
                continue
            where = f"{path.relative_to(ROOT)}:{node.lineno}"
            status_node = node.args[0] if node.args else None
            status = status_node.value if isinstance(status_node, ast.Constant) else 0
            slug_node = next((k.value for k in node.keywords if k.arg == "slug"), None)
            if slug_node is None:
                slug = DEFAULT_SLUGS.get(status, "?") if status else "(default)"
            else:
                slug = (slug_node.value if isinstance(slug_node, ast.Constant)
                        else names.get(getattr(slug_node, "id", None), "?"))
            found.append((where, status, slug))
    return found


def test_every_problem_the_service_raises_is_in_the_catalogue():
    found = raised_problems()
    assert len(found) >= 30  # the scan sees the service's calls
    for where, status, slug in found:
        if status == 0 and slug == "(default)":
            continue  # Starlette's own errors: their statuses' default slugs, checked below
        assert slug in PROBLEM_TYPES, f"{where}: slug {slug!r} is not in client.wire"
        if status:
            assert PROBLEM_TYPES[slug].status == status, f"{where}: {slug} is not {status}"
    raised = {slug for _, _, slug in found}
    for slug in ("device-unavailable", "already-finished", "job-active", "invalid-options",
                 "job-not-found", "no-result", "bal-format", "too-many-streams"):
        assert slug in raised


def test_default_slugs_are_catalogued_with_their_status():
    for status, slug in DEFAULT_SLUGS.items():
        assert PROBLEM_TYPES[slug].status == status


def test_the_catalogue_names_client_exceptions_of_its_status():
    for slug, problem in PROBLEM_TYPES.items():
        cls = getattr(errors, problem.exception)
        assert error_class(problem.status, slug) is cls
        # A slug's class refines its status's class (`except Conflict` still catches it);
        # a 422 that is not about the options is an InvalidRequest but no InvalidOptions.
        family = errors.InvalidRequest if problem.status == 422 else error_class(problem.status)
        assert issubclass(cls, family), slug
        if problem.status == 422:
            assert issubclass(cls, errors.InvalidOptions) == (slug == "invalid-options"), slug
        assert getattr(faisceau, problem.exception) is cls


def problem_json(status: int, slug: str, detail: str, **extra) -> httpx.Response:
    return httpx.Response(status, json={
        "type": wire.PROBLEM_BASE + slug, "title": PROBLEM_TYPES[slug].title,
        "status": status, "detail": detail, "instance": "/v1/jobs", **extra},
        headers={"Content-Type": "application/problem+json"})


def test_client_raises_device_unavailable_for_its_slug_not_invalid_options():
    detail = "The job cannot run: no live worker has the OpenCL device opencl:9:9."
    transport = httpx.MockTransport(lambda request: problem_json(
        422, "device-unavailable", detail, device="opencl:9:9"))
    with faisceau.Client("http://faisceau.test", transport=transport) as c, \
            pytest.raises(faisceau.DeviceUnavailable) as info:
        c.submit(b"1 1 1\n", device="opencl:9:9")
    err = info.value
    assert not isinstance(err, faisceau.InvalidOptions)
    assert (err.status, err.detail, err.extras["device"]) == (422, detail, "opencl:9:9")
    assert str(err) == f"422 Device unavailable: {detail}"


def test_a_slug_outside_the_catalogue_falls_back_to_its_status():
    transport = httpx.MockTransport(lambda request: httpx.Response(409, json={
        "type": wire.PROBLEM_BASE + "something-new", "status": 409, "detail": "later"}))
    with faisceau.Client("http://faisceau.test", transport=transport) as c, \
            pytest.raises(faisceau.Conflict) as info:
        c.job("a" * 32).cancel()
    assert type(info.value) is faisceau.Conflict and info.value.detail == "later"


# --- statuses ---------------------------------------------------------------------------

def test_statuses_are_the_store_and_client_statuses():
    from worker.store import STATUSES, TERMINAL

    assert STATUSES == ("queued", "running", "succeeded", "failed", "cancelled")
    assert tuple(JobStatus) == STATUSES
    assert TERMINAL == {"succeeded", "failed", "cancelled"} == faisceau.TERMINAL_STATUSES
    assert wire.CANCELLING not in STATUSES


# --- stream messages --------------------------------------------------------------------

def test_iteration_message_mirrors_the_solvers_iteration_report():
    from solver.report import IterationReport, SolveSummary

    assert set(IterationReport.model_fields) <= set(IterationMessage.model_fields)
    # A mirrored summary field is one of the solver's (fields are added, never renamed).
    mirrored = set(SummaryMessage.model_fields) - {"resumed_from_iteration"}
    assert mirrored <= set(SolveSummary.model_fields)
    report = IterationReport(
        iteration=3, cost=12.5, cost_change=0.25, gradient_max_norm=1.0, step_norm=2.0,
        relative_decrease=0.5, trust_region_radius=1e4, step_accepted=True,
        linear_solver_iterations=1, residual_time_s=0.001, jacobian_time_s=0.002,
        linear_solver_time_s=0.003, iteration_time_s=0.01, wall_time_s=0.1)
    parsed = parse_message(json.loads(report.model_dump_json()))
    assert isinstance(parsed, IterationMessage) and parsed.model_dump() == report.model_dump()


@pytest.mark.parametrize(("raw", "cls"), [
    ({"type": "queued", "position": 2}, wire.QueuedMessage),
    ({"type": "points", "iteration": 5, "points": [[1, 2, 3]]}, wire.PointsMessage),
    ({"type": "restart", "attempt": 2, "reason": "worker lost"}, wire.RestartMessage),
    ({"type": "summary", "status": "converged", "final_cost": 1.5, "full": {"a": 1}},
     SummaryMessage),
    ({"type": "solution", "part": 0, "parts": 1, "point_offset": 0, "points": [[0, 0, 1]],
      "cameras": [[0.0] * 9]}, SolutionMessage),
    ({"type": "end", "status": "failed", "error": "the solver failed"}, EndMessage),
    ({"type": "error", "status": 429, "detail": "too many", "slug": "too-many-streams"},
     wire.ErrorMessage),
    ({"type": "from-a-newer-server", "x": 1}, OtherMessage),
])
def test_stream_messages_parse_by_type(raw, cls):
    message = parse_message(raw)
    assert type(message) is cls
    assert wire.dump_message(message) == raw


def test_a_malformed_known_message_is_refused():
    with pytest.raises(wire.ValidationError):
        parse_message({"type": "end", "status": "exploded"})
    with pytest.raises(wire.ValidationError):
        parse_message({"type": "queued"})


def test_the_services_solution_parts_are_solution_messages():
    from service.stream import solution_parts

    parts = solution_parts(np.ones((2, 9)), np.arange(12.0).reshape(4, 3), part_points=3)
    messages = [parse_message(p) for p in parts]
    assert all(isinstance(m, SolutionMessage) for m in messages)
    assert [len(m.points) for m in messages] == [3, 1] and messages[1].point_offset == 3


# --- the job view -----------------------------------------------------------------------

def test_job_view_keys_are_the_models_fields():
    from service.views import job_view

    record = {"id": "a" * 32, "status": "succeeded", "name": "p.txt", "attempts": 2,
              "created_at": "2026-01-01T00:00:00.000Z",
              "started_at": "2026-01-01T00:00:01.000Z",
              "finished_at": "2026-01-01T00:00:03.500Z",
              "problem": {"num_cameras": 3, "num_points": 7, "num_observations": 19},
              "options": {"max_iterations": 4}, "result_kind": "partial",
              "progress": {"type": "iteration", "iteration": 4, "cost": 2.0},
              "summary": {"type": "summary", "status": "cancelled", "final_cost": 2.0,
                          "iterations": 6, "resumed_from_iteration": 3}}
    view = job_view(record, None)
    assert set(view) == set(JobView.model_fields)
    parsed = JobView.model_validate(view)
    assert parsed.status is JobStatus.SUCCEEDED and parsed.partial
    assert (parsed.resumed_from_iteration, parsed.iterations, parsed.duration_s) == (3, 6, 2.5)
    assert parsed.summary.final_cost == 2.0 and parsed.links.self == f"/v1/jobs/{'a' * 32}"


def test_openapi_names_the_contracts_models():
    from service.app import create_app

    paths = create_app().openapi()["paths"]

    def schema(path: str, method: str, status: str) -> str:
        content = paths[path][method]["responses"][status]["content"]
        return content["application/json"]["schema"]["$ref"].rsplit("/", 1)[-1]

    assert schema("/v1/jobs/{job_id}", "get", "200") == "JobView"
    assert schema("/v1/jobs", "get", "200") == "JobList"
    assert schema("/v1/jobs", "post", "202") == "JobAccepted"
    assert schema("/v1/jobs/{job_id}/cancel", "post", "202") == "CancelReply"
    assert schema("/v1/jobs/{job_id}/restart", "post", "202") == "JobView"
    assert schema("/v1/jobs/{job_id}/events", "get", "200") == "EventList"


# --- the web page -----------------------------------------------------------------------

def exported_constants(text: str) -> dict[str, object]:
    """`export const NAME = <json>;` (or `Object.freeze(<json>)`) lines as a dict."""
    out = {}
    for match in re.finditer(r"^export const (\w+) = (?:Object\.freeze\((.*)\)|(.*));$",
                             text, re.MULTILINE):
        out[match.group(1)] = json.loads(match.group(2) or match.group(3))
    return out


def test_the_web_pages_wire_js_is_current():
    from service.webwire import WIRE_JS, render

    assert WIRE_JS == STATIC / "js" / "wire.js"
    assert WIRE_JS.read_text(encoding="utf-8") == render(), (
        "service/static/js/wire.js is stale: run python -m service.webwire")
    exported = exported_constants(WIRE_JS.read_text(encoding="utf-8"))
    assert exported == {name.upper(): value for name, value in wire.constants().items()}
    assert exported["TERMINAL_STATUSES"] == ["succeeded", "failed", "cancelled"]
    assert [c["key"] for c in exported["ITERATION_COLUMNS"]] == [
        c.key for c in wire.ITERATION_COLUMNS]


def test_the_web_pages_scripts_take_statuses_and_columns_from_wire_js():
    job_js = (STATIC / "js" / "job.js").read_text(encoding="utf-8")
    home_js = (STATIC / "js" / "home.js").read_text(encoding="utf-8")
    assert 'from "./wire.js"' in job_js and 'from "./wire.js"' in home_js
    for text in (job_js, home_js):
        assert '"cancelling"' not in text and '"succeeded", "failed"' not in text
    html = (STATIC / "index.html").read_text(encoding="utf-8")
    assert '<tr id="iterations-head"></tr>' in html and '<tr id="jobs-head"></tr>' in html


@pytest.mark.skipif(shutil.which("node") is None, reason="needs node")
def test_wire_js_imports_in_node_with_the_contracts_values(tmp_path: Path):
    script = ("import(process.argv[1]).then((m) => console.log(JSON.stringify("
              "Object.fromEntries(Object.entries(m)))));")
    out = subprocess.run(["node", "--input-type=module", "-e", script,
                          str(STATIC / "js" / "wire.js")], capture_output=True, text=True,
                         timeout=60, check=True)
    assert json.loads(out.stdout) == {k.upper(): v for k, v in wire.constants().items()}


def test_stream_close_codes_are_the_catalogues():
    from service.stream import CLOSE_NOT_FOUND, CLOSE_TOO_MANY_STREAMS

    assert wire.STREAM_CLOSE_SLUGS == {CLOSE_NOT_FOUND: "job-not-found",
                                       CLOSE_TOO_MANY_STREAMS: "too-many-streams"}
    for code, slug in wire.STREAM_CLOSE_SLUGS.items():
        assert PROBLEM_TYPES[slug].status == code - 4000
