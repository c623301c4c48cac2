"""The client and its CLI end to end against a real `python -m service` (embedded mode: an
in-process worker and queue, no Redis) on a free port, with a real websocket."""

from __future__ import annotations

import io
import json
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from websockets.sync.client import connect as websocket_connect

import client as faisceau
from client.bal import to_bal_bytes

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT / "tests" / "data"
DUBROVNIK = DATA / "fixture-gtsam-dubrovnik-3-7-pre.txt.bz2"
LADYBUG = DATA / "ladybug-problem-49-7776-pre.txt.bz2"
LADYBUG_INITIAL_COST = 8.509125e5
# Tolerances of zero: the solve only stops at max_iterations (or when cancelled).
ENDLESS = {"function_tolerance": 0.0, "gradient_tolerance": 0.0, "parameter_tolerance": 0.0}

pytestmark = [
    pytest.mark.integration,
    pytest.mark.timeout(300),
    pytest.mark.skipif(not (ROOT / "service" / "__main__.py").exists(),
                       reason="python -m service is not built yet (service/__main__.py)"),
]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def server_env(port: int) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("FAISCEAU_")}
    env.update(FAISCEAU_HOST="127.0.0.1", FAISCEAU_PORT=str(port), FAISCEAU_LOG_LEVEL="warning")
    return env


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    """`python -m service` on a free port; yields its base URL and stops it afterwards."""
    port = free_port()
    log_path = tmp_path_factory.mktemp("service") / "service.log"
    with open(log_path, "wb") as log:
        process = subprocess.Popen([sys.executable, "-m", "service"], cwd=ROOT,
                                   env=server_env(port), stdout=log, stderr=subprocess.STDOUT)
    url = f"http://127.0.0.1:{port}"
    try:
        wait_healthy(url, process, log_path)
        yield url
    finally:
        process.terminate()
        try:
            process.wait(timeout=15)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait(timeout=5)


def wait_healthy(url: str, process: subprocess.Popen, log_path: Path) -> None:
    deadline = time.monotonic() + 60
    with faisceau.Client(url, timeout=2) as c:
        while time.monotonic() < deadline:
            if process.poll() is not None:
                pytest.fail(f"python -m service exited ({process.returncode}):\n"
                            f"{log_path.read_text()[-3000:]}")
            try:
                c.health()
                return
            except faisceau.FaisceauError:
                time.sleep(0.2)
    pytest.fail(f"python -m service not healthy in 60 s:\n{log_path.read_text()[-3000:]}")


@pytest.fixture()
def api(server):
    with faisceau.Client(server, timeout=30, reconnect_delay=0.1) as c:
        yield c


def assert_iterations_contiguous(messages: list[dict]) -> list[int]:
    numbers = [m["iteration"] for m in messages if m["type"] == "iteration"]
    assert numbers == list(range(numbers[0], numbers[0] + len(numbers))), numbers
    return numbers


def solution_arrays(messages: list[dict]) -> tuple[np.ndarray, np.ndarray]:
    parts = [m for m in messages if m["type"] == "solution"]
    assert [p["part"] for p in parts] == list(range(parts[0]["parts"]))
    offsets = np.cumsum([0] + [len(p["points"]) for p in parts[:-1]])
    assert [p["point_offset"] for p in parts] == offsets.tolist()
    points = np.concatenate([np.asarray(p["points"], dtype=np.float64) for p in parts])
    return np.asarray(parts[0]["cameras"], dtype=np.float64), points


def test_health_and_info(api):
    assert api.health()["status"] == "ok"
    info = api.info()
    assert info["embedded"] is True
    assert isinstance(info["version"], str) and info["version"]


def test_dubrovnik_submit_wait_stream_and_every_result_format(api, tmp_path):
    job = api.submit(DUBROVNIK, max_iterations=20)
    record = job.wait(progress=False, timeout=120)
    assert record["status"] == "succeeded", record
    assert record["problem"] == {"num_cameras": 3, "num_points": 7, "num_observations": 19}
    summary = record["summary"]
    assert summary["final_cost"] <= summary["initial_cost"]

    messages = list(job.stream())
    kinds = [m["type"] for m in messages]
    assert kinds[-1] == "end" and messages[-1]["status"] == "succeeded"
    numbers = assert_iterations_contiguous(messages)
    assert numbers[0] == 0 and kinds.index("summary") > kinds.index("iteration")
    assert messages[kinds.index("summary")]["final_cost"] == summary["final_cost"]
    cameras, points = solution_arrays(messages)

    result = job.result()
    assert result.cameras.shape == (3, 9) and result.points.shape == (7, 3)
    np.testing.assert_array_equal(result.points, points)
    np.testing.assert_array_equal(result.cameras, cameras)
    assert result.summary["final_cost"] == summary["final_cost"]
    as_json = job.result(format="json")
    np.testing.assert_array_equal(as_json.points, result.points)

    from solver.bal import read_bal  # tests only: check the served BAL text

    refined = read_bal(job.download(tmp_path / "refined.bal"))
    np.testing.assert_array_equal(refined.points, result.points)
    np.testing.assert_array_equal(refined.cameras, result.cameras)
    original = read_bal(DUBROVNIK)
    np.testing.assert_array_equal(refined.observations, original.observations)
    ply = job.download(tmp_path / "cloud.ply").read_text()
    assert ply.startswith("ply\n") and "end_header" in ply
    with np.load(job.download(tmp_path / "solution.npz")) as npz:
        np.testing.assert_array_equal(npz["points"], result.points)
    body = json.loads(job.download(tmp_path / "solution.json").read_text())
    assert body["id"] == job.id and len(body["points"]) == 7


def test_ladybug_problem_object_stream_survives_a_dropped_connection(api):
    from solver.bal import read_bal  # tests only: a real BALProblem to duck-type

    problem = read_bal(LADYBUG)
    dropped = []

    def flaky_connect(url, **kwargs):
        """Close the first connection after three iterations, as a network drop would."""
        ws = websocket_connect(url, **kwargs)
        dropped.append(url)
        if len(dropped) > 1:
            return ws
        real_recv, count = ws.recv, [0]

        def recv(timeout=None):
            if count[0] >= 3:
                ws.close()
            message = real_recv(timeout=timeout)
            count[0] += json.loads(message).get("type") == "iteration"
            return message

        ws.recv = recv
        return ws

    api.ws_connect = flaky_connect
    job = api.submit(problem, max_iterations=8, linear_solver="cholmod")
    messages = list(job.stream())
    numbers = assert_iterations_contiguous(messages)
    assert len(dropped) == 2, dropped
    assert "after=-1&" in dropped[0]
    resumed_after = int(dropped[1].split("after=")[1].split("&")[0])
    assert resumed_after in numbers and resumed_after >= numbers[2]
    assert numbers[0] == 0 and numbers[-1] >= 3
    kinds = [m["type"] for m in messages]
    assert kinds.count("summary") == 1 and kinds[-1] == "end"
    assert messages[-1]["status"] == "succeeded"
    summary = messages[kinds.index("summary")]
    assert summary["initial_cost"] == pytest.approx(LADYBUG_INITIAL_COST, rel=1e-6)
    assert summary["final_cost"] < summary["initial_cost"]
    assert [e["iteration"] for e in job.events()] == numbers
    _, points = solution_arrays(messages)
    assert points.shape == (7776, 3)
    np.testing.assert_array_equal(points, job.result().points)


def test_raw_bytes_upload_and_list(api):
    from solver.bal import read_bal  # tests only

    first = api.submit(DUBROVNIK.read_bytes(), max_iterations=3)
    assert first.wait(progress=False, timeout=120)["status"] == "succeeded"
    second = api.submit(to_bal_bytes(read_bal(DUBROVNIK)), max_iterations=3)
    assert second.wait(progress=False, timeout=120)["status"] == "succeeded"
    np.testing.assert_array_equal(first.result().points, second.result().points)
    page = api.jobs(limit=2)
    assert [j["id"] for j in page["jobs"]] == [second.id, first.id]
    assert page["total"] >= 2 and page["limit"] == 2 and page["offset"] == 0
    assert api.jobs(limit=1, offset=1)["jobs"][0]["id"] == first.id


def test_cancel_running_job_then_delete_it(api):
    job = api.submit(LADYBUG, max_iterations=100_000, **ENDLESS)
    assert job.events(after=-1, wait=30), "no iteration within 30 s"
    reply = job.cancel()
    assert reply["id"] == job.id and reply["status"] in ("cancelling", "cancelled")
    record = job.wait(progress=False, timeout=60)
    assert record["status"] == "cancelled"
    assert list(job.stream())[-1] == {"type": "end", "status": "cancelled"}
    result = job.result()
    assert result.partial and result.points.shape == (7776, 3)
    assert result.summary["final_cost"] <= result.summary["initial_cost"]
    with pytest.raises(faisceau.Conflict, match="already finished"):
        job.cancel()
    assert job.delete()["status"] == "deleted"
    with pytest.raises(faisceau.NotFound):
        job.status()


def test_server_rejections_are_typed(api):
    with pytest.raises(faisceau.InvalidRequest) as empty:
        api.submit(b"")
    assert empty.value.status == 400 and empty.value.detail
    with pytest.raises(faisceau.InvalidRequest):
        api.submit(b"\x89PNG\r\n\x1a\n" + bytes(64))
    with pytest.raises(faisceau.InvalidOptions) as invalid:
        api.submit(DUBROVNIK, max_iterations=-1)
    assert "max_iterations" in str(invalid.value)
    with pytest.raises(faisceau.InvalidOptions) as unknown:
        api.submit(DUBROVNIK, no_such_option=1)
    assert "no_such_option" in str(unknown.value)
    with pytest.raises(faisceau.NotFound):
        api.job("does-not-exist").status()
    with pytest.raises(faisceau.NotFound):
        list(api.job("does-not-exist").stream())
    assert api.health()["status"] == "ok"


def run_cli(server: str, *args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "client", "--url", server, *args], cwd=ROOT,
                          capture_output=True, text=True, timeout=timeout)


def test_cli_end_to_end(server, tmp_path):
    submitted = run_cli(server, "submit", str(DUBROVNIK), "--follow", "--max-iterations", "6",
                        "--option", "linear_solver=cholmod")
    assert submitted.returncode == 0, submitted.stderr
    lines = submitted.stdout.splitlines()
    job_id = lines[0].strip()
    assert lines[1].split()[:3] == ["iter", "cost", "cost_change"]
    assert lines[2].split()[0] == "0"
    assert any(line.startswith("final cost") for line in lines)

    status = run_cli(server, "status", job_id)
    assert status.returncode == 0 and json.loads(status.stdout)["status"] == "succeeded"
    assert json.loads(status.stdout)["options"]["linear_solver"] == "cholmod"

    out = tmp_path / "out.ply"
    fetched = run_cli(server, "result", job_id, "-o", str(out))
    assert fetched.returncode == 0, fetched.stderr
    assert out.read_text().startswith("ply\n")
    npz = tmp_path / "out.npz"
    assert run_cli(server, "result", job_id, "-o", str(npz)).returncode == 0
    with np.load(io.BytesIO(npz.read_bytes())) as arrays:
        assert arrays["points"].shape == (7, 3)

    listed = run_cli(server, "list", "--limit", "50")
    assert listed.returncode == 0 and job_id in listed.stdout

    rejected = run_cli(server, "submit", str(DUBROVNIK), "--option", "bogus_option=1")
    assert rejected.returncode == 2 and "bogus_option" in rejected.stderr
    missing = run_cli(server, "status", "no-such-job")
    assert missing.returncode == 2 and "error:" in missing.stderr

    refused = run_cli(server, "cancel", job_id)
    assert refused.returncode == 2 and "already finished (succeeded)" in refused.stderr
    deleted = run_cli(server, "delete", job_id)
    assert deleted.returncode == 0 and deleted.stdout.split() == [job_id, "deleted"]


def test_cli_follow_of_cancelled_job_exits_1(server):
    with faisceau.Client(server) as c:
        job = c.submit(LADYBUG, max_iterations=100_000, **ENDLESS)
        assert job.events(wait=30)
        job.cancel()
    followed = run_cli(server, "follow", job.id)
    assert followed.returncode == 1
    assert f"job {job.id} cancelled" in followed.stderr
