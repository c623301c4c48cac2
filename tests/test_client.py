"""Unit tests of the client: error mapping, uploads, results, BAL text, stream reconnects,
CLI parsing. HTTP goes to an httpx.MockTransport, the websocket to a scripted fake."""

from __future__ import annotations

import bz2
import io
import json
import subprocess
import sys
from types import SimpleNamespace

import httpx
import numpy as np
import pytest
from websockets.exceptions import ConnectionClosedError, ConnectionClosedOK, InvalidStatus
from websockets.frames import Close

import client as faisceau
from client import cli
from client.bal import to_bal_bytes
from client.errors import error_from_problem
from client.models import format_from_suffix
from client.stream import stream_url
from client.table import iteration_header, iteration_row, job_rows, summary_lines

JOB = "0f1e2d3c"


def problem_json(status: int, detail: str, **extras) -> httpx.Response:
    body = {"type": f"https://faisceau.dev/problems/e{status}", "title": f"T{status}",
            "status": status, "detail": detail, "instance": "/v1/jobs", **extras}
    return httpx.Response(status, json=body, headers={"content-type": "application/problem+json"})


def make_client(handler, **kwargs) -> faisceau.Client:
    return faisceau.Client("http://faisceau.test", transport=httpx.MockTransport(handler),
                           **kwargs)


# --- error mapping -----------------------------------------------------------------

@pytest.mark.parametrize(("status", "cls"), [
    (400, faisceau.InvalidRequest), (401, faisceau.Unauthorized), (403, faisceau.Unauthorized),
    (404, faisceau.NotFound), (409, faisceau.Conflict), (413, faisceau.PayloadTooLarge),
    (415, faisceau.UnsupportedMediaType), (422, faisceau.InvalidOptions),
    (429, faisceau.RateLimited), (500, faisceau.ServerError),
    (503, faisceau.ServerUnavailable),
])
def test_problem_json_maps_to_typed_error(status, cls):
    c = make_client(lambda request: problem_json(status, f"sentence {status}"))
    with pytest.raises(cls) as info:
        c.job(JOB).status()
    err = info.value
    assert type(err) is cls
    assert (err.status, err.title, err.detail) == (status, f"T{status}", f"sentence {status}")
    assert err.type == f"https://faisceau.dev/problems/e{status}"
    assert str(err) == f"{status} T{status}: sentence {status}"
    assert isinstance(err, faisceau.FaisceauError)


def test_error_carries_extras_line_and_field_errors():
    errors = [{"field": "max_iterations", "message": "must be >= 0"}]
    c = make_client(lambda request: problem_json(422, "invalid options", errors=errors))
    with pytest.raises(faisceau.InvalidOptions) as info:
        c.submit(b"1 1 1\n")
    assert info.value.errors == errors
    assert "max_iterations: must be >= 0" in str(info.value)
    assert info.value.problem["errors"] == errors
    bad = error_from_problem({"status": 400, "title": "Bad BAL", "detail": "x", "line": 7})
    assert isinstance(bad, faisceau.InvalidRequest) and bad.line == 7


def test_non_problem_error_bodies_keep_the_server_text():
    c = make_client(lambda request: httpx.Response(502, text="<html>bad gateway</html>"))
    with pytest.raises(faisceau.ServerUnavailable, match="bad gateway"):
        c.health()
    fastapi_default = make_client(lambda request: httpx.Response(404, json={"detail": "Nope"}))
    with pytest.raises(faisceau.NotFound, match="Nope"):
        fastapi_default.info()


def test_rate_limited_exposes_retry_after():
    def handler(request):
        response = problem_json(429, "slow down")
        response.headers["Retry-After"] = "3"
        return response
    with pytest.raises(faisceau.RateLimited) as info:
        make_client(handler).jobs()
    assert info.value.retry_after == 3.0


def test_unreachable_server_is_server_unavailable():
    def handler(request):
        raise httpx.ConnectError("connection refused", request=request)
    with pytest.raises(faisceau.ServerUnavailable, match="connection refused"):
        make_client(handler).health()


# --- requests ----------------------------------------------------------------------

def accepted(job_id: str = JOB) -> httpx.Response:
    links = {k: f"/v1/jobs/{job_id}{s}" for k, s in
             [("self", ""), ("events", "/events"), ("stream", "/stream"), ("result", "/result")]}
    return httpx.Response(202, json={"id": job_id, "status": "queued", "links": links},
                          headers={"Location": f"/v1/jobs/{job_id}"})


def multipart_parts(request: httpx.Request) -> dict[str, bytes]:
    """name -> content of a multipart/form-data request body."""
    boundary = request.headers["content-type"].split("boundary=")[1].encode()
    parts = {}
    for chunk in request.read().split(b"--" + boundary)[1:-1]:
        head, _, body = chunk.partition(b"\r\n\r\n")
        name = head.split(b'name="')[1].split(b'"')[0].decode()
        parts[name] = body[:-2]
    return parts


def test_submit_path_sends_file_options_and_key(tmp_path):
    payload = bz2.compress(b"1 1 1\n0 0 1.5 2.5\n" + b"0\n" * 12)
    path = tmp_path / "p.txt.bz2"
    path.write_bytes(payload)
    seen = {}

    def handler(request):
        seen.update(method=request.method, path=request.url.path,
                    auth=request.headers.get("authorization"), parts=multipart_parts(request))
        return accepted()

    job = make_client(handler, api_key="s3cret").submit(
        path, linear_solver="pcg", max_iterations=np.int64(7))
    assert job.id == JOB and job.submitted["status"] == "queued"
    assert (seen["method"], seen["path"], seen["auth"]) == ("POST", "/v1/jobs", "Bearer s3cret")
    assert seen["parts"]["file"] == payload
    assert json.loads(seen["parts"]["options"]) == {"linear_solver": "pcg", "max_iterations": 7}


def test_submit_without_options_or_key_sends_neither():
    seen = {}

    def handler(request):
        seen.update(auth=request.headers.get("authorization"), parts=multipart_parts(request))
        return accepted()

    make_client(handler, api_key="").submit(b"1 1 1\n")
    assert seen["auth"] is None
    assert set(seen["parts"]) == {"file"}


def test_submit_rejects_unknown_sources():
    with pytest.raises(TypeError, match="problem-like"):
        make_client(lambda r: accepted()).submit(12345)


def test_env_supplies_url_and_key(monkeypatch):
    monkeypatch.setenv("FAISCEAU_URL", "http://example.test:9000/")
    monkeypatch.setenv("FAISCEAU_API_KEY", "k")
    c = faisceau.Client()
    assert c.base_url == "http://example.test:9000"
    assert c.auth_headers == {"Authorization": "Bearer k"}
    c.close()


def test_events_passes_after_and_wait():
    seen = {}

    def handler(request):
        seen.update(request.url.params)
        return httpx.Response(200, json={"id": JOB, "status": "running",
                                         "events": [{"type": "iteration", "iteration": 4}]})
    events = make_client(handler).job(JOB).events(after=3, wait=2)
    assert seen == {"after": "3", "wait": "2"}
    assert [e["iteration"] for e in events] == [4]


def npz_payload(cameras, points) -> bytes:
    buffer = io.BytesIO()
    np.savez(buffer, cameras=cameras, points=points)
    return buffer.getvalue()


def test_result_npz_and_json_give_arrays_and_summary():
    cams, pts = np.arange(18.0).reshape(2, 9), np.arange(9.0).reshape(3, 3) / 7
    summary = {"type": "summary", "final_cost": 1.25}

    def handler(request):
        if request.url.path.endswith("/result"):
            if request.url.params["format"] == "npz":
                return httpx.Response(200, content=npz_payload(cams, pts))
            return httpx.Response(200, json={"id": JOB, "cameras": cams.tolist(),
                                             "points": pts.tolist(), "summary": summary})
        return httpx.Response(200, json={"id": JOB, "status": "succeeded", "summary": summary})

    job = make_client(handler).job(JOB)
    for fmt in ("npz", "json"):
        result = job.result(format=fmt)
        np.testing.assert_array_equal(result.cameras, cams)
        np.testing.assert_array_equal(result.points, pts)
        assert result.summary == summary and result.id == JOB


def test_download_picks_format_from_suffix_and_leaves_nothing_on_conflict(tmp_path):
    asked = []

    def handler(request):
        asked.append(request.url.params["format"])
        if request.url.params["format"] == "bal":
            return problem_json(409, "job is still running")
        return httpx.Response(200, content=b"ply\n...")

    job = make_client(handler).job(JOB)
    out = job.download(tmp_path / "cloud.ply")
    assert out.read_bytes() == b"ply\n..." and asked == ["ply"]
    with pytest.raises(faisceau.Conflict, match="still running"):
        job.download(tmp_path / "refined.bal")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cloud.ply"]
    with pytest.raises(ValueError, match="result format"):
        job.download(tmp_path / "x.xyz")


def test_cancel_delete_and_restart_are_separate_requests():
    seen = []
    replies = iter([httpx.Response(202, json={"id": JOB, "status": "cancelling"}),
                    httpx.Response(409, json={"status": 409, "detail": "already finished"}),
                    httpx.Response(204),
                    httpx.Response(202, json={"id": "f" * 32, "status": "queued"})])

    def handler(request: httpx.Request) -> httpx.Response:
        seen.append((request.method, request.url.path, request.url.query.decode(),
                     request.content.decode()))
        return next(replies)

    job = make_client(handler).job(JOB)
    assert job.cancel()["status"] == "cancelling"
    with pytest.raises(faisceau.Conflict, match="already finished"):
        job.cancel()
    assert job.delete() == {"id": JOB, "status": "deleted"}
    again = job.restart(name="again", max_iterations=3)
    assert again.id == "f" * 32 and again.submitted["status"] == "queued"
    base = f"/v1/jobs/{JOB}"
    assert seen == [("POST", base + "/cancel", "", ""), ("POST", base + "/cancel", "", ""),
                    ("DELETE", base, "", ""),
                    ("POST", base + "/restart", "name=again", '{"max_iterations": 3}')]


def test_format_from_suffix():
    assert [format_from_suffix(n) for n in ("a.PLY", "b.bal", "c.txt", "d.npz", "e.json")] == [
        "ply", "bal", "bal", "npz", "json"]


# --- BAL serialization ---------------------------------------------------------------

def random_problem(seed: int = 0, ncam: int = 3, npts: int = 5, nobs: int = 11):
    rng = np.random.default_rng(seed)
    return SimpleNamespace(
        cameras=rng.normal(size=(ncam, 9)) * 10.0 ** rng.integers(-8, 8, size=(ncam, 9)),
        points=rng.normal(size=(npts, 3)) / 3.0,
        camera_index=rng.integers(0, ncam, size=nobs),
        point_index=rng.integers(0, npts, size=nobs),
        observations=rng.normal(size=(nobs, 2)) * 1e3,
    )


def parse_bal(text: bytes):
    """A minimal independent BAL reader for the round trip."""
    tokens = text.split()
    ncam, npts, nobs = (int(t) for t in tokens[:3])
    obs = np.array(tokens[3:3 + 4 * nobs], dtype=np.float64).reshape(nobs, 4)
    rest = np.array(tokens[3 + 4 * nobs:], dtype=np.float64)
    assert len(rest) == 9 * ncam + 3 * npts
    return obs, rest[:9 * ncam].reshape(ncam, 9), rest[9 * ncam:].reshape(npts, 3)


def test_bal_text_round_trips_every_double_exactly():
    problem = random_problem()
    text = to_bal_bytes(problem)
    assert text.splitlines()[0] == b"3 5 11"
    assert text.splitlines()[1].split()[:2] == [str(problem.camera_index[0]).encode(),
                                              str(problem.point_index[0]).encode()]
    obs, cams, pts = parse_bal(text)
    np.testing.assert_array_equal(obs[:, 0], problem.camera_index)
    np.testing.assert_array_equal(obs[:, 1], problem.point_index)
    np.testing.assert_array_equal(obs[:, 2:], problem.observations)
    np.testing.assert_array_equal(cams, problem.cameras)
    np.testing.assert_array_equal(pts, problem.points)


def test_bal_text_round_trips_through_solver_read_bal(tmp_path):
    bal = pytest.importorskip("solver.bal", reason="solver.bal not built yet")
    problem = random_problem(seed=3)
    path = tmp_path / "p.txt"
    path.write_bytes(to_bal_bytes(problem))
    back = bal.read_bal(path)
    for name in ("cameras", "points", "camera_index", "point_index", "observations"):
        np.testing.assert_array_equal(np.asarray(getattr(back, name)).reshape(
            np.shape(getattr(problem, name))), getattr(problem, name))


def test_bal_rejects_mismatched_observation_arrays():
    problem = random_problem()
    problem.point_index = problem.point_index[:-1]
    with pytest.raises(ValueError, match="same length"):
        to_bal_bytes(problem)


def test_submit_problem_like_uploads_its_bal_text():
    problem = random_problem(seed=5)
    seen = {}

    def handler(request):
        seen.update(multipart_parts(request))
        return accepted()

    make_client(handler).submit(problem)
    assert seen["file"] == to_bal_bytes(problem)


# --- websocket stream ---------------------------------------------------------------

def it(i: int) -> dict:
    return {"type": "iteration", "iteration": i, "cost": 100.0 / (i + 1)}


SUMMARY = {"type": "summary", "status": "function_tolerance", "final_cost": 25.0}
END = {"type": "end", "status": "succeeded"}


def sol(part: int) -> dict:
    return {"type": "solution", "part": part, "parts": 2, "point_offset": part,
            "points": [[0.0, 0.0, float(part)]], "cameras": [[0.0] * 9] if part == 0 else []}


def dropped() -> ConnectionClosedError:
    return ConnectionClosedError(None, None)


class FakeWebSocket:
    """Plays a script: dicts are sent as JSON text, exceptions are raised."""

    def __init__(self, script):
        self.script = list(script)
        self.closed = False

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.closed = True

    def recv(self, timeout=None):
        item = self.script.pop(0)
        if isinstance(item, BaseException):
            raise item
        return json.dumps(item)


class FakeConnect:
    """A `websockets.sync.client.connect` stand-in handing out one script per call."""

    def __init__(self, *scripts):
        self.scripts = list(scripts)
        self.urls: list[str] = []
        self.headers: list[dict] = []
        self.sockets: list[FakeWebSocket] = []

    def __call__(self, url, additional_headers=None, **kwargs):
        self.urls.append(url)
        self.headers.append(additional_headers)
        item = self.scripts.pop(0)
        if isinstance(item, BaseException):
            raise item
        self.sockets.append(FakeWebSocket(item))
        return self.sockets[-1]


def stream_client(fake: FakeConnect, **kwargs) -> faisceau.Client:
    return faisceau.Client("http://faisceau.test:8000", ws_connect=fake, reconnect_delay=0,
                           transport=httpx.MockTransport(lambda r: httpx.Response(500)),
                           **kwargs)


def test_stream_reconnects_with_after_and_drops_replays():
    fake = FakeConnect(
        [it(0), it(1), it(2), dropped()],
        [it(2), it(3), SUMMARY, sol(0), ConnectionClosedOK(None, None)],
        OSError("connection refused"),
        [SUMMARY, sol(0), sol(1), END],
    )
    messages = list(stream_client(fake, api_key="k").job(JOB).stream())
    kinds = [(m["type"], m.get("iteration", m.get("part"))) for m in messages]
    assert kinds == [("iteration", 0), ("iteration", 1), ("iteration", 2), ("iteration", 3),
                     ("summary", None), ("solution", 0), ("solution", 1), ("end", None)]
    afters = [url.split("after=")[1].split("&")[0] for url in fake.urls]
    assert afters == ["-1", "2", "3", "3"]
    assert fake.headers[0] == {"Authorization": "Bearer k"}
    assert all(ws.closed for ws in fake.sockets)


def test_stream_passes_points_every_and_dedups_points():
    points = {"type": "points", "iteration": 2, "points": [[1.0, 2.0, 3.0]]}
    fake = FakeConnect([it(2), points, dropped()], [points, it(3), END])
    messages = list(stream_client(fake).job(JOB).stream(after=1, points_every=2))
    assert [m["type"] for m in messages] == ["iteration", "points", "iteration", "end"]
    assert fake.urls[0] == f"ws://faisceau.test:8000/v1/jobs/{JOB}/stream?after=1&points_every=2"


def test_stream_unknown_job_raises_not_found():
    fake = FakeConnect([{"type": "error", "detail": f"no job {JOB}"},
                        ConnectionClosedError(Close(4404, "not found"), None)])
    with pytest.raises(faisceau.NotFound, match=f"no job {JOB}"):
        list(stream_client(fake).job(JOB).stream())
    closed = FakeConnect([ConnectionClosedError(Close(4404, "not found"), None)])
    with pytest.raises(faisceau.NotFound):
        list(stream_client(closed).job(JOB).stream())


def test_stream_application_close_codes_map_to_http_errors():
    refused = FakeConnect([ConnectionClosedError(Close(4401, "no key"), None)])
    with pytest.raises(faisceau.Unauthorized) as info:
        list(stream_client(refused).job(JOB).stream())
    assert info.value.status == 401
    detail_then_drop = FakeConnect([{"type": "error", "detail": "stream limit reached"},
                                    dropped()])
    with pytest.raises(faisceau.FaisceauError, match="stream limit reached"):
        list(stream_client(detail_then_drop).job(JOB).stream())
    assert len(detail_then_drop.urls) == 1


def test_stream_gives_up_after_max_reconnects():
    fake = FakeConnect(*[OSError("refused")] * 4)
    with pytest.raises(faisceau.ServerUnavailable, match="after 3 attempts"):
        list(stream_client(fake, max_reconnects=3).job(JOB).stream())
    assert len(fake.urls) == 4


def test_stream_handshake_refusal_maps_status():
    refusal = InvalidStatus(SimpleNamespace(status_code=401))
    with pytest.raises(faisceau.Unauthorized):
        list(stream_client(FakeConnect(refusal)).job(JOB).stream())
    gateway = FakeConnect(InvalidStatus(SimpleNamespace(status_code=502)), [it(0), END])
    assert [m["type"] for m in stream_client(gateway).job(JOB).stream()] == ["iteration", "end"]


def test_wait_times_out_and_reports_progress(capsys):
    fake = FakeConnect([it(0), it(1), TimeoutError()])
    with pytest.raises(faisceau.WaitTimeout):
        stream_client(fake).job(JOB).wait(progress=True, timeout=5)
    err = capsys.readouterr().err
    assert "\rjob 0f1e2d3c, iteration 1, cost 5.000000e+01, elapsed" in err
    assert err.endswith("\n")


def test_wait_returns_the_terminal_record():
    statuses = iter(["running", "succeeded"])

    def handler(request):
        return httpx.Response(200, json={"id": JOB, "status": next(statuses)})

    c = faisceau.Client("http://faisceau.test", transport=httpx.MockTransport(handler),
                        ws_connect=FakeConnect([it(0), SUMMARY, END]), reconnect_delay=0)
    assert c.job(JOB).wait(progress=False)["status"] == "succeeded"


def test_stream_url_schemes():
    assert stream_url("https://h/api/", "j", 3, 0) == "wss://h/api/v1/jobs/j/stream?after=3&points_every=0"


# --- CLI --------------------------------------------------------------------------------

def test_cli_parses_flags_and_option_pairs():
    args = cli.build_parser().parse_args(
        ["submit", "f.bal", "--linear-solver", "pcg", "--max-iterations", "9",
         "-O", "jacobi_scaling=false", "--option", "loss=huber:1", "-O", "eta=0.25"])
    assert cli.parse_options(args) == {"linear_solver": "pcg", "max_iterations": 9,
                                       "jacobi_scaling": False, "loss": "huber:1", "eta": 0.25}
    bad = cli.build_parser().parse_args(["submit", "f.bal", "-O", "novalue"])
    with pytest.raises(ValueError, match="KEY=VALUE"):
        cli.parse_options(bad)


def test_cli_usage_errors_exit_2(capsys, tmp_path):
    assert cli.main(["bogus"]) == 2
    assert cli.main(["result", JOB, "-o", str(tmp_path / "out.xyz"),
                     "--url", "http://127.0.0.1:9"]) == 2
    assert "cannot tell the result format" in capsys.readouterr().err


def test_cli_rejected_request_exits_2_with_detail(monkeypatch, capsys, tmp_path):
    errors = [{"field": "max_iterations", "message": "Input should be >= 0"}]
    transport = httpx.MockTransport(lambda r: problem_json(422, "Invalid options.",
                                                           errors=errors))
    monkeypatch.setattr(cli, "Client", lambda *a, **k: faisceau.Client(
        "http://faisceau.test", transport=transport))
    path = tmp_path / "p.txt"
    path.write_bytes(b"1 1 1\n")
    assert cli.main(["submit", str(path), "--max-iterations", "-1"]) == 2
    err = capsys.readouterr().err
    assert "Invalid options." in err and "max_iterations: Input should be >= 0" in err


def test_cli_follow_prints_table_and_fails_on_failed_job(monkeypatch, capsys):
    fake = FakeConnect([it(0) | FULL, it(1) | FULL, {"type": "end", "status": "failed",
                                                     "error": "line 3: bad number"}])
    monkeypatch.setattr(cli, "Client", lambda *a, **k: stream_client(fake))
    assert cli.main(["follow", JOB]) == 1
    captured = capsys.readouterr()
    lines = captured.out.splitlines()
    assert lines[0] == iteration_header() and len(lines) == 3
    assert lines[2].split()[:2] == ["1", "5.000000e+01"]
    assert f"job {JOB} failed: line 3: bad number" in captured.err


FULL = {"cost_change": 1.5, "gradient_max_norm": 2.0, "step_norm": 3.0,
        "trust_region_radius": 1e4, "step_accepted": True, "linear_solver_iterations": 2,
        "iteration_time_s": 0.01, "wall_time_s": 0.5}


def test_table_row_columns_align_with_header():
    row = iteration_row(it(7) | FULL)
    assert len(row) == len(iteration_header())
    assert row.split() == ["7", "1.250000e+01", "1.50e+00", "2.00e+00", "3.00e+00",
                           "1.00e+04", "yes", "2", "1.00e-02", "5.00e-01"]
    lines = summary_lines({"status": "function_tolerance", "final_cost": 13344.24,
                           "iterations": 12})
    assert [line.split()[-1] for line in lines] == ["function_tolerance", "1.334424e+04", "12"]


def test_job_rows_show_name_status_size_cost_iterations_and_duration():
    rows = job_rows([
        {"id": "abc", "name": "ladybug-49.txt.bz2", "status": "succeeded",
         "problem": {"num_cameras": 49, "num_points": 7776, "num_observations": 31843},
         "final_cost": 13344.24, "iterations": 12, "duration_s": 75.5, "partial": False},
        {"id": "def", "name": "a" * 30, "status": "cancelled", "partial": True,
         "problem": {"num_cameras": 3, "num_points": 7, "num_observations": 19},
         "final_cost": 1.5, "iterations": 4, "duration_s": 3.25},
        {"id": "ghi", "name": None, "status": "queued", "problem": None}])
    assert rows[0].split() == ["id", "name", "status", "cameras/points/obs", "final_cost",
                               "iterations", "duration"]
    assert rows[1].split() == ["abc", "ladybug-49.txt.bz2", "succeeded", "49/7776/31843",
                               "1.334424e+04", "12", "1", "min", "15", "s"]
    assert rows[2].split() == ["def", "a" * 23 + "…", "cancelled/partial", "3/7/19",
                               "1.500000e+00", "4", "3.2", "s"]
    assert rows[3].split() == ["ghi", "-", "queued", "?/?/?", "-", "-", "-"]
    column = rows[0].index("final_cost")
    assert rows[1].index("1.334424e+04") == rows[2].index("1.500000e+00") == column


def test_client_imports_none_of_the_server_packages():
    code = ("import sys, client, client.cli; "
            "print(sorted({m.split('.')[0] for m in sys.modules} & "
            "{'solver', 'worker', 'service', 'sksparse', 'pyopencl', 'scipy', 'rq', 'fastapi'}))")
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=60)
    assert run.returncode == 0, run.stderr
    assert run.stdout.strip() == "[]"
