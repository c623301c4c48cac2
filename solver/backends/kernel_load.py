"""Loading the compiled kernels ahead of a solve, and saying what it cost.

The first process on an empty numba cache compiles every kernel (seconds); later ones
load them from the disk cache (a fraction of a second). `load_kernels` does either and
counts the compilations, so a worker's log and the CLI's summary can tell a cold start
from a warm one.
"""

from __future__ import annotations

import importlib
import inspect
import time
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from .compiled import KERNEL_MODULES, numba_available

# The kernels' dtypes each precision runs (the solver's float32 phases and float32 steps).
PRECISION_DTYPES = {
    "float64": (np.float64,),
    "float32": (np.float32,),
    "mixed": (np.float64, np.float32),
    "float32-then-float64": (np.float32, np.float64),
}


@dataclass(frozen=True)
class KernelLoad:
    """seconds: the load's wall time; compiled: compilations numba ran (0: all cached)."""

    seconds: float
    compiled: int

    def describe(self) -> str:
        """One line for a log or a summary."""
        if self.compiled:
            return (f"compiled kernels: compiled in {self.seconds:.1f} s (first run on this "
                    f"cache; {self.compiled} compilations, cached for the next runs)")
        return f"compiled kernels: loaded from cache in {self.seconds:.2f} s"


def load_kernels(dtypes: Sequence[type] | None = None) -> KernelLoad | None:
    """Call every kernel module's `warm_up` (for `dtypes` where it takes them, else for
    all its dtypes); None where numba is missing."""
    if not numba_available():
        return None
    from numba.core import event

    start = time.perf_counter()
    with event.install_recorder("numba:compile") as recorder:
        for name in KERNEL_MODULES:
            warm_up = importlib.import_module(name).warm_up
            if dtypes is not None and "dtypes" in inspect.signature(warm_up).parameters:
                warm_up(dtypes=tuple(dtypes))
            else:
                warm_up()
    compiled = sum(1 for _, e in recorder.buffer if e.is_start)
    return KernelLoad(time.perf_counter() - start, compiled)
