"""device=opencl solves with the host evaluator (numpy camera model, Jacobian blocks
uploaded to the Schur step every step) against the device evaluator (camera kernels, the
Jacobian kept on the device), interleaved in one process, fastest of `--repeat`.

    python -m bench.opencl_evaluator_bench --problems ladybug synthetic \
        --precisions float64 mixed --max-iterations 5 --repeat 3

Each run is what `solver.solve` does for the precision's single phase (the step solver of
`solver.linear.factory.make_step_solver`, the LM driver `solver.lm.minimize`) with only
the evaluator differing, after one untimed warm-up run per case (0 iterations: the kernel
builds). Prints, per problem and precision, wall time and its split (residual = candidate
costs, jacobian = linearization + gradient + column scaling, linear = step solves, as
`SolveSummary` reports them), the CG iterations, the final cost and the device/host
ratio. `synthetic` is `make_synthetic(1000, 200000).problem` (10^6 observations).
Never run as a test.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from solver import SolverOptions, read_bal
from solver.evaluator import BundleAdjustmentEvaluator
from solver.linear.factory import make_step_solver
from solver.lm import minimize
from solver.precision import phases

DATA = Path(__file__).resolve().parent.parent / "tests" / "data"
EVALUATORS = ("host", "device")


def load(name: str):
    """A named problem: ladybug, trafalgar or synthetic (1000 cameras, 200 000 points)."""
    if name == "synthetic":
        from solver.synthetic import make_synthetic
        return make_synthetic(1000, 200_000).problem
    files = {"ladybug": "ladybug-problem-49-7776-pre.txt.bz2",
             "trafalgar": "trafalgar-problem-21-11315-pre.txt.bz2"}
    return read_bal(DATA / files[name])


def run(problem, precision: str, evaluator_kind: str, args: argparse.Namespace) -> dict:
    """One solve; the clock starts before the evaluator is built, as `solve`'s does."""
    from solver.backends.opencl_evaluator import OpenCLEvaluator
    options = SolverOptions(device=args.device, linear_solver="pcg", precision=precision,
                            max_iterations=args.max_iterations)
    (phase,) = phases(options)
    start = time.perf_counter()
    make = OpenCLEvaluator if evaluator_kind == "device" else BundleAdjustmentEvaluator
    evaluator = make(problem, phase.options)
    step_solver = make_step_solver(phase.options, evaluator, phase.precision)
    cg: list[int] = []
    result = minimize(evaluator, evaluator.x0(), step_solver, phase.options,
                      lambda report: cg.append(report.linear_solver_iterations),
                      start_time=start)
    return {"wall_s": time.perf_counter() - start, "residual_s": result.residual_time_s,
            "jacobian_s": result.jacobian_time_s, "linear_s": result.linear_solver_time_s,
            "cost": result.final_cost, "iterations": result.iterations, "cg": sum(cg)}


OPERATIONS = ("linearize", "J^T r", "column norms", "scale + J x", "cost")


def one_iteration(evaluator) -> dict[str, float]:
    """Seconds of each evaluator operation of one LM iteration (device ones include their
    transfers: x up, r down, vectors both ways)."""
    import numpy as np
    x = evaluator.x0()
    clock = [time.perf_counter()]
    _, residual, jacobian = evaluator.linearize(x)
    clock.append(time.perf_counter())
    jacobian.rmatvec(residual)
    clock.append(time.perf_counter())
    scale = 1 / (1 + np.sqrt(jacobian.column_norms_sq()))
    clock.append(time.perf_counter())
    jacobian.scale_columns(scale)
    jacobian.matvec(scale)
    clock.append(time.perf_counter())
    evaluator.cost(x)
    clock.append(time.perf_counter())
    return dict(zip(OPERATIONS, np.diff(clock), strict=True))


def operation_times(problem, args: argparse.Namespace) -> dict[str, dict[str, float]]:
    """Fastest time of each operation, float64, host and device evaluator interleaved."""
    from solver.backends.opencl_evaluator import OpenCLEvaluator
    options = SolverOptions(device=args.device, linear_solver="pcg")
    evaluators = {"host": BundleAdjustmentEvaluator(problem, options),
                  "device": OpenCLEvaluator(problem, options)}
    best: dict[str, dict[str, float]] = {}
    for _ in range(args.repeat + 1):
        for kind, evaluator in evaluators.items():
            times = one_iteration(evaluator)
            best[kind] = {n: min(t, best.get(kind, times)[n]) for n, t in times.items()}
    return best


def table(name: str, best: dict[tuple[str, str], dict]) -> str:
    lines = [f"### {name}", "",
             "| precision | evaluator | wall s | residual s | jacobian s | linear s | "
             "iterations | CG iterations | final cost | wall / host |",
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for (precision, kind), r in best.items():
        host = best[(precision, "host")]["wall_s"]
        lines.append(f"| {precision} | {kind} | {r['wall_s']:.3f} | {r['residual_s']:.3f} | "
                     f"{r['jacobian_s']:.3f} | {r['linear_s']:.3f} | {r['iterations']} | "
                     f"{r['cg']} | {r['cost']:.9e} | {r['wall_s'] / host:.2f} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--problems", nargs="+", default=["ladybug", "synthetic"])
    parser.add_argument("--precisions", nargs="+", default=["float64", "mixed"],
                        choices=["float64", "mixed", "float32"])
    parser.add_argument("--device", default="opencl")
    parser.add_argument("--max-iterations", type=int, default=5)
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--operations-only", action="store_true",
                        help="only time the evaluator operations of one iteration")
    args = parser.parse_args(argv)
    for name in args.problems:
        problem = load(name)
        ops = operation_times(problem, args)
        print(f"### {name}: evaluator operations, float64, ms (fastest of {args.repeat})\n\n"
              f"| evaluator | {' | '.join(OPERATIONS)} |\n|{' --- |' * (len(OPERATIONS) + 1)}")
        for kind, times in ops.items():
            print(f"| {kind} | " + " | ".join(f"{1e3 * times[n]:.1f}" for n in OPERATIONS)
                  + " |")
        print(flush=True)
        if args.operations_only:
            continue
        cases = [(p, k) for p in args.precisions for k in EVALUATORS]
        warm = argparse.Namespace(**{**vars(args), "max_iterations": 0})
        for precision, kind in cases:
            run(problem, precision, kind, warm)
        best: dict[tuple[str, str], dict] = {}
        for _ in range(args.repeat):
            for case in cases:
                r = run(problem, *case, args)
                if case not in best or r["wall_s"] < best[case]["wall_s"]:
                    best[case] = r
        print(table(f"{name}: {problem.num_cameras} cameras, {problem.num_points} points, "
                    f"{problem.num_observations} observations, {args.max_iterations} "
                    f"iterations, fastest of {args.repeat}", best), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
