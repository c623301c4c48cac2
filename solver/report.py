"""The per-iteration record and the final summary: one schema, carried unchanged from the
LM driver through worker, stream, polling endpoint, client and CLI. Fields may be added,
never renamed."""

from __future__ import annotations

from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

Status = Literal[
    "gradient_tolerance",
    "function_tolerance",
    "parameter_tolerance",
    "small_cost",
    "max_iterations",
    "max_wall_time",
    "min_trust_region_radius",
    "cancelled",
    "failure",
]
CONVERGED_STATUSES = frozenset(
    {"gradient_tolerance", "function_tolerance", "parameter_tolerance", "small_cost"})


class IterationReport(BaseModel):
    """One LM iteration (accepted or not); iteration 0 is the initial state."""

    model_config = ConfigDict(extra="forbid")

    type: Literal["iteration"] = "iteration"
    iteration: int
    cost: float
    cost_change: float
    gradient_max_norm: float
    step_norm: float
    relative_decrease: float
    trust_region_radius: float
    step_accepted: bool
    linear_solver_iterations: int
    residual_time_s: float
    jacobian_time_s: float
    linear_solver_time_s: float
    iteration_time_s: float
    wall_time_s: float
    precision: str | None = Field(
        None, description="The precision phase the iteration ran in (float32, float64 or "
        "mixed; float32-then-float64 reports float32, then float64).")


class SolveSummary(BaseModel):
    """The outcome of one solve. `cameras` and `points` (the solution) are not in JSON."""

    model_config = ConfigDict(extra="forbid", arbitrary_types_allowed=True)

    type: Literal["summary"] = "summary"
    status: Status
    message: str
    converged: bool
    initial_cost: float
    final_cost: float
    iterations: int = Field(description="LM iterations performed (iteration 0 not counted).")
    successful_iterations: int
    wall_time_s: float
    rms_reprojection_error_px: float | None = None
    chi2: float | None = None
    degrees_of_freedom: int | None = None
    num_outliers: int | None = None
    linear_solver: str
    precision: str
    preprocessing_time_s: float = 0.0
    residual_time_s: float = 0.0
    jacobian_time_s: float = 0.0
    linear_solver_time_s: float = 0.0
    num_cameras: int | None = None
    num_points: int | None = None
    num_observations: int | None = None
    phases: list[dict[str, Any]] | None = Field(
        default=None, description="One record per precision phase (two for "
        "float32-then-float64): precision, linear_solver, status, iterations, "
        "first_iteration, initial_cost, final_cost, wall_time_s and its tolerances.")
    kernel_load_time_s: float | None = Field(
        default=None, description="Seconds spent before the solve loading the compiled CPU "
        "kernels (compiling them where numba's disk cache was empty); None where the "
        "caller did not load them ahead (the CLI does).")
    kernels_compiled: int | None = Field(
        default=None, description="Compilations numba ran during that load: 0 on a warm "
        "start (every kernel from the disk cache), more on a cold one.")
    variance_factor: float | None = Field(
        default=None, description="With options.covariance: chi2 / (2 observations - rank "
        "of J^T J), the factor the covariance is not multiplied by (Ceres' convention); "
        "near 1 when the observation sigmas describe the residuals.")
    covariance_info: dict[str, Any] | None = Field(
        default=None, description="With options.covariance: how it was computed: method "
        "(schur-dense, schur-cholmod or pseudo-inverse), rank, num_free_parameters, "
        "degrees_of_freedom, variance_factor, reciprocal_condition_number, wall_time_s.")
    cameras: Any = Field(default=None, exclude=True, repr=False)
    points: Any = Field(default=None, exclude=True, repr=False)
    covariance: Any = Field(default=None, exclude=True, repr=False)

    def record(self) -> dict[str, Any]:
        """The JSON-ready record of DESIGN.md (solution excluded)."""
        return self.model_dump(mode="json")

    @property
    def solution(self) -> tuple[np.ndarray, np.ndarray]:
        return self.cameras, self.points
