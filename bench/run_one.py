"""Run one solver on one problem in this process and write a JSON record (the child of
`bench.compare`; one fresh process per run so its peak RSS belongs to that run alone).

`python -m bench.run_one SOLVER SPEC --out FILE [--front-only] [--max-iterations N]
[--time-limit S] [--threads T] [--cpu-kernels K]`, SOLVER one of `ceres`, `scipy`,
`faisceau:LINEAR_SOLVER:PRECISION[:DEVICE]` (DEVICE a `device` option value, e.g.
`opencl:0:0`; default cpu; K the `cpu_kernels` option of Faisceau's runs).
"""

from __future__ import annotations

import argparse
import importlib
import json
import os
import resource
import time
from pathlib import Path
from typing import Any


def current_rss_mb() -> float:
    """Resident set size now, in MiB (Linux /proc)."""
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def peak_rss_mb() -> float:
    """Peak resident set size of this process so far, in MiB."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def run(solver: str, spec: str, front_only: bool, max_iterations: int, time_limit_s: float,
        threads: int, cpu_kernels: str | None = None) -> dict[str, Any]:
    """Load the problem (not timed as solving), run the solver, add memory and load time."""
    from bench import problems

    info: dict[str, Any] = {}
    if solver == "ceres":  # heavy imports before the baseline RSS is taken
        importlib.import_module("pycolmap")
    elif solver.startswith("faisceau:"):
        from bench import ours_ref

        importlib.import_module("solver.bundle")
        _, linear_solver, precision, *device = solver.split(":", 3)
        device = device[0] if device else "cpu"
        info = ours_ref.device_info(device) | {"jit_load_s": ours_ref.load_kernels(cpu_kernels)}
    baseline = current_rss_mb()
    start = time.perf_counter()
    if solver.startswith("faisceau:"):
        problem = (problems.to_solver_problem(problems.load_arrays(spec, True))
                   if front_only else problems.load_spec(spec))
        load_time = time.perf_counter() - start
        sizes = [len(problem.cameras), len(problem.points), len(problem.observations)]
        record = ours_ref.run(problem, linear_solver, precision, max_iterations, time_limit_s,
                              device, cpu_kernels)
    else:
        bal = problems.load_arrays(spec, front_only)
        load_time = time.perf_counter() - start
        sizes = list(bal.sizes)
        if solver == "ceres":
            from bench import ceres_ref

            record = ceres_ref.run(bal, max_iterations, threads, time_limit_s)
        elif solver == "scipy":
            from bench import scipy_ref

            record = scipy_ref.run(bal, time_limit_s)
        else:
            raise SystemExit(f"unknown solver {solver!r}")
    record.update(info, sizes=sizes, load_time_s=load_time, baseline_rss_mb=baseline,
                  peak_rss_mb=peak_rss_mb())
    return record


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("solver")
    parser.add_argument("spec")
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--front-only", action="store_true")
    parser.add_argument("--max-iterations", type=int, default=100)
    parser.add_argument("--time-limit", type=float, default=1e9)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--cpu-kernels", choices=("auto", "compiled", "numpy"))
    args = parser.parse_args(argv)
    record = run(args.solver, args.spec, args.front_only, args.max_iterations,
                 args.time_limit, args.threads, args.cpu_kernels)
    args.out.write_text(json.dumps(record))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
