"""The web page's server side, in-process (embedded app under TestClient): the page and its
assets, the options schema it builds its form from, and the 3D view's scene endpoint."""

from __future__ import annotations

import hashlib
import re
from pathlib import Path

import numpy as np
import pytest
from conftest import wait_terminal
from fastapi.testclient import TestClient

from service import create_app
from service.routes_web import STATIC
from solver import SolverOptions, read_bal
from solver.camera import rotation_matrices
from worker.settings import Settings

DUBROVNIK = Path(__file__).parent / "data" / "fixture-gtsam-dubrovnik-3-7-pre.txt.bz2"
RAW = {"Content-Type": "application/octet-stream"}


@pytest.fixture(scope="module")
def client(tmp_path_factory):
    # validate_max_bytes=0: the API checks only the header, so a bad body fails in the worker.
    app = create_app(Settings(redis_url=None, heartbeat_s=0.2, validate_max_bytes=0,
                              data_dir=tmp_path_factory.mktemp("store")))
    with TestClient(app) as client:
        yield client


@pytest.fixture(scope="module")
def solved(client) -> tuple[str, dict]:
    response = client.post("/v1/jobs", content=DUBROVNIK.read_bytes(), headers=RAW,
                           params={"max_iterations": 10})
    assert response.status_code == 202, response.text
    job = wait_terminal(client, response.json()["id"])
    assert job["status"] == "succeeded", job
    return job["id"], job


def test_page_and_every_asset_it_references_are_served(client):
    page = client.get("/")
    assert page.status_code == 200 and page.headers["content-type"].startswith("text/html")
    assert client.get("/jobs/abc").text == page.text
    referenced = set(re.findall(r'(?:href|src)="(/static/[^"]+)"', page.text))
    referenced |= set(re.findall(r'"three": "(/static/[^"]+)"', page.text))
    modules = sorted(STATIC.glob("js/*.js"))
    for module in modules:
        imports = re.findall(r'from "(\./[^"]+|/static/[^"]+)"', module.read_text())
        referenced |= {i if i.startswith("/") else f"/static/js/{i[2:]}" for i in imports}
    assert {"/static/app.css", "/static/js/main.js",
            "/static/vendor/three/three.module.min.js"} <= referenced
    assert len(referenced) >= len(modules) + 2
    for path in sorted(referenced):
        response = client.get(path)
        assert response.status_code == 200, path
        if path.endswith(".js"):
            assert "javascript" in response.headers["content-type"], path
    assert client.get("/static/nope.js").status_code == 404


def test_vendored_library_ships_its_license():
    vendor = STATIC / "vendor" / "three"
    assert "MIT License" in (vendor / "LICENSE").read_text()
    assert "0.160.0" in (vendor / "README.md").read_text()
    pinned = dict(reversed(line.split()) for line in
                  re.findall(r"^[0-9a-f]{64}  \S+$", (vendor / "README.md").read_text(), re.M))
    assert set(pinned) == {"three.module.min.js", "OrbitControls.js", "LICENSE"}
    for name, digest in pinned.items():
        assert hashlib.sha256((vendor / name).read_bytes()).hexdigest() == digest, name


def test_options_schema_is_the_solver_options_model(client):
    response = client.get("/v1/options/schema")
    assert response.status_code == 200
    schema = response.json()
    assert schema == SolverOptions.model_json_schema()
    assert set(schema["properties"]) == set(SolverOptions.model_fields)
    assert schema["additionalProperties"] is False


def check_scene(scene: dict, cameras: np.ndarray, points: np.ndarray, cost: float) -> None:
    assert scene["num_points"] == len(points) and scene["stride"] == 1
    np.testing.assert_allclose(scene["points"], points)
    centres = np.array(scene["cameras"])
    rotations = rotation_matrices(cameras[:, :3])
    # A camera centre C maps to the camera's origin: R C + t = 0.
    np.testing.assert_allclose(np.einsum("nij,nj->ni", rotations, centres) + cameras[:, 3:6],
                               0, atol=1e-9 * np.abs(cameras[:, 3:6]).max())
    # Per-point RMS errors times observation counts give back the solver's cost (sigma 1,
    # trivial loss: cost = 1/2 sum |r|^2).
    problem = read_bal(DUBROVNIK)
    counts = np.bincount(problem.point_index, minlength=len(points))
    errors = np.array(scene["errors_px"])
    assert np.all(errors >= 0)
    assert 0.5 * np.sum(counts * errors**2) == pytest.approx(cost, rel=1e-9)
    assert np.linalg.norm(scene["up"]) == pytest.approx(1.0)


def test_scene_before_is_the_uploaded_problem(client, solved):
    job_id, job = solved
    response = client.get(f"/v1/jobs/{job_id}/scene")
    assert response.status_code == 200
    scene = response.json()
    assert scene["source"] == "initial" and scene["id"] == job_id
    problem = read_bal(DUBROVNIK)
    check_scene(scene, problem.cameras, problem.points, job["summary"]["initial_cost"])


def test_scene_after_is_the_solution(client, solved):
    job_id, job = solved
    scene = client.get(f"/v1/jobs/{job_id}/scene", params={"source": "result"}).json()
    result = client.get(f"/v1/jobs/{job_id}/result").json()
    check_scene(scene, np.array(result["cameras"]), np.array(result["points"]),
                job["summary"]["final_cost"])
    assert job["summary"]["final_cost"] < job["summary"]["initial_cost"]


def test_scene_is_decimated_to_max_points(client, solved):
    job_id, _ = solved
    problem = read_bal(DUBROVNIK)
    scene = client.get(f"/v1/jobs/{job_id}/scene", params={"max_points": 2}).json()
    stride = -(-problem.num_points // 2)
    assert scene["stride"] == stride and len(scene["points"]) <= 2
    np.testing.assert_allclose(scene["points"], problem.points[::stride])
    assert len(scene["errors_px"]) == len(scene["points"])
    assert len(scene["cameras"]) == problem.num_cameras


def test_scene_errors_are_problem_json(client, solved):
    job_id, _ = solved
    missing = client.get("/v1/jobs/nope/scene")
    assert missing.status_code == 404 and "'nope'" in missing.json()["detail"]
    bad = client.get(f"/v1/jobs/{job_id}/scene", params={"source": "later"})
    assert bad.status_code == 422 and bad.json()["errors"][0]["field"] == "source"
    # Complete in layout, so the streaming check passes it; a value that is no number.
    body = b"1 1 1\n0 0 x1.0 2.0\n" + b"1\n" * 12
    response = client.post("/v1/jobs", content=body, headers=RAW)
    assert response.status_code == 202, response.text
    failed = wait_terminal(client, response.json()["id"])
    assert failed["status"] == "failed"
    for source in ("initial", "result"):
        body = client.get(f"/v1/jobs/{failed['id']}/scene", params={"source": source})
        assert body.status_code == 409
        assert body.headers["content-type"] == "application/problem+json"
    initial = client.get(f"/v1/jobs/{failed['id']}/scene").json()
    assert "invalid BAL file" in initial["detail"] and "line" in initial["detail"]
