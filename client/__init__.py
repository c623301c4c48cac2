"""Faisceau's Python client: submit BAL problems to a Faisceau server, follow them, fetch
results. Talks HTTP only; needs neither the solver, CHOLMOD nor OpenCL.

    from client import Client
    with Client("http://127.0.0.1:8000") as faisceau:
        job = faisceau.submit("problem.txt.bz2", linear_solver="pcg")
        job.wait()
        result = job.result()   # result.cameras (n, 9), result.points (m, 3)
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from .client import Client
    from .errors import (
        AlreadyFinished,
        Conflict,
        DeviceUnavailable,
        FaisceauError,
        InputGone,
        InvalidBAL,
        InvalidOptions,
        InvalidRequest,
        JobActive,
        JobNotFound,
        NoResult,
        NotFound,
        NoWorkers,
        PayloadTooLarge,
        ProblemTooLarge,
        RateLimited,
        ServerError,
        ServerUnavailable,
        TooManyActiveJobs,
        TooManyStreams,
        Unauthorized,
        UnsupportedMediaType,
        WaitTimeout,
        WebhookRefused,
    )
    from .job import Job
    from .models import TERMINAL_STATUSES, Result

# Loaded on first use, so that importing `client.wire` (the wire contract, which the
# service and the workers import too) does not load httpx and websockets.
_LAZY = {"Client": "client", "Job": "job", "Result": "models", "TERMINAL_STATUSES": "models"}


def __getattr__(name: str) -> Any:
    """The package's public names, imported from their module when first asked for."""
    if name not in __all__:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    from importlib import import_module

    value = getattr(import_module(f".{_LAZY.get(name, 'errors')}", __name__), name)
    globals()[name] = value
    return value


__all__ = [
    "AlreadyFinished",
    "Client",
    "Conflict",
    "DeviceUnavailable",
    "FaisceauError",
    "InputGone",
    "InvalidBAL",
    "InvalidOptions",
    "InvalidRequest",
    "Job",
    "JobActive",
    "JobNotFound",
    "NoResult",
    "NoWorkers",
    "NotFound",
    "PayloadTooLarge",
    "ProblemTooLarge",
    "RateLimited",
    "Result",
    "ServerError",
    "ServerUnavailable",
    "TERMINAL_STATUSES",
    "TooManyActiveJobs",
    "TooManyStreams",
    "Unauthorized",
    "UnsupportedMediaType",
    "WaitTimeout",
    "WebhookRefused",
]
