"""The stored parsed form of a job's input (`worker.job_io.problem_npz`) against the upload:
its size, the time to write it, and the time to load it against the time to parse the
upload again. `python -m bench.parsed_input [--level N] [FILE ...]` (default: Ladybug and
Trafalgar; `--level` the deflate level, default the service's)."""

from __future__ import annotations

import sys
import time
from pathlib import Path

from solver import read_bal
from worker import job_io
from worker.job_io import problem_from_npz, problem_npz

DATA = Path(__file__).resolve().parents[1] / "tests" / "data"
DEFAULT = ("ladybug-problem-49-7776-pre.txt.bz2", "trafalgar-problem-21-11315-pre.txt.bz2")


def best_of(repeats: int, run) -> tuple[float, object]:
    """The least time of `repeats` calls of `run`, and its last value."""
    best, value = float("inf"), None
    for _ in range(repeats):
        start = time.perf_counter()
        value = run()
        best = min(best, time.perf_counter() - start)
    return best, value


def main(paths: list[str]) -> None:
    print("| input | upload (bytes) | parsed npz (bytes) | parse (s) | npz write (s) | "
          "npz load (s) |")
    print("|---|---|---|---|---|---|")
    for name in paths or [str(DATA / n) for n in DEFAULT]:
        raw = Path(name).read_bytes()
        parse_s, problem = best_of(3, lambda raw=raw: read_bal(raw))
        write_s, npz = best_of(5, lambda problem=problem: problem_npz(problem))
        load_s, _ = best_of(5, lambda npz=npz: problem_from_npz(npz))
        print(f"| {Path(name).name} | {len(raw)} | {len(npz)} | {parse_s:.3f} | "
              f"{write_s:.3f} | {load_s:.4f} |")


if __name__ == "__main__":
    args = sys.argv[1:]
    if args[:1] == ["--level"]:
        job_io.PARSED_COMPRESSLEVEL = int(args[1])
        args = args[2:]
    main(args)
