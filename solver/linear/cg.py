"""Preconditioned conjugate gradients, as Ceres' ConjugateGradientsSolver.

`CGResult` is what one CG solve of S x = b reports: the solution (None on failure), the
iterations, the termination (`base.TERMINATIONS`), a message, |S x - b| / |b| and |b|.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from .base import FAILURE, StepSummary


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
