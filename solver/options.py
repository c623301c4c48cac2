"""`SolverOptions`: the single definition of every solver option.

The CLI flags, the HTTP API's `options` JSON, the client's keyword arguments and the web
form are all derived from or validated by this model. Unknown keys are errors, and so are
numbers that are not finite or fall outside an option's range: whatever this model accepts
can be stored, echoed as strict JSON and solved. Defaults follow Ceres' `Solver::Options`
where Ceres has the same option.
"""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationInfo, field_validator

LinearSolverName = Literal["auto", "cholmod", "dense_schur", "pcg", "lsmr", "dense_qr",
                           "minres", "sparse_qr"]
OrderingName = Literal["amd", "metis", "nesdis", "colamd", "natural"]
CovarianceGaugeName = Literal["refuse", "pseudo-inverse"]
PrecisionName = Literal["float64", "float32", "mixed", "float32-then-float64"]
CpuKernelsName = Literal["auto", "compiled", "numpy"]
MAX_TEXT = 200  # characters of a text option (a device name, a loss spec)


class SolverOptions(BaseModel):
    """Options of one solve. Frozen so one instance can be shared safely."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    linear_solver: LinearSolverName = Field(
        "auto", description="Step solver: cholmod (reduced camera system, sparse "
        "Cholesky), dense_schur (the same, dense LAPACK Cholesky), pcg (implicit Schur), "
        "lsmr (augmented Jacobian), minres (augmented symmetric system, block "
        "preconditioned), sparse_qr (SuiteSparseQR on the augmented Jacobian), dense_qr "
        "(small general problems), auto.")
    ordering: OrderingName = Field(
        "amd", description="Fill-reducing ordering for the cholmod factorization.")
    precision: PrecisionName = Field(
        "float64", description="Floating-point type of residuals, Jacobians and step: "
        "float64, float32, mixed (float32 linear algebra refined to the float64 forcing "
        "tolerance, float64 elsewhere) or float32-then-float64 (a float32 phase to float32 "
        "tolerances, then float64); see docs/precision.md.")
    max_iterations: int = Field(50, ge=0, le=100_000, description="Maximum LM iterations.")
    max_wall_time_s: float = Field(
        1e9, gt=0, description="Stop after this many seconds of solving.")
    function_tolerance: float = Field(
        1e-6, ge=0, le=1, description="Stop when |cost change| / cost falls below this.")
    gradient_tolerance: float = Field(
        1e-10, ge=0, description="Stop when the gradient max-norm falls below this.")
    relative_gradient_tolerance: float = Field(
        0.0, ge=0, le=1, description="Stop when the gradient max-norm falls below this fraction "
        "of the initial gradient max-norm (0 disables).")
    parameter_tolerance: float = Field(
        1e-8, ge=0, le=1, description="Stop when |step| <= tol * (|x| + tol).")
    small_cost_tolerance: float = Field(
        0.0, ge=0, description="Stop when the cost falls to or below this.")
    initial_trust_region_radius: float = Field(
        1e4, gt=0, description="Initial trust-region radius (1/lambda of LM).")
    max_trust_region_radius: float = Field(1e16, gt=0, description="Largest radius allowed.")
    min_trust_region_radius: float = Field(
        1e-32, gt=0, validate_default=True,
        description="Stop (status min_trust_region_radius) below this radius.")
    min_relative_decrease: float = Field(
        1e-3, ge=0, lt=1,
        description="Accept a step when actual/predicted reduction exceeds this.")
    min_lm_diagonal: float = Field(
        1e-6, gt=0, description="Lower clamp of the LM diagonal diag(J^T J).")
    max_lm_diagonal: float = Field(
        1e32, gt=0, validate_default=True,
        description="Upper clamp of the LM diagonal diag(J^T J).")
    jacobi_scaling: bool = Field(
        True, description="Scale Jacobian columns by 1/(1+|J_j|), fixed at iteration 0.")
    backtracking: bool = Field(
        False, description="On a rejected step, try shorter steps along it before "
        "shrinking the trust region (Angla et al. 3.11).")
    max_backtracking_steps: int = Field(
        4, ge=1, le=50, description="Shorter steps tried per rejected step when backtracking.")
    use_nonmonotonic_steps: bool = Field(
        False, description="Accept steps that raise the cost while the run still descends "
        "against a reference iterate up to max_consecutive_nonmonotonic_steps back (Ceres' "
        "use_nonmonotonic_steps).")
    max_consecutive_nonmonotonic_steps: int = Field(
        5, ge=0, le=1000, description="Window of the non-monotonic step test.")
    eta: float = Field(
        0.1, gt=0, lt=1, description="Forcing term of the iterative step solvers: "
        "relative residual at which pcg/lsmr stop.")
    max_linear_iterations: int = Field(
        500, ge=1, le=100_000, description="Iteration cap of pcg/lsmr per LM step.")
    min_linear_iterations: int = Field(
        0, ge=0, le=100_000, description="pcg runs at least this many iterations per LM step.")
    loss: str = Field(
        "trivial", max_length=MAX_TEXT, description="Robust loss as name[:param[:param]]: "
        "trivial, huber:s, cauchy:s, soft_l1:s, two_gaussian:k:chi2_cutoff.")
    observation_sigma_px: float = Field(
        1.0, ge=1e-6, le=1e6,
        description="Standard deviation of every observation, in pixels (1e-6 to 1e6).")
    num_threads: int = Field(
        0, ge=0, le=1024, description="CPU threads of the numpy step solvers' per-camera "
        "and per-chunk loops (point elimination, implicit Schur products): 0 uses every "
        "CPU the process may run on; more than that is capped.")
    device: str = Field(
        "cpu", max_length=MAX_TEXT, description="Where the camera model, the Jacobian and "
        "the pcg or minres step run: cpu, opencl (first OpenCL device) or "
        "opencl:PLATFORM:DEVICE (indices or name substrings).")

    cpu_kernels: CpuKernelsName = Field(
        "auto", description="How the CPU runs the hot loops (camera model, Jacobian, point "
        "elimination, Schur products): compiled (numba kernels, compiled once and cached on "
        "disk), numpy (the vectorized reference implementation) or auto (compiled where "
        "numba is installed, numpy otherwise).")

    fixed_cameras: tuple[int, ...] = Field(
        (), description="Indices of cameras held constant, bit for bit (Ceres' "
        "SetParameterBlockConstant); a list or a comma-separated string such as 0,1.")
    fixed_points: tuple[int, ...] = Field(
        (), description="Indices of points held constant, bit for bit; a list or a "
        "comma-separated string.")
    refine_focal_length: bool = Field(
        True, description="Refine the focal length of every camera (COLMAP's option).")
    refine_principal_point: bool = Field(
        False, description="Refine the principal point, for camera models that have one.")
    refine_extra_params: bool = Field(
        True, description="Refine the distortion parameters (BAL's k1, k2).")
    covariance: bool = Field(
        False, description="Compute the covariance of the result: the inverse of J^T J of "
        "the whitened residuals at the solution, per camera and per point.")
    covariance_gauge: CovarianceGaugeName = Field(
        "refuse", description="With a free gauge J^T J is singular: refuse (say which "
        "cameras to fix) or pseudo-inverse (the minimum-norm covariance).")

    @field_validator("fixed_cameras", "fixed_points", mode="before")
    @classmethod
    def _parse_indices(cls, value: object) -> object:
        if isinstance(value, str):
            text = value.strip()
            try:
                return tuple(int(part) for part in text.split(",")) if text else ()
            except ValueError:
                message = f"expected comma-separated indices, got {value[:40]!r}"
                raise ValueError(message) from None
        return value

    @field_validator("fixed_cameras", "fixed_points")
    @classmethod
    def _check_indices(cls, value: tuple[int, ...]) -> tuple[int, ...]:
        if any(index < 0 for index in value):
            raise ValueError("indices must be non-negative")
        return tuple(sorted(set(value)))

    @field_validator("min_trust_region_radius")
    @classmethod
    def _check_min_radius(cls, value: float, info: ValidationInfo) -> float:
        largest = info.data.get("max_trust_region_radius")
        if largest is not None and value > largest:
            raise ValueError(f"must not exceed max_trust_region_radius ({largest:g})")
        return value

    @field_validator("max_lm_diagonal")
    @classmethod
    def _check_max_diagonal(cls, value: float, info: ValidationInfo) -> float:
        smallest = info.data.get("min_lm_diagonal")
        if smallest is not None and value < smallest:
            raise ValueError(f"must be at least min_lm_diagonal ({smallest:g})")
        return value

    @field_validator("device")
    @classmethod
    def _check_device(cls, value: str) -> str:
        value = value.strip()
        from .backends.registry import is_device

        if not (is_device(value) and value.isprintable()):
            raise ValueError(f"device {value!r}: expected cpu, opencl or opencl:PLATFORM:DEVICE")
        return value

    @field_validator("loss")
    @classmethod
    def _check_loss(cls, value: str) -> str:
        from .loss import make_loss

        make_loss(value)
        return value.strip()
