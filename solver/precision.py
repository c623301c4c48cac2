"""Precision strategies: which floating-point type each part of a solve uses.

- `float64`, `float32`: everything in that type (one phase).
- `mixed`: residuals, costs, rho and the parameter update in float64; for `pcg` the
  Jacobian blocks, Schur products and CG in float32 with the step refined in float64 to
  the float64 forcing tolerance (`linear.mixed_pcg` on the CPU, `linear.opencl_pcg.
  MixedPrecisionPCGSolver` on OpenCL, both chosen by `linear.factory` for the phase's
  precision `mixed`; OpenCL evaluations store the blocks in float32,
  numpy ones keep float64 blocks that the step rounds as it reads). The direct solvers
  (`cholmod`, `dense_schur`) run their float64 path under `mixed` (see docs/precision.md
  for the measurement).
- `float32-then-float64` (Angla et al. 2020, section 4.7): a float32 phase stopped by
  tolerances scaled to float32's machine epsilon, then a float64 phase from its solution
  with the user's tolerances.

Tolerance rule of a float32 phase (Kenens 2022, section 3.6.1: stopping criteria are
relative to the machine epsilon of the precision in use): every tolerance t becomes
max(t, EPS_FACTOR * eps32), eps32 = 2^-23.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .options import SolverOptions

EPS32 = float(np.finfo(np.float32).eps)
# A float32 phase stops once a relative change is within ten float32 roundings.
EPS_FACTOR = 10.0
SCALED_TOLERANCES = ("function_tolerance", "gradient_tolerance", "parameter_tolerance")
PHASED = "float32-then-float64"


def working_dtype(precision: str) -> np.dtype:
    """The type of residuals, costs and parameters under `precision` (its last phase's)."""
    return np.dtype(np.float32 if precision == "float32" else np.float64)


def float32_tolerances(options: SolverOptions) -> dict[str, float]:
    """The stopping tolerances of a float32 phase: each max(user, EPS_FACTOR * eps32)."""
    floor = EPS_FACTOR * EPS32
    scaled = {name: max(getattr(options, name), floor) for name in SCALED_TOLERANCES}
    if options.relative_gradient_tolerance > 0:
        scaled["relative_gradient_tolerance"] = max(options.relative_gradient_tolerance,
                                                    floor)
    return scaled


@dataclass(frozen=True)
class Phase:
    """One run of the LM driver: its options (precision float32 or float64) and the
    step-solver flavour (`mixed`: float32 linear algebra refined in float64)."""

    precision: str
    options: SolverOptions
    mixed: bool = False


def phases(options: SolverOptions) -> list[Phase]:
    """The LM runs a solve under `options.precision` consists of, in order."""
    if options.precision == "mixed":
        return [Phase("mixed", options.model_copy(update={"precision": "float64"}), True)]
    if options.precision == PHASED:
        first = options.model_copy(update={"precision": "float32",
                                           **float32_tolerances(options)})
        return [Phase("float32", first),
                Phase("float64", options.model_copy(update={"precision": "float64"}))]
    return [Phase(options.precision, options)]


def mixed_pcg(phase: Phase, num_cameras: int) -> bool:
    """Whether the phase's steps are the mixed-precision pcg."""
    from .linear.factory import resolve_name

    return phase.mixed and resolve_name(phase.options, num_cameras) == "pcg"


def jacobian_block_dtype(phase: Phase, num_cameras: int) -> np.dtype | None:
    """The Jacobian blocks' type of the phase's evaluations when it is not the evaluator's:
    float32 for the mixed pcg on OpenCL (its step reads them rounded anyway; J x, J^T r and
    the float64 check then read half the bytes). The numpy mixed pcg keeps float64 blocks:
    numpy's products of float32 blocks with float64 vectors cast inside and run slower."""
    from .backends.registry import OPENCL, backend_for

    if mixed_pcg(phase, num_cameras) and backend_for(phase.options.device).name == OPENCL:
        return np.dtype(np.float32)
    return None
