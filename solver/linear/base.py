"""The step-solver interface, in the spirit of Ceres' `LinearSolver`.

A step solver returns the LM step d minimizing |J d + r|^2 + |diag(D) d|^2, i.e. solving
(J.T J + D^2) d = -J.T r, to the forcing tolerance `eta` (relative residual of the normal
equations) when it is iterative; exact solvers ignore `eta`. `deadline` (a
`time.perf_counter()` value: the end of the solve's `max_wall_time_s`) stops the CG
iterations of the pcg solvers there, with the iterate reached (CG's iterates decrease the
LM model monotonically, so each is a usable step); the others ignore it.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from ..jacobian import Jacobian


@dataclass
class StepResult:
    """A step and what it cost to compute."""

    step: np.ndarray
    iterations: int = 1
    success: bool = True
    message: str = ""
    # J @ step when the solver computed it anyway (the mixed-precision check does): the
    # LM driver then skips its own product for the model decrease.
    jacobian_step: np.ndarray | None = None


def past(deadline: float | None) -> bool:
    """Whether the solve's time limit (a perf_counter value, or None: none) has passed."""
    return deadline is not None and time.perf_counter() >= deadline


def time_limit_message(iterations: int, relative_residual: float) -> str:
    return (f"stopped at the solve's time limit after {iterations} iterations: relative "
            f"residual {relative_residual:.3g}")


class StepSolver(Protocol):
    """Computes LM steps for Jacobians of one problem structure."""

    name: str

    def solve(
        self, jacobian: Jacobian, residual: np.ndarray, diagonal: np.ndarray, eta: float,
        deadline: float | None = None,
    ) -> StepResult:
        """Solve (J.T J + diag(diagonal)^2) d = -J.T residual."""
