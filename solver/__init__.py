"""Faisceau's numerical core: BAL I/O, the BAL camera, Levenberg-Marquardt and its step
solvers. A library first: no queue, no HTTP. `python -m solver` is its command line."""

from __future__ import annotations

import logging
from importlib import import_module
from typing import Any

__version__ = "0.1.0"

_EXPORTS = {
    "BALProblem": "bal",
    "read_bal": "bal",
    "write_bal": "bal",
    "BALFormatError": "errors",
    "SolverError": "errors",
    "DeviceError": "errors",
    "SolverOptions": "options",
    "IterationReport": "report",
    "SolveSummary": "report",
    "solve": "bundle",
}

__all__ = [*_EXPORTS, "__version__"]

# A library logs to whoever configures logging (the worker, the service), else nowhere.
logging.getLogger(__name__).addHandler(logging.NullHandler())


def __getattr__(name: str) -> Any:
    """Import on first use, so `import solver` stays cheap for the service and CLI."""
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'solver' has no attribute {name!r}")
    return getattr(import_module(f".{module}", __name__), name)
