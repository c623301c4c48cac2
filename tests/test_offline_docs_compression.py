"""The API description pages work offline, and big responses are compressed: through a
real `python -m service` on a real redis-server, real workers and, for the pages, a real
headless Chromium that can resolve no host but 127.0.0.1."""

from __future__ import annotations

import bz2
import gzip
import json
import re
import shutil
from urllib.parse import urljoin, urlsplit

import httpx
import numpy as np
import pytest
from conftest import (
    LADYBUG,
    accepted_id,
    fixed_iterations,
    submit_multipart,
    wait_terminal,
    wait_until,
    ws_messages,
)
from web.browser import CHROMEDRIVER, CHROMIUM, FLAGS, available

from solver import read_bal

pytestmark = pytest.mark.integration

IDENTITY = {"Accept-Encoding": "identity"}
GZIP = {"Accept-Encoding": "gzip"}
# Every URL in an HTML page: attributes that load something, and any absolute URL at all.
ASSET_ATTRIBUTE = re.compile(r"""(?:src|href|spec-url)\s*=\s*["']([^"']+)["']""")
ABSOLUTE_URL = re.compile(r"""https?://[^\s"'<>)]+""")


def page_assets(html: str) -> list[str]:
    return ASSET_ATTRIBUTE.findall(html)


@pytest.mark.parametrize("path", ["/docs", "/redoc"])
def test_docs_pages_load_everything_from_the_server(api, service_url, path):
    page = api.get(path)
    assert page.status_code == 200 and page.headers["content-type"].startswith("text/html")
    # The browser may fetch nothing from elsewhere (ReDoc's bundle links a CDN logo).
    policy = page.headers["content-security-policy"]
    assert "default-src 'self'" in policy and "img-src 'self' data:" in policy
    html = page.text
    assert ABSOLUTE_URL.findall(html) == [], "the page names a URL outside the server"
    assets = page_assets(html)
    scripts = [a for a in assets if a.endswith(".js")]
    assert scripts, f"no script in {path}"
    assert "/openapi.json" in html
    for asset in assets:
        url = urljoin(service_url + path, asset)
        assert urlsplit(url).netloc == urlsplit(service_url).netloc, asset
        response = api.get(url)
        assert response.status_code == 200, f"{asset}: {response.status_code}"
        assert len(response.content) > 1000, asset
    for script in scripts:
        kind = api.get(urljoin(service_url, script)).headers["content-type"]
        assert "javascript" in kind, (script, kind)


@pytest.fixture(scope="module")
def offline_browser(tmp_path_factory):
    """Headless Chromium that resolves no host but 127.0.0.1: a CDN cannot be reached."""
    reason = available()
    if reason is not None:
        pytest.skip(reason)
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    options = webdriver.ChromeOptions()
    options.binary_location = shutil.which("chromium") or CHROMIUM
    for flag in FLAGS:
        options.add_argument(flag)
    options.add_argument("--host-resolver-rules=MAP * ~NOTFOUND, EXCLUDE 127.0.0.1")
    options.add_argument(f"--user-data-dir={tmp_path_factory.mktemp('offline-chromium')}")
    options.set_capability("goog:loggingPrefs", {"browser": "ALL", "performance": "ALL"})
    driver = webdriver.Chrome(options=options,
                              service=Service(shutil.which("chromedriver") or CHROMEDRIVER))
    yield driver
    driver.quit()


def network_requests(driver) -> tuple[list[str], dict[str, str]]:
    """URLs the page asked for since the last call, and why those that failed failed
    (`csp`: the browser refused to send it)."""
    sent, failed, urls = [], {}, {}
    for entry in driver.get_log("performance"):
        message = json.loads(entry["message"])["message"]
        params = message.get("params", {})
        if message["method"] == "Network.requestWillBeSent":
            urls[params["requestId"]] = params["request"]["url"]
            sent.append(params["request"]["url"])
        elif message["method"] == "Network.loadingFailed":
            failed[urls.get(params["requestId"], "?")] = (
                params.get("blockedReason") or params.get("errorText", ""))
    return sent, failed


@pytest.mark.slow
@pytest.mark.parametrize(("path", "selector"), [("/docs", ".swagger-ui .info .title"),
                                                ("/redoc", ".api-info h1")])
def test_docs_pages_render_offline(offline_browser, service_url, path, selector):
    """The page draws the API's title from /openapi.json with nothing but the server
    reachable, and asks for nothing elsewhere that the browser did not refuse."""
    driver = offline_browser
    network_requests(driver)
    driver.get(service_url + path)

    def title() -> str:
        return " ".join(e.text for e in driver.find_elements("css selector", selector))

    assert "Faisceau" in wait_until(title, 30, 0.2, f"{path} to render")
    if path == "/docs":
        assert driver.find_elements("css selector", ".opblock-summary-path"), "no routes"
    sent, failed = network_requests(driver)
    assert f"{service_url}/openapi.json" in sent
    assert any(url.startswith(f"{service_url}/docs/assets/") for url in sent)
    elsewhere = [url for url in sent
                 if urlsplit(url).scheme in ("http", "https")
                 and urlsplit(url).netloc != urlsplit(service_url).netloc]
    assert {url: failed.get(url) for url in elsewhere} == {url: "csp" for url in elsewhere}


@pytest.fixture(scope="module")
def ladybug_job(api, worker_pool) -> str:
    """A succeeded two-iteration Ladybug job (a 2.3 MB BAL result, a 0.5 MB JSON one)."""
    worker_pool.ensure(2)
    job_id = accepted_id(submit_multipart(api, LADYBUG.read_bytes(), fixed_iterations(2)))
    job = wait_terminal(api, job_id)
    assert job["status"] == "succeeded", job.get("error")
    return job_id


def raw_get(client: httpx.Client, url: str, headers: dict[str, str],
            **params: str) -> tuple[httpx.Response, bytes]:
    """A GET's response and its body as it came over the wire (not decoded)."""
    with client.stream("GET", url, headers=headers, params=params) as response:
        return response, b"".join(response.iter_raw())


def test_compressed_bal_downloads_hold_the_same_bal(api, ladybug_job):
    url = f"/v1/jobs/{ladybug_job}/result"
    plain, bal = raw_get(api, url, IDENTITY, format="bal")
    assert plain.status_code == 200 and "content-encoding" not in plain.headers
    assert plain.headers["content-type"].startswith("text/plain")
    assert plain.headers["content-disposition"] == (
        f'attachment; filename="{ladybug_job}.bal.txt"')
    expected = {"bal.gz": ("application/gzip", "bal.txt.gz", gzip.decompress),
                "bal.bz2": ("application/x-bzip2", "bal.txt.bz2", bz2.decompress)}
    for fmt, (media_type, ext, decompress) in expected.items():
        # Asked with gzip allowed: a compressed download is not compressed a second time.
        response, body = raw_get(api, url, GZIP, format=fmt)
        assert response.status_code == 200, body
        assert response.headers["content-type"] == media_type
        assert "content-encoding" not in response.headers
        assert response.headers["content-disposition"] == (
            f'attachment; filename="{ladybug_job}.{ext}"')
        assert decompress(body) == bal
        assert len(body) < len(bal) / 3
        # The solver reads the download as it is (compression sniffed by magic bytes).
        np.testing.assert_array_equal(read_bal(body).points, read_bal(bal).points)


def test_json_result_is_gzip_encoded_when_asked(api, ladybug_job):
    url = f"/v1/jobs/{ladybug_job}/result"
    plain, body = raw_get(api, url, IDENTITY)
    assert plain.status_code == 200 and "content-encoding" not in plain.headers
    packed, wire = raw_get(api, url, GZIP)
    assert packed.headers["content-encoding"] == "gzip"
    assert "accept-encoding" in packed.headers["vary"].lower()
    assert gzip.decompress(wire) == body and len(body) > 400_000
    assert len(wire) < len(body) / 2
    # The BAL text is compressed in transit too.
    bal, bal_wire = raw_get(api, url, GZIP, format="bal")
    assert bal.headers["content-encoding"] == "gzip"
    assert gzip.decompress(bal_wire) == raw_get(api, url, IDENTITY, format="bal")[1]
    # httpx decodes it by itself, as HTTP clients do.
    assert api.get(url, headers=GZIP).json()["points"] == json.loads(body)["points"]


def test_small_responses_go_uncompressed(api, ladybug_job):
    events, body = raw_get(api, f"/v1/jobs/{ladybug_job}/events", GZIP, after="1")
    assert events.status_code == 200 and len(body) < 1024
    assert json.loads(body)["events"][0]["iteration"] == 2
    assert "content-encoding" not in events.headers


def test_websocket_and_long_poll_pass_through_compression(api, service_url, worker_pool):
    """A job followed over the websocket and by long-polls while gzip is on."""
    worker_pool.ensure(2)
    job_id = accepted_id(submit_multipart(api, LADYBUG.read_bytes(), fixed_iterations(3)))
    polled = api.get(f"/v1/jobs/{job_id}/events", params={"after": -1, "wait": 30},
                     headers=GZIP)
    assert polled.status_code == 200 and polled.json()["events"], polled.text
    messages, code = ws_messages(service_url, job_id)
    assert code == 1000
    kinds = [m["type"] for m in messages]
    assert [m["iteration"] for m in messages if m["type"] == "iteration"] == [0, 1, 2, 3]
    assert kinds[-1] == "end" and messages[-1]["status"] == "succeeded"
    solution = next(m for m in messages if m["type"] == "solution")
    assert np.array(solution["points"]).shape == (7776, 3)
    assert wait_terminal(api, job_id)["status"] == "succeeded"
