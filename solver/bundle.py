"""`solve`: the public entry point for bundle adjustment of a parsed BAL problem."""

from __future__ import annotations

import gc
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from .backends.registry import OPENCL, backend_for
from .bal import BALProblem
from .errors import CovarianceStopped, SolverError
from .evaluator import BundleAdjustmentEvaluator
from .fixed import FixedParameters, ObservationMask
from .linear.factory import make_step_solver, preload
from .lm import jacobi_scaling_at, minimize
from .options import SolverOptions
from .ordering import PointOrder, locality_order
from .precision import Phase, jacobian_block_dtype, phases
from .report import CONVERGED_STATUSES, IterationReport, SolveSummary, setup_items

IterationCallback = Callable[[IterationReport], bool | None]
SnapshotCallback = Callable[[int, np.ndarray, np.ndarray], None]


def make_evaluator(problem: BALProblem, options: SolverOptions,
                   block_dtype: np.dtype | None = None) -> BundleAdjustmentEvaluator:
    """The evaluator of the backend of `options.device` (`solver.backends.registry`):
    numpy or compiled kernels on the CPU, the camera kernels (Jacobian kept on the device,
    its blocks in `block_dtype` if given) on OpenCL."""
    backend = backend_for(options.device, options.cpu_kernels)
    return backend.make_evaluator(problem, options, block_dtype)


class _SnapshotEvaluator:
    """Passes through to the evaluator, remembering the last linearization point and
    zeroing the Jacobian columns of fixed parameters (`solver.fixed`).

    The LM driver linearizes only at accepted iterates, so that point is the current
    solution; snapshots read it without the driver knowing about cameras. Every Jacobian
    the driver sees comes through here, so this is the one place fixed parameters are
    applied.
    """

    def __init__(self, inner: BundleAdjustmentEvaluator,
                 fixed: ObservationMask | None = None) -> None:
        self.inner = inner
        self.fixed = fixed
        self.num_parameters = inner.num_parameters
        self.dtype = inner.dtype
        self.current: np.ndarray | None = None

    def cost(self, x: np.ndarray) -> float:
        return self.inner.cost(x)

    def linearize(self, x: np.ndarray):
        self.current = x
        cost, residual, jacobian = self.inner.linearize(x)
        if self.fixed is not None:
            self.fixed.apply(jacobian)
        return cost, residual, jacobian


def solve(
    problem: BALProblem,
    options: SolverOptions | None = None,
    callback: IterationCallback | None = None,
    *,
    snapshot_every: int = 0,
    snapshot_callback: SnapshotCallback | None = None,
    resume_from: tuple[np.ndarray, np.ndarray] | None = None,
    resume_precision: str | None = None,
) -> SolveSummary:
    """Refine the cameras and points of `problem` by Levenberg-Marquardt.

    `callback` receives every IterationReport (returning False cancels the solve);
    `snapshot_callback(iteration, cameras, points)` receives the current solution every
    `snapshot_every` iterations. Timing starts here, setup (symbolic analysis) included,
    after the step solver's libraries are loaded (`factory.preload`).
    A solve is one LM run per precision phase (`solver.precision.phases`: two for
    float32-then-float64); iterations are numbered consecutively across phases and the
    summary's `phases` records each one. The Jacobi scaling is fixed once, at the
    problem's start, for all phases.

    `resume_from` (cameras, points of the problem's shapes, e.g. a checkpoint of an
    interrupted solve) starts the solve there, with the Jacobi scaling of the problem's
    own start, so the run goes on as the interrupted one would have (given the same
    trust-region radius in `options`); `resume_precision`, the `precision` of the
    checkpoint's IterationReport, skips the phases before that one.

    The solver works on the points renumbered for locality (`solver.ordering`); points in
    and out (`resume_from`, snapshots, the summary, `fixed_points`, the covariance) are in
    the problem's numbering.

    Fixed parameters (`fixed_cameras`, `fixed_points`, `refine_*`; `solver.fixed`) keep
    their input values bit for bit; an index out of range, or fixed parameters on an
    OpenCL device (whose Jacobian never leaves the device), is a SolverError. With
    `options.covariance` the summary carries the covariance of the solution
    (`solver.covariance`).
    """
    options = options or SolverOptions()
    preload(options, problem.num_cameras)
    start = time.perf_counter()
    fixed = fixed_parameters(problem, options)
    if resume_from is not None and [np.size(a) for a in resume_from] != [
            problem.cameras.size, problem.points.size]:
        raise ValueError("resume_from does not match the problem's cameras and points")
    file_problem, file_fixed = problem, fixed
    order = locality_order(problem)
    if order is not None:
        problem = order.apply(problem)
        if resume_from is not None:
            resume_from = (resume_from[0], order.points_from_file(resume_from[1]))
    if fixed is not None:
        fixed = fixed.renumbered(None if order is None else order.points)
    plan = phases(options)
    first = _phase_index(plan, resume_precision, options) if resume_from is not None else 0
    run = _PhasedRun(problem, options, callback, snapshot_every, snapshot_callback, start,
                     resume_from, order, plan[0], fixed)
    for index, phase in enumerate(plan[first:]):
        if index > 0 and not run.should_continue():
            break
        run.run_phase(phase)
    summary = run.summary()
    if options.covariance:
        summary = with_covariance(summary, file_problem, options, file_fixed)
    return summary


def fixed_parameters(problem: BALProblem, options: SolverOptions) -> FixedParameters | None:
    """The parameters `options` hold fixed in `problem`, or None; a SolverError for an
    index out of range or for fixed parameters on an OpenCL device (its Jacobian stays
    on the device). Callers may run it ahead of `solve`, which runs it too."""
    fixed = FixedParameters.from_options(options, problem.num_cameras, problem.num_points)
    if fixed is not None and backend_for(options.device, options.cpu_kernels).name == OPENCL:
        raise SolverError(f"device={options.device!r} cannot hold parameters fixed "
                          "(fixed_cameras, fixed_points, refine_focal_length=false, "
                          "refine_extra_params=false): solve with device='cpu'")
    return fixed


def with_covariance(summary: SolveSummary, problem: BALProblem, options: SolverOptions,
                    fixed: FixedParameters | None = None,
                    keep_going: Callable[[], bool] | None = None) -> SolveSummary:
    """The summary of a solve of `problem` with the covariance of its solution
    (`solver.covariance`: float64, on the CPU, in the problem's own numbering; the gauge
    as `options.covariance_gauge` says) and its variance factor. `solve` calls it when
    `options.covariance` is true; a caller that wants the solution even when the
    covariance is refused solves without and calls this after.

    The covariance gets what the solve left of `options.max_wall_time_s`, and stops early
    when `keep_going` returns False (asked between its parts). Raises SolverError, and
    CovarianceStopped when it stops early."""
    from .covariance import compute_covariance
    from .parallel import resolve_threads

    if fixed is None:
        fixed = fixed_parameters(problem, options)
    deadline = time.monotonic() + max(options.max_wall_time_s - summary.wall_time_s, 0.0)

    def check() -> None:
        if keep_going is not None and not keep_going():
            raise CovarianceStopped("the covariance computation was cancelled",
                                    cancelled=True)
        if time.monotonic() >= deadline:
            raise CovarianceStopped(
                f"the covariance computation did not finish within max_wall_time_s "
                f"({options.max_wall_time_s:g} s), which it shares with the solve",
                cancelled=False)

    cpu = options.model_copy(update={"precision": "float64", "device": "cpu"})
    evaluator = BundleAdjustmentEvaluator(problem, cpu)
    x = np.concatenate([summary.cameras.ravel(), summary.points.ravel()])
    covariance = compute_covariance(evaluator, x, fixed, options.covariance_gauge,
                                    summary.chi2, resolve_threads(options.num_threads),
                                    check)
    return summary.model_copy(update={
        "covariance": covariance, "variance_factor": covariance.variance_factor,
        "covariance_info": covariance.record(),
        "postprocessor_time_s": (summary.postprocessor_time_s or 0.0) + covariance.wall_time_s,
        "wall_time_s": summary.wall_time_s + covariance.wall_time_s})


def _phase_index(plan: list[Phase], precision: str | None, options: SolverOptions) -> int:
    """Where in `plan` a run resumed in the phase named `precision` starts."""
    names = [phase.precision for phase in plan]
    if precision is None:
        return 0
    if precision not in names:
        raise ValueError(f"resume_precision {precision!r} is not a phase of precision "
                         f"{options.precision!r} (its phases: {', '.join(names)})")
    return names.index(precision)


# A phase that ended this way ends the whole solve.
_FINAL_STATUSES = frozenset({"cancelled", "max_wall_time", "max_iterations"})


class _PhasedRun:
    """State carried across the precision phases of one solve."""

    def __init__(self, problem: BALProblem, options: SolverOptions,
                 callback: IterationCallback | None, snapshot_every: int,
                 snapshot_callback: SnapshotCallback | None, start: float,
                 resume_from: tuple[np.ndarray, np.ndarray] | None = None,
                 order: PointOrder | None = None, first_phase: Phase | None = None,
                 fixed: FixedParameters | None = None) -> None:
        self.problem = problem
        self.fixed = fixed
        # The solve's first phase, whose start fixes the Jacobi scaling of every phase.
        self.first_phase = first_phase
        self.order = order
        self.resume_from = resume_from
        self.options = options
        self.callback = callback
        self.snapshot_every = snapshot_every
        self.snapshot_callback = snapshot_callback
        self.start = start
        self.preprocessing = 0.0
        # Seconds in `minimize` over the phases, and when the last one returned.
        self.minimizer_time = 0.0
        self.minimized_at = start
        self.x: np.ndarray | None = None
        self.results: list = []
        self.records: list[dict[str, Any]] = []
        self.radius = options.initial_trust_region_radius
        self.evaluator: BundleAdjustmentEvaluator | None = None
        self.step_solver = None
        self.scale: np.ndarray | None = None

    @property
    def iterations(self) -> int:
        return sum(r.iterations for r in self.results)

    def should_continue(self) -> bool:
        last = self.results[-1]
        return (last.status not in _FINAL_STATUSES
                and self.iterations < self.options.max_iterations)

    def start_scaling(self, phase: Phase, evaluator: BundleAdjustmentEvaluator) -> np.ndarray:
        """The Jacobi scaling the solve's first phase fixes at the problem's start: by
        `evaluator` when `phase` is that phase, else by an evaluator made for it."""
        first = self.first_phase
        if first is not None and first != phase:
            evaluator = make_evaluator(self.problem, first.options,
                                       jacobian_block_dtype(first, self.problem.num_cameras))
        return jacobi_scaling_at(evaluator, evaluator.x0())

    def run_phase(self, phase: Phase) -> None:
        """One LM run, continuing from the previous phase's solution and radius."""
        t0 = time.perf_counter()
        options = phase.options
        offset = self.iterations
        # The previous phase's evaluator and step solver (J, Zt, factorizations, device
        # buffers) go before this phase builds its own, so the phases' peaks do not add.
        if self.evaluator is not None:
            self.evaluator = self.step_solver = None
            gc.collect()
        if self.results:
            options = options.model_copy(update={
                "max_iterations": self.options.max_iterations - offset,
                "initial_trust_region_radius": self.radius})
        evaluator = make_evaluator(self.problem, options,
                                   jacobian_block_dtype(phase, self.problem.num_cameras))
        tracked = _SnapshotEvaluator(evaluator, None if self.fixed is None else
                                     self.fixed.observations(evaluator.camera_index,
                                                             evaluator.point_index))
        step_solver = make_step_solver(options, evaluator, phase.precision)
        x0 = evaluator.x0() if self.x is None else self.x.astype(evaluator.dtype)
        if not self.results and self.resume_from is not None:
            if self.scale is None and options.jacobi_scaling:
                self.scale = self.start_scaling(phase, evaluator)
            x0 = np.concatenate([np.ravel(a) for a in self.resume_from]).astype(evaluator.dtype)
        minimize_start = time.perf_counter()
        self.preprocessing += minimize_start - (t0 if self.results else self.start)

        def on_iteration(report: IterationReport) -> bool | None:
            if offset and report.iteration == 0:
                return None
            self.radius = report.trust_region_radius
            report = report.model_copy(update={"iteration": report.iteration + offset,
                                               "precision": phase.precision})
            if (self.snapshot_callback and self.snapshot_every > 0
                    and report.iteration % self.snapshot_every == 0
                    and tracked.current is not None):
                self.snapshot_callback(report.iteration, *self.unpack(evaluator, tracked.current))
            return self.callback(report) if self.callback else None

        result = minimize(tracked, x0, step_solver, options, on_iteration,
                          start_time=self.start, scale=self.scale)
        self.minimized_at = time.perf_counter()
        self.minimizer_time += self.minimized_at - minimize_start
        self.x, self.evaluator, self.step_solver = result.x, evaluator, step_solver
        self.scale = result.scale
        self.results.append(result)
        self.records.append({
            "precision": phase.precision, "linear_solver": step_solver.name,
            "status": result.status, "iterations": result.iterations,
            "first_iteration": offset, "initial_cost": result.initial_cost,
            "final_cost": result.final_cost, "wall_time_s": time.perf_counter() - t0,
            "function_tolerance": options.function_tolerance,
            "gradient_tolerance": options.gradient_tolerance,
            "parameter_tolerance": options.parameter_tolerance})

    def unpack(self, evaluator: BundleAdjustmentEvaluator, x: np.ndarray
               ) -> tuple[np.ndarray, np.ndarray]:
        """Cameras and points of x (fixed parameters at their input values), the points in
        the problem's own numbering."""
        cameras, points = self.unpack_internal(evaluator, x)
        return cameras, points if self.order is None else self.order.points_to_file(points)

    def unpack_internal(self, evaluator: BundleAdjustmentEvaluator, x: np.ndarray
                        ) -> tuple[np.ndarray, np.ndarray]:
        """Cameras and points of x in float64 (the solver's numbering), fixed parameters
        copied from the input (a float32 phase holds them rounded)."""
        cameras, points = evaluator.unpack(x)
        if self.fixed is not None:
            self.fixed.restore(cameras, points, self.problem.cameras, self.problem.points)
        return cameras, points

    def summary(self) -> SolveSummary:
        evaluator, last, first = self.evaluator, self.results[-1], self.results[0]
        initial_cost = first.initial_cost
        if len(self.results) > 1:
            initial_cost = evaluator.cost(evaluator.x0())
        cameras, points = self.unpack(evaluator, last.x)
        stats = evaluator.statistics(last.x)
        problem = self.problem
        iterations, successful = self.iterations, sum(
            r.successful_iterations for r in self.results)
        now = time.perf_counter()
        return SolveSummary(
            status=last.status,
            message=last.message,
            converged=last.status in CONVERGED_STATUSES,
            initial_cost=initial_cost,
            final_cost=last.final_cost,
            iterations=iterations,
            successful_iterations=successful,
            unsuccessful_iterations=iterations - successful,
            wall_time_s=now - self.start,
            rms_reprojection_error_px=stats["rms_reprojection_error_px"],
            chi2=stats["chi2"],
            degrees_of_freedom=stats["degrees_of_freedom"] + (
                0 if self.fixed is None else self.fixed.num_fixed),
            num_outliers=stats["num_outliers"],
            linear_solver=self.step_solver.name,
            precision=self.options.precision,
            preprocessing_time_s=self.preprocessing,
            residual_time_s=sum(r.residual_time_s for r in self.results),
            jacobian_time_s=sum(r.jacobian_time_s for r in self.results),
            linear_solver_time_s=sum(r.linear_solver_time_s for r in self.results),
            num_cameras=problem.num_cameras,
            num_points=problem.num_points,
            num_observations=problem.num_observations,
            phases=self.records,
            num_residual_evaluations=sum(r.num_residual_evaluations for r in self.results),
            num_jacobian_evaluations=sum(r.num_jacobian_evaluations for r in self.results),
            num_linear_solves=sum(r.num_linear_solves for r in self.results),
            minimizer_time_s=self.minimizer_time,
            postprocessor_time_s=now - self.minimized_at,
            **setup_items(self.options, problem.num_cameras, problem.num_points,
                          problem.num_observations, self.step_solver.name,
                          0 if self.fixed is None else self.fixed.num_fixed),
            cameras=cameras,
            points=points,
        )
