"""The Levenberg-Marquardt driver: a trust-region minimizer that knows nothing about cameras.

It follows Ceres 2.x (`TrustRegionMinimizer` with `LevenbergMarquardtStrategy`) closely
enough to reproduce its iterates step for step: Jacobi column scaling fixed at iteration 0,
the LM diagonal clamped to [min_lm_diagonal, max_lm_diagonal], the same radius updates and
the same stopping rules checked in the same order, a run of 5 invalid steps (no step or
no model decrease) ending in `failure`.

Optionally (`backtracking`), a rejected step d is not discarded at once (Angla, Bigeon &
Orban 2020, section 3.11): d/2, d/4, ... up to `max_backtracking_steps` shortenings are
tried with the Armijo test cost(x + a d) <= cost(x) + 1e-4 a g.d. The paper's damping
rules map onto the radius mu = 1/lambda: accepted after n > 0 shortenings,
mu <- mu * 2^(n-1); rejected after n failed shortenings, mu <- mu / decrease_factor^(n+1)
(with n = 0 both reduce to Ceres' rules).
"""

from __future__ import annotations

import math
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from .errors import LinearSolverError
from .jacobian import Jacobian
from .linear.base import (
    PerSolveOptions,
    StepSolver,
    StepSummary,
    dot64,
    failed,
    model_terms,
    norm64,
)
from .options import SolverOptions
from .problem import Evaluator
from .report import IterationReport, Status

IterationCallback = Callable[[IterationReport], bool | None]

# Ceres' Solver::Options::max_num_consecutive_invalid_steps.
MAX_CONSECUTIVE_INVALID_STEPS = 5
# Armijo sufficient-decrease constant and step division factor of the backtracking search.
ARMIJO_CONSTANT = 1e-4
BACKTRACKING_FACTOR = 2.0
_HUGE = sys.float_info.max


@dataclass
class MinimizerResult:
    """Outcome of `minimize`: the last accepted point and what it took to get there."""

    x: np.ndarray
    status: Status
    message: str
    initial_cost: float
    final_cost: float
    iterations: int
    successful_iterations: int
    wall_time_s: float
    residual_time_s: float
    jacobian_time_s: float
    linear_solver_time_s: float
    initial_gradient_max_norm: float
    final_gradient_max_norm: float
    # The Jacobi column scaling the run used (None without jacobi_scaling).
    scale: np.ndarray | None = None
    # Calls into the evaluator (cost only; cost, residual and Jacobian) and step solves,
    # counted where their times are measured.
    num_residual_evaluations: int = 0
    num_jacobian_evaluations: int = 0
    num_linear_solves: int = 0


@dataclass
class _Linearization:
    """One linearization: the Jacobian is already column-scaled, the gradient is not."""

    cost: float
    residual: np.ndarray
    jacobian: Jacobian
    gradient: np.ndarray
    gradient_max_norm: float
    lm_diagonal_sq: np.ndarray


class _LMStrategy:
    """Ceres' LevenbergMarquardtStrategy: the radius mu and its update rules."""

    def __init__(self, options: SolverOptions) -> None:
        self.radius = options.initial_trust_region_radius
        self.max_radius = options.max_trust_region_radius
        self.decrease_factor = 2.0

    def accepted(self, rho: float, backtracks: int = 0) -> None:
        """A step was accepted; after `backtracks` halvings the paper's rule applies."""
        if backtracks == 0:
            self.radius /= max(1.0 / 3.0, 1.0 - (2.0 * rho - 1.0) ** 3)
        else:
            self.radius *= BACKTRACKING_FACTOR ** (backtracks - 1)
        self.radius = min(self.max_radius, self.radius)
        self.decrease_factor = 2.0

    def rejected(self, backtracks: int = 0) -> None:
        """A step was rejected (or invalid); shrink harder after failed backtracking."""
        self.radius /= self.decrease_factor ** (backtracks + 1)
        self.decrease_factor *= 2.0


class _StepEvaluator:
    """Ceres' TrustRegionStepEvaluator: the step quality rho, optionally non-monotonic.

    With `max_nonmonotonic` = 0 rho is the plain (cost - candidate) / model decrease. With
    more (`use_nonmonotonic_steps`), rho is also measured against a reference iterate up to
    that many accepted steps back, so a step may raise the cost if the run as a whole still
    descends (Conn, Gould & Toint, Trust Region Methods, algorithm 10.1.2).
    """

    def __init__(self, initial_cost: float, max_nonmonotonic: int) -> None:
        self.max_nonmonotonic = max_nonmonotonic
        self.minimum = self.current = self.reference = self.candidate = initial_cost
        self.reference_model_change = self.candidate_model_change = 0.0
        self.nonmonotonic = 0

    def quality(self, cost: float, model_change: float) -> float:
        if not math.isfinite(cost):
            return -_HUGE
        rho = (self.current - cost) / model_change
        historical = ((self.reference - cost)
                      / (self.reference_model_change + model_change))
        return max(rho, historical)

    def accepted(self, cost: float, model_change: float) -> None:
        self.current = cost
        self.candidate_model_change += model_change
        self.reference_model_change += model_change
        if cost < self.minimum:
            self.minimum = self.candidate = cost
            self.nonmonotonic = 0
            self.candidate_model_change = 0.0
        else:
            self.nonmonotonic += 1
            if cost > self.candidate:
                self.candidate = cost
                self.candidate_model_change = 0.0
        if self.nonmonotonic == self.max_nonmonotonic:
            self.reference = self.candidate
            self.reference_model_change = self.candidate_model_change


@dataclass
class _Candidate:
    """A trial point along the LM step and the numbers the report needs."""

    x: np.ndarray
    cost: float
    step_norm: float
    cost_change: float
    rho: float
    backtracks: int = 0


def jacobi_scale(column_norms_sq: np.ndarray, dtype: np.dtype) -> np.ndarray:
    """Ceres' Jacobi column scaling, 1 / (1 + |J_j|), fixed at the first linearization."""
    return (1.0 / (1.0 + np.sqrt(column_norms_sq))).astype(dtype)


class _Minimizer:
    """State of one solve; `run` is the TrustRegionMinimizer::Minimize loop."""

    def __init__(self, evaluator: Evaluator, x0: np.ndarray, step_solver: StepSolver,
                 options: SolverOptions, callback: IterationCallback | None,
                 start_time: float, scale: np.ndarray | None = None) -> None:
        self.evaluator = evaluator
        self.step_solver = step_solver
        self.options = options
        self.callback = callback
        self.start = start_time
        # Where the pcg step solvers stop CG: the end of the solve's max_wall_time_s.
        self.deadline = start_time + options.max_wall_time_s
        self.dtype = np.dtype(evaluator.dtype)
        self.x = np.array(x0, dtype=self.dtype).ravel()
        self.x_norm = norm64(self.x)
        self.strategy = _LMStrategy(options)
        self.scale: np.ndarray | None = None
        if scale is not None and options.jacobi_scaling:
            self.scale = np.asarray(scale, dtype=self.dtype)
        self.iteration = 0
        self.successful = 0
        self.invalid_streak = 0
        self.totals = {"residual": 0.0, "jacobian": 0.0, "linear": 0.0}
        self.counts = {"residual": 0, "jacobian": 0, "linear": 0}
        self.initial_gradient_max_norm = math.nan
        self.steps: _StepEvaluator | None = None  # made at the first linearization
        # The lowest-cost accepted point: the result (as Ceres' parameters), which only
        # differs from the last one after non-monotonic steps.
        self.best: tuple[np.ndarray, float, float] | None = None

    # -- evaluation -------------------------------------------------------------------

    def linearize(self, x: np.ndarray) -> _Linearization:
        """Evaluate, compute the unscaled gradient, scale the Jacobian (scale fixed once)."""
        t = time.perf_counter()
        self.counts["jacobian"] += 1
        cost, residual, jacobian = self.evaluator.linearize(x)
        gradient = jacobian.rmatvec(residual)
        col_sq = jacobian.column_norms_sq()
        if self.options.jacobi_scaling:
            if self.scale is None:
                self.scale = jacobi_scale(col_sq, self.dtype)
            jacobian.scale_columns(self.scale)
            col_sq = col_sq * (self.scale * self.scale)
        lm_sq = np.clip(col_sq, self.options.min_lm_diagonal, self.options.max_lm_diagonal)
        gmax = float(np.max(np.abs(gradient))) if gradient.size else 0.0
        self.totals["jacobian"] += time.perf_counter() - t
        return _Linearization(float(cost), residual, jacobian, gradient, gmax,
                              lm_sq.astype(self.dtype, copy=False))

    def cost(self, x: np.ndarray) -> float:
        """Candidate cost; a failed or non-finite evaluation counts as +inf."""
        t = time.perf_counter()
        self.counts["residual"] += 1
        try:
            with np.errstate(all="ignore"):
                value = float(self.evaluator.cost(x))
        except (FloatingPointError, OverflowError, ValueError):
            value = math.inf
        self.totals["residual"] += time.perf_counter() - t
        return value if math.isfinite(value) else math.inf

    def solve_step(self, lin: _Linearization) -> tuple[StepSummary, float, float]:
        """The scaled LM step d and its model terms a = -(J d).r, b = |J d|^2.

        The model cost decrease is a - b/2; a step without a positive one is invalid.
        """
        t = time.perf_counter()
        diagonal = np.sqrt(lin.lm_diagonal_sq / self.strategy.radius)
        self.counts["linear"] += 1
        try:
            result = self.step_solver.solve(lin.jacobian, lin.residual, PerSolveOptions(
                diagonal, self.options.eta, self.deadline))
        except LinearSolverError as exc:
            result = failed(np.zeros(0, self.dtype), str(exc), iterations=0)
        a, b = -math.inf, 0.0
        if result.success and result.step.shape == self.x.shape and np.all(
                np.isfinite(result.step)):
            a, b = result.model_terms or model_terms(lin.jacobian, result.step,
                                                     lin.residual)
        self.totals["linear"] += time.perf_counter() - t
        return result, a, b

    def backtrack(self, lin: _Linearization, delta: np.ndarray, model_a: float,
                  model_b: float) -> tuple[_Candidate | None, int]:
        """Armijo search along a rejected step: try delta/2, delta/4, ... (Angla 3.11).

        Returns the first shortened candidate with sufficient decrease (or None) and the
        number of shortened steps tried.
        """
        slope = dot64(lin.gradient, delta)
        if not slope < 0.0:
            return None, 0
        alpha = 1.0
        for n in range(1, self.options.max_backtracking_steps + 1):
            alpha /= BACKTRACKING_FACTOR
            x_try = self.x + self.dtype.type(alpha) * delta
            c = self.cost(x_try)
            if c <= lin.cost + ARMIJO_CONSTANT * alpha * slope:
                model = alpha * model_a - 0.5 * alpha * alpha * model_b
                change = lin.cost - c
                rho = change / model if model > 0 else 0.0
                return _Candidate(x_try, c, alpha * norm64(delta), change,
                                  rho, n), n
        return None, self.options.max_backtracking_steps

    # -- reporting and stopping -------------------------------------------------------

    def report(self, lin: _Linearization, t_start: float, totals0: dict[str, float],
               cost_change: float = 0.0, step_norm: float = 0.0, rho: float = 0.0,
               accepted: bool = False, linear_iterations: int = 0) -> IterationReport:
        now = time.perf_counter()
        return IterationReport(
            iteration=self.iteration, cost=lin.cost, cost_change=cost_change,
            gradient_max_norm=lin.gradient_max_norm, step_norm=step_norm,
            relative_decrease=rho, trust_region_radius=self.strategy.radius,
            step_accepted=accepted, linear_solver_iterations=linear_iterations,
            residual_time_s=self.totals["residual"] - totals0["residual"],
            jacobian_time_s=self.totals["jacobian"] - totals0["jacobian"],
            linear_solver_time_s=self.totals["linear"] - totals0["linear"],
            iteration_time_s=now - t_start, wall_time_s=now - self.start)

    def finalize(self, report: IterationReport, lin: _Linearization,
                 new_linearization: bool) -> tuple[Status, str] | None:
        """Ceres' FinalizeIterationAndCheckIfMinimizerCanContinue; None means go on."""
        o = self.options
        if self.callback is not None and self.callback(report) is False:
            return "cancelled", f"Cancelled by the callback at iteration {self.iteration}."
        elapsed = time.perf_counter() - self.start
        if elapsed >= o.max_wall_time_s:
            return "max_wall_time", (
                f"Maximum solver time reached. Total solver time: {elapsed:e} >= "
                f"{o.max_wall_time_s:e}.")
        if self.iteration >= o.max_iterations:
            return "max_iterations", (
                f"Maximum number of iterations reached. Number of iterations: "
                f"{self.iteration}.")
        if new_linearization:
            g = lin.gradient_max_norm
            if g <= o.gradient_tolerance:
                return "gradient_tolerance", (
                    f"Gradient tolerance reached. Gradient max norm: {g:e} <= "
                    f"{o.gradient_tolerance:e}")
            g0 = self.initial_gradient_max_norm
            if o.relative_gradient_tolerance > 0 and g <= o.relative_gradient_tolerance * g0:
                return "gradient_tolerance", (
                    f"Relative gradient tolerance reached. Gradient max norm: {g:e} <= "
                    f"{o.relative_gradient_tolerance:e} * initial {g0:e}")
            if lin.cost <= o.small_cost_tolerance:
                return "small_cost", (
                    f"Small cost reached. Cost: {lin.cost:e} <= {o.small_cost_tolerance:e}")
        if self.strategy.radius <= o.min_trust_region_radius:
            return "min_trust_region_radius", (
                f"Minimum trust region radius reached. Trust region radius: "
                f"{self.strategy.radius:e} <= {o.min_trust_region_radius:e}")
        return None

    # -- the loop ---------------------------------------------------------------------

    def run(self) -> MinimizerResult:
        t_start = time.perf_counter()
        totals0 = dict(self.totals)
        lin = self.linearize(self.x)
        initial_cost = lin.cost
        self.initial_gradient_max_norm = lin.gradient_max_norm
        self.steps = _StepEvaluator(lin.cost, self.options.max_consecutive_nonmonotonic_steps
                                    if self.options.use_nonmonotonic_steps else 0)
        self.best = (self.x, lin.cost, lin.gradient_max_norm)
        if not (math.isfinite(lin.cost) and math.isfinite(lin.gradient_max_norm)):
            return self.result(lin, initial_cost, "failure",
                               "Residual and Jacobian evaluation failed at the initial point.")
        stop = self.finalize(self.report(lin, t_start, totals0), lin, True)
        while stop is None:
            self.iteration += 1
            t_start = time.perf_counter()
            totals0 = dict(self.totals)
            lin, stop = self.iterate(lin, t_start, totals0)
        return self.result(lin, initial_cost, *stop)

    def iterate(self, lin: _Linearization, t_start: float, totals0: dict[str, float]
                ) -> tuple[_Linearization, tuple[Status, str] | None]:
        """One LM iteration: step, candidate, tolerance checks, accept or reject."""
        o = self.options
        result, model_a, model_b = self.solve_step(lin)
        model_change = model_a - 0.5 * model_b
        if not model_change > 0.0:
            self.invalid_streak += 1
            self.strategy.rejected()
            report = self.report(lin, t_start, totals0, linear_iterations=result.iterations)
            if self.invalid_streak >= MAX_CONSECUTIVE_INVALID_STEPS:
                self.notify(report)
                why = result.message or "the linear solver produced no descent step"
                return lin, ("failure", (
                    f"Number of consecutive invalid steps reached "
                    f"{MAX_CONSECUTIVE_INVALID_STEPS}: {why}"))
            return lin, self.finalize(report, lin, False)
        self.invalid_streak = 0
        step = result.step.astype(self.dtype, copy=False)
        delta = step if self.scale is None else step * self.scale
        cand = self.candidate(lin, delta, model_change)
        iters = result.iterations
        if cand.step_norm <= o.parameter_tolerance * (self.x_norm + o.parameter_tolerance):
            rel = cand.step_norm / (self.x_norm + o.parameter_tolerance)
            return lin, self.stop_on_candidate(lin, cand, t_start, totals0, iters, (
                "parameter_tolerance", f"Parameter tolerance reached. Relative step_norm: "
                f"{rel:e} <= {o.parameter_tolerance:e}."))
        if abs(cand.cost_change) <= o.function_tolerance * lin.cost:
            rel = abs(cand.cost_change) / lin.cost if lin.cost > 0 else 0.0
            return lin, self.stop_on_candidate(lin, cand, t_start, totals0, iters, (
                "function_tolerance", f"Function tolerance reached. |cost_change|/cost: "
                f"{rel:e} <= {o.function_tolerance:e}"))
        accepted = math.isfinite(cand.cost) and cand.rho > o.min_relative_decrease
        tries = 0
        if not accepted and o.backtracking:
            shorter, tries = self.backtrack(lin, delta, model_a, model_b)
            if shorter is not None:
                cand, accepted = shorter, True
        if not accepted:
            self.strategy.rejected(tries)
            report = self.report(lin, t_start, totals0, cand.cost_change, cand.step_norm,
                                 cand.rho, False, iters)
            return lin, self.finalize(report, lin, False)
        self.x = cand.x
        self.x_norm = norm64(self.x)
        new_lin = self.linearize(self.x)
        self.successful += 1
        self.strategy.accepted(cand.rho, cand.backtracks)
        self.steps.accepted(new_lin.cost, model_change)
        if new_lin.cost < self.best[1]:
            self.best = (self.x, new_lin.cost, new_lin.gradient_max_norm)
        report = self.report(new_lin, t_start, totals0, cand.cost_change, cand.step_norm,
                             cand.rho, True, iters)
        if not (math.isfinite(new_lin.cost) and math.isfinite(new_lin.gradient_max_norm)):
            self.notify(report)
            return new_lin, ("failure", "Residual and Jacobian evaluation failed.")
        return new_lin, self.finalize(report, new_lin, True)

    def candidate(self, lin: _Linearization, delta: np.ndarray,
                  model_change: float) -> _Candidate:
        x_new = self.x + delta
        c = self.cost(x_new)
        change = lin.cost - c if math.isfinite(c) else -_HUGE
        rho = max(self.steps.quality(c, model_change), -_HUGE)
        return _Candidate(x_new, c, norm64(delta), change, rho)

    def stop_on_candidate(self, lin: _Linearization, cand: _Candidate, t_start: float,
                          totals0: dict[str, float], iters: int,
                          stop: tuple[Status, str]) -> tuple[Status, str]:
        """A tolerance met before acceptance: report the iteration, keep the old point."""
        self.notify(self.report(lin, t_start, totals0, cand.cost_change, cand.step_norm,
                                cand.rho, False, iters))
        return stop

    def notify(self, report: IterationReport) -> None:
        """Hand a terminal iteration's report to the callback (the status is already set)."""
        if self.callback is not None:
            self.callback(report)

    def result(self, lin: _Linearization, initial_cost: float, status: Status,
               message: str) -> MinimizerResult:
        """The run's outcome at its lowest-cost accepted point."""
        x, cost, gmax = (self.x, lin.cost, lin.gradient_max_norm)
        if self.best is not None and math.isfinite(self.best[1]) and self.best[1] < cost:
            x, cost, gmax = self.best
        return MinimizerResult(
            x=x, status=status, message=message, initial_cost=initial_cost,
            final_cost=cost, iterations=self.iteration,
            successful_iterations=self.successful,
            wall_time_s=time.perf_counter() - self.start,
            residual_time_s=self.totals["residual"], jacobian_time_s=self.totals["jacobian"],
            linear_solver_time_s=self.totals["linear"],
            initial_gradient_max_norm=self.initial_gradient_max_norm,
            final_gradient_max_norm=gmax, scale=self.scale,
            num_residual_evaluations=self.counts["residual"],
            num_jacobian_evaluations=self.counts["jacobian"],
            num_linear_solves=self.counts["linear"])


def jacobi_scaling_at(evaluator: Evaluator, x: np.ndarray) -> np.ndarray:
    """The Jacobi scaling `minimize` would fix at x: a resumed run passes its start's."""
    dtype = np.dtype(evaluator.dtype)
    _, _, jacobian = evaluator.linearize(np.asarray(x, dtype=dtype))
    return jacobi_scale(jacobian.column_norms_sq(), dtype)


def minimize(
    evaluator: Evaluator,
    x0: np.ndarray,
    step_solver: StepSolver,
    options: SolverOptions,
    callback: IterationCallback | None = None,
    start_time: float | None = None,
    scale: np.ndarray | None = None,
) -> MinimizerResult:
    """Minimize 0.5*|r(x)|^2 by Levenberg-Marquardt from x0 (copied, cast to evaluator.dtype).

    `callback` receives one IterationReport per iteration, iteration 0 being the initial
    state; returning False stops with status `cancelled`. `start_time` (a
    `time.perf_counter()` value) is where wall times count from, the call's start by default.
    `scale`: the Jacobi scaling (cast to the evaluator's type; by default fixed at the
    first linearization, at x0), so that a later precision phase or a run resumed from a
    checkpoint scales as the solve's start did; the result carries the one used.
    """
    start = time.perf_counter() if start_time is None else start_time
    return _Minimizer(evaluator, x0, step_solver, options, callback, start, scale).run()
