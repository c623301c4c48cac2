"""The worker on COLMAP zips and with options.covariance (fakeredis, one process): the
solve of a zipped model matches the library's, a free gauge under "refuse" keeps the
solution and says why in the summary, a fixed gauge stores the library's covariance."""

from __future__ import annotations

import io

import numpy as np
import pytest
from conftest import DUBROVNIK, submit_fake

import solver
from solver.colmap import read_problem_zip
from solver.export import colmap_zip_bytes
from worker.job_io import load_covariance, read_job_problem
from worker.jobs import JobRun


def run(stack, job_id: str) -> str:
    store, _, settings = stack
    return JobRun(store, settings, job_id, "unit-worker").run()


@pytest.fixture(scope="module")
def dubrovnik():
    return solver.read_bal(DUBROVNIK)


def test_a_zipped_colmap_model_solves_as_the_library_does(fake_stack, dubrovnik):
    data = colmap_zip_bytes(dubrovnik, dubrovnik.cameras, dubrovnik.points, "colmap-bin")
    job_id = submit_fake(fake_stack, data, max_iterations=10)
    assert run(fake_stack, job_id) == "succeeded"
    store = fake_stack[0]
    problem, mapping = read_job_problem(store, job_id, 1 << 24)
    assert mapping is not None
    expected = solver.solve(read_problem_zip(data)[0], solver.SolverOptions(max_iterations=10))
    summary = store.get_job(job_id)["summary"]
    assert summary["final_cost"] == pytest.approx(expected.final_cost, rel=1e-9)


def test_a_free_gauge_keeps_the_solution_and_says_why(fake_stack, dubrovnik):
    job_id = submit_fake(fake_stack, solver.bal.bal_bytes(dubrovnik), max_iterations=5,
                         covariance=True)
    assert run(fake_stack, job_id) == "succeeded"
    store = fake_stack[0]
    record = store.get_job(job_id)
    assert "rank deficient" in record["summary"]["covariance_error"]
    assert record["summary"]["covariance_error"].startswith("The covariance was not computed")
    assert store.load_result(job_id) is not None
    assert load_covariance(store, job_id) is None


def test_fixed_cameras_store_the_library_covariance(fake_stack, dubrovnik):
    options = {"max_iterations": 5, "covariance": True, "fixed_cameras": [0, 1]}
    job_id = submit_fake(fake_stack, solver.bal.bal_bytes(dubrovnik), **options)
    assert run(fake_stack, job_id) == "succeeded"
    store = fake_stack[0]
    expected = solver.solve(dubrovnik, solver.SolverOptions(**options)).covariance
    with np.load(io.BytesIO(load_covariance(store, job_id))) as npz:
        np.testing.assert_allclose(npz["cameras"], expected.cameras, rtol=1e-9, atol=0)
        np.testing.assert_allclose(npz["points"], expected.points, rtol=1e-9, atol=0)
    summary = store.get_job(job_id)["summary"]
    assert summary["variance_factor"] == pytest.approx(expected.variance_factor, rel=1e-9)
    assert "covariance_error" not in summary
