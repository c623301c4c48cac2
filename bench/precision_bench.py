"""Precision strategies side by side: float64, mixed, float32-then-float64 (and float32) on
one problem, same step solver and device, each a full `solver.solve`.

    python -m bench.precision_bench --synthetic 1000 200000 --max-iterations 5 \
        --devices cpu opencl
    python -m bench.precision_bench --bal tests/data/ladybug-problem-49-7776-pre.txt.bz2
    python -m bench.precision_bench ... --threads 0 1 --write docs/benchmarks.md

Reports the final cost, its gap to the float64 one, iterations, wall time, time per
iteration and the linear-solver share, and the ratio of each strategy's time to
float64's (the `mixed` target: at most 0.7); with `--repeat N` the runs are interleaved
and the fastest of each is reported. `--write` replaces the `precision` block of
docs/benchmarks.md.
"""

from __future__ import annotations

import argparse
import shlex
import sys
import time
from pathlib import Path

from bench.markdown import machine_info, replace_block
from solver import SolverOptions, read_bal, solve
from solver.parallel import resolve_threads
from solver.synthetic import make_synthetic

STRATEGIES = ("float64", "mixed", "float32-then-float64", "float32")


def run(problem, precision: str, device: str, threads: int, args: argparse.Namespace) -> dict:
    options = SolverOptions(precision=precision, linear_solver=args.linear_solver,
                            device=device, max_iterations=args.max_iterations,
                            num_threads=threads)
    t0 = time.perf_counter()
    summary = solve(problem, options)
    wall = time.perf_counter() - t0
    return {"precision": precision, "status": summary.status, "cost": summary.final_cost,
            "iterations": summary.iterations, "wall_s": wall,
            "linear_s": summary.linear_solver_time_s,
            "phases": " + ".join(f"{p['precision']}:{p['iterations']}"
                                 for p in summary.phases or ())}


def table(rows: list[dict]) -> str:
    base = next(r for r in rows if r["precision"] == "float64")
    lines = ["| precision | final cost | gap to float64 | iterations (phases) | wall s | "
             "s / iteration | linear solver s | time / float64 |",
             "| --- | --- | --- | --- | --- | --- | --- | --- |"]
    for r in rows:
        gap = (r["cost"] - base["cost"]) / base["cost"]
        per = r["wall_s"] / max(r["iterations"], 1)
        lines.append(f"| {r['precision']} | {r['cost']:.7e} | {gap:+.1e} | {r['iterations']} "
                     f"({r['phases']}) | {r['wall_s']:.2f} | {per:.3f} | {r['linear_s']:.2f} "
                     f"| {r['wall_s'] / base['wall_s']:.2f} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    source = parser.add_mutually_exclusive_group(required=True)
    source.add_argument("--synthetic", nargs=2, type=int, metavar=("CAMERAS", "POINTS"))
    source.add_argument("--bal", type=Path)
    parser.add_argument("--linear-solver", default="pcg")
    parser.add_argument("--devices", nargs="+", default=["cpu"],
                        help="cpu (numpy) and/or opencl[:P:D]; one table each")
    parser.add_argument("--threads", nargs="+", type=int, default=[0],
                        help="num_threads values (0: every CPU); one table each, for cpu")
    parser.add_argument("--max-iterations", type=int, default=10)
    parser.add_argument("--repeat", type=int, default=1,
                        help="runs per strategy, interleaved; the fastest is reported "
                        "(the machine is shared)")
    parser.add_argument("--strategies", nargs="+", default=list(STRATEGIES))
    parser.add_argument("--write", type=Path, help="replace the precision block of this file")
    args = parser.parse_args(argv)
    if args.synthetic:
        problem = make_synthetic(*args.synthetic).problem
        name = f"synthetic {args.synthetic[0]} cameras, {args.synthetic[1]} points"
    else:
        problem = read_bal(args.bal)
        name = args.bal.name
    strategies = ["float64"] + [s for s in args.strategies if s != "float64"]
    tables = []
    cases = [(device, threads) for device in args.devices
             for threads in (args.threads if device == "cpu" else [0])]
    runs: dict[tuple, list[dict]] = {(c, s): [] for c in cases for s in strategies}
    for _ in range(args.repeat):  # every case and strategy interleaved
        for device, threads in cases:
            for s in strategies:
                runs[(device, threads), s].append(run(problem, s, device, threads, args))
    for device, threads in cases:
        rows = [min(runs[(device, threads), s], key=lambda r: r["wall_s"]) for s in strategies]
        label = f"device={device}" + (f", num_threads={threads} ({resolve_threads(threads)} "
                                      "used)" if device == "cpu" else "")
        tables.append(f"{label}:\n\n{table(rows)}")
        print(tables[-1], flush=True)
    text = "\n\n".join(tables)
    if args.write:
        command = "python -m bench.precision_bench " + shlex.join(
            argv if argv is not None else sys.argv[1:])
        block = (f"### Precision strategies: {name} ({problem.num_observations} "
                 f"observations), linear_solver={args.linear_solver}, "
                 f"{args.max_iterations} LM iterations, fastest of {args.repeat} "
                 f"interleaved runs\n\n`{command}`\n\n{machine_info()}\n\n{text}\n")
        args.write.write_text(replace_block(args.write.read_text(), "precision", block))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
