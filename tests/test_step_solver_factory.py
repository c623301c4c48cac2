"""The step-solver factory: its (linear solver, backend, precision) choices, its errors,
the narrow options it builds solvers with, and the backend registry it reads."""

from __future__ import annotations

from dataclasses import FrozenInstanceError
from types import SimpleNamespace

import numpy as np
import pytest

from solver.backends.compiled import numba_available
from solver.backends.registry import BACKENDS, COMPILED, NUMPY, OPENCL, backend_for
from solver.errors import SolverError
from solver.linear.base import StepSolverOptions
from solver.linear.factory import STEP_SOLVERS, make_step_solver, step_solver_class
from solver.options import SolverOptions

STRUCTURE = SimpleNamespace(camera_index=np.array([0, 1, 0, 1, 1, 0]),
                            point_index=np.array([0, 0, 1, 1, 2, 2]),
                            num_cameras=2, num_points=3)


@pytest.mark.parametrize(("linear_solver", "precision", "expected"), [
    ("pcg", "float64", "ImplicitSchurPCGSolver"),
    ("pcg", "float32", "ImplicitSchurPCGSolver"),
    ("pcg", "mixed", "MixedImplicitSchurPCGSolver"),
    ("cholmod", "mixed", "CholmodSchurSolver"),
    ("dense_schur", "float32", "DenseSchurSolver"),
    ("auto", "float64", "DenseSchurSolver"),
])
def test_bundle_adjustment_choices(linear_solver, precision, expected):
    options = SolverOptions(linear_solver=linear_solver, cpu_kernels="numpy")
    solver = make_step_solver(options, STRUCTURE, precision)
    assert type(solver).__name__ == expected
    assert solver.options.precision == precision


@pytest.mark.parametrize(("linear_solver", "expected"), [
    ("auto", "DenseQRSolver"), ("dense_qr", "DenseQRSolver"), ("lsmr", "LSMRSolver")])
def test_general_problem_choices(linear_solver, expected):
    solver = make_step_solver(SolverOptions(linear_solver=linear_solver))
    assert type(solver).__name__ == expected


def test_opencl_keys_name_the_device_solvers():
    """Looked up without a device: the classes, not instances."""
    assert step_solver_class("pcg", OPENCL, "float32").__name__ == "OpenCLSchurPCGSolver"
    assert step_solver_class("pcg", OPENCL, "mixed").__name__ == "MixedPrecisionPCGSolver"
    assert step_solver_class("minres", OPENCL, "mixed").__name__ == "OpenCLMinresSolver"
    assert {key[0] for key in STEP_SOLVERS if key[1] == OPENCL} == {"pcg", "minres"}


@pytest.mark.parametrize("linear_solver", ["cholmod", "dense_schur", "lsmr", "dense_qr"])
def test_opencl_with_another_solver_is_refused_before_any_device_is_opened(linear_solver):
    options = SolverOptions(device="opencl", linear_solver=linear_solver)
    with pytest.raises(SolverError, match=f"runs only linear_solver='pcg'.*'{linear_solver}'"):
        make_step_solver(options, STRUCTURE)


def test_opencl_pcg_needs_a_bundle_adjustment_problem():
    with pytest.raises(SolverError, match="bundle-adjustment problems"):
        make_step_solver(SolverOptions(device="opencl", linear_solver="pcg"))


def test_schur_solver_without_structure_and_a_phased_precision_are_errors():
    with pytest.raises(ValueError, match="needs a bundle-adjustment problem"):
        make_step_solver(SolverOptions(linear_solver="cholmod"))
    with pytest.raises(SolverError, match="no single step solver"):
        make_step_solver(SolverOptions(precision="float32-then-float64",
                                       linear_solver="pcg"), STRUCTURE)
    with pytest.raises(SolverError, match="OpenCL device runs only linear_solver='minres', "
                       "'pcg', not 'cholmod'"):
        step_solver_class("cholmod", OPENCL, "float64")


def test_step_solver_options_are_the_narrow_frozen_part_of_solver_options():
    options = SolverOptions(linear_solver="pcg", ordering="metis", max_linear_iterations=7,
                            min_linear_iterations=9, num_threads=3, device="opencl:0:1",
                            cpu_kernels="numpy", precision="float32", eta=0.3)
    narrow = StepSolverOptions.of(options)
    assert narrow == StepSolverOptions("pcg", "float32", "metis", 7, 9, 3, "opencl:0:1",
                                       "numpy")
    assert narrow.max_iterations == 9
    assert StepSolverOptions.of(narrow, "mixed").precision == "mixed"
    assert StepSolverOptions.of(None) == StepSolverOptions()
    with pytest.raises(FrozenInstanceError):
        narrow.precision = "float64"


@pytest.mark.parametrize(("device", "kernels", "expected"), [
    ("cpu", "numpy", NUMPY), ("opencl", "numpy", OPENCL), ("opencl:0:1", "auto", OPENCL),
    ("opencl:Portable:cpu", "compiled", OPENCL)])
def test_backend_for_device_and_kernels(device, kernels, expected):
    assert backend_for(device, kernels).name == expected


@pytest.mark.skipif(not numba_available(), reason="needs numba")
def test_compiled_backend_where_numba_imports():
    assert backend_for("cpu", "auto").name == COMPILED
    assert BACKENDS[COMPILED].available()


def test_backend_registry_names_each_device_grammar():
    assert {b.name: b.device_grammar for b in BACKENDS.values()} == {
        NUMPY: "cpu", COMPILED: "cpu", OPENCL: "opencl[:PLATFORM:DEVICE]"}
    assert BACKENDS[NUMPY].available()
    with pytest.raises(ValueError, match="expected one of cpu, opencl"):
        backend_for("cuda")
