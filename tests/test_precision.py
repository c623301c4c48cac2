"""Precision strategies: float32, mixed and float32-then-float64 against float64 on real BAL
problems (CPU, and OpenCL when a device is present), the phases in the summary and the
iteration stream, the float32 tolerance rule, and mixed steps meeting the float64 forcing
tolerance."""

from __future__ import annotations

from functools import cache
from pathlib import Path

import numpy as np
import pytest
from pydantic import ValidationError

from solver import SolverError, SolverOptions, read_bal, solve
from solver.evaluator import BundleAdjustmentEvaluator
from solver.linear.base import PerSolveOptions
from solver.linear.mixed_pcg import MixedImplicitSchurPCGSolver
from solver.linear.schur import SchurStep, SchurStructure
from solver.precision import EPS32, EPS_FACTOR, float32_tolerances, phases, working_dtype

DATA = Path(__file__).parent / "data"
PROBLEMS = {"ladybug": DATA / "ladybug-problem-49-7776-pre.txt.bz2",
            "trafalgar": DATA / "trafalgar-problem-21-11315-pre.txt.bz2"}
MAX_ITERATIONS = 100


def _has_opencl() -> bool:
    try:
        from solver.backends.opencl import devices
        return bool(devices())
    except SolverError:
        return False


needs_opencl = pytest.mark.skipif(not _has_opencl(), reason="pyopencl finds no OpenCL device")


@cache
def problem(name: str):
    return read_bal(PROBLEMS[name])


@cache
def run(name: str, precision: str, linear_solver: str = "auto", device: str = "cpu"):
    """(summary, iteration reports) of one solve, cached across tests."""
    reports = []
    options = SolverOptions(precision=precision, linear_solver=linear_solver, device=device,
                            max_iterations=MAX_ITERATIONS)
    summary = solve(problem(name), options, reports.append)
    return summary, reports


def relative_gap(name: str, summary) -> float:
    reference = run(name, "float64")[0].final_cost
    return abs(summary.final_cost - reference) / reference


# -- every strategy reaches the float64 cost ---------------------------------------------------

@pytest.mark.parametrize("name", sorted(PROBLEMS))
@pytest.mark.parametrize("precision,linear_solver", [
    ("float32", "auto"), ("mixed", "pcg"), ("float32-then-float64", "auto")])
def test_strategy_reaches_float64_cost_on_cpu(name, precision, linear_solver):
    summary, _ = run(name, precision, linear_solver)
    assert summary.converged, summary.message
    assert summary.precision == precision
    assert relative_gap(name, summary) <= 1e-4


@needs_opencl
@pytest.mark.parametrize("name", sorted(PROBLEMS))
@pytest.mark.parametrize("precision", ["mixed", "float32-then-float64"])
def test_strategy_reaches_float64_cost_on_opencl(name, precision):
    summary, _ = run(name, precision, "pcg", "opencl")
    assert summary.converged, summary.message
    assert relative_gap(name, summary) <= 1e-4


# -- phases --------------------------------------------------------------------------------------

def test_float32_then_float64_reports_both_phases():
    summary, reports = run("trafalgar", "float32-then-float64")
    first, second = summary.phases
    assert [first["precision"], second["precision"]] == ["float32", "float64"]
    assert first["iterations"] >= 1 and second["iterations"] >= 1
    assert first["iterations"] + second["iterations"] == summary.iterations
    assert second["first_iteration"] == first["iterations"]
    assert second["final_cost"] == summary.final_cost
    assert second["initial_cost"] == pytest.approx(first["final_cost"], rel=1e-5)
    assert first["function_tolerance"] == EPS_FACTOR * EPS32
    assert second["function_tolerance"] == SolverOptions().function_tolerance
    assert summary.record()["phases"][1]["precision"] == "float64"
    # One stream, consecutive iteration numbers, iteration 0 only once.
    assert [r.iteration for r in reports] == list(range(len(reports)))
    assert reports[-1].iteration == summary.iterations
    # The summary's initial cost is the float64 one.
    assert summary.initial_cost == pytest.approx(run("trafalgar", "float64")[0].initial_cost,
                                                 rel=1e-13)


@pytest.mark.parametrize("linear_solver", ["auto", "pcg"])
def test_float32_then_float64_resumed_in_its_float64_phase_retraces_it(linear_solver):
    """A checkpoint of the float64 phase resumes in that phase (`resume_precision`, from
    the reports' `precision`), not with another float32 phase, and with the scaling the
    solve fixed at its start it ends where the uninterrupted solve did."""
    # A tighter function tolerance than the default gives the float64 phase accepted steps.
    options = SolverOptions(precision="float32-then-float64", linear_solver=linear_solver,
                            max_iterations=MAX_ITERATIONS, function_tolerance=1e-10)
    reports, snapshots = [], {}
    direct = solve(problem("trafalgar"), options, reports.append, snapshot_every=1,
                   snapshot_callback=lambda i, c, p: snapshots.__setitem__(i, (c, p)))
    first = direct.phases[0]["iterations"]
    assert [r.precision for r in reports] == (
        ["float32"] * (first + 1) + ["float64"] * (direct.iterations - first))
    at = next(r for r in reports[first + 1:-1] if r.step_accepted)
    rest = options.model_copy(update={"max_iterations": MAX_ITERATIONS - at.iteration,
                                      "initial_trust_region_radius": at.trust_region_radius})
    resumed_reports = []
    resumed = solve(problem("trafalgar"), rest, resumed_reports.append,
                    resume_from=snapshots[at.iteration], resume_precision="float64")
    assert [p["precision"] for p in resumed.phases] == ["float64"]
    assert {r.precision for r in resumed_reports} == {"float64"}
    assert resumed.initial_cost == pytest.approx(at.cost, rel=1e-12)
    assert resumed.final_cost == pytest.approx(direct.final_cost, rel=1e-10)
    assert resumed.iterations == direct.iterations - at.iteration
    with pytest.raises(ValueError, match="'mixed' is not a phase of precision"):
        solve(problem("trafalgar"), rest, resume_from=snapshots[at.iteration],
              resume_precision="mixed")


def test_the_float32_phase_is_released_before_the_float64_phase_builds(monkeypatch):
    """The phases' memory peaks do not add up: when the float64 phase makes its evaluator,
    nothing holds the float32 phase's evaluator or step solver (J, Schur step, buffers)."""
    import weakref

    import solver.bundle

    made, alive_at_build = [], []

    def tracking(real):
        def make(*args, **kwargs):
            if real is real_evaluator:
                alive_at_build.append([ref() is not None for ref in made])
            made.append(weakref.ref(built := real(*args, **kwargs)))
            return built
        return make

    real_evaluator = solver.bundle.make_evaluator
    monkeypatch.setattr(solver.bundle, "make_evaluator", tracking(real_evaluator))
    monkeypatch.setattr(solver.bundle, "make_step_solver",
                        tracking(solver.bundle.make_step_solver))
    summary = solve(problem("trafalgar"), SolverOptions(precision="float32-then-float64",
                                                        linear_solver="pcg"))
    assert [p["precision"] for p in summary.phases] == ["float32", "float64"]
    assert alive_at_build == [[], [False, False]]


def test_single_precision_runs_report_one_phase():
    summary, _ = run("trafalgar", "mixed", "pcg")
    assert [p["precision"] for p in summary.phases] == ["mixed"]
    assert summary.phases[0]["iterations"] == summary.iterations


def test_cancel_in_the_float32_phase_ends_the_solve():
    def cancel_at_two(report):
        return report.iteration < 2

    summary = solve(problem("trafalgar"), SolverOptions(precision="float32-then-float64"),
                    cancel_at_two)
    assert summary.status == "cancelled"
    assert [p["precision"] for p in summary.phases] == ["float32"]


def test_iteration_budget_is_shared_by_the_phases():
    options = SolverOptions(precision="float32-then-float64", max_iterations=12,
                            function_tolerance=0.0, gradient_tolerance=0.0,
                            parameter_tolerance=0.0)
    summary = solve(problem("trafalgar"), options)
    assert summary.iterations <= 12
    assert summary.phases[0]["function_tolerance"] == EPS_FACTOR * EPS32


# -- the tolerance rule and the options ------------------------------------------------------------

def test_float32_tolerances_are_floored_at_ten_eps32():
    options = SolverOptions(function_tolerance=1e-9, gradient_tolerance=1e-3,
                            parameter_tolerance=1e-8, relative_gradient_tolerance=1e-12)
    scaled = float32_tolerances(options)
    floor = 10 * float(np.finfo(np.float32).eps)
    assert scaled == {"function_tolerance": floor, "gradient_tolerance": 1e-3,
                      "parameter_tolerance": floor, "relative_gradient_tolerance": floor}
    assert "relative_gradient_tolerance" not in float32_tolerances(SolverOptions())


def test_phases_of_each_strategy():
    assert [p.precision for p in phases(SolverOptions(precision="float32-then-float64"))] == [
        "float32", "float64"]
    (mixed,) = phases(SolverOptions(precision="mixed"))
    assert mixed.mixed and mixed.options.precision == "float64"
    assert working_dtype("mixed") == np.float64 and working_dtype("float32") == np.float32


def test_unknown_precision_is_rejected():
    with pytest.raises(ValidationError, match="float32-then-float64"):
        SolverOptions(precision="float16")


# -- mixed steps meet the float64 forcing tolerance ------------------------------------------------

def linearization(name: str):
    """(jacobian, residual, diagonal, reduced rhs) at the initial point, in float64."""
    evaluator = BundleAdjustmentEvaluator(problem(name), SolverOptions())
    _, residual, jacobian = evaluator.linearize(evaluator.x0())
    diagonal = np.sqrt(np.clip(jacobian.column_norms_sq(), 1e-6, 1e32) / 1e4)
    structure = SchurStructure(evaluator.camera_index, evaluator.point_index,
                               evaluator.num_cameras, evaluator.num_points, pairs=False)
    rhs = SchurStep(structure, jacobian, residual, diagonal).rhs
    return evaluator, jacobian, residual, diagonal, rhs


def float64_defect(jacobian, residual, diagonal, step) -> np.ndarray:
    """-J^T r - (J^T J + D^2) d, all in float64."""
    return (-jacobian.rmatvec(residual) - jacobian.rmatvec(jacobian.matvec(step))
            - diagonal ** 2 * step)


def _mixed_solvers(evaluator, options):
    args = (evaluator.camera_index, evaluator.point_index, evaluator.num_cameras,
            evaluator.num_points, options)
    yield MixedImplicitSchurPCGSolver(*args)
    if _has_opencl():
        from solver.linear.opencl_pcg import MixedPrecisionPCGSolver
        yield MixedPrecisionPCGSolver(*args[:-1], options.model_copy(update={"device": "opencl"}))


@pytest.mark.parametrize("name", sorted(PROBLEMS))
@pytest.mark.parametrize("eta", [0.1, 1e-7])
def test_mixed_steps_meet_the_float64_forcing_tolerance(name, eta):
    evaluator, jacobian, residual, diagonal, rhs = linearization(name)
    options = SolverOptions(eta=eta, linear_solver="pcg", max_linear_iterations=2000)
    for solver in _mixed_solvers(evaluator, options):
        result = solver.solve(jacobian, residual, PerSolveOptions(diagonal, eta))
        assert result.success, result.message
        assert result.step.dtype == np.float64
        defect = float64_defect(jacobian, residual, diagonal, result.step)
        assert np.linalg.norm(defect) <= eta * np.linalg.norm(rhs) * (1 + 1e-6), (
            type(solver).__name__, result.message)
        assert "float64 relative residual" in result.message


@pytest.mark.parametrize("name", sorted(PROBLEMS))
def test_float32_cg_alone_misses_a_tight_forcing_tolerance(name):
    """Without refinement a float32 solve stalls above 1e-7: the corrections are needed."""
    evaluator, jacobian, residual, diagonal, rhs = linearization(name)
    options = SolverOptions(eta=1e-7, linear_solver="pcg", max_linear_iterations=2000)
    solver = next(_mixed_solvers(evaluator, options))
    solver.max_refinements = 0
    result = solver.solve(jacobian, residual, PerSolveOptions(diagonal, 1e-7))
    defect = float64_defect(jacobian, residual, diagonal, result.step)
    assert np.linalg.norm(defect) > 1e-7 * np.linalg.norm(rhs)
    assert result.message.startswith("stopped after 0 refinements")


@pytest.mark.parametrize("name", sorted(PROBLEMS))
def test_mixed_refinement_stays_within_the_linear_iteration_cap(name):
    """Where CG stops at max_linear_iterations (as the float64 pcg then does too), the
    float64 check reports the defect but no correction solve runs past the cap."""
    evaluator, jacobian, residual, diagonal, rhs = linearization(name)
    options = SolverOptions(eta=1e-10, linear_solver="pcg", max_linear_iterations=6)
    for solver in _mixed_solvers(evaluator, options):
        result = solver.solve(jacobian, residual, PerSolveOptions(diagonal, 1e-10))
        assert result.success, result.message
        assert result.iterations == 6, (type(solver).__name__, result.message)
        assert result.message.startswith("stopped at 6 CG iterations (the cap)")
        assert "(0 float32 corrections)" in result.message
        defect = float64_defect(jacobian, residual, diagonal, result.step)
        assert np.linalg.norm(defect) < np.linalg.norm(rhs)  # still a useful step


def test_mixed_step_streams_float32_from_the_float64_jacobian():
    """The CPU mixed solver makes no float32 copy of J: its Schur step reads the float64
    blocks and writes float32 Zt, U + D^2, right-hand side and preconditioner."""
    evaluator, jacobian, residual, diagonal, _ = linearization("trafalgar")
    solver = MixedImplicitSchurPCGSolver(evaluator.camera_index, evaluator.point_index,
                                         evaluator.num_cameras, evaluator.num_points,
                                         SolverOptions(linear_solver="pcg"))
    prepared = solver._prepare(jacobian, residual, diagonal, np.zeros(0), "", np.float32)
    step, preconditioner, operator = prepared
    assert step.jacobian is jacobian and jacobian.dtype == np.float64
    assert step.zt.dtype == step.rhs.dtype == preconditioner.dtype == np.float32
    assert operator.dtype == np.float32
