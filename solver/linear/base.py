"""The step-solver interface, shaped like Ceres' `LinearSolver` (linear_solver.h).

A step solver returns the LM step d minimizing |J d + r|^2 + |diag(D) d|^2, i.e. solving
(J.T J + D^2) d = -J.T r. As in Ceres, what it needs for its lifetime and what changes per
solve are separate:

- `StepSolverOptions` (Ceres' `LinearSolver::Options`): the few fields of `SolverOptions`
  a step solver reads, fixed when it is built; `StepSolverOptions.of` is the one place they
  are derived from the solve's options.
- `PerSolveOptions` (Ceres' `LinearSolver::PerSolveOptions`): the damping D, the forcing
  tolerance `eta` (relative residual of the normal equations; exact solvers ignore it) and
  the `deadline` (a `time.perf_counter()` value, the end of the solve's `max_wall_time_s`)
  at which the pcg solvers stop CG with the iterate reached (CG's iterates decrease the LM
  model monotonically, so each is a usable step); the others ignore it.
- `StepSummary` (Ceres' `LinearSolver::Summary`): the step and everything about how it was
  computed (iterations, relative residual, termination, message, timings, model terms),
  returned by `solve`; a solver keeps no per-solve state for callers to read.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, replace
from typing import Protocol

import numpy as np

from ..jacobian import Jacobian
from ..options import SolverOptions

# Terminations (Ceres' LinearSolverTerminationType): the step is usable unless FAILURE.
SUCCESS = "success"
MAX_ITERATIONS = "max_iterations"
TIME_LIMIT = "time_limit"
FAILURE = "failure"
TERMINATIONS = (SUCCESS, MAX_ITERATIONS, TIME_LIMIT, FAILURE)

DEFAULT_ETA: float = SolverOptions.model_fields["eta"].default


@dataclass(frozen=True)
class StepSolverOptions:
    """What a step solver needs of the solve's options, for its whole lifetime.

    `precision` is the step's arithmetic (float64 or float32; `mixed` for the float32
    solves refined in float64).
    """

    linear_solver: str = "auto"
    precision: str = "float64"
    ordering: str = "amd"
    max_linear_iterations: int = SolverOptions.model_fields["max_linear_iterations"].default
    min_linear_iterations: int = 0
    num_threads: int = 0
    device: str = "cpu"
    cpu_kernels: str = "auto"

    @classmethod
    def of(cls, options: SolverOptions | StepSolverOptions | None,
           precision: str | None = None) -> StepSolverOptions:
        """The step-solver options of `options` (defaults for None), with `precision` in
        place of the options' own when given."""
        if options is None:
            options = cls()
        if isinstance(options, StepSolverOptions):
            return options if precision is None else replace(options, precision=precision)
        return cls(linear_solver=options.linear_solver,
                   precision=options.precision if precision is None else precision,
                   ordering=options.ordering,
                   max_linear_iterations=options.max_linear_iterations,
                   min_linear_iterations=options.min_linear_iterations,
                   num_threads=options.num_threads, device=options.device,
                   cpu_kernels=options.cpu_kernels)

    @property
    def max_iterations(self) -> int:
        """The CG iteration cap (max_linear_iterations, at least min_linear_iterations)."""
        return max(self.max_linear_iterations, self.min_linear_iterations)


@dataclass(frozen=True)
class PerSolveOptions:
    """What changes from one solve to the next: D, the forcing tolerance, the deadline."""

    D: np.ndarray
    eta: float = DEFAULT_ETA
    deadline: float | None = None


@dataclass
class StepSummary:
    """A step and how it was computed."""

    step: np.ndarray
    iterations: int = 1
    termination: str = SUCCESS
    message: str = ""
    # |S x - b| / |b| of the system the solver solved (NaN where it does not compute it);
    # rhs_norm is that |b|.
    relative_residual: float = math.nan
    rhs_norm: float = math.nan
    timings: dict[str, float] = field(default_factory=dict)
    # (-(J step).r, |J step|^2) when the solver computed them anyway (the mixed-precision
    # check does): the LM driver then skips its own product for the model decrease.
    model_terms: tuple[float, float] | None = None

    @property
    def success(self) -> bool:
        """Whether the step is usable (every termination but FAILURE)."""
        return self.termination != FAILURE


def failed(step: np.ndarray, message: str, iterations: int = 1, **fields: object
           ) -> StepSummary:
    """The summary of a solve that produced no usable step."""
    return StepSummary(step, iterations=iterations, termination=FAILURE, message=message,
                       **fields)


def dot64(a: np.ndarray, b: np.ndarray) -> float:
    """a.b accumulated in float64, without BLAS: a multithreaded OpenBLAS ddot wakes its
    second thread past ~10 000 entries, which on a busy 2-core machine was measured at
    ~10 ms a call for 86 000 entries (einsum: ~0.1 ms)."""
    return float(np.einsum("i,i->", a, b, dtype=np.float64))


def norm64(a: np.ndarray) -> float:
    """Euclidean norm in float64, without BLAS (see `dot64`)."""
    return math.sqrt(dot64(a, a))


def model_terms(jacobian: Jacobian, step: np.ndarray, residual: np.ndarray
                ) -> tuple[float, float]:
    """(-(J step).r, |J step|^2), the LM model's terms: by the Jacobian's own
    `model_terms` when it has one (a device Jacobian keeps J step on the device)."""
    own = getattr(jacobian, "model_terms", None)
    if own is not None:
        return own(step, residual)
    return terms_of_product(jacobian.matvec(step), residual)


def terms_of_product(jd: np.ndarray, residual: np.ndarray) -> tuple[float, float]:
    """(-jd.r, |jd|^2): the LM model's terms from a computed J step."""
    return -dot64(jd, residual), dot64(jd, jd)


def past(deadline: float | None) -> bool:
    """Whether the solve's time limit (a perf_counter value, or None: none) has passed."""
    return deadline is not None and time.perf_counter() >= deadline


def time_limit_message(iterations: int, relative_residual: float) -> str:
    return (f"stopped at the solve's time limit after {iterations} iterations: relative "
            f"residual {relative_residual:.3g}")


class StepSolver(Protocol):
    """Computes LM steps for Jacobians of one problem structure."""

    name: str

    def solve(self, jacobian: Jacobian, residual: np.ndarray,
              per_solve: PerSolveOptions) -> StepSummary:
        """Solve (J.T J + diag(per_solve.D)^2) d = -J.T residual."""
