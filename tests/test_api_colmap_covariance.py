"""COLMAP models and the covariance through the API, with real processes (redis-server,
`python -m service`, two `python -m worker`): zipped COLMAP uploads raw and multipart,
their results as COLMAP zips and BAL, zip bombs and bad lines refused at upload, and
`options.covariance` with a fixed and a free gauge."""

from __future__ import annotations

import io
import zipfile

import numpy as np
import pytest
from conftest import (
    DUBROVNIK,
    LADYBUG,
    accepted_id,
    bal_cost,
    submit_multipart,
    wait_terminal,
)

import solver
from client import Client
from client.errors import NotFound
from solver.colmap import read_problem_zip
from solver.colmap_convert import bal_to_colmap
from solver.colmap_format import model_bytes

pytestmark = pytest.mark.integration

OPTIONS = {"max_iterations": 10}


@pytest.fixture(scope="module")
def ladybug():
    return solver.read_bal(LADYBUG)


@pytest.fixture(scope="module")
def ladybug_zip(ladybug) -> bytes:
    """Ladybug 49-7776 as a COLMAP text model in sparse/0/ of a .zip, by solver's writer."""
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w", compression=zipfile.ZIP_DEFLATED) as archive:
        for kind, data in model_bytes(bal_to_colmap(ladybug), "text").items():
            archive.writestr(f"sparse/0/{kind}.txt", data)
    return buffer.getvalue()


@pytest.fixture(scope="module")
def ladybug_solved(ladybug_zip):
    """The library's solve of the same model, with the same options."""
    return solver.solve(read_problem_zip(ladybug_zip)[0], solver.SolverOptions(**OPTIONS))


def problem_body(response, status: int, slug: str) -> dict:
    assert response.status_code == status, response.text
    assert response.headers["content-type"] == "application/problem+json"
    body = response.json()
    assert body["type"].endswith("/" + slug), body
    return body


def succeeded(api, job_id: str) -> dict:
    job = wait_terminal(api, job_id)
    assert job["status"] == "succeeded", job["error"]
    return job


def download(api, job_id: str, fmt: str, media_type: str, filename: str) -> bytes:
    response = api.get(f"/v1/jobs/{job_id}/result", params={"format": fmt})
    assert response.status_code == 200, response.text
    assert response.headers["content-type"] == media_type
    assert response.headers["content-disposition"] == f'attachment; filename="{filename}"'
    return response.content


def model_cost(data: bytes) -> float:
    """The BAL cost of a COLMAP model zip at its own parameters."""
    problem = read_problem_zip(data)[0]
    return bal_cost(problem, problem.cameras, problem.points)


@pytest.mark.parametrize("how", ["raw", "multipart"])
def test_a_colmap_zip_solves_as_the_library_does(api, workers, ladybug_zip, ladybug_solved,
                                                 how):
    if how == "raw":
        response = api.post("/v1/jobs", content=ladybug_zip, params=OPTIONS,
                            headers={"Content-Type": "application/zip"})
    else:
        response = submit_multipart(api, ladybug_zip, OPTIONS, filename="ladybug.zip")
    job_id = accepted_id(response)
    job = succeeded(api, job_id)
    assert job["problem"] == {"num_cameras": 49, "num_points": 7776,
                              "num_observations": 31843, "format": "colmap-text"}
    expected = ladybug_solved.final_cost
    assert job["summary"]["final_cost"] == pytest.approx(expected, rel=1e-9)
    text = download(api, job_id, "colmap-text", "application/zip", f"{job_id}-colmap-text.zip")
    with zipfile.ZipFile(io.BytesIO(text)) as archive:
        assert sorted(archive.namelist()) == ["cameras.txt", "images.txt", "points3D.txt"]
    assert model_cost(text) == pytest.approx(expected, rel=1e-9)
    binary = download(api, job_id, "colmap-bin", "application/zip", f"{job_id}-colmap-bin.zip")
    assert model_cost(binary) == pytest.approx(expected, rel=1e-9)
    refined = solver.read_bal(download(api, job_id, "bal", "text/plain; charset=utf-8",
                                        f"{job_id}.bal.txt"))
    assert bal_cost(refined, refined.cameras, refined.points) == pytest.approx(expected,
                                                                              rel=1e-9)


def test_a_bal_job_downloads_as_a_colmap_model(api, workers):
    problem = solver.read_bal(DUBROVNIK)
    job_id = accepted_id(submit_multipart(api, DUBROVNIK.read_bytes(), {"max_iterations": 5}))
    job = succeeded(api, job_id)
    data = download(api, job_id, "colmap-text", "application/zip", f"{job_id}-colmap-text.zip")
    back = read_problem_zip(data)[0]
    assert back.num_observations == problem.num_observations
    assert model_cost(data) == pytest.approx(job["summary"]["final_cost"], rel=1e-9)


def test_a_zip_bomb_is_400_and_the_service_keeps_serving(api, workers):
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w", compression=zipfile.ZIP_DEFLATED) as archive:
        archive.writestr("cameras.txt", b"")
        archive.writestr("images.txt", b"")
        archive.writestr("points3D.txt", b"0" * (1 << 30))
    assert len(buffer.getvalue()) < 2 << 20
    body = problem_body(api.post("/v1/jobs", content=buffer.getvalue(),
                                 headers={"Content-Type": "application/octet-stream"}),
                        400, "zip-bomb")
    assert body["file"] == "points3D.txt" and "zip bomb" in body["detail"], body
    assert api.get("/v1/health").status_code == 200
    job_id = accepted_id(submit_multipart(api, DUBROVNIK.read_bytes(), {"max_iterations": 2}))
    succeeded(api, job_id)


def test_a_bad_line_is_400_naming_the_file_in_the_zip_and_the_line(api, workers):
    files = model_bytes(bal_to_colmap(solver.read_bal(DUBROVNIK)), "text")
    lines = files["images"].decode().splitlines(keepends=True)
    number = next(i for i, line in enumerate(lines, 1) if not line.startswith("#"))
    lines[number - 1] = lines[number - 1].replace(" ", " x", 1)
    files["images"] = "".join(lines).encode()
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w") as archive:
        for kind, data in files.items():
            archive.writestr(f"model/{kind}.txt", data)
    body = problem_body(submit_multipart(api, buffer.getvalue(), filename="model.zip"), 400,
                        "colmap-format")
    assert (body["file"], body["line"]) == ("model/images.txt", number), body
    assert f"model/images.txt line {number}: " in body["detail"], body
    assert api.get("/v1/health").status_code == 200


def _zip_with_sigmas(files: dict[str, bytes], sigmas: str) -> bytes:
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w") as archive:
        for kind, data in files.items():
            archive.writestr(f"model/{kind}.txt", data)
        archive.writestr("model/observation_sigmas.txt", sigmas)
    return buffer.getvalue()


def test_a_sigma_side_file_in_the_zip_weighs_the_observations_it_names(api, workers):
    """Sigmas from model/observation_sigmas.txt; the observations it omits take the job's
    observation_sigma_px, as on the command line."""
    files = model_bytes(bal_to_colmap(solver.read_bal(DUBROVNIK)), "text")
    plain = _zip_with_sigmas(files, "")
    keypoints = read_problem_zip(plain)[1].keypoints
    lines = [f"{image} {idx} 25.0" for image, idx in keypoints[::2].tolist()]
    data = _zip_with_sigmas(files, "# IMAGE_ID POINT2D_IDX SIGMA_PX\n" + "\n".join(lines))
    options = {"max_iterations": 5, "observation_sigma_px": 2.0}
    job = succeeded(api, accepted_id(submit_multipart(api, data, options,
                                                      filename="model.zip")))
    problem = read_problem_zip(data, observation_sigma_px=2.0)[0]
    assert sorted(set(problem.observation_sigma.tolist())) == [2.0, 25.0]
    expected = solver.solve(problem, solver.SolverOptions(**options)).final_cost
    assert job["summary"]["final_cost"] == pytest.approx(expected, rel=1e-9)
    unweighted = solver.solve(read_problem_zip(plain)[0], solver.SolverOptions(**options))
    assert abs(unweighted.final_cost - expected) > 1e-3 * expected


def test_a_bad_sigma_side_file_line_is_400_naming_it(api, workers):
    files = model_bytes(bal_to_colmap(solver.read_bal(DUBROVNIK)), "text")
    data = _zip_with_sigmas(files, "# comment\n1 0 -3\n")
    body = problem_body(submit_multipart(api, data, filename="model.zip"), 400,
                        "colmap-format")
    assert (body["file"], body["line"]) == ("model/observation_sigmas.txt", 2), body
    assert "positive" in body["detail"], body
    assert api.get("/v1/health").status_code == 200


def test_covariance_with_two_cameras_fixed_is_the_librarys(api, workers, ladybug):
    options = {"max_iterations": 5, "covariance": True, "fixed_cameras": [0, 1]}
    job_id = accepted_id(submit_multipart(api, LADYBUG.read_bytes(), options))
    job = succeeded(api, job_id)
    expected = solver.solve(ladybug, solver.SolverOptions(**options))
    data = download(api, job_id, "covariance", "application/octet-stream",
                    f"{job_id}-covariance.npz")
    with np.load(io.BytesIO(data)) as npz:
        np.testing.assert_allclose(npz["cameras"], expected.covariance.cameras, rtol=1e-9,
                                   atol=1e-300)
        np.testing.assert_allclose(npz["points"], expected.covariance.points, rtol=1e-9,
                                   atol=1e-300)
        assert not npz["cameras"][:2].any()
        expected_npz = {key: npz[key] for key in npz.files}
    result = api.get(f"/v1/jobs/{job_id}/result", params={"format": "json"}).json()
    np.testing.assert_allclose(result["camera_std"], expected.covariance.camera_std(),
                               rtol=1e-9)
    np.testing.assert_allclose(result["point_std"], expected.covariance.point_std(),
                               rtol=1e-9)
    assert np.shape(result["camera_std"]) == (49, 9)
    assert np.shape(result["point_std"]) == (7776, 3)
    assert result["variance_factor"] == pytest.approx(expected.variance_factor, rel=1e-9)
    assert job["summary"]["covariance_info"]["method"] == "schur-dense"
    with Client(str(api.base_url)) as client:
        arrays = client.job(job_id).covariance()
    np.testing.assert_array_equal(arrays["cameras"], expected_npz["cameras"])
    np.testing.assert_array_equal(arrays["points"], expected_npz["points"])
    assert arrays["variance_factor"] == result["variance_factor"]


def test_a_free_gauge_succeeds_and_says_why_it_has_no_covariance(api, workers, tmp_path):
    job_id = accepted_id(submit_multipart(api, DUBROVNIK.read_bytes(),
                                          {"max_iterations": 5, "covariance": True}))
    job = succeeded(api, job_id)
    why = job["summary"]["covariance_error"]
    assert why.startswith("The covariance was not computed: covariance: J^T J is rank "
                          "deficient"), why
    assert "Fix cameras" in why
    assert api.get(f"/v1/jobs/{job_id}/result").status_code == 200
    body = problem_body(api.get(f"/v1/jobs/{job_id}/result", params={"format": "covariance"}),
                        404, "no-covariance")
    assert why in body["detail"]
    plain = accepted_id(submit_multipart(api, DUBROVNIK.read_bytes(), {"max_iterations": 2}))
    succeeded(api, plain)
    body = problem_body(api.get(f"/v1/jobs/{plain}/result", params={"format": "covariance"}),
                        404, "no-covariance")
    assert "it was not asked for" in body["detail"]
    with Client(str(api.base_url)) as client:
        with pytest.raises(NotFound, match="gauge is free"):
            client.job(job_id).covariance()
        path = client.job(plain).download(tmp_path / "refined.zip")
    assert read_problem_zip(path)[0].num_cameras == 3
    assert "camera_std" not in api.get(f"/v1/jobs/{plain}/result").json()
