"""The FastAPI application factory."""

from __future__ import annotations

from collections.abc import AsyncIterator
from contextlib import asynccontextmanager

from fastapi import FastAPI
from starlette.middleware.gzip import DEFAULT_EXCLUDED_CONTENT_TYPES, GZipMiddleware

from worker.settings import Settings, get_settings

from . import problems, redact, routes_jobs, routes_system, routes_web, stream
from .auth import AuthMiddleware, Keyring
from .backend import open_backend
from .encoding import SafeJSONResponse

# Responses smaller than this go out as they are: below about one network packet gzip
# saves no round trip. Zlib's default level: on a Ladybug result level 9 took 1.3-4.6x
# as long for 0.3-2.6 % less (docs/architecture.md, "Compression").
GZIP_MINIMUM_BYTES = 1024
GZIP_LEVEL = 6
# Downloads that are compressed already (bal.gz, bal.bz2, npz) are not compressed again;
# Starlette's defaults also leave text/event-stream alone, and websockets are not HTTP.
GZIP_EXCLUDED_TYPES = (*DEFAULT_EXCLUDED_CONTENT_TYPES, "application/x-bzip2",
                       "application/x-npz")


def create_app(settings: Settings | None = None) -> FastAPI:
    """The API on `settings.redis_url`, or embedded (a private redis-server and an
    in-process worker)."""
    settings = settings or get_settings()
    backend = open_backend(settings)

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        backend.start()
        try:
            yield
        finally:
            await backend.stop()

    from solver import __version__

    # /docs and /redoc come from routes_system.install_docs: FastAPI's own load from a CDN.
    app = FastAPI(title="Faisceau", version=__version__, lifespan=lifespan,
                  default_response_class=SafeJSONResponse, docs_url=None, redoc_url=None,
                  description="Bundle adjustment as a service: upload a BAL problem, watch "
                  "it converge, fetch the refined cameras and points.")
    app.state.backend = backend
    app.state.settings = settings
    app.state.keyring = keyring = Keyring(settings.api_keys)
    app.add_middleware(AuthMiddleware, keyring=keyring)
    # Added last, so outermost: errors from the key check are compressed too.
    app.add_middleware(GZipMiddleware, minimum_size=GZIP_MINIMUM_BYTES,
                       compresslevel=GZIP_LEVEL, exclude_content_types=GZIP_EXCLUDED_TYPES)
    redact.install()
    problems.install(app)
    app.include_router(routes_jobs.router)
    app.include_router(stream.router)
    app.include_router(routes_system.router)
    routes_system.install_docs(app)
    routes_web.install(app)
    return app
