"""The backends a step runs on, registered in one place.

Each `Backend` names the `device` option values it serves (its grammar), how to tell
whether it can run here (discovery) and the evaluator a solve on it uses:

- `numpy`: device `cpu`, the vectorized reference implementation; always there.
- `compiled`: device `cpu` with the numba kernels (`cpu_kernels`: compiled, or auto where
  numba imports; `solver.backends.compiled.use_compiled`).
- `opencl`: device `opencl` or `opencl:PLATFORM:DEVICE` (indices or name substrings); the
  usable devices are `solver.backends.opencl.devices()`.

`backend_for(device, cpu_kernels)` picks one; `solver.linear.factory` keys the step
solvers on it.
"""

from __future__ import annotations

import re
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

NUMPY, COMPILED, OPENCL = "numpy", "compiled", "opencl"


def _numpy_available() -> bool:
    return True


def _compiled_available() -> bool:
    from .compiled import numba_available

    return numba_available()


def _opencl_available() -> bool:
    from .opencl import devices

    return bool(devices())


def _cpu_evaluator(problem: Any, options: Any, block_dtype: np.dtype | None = None) -> Any:
    from ..evaluator import BundleAdjustmentEvaluator

    return BundleAdjustmentEvaluator(problem, options)


def _opencl_evaluator(problem: Any, options: Any, block_dtype: np.dtype | None = None) -> Any:
    from .opencl_evaluator import OpenCLEvaluator

    return OpenCLEvaluator(problem, options, block_dtype)


@dataclass(frozen=True)
class Backend:
    """One backend: its name, the `device` values it serves, discovery, evaluator."""

    name: str
    device_grammar: str
    device_pattern: re.Pattern[str]
    available: Callable[[], bool]
    make_evaluator: Callable[..., Any]

    def serves(self, device: str) -> bool:
        """Whether `device` (a `device` option value) is one of this backend's."""
        return self.device_pattern.fullmatch(device) is not None


BACKENDS: dict[str, Backend] = {
    NUMPY: Backend(NUMPY, "cpu", re.compile("cpu"), _numpy_available, _cpu_evaluator),
    COMPILED: Backend(COMPILED, "cpu", re.compile("cpu"), _compiled_available,
                      _cpu_evaluator),
    OPENCL: Backend(OPENCL, "opencl[:PLATFORM:DEVICE]", re.compile(r"opencl(:[^:]+:[^:]+)?"),
                    _opencl_available, _opencl_evaluator),
}


def is_device(device: str) -> bool:
    """Whether `device` is in some backend's grammar (the `device` option's check)."""
    return any(backend.serves(device) for backend in BACKENDS.values())


def backend_for(device: str, cpu_kernels: str = "auto") -> Backend:
    """The backend of a `device` option value (and, on the CPU, of `cpu_kernels`)."""
    if BACKENDS[OPENCL].serves(device):
        return BACKENDS[OPENCL]
    if not BACKENDS[NUMPY].serves(device):
        grammars = ", ".join(dict.fromkeys(b.device_grammar for b in BACKENDS.values()))
        raise ValueError(f"device {device!r}: expected one of {grammars}")
    from .compiled import use_compiled

    return BACKENDS[COMPILED if use_compiled(cpu_kernels) else NUMPY]
