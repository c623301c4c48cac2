"""BLAS threading around step solvers (threadpoolctl; a no-op without it).

On a loaded 2-core machine OpenBLAS's spinning helper thread made whole solves 3-8x slower,
and its multithreaded norms of short vectors ~800x slower (10 ms against 12 us for 86 000
entries); small factorizations and level-1 operations gain nothing from a second thread.
"""

from __future__ import annotations

from collections.abc import Callable
from contextlib import AbstractContextManager, nullcontext
from functools import cache
from typing import Any

# Up to this many cameras the factorization's BLAS calls (CHOLMOD's supernodal kernels,
# LAPACK potrf on S of order <= 1350) gain nothing from a second thread.
SINGLE_THREAD_BLAS_MAX_CAMERAS = 150


@cache
def blas_controller() -> Any | None:
    """threadpoolctl's handle on the loaded BLAS libraries, or None without threadpoolctl.

    Built once (scanning the loaded libraries takes ~10 ms), after the libraries the
    factorizations use (CHOLMOD's, scipy's LAPACK) are loaded: `factory` calls it.
    """
    try:
        from threadpoolctl import ThreadpoolController
    except ImportError:
        return None
    return ThreadpoolController().select(user_api="blas")


def single_threaded_blas() -> AbstractContextManager:
    """A context limiting BLAS to one thread (for level-1 heavy loops such as LSMR's)."""
    controller = blas_controller()
    return nullcontext() if controller is None else controller.limit(limits=1)


def factorization_blas(num_cameras: int) -> Callable[[], AbstractContextManager]:
    """The context to run a step's factorization in: one BLAS thread for small S."""
    if blas_controller() is None or num_cameras > SINGLE_THREAD_BLAS_MAX_CAMERAS:
        return nullcontext
    return single_threaded_blas
