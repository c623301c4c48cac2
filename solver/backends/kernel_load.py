"""Loading the compiled kernels ahead of a solve, and saying what it cost.

Where the ahead-of-time module is current (`solver.backends.compiled`), loading is
importing it: nothing compiles. Under numba's JIT, the first process on an empty numba
cache compiles the kernels (seconds); later ones load them from the disk cache (a fraction
of a second). `load_kernels` does either for the dtypes and step solvers asked for, and
counts the compilations, so a worker's log and the CLI's summary can tell a cold start
from a warm one. Kernels it did not load compile (or load) on their first call.

numba compiles one function at a time per process (a global lock), so on an empty cache
with a second core the evaluator's kernels compile in a helper process while this one
compiles the Schur kernels; this process then loads the helper's from the cache.
"""

from __future__ import annotations

import os
import subprocess
import sys
import time
from collections.abc import Collection, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .compiled import AOT_MODULE, aot_manifest, numba_available

# The kernels' dtypes each precision runs (the solver's float32 phases and float32 steps).
PRECISION_DTYPES = {
    "float64": (np.float64,),
    "float32": (np.float32,),
    "mixed": (np.float64, np.float32),
    "float32-then-float64": (np.float32, np.float64),
}
ALL_DTYPES = (np.float64, np.float32)
# The directory holding the `solver` package, for the helper process's imports.
_ROOT = Path(__file__).resolve().parents[2]
_HELPER = ("from solver.backends.kernel_load import compile_evaluator; compile_evaluator()")


@dataclass(frozen=True)
class KernelLoad:
    """seconds: the load's wall time; compiled: compilations numba ran (0: all cached)."""

    seconds: float
    compiled: int
    ahead_of_time: bool = False

    def describe(self) -> str:
        """One line for a log or a summary."""
        if self.ahead_of_time:
            return f"compiled kernels: ahead-of-time build loaded in {self.seconds:.3f} s"
        if self.compiled:
            return (f"compiled kernels: compiled in {self.seconds:.1f} s (first run on this "
                    f"cache; {self.compiled} compilations, cached for the next runs)")
        return f"compiled kernels: loaded from cache in {self.seconds:.2f} s"


def _count(recorder: object) -> int:
    return sum(1 for _, e in recorder.buffer if e.is_start)


def _warm_evaluator(dtypes: tuple[type, ...]) -> None:
    """Load or compile the evaluator's kernels (camera model and Jacobian products)."""
    from . import numba_camera, numba_jacobian

    numba_camera.warm_up(dtypes)
    numba_jacobian.warm_up(dtypes)


def warm_all() -> None:
    """Run every kernel in every dtype and step solver under the JIT (the ahead-of-time
    build's list of signatures), the BAL reader's decimal conversion and the covariance's
    selected inversion."""
    from . import numba_inverse, numba_model, numba_schur, numba_text

    numba_schur.warm_up(ALL_DTYPES)
    numba_inverse.warm_up()
    numba_model.warm_up()
    numba_text.warm_up()
    _warm_evaluator(ALL_DTYPES)


def compile_evaluator() -> None:
    """The helper process: load or compile the evaluator's kernels in the dtypes named on
    the command line; prints how many compilations it ran."""
    from numba.core import event

    dtypes = tuple(np.dtype(name).type for name in sys.argv[1:])
    with event.install_recorder("numba:compile") as recorder:
        _warm_evaluator(dtypes)
    print(_count(recorder))


def _cache_is_empty(kernel: object) -> bool:
    """Whether numba's cache has no index file for `kernel` (a first run on this cache)."""
    try:
        return not os.path.exists(kernel._cache._cache_file._index_path)
    except AttributeError:      # another numba's internals: compile in this process
        return False


def _start_helper(dtypes: tuple[type, ...]) -> subprocess.Popen | None:
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(
        [str(_ROOT), *filter(None, [os.environ.get("PYTHONPATH")])])}
    try:
        return subprocess.Popen([sys.executable, "-c", _HELPER,
                                 *(np.dtype(d).name for d in dtypes)], env=env,
                                stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    except OSError:
        return None


def _helper_compilations(helper: subprocess.Popen | None) -> int:
    """Wait for the helper; its compilations (0 where it failed: this process then
    compiles what it left)."""
    if helper is None:
        return 0
    out, _ = helper.communicate()
    try:
        return int(out.split()[-1]) if helper.returncode == 0 else 0
    except (ValueError, IndexError):
        return 0


def load_kernels(dtypes: Sequence[type] | None = None,
                 solvers: Collection[str] | None = None) -> KernelLoad | None:
    """Load or compile the evaluator's kernels and the Schur kernels of `solvers`
    (`linear_solver` names; the others have none) in `dtypes`; None: every dtype, every
    solver. Returns None where no compiled kernels can run."""
    if aot_manifest() is not None:
        import importlib

        start = time.perf_counter()
        importlib.import_module(f"{__package__}.{AOT_MODULE}")
        return KernelLoad(time.perf_counter() - start, 0, ahead_of_time=True)
    if not numba_available():
        return None
    from numba.core import event

    from ..linear.compiled_schur import SCHUR_SOLVERS
    from . import numba_camera, numba_model, numba_schur

    dtypes = ALL_DTYPES if dtypes is None else tuple(dtypes)
    schur = SCHUR_SOLVERS if solvers is None else tuple(s for s in SCHUR_SOLVERS
                                                         if s in solvers)
    start = time.perf_counter()
    helper = (_start_helper(dtypes) if schur and (os.cpu_count() or 1) > 1
              and _cache_is_empty(numba_camera.evaluate_kernel) else None)
    with event.install_recorder("numba:compile") as recorder:
        if schur:
            numba_schur.warm_up(dtypes, schur)
        if solvers is None:
            numba_model.warm_up()
        compiled = _helper_compilations(helper)
        _warm_evaluator(dtypes)
    return KernelLoad(time.perf_counter() - start, compiled + _count(recorder))
