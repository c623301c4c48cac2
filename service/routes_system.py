"""Health, info, Prometheus metrics, and the API description pages.

With API keys, `/v1/info` names only the caller's own jobs (a worker busy with another
key's job shows `current_job: null`), and `/metrics` carries only aggregates, never a job
id or an owner.

`/docs` (Swagger UI) and `/redoc` (ReDoc) load their scripts, style sheet and icon from
this server, under `/docs/assets/`: the files the fastapi-offline package ships, so the
pages work without a network. A Content-Security-Policy keeps the browser from fetching
anything from elsewhere (ReDoc's bundle links its logo from a CDN)."""

from __future__ import annotations

from importlib.resources import files
from typing import Any

from fastapi import APIRouter, FastAPI, Request
from fastapi.openapi.docs import get_redoc_html, get_swagger_ui_html
from fastapi.responses import HTMLResponse, PlainTextResponse
from fastapi.staticfiles import StaticFiles
from redis.exceptions import RedisError
from rq import Queue

from worker.devices import device_queue_name, devices_summary
from worker.presence import live_workers
from worker.store import DURATION_BUCKETS, JobStore

from .auth import Caller, CallerDep
from .deps import BackendDep
from .problems import Problem

router = APIRouter(tags=["system"])

DOCS_ASSETS_URL = "/docs/assets"
# Inline script and styles are the pages' own (the Swagger UI configuration, ReDoc's
# styled components); images may be data: URLs; ReDoc's search runs in a blob: worker.
DOCS_CSP = ("default-src 'self'; script-src 'self' 'unsafe-inline'; "
            "style-src 'self' 'unsafe-inline'; img-src 'self' data:; "
            "worker-src 'self' blob:; connect-src 'self'; frame-ancestors 'self'")


def install_docs(app: FastAPI) -> None:
    """`/docs` and `/redoc` with their assets served locally; create `app` with
    `docs_url=None, redoc_url=None` so FastAPI's CDN-loading pages are not there."""
    assets = files("fastapi_offline") / "static"
    app.mount(DOCS_ASSETS_URL, StaticFiles(directory=str(assets)), name="docs-assets")

    @app.get("/docs", include_in_schema=False)
    def swagger_ui(request: Request) -> HTMLResponse:
        root = request.scope.get("root_path", "")
        page = get_swagger_ui_html(
            openapi_url=f"{root}{app.openapi_url}", title=f"{app.title} - Swagger UI",
            swagger_js_url=f"{root}{DOCS_ASSETS_URL}/swagger-ui-bundle.js",
            swagger_css_url=f"{root}{DOCS_ASSETS_URL}/swagger-ui.css",
            swagger_favicon_url=f"{root}{DOCS_ASSETS_URL}/favicon.png",
            # No validation badge fetched from swagger.io.
            swagger_ui_parameters={"validatorUrl": None})
        page.headers["Content-Security-Policy"] = DOCS_CSP
        return page

    @app.get("/redoc", include_in_schema=False)
    def redoc(request: Request) -> HTMLResponse:
        root = request.scope.get("root_path", "")
        page = get_redoc_html(
            openapi_url=f"{root}{app.openapi_url}", title=f"{app.title} - ReDoc",
            redoc_js_url=f"{root}{DOCS_ASSETS_URL}/redoc.standalone.js",
            redoc_favicon_url=f"{root}{DOCS_ASSETS_URL}/favicon.png",
            with_google_fonts=False)
        page.headers["Content-Security-Policy"] = DOCS_CSP
        return page


@router.get("/v1/health", summary="Redis reachable and at least one worker alive")
def health(backend: BackendDep) -> dict[str, Any]:
    try:
        backend.redis.ping()
        workers = len(live_workers(backend.redis, backend.store.keys))
    except RedisError as exc:
        raise Problem(503, f"Redis is unreachable: {exc}.", slug="redis-unavailable",
                      title="Redis unavailable", redis=False, workers=0) from None
    if workers == 0:
        raise Problem(503, "No worker is alive to run jobs; start one with `python -m worker`.",
                      slug="no-workers", title="No workers", redis=True, workers=0)
    return {"status": "ok", "redis": True, "workers": workers}


@router.get("/v1/info", summary="Version, workers and queues")
def info(backend: BackendDep, caller: CallerDep) -> dict[str, Any]:
    """Workers with their state, queues and devices; a worker's `current_job` only when
    the caller may see that job."""
    from solver import __version__

    live = live_workers(backend.redis, backend.store.keys)
    shown = _visible_ids(backend.store, caller, [w.get("current_job") for w in live])
    workers = [{k: w.get(k) for k in ("name", "hostname", "state", "queues")}
               | {"current_job": w.get("current_job") if w.get("current_job") in shown
                  else None, "devices": w.get("devices") or []} for w in live]
    device_queue = device_queue_name(backend.queue.name)
    depth = backend.redis.llen(Queue(device_queue, connection=backend.redis).key)
    return {"version": __version__, "embedded": backend.embedded is not None,
            "workers": workers, "devices": devices_summary(live),
            "queues": {backend.queue.name: len(backend.queue)},
            "device_queues": {device_queue: depth}}


def _visible_ids(store: JobStore, caller: Caller, job_ids: list[str | None]) -> set[str]:
    """Those of `job_ids` whose job belongs to `caller` (all of them without keys)."""
    ids = [i for i in job_ids if i]
    if not caller.enforced or not ids:
        return set(ids)
    return {i for i, owner in zip(ids, store.owners(ids), strict=True)
            if owner is not None and caller.can_see({"owner": owner})}


@router.get("/v1/options/schema", summary="JSON schema of the solver options")
def options_schema() -> dict[str, Any]:
    """`SolverOptions.model_json_schema()`: the web page builds its options form from it."""
    from solver import SolverOptions

    return SolverOptions.model_json_schema()


@router.get("/metrics", response_class=PlainTextResponse, summary="Prometheus metrics")
def metrics(backend: BackendDep) -> PlainTextResponse:
    store = backend.store
    counts = store.count_by_status()
    stats = store.stats()
    workers = len(live_workers(backend.redis, store.keys))
    lines = ["# HELP faisceau_jobs Jobs known to the service, by status.",
             "# TYPE faisceau_jobs gauge"]
    lines += [f'faisceau_jobs{{status="{s}"}} {n}' for s, n in counts.items()]
    lines += ["# HELP faisceau_queue_depth Jobs waiting in the queue.",
              "# TYPE faisceau_queue_depth gauge", f"faisceau_queue_depth {len(backend.queue)}",
              "# HELP faisceau_iterations_total LM iterations run by finished job runs.",
              "# TYPE faisceau_iterations_total counter",
              f"faisceau_iterations_total {int(stats.get('iterations_total', 0))}",
              "# HELP faisceau_job_duration_seconds Wall time of finished job runs.",
              "# TYPE faisceau_job_duration_seconds histogram"]
    lines += [f'faisceau_job_duration_seconds_bucket{{le="{b}"}} '
              f"{int(stats.get(f'duration_le_{b}', 0))}" for b in DURATION_BUCKETS]
    count = int(stats.get("duration_count", 0))
    lines += [f'faisceau_job_duration_seconds_bucket{{le="+Inf"}} {count}',
              f"faisceau_job_duration_seconds_sum {stats.get('duration_sum', 0.0)}",
              f"faisceau_job_duration_seconds_count {count}",
              "# HELP faisceau_workers Workers alive now.", "# TYPE faisceau_workers gauge",
              f"faisceau_workers {workers}",
              "# HELP faisceau_streams_open Websockets and long-polls open on this API process.",
              "# TYPE faisceau_streams_open gauge",
              f"faisceau_streams_open {backend.streams.total}"]
    return PlainTextResponse("\n".join(lines) + "\n",
                             media_type="text/plain; version=0.0.4; charset=utf-8")
