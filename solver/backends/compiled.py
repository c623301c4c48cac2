"""The compiled CPU backend: whether numba kernels run, and compiling them ahead of a job.

`SolverOptions.cpu_kernels` chooses: "compiled" needs numba (a `SolverError` says so when it
is missing), "numpy" runs the vectorized reference implementation, "auto" compiles where
numba imports. Kernels are `@njit(cache=True)`: compiled once, then loaded from numba's
on-disk cache (`NUMBA_CACHE_DIR`, else beside the module or in the user's cache folder).
`warm_up()` loads or compiles every kernel module, so a worker pays that before its first
job rather than inside it.
"""

from __future__ import annotations

import importlib
import time
from functools import cache

from ..errors import SolverError

# Modules holding @njit kernels; each has `warm_up()` that calls every kernel once on tiny
# inputs of every dtype it is used with.
KERNEL_MODULES: tuple[str, ...] = (
    "solver.backends.numba_camera",
    "solver.backends.numba_jacobian",
    "solver.backends.numba_schur",
)


@cache
def numba_available() -> bool:
    """Whether numba imports in this process."""
    try:
        import numba  # noqa: F401
    except ImportError:
        return False
    return True


def use_compiled(cpu_kernels: str) -> bool:
    """Whether the CPU hot loops run compiled for this `cpu_kernels` option value."""
    if cpu_kernels == "numpy":
        return False
    if cpu_kernels == "compiled" and not numba_available():
        raise SolverError("cpu_kernels='compiled' needs numba: pip install numba "
                          "(or use cpu_kernels='numpy')")
    return numba_available()


def warm_up() -> float:
    """Load (or compile, on an empty cache) every kernel; the seconds it took."""
    start = time.perf_counter()
    if numba_available():
        for name in KERNEL_MODULES:
            importlib.import_module(name).warm_up()
    return time.perf_counter() - start
