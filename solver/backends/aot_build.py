"""Building the ahead-of-time kernel module (`python -m solver kernels`).

numba compiles the same kernel source it runs under its JIT into one extension module with
`numba.pycc`, for this machine's CPU. The signatures are the ones the solver calls: the
kernels' `warm_up` functions run every one under the JIT first, and each dispatcher's
signatures are exported. The exports release the GIL and use numpy's error model, as the
JIT's kernels do (`JIT_OPTIONS`); helper functions are compiled into the kernels that
call them with their own options. A manifest beside the module records the source digest
and, per kernel, which export serves which argument types (`compiled.argument_key`).

The build runs in a child process with `FAISCEAU_KERNELS=jit`, so the kernels there are
numba dispatchers whatever this process has loaded.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

from .compiled import AOT_MODULE, MANIFEST, MODE_VARIABLE, PACKAGE_DIR

_ROOT = Path(__file__).resolve().parents[2]


@dataclass(frozen=True)
class AotBuild:
    """seconds: the build's wall time; exports: signatures compiled; error: why it failed."""

    seconds: float
    exports: int
    error: str = ""

    def describe(self) -> str:
        """One line for the CLI."""
        if self.error:
            return f"ahead-of-time kernels: not built ({self.error})"
        return (f"ahead-of-time kernels: built {self.exports} signatures in "
                f"{self.seconds:.1f} s into {PACKAGE_DIR}")


def _type_key(numba_type: object) -> str:
    """`compiled.argument_key` of the values numba types as `numba_type`."""
    from numba.core import types
    from numba.np.numpy_support import as_dtype

    if isinstance(numba_type, types.Array):
        writable = "w" if numba_type.mutable else "r"
        return f"{as_dtype(numba_type.dtype).str}{numba_type.ndim}{numba_type.layout}{writable}"
    return as_dtype(numba_type).str


def _patch_flags() -> None:
    """Make pycc compile its exports as JIT_OPTIONS compiles kernels: releasing the GIL,
    numpy's error model (pycc's own flags hold the GIL and raise on division by zero)."""
    import numba.pycc.compiler as pycc_compiler
    from numba.core.compiler import Flags

    class KernelFlags(Flags):
        def __init__(self, *args: object, **kwargs: object) -> None:
            super().__init__(*args, **kwargs)
            self.release_gil = True
            self.error_model = "numpy"

    pycc_compiler.Flags = KernelFlags


def _build_here() -> int:
    """The child process: warm every kernel under the JIT, export its signatures, compile,
    install the module and then its manifest. Prints the number of exports."""
    import numpy as np
    from numba.pycc import CC

    from . import compiled
    from .kernel_load import warm_all

    warm_all()
    _patch_flags()
    cc = CC(AOT_MODULE)
    cc.target_cpu = "host"
    cc.verbose = False
    kernels: dict[str, list[list[object]]] = {}
    for dispatcher in compiled.ENTRY_POINTS:
        func = dispatcher.py_func
        entries = kernels.setdefault(f"{func.__module__}.{func.__name__}", [])
        short = func.__module__.rsplit(".", 1)[-1]
        for number, args in enumerate(dispatcher.signatures):
            signature = dispatcher.overloads[args].signature
            name = f"{short}__{func.__name__}__{number}"
            cc.export(name, signature)(func)
            entries.append([[_type_key(t) for t in args], name])
    with tempfile.TemporaryDirectory() as tmp:
        cc.output_dir = tmp
        cc.compile()
        built = next(Path(tmp).glob(f"{AOT_MODULE}*"))
        target = PACKAGE_DIR / built.name
        shutil.copyfile(built, target.with_suffix(".tmp"))
        os.replace(target.with_suffix(".tmp"), target)
    manifest = {"digest": compiled.source_digest(), "numpy": np.__version__,
                "kernels": kernels}
    staged = MANIFEST.with_suffix(".tmp")
    staged.write_text(json.dumps(manifest, indent=1))
    os.replace(staged, MANIFEST)
    count = sum(len(entries) for entries in kernels.values())
    print(count)
    return count


def build() -> AotBuild:
    """Build the ahead-of-time module in a child process; what it built or why not."""
    start = time.perf_counter()
    env = {**os.environ, MODE_VARIABLE: "jit", "PYTHONPATH": os.pathsep.join(
        [str(_ROOT), *filter(None, [os.environ.get("PYTHONPATH")])])}
    done = subprocess.run([sys.executable, "-m", "solver.backends.aot_build"], env=env,
                          capture_output=True, text=True)
    seconds = time.perf_counter() - start
    if done.returncode != 0:
        lines = (done.stderr or done.stdout).strip().splitlines()
        return AotBuild(seconds, 0, lines[-1] if lines else f"exit {done.returncode}")
    return AotBuild(seconds, int(done.stdout.split()[-1]))


if __name__ == "__main__":
    import warnings

    warnings.filterwarnings("ignore", module="numba")
    sys.exit(0 if _build_here() else 1)
