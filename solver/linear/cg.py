"""Preconditioned conjugate gradients, one loop for every backend (Ceres'
ConjugateGradientsSolver over its vector operations).

`conjugate_gradients` runs PCG on S x = b over a `CGVectors`: the backend keeps x, r, z,
p, q (host arrays, device buffers) and does the vector work; the loop holds only scalars.
The operations are the ones a fused backend needs, so an OpenCL backend can run each as
one or two kernels with a few scalars read back: `update` is x += alpha p, r -= alpha q,
z = M r with r.r and r.z in one pass. Stopping follows Ceres' forcing sequence:
|S x - b| <= eta |b| after at least `min_iterations`, the `cap`, or the deadline (the
iterate reached is returned: CG's iterates decrease the model monotonically).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from .base import (
    FAILURE,
    MAX_ITERATIONS,
    SUCCESS,
    TIME_LIMIT,
    StepSummary,
    dot64,
    past,
    time_limit_message,
)


@dataclass
class CGResult:
    """One CG solve: x (None on failure), iterations, termination, message, relative
    residual |S x - b| / |b|, and |b|."""

    x: Any
    iterations: int
    termination: str
    message: str
    relative_residual: float
    rhs_norm: float

    @property
    def ok(self) -> bool:
        return self.termination != FAILURE

    def summary(self, step: np.ndarray, timings: dict[str, float]) -> StepSummary:
        """The step summary of a solve whose step is `step` and whose CG this was."""
        return StepSummary(step, iterations=self.iterations, termination=self.termination,
                           message=self.message, relative_residual=self.relative_residual,
                           rhs_norm=self.rhs_norm, timings=timings)


class CGVectors(Protocol):
    """The vector operations of one PCG solve of S x = b; the backend holds the vectors."""

    def rhs_dot(self) -> float:
        """x <- 0; return b.b."""

    def start(self) -> float:
        """r <- b, z <- M r, p <- z; return r.z."""

    def matvec(self) -> float:
        """q <- S p; return p.q."""

    def update(self, alpha: float) -> tuple[float, float]:
        """x += alpha p, r -= alpha q, z <- M r; return (r.r, r.z)."""

    def update_direction(self, beta: float) -> None:
        """p <- z + beta p."""

    def solution(self) -> Any:
        """x (an array, or the backend's handle of it)."""


def conjugate_gradients(vectors: CGVectors, eta: float, min_iterations: int, cap: int,
                        deadline: float | None = None) -> CGResult:
    """PCG on the backend's S x = b, in at most `cap` iterations."""
    b_norm = math.sqrt(max(vectors.rhs_dot(), 0.0))
    if b_norm == 0.0:
        return CGResult(vectors.solution(), 0, SUCCESS, "zero right-hand side", 0.0, b_norm)
    tolerance = eta * b_norm
    rz = vectors.start()
    relative = 1.0
    for iteration in range(1, cap + 1):
        pq = vectors.matvec()
        if not pq > 0 or not math.isfinite(pq):
            return CGResult(None, iteration, FAILURE, "S is not positive definite "
                            "(p^T S p <= 0 in CG)", relative, b_norm)
        rr, rz_new = vectors.update(rz / pq)
        r_norm = math.sqrt(max(rr, 0.0))
        relative = r_norm / b_norm
        if r_norm <= tolerance and iteration >= min_iterations:
            return CGResult(vectors.solution(), iteration, SUCCESS,
                            f"converged: relative residual {relative:.3g}", relative, b_norm)
        if past(deadline):
            return CGResult(vectors.solution(), iteration, TIME_LIMIT,
                            time_limit_message(iteration, relative), relative, b_norm)
        vectors.update_direction(rz_new / rz)
        rz = rz_new
    return CGResult(vectors.solution(), cap, MAX_ITERATIONS,
                    f"reached {cap} iterations: relative residual {relative:.3g}", relative,
                    b_norm)


class HostCGVectors:
    """`CGVectors` on host arrays: S an operator with `matvec`, M a preconditioner with
    `apply` (`preconditioners`); dot products accumulate in float64 (`base.dot64`)."""

    def __init__(self, operator: Any, b: np.ndarray, preconditioner: Any) -> None:
        self.operator, self.b, self.preconditioner = operator, b, preconditioner
        self.x = np.zeros_like(b)
        self.r = self.z = self.p = self.q = b

    def rhs_dot(self) -> float:
        self.x = np.zeros_like(self.b)
        return dot64(self.b, self.b)

    def start(self) -> float:
        self.r = self.b.copy()
        self.z = self.preconditioner.apply(self.r)
        self.p = self.z.copy()
        return dot64(self.r, self.z)

    def matvec(self) -> float:
        self.q = self.operator.matvec(self.p)
        return dot64(self.p, self.q)

    def update(self, alpha: float) -> tuple[float, float]:
        self.x += alpha * self.p
        self.r -= alpha * self.q
        rr = dot64(self.r, self.r)
        self.z = self.preconditioner.apply(self.r)
        return rr, dot64(self.r, self.z)

    def update_direction(self, beta: float) -> None:
        self.p *= beta
        self.p += self.z

    def solution(self) -> np.ndarray:
        return self.x
