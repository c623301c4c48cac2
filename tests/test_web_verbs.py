"""The web page's job list columns and its delete button, in a real headless Chromium
against a real `python -m service` on redis-server with `python -m worker` processes."""

from __future__ import annotations

import httpx
import pytest
from conftest import (
    DUBROVNIK,
    accepted_id,
    fixed_iterations,
    submit_multipart,
    wait_terminal,
    wait_until,
)
from web.browser import available, start_chromium

pytestmark = [pytest.mark.integration, pytest.mark.slow,
              pytest.mark.skipif(available() is not None, reason=str(available()))]


@pytest.fixture(scope="module")
def browser(tmp_path_factory):
    driver = start_chromium(tmp_path_factory.mktemp("chromium-profile"))
    yield driver
    driver.quit()


def row_cells(driver, job_id: str) -> list[str] | None:
    rows = driver.find_elements("css selector", f'#jobs-body tr[data-id="{job_id}"]')
    return [cell.text for cell in rows[0].find_elements("tag name", "td")] if rows else None


def test_job_list_columns_and_delete_button(browser, api, workers, service_url):
    job_id = accepted_id(submit_multipart(api, DUBROVNIK.read_bytes(), fixed_iterations(4),
                                          filename="dubrovnik-web.txt.bz2"))
    job = wait_terminal(api, job_id)
    assert job["status"] == "succeeded"
    browser.get(service_url + "/")
    cells = wait_until(lambda: row_cells(browser, job_id), 20, 0.1, "the job in the list")
    headers = [h.text for h in browser.find_elements("css selector", "table.jobs th")]
    assert headers == ["job", "name", "status", "cameras/points/observations", "final cost",
                       "iterations", "duration", "created"]
    assert cells[0] == job_id[:12] and cells[1] == "dubrovnik-web.txt.bz2"
    assert cells[2] == "succeeded" and cells[3] == "3 / 7 / 19"
    assert float(cells[4]) == pytest.approx(job["summary"]["final_cost"], rel=1e-3)
    assert cells[5] == "4" and cells[6].endswith(" s")

    browser.get(f"{service_url}/#/jobs/{job_id}")
    button = wait_until(lambda: (lambda b: b if b.is_enabled() else None)(
        browser.find_element("id", "delete-button")), 20, 0.1, "the delete button")
    assert not browser.find_element("id", "cancel-button").is_enabled()
    button.click()
    browser.switch_to.alert.accept()
    wait_until(lambda: browser.execute_script("return location.hash") in ("#/", ""), 20, 0.1,
               "the page to go home")
    assert httpx.get(f"{service_url}/v1/jobs/{job_id}").status_code == 404
    wait_until(lambda: browser.find_element("id", "home-view").is_displayed()
               and row_cells(browser, job_id) is None, 20, 0.1, "the job to leave the list")
