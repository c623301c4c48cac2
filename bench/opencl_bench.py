"""Time per LM step: numpy pcg vs OpenCL pcg, per problem, device and precision.

One LM step here is what the driver's `solve_step` pays: the step solver's `solve` on a
fixed linearization (the initial point, damping of the initial trust region), repeated
`--repeat` times after one warm-up (which pays kernel JIT on PoCL). The step solver is the
one `solver.solve` would use for that precision (`solver.precision`: `mixed` is float32
pcg refined in float64, on the CPU and on OpenCL). Full solves, time to 1.001·C* and
memory per device and precision are `bench/device_bench.py`'s.

    python -m bench.opencl_bench [--device opencl] [--problems ladybug 500x100000]

Problems are `bench.device_bench.problem_spec` tokens (ladybug, trafalgar, CAMERASxPOINTS
or a BAL path). Prints one table (`--json FILE` writes the rows, `--append FILE` adds them
as JSON lines, `--print FILE` prints the table of such a file). Never run as a test.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from bench import problems
from bench.device_bench import problem_spec, read_rows
from solver import SolverOptions
from solver.bundle import make_evaluator
from solver.linear.base import PerSolveOptions
from solver.linear.factory import make_step_solver
from solver.precision import phases

PRECISIONS = ("float64", "float32", "mixed")


def step_times(problem, options: SolverOptions, repeat: int) -> dict[str, float]:
    """Warm-up and median time of one step solve at the initial linearization."""
    phase = phases(options)[0]
    evaluator = make_evaluator(problem, phase.options)
    t = time.perf_counter()
    solver = make_step_solver(phase.options, evaluator, phase.precision)
    setup = time.perf_counter() - t
    _, residual, jacobian = evaluator.linearize(evaluator.x0())
    diagonal = np.sqrt(np.clip(jacobian.column_norms_sq(), options.min_lm_diagonal,
                               options.max_lm_diagonal) / options.initial_trust_region_radius)
    diagonal = diagonal.astype(jacobian.dtype)
    t = time.perf_counter()
    result = solver.solve(jacobian, residual, PerSolveOptions(diagonal, options.eta))
    first = time.perf_counter() - t
    times = []
    for _ in range(repeat):
        t = time.perf_counter()
        result = solver.solve(jacobian, residual, PerSolveOptions(diagonal, options.eta))
        times.append(time.perf_counter() - t)
    timings = result.timings
    return {"setup_s": setup, "first_step_s": first, "step_s": float(np.median(times)),
            "cg_iterations": result.iterations, "build_s": timings.get("build_s", np.nan),
            "cg_s": timings.get("cg", np.nan)}


def run_case(name: str, problem, device: str, precision: str, repeat: int) -> dict:
    """One table row."""
    options = SolverOptions(linear_solver="pcg", device=device, precision=precision)
    return {"problem": name, "device": device, "precision": precision,
            **step_times(problem, options, repeat)}


def table(rows: list[dict]) -> str:
    head = (f"{'problem':<22} {'device':<14} {'prec':<8} {'setup':>7} {'1st step':>8} "
            f"{'step':>8} {'build':>8} {'cg':>8} {'cg_it':>5}")
    lines = [head]
    for r in rows:
        lines.append(
            f"{r['problem']:<22} {r['device']:<14} {r['precision']:<8} {r['setup_s']:>7.3f} "
            f"{r['first_step_s']:>8.3f} {r['step_s']:>8.4f} {r['build_s']:>8.4f} "
            f"{r['cg_s']:>8.4f} {r['cg_iterations']:>5d}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", action="append", help="OpenCL device(s) besides cpu "
                        "(default: opencl)")
    parser.add_argument("--problems", nargs="+", default=["ladybug", "500x100000"])
    parser.add_argument("--precisions", nargs="+", default=list(PRECISIONS),
                        choices=PRECISIONS)
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--no-cpu", action="store_true", help="skip the numpy baseline")
    parser.add_argument("--json", help="write the rows to this file")
    parser.add_argument("--append", help="append each row as one JSON line to this file")
    parser.add_argument("--print", dest="print_file", help="only print the table of the "
                        "rows in this JSON-lines file (from --append)")
    args = parser.parse_args(argv)
    if args.print_file:
        print(table(read_rows(Path(args.print_file))))
        return 0
    devices = ([] if args.no_cpu else ["cpu"]) + (args.device or ["opencl"])
    rows = []
    for token in args.problems:
        spec = problem_spec(token)
        problem = problems.load_spec(spec)
        for device in devices:
            for precision in args.precisions:
                rows.append(run_case(problems.label(spec), problem, device, precision,
                                     args.repeat))
                print(json.dumps(rows[-1]), flush=True)
                if args.append:
                    with open(args.append, "a") as out:
                        out.write(json.dumps(rows[-1]) + "\n")
    print(table(rows))
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
