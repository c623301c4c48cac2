"""The web page end to end: a real headless Chromium (Selenium, Debian's chromium and
chromedriver) against a real `python -m service` in embedded mode. Screenshots of the job
page go to artifacts/web/."""

from __future__ import annotations

import json
import re
import subprocess
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest
from conftest import LADYBUG, ROOT, base_env, free_port, start_service, stop_process, wait_until
from web.browser import available, canvas_stats, console_errors, start_chromium

from solver import SolverOptions

DUBROVNIK = ROOT / "tests" / "data" / "fixture-gtsam-dubrovnik-3-7-pre.txt.bz2"
ARTIFACTS = ROOT / "artifacts" / "web"
WEB_KEY = "web-test-key-7f3a"

pytestmark = [pytest.mark.integration, pytest.mark.slow,
              pytest.mark.skipif(available() is not None, reason=str(available()))]


def run_service(tmp: Path, **extra: str) -> tuple[subprocess.Popen, str]:
    """The service, ready once its page answers (open with or without API keys)."""
    port = free_port()
    proc = start_service(base_env(**extra), port, tmp / "service.log", "/")
    return proc, f"http://127.0.0.1:{port}"


@pytest.fixture(scope="module")
def web_url(tmp_path_factory) -> Iterator[str]:
    """`python -m service` with its embedded queue and worker (no FAISCEAU_REDIS_URL)."""
    proc, url = run_service(tmp_path_factory.mktemp("web-service"))
    yield url
    stop_process(proc)


@pytest.fixture(scope="module")
def browser(tmp_path_factory):
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    driver = start_chromium(tmp_path_factory.mktemp("chromium-profile"))
    yield driver
    driver.quit()


# -- page helpers ---------------------------------------------------------------------------

def text(driver, element_id: str) -> str:
    return driver.find_element("id", element_id).text


def open_home(driver, url: str) -> None:
    driver.get(url + "/")
    wait_until(lambda: driver.find_elements("id", "option-max_iterations"), 20, 0.1,
               "the options form")


def set_option(driver, name: str, value: str) -> None:
    panel = driver.find_element("id", "options-panel")
    if not panel.get_attribute("open"):
        panel.find_element("tag name", "summary").click()
    field = driver.find_element("id", f"option-{name}")
    field.clear()
    field.send_keys(value)


def submit_file(driver, path: Path) -> None:
    driver.find_element("id", "file-input").send_keys(str(path))
    driver.find_element("id", "submit-button").click()


def job_id_shown(driver) -> str:
    def shown() -> str | None:
        view = driver.find_element("id", "job-view")
        return view.is_displayed() and text(driver, "job-id") or None

    return wait_until(shown, 20, 0.05, "the job page")


def plot_points(driver) -> int:
    return int(driver.find_element("id", "plot").get_attribute("data-points"))


def status(driver) -> str:
    return text(driver, "job-status")


def page_errors(driver) -> list[str]:
    return [m for m in console_errors(driver) if "favicon" not in m]


# -- tests ----------------------------------------------------------------------------------

def test_ladybug_converges_live_on_the_page(browser, web_url):
    open_home(browser, web_url)
    names = {f.get_attribute("name")
             for f in browser.find_elements("css selector", "#options-fields [name]")}
    assert names == set(SolverOptions.model_fields)
    assert browser.find_element("id", "option-max_iterations").get_attribute("value") == str(
        SolverOptions().max_iterations)
    set_option(browser, "function_tolerance", "1e-9")
    submit_file(browser, LADYBUG)
    job_id = job_id_shown(browser)

    running_counts: list[int] = []
    live_snapshots: set[str] = set()
    shot = False
    deadline = time.monotonic() + 120
    while (state := status(browser)) != "succeeded":
        assert state not in ("failed", "cancelled"), text(browser, "job-error")
        assert time.monotonic() < deadline, f"job still {state}"
        if state == "running":
            running_counts.append(plot_points(browser))
            live_snapshots |= set(re.findall(r"live: iteration \d+", text(browser, "view-legend")))
            if running_counts[-1] >= 4 and not shot:
                shot = browser.save_screenshot(str(ARTIFACTS / "job-running.png"))
        time.sleep(0.1)
    assert running_counts == sorted(running_counts)
    assert len({n for n in running_counts if n > 0}) >= 2, running_counts
    assert len(live_snapshots) >= 2, live_snapshots  # the 3D view updated while solving

    job = httpx.get(f"{web_url}/v1/jobs/{job_id}").json()
    summary = job["summary"]
    assert job["options"]["function_tolerance"] == 1e-9
    assert summary["final_cost"] == pytest.approx(1.3344e4, rel=1e-3)  # Ceres: 1.334424e4
    iterations = summary["iterations"] + 1  # reports 0..N
    wait_until(lambda: plot_points(browser) == iterations, 20, 0.1, "every iteration plotted")
    rows = browser.find_elements("css selector", "#iterations-body tr")
    assert len(rows) == iterations
    assert rows[0].find_elements("tag name", "td")[0].text == str(summary["iterations"])
    assert f"{summary['final_cost']:.3e}".replace("e+0", "e+") in text(browser, "job-summary")

    viewer = "#viewer canvas"
    wait_until(lambda: "all 7776" in text(browser, "view-caption")
               and "initial errors" not in text(browser, "view-legend"), 30, 0.1,
               "the solved points in the 3D view")
    assert browser.find_element("css selector", viewer).get_attribute("data-drawn") == "7776"
    plot, after = canvas_stats(browser, "#plot"), canvas_stats(browser, viewer)
    assert plot["differ"] > 2000 and plot["colours"] > 20, plot
    assert after["differ"] > 2000 and after["colours"] > 20, after
    for button in browser.find_elements("css selector", "button.download"):
        assert button.is_enabled(), button.text
    assert not browser.find_element("id", "cancel-button").is_enabled()
    browser.save_screenshot(str(ARTIFACTS / "job-succeeded.png"))

    image = browser.find_element("css selector", viewer)
    pixels_after = browser.execute_script("return arguments[0].toDataURL()", image)
    browser.find_element("css selector", "#view-show option[value=before]").click()
    before = canvas_stats(browser, viewer)
    assert before["differ"] > 2000, before
    assert browser.execute_script("return arguments[0].toDataURL()", image) != pixels_after
    assert page_errors(browser) == []


def test_cancel_a_running_job_from_the_page(browser, web_url):
    open_home(browser, web_url)
    for name, value in [("max_iterations", "100000"), ("function_tolerance", "0"),
                        ("gradient_tolerance", "0"), ("parameter_tolerance", "0")]:
        set_option(browser, name, value)
    submit_file(browser, LADYBUG)
    job_id = job_id_shown(browser)
    wait_until(lambda: status(browser) == "running" and plot_points(browser) >= 3, 60, 0.1,
               "iterations on the page")
    browser.find_element("id", "cancel-button").click()
    wait_until(lambda: status(browser) == "cancelled", 30, 0.1, "the page to say cancelled")
    job = httpx.get(f"{web_url}/v1/jobs/{job_id}").json()
    assert job["status"] == "cancelled"
    assert 3 <= job["summary"]["iterations"] < 100000
    assert not browser.find_element("id", "cancel-button").is_enabled()
    # the last accepted iterate is the job's partial result: it downloads
    assert job["result_kind"] == "partial"
    wait_until(lambda: all(b.is_enabled() for b in browser.find_elements(
        "css selector", "button.download")), 10, 0.1, "the downloads of the partial result")
    browser.save_screenshot(str(ARTIFACTS / "job-cancelled.png"))


def test_dropped_bad_file_shows_the_servers_message(browser, web_url, tmp_path):
    content = "3 4 5\n0 0 not-a-number 1.0\n"
    expected = httpx.post(f"{web_url}/v1/jobs", files={"file": ("bad.txt", content)},
                          data={"options": "{}"})
    assert expected.status_code == 400
    open_home(browser, web_url)
    browser.execute_script("""
        const transfer = new DataTransfer();
        transfer.items.add(new File([arguments[0]], "bad.txt", {type: "text/plain"}));
        document.getElementById("drop-zone").dispatchEvent(
            new DragEvent("drop", {dataTransfer: transfer, bubbles: true, cancelable: true}));
    """, content)
    assert "bad.txt" in text(browser, "file-name")
    browser.find_element("id", "submit-button").click()
    error = wait_until(lambda: text(browser, "submit-error"), 20, 0.1, "the error message")
    assert error == f"400: {expected.json()['detail']}"
    assert "not a valid BAL problem" in error and "line 2: observation 0 x is not a number" in error
    assert browser.find_element("id", "home-view").is_displayed()
    browser.save_screenshot(str(ARTIFACTS / "bad-file.png"))


def test_invalid_option_shows_the_servers_422(browser, web_url):
    expected = httpx.post(f"{web_url}/v1/jobs", files={"file": ("p.bz2", DUBROVNIK.read_bytes())},
                          data={"options": json.dumps({"max_iterations": -5})})
    assert expected.status_code == 422
    open_home(browser, web_url)
    set_option(browser, "max_iterations", "-5")
    submit_file(browser, DUBROVNIK)
    error = wait_until(lambda: text(browser, "submit-error"), 20, 0.1, "the error message")
    assert error == f"422: {expected.json()['detail']}"
    assert "max_iterations" in error


def test_api_key_is_asked_for_and_kept_in_the_session(browser, tmp_path):
    proc, url = run_service(tmp_path, FAISCEAU_API_KEYS=WEB_KEY)
    try:
        browser.get(url + "/")
        dialog = wait_until(lambda: browser.find_element("id", "key-dialog").get_attribute("open")
                            is not None and browser.find_element("id", "key-dialog"), 20, 0.1,
                            "the API key dialog")
        assert "API key" in dialog.text
        browser.find_element("id", "key-input").send_keys(WEB_KEY)
        browser.find_element("id", "key-submit").click()
        wait_until(lambda: browser.find_elements("id", "option-max_iterations"), 20, 0.1,
                   "the options form with the key")
        stored = browser.execute_script(
            "return [sessionStorage.getItem('faisceau.apiKey'), localStorage.length]")
        assert stored == [WEB_KEY, 0]
        submit_file(browser, DUBROVNIK)
        job_id = job_id_shown(browser)
        wait_until(lambda: status(browser) == "succeeded", 60, 0.1, "the keyed job to succeed")
        wait_until(lambda: plot_points(browser) > 1, 10, 0.1, "iterations over ?token=")
        job = httpx.get(f"{url}/v1/jobs/{job_id}", headers={"Authorization": f"Bearer {WEB_KEY}"})
        assert job.json()["status"] == "succeeded"
        assert plot_points(browser) == job.json()["summary"]["iterations"] + 1
        assert httpx.get(f"{url}/v1/jobs/{job_id}").status_code == 401
    finally:
        browser.execute_script("sessionStorage.clear()")
        stop_process(proc)
