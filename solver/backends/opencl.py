"""OpenCL devices: discovery, selection by the `device` option, cached contexts and programs.

pyopencl is optional (the `[opencl]` extra): it is imported on first use, and every failure
to find or use a device is a `DeviceError` naming what was asked for and what exists.
A device is offered only once it has built a tiny kernel (`probe_error`): a runtime may list
a device its compiler cannot build for.
A context and queue are made once per device and a program is built once per device,
source and floating-point type, so repeated solves in one process (a worker) compile
nothing after the first.
"""

from __future__ import annotations

import logging
import threading
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..errors import DeviceError, SolverError

log = logging.getLogger(__name__)
_LOCK = threading.Lock()
_CONTEXTS: dict[tuple[int, int], DeviceContext] = {}


def _cl() -> Any:
    """The pyopencl module, or a DeviceError saying how to get it."""
    try:
        import pyopencl
    except ImportError as exc:
        raise DeviceError("device=opencl needs pyopencl: pip install 'faisceau[opencl]' "
                          f"({exc})") from None
    return pyopencl


def _platforms() -> list[Any]:
    cl = _cl()
    try:
        return list(cl.get_platforms())
    except cl.Error:
        return []  # no ICD installed: pyopencl raises PLATFORM_NOT_FOUND_KHR


def _platform_devices(platform: Any) -> list[Any]:
    cl = _cl()
    try:
        return list(platform.get_devices())
    except cl.Error:
        return []


# Built once per device before the device is offered: an OpenCL runtime can list a device
# whose compiler cannot build for it (the PoCL inside the pyopencl wheel, LLVM 14, fails
# with "unknown target CPU" on CPUs newer than it knows).
PROBE_SOURCE = "__kernel void probe(__global float *a) { a[get_global_id(0)] = 1.0f; }"
_PROBES: dict[tuple[int, int], str | None] = {}


def _compiler_error(exc: Exception) -> str:
    """The compiler's own `error:` lines of a failed build, else the exception's text."""
    text = str(exc)
    lines = [line.strip() for line in text.splitlines() if "error" in line.lower()
             and "clBuildProgram failed" not in line]
    return "; ".join(dict.fromkeys(lines)) or " ".join(text.split())[:300]


def probe_error(device: Any) -> str | None:
    """Why `device` cannot run kernels (its compiler's error), or None when it can.

    Builds `PROBE_SOURCE` once per device and process; a failure is logged once.
    """
    key = (int(device.platform.int_ptr), int(device.int_ptr))
    with _LOCK:
        if key not in _PROBES:
            cl = _cl()
            try:
                context = cl.Context([device])
                cl.Program(context, PROBE_SOURCE).build()
                _PROBES[key] = None
            except cl.Error as exc:
                _PROBES[key] = _compiler_error(exc)
                log.warning("OpenCL device %r (%s) is left out: it cannot build kernels: %s",
                            device.name.strip(), device.platform.name.strip(), _PROBES[key])
        return _PROBES[key]


@dataclass(frozen=True)
class _Found:
    """One device as the runtime lists it, with its build probe's verdict."""

    platform_index: int
    platform: Any
    device_index: int
    device: Any
    error: str | None

    @property
    def spec(self) -> str:
        return f"opencl:{self.platform_index}:{self.device_index}"

    @property
    def label(self) -> str:
        version = " ".join(self.platform.version.split()[2:4])  # e.g. "PoCL 3.1+debian"
        return (f"{self.spec} ({self.platform.name.strip()} {version} / "
                f"{self.device.name.strip()})")


def _enumerate() -> list[_Found]:
    """Every listed device, probed; specs keep the runtime's indices."""
    return [_Found(p, platform, d, device, probe_error(device))
            for p, platform in enumerate(_platforms())
            for d, device in enumerate(_platform_devices(platform))]


def has_fp64(device: Any) -> bool:
    """Whether the device does double precision (cl_khr_fp64 or a double config)."""
    return "cl_khr_fp64" in device.extensions.split() or bool(
        getattr(device, "double_fp_config", 0))


def device_type(device: Any) -> str:
    """"cpu", "gpu", "accelerator" or "custom" (PoCL also sets the ALL bit, not a kind)."""
    cl = _cl()
    kinds = [k for k in ("GPU", "ACCELERATOR", "CPU", "CUSTOM")
             if device.type & getattr(cl.device_type, k)]
    return kinds[0].lower() if kinds else "other"


def devices() -> list[dict[str, Any]]:
    """Every usable OpenCL device of this machine, one dict each (empty without
    pyopencl/ICD). A device whose build probe fails is left out (`unusable_devices`).

    Keys: spec ("opencl:P:D", usable as the `device` option), platform_index, platform,
    device_index, device, type, fp64, global_memory_bytes, compute_units, version.
    """
    try:
        found = _enumerate()
    except SolverError:
        return []
    return [{
        "spec": f.spec,
        "platform_index": f.platform_index,
        "platform": f.platform.name.strip(),
        "device_index": f.device_index,
        "device": f.device.name.strip(),
        "type": device_type(f.device),
        "fp64": has_fp64(f.device),
        "global_memory_bytes": int(f.device.global_mem_size),
        "compute_units": int(f.device.max_compute_units),
        "version": f.device.version.strip(),
    } for f in found if f.error is None]


def unusable_devices() -> list[dict[str, str]]:
    """The listed devices left out because they cannot build kernels: spec, platform,
    device and the compiler's error."""
    try:
        found = _enumerate()
    except SolverError:
        return []
    return [{"spec": f.spec, "platform": f.platform.name.strip(),
             "device": f.device.name.strip(), "error": f.error}
            for f in found if f.error is not None]


def _matches(selector: str, index: int, name: str) -> bool:
    """A selector is an index or a case-insensitive name substring."""
    if selector.isdigit():
        return int(selector) == index
    return selector.lower() in name.lower()


def select_device(spec: str) -> Any:
    """The usable pyopencl device named by a `device` option value ("opencl" or
    "opencl:P:D"); a DeviceError names what was asked, what exists and why a matching
    device cannot be used."""
    parts = spec.split(":")
    if parts[0] != "opencl" or len(parts) not in (1, 3):
        raise DeviceError(f"device {spec!r} is not an OpenCL device (opencl or opencl:P:D)")
    found = _enumerate()
    matching = [f for f in found if len(parts) == 1 or (
        _matches(parts[1], f.platform_index, f.platform.name)
        and _matches(parts[2], f.device_index, f.device.name))]
    usable = [f for f in matching if f.error is None]
    if usable:
        return usable[0].device
    if matching:
        reasons = "; ".join(f"{f.label} cannot build OpenCL kernels: {f.error}"
                            for f in matching)
        raise DeviceError(f"no usable OpenCL device for {spec!r}: {reasons}. Install an "
                          "OpenCL platform whose compiler knows this machine (on Debian: "
                          "apt-get install pocl-opencl-icd) or use device=cpu")
    available = ", ".join(f.label for f in found if f.error is None) or "none"
    raise DeviceError(f"no OpenCL device matches {spec!r}; available: {available}")


def _c_type(dtype: np.dtype) -> str:
    return "double" if np.dtype(dtype) == np.float64 else "float"


def program_preamble(dtype: np.dtype, fp64: bool, jacobian_dtype: np.dtype | None = None,
                     residual_dtype: np.dtype | None = None) -> str:
    """The typedefs prepended to every kernel source: `real`, the type of the buffers;
    `acc_real`, the type per-step accumulations and small factorizations compute in
    (double wherever the device has it, so a float32 step loses no cond(V_p) digits there);
    `jac_real`, the type of the Jacobian blocks (`real` unless given); `res_real`, that of
    the residual a step reads (`jac_real` unless given: `mixed` on OpenCL keeps float32
    blocks beside the float64 residual)."""
    real = _c_type(dtype)
    acc = "double" if fp64 else real
    jac = real if jacobian_dtype is None else _c_type(jacobian_dtype)
    res = jac if residual_dtype is None else _c_type(residual_dtype)
    pragma = "#pragma OPENCL EXTENSION cl_khr_fp64 : enable\n" if fp64 else ""
    return (f"{pragma}typedef {real} real;\ntypedef {acc} acc_real;\n"
            f"typedef {jac} jac_real;\ntypedef {res} res_real;\n")


# Prepended after the typedefs: how a work-group's items share out a range [first, end) of
# a camera's observations (or runs). On CPU devices (CONTIGUOUS_ITEMS) each item takes one
# contiguous chunk: the thread that runs the group's items one after the other then walks
# memory in order (PoCL: float32 camera_product 8.1 -> 4.8 ms at 10^6 observations). On
# GPUs item lid takes every size-th, so neighbouring items read neighbouring observations
# (coalesced). Either way the loop is `for (t = lo; t < hi; t += stride)`.
ITEM_RANGE_SOURCE = r"""
void item_range(int first, int end, int lid, int size, int *lo, int *hi, int *stride)
{
#ifdef CONTIGUOUS_ITEMS
    int chunk = (end - first + size - 1) / size;
    *lo = min(first + lid * chunk, end);
    *hi = min(*lo + chunk, end);
    *stride = 1;
#else
    *lo = first + lid;
    *hi = end;
    *stride = size;
#endif
}
"""


@dataclass
class DeviceContext:
    """One device's context and in-order queue, and the programs built on it."""

    device: Any
    context: Any
    queue: Any
    fp64: bool
    programs: dict[tuple[str, ...], Any] = field(default_factory=dict)

    @property
    def name(self) -> str:
        return self.device.name.strip()

    def program(self, source: str, dtype: np.dtype, jacobian_dtype: np.dtype | None = None,
                residual_dtype: np.dtype | None = None) -> Any:
        """`source` built for `dtype` (float32 or float64; `jacobian_dtype` that of
        `jac_real`, `dtype` by default, `residual_dtype` that of `res_real`,
        `jacobian_dtype` by default) once per context."""
        dtype = np.dtype(dtype)
        jacobian_dtype = dtype if jacobian_dtype is None else np.dtype(jacobian_dtype)
        residual_dtype = (jacobian_dtype if residual_dtype is None
                          else np.dtype(residual_dtype))
        if np.float64 in (dtype, jacobian_dtype, residual_dtype) and not self.fp64:
            raise DeviceError(f"OpenCL device {self.name!r} has no cl_khr_fp64: use "
                              "precision=float32")
        key = (source, dtype.name, jacobian_dtype.name, residual_dtype.name)
        with _LOCK:
            if key not in self.programs:
                cpu = bool(self.device.type & _cl().device_type.CPU)
                header = (program_preamble(dtype, self.fp64, jacobian_dtype, residual_dtype)
                          + ("#define CONTIGUOUS_ITEMS\n" if cpu else "") + ITEM_RANGE_SOURCE)
                cl = _cl()
                try:
                    self.programs[key] = cl.Program(self.context, header + source).build()
                except cl.Error as exc:
                    raise DeviceError(f"OpenCL build failed on {self.name!r}: {exc}") from None
            return self.programs[key]


def get_context(spec: str) -> DeviceContext:
    """The cached DeviceContext of the device named by `spec`."""
    device = select_device(spec)
    key = (int(device.platform.int_ptr), int(device.int_ptr))
    with _LOCK:
        if key not in _CONTEXTS:
            cl = _cl()
            context = cl.Context([device])
            _CONTEXTS[key] = DeviceContext(device, context, cl.CommandQueue(context),
                                           has_fp64(device))
        return _CONTEXTS[key]
