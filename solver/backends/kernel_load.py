"""Loading the compiled kernels ahead of a solve, and saying what it cost.

The first process on an empty numba cache compiles the kernels (seconds); later ones load
them from the disk cache (a fraction of a second). `load_kernels` does either for the
dtypes and step solvers asked for, and counts the compilations, so a worker's log and the
CLI's summary can tell a cold start from a warm one. Kernels it did not load compile (or
load) on their first call.
"""

from __future__ import annotations

import time
from collections.abc import Collection, Sequence
from dataclasses import dataclass

import numpy as np

from .compiled import numba_available

# The kernels' dtypes each precision runs (the solver's float32 phases and float32 steps).
PRECISION_DTYPES = {
    "float64": (np.float64,),
    "float32": (np.float32,),
    "mixed": (np.float64, np.float32),
    "float32-then-float64": (np.float32, np.float64),
}
ALL_DTYPES = (np.float64, np.float32)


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


def load_kernels(dtypes: Sequence[type] | None = None,
                 solvers: Collection[str] | None = None) -> KernelLoad | None:
    """Load or compile the evaluator's kernels and the Schur kernels of `solvers`
    (`linear_solver` names; the others have none) in `dtypes`; None: every dtype, every
    solver. Returns None where numba is missing."""
    if not numba_available():
        return None
    from numba.core import event

    from ..linear.compiled_schur import SCHUR_SOLVERS
    from . import numba_camera, numba_jacobian, numba_schur

    dtypes = ALL_DTYPES if dtypes is None else tuple(dtypes)
    schur = SCHUR_SOLVERS if solvers is None else tuple(s for s in SCHUR_SOLVERS
                                                         if s in solvers)
    start = time.perf_counter()
    with event.install_recorder("numba:compile") as recorder:
        numba_camera.warm_up(dtypes)
        numba_jacobian.warm_up(dtypes)
        if schur:
            numba_schur.warm_up(dtypes, schur)
    compiled = sum(1 for _, e in recorder.buffer if e.is_start)
    return KernelLoad(time.perf_counter() - start, compiled)
