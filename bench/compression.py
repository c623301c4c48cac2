"""Size and time of compressing a job's result as the service sends it: the JSON result
(what gzip in transit sees) and the BAL text (`?format=bal`, `bal.gz`, `bal.bz2`), at
several levels.

    python -m bench.compression tests/data/ladybug-problem-49-7776-pre.txt.bz2 --repeat 5

The solution is the input perturbed by 1e-3 (refined parameters have full-precision
digits, as a solve's do); times are the median of `--repeat` runs.
"""

from __future__ import annotations

import argparse
import bz2
import gzip
import json
import statistics
import time
from collections.abc import Callable

import numpy as np


def median_time(work: Callable[[], bytes], repeat: int) -> tuple[float, bytes]:
    """Median wall time of `work()` over `repeat` runs, and its last output."""
    times, out = [], b""
    for _ in range(repeat):
        start = time.perf_counter()
        out = work()
        times.append(time.perf_counter() - start)
    return statistics.median(times), out


def main(argv: list[str] | None = None) -> None:
    """Print one row per (body, compressor, level): bytes, ratio, milliseconds."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("problem")
    parser.add_argument("--repeat", type=int, default=5)
    args = parser.parse_args(argv)

    from solver import read_bal
    from solver.bal import bal_bytes

    problem = read_bal(args.problem)
    rng = np.random.default_rng(0)
    cameras = problem.cameras + 1e-3 * rng.standard_normal(problem.cameras.shape)
    points = problem.points + 1e-3 * rng.standard_normal(problem.points.shape)
    bodies = {"json": json.dumps({"cameras": cameras.tolist(),
                                  "points": points.tolist()}).encode(),
              "bal": bal_bytes(problem.with_solution(cameras, points))}
    print("| body | bytes | compressor | bytes out | ratio | ms |")
    print("|---|---|---|---|---|---|")
    for name, body in bodies.items():
        cases = [(f"gzip {level}", lambda b=body, lv=level: gzip.compress(b, lv, mtime=0))
                 for level in (1, 6, 9)]
        cases.append(("bz2 9", lambda b=body: bz2.compress(b, 9)))
        for label, work in cases:
            seconds, out = median_time(work, args.repeat)
            print(f"| {name} | {len(body)} | {label} | {len(out)} | "
                  f"{len(out) / len(body):.3f} | {seconds * 1000:.0f} |")


if __name__ == "__main__":
    main()
