"""The one step-solver factory, keyed on (linear solver, backend, precision).

`make_step_solver(options, structure)` resolves `auto` (`resolve_name`), the backend of
`options.device` / `options.cpu_kernels` (`solver.backends.registry`) and the precision
(`float64`, `float32`, or `mixed`: float32 linear algebra refined in float64), and builds
the class `STEP_SOLVERS` names for that key; a key it lacks is a `SolverError` saying what
runs there. Ceres' `LinearSolver::Create` plays the same part.
"""

from __future__ import annotations

import importlib
import sys
from typing import Any

from ..backends.registry import COMPILED, NUMPY, OPENCL, backend_for
from ..errors import SolverError
from ..options import SolverOptions
from .base import StepSolver, StepSolverOptions
from .blas import blas_controller

# `auto` on a BA problem: dense_schur up to AUTO_DENSE_SCHUR_MAX_CAMERAS cameras, cholmod
# up to AUTO_CHOLMOD_MAX_CAMERAS, pcg above; measured in docs/benchmarks.md ("Choosing the
# step solver").
AUTO_DENSE_SCHUR_MAX_CAMERAS = 100
AUTO_CHOLMOD_MAX_CAMERAS = 4000
# Solvers of bundle-adjustment problems (built from the problem's structure) and of
# general ones (built from the options alone).
SCHUR_SOLVERS = ("cholmod", "dense_schur", "pcg")
GENERAL_SOLVERS = ("dense_qr", "lsmr", "minres", "sparse_qr")
PRECISIONS = ("float64", "float32", "mixed")
# What runs on an OpenCL device (bundle-adjustment problems only).
OPENCL_SOLVERS = ("pcg", "minres")
CPU = (NUMPY, COMPILED)


def _table() -> dict[tuple[str, str, str], str]:
    """(linear solver, backend, precision) -> "module:Class" under solver.linear. The
    direct solvers, lsmr and minres run their float64 path under `mixed`
    (docs/precision.md); sparse_qr factors in float64 whatever the precision (as cholmod)."""
    table: dict[tuple[str, str, str], str] = {}
    classes = {"cholmod": "cholmod:CholmodSchurSolver",
               "dense_schur": "dense_schur:DenseSchurSolver",
               "dense_qr": "dense_qr:DenseQRSolver", "lsmr": "lsmr:LSMRSolver",
               "minres": "minres:MinresSolver", "sparse_qr": "sparse_qr:SparseQRSolver"}
    for backend in CPU:
        for precision in PRECISIONS:
            for name, path in classes.items():
                table[name, backend, precision] = path
            table["pcg", backend, precision] = (
                "mixed_pcg:MixedImplicitSchurPCGSolver" if precision == "mixed"
                else "pcg:ImplicitSchurPCGSolver")
    for precision in PRECISIONS:
        table["pcg", OPENCL, precision] = (
            "opencl_pcg:MixedPrecisionPCGSolver" if precision == "mixed"
            else "opencl_pcg:OpenCLSchurPCGSolver")
        # minres under `mixed` runs its float64 path, as on the CPU.
        table["minres", OPENCL, precision] = "opencl_minres:OpenCLMinresSolver"
    return table


STEP_SOLVERS = _table()


def resolve_name(options: SolverOptions | StepSolverOptions, num_cameras: int | None) -> str:
    """The concrete solver `auto` stands for, for a BA problem or (None) a general one.

    On an OpenCL device pcg and minres run; `auto` is pcg there for BA problems.
    """
    if options.linear_solver != "auto":
        return options.linear_solver
    if num_cameras is None:
        return "dense_qr"
    if options.device != "cpu":
        return "pcg"
    if num_cameras <= AUTO_DENSE_SCHUR_MAX_CAMERAS:
        return "dense_schur"
    return "cholmod" if num_cameras <= AUTO_CHOLMOD_MAX_CAMERAS else "pcg"


def step_solver_class(name: str, backend: str, precision: str) -> type:
    """The class of the step solver for a key, or a SolverError naming what runs there."""
    path = STEP_SOLVERS.get((name, backend, precision))
    if path is None:
        if precision not in PRECISIONS:
            raise SolverError(f"precision {precision!r} has no single step solver (its "
                              "phases do: solver.precision.phases)")
        runs = sorted({n for n, b, _ in STEP_SOLVERS if b == backend})
        where = "an OpenCL device" if backend == OPENCL else f"the {backend} backend"
        raise SolverError(f"{where} runs only linear_solver={', '.join(map(repr, runs))}, "
                          f"not {name!r}")
    module, cls = path.split(":")
    name = f"{__package__}.{module}"
    loaded = name in sys.modules
    found = getattr(importlib.import_module(name), cls)
    if not loaded:
        # The module may have loaded a BLAS (CHOLMOD's, scipy's LAPACK): look again.
        blas_controller.cache_clear()
    return found


def preload(options: SolverOptions | StepSolverOptions, num_cameras: int | None) -> None:
    """Import the step solver `options` resolve to, and the libraries it factors with
    (CHOLMOD, scipy's LAPACK: ~150 ms), so a solve can start its clock after them: like
    Ceres' shared library, loading them is not solving. Only the one solver's libraries
    load, so a process that runs dense_schur never loads CHOLMOD."""
    options = StepSolverOptions.of(options)
    backend = backend_for(options.device, options.cpu_kernels).name
    precision = options.precision if options.precision in PRECISIONS else "float64"
    try:
        step_solver_class(resolve_name(options, num_cameras), backend, precision)
    except SolverError:
        return      # make_step_solver reports it, in the solve


def make_step_solver(options: SolverOptions | StepSolverOptions, structure: Any | None = None,
                     precision: str | None = None) -> StepSolver:
    """Build the step solver for `options` (`precision`, e.g. a phase's, in place of the
    options' own when given).

    `structure` is the BA evaluator (camera_index, point_index, num_cameras, num_points) for
    the Schur solvers; general problems pass None and get dense_qr or lsmr.
    """
    options = StepSolverOptions.of(options, precision)
    num_cameras = None if structure is None else structure.num_cameras
    name = resolve_name(options, num_cameras)
    backend = backend_for(options.device, options.cpu_kernels).name
    if backend == OPENCL and (name not in OPENCL_SOLVERS or structure is None):
        raise SolverError(f"device={options.device!r} runs only linear_solver='pcg' or "
                          f"'minres' on bundle-adjustment problems, not {name!r}")
    cls = step_solver_class(name, backend, options.precision)
    if name in SCHUR_SOLVERS or backend == OPENCL:
        if structure is None:
            raise ValueError(f"linear_solver={name!r} needs a bundle-adjustment problem")
        return cls(structure.camera_index, structure.point_index, structure.num_cameras,
                   structure.num_points, options)
    return cls(options)
