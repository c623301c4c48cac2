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
    preprocessing_time_s: float = Field(
        0.0, description="Seconds before the minimizer ran (Ceres' preprocessor): the "
        "solve's setup (point renumbering, evaluator, step solver and its symbolic "
        "analysis), and each later precision phase's own.")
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
    # The items of Ceres' Solver::Summary::FullReport (`full_report`); None where the
    # summary was built without them.
    num_parameter_blocks: int | None = Field(None, description="Cameras plus points.")
    num_parameters: int | None = Field(
        None, description="Scalar parameters: 9 per camera, 3 per point.")
    num_effective_parameters: int | None = Field(
        None, description="The parameters the solve refines: num_parameters less those "
        "held fixed (fixed_cameras, fixed_points, refine_*).")
    num_residual_blocks: int | None = Field(
        None, description="Residual blocks: one 2-vector per observation.")
    num_residuals: int | None = Field(None, description="Scalar residuals: 2 per observation.")
    minimizer_type: str = Field("trust_region", description="Ceres' minimizer type.")
    trust_region_strategy: str = Field(
        "levenberg_marquardt", description="Ceres' trust region strategy.")
    linear_solver_requested: str | None = Field(
        None, description="The linear_solver option as given (auto resolves to "
        "`linear_solver`, the one used).")
    dense_linear_algebra_library: str | None = Field(
        None, description="lapack where the step solver factors a dense matrix, else None.")
    sparse_linear_algebra_library: str | None = Field(
        None, description="suite_sparse where the step solver factors a sparse matrix "
        "(CHOLMOD or SuiteSparseQR), else None.")
    ordering: str | None = Field(
        None, description="The fill-reducing ordering of the sparse Cholesky factorization "
        "(cholmod), None where none is computed.")
    elimination_groups: list[int] | None = Field(
        None, description="Ceres' linear solver ordering as used by the Schur step "
        "solvers: the points are eliminated first, then the cameras ([points, cameras]); "
        "None for the others.")
    schur_structure: str | None = Field(
        None, description="Residual, point and camera block sizes of the Schur step "
        "solvers (\"2,3,9\"), as Ceres prints it.")
    num_threads_requested: int | None = Field(
        None, description="The num_threads option (0: every CPU).")
    num_threads: int | None = Field(None, description="Threads used.")
    device: str | None = Field(None, description="The device option.")
    cpu_kernels_requested: str | None = Field(None, description="The cpu_kernels option.")
    cpu_kernels: str | None = Field(
        None, description="The CPU kernels used: aot (compiled ahead of time), jit "
        "(numba's JIT) or numpy; None on an OpenCL device.")
    unsuccessful_iterations: int | None = Field(
        None, description="Iterations whose step was rejected or invalid.")
    num_residual_evaluations: int | None = Field(
        None, description="Cost-only evaluations the minimizer asked for (trial points, "
        "backtracking included).")
    num_jacobian_evaluations: int | None = Field(
        None, description="Residual and Jacobian evaluations the minimizer asked for (the "
        "start of each precision phase and each accepted point).")
    num_linear_solves: int | None = Field(None, description="Step solves.")
    minimizer_time_s: float | None = Field(
        None, description="Seconds in the minimizer (all phases, callbacks included).")
    postprocessor_time_s: float | None = Field(
        None, description="Seconds after the minimizer: the solution unpacked, its "
        "statistics and, with options.covariance, the covariance.")
    cameras: Any = Field(default=None, exclude=True, repr=False)
    points: Any = Field(default=None, exclude=True, repr=False)
    covariance: Any = Field(default=None, exclude=True, repr=False)

    def record(self) -> dict[str, Any]:
        """The JSON-ready record of DESIGN.md (solution excluded)."""
        return self.model_dump(mode="json")

    @property
    def solution(self) -> tuple[np.ndarray, np.ndarray]:
        return self.cameras, self.points

    def full_report(self) -> str:
        """The summary laid out as Ceres' `Solver::Summary::FullReport` (what its
        `bundle_adjuster` prints after a solve); items the summary lacks show as "-"."""
        def cell(value: Any) -> str:
            return "-" if value is None else str(value)

        def row(name: str, *values: Any) -> str:
            return f"{name:<32}" + "".join(f"{cell(v):>22}" for v in values)

        groups = self.elimination_groups
        libraries = [(label, value) for label, value in (
            ("Dense linear algebra library", self.dense_linear_algebra_library),
            ("Sparse linear algebra library", self.sparse_linear_algebra_library if self.ordering
             is None else f"{self.sparse_linear_algebra_library} + {self.ordering}"))
            if value is not None]
        lines = [
            "Solver Summary (Faisceau)", "",
            row("Parameter blocks", self.num_parameter_blocks),
            row("Parameters", self.num_parameters),
            row("Effective parameters", self.num_effective_parameters),
            row("Residual blocks", self.num_residual_blocks),
            row("Residuals", self.num_residuals), "",
            row("Minimizer", self.minimizer_type),
            row("Trust region strategy", self.trust_region_strategy),
            *(row(label, value) for label, value in libraries), "",
            row("", "Given", "Used"),
            row("Linear solver", self.linear_solver_requested, self.linear_solver),
            row("Threads", self.num_threads_requested, self.num_threads),
            row("Linear solver ordering", "automatic" if groups else None,
                ",".join(map(str, groups)) if groups else None),
        ]
        if self.schur_structure is not None:
            lines.append(row("Schur structure", self.schur_structure, self.schur_structure))
        lines += [
            row("Device", self.device, self.device),
            row("CPU kernels", self.cpu_kernels_requested, self.cpu_kernels),
            row("Precision", self.precision, self.precision), "",
            "Cost:",
            row("Initial", f"{self.initial_cost:e}"),
            row("Final", f"{self.final_cost:e}"),
            row("Change", f"{self.initial_cost - self.final_cost:e}"), "",
            row("Minimizer iterations", self.iterations),
            row("Successful steps", self.successful_iterations),
            row("Unsuccessful steps", self.unsuccessful_iterations), "",
            "Time (in seconds):",
            row("Preprocessor", f"{self.preprocessing_time_s:.6f}"), "",
            row("  Residual only evaluation", f"{self.residual_time_s:.6f}",
                f"({cell(self.num_residual_evaluations)})"),
            row("  Jacobian & residual evaluation", f"{self.jacobian_time_s:.6f}",
                f"({cell(self.num_jacobian_evaluations)})"),
            row("  Linear solver", f"{self.linear_solver_time_s:.6f}",
                f"({cell(self.num_linear_solves)})"),
            row("Minimizer", _seconds(self.minimizer_time_s)), "",
            row("Postprocessor", _seconds(self.postprocessor_time_s)),
            row("Total", f"{self.wall_time_s:.6f}"), "",
            f"{'Termination:':<32}{self.status:>22} ({self.message})",
        ]
        return "\n".join(lines)


def _seconds(value: float | None) -> str | None:
    return None if value is None else f"{value:.6f}"


# Where each step solver's factorization comes from (Ceres' dense and sparse linear
# algebra libraries); the iterative ones factor nothing.
_LIBRARIES: dict[str, tuple[str | None, str | None]] = {
    "dense_schur": ("lapack", None), "dense_qr": ("lapack", None),
    "cholmod": (None, "suite_sparse"), "sparse_qr": (None, "suite_sparse")}


def setup_items(options: Any, num_cameras: int, num_points: int, num_observations: int,
                linear_solver: str, num_fixed: int = 0) -> dict[str, Any]:
    """The full report's problem sizes and the options given and used, for a solve of a
    bundle-adjustment problem of those sizes with `options` (a SolverOptions) by the step
    solver `linear_solver`, `num_fixed` parameters held fixed."""
    from .backends.compiled import aot_manifest, use_compiled
    from .backends.registry import OPENCL, backend_for
    from .jacobian import CAMERA_SIZE, POINT_SIZE
    from .linear.factory import SCHUR_SOLVERS
    from .parallel import resolve_threads

    num_parameters = CAMERA_SIZE * num_cameras + POINT_SIZE * num_points
    dense, sparse = _LIBRARIES.get(linear_solver, (None, None))
    schur = linear_solver in SCHUR_SOLVERS
    kernels = None
    if backend_for(options.device, options.cpu_kernels).name != OPENCL:
        kernels = ("numpy" if not use_compiled(options.cpu_kernels)
                   else "aot" if aot_manifest() is not None else "jit")
    return {
        "num_parameter_blocks": num_cameras + num_points,
        "num_parameters": num_parameters,
        "num_effective_parameters": num_parameters - num_fixed,
        "num_residual_blocks": num_observations,
        "num_residuals": 2 * num_observations,
        "linear_solver_requested": options.linear_solver,
        "dense_linear_algebra_library": dense,
        "sparse_linear_algebra_library": sparse,
        "ordering": options.ordering if linear_solver == "cholmod" else None,
        "elimination_groups": [num_points, num_cameras] if schur else None,
        "schur_structure": f"2,{POINT_SIZE},{CAMERA_SIZE}" if schur else None,
        "num_threads_requested": options.num_threads,
        "num_threads": resolve_threads(options.num_threads),
        "device": options.device,
        "cpu_kernels_requested": options.cpu_kernels,
        "cpu_kernels": kernels,
    }
