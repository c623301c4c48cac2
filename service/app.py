"""The FastAPI application factory."""

from __future__ import annotations

from collections.abc import AsyncIterator
from contextlib import asynccontextmanager

from fastapi import FastAPI

from worker.settings import Settings, get_settings

from . import problems, redact, routes_jobs, routes_system, routes_web, stream
from .auth import AuthMiddleware, Keyring
from .backend import open_backend
from .encoding import SafeJSONResponse


def create_app(settings: Settings | None = None) -> FastAPI:
    """The API on `settings.redis_url`, or embedded (fakeredis and an in-process worker)."""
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

    app = FastAPI(title="Faisceau", version=__version__, lifespan=lifespan,
                  default_response_class=SafeJSONResponse,
                  description="Bundle adjustment as a service: upload a BAL problem, watch "
                  "it converge, fetch the refined cameras and points.")
    app.state.backend = backend
    app.state.settings = settings
    app.state.keyring = keyring = Keyring(settings.api_keys)
    app.add_middleware(AuthMiddleware, keyring=keyring)
    redact.install()
    problems.install(app)
    app.include_router(routes_jobs.router)
    app.include_router(stream.router)
    app.include_router(routes_system.router)
    routes_web.install(app)
    return app
