"""The compiled Schur step kernels against the numpy path: step time and solve time.

Not a test. Runs interleave numpy and compiled (the machine is shared) and report medians:

    python -m bench.schur_kernels step tests/data/ladybug-problem-49-7776-pre.txt.bz2
    python -m bench.schur_kernels step synthetic:1500:300000:0:6 --solvers cholmod --repeats 5
    python -m bench.schur_kernels solve tests/data/ladybug-problem-49-7776-pre.txt.bz2

`step`: one LM step of each step solver on the problem's Jacobian at its start (as the
driver sees it: Jacobi-scaled, first LM diagonal); `solve`: whole solves with default
options, wall time and time to 1.001 C* (C* the lowest final cost of the runs).
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from bench import problems
from bench.metrics import time_to
from solver.backends.kernel_load import load_kernels
from solver.linear.base import PerSolveOptions
from solver.options import SolverOptions

KERNELS = ("numpy", "compiled")


def start_jacobian(problem: object) -> tuple[object, np.ndarray, np.ndarray]:
    """Jacobian, residual and first LM diagonal at the problem's start (points renumbered
    as `solve` does), evaluated by the numpy evaluator so both paths see the same J."""
    from solver.evaluator import BundleAdjustmentEvaluator
    from solver.ordering import locality_order

    order = locality_order(problem)
    if order is not None:
        problem = order.apply(problem)
    evaluator = BundleAdjustmentEvaluator(problem, SolverOptions(cpu_kernels="numpy"))
    _, residual, jac = evaluator.linearize(evaluator.x0())
    jac.scale_columns(1.0 / (1.0 + np.sqrt(jac.column_norms_sq())))
    diagonal = np.sqrt(np.clip(jac.column_norms_sq() / 1e4, 1e-6, 1e32))
    return jac, residual, diagonal


def bench_steps(spec: str, solvers: list[str], repeats: int) -> None:
    from solver.linear.factory import make_step_solver

    jac, residual, diagonal = start_jacobian(problems.load_spec(spec))
    print(f"{problems.label(spec)}: {jac.num_cameras} cameras, {len(jac.camera_index)} "
          f"observations")
    for name in solvers:
        built, times, stages = {}, {k: [] for k in KERNELS}, {}
        for kernels in KERNELS:
            t0 = time.perf_counter()
            built[kernels] = make_step_solver(SolverOptions(linear_solver=name,
                                                            cpu_kernels=kernels), jac)
            print(f"  {name} {kernels}: setup {time.perf_counter() - t0:.3f} s")
            built[kernels].solve(jac, residual,
                                 PerSolveOptions(diagonal, 0.1))   # first-step buffers
        for _ in range(repeats):
            for kernels in KERNELS:
                t0 = time.perf_counter()
                stages[kernels] = built[kernels].solve(
                    jac, residual, PerSolveOptions(diagonal, 0.1)).timings
                times[kernels].append(time.perf_counter() - t0)
        med = {k: float(np.median(v)) for k, v in times.items()}
        print(f"  {name}: step median numpy {1e3 * med['numpy']:.1f} ms, compiled "
              f"{1e3 * med['compiled']:.1f} ms ({med['numpy'] / med['compiled']:.1f}x); "
              f"compiled stages {fmt(stages['compiled'])}, numpy stages "
              f"{fmt(stages['numpy'])}")


def fmt(timings: dict[str, float]) -> str:
    return ", ".join(f"{k} {1e3 * v:.1f}" for k, v in timings.items() if k != "refinements")


def bench_solves(spec: str, rounds: int, max_iterations: int) -> None:
    from solver import solve

    problem = problems.load_spec(spec)
    runs: dict[str, list[tuple[float, list[list[float]]]]] = {k: [] for k in KERNELS}
    for _ in range(rounds):
        for kernels in KERNELS:
            trace: list[list[float]] = []
            options = SolverOptions(cpu_kernels=kernels, max_iterations=max_iterations)
            summary = solve(problem, options,
                            callback=lambda r, t=trace: t.append([r.cost, r.wall_time_s]))
            runs[kernels].append((summary.wall_time_s, trace))
    best = min(cost for v in runs.values() for _, trace in v for cost, _ in trace)
    print(f"{problems.label(spec)}: C* = {best:.10g} (lowest cost of the runs)")
    for kernels, results in runs.items():
        reached = [time_to(trace, 1.001 * best) for _, trace in results]
        to_target = [r[0] for r in reached if r is not None]
        print(f"  {kernels}: whole solve median {np.median([w for w, _ in results]):.3f} s, "
              f"to 1.001 C* median {np.median(to_target) if to_target else float('nan'):.3f} s"
              f" ({len(to_target)}/{len(results)} runs reached it)")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("mode", choices=("step", "solve"))
    parser.add_argument("spec", help="a BAL file or synthetic:C:P:SEED:OBS")
    parser.add_argument("--solvers", default="dense_schur,cholmod,pcg")
    parser.add_argument("--repeats", type=int, default=15)
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--max-iterations", type=int, default=50)
    args = parser.parse_args()
    print(f"kernel load/compile: {load_kernels().seconds:.2f} s")
    if args.mode == "step":
        bench_steps(args.spec, args.solvers.split(","), args.repeats)
    else:
        bench_solves(args.spec, args.rounds, args.max_iterations)


if __name__ == "__main__":
    main()
