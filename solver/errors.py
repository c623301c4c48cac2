"""Error types of the solver library, defined once and re-exported where users look."""

from __future__ import annotations


class SolverError(Exception):
    """Base class of every error the solver raises on purpose."""


class BALFormatError(SolverError, ValueError):
    """A BAL input that cannot be read: `line` is 1-based (0 when no line applies)."""

    def __init__(self, line: int, reason: str) -> None:
        self.line = line
        self.reason = reason
        where = f"line {line}: " if line > 0 else ""
        super().__init__(f"{where}{reason}")


class LinearSolverError(SolverError):
    """A step solver could not produce a step (e.g. a factorization that is not positive)."""


class DeviceError(SolverError):
    """The `device` option names no usable device: none matches, pyopencl is missing, or
    the device cannot build kernels (its compiler does not know this CPU, say)."""


class CovarianceStopped(SolverError):
    """A covariance computation stopped before its end: `cancelled` when its caller asked
    it to stop, otherwise the solve's wall-time limit was reached."""

    def __init__(self, reason: str, cancelled: bool) -> None:
        self.cancelled = cancelled
        super().__init__(reason)
