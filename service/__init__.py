"""Faisceau's HTTP API (FastAPI on uvicorn): uploads, jobs, events, the websocket stream,
results, health, info and metrics. `python -m service` runs it; `create_app` builds it."""

from __future__ import annotations

from typing import Any

__all__ = ["create_app"]


def __getattr__(name: str) -> Any:
    """`create_app`, imported on first use: the `faisceau` script (`service.console`) then
    loads on a client-only install, which has no FastAPI."""
    if name == "create_app":
        from .app import create_app

        return create_app
    raise AttributeError(f"module 'service' has no attribute {name!r}")
