"""minres on an OpenCL device (PoCL here): its steps against the CPU minres, both
preconditioners, host and device Jacobians; Ladybug solves reaching C*; the factory's keys.

Skipped with a reason when pyopencl is missing or finds no device.
"""

from __future__ import annotations

import numpy as np
import pytest
from test_opencl import FP64, LADYBUG, needs_opencl, random_linearization

from solver import SolverError, SolverOptions, read_bal, solve
from solver.jacobian import BAJacobian
from solver.linear import make_step_solver
from solver.linear.base import FAILURE, MAX_ITERATIONS, PerSolveOptions, StepSolverOptions
from solver.linear.factory import resolve_name
from solver.linear.minres import MinresSolver, camera_csr, point_csr

# The lowest Ladybug 49-7776 cost (docs/architecture.md, "Step solvers").
LADYBUG_C_STAR = 13344.24269
# Steps of a fixed number of iterations: the device's against the CPU's.
STEP_TOLERANCE = [pytest.param("float64", 1e-10, marks=pytest.mark.skipif(
    not FP64, reason="no OpenCL device with cl_khr_fp64")), ("float32", 1e-4)]


def linearization(dtype: str, seed: int = 0, num_points: int = 40):
    """A random BA Jacobian (each camera sees a point at most once, shuffled observations),
    residual and damping."""
    return random_linearization(dtype, seed, num_points, seen_twice=False)


def device_solver(jacobian: BAJacobian, options: StepSolverOptions, preconditioner: str):
    from solver.linear.opencl_minres import OpenCLMinresSolver
    return OpenCLMinresSolver(jacobian.camera_index, jacobian.point_index,
                              jacobian.num_cameras, jacobian.num_points, options,
                              preconditioner=preconditioner)


def rel(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.linalg.norm(a - b) / np.linalg.norm(b))


@needs_opencl
@pytest.mark.parametrize("preconditioner", ["schur", "block_jacobi"])
@pytest.mark.parametrize(("dtype", "tolerance"), STEP_TOLERANCE)
def test_device_step_matches_the_cpu_step(dtype, tolerance, preconditioner):
    jacobian, residual, diagonal = linearization(dtype)
    options = StepSolverOptions(linear_solver="minres", precision=dtype, device="opencl",
                                max_linear_iterations=25, min_linear_iterations=25)
    per_solve = PerSolveOptions(D=diagonal, eta=1e-30)
    cpu = MinresSolver(options, preconditioner=preconditioner).solve(jacobian, residual,
                                                                       per_solve)
    device = device_solver(jacobian, options, preconditioner).solve(jacobian, residual,
                                                                    per_solve)
    assert (device.termination, device.iterations) == (MAX_ITERATIONS, 25)
    assert device.step.dtype == np.dtype(dtype)
    assert rel(device.step, cpu.step) <= tolerance
    assert device.relative_residual == pytest.approx(cpu.relative_residual, rel=tolerance)


@needs_opencl
@pytest.mark.skipif(not FP64, reason="no OpenCL device with cl_khr_fp64")
def test_device_step_reads_a_device_jacobian_and_stops_at_the_forcing_term():
    from solver.backends.device_jacobian import DeviceJacobian, ObservationLayout
    jacobian, residual, diagonal = linearization("float64", seed=3)
    options = StepSolverOptions(linear_solver="minres", device="opencl")
    solver = device_solver(jacobian, options, "schur")
    layout = ObservationLayout(solver.context, jacobian.camera_index, jacobian.point_index,
                               jacobian.num_cameras, jacobian.num_points)
    on_device = DeviceJacobian(layout, np.float64)
    on_device.write_blocks(jacobian.camera_blocks, jacobian.point_blocks)
    per_solve = PerSolveOptions(D=diagonal, eta=1e-3)
    step = solver.solve(on_device, residual, per_solve)
    cpu = MinresSolver(options).solve(jacobian, residual, per_solve)
    assert solver.system(np.dtype(np.float64)).st.block_uploads == 0
    assert step.success and step.iterations == cpu.iterations
    assert step.relative_residual <= 1e-4        # eta times the forcing factor 0.1
    assert rel(step.step, cpu.step) <= 1e-10
    dense = np.hstack([camera_csr(jacobian).toarray(), point_csr(jacobian).toarray()])
    exact = np.linalg.solve(dense.T @ dense + np.diag(diagonal**2), -dense.T @ residual)
    assert rel(step.step, exact) <= 1e-2


@needs_opencl
def test_a_point_block_that_is_not_positive_definite_fails_the_step():
    jacobian, residual, diagonal = linearization("float32")
    jacobian.point_blocks[jacobian.point_index == 0] = 0
    diagonal[9 * jacobian.num_cameras:] = 0
    options = StepSolverOptions(linear_solver="minres", precision="float32", device="opencl")
    step = device_solver(jacobian, options, "schur").solve(jacobian, residual,
                                                           PerSolveOptions(D=diagonal))
    assert step.termination == FAILURE
    assert "not positive definite (1 points)" in step.message


@needs_opencl
def test_the_factory_builds_device_minres_and_auto_stays_pcg():
    jacobian, _, _ = linearization("float32")
    options = SolverOptions(device="opencl", linear_solver="minres", precision="float32")
    built = make_step_solver(options, jacobian)
    assert type(built).__name__ == "OpenCLMinresSolver" and built.name == "minres"
    assert resolve_name(SolverOptions(device="opencl"), jacobian.num_cameras) == "pcg"
    with pytest.raises(SolverError, match="bundle-adjustment problems, not 'minres'"):
        make_step_solver(options)


@pytest.fixture
def jacobian_stays_on_the_device(monkeypatch):
    """Fails on any Jacobian block or residual uploaded to the step or downloaded."""
    from solver.backends.device_jacobian import DeviceJacobian
    from solver.backends.opencl_schur import DeviceSchurStructure
    from solver.linear.opencl_minres import OpenCLMinresSolver
    seen: list[str] = []

    def no_transfer(*args, **kwargs):
        raise AssertionError("a Jacobian block or residual crossed to or from the device")

    solve_step = OpenCLMinresSolver.solve

    def spy(self, jacobian, residual, per_solve):
        seen.append(type(jacobian).__name__)
        return solve_step(self, jacobian, residual, per_solve)

    monkeypatch.setattr(DeviceJacobian, "camera_blocks", property(no_transfer))
    monkeypatch.setattr(DeviceJacobian, "point_blocks", property(no_transfer))
    monkeypatch.setattr(DeviceSchurStructure, "_upload_jacobian", no_transfer)
    monkeypatch.setattr(OpenCLMinresSolver, "solve", spy)
    return seen


@needs_opencl
@pytest.mark.parametrize(("precision", "bound"), [
    pytest.param("float64", 1.0001, marks=pytest.mark.skipif(
        not FP64, reason="no OpenCL device with cl_khr_fp64")), ("float32", 1.001)])
def test_ladybug_reaches_c_star_on_the_device(jacobian_stays_on_the_device, precision, bound):
    summary = solve(read_bal(LADYBUG), SolverOptions(linear_solver="minres", device="opencl",
                                                     precision=precision))
    assert set(jacobian_stays_on_the_device) == {"DeviceJacobian"}
    assert summary.converged
    # A float32 solve may end slightly below C* (Trafalgar 21-11315 here: 0.9999984 C*).
    assert LADYBUG_C_STAR * (1 - 1e-5) <= summary.final_cost <= bound * LADYBUG_C_STAR
