"""Step solvers behind one interface (`base.StepSolver`), chosen by name."""

from .base import PerSolveOptions, StepSolver, StepSolverOptions, StepSummary
from .factory import make_step_solver, resolve_name

__all__ = ["PerSolveOptions", "StepSolver", "StepSolverOptions", "StepSummary",
           "make_step_solver", "resolve_name"]
