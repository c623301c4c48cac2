"""The full summary through the service: the API's job summary carries every FullReport
item (real redis-server, `python -m service`, `python -m worker`), and the job page shows
them in its Full report block (a real headless Chromium)."""

from __future__ import annotations

import pytest
from conftest import DUBROVNIK, ROOT, accepted_id, submit_multipart, wait_terminal, wait_until
from test_full_report import FULL_REPORT_FIELDS
from web.browser import available, start_chromium

pytestmark = pytest.mark.integration

ARTIFACTS = ROOT / "artifacts" / "web"
# The Full report's rows as {"item:KEY" or "option:KEY": [cell texts]}, once it shows the
# finished job (null before).
READ_ROWS = """
const rows = {};
for (const row of document.querySelectorAll("#job-report tr")) {
  const key = row.dataset.item ? `item:${row.dataset.item}`
    : row.dataset.option ? `option:${row.dataset.option}` : null;
  if (key) rows[key] = [...row.querySelectorAll("td")].map((cell) => cell.textContent);
}
const status = rows["item:status"];
return status && status[0].startsWith("max_iterations") ? rows : null;
"""
OPTIONS = {"max_iterations": 10, "fixed_cameras": [0], "linear_solver": "cholmod",
           "num_threads": 1}


@pytest.fixture(scope="module")
def finished(api, worker_pool) -> dict:
    """A Dubrovnik 3-7 job (10 iterations, 3 of them rejected) once it has succeeded."""
    worker_pool.ensure(2)
    job_id = accepted_id(submit_multipart(api, DUBROVNIK.read_bytes(), OPTIONS))
    job = wait_terminal(api, job_id)
    assert job["status"] == "succeeded", job["error"]
    return job


def test_api_summary_carries_the_full_report(finished):
    summary = finished["summary"]
    assert [name for name in FULL_REPORT_FIELDS if summary.get(name) is None] == []
    assert (summary["num_parameters"], summary["num_effective_parameters"]) == (48, 39)
    assert (summary["num_residual_blocks"], summary["num_residuals"]) == (19, 38)
    assert (summary["linear_solver_requested"], summary["linear_solver"]) == (
        "cholmod", "cholmod")
    assert summary["ordering"] == "amd" and summary["elimination_groups"] == [7, 3]
    assert (summary["num_threads_requested"], summary["num_threads"]) == (1, 1)
    assert summary["cpu_kernels"] in ("aot", "jit", "numpy")
    assert (summary["iterations"], summary["successful_iterations"],
            summary["unsuccessful_iterations"]) == (10, 7, 3)
    assert summary["num_residual_evaluations"] == 10
    assert summary["num_jacobian_evaluations"] == 8
    assert summary["num_linear_solves"] == 10
    parts = [summary[k] for k in ("preprocessing_time_s", "minimizer_time_s",
                                  "postprocessor_time_s")]
    assert min(parts) >= 0 and sum(parts) <= summary["wall_time_s"]


@pytest.mark.slow
@pytest.mark.skipif(available() is not None, reason=str(available()))
def test_job_page_shows_the_full_report(finished, service_url, tmp_path):
    driver = start_chromium(tmp_path / "chromium-profile")
    try:
        driver.get(f"{service_url}/#/jobs/{finished['id']}")
        card = driver.find_element("id", "job-report-card")
        wait_until(card.is_displayed, 20, 0.1, "the Full report block")
        # The block's rows, read in one script (a poll may re-render it between reads).
        rows = wait_until(lambda: driver.execute_script(READ_ROWS), 20, 0.1,
                          "the report of the finished job")

        def cells(attribute: str, key: str) -> list[str]:
            return rows[f"{attribute}:{key}"]

        assert cells("item", "num_parameters") == ["48"]
        assert cells("item", "num_effective_parameters") == ["39"]
        assert cells("item", "num_residuals") == ["38"]
        assert cells("item", "linear_solver") == ["cholmod", "cholmod"]
        assert cells("item", "sparse_linear_algebra_library") == ["–", "suite_sparse + amd"]
        assert cells("item", "num_threads") == ["1", "1"]
        assert cells("item", "elimination_groups") == ["automatic", "7,3"]
        assert cells("item", "unsuccessful_iterations") == ["3"]
        assert cells("item", "residual_time_s")[0].endswith("(10)")
        assert cells("item", "jacobian_time_s")[0].endswith("(8)")
        assert cells("item", "linear_solver_time_s")[0].endswith("(10)")
        for key in ("preprocessing_time_s", "minimizer_time_s", "postprocessor_time_s",
                    "wall_time_s"):
            assert float(cells("item", key)[0]) >= 0, key
        assert cells("item", "status")[0].startswith("max_iterations (")
        # The options the job ran with.
        assert cells("option", "max_iterations") == ["10"]
        assert cells("option", "fixed_cameras") == ["0"]
        assert cells("option", "linear_solver") == ["cholmod"]
        ARTIFACTS.mkdir(parents=True, exist_ok=True)
        driver.execute_script("arguments[0].scrollIntoView()",
                              driver.find_element("id", "job-report-card"))
        driver.save_screenshot(str(ARTIFACTS / "job-full-report.png"))
    finally:
        driver.quit()
