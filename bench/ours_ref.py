"""Faisceau's own solver on a benchmark problem: `solver.solve` with one step solver and
precision, the callback recording every IterationReport's cost and wall time. The final
solution is re-evaluated in float64 with the benchmark's own BAL cost."""

from __future__ import annotations

from types import SimpleNamespace
from typing import Any

from bench.bal_arrays import bal_cost, from_problem


def device_info(device: str) -> dict[str, str]:
    """Name and kind of a `device` option value; creates (and caches) its OpenCL context,
    so a timed solve does not pay for it (as pycolmap's import is not timed for Ceres)."""
    if device == "cpu":
        return {"device_name": "numpy", "device_type": "cpu"}
    from solver.backends import opencl

    context = opencl.get_context(device)
    return {"device_name": context.name, "device_type": opencl.device_type(context.device)}


def load_kernels(cpu_kernels: str | None) -> float | None:
    """Load the compiled kernels from numba's cache (compiling them if it is empty) before
    a timed solve, as pycolmap's import is not timed for Ceres; the seconds it took, None
    where the numpy kernels run. The whole-process benchmark counts this load."""
    from solver import SolverOptions
    from solver.backends import compiled

    if "cpu_kernels" not in SolverOptions.model_fields:
        return None
    kernels = cpu_kernels or SolverOptions().cpu_kernels
    if not compiled.use_compiled(kernels):
        return None
    from solver.backends.kernel_load import load_kernels

    return load_kernels().seconds


def _kernels_used(options: Any) -> str | None:
    """`compiled` or `numpy`: what the CPU hot loops ran with these options."""
    kernels = getattr(options, "cpu_kernels", None)
    if kernels is None:
        return None
    from solver.backends.compiled import use_compiled

    return "compiled" if use_compiled(kernels) else "numpy"


def run(problem: object, linear_solver: str, precision: str, max_iterations: int = 100,
        time_limit_s: float = 1e9, device: str = "cpu",
        cpu_kernels: str | None = None) -> dict[str, Any]:
    """Solve `problem` (a `solver.BALProblem`); returns a JSON-ready record with a trace.
    `cpu_kernels` (compiled, numpy, auto) is left at its default when None."""
    from solver import SolverOptions, solve

    extra = {} if cpu_kernels is None else {"cpu_kernels": cpu_kernels}
    options = SolverOptions(linear_solver=linear_solver, precision=precision, device=device,
                            max_iterations=max_iterations, max_wall_time_s=time_limit_s,
                            **extra)
    trace: list[list[float]] = []

    def callback(report: Any) -> None:
        trace.append([report.cost, report.wall_time_s])

    summary = solve(problem, options, callback=callback)
    record: dict[str, Any] = {
        "solver": f"faisceau_{linear_solver}_{precision}",
        "linear_solver_used": summary.linear_solver,
        "status": summary.status,
        "message": summary.message,
        "initial_cost": summary.initial_cost,
        "final_cost_reported": summary.final_cost,
        "final_cost": summary.final_cost,
        "iterations": summary.iterations,
        "successful_iterations": summary.successful_iterations,
        "wall_time_s": summary.wall_time_s,
        "stages": {
            "preprocessing": summary.preprocessing_time_s,
            "residual": summary.residual_time_s,
            "jacobian": summary.jacobian_time_s,
            "linear": summary.linear_solver_time_s,
        },
        "phases": [f"{p['precision']}:{p['iterations']}" for p in summary.phases or ()],
        "cpu_kernels": getattr(options, "cpu_kernels", None),
        "cpu_kernels_used": _kernels_used(options),
        "trace": trace,
    }
    if summary.cameras is not None and summary.points is not None:
        solution = from_problem(SimpleNamespace(
            cameras=summary.cameras, points=summary.points, camera_index=problem.camera_index,
            point_index=problem.point_index, observations=problem.observations))
        record["final_cost"] = bal_cost(solution)
    return record
