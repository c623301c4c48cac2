"""Time and memory of the covariance of a solved synthetic problem (docs/covariance.md).

    python -m bench.covariance_cost --cameras 1000 --points 200000

Solves `solver.synthetic.make_synthetic(cameras, points)` with cameras 0 and 1 fixed,
then computes the covariance (`solver.bundle.with_covariance`) and prints its wall time,
the process's peak RSS before and after it, and the method used. `--covariance-kernels
numpy` computes the covariance on the numpy reference (S^-1 by CHOLMOD solves for its
block columns instead of the compiled selected inversion), for the side-by-side;
`--supernode-width 1` runs the selected inversion column by column instead of by runs of
up to `solver.covariance.SUPERNODE_WIDTH` columns sharing one pattern.
"""

from __future__ import annotations

import argparse
import json
import resource
import time

import solver
from solver import covariance
from solver.bundle import with_covariance
from solver.synthetic import make_synthetic


def peak_rss_mib() -> float:
    """The process's peak resident set size so far, in MiB (Linux: ru_maxrss in KiB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cameras", type=int, default=1000)
    parser.add_argument("--points", type=int, default=200000)
    parser.add_argument("--observations-per-point", type=int, default=5)
    parser.add_argument("--max-iterations", type=int, default=10)
    parser.add_argument("--covariance-kernels", choices=("auto", "numpy"), default="auto")
    parser.add_argument("--supernode-width", type=int, default=covariance.SUPERNODE_WIDTH)
    args = parser.parse_args()
    covariance.SUPERNODE_WIDTH = args.supernode_width
    problem = make_synthetic(args.cameras, args.points,
                             observations_per_point=args.observations_per_point,
                             seed=1).problem
    options = solver.SolverOptions(fixed_cameras="0,1", max_iterations=args.max_iterations)
    t0 = time.perf_counter()
    summary = solver.solve(problem, options)
    solve_s = time.perf_counter() - t0
    before = peak_rss_mib()
    t1 = time.perf_counter()
    summary = with_covariance(summary, problem, options.model_copy(
        update={"covariance": True, "cpu_kernels": args.covariance_kernels}))
    covariance_s = time.perf_counter() - t1
    print(json.dumps({
        "cameras": problem.num_cameras, "points": problem.num_points,
        "observations": problem.num_observations, "solve_status": summary.status,
        "covariance_kernels": args.covariance_kernels, "supernode_width": args.supernode_width,
        "solve_s": round(solve_s, 2), "covariance_s": round(covariance_s, 2),
        "peak_rss_before_mib": round(before), "peak_rss_after_mib": round(peak_rss_mib()),
        **summary.covariance_info}))


if __name__ == "__main__":
    main()
