"""The compiled CPU backend: whether numba kernels run, and compiling them ahead of a job.

`SolverOptions.cpu_kernels` chooses: "compiled" needs numba (a `SolverError` says so when it
is missing), "numpy" runs the vectorized reference implementation, "auto" compiles where
numba imports. Kernels are `@njit(cache=True)`: compiled once, then loaded from numba's
on-disk cache (`NUMBA_CACHE_DIR`, else beside the module or in the user's cache folder).
`solver.backends.kernel_load.load_kernels` loads or compiles them ahead, so a worker pays
that before its first job rather than inside it.
"""

from __future__ import annotations

from functools import cache

from ..errors import SolverError

# Options of every kernel: cached on disk, releasing the GIL (threads run disjoint parts),
# strict floating point, and numpy's error model (a division by zero gives inf or NaN as
# in the numpy reference, and no exception-raising code is compiled into the loops).
JIT_OPTIONS = {"cache": True, "nogil": True, "fastmath": False, "error_model": "numpy"}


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
