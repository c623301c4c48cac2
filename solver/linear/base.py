"""The step-solver interface, in the spirit of Ceres' `LinearSolver`.

A step solver returns the LM step d minimizing |J d + r|^2 + |diag(D) d|^2, i.e. solving
(J.T J + D^2) d = -J.T r, to the forcing tolerance `eta` (relative residual of the normal
equations) when it is iterative; exact solvers ignore `eta`. `deadline` (a
`time.perf_counter()` value: the end of the solve's `max_wall_time_s`) stops the CG
iterations of the pcg solvers there, with the iterate reached (CG's iterates decrease the
LM model monotonically, so each is a usable step); the others ignore it.
"""

from __future__ import annotations

import math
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
    # (-(J step).r, |J step|^2) when the solver computed them anyway (the mixed-precision
    # check does): the LM driver then skips its own product for the model decrease.
    model_terms: tuple[float, float] | None = None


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

    def solve(
        self, jacobian: Jacobian, residual: np.ndarray, diagonal: np.ndarray, eta: float,
        deadline: float | None = None,
    ) -> StepResult:
        """Solve (J.T J + diag(diagonal)^2) d = -J.T residual."""
