"""Per-observation sigma and 2x2 covariance through the API: real redis-server,
`python -m service` and `python -m worker` processes (tests/conftest.py)."""

from __future__ import annotations

import bz2

import numpy as np
import pytest
from conftest import (
    DUBROVNIK,
    accepted_id,
    submit_multipart,
    submit_raw,
    wait_terminal,
)

from solver import SolverOptions, read_bal, solve
from solver.bal import BALProblem, bal_bytes

pytestmark = pytest.mark.integration

OPTIONS = {"max_iterations": 10}


def with_uncertainty(form: str) -> BALProblem:
    p = read_bal(DUBROVNIK)
    rng = np.random.default_rng(4)
    n = p.num_observations
    if form == "sigma":
        return BALProblem(p.cameras, p.points, p.camera_index, p.point_index, p.observations,
                          observation_sigma=rng.uniform(0.5, 3.0, n))
    a = rng.normal(size=(n, 2, 2))
    cov = a @ a.transpose(0, 2, 1) + 0.3 * np.eye(2)
    cov[:, 1, 0] = cov[:, 0, 1]
    return BALProblem(p.cameras, p.points, p.camera_index, p.point_index, p.observations,
                      observation_covariance=cov)


@pytest.mark.parametrize(("form", "upload"), [("sigma", "multipart"), ("covariance", "raw")])
def test_upload_with_uncertainty_solves_as_the_library_does(api, workers, form: str,
                                                            upload: str) -> None:
    problem = with_uncertainty(form)
    data = bz2.compress(bal_bytes(problem))
    response = (submit_multipart(api, data, OPTIONS) if upload == "multipart"
                else submit_raw(api, data, **OPTIONS))
    job = wait_terminal(api, accepted_id(response))
    assert job["status"] == "succeeded", job["error"]
    direct = solve(problem, SolverOptions(**OPTIONS))
    unit = solve(read_bal(DUBROVNIK), SolverOptions(**OPTIONS))
    summary = job["summary"]
    assert summary["initial_cost"] == pytest.approx(direct.initial_cost, rel=1e-12)
    assert abs(summary["initial_cost"] / unit.initial_cost - 1) > 0.01
    assert summary["final_cost"] == pytest.approx(direct.final_cost, rel=1e-9)
    assert summary["chi2"] == pytest.approx(direct.chi2, rel=1e-9)
    # The BAL result keeps the observations' uncertainty as uploaded.
    refined = read_bal(api.get(f"/v1/jobs/{job['id']}/result",
                               params={"format": "bal"}).content)
    for name in ("observation_sigma", "observation_covariance"):
        a, b = getattr(problem, name), getattr(refined, name)
        assert (a is None and b is None) or np.array_equal(a, b), name
    np.testing.assert_allclose(refined.points, direct.points, rtol=1e-9, atol=1e-12)


def test_upload_with_a_bad_covariance_is_refused_naming_the_line(api) -> None:
    problem = with_uncertainty("covariance")
    lines = bal_bytes(problem).split(b"\n")
    lines[3] = b"0 1 1.0 2.0 1.0 3.0 1.0"  # the third observation: indefinite
    response = submit_raw(api, b"\n".join(lines))
    assert response.status_code == 400
    body = response.json()
    assert response.headers["content-type"].startswith("application/problem+json")
    assert body["line"] == 4 and "not positive definite" in body["detail"]
    mixed = bal_bytes(problem).split(b"\n")
    mixed[5] = b" ".join(mixed[5].split()[:4])
    response = submit_multipart(api, b"\n".join(mixed))
    assert response.status_code == 400 and response.json()["line"] == 6
    assert "must have 7 fields" in response.json()["detail"]
