"""Where each Schur step solver stops winning: time to 1.001·C* of `dense_schur`, `cholmod`
and `pcg` on synthetic ring problems of growing size (the `auto` thresholds of
`solver.linear.factory` are set from this). Not a test. Example:

    python -m bench.crossover --sizes 25,50,100,200,400,1000,2000 --points-per-camera 100

C* is the lowest final cost the three reached on that problem; `dense_schur` is skipped
above `--dense-max-cameras`. Each run is `solver.solve` with default options in this
process, one after the other (the machine is shared: read ratios, not absolute times).
"""

from __future__ import annotations

import argparse
import gc
import math

from solver import SolverOptions, solve
from solver.synthetic import make_synthetic

SOLVERS = ("dense_schur", "cholmod", "pcg")


def time_to(trace: list[tuple[float, float]], target: float) -> float:
    """First wall time at which the cost was <= target (inf if never)."""
    return next((t for cost, t in trace if cost <= target), math.inf)


def run(num_cameras: int, points_per_camera: int, solvers: list[str], max_iterations: int,
        time_limit_s: float) -> dict[str, tuple[float, float, int, float]]:
    """{solver: (final cost, time to 1.001 C*, iterations, linear seconds per iteration)}."""
    problem = make_synthetic(num_cameras, num_cameras * points_per_camera, seed=0).problem
    traces, finals = {}, {}
    for name in solvers:
        trace: list[tuple[float, float]] = []
        options = SolverOptions(linear_solver=name, max_iterations=max_iterations,
                                max_wall_time_s=time_limit_s)
        summary = solve(problem, options, lambda r, t=trace: t.append((r.cost, r.wall_time_s)))
        traces[name] = trace
        finals[name] = (summary.final_cost, summary.iterations,
                        summary.linear_solver_time_s / max(summary.iterations, 1))
        del summary
        gc.collect()
    best = min(f[0] for f in finals.values())
    return {name: (finals[name][0], time_to(traces[name], 1.001 * best), finals[name][1],
                   finals[name][2]) for name in solvers}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", default="25,50,100,200,400,1000")
    parser.add_argument("--points-per-camera", type=int, default=100)
    parser.add_argument("--dense-max-cameras", type=int, default=400)
    parser.add_argument("--max-iterations", type=int, default=50)
    parser.add_argument("--time-limit", type=float, default=120.0)
    args = parser.parse_args(argv)
    print("| cameras | observations | " + " | ".join(
        f"{s}: to 1.001·C* s (it, linear s/it)" for s in SOLVERS) + " | fastest |")
    print("| ---: | ---: |" + " ---: |" * len(SOLVERS) + " --- |")
    for n in (int(s) for s in args.sizes.split(",") if s):
        solvers = [s for s in SOLVERS if s != "dense_schur" or n <= args.dense_max_cameras]
        result = run(n, args.points_per_camera, solvers, args.max_iterations, args.time_limit)
        cells = []
        for s in SOLVERS:
            if s not in result:
                cells.append("—")
                continue
            _, t, it, lin = result[s]
            cells.append(f"{t:.3g} ({it}, {lin:.3g})" if math.isfinite(t) else
                         f"not reached ({it}, {lin:.3g})")
        fastest = min(result, key=lambda s: result[s][1])
        nobs = 5 * n * args.points_per_camera
        print(f"| {n} | {nobs} | " + " | ".join(cells) + f" | {fastest} |", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
