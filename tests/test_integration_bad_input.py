"""Bad uploads against the real service: each gets a 4xx problem+json naming the fault,
and the service stays healthy; format errors only the worker sees fail the job with the
line number."""

from __future__ import annotations

import bz2
import gzip
import json

import numpy as np
import pytest
from conftest import DUBROVNIK, LADYBUG, accepted_id, submit_multipart, submit_raw, wait_terminal

pytestmark = pytest.mark.integration

TEXT = bz2.decompress(DUBROVNIK.read_bytes())
LINES = TEXT.decode().splitlines()
FIRST_OBSERVATION = next(i for i, line in enumerate(LINES) if i > 0 and line.strip())


def replace_line(index: int, new: str) -> bytes:
    lines = list(LINES)
    lines[index] = new
    return ("\n".join(lines) + "\n").encode()


def last_value_line() -> int:
    return max(i for i, line in enumerate(LINES) if line.strip())


BAD_RAW = {
    "empty body": (b"", 400, "empty"),
    "random bytes": (np.random.default_rng(7).bytes(4000), 400, "BAL"),
    "png": (b"\x89PNG\r\n\x1a\n" + bytes(range(256)) * 4, 400, "binary"),
    "bad header": (b"three cameras\n" + TEXT, 400, "line 1"),
    "truncated": (TEXT[: len(TEXT) // 2], 400, "BAL"),
    "index out of range": (replace_line(FIRST_OBSERVATION, "9 0 -3.8599e+02 3.8712e+02"),
                           400, f"line {FIRST_OBSERVATION + 1}"),
    "nan": (replace_line(last_value_line(), "nan"), 400, f"line {last_value_line() + 1}"),
    # valid BAL as far as it goes (700000 points declared), so only the cap refuses it
    "over the upload cap": (b"1 700000 1\n0 0 1.0 2.0\n" + b"0.5\n" * 1_400_000, 413, "limit"),
    # blank space past what 16 declared values may take
    "bz2 bomb": (bz2.compress(b"1 1 1\n" + b" " * (40 * 1024 * 1024)), 413, "header allows"),
    # blank space within what 3000013 declared values may take, past the decompressed cap
    "gzip bomb": (gzip.compress(b"1 1000000 1\n0 0 1 2\n" + b"\n" * (40 * 1024 * 1024)),
                  413, "decompressed"),
    "one huge token": (gzip.compress(b"1 1 1\n" + b"0" * (40 * 1024 * 1024)), 400, "line 2"),
    "corrupt bz2": (DUBROVNIK.read_bytes()[:-40], 400, "bz2"),
}


def assert_problem(response, status: int, needle: str) -> dict:
    assert response.status_code == status, response.text
    assert response.headers["content-type"] == "application/problem+json"
    body = response.json()
    assert body["type"].startswith("https://faisceau.dev/problems/")
    assert body["status"] == status and body["instance"] == "/v1/jobs"
    assert needle.lower() in body["detail"].lower(), body["detail"]
    return body


@pytest.mark.parametrize("name", list(BAD_RAW))
def test_bad_raw_upload_is_rejected(api, workers, name):
    data, status, needle = BAD_RAW[name]
    body = assert_problem(submit_raw(api, data), status, needle)
    if needle.startswith("line "):
        assert body["line"] == int(needle.split()[1])
    assert api.get("/v1/health").status_code == 200


@pytest.mark.parametrize(("options", "field"), [
    ({"max_iterationz": 5}, "max_iterationz"),
    ({"max_iterations": -3}, "max_iterations"),
    ({"linear_solver": "magic"}, "linear_solver"),
    ({"loss": "huber:-1"}, "loss"),
])
def test_bad_options_are_422_naming_the_field(api, workers, options, field):
    data = DUBROVNIK.read_bytes()
    for response in (submit_multipart(api, data, options), submit_raw(api, data, **options)):
        body = assert_problem(response, 422, field)
        assert [e["field"] for e in body["errors"]] == [field]
    assert api.get("/v1/health").status_code == 200


def test_bad_multipart_and_content_type(api, workers):
    data = DUBROVNIK.read_bytes()
    assert_problem(api.post("/v1/jobs", files={"options": (None, "{}")}), 400, "file")
    assert_problem(api.post("/v1/jobs", files={"file": ("p.bz2", data)},
                            data={"options": "{not json"}), 422, "JSON")
    assert_problem(api.post("/v1/jobs", content=data, headers={"Content-Type": "image/png"}),
                   415, "image/png")
    assert_problem(submit_multipart(api, b""), 400, "empty")
    assert api.get("/v1/health").status_code == 200


def test_worker_only_format_error_fails_job_with_line(api, workers):
    lines = bz2.decompress(LADYBUG.read_bytes()).decode().splitlines()
    bad_line = len(lines) - 3
    lines[bad_line - 1] = "nan"
    data = ("\n".join(lines) + "\n").encode()
    job_id = accepted_id(submit_raw(api, data))
    job = wait_terminal(api, job_id, timeout=60)
    assert job["status"] == "failed"
    assert f"line {bad_line}" in job["error"]
    assert api.get(f"/v1/jobs/{job_id}/result").status_code == 409
    assert json.loads(api.get("/v1/health").text)["status"] == "ok"
