"""The compiled CPU backend: which kernels run, and how they were compiled.

`SolverOptions.cpu_kernels` chooses: "compiled" runs the kernels (a `SolverError` says so
when none can run), "numpy" runs the vectorized reference implementation, "auto" runs the
kernels where they can run.

The kernels are numba functions, compiled one of two ways from the same source:

- ahead of time (`python -m solver kernels`, `solver.backends.aot_build`): one extension
  module, `solver/backends/_aot_kernels*.so`, with every signature the solver calls. A
  process that uses it never imports numba (0.3 s and ~100 MiB) and loads nothing from a
  JIT cache: the module imports in a millisecond. It is used while its manifest's digest
  matches the kernels' source, so an edited kernel is never run from a stale build.
- just in time (numba's `@njit(cache=True)`), where no current ahead-of-time build exists
  or `FAISCEAU_KERNELS=jit`: compiled on first use, then loaded from numba's disk cache
  (`NUMBA_CACHE_DIR`). `solver.backends.kernel_load.load_kernels` does that ahead of a job.

`kernel` marks a function Python calls; `helper` one only kernels call.
"""

from __future__ import annotations

import hashlib
import importlib
import importlib.util
import json
import os
from collections.abc import Callable
from functools import cache
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import SolverError

# Options of every kernel: cached on disk, releasing the GIL (threads run disjoint parts),
# strict floating point, and numpy's error model (a division by zero gives inf or NaN as
# in the numpy reference, and no exception-raising code is compiled into the loops).
JIT_OPTIONS = {"cache": True, "nogil": True, "fastmath": False, "error_model": "numpy"}
# The modules holding kernels, the ahead-of-time module and its manifest.
KERNEL_MODULES = ("numba_camera", "numba_inverse", "numba_jacobian", "numba_model",
                  "numba_schur", "numba_text")
AOT_MODULE = "_aot_kernels"
PACKAGE_DIR = Path(__file__).resolve().parent
MANIFEST = PACKAGE_DIR / f"{AOT_MODULE}.json"
# FAISCEAU_KERNELS=jit runs numba's JIT even where an ahead-of-time build is current.
MODE_VARIABLE = "FAISCEAU_KERNELS"

# The kernels (entry points) defined in this process under the JIT, for the build.
ENTRY_POINTS: list[Any] = []


def _cpu_flags() -> bytes:
    """This CPU's feature flags (Linux), since the module is compiled for this CPU."""
    try:
        with open("/proc/cpuinfo", "rb") as info:
            return next((line for line in info if line.startswith(b"flags")), b"")
    except OSError:
        return b""


def source_digest() -> str:
    """sha256 of everything the ahead-of-time module is compiled from and for: the kernel
    modules, this module (the compile options), numpy's version (its C ABI) and the CPU's
    features (the code uses every instruction this CPU has)."""
    digest = hashlib.sha256(np.__version__.encode() + _cpu_flags())
    for name in (*KERNEL_MODULES, "compiled"):
        digest.update((PACKAGE_DIR / f"{name}.py").read_bytes())
    return digest.hexdigest()


@cache
def aot_manifest() -> dict[str, Any] | None:
    """The current ahead-of-time build's manifest, or None (none built, stale, or the JIT
    asked for): {"digest", "kernels": {module.name: [[argument keys, export], ...]}}."""
    if os.environ.get(MODE_VARIABLE, "").lower() == "jit":
        return None
    try:
        manifest = json.loads(MANIFEST.read_text())
    except (OSError, ValueError):
        return None
    if manifest.get("digest") != source_digest():
        return None
    if importlib.util.find_spec(f"{__package__}.{AOT_MODULE}") is None:
        return None
    return manifest


def argument_key(value: object) -> str:
    """The type of one kernel argument as the ahead-of-time exports are keyed: arrays by
    dtype, dimensions, layout and writability, scalars by dtype (as numba types them)."""
    if isinstance(value, np.ndarray):
        flags = value.flags
        layout = "C" if flags.c_contiguous else "F" if flags.f_contiguous else "A"
        return f"{value.dtype.str}{value.ndim}{layout}{'w' if flags.writeable else 'r'}"
    if isinstance(value, bool | np.bool_):
        return "|b1"
    if isinstance(value, int):
        return "<i8"
    if isinstance(value, float):
        return "<f8"
    if isinstance(value, np.generic):
        return value.dtype.str
    return type(value).__name__


class AotKernel:
    """One kernel from the ahead-of-time module: calls the export whose signature the
    arguments have."""

    def __init__(self, func: Callable[..., Any], exports: list[list[Any]]) -> None:
        self.py_func = func
        self.__name__ = func.__name__
        self.__doc__ = func.__doc__
        self._exports = {tuple(keys): name for keys, name in exports}
        self._overloads: dict[tuple[str, ...], Callable[..., Any]] | None = None

    def _load(self) -> dict[tuple[str, ...], Callable[..., Any]]:
        module = importlib.import_module(f"{__package__}.{AOT_MODULE}")
        self._overloads = {keys: getattr(module, name) for keys, name in self._exports.items()}
        return self._overloads

    def __call__(self, *args: Any) -> Any:
        overloads = self._overloads if self._overloads is not None else self._load()
        key = tuple(argument_key(a) for a in args)
        try:
            function = overloads[key]
        except KeyError:
            raise SolverError(
                f"the ahead-of-time kernels have no {self.__name__}{key}: rebuild them "
                f"(python -m solver kernels) or run {MODE_VARIABLE}=jit") from None
        return function(*args)


def _jit(func: Callable[..., Any], options: dict[str, Any]) -> Any:
    from numba import njit

    return njit(**{**JIT_OPTIONS, **options})(func)


def kernel(func: Callable[..., Any]) -> Any:
    """Decorator of a kernel Python calls: its ahead-of-time export where the build is
    current, else numba's JIT."""
    manifest = aot_manifest()
    if manifest is not None:
        exports = manifest["kernels"].get(f"{func.__module__}.{func.__name__}")
        if exports:
            return AotKernel(func, exports)
    dispatcher = _jit(func, {})
    ENTRY_POINTS.append(dispatcher)
    return dispatcher


def helper(func: Callable[..., Any] | None = None, **options: Any) -> Any:
    """Decorator of a function only kernels call (`options` override JIT_OPTIONS): left as
    Python where the kernels run ahead-of-time (compiled into them), JIT-compiled else."""
    def wrap(f: Callable[..., Any]) -> Any:
        return f if aot_manifest() is not None else _jit(f, options)

    return wrap if func is None else wrap(func)


@cache
def numba_available() -> bool:
    """Whether numba imports in this process."""
    try:
        import numba  # noqa: F401
    except ImportError:
        return False
    return True


def kernels_available() -> bool:
    """Whether the compiled kernels can run here: a current ahead-of-time build, or numba."""
    return aot_manifest() is not None or numba_available()


def use_compiled(cpu_kernels: str) -> bool:
    """Whether the CPU hot loops run compiled for this `cpu_kernels` option value."""
    if cpu_kernels == "numpy":
        return False
    if cpu_kernels == "compiled" and not kernels_available():
        raise SolverError("cpu_kernels='compiled' needs numba: pip install numba "
                          "(or use cpu_kernels='numpy')")
    return kernels_available()
