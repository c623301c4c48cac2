"""The issue-4 CPU target, measured on a noisy machine: `mixed` vs float64 pcg, time to
1.001·C*, over several interleaved rounds.

    python -m bench.mixed_target --synthetic 3000x600000 --c-star 6.7118359e+05 \
        --devices cpu opencl:0:0 --rounds 5 --max-iterations 5 --write docs/benchmarks.md

One round runs, per device, a float64 and a `mixed` pcg solve (`bench.device_bench`
cases: each a fresh subprocess), the order alternating from round to round so that
neither precision always runs first. Per round the ratio is mixed / float64 time to
1.001·C* (a run that does not reach it has no ratio). Prints one table per device and the
median, spread and count of rounds at or under 0.7; `--write` replaces the
`mixed-target` block of a markdown file. Never run as a test.
"""

from __future__ import annotations

import argparse
import json
import shlex
import statistics
import sys
import time
from pathlib import Path
from typing import Any

from bench import markdown, metrics, problems
from bench.device_bench import THRESHOLD, problem_spec, run_case, warm_up

BLOCK = "mixed-target"
TARGET = 0.7
PAIR = ("float64", "mixed")


def parse_args(argv: list[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--synthetic", default="3000x600000",
                        help="the synthetic problem, CAMERASxPOINTS")
    parser.add_argument("--c-star", type=float,
                        help="C* of the problem (e.g. a converged cholmod run's final cost); "
                        "needed unless --print")
    parser.add_argument("--devices", nargs="+", default=["cpu"],
                        help="cpu (numpy) and/or OpenCL device option values")
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--max-iterations", type=int, default=50)
    parser.add_argument("--threshold", type=float, default=THRESHOLD,
                        help=f"time to THRESHOLD·C* (default {THRESHOLD}); another value "
                        "writes the block mixed-target-THRESHOLD")
    parser.add_argument("--time-limit", type=float, default=80.0,
                        help="max_wall_time_s of each solve")
    parser.add_argument("--json", type=Path, help="write the rows to this file")
    parser.add_argument("--print", dest="print_file", type=Path,
                        help="only render the rows of this JSON file")
    parser.add_argument("--write", type=Path, help="replace the mixed-target block")
    args = parser.parse_args(argv)
    if args.c_star is None and args.print_file is None:
        parser.error("--c-star is needed to run rounds")
    return args


def run_rounds(args: argparse.Namespace) -> list[dict[str, Any]]:
    """Every round's float64 and mixed solve per device, each row printed as it ends."""
    spec = problem_spec(args.synthetic)
    warm_up(args.devices, list(PAIR))
    rows = []
    for index in range(args.rounds):
        order = PAIR if index % 2 == 0 else PAIR[::-1]
        for device in args.devices:
            for precision in order:
                case = {"problem": problems.label(spec), "spec": spec, "round": index + 1,
                        "device": device, "solver": "pcg", "precision": precision,
                        "role": "case", "max_iterations": args.max_iterations,
                        "time_limit_s": args.time_limit, "c_star": args.c_star,
                        "threshold": args.threshold}
                row = run_case(case)
                hit = (None if "error" in row
                       else metrics.time_to(row["trace"], args.threshold * args.c_star))
                row["to_threshold"] = hit
                rows.append(row)
                print(json.dumps({k: row.get(k) for k in (
                    "round", "device", "precision", "status", "iterations", "wall_time_s",
                    "to_threshold", "error")}), flush=True)
    return rows


def _hit(rows: list[dict[str, Any]], device: str, index: int, precision: str
         ) -> tuple[float, int] | None:
    row = next((r for r in rows if r["device"] == device and r["round"] == index
                and r["precision"] == precision), None)
    hit = row and row.get("to_threshold")
    return tuple(hit) if hit else None


def threshold(rows: list[dict[str, Any]]) -> float:
    """The rows' threshold factor (rows written before `--threshold` existed: THRESHOLD)."""
    return rows[0].get("threshold", THRESHOLD) if rows else THRESHOLD


def block_name(factor: float) -> str:
    """`mixed-target`, or `mixed-target-FACTOR` for another threshold than THRESHOLD."""
    return BLOCK if factor == THRESHOLD else f"{BLOCK}-{factor:g}"


def device_table(rows: list[dict[str, Any]], device: str) -> str:
    """Per round: both times to threshold·C* and their ratio; then the summary line."""
    name = next((r.get("device_name") for r in rows if r["device"] == device
                 and r.get("device_name")), device)
    label = "numpy" if device == "cpu" else f"{device} ({name})"
    lines = [f"{label}:", "",
             f"| round | float64 to {threshold(rows)}·C* | mixed to {threshold(rows)}·C* "
             "| mixed / float64 |",
             "| ---: | ---: | ---: | ---: |"]
    ratios, fastest = [], {p: [] for p in PAIR}
    for index in sorted({r["round"] for r in rows if r["device"] == device}):
        f, m = (_hit(rows, device, index, p) for p in PAIR)
        ratio = metrics.ratio(m and m[0], f and f[0])
        if ratio is not None:
            ratios.append(ratio)
        for precision, hit in zip(PAIR, (f, m), strict=True):
            if hit:
                fastest[precision].append(hit[0])
        cells = [f"{h[0]:.3g} s (it {h[1]})" if h else "not reached" for h in (f, m)]
        lines.append(f"| {index} | {cells[0]} | {cells[1]} | "
                     f"{'-' if ratio is None else format(ratio, '.2f')} |")
    if ratios:
        met = sum(r <= TARGET for r in ratios)
        lines += ["", f"Median {statistics.median(ratios):.2f} (range {min(ratios):.2f}–"
                  f"{max(ratios):.2f}); {met} of {len(ratios)} rounds at or under {TARGET}."]
    if all(fastest.values()):
        # Interference on a shared machine only adds time: the fastest run of each
        # precision is the least disturbed one.
        low = {p: min(times) for p, times in fastest.items()}
        lines.append(f"Fastest runs: float64 {low['float64']:.3g} s, mixed {low['mixed']:.3g} s"
                     f", ratio {low['mixed'] / low['float64']:.2f}.")
    return "\n".join(lines)


def render(rows: list[dict[str, Any]]) -> str:
    devices = list(dict.fromkeys(r["device"] for r in rows))
    return "\n\n".join(device_table(rows, d) for d in devices)


def block(rows: list[dict[str, Any]], command: str) -> str:
    """The `mixed-target` block: command, machine, problem, tables."""
    first = rows[0]
    sizes = next((r["sizes"] for r in rows if "sizes" in r), None)
    size_text = "" if sizes is None else (
        f" ({sizes[0]} cameras, {sizes[1]} points, {sizes[2]} observations)")
    return (f"### `mixed` vs float64 pcg, {first['problem']}{size_text}, time to "
            f"{threshold(rows)}·C* (C* = {first['c_star']:.7e}), "
            f"{time.strftime('%Y-%m-%d %H:%M %Z')}"
            f"\n\n`{command}`\n\n{markdown.machine_info()}\n\n{render(rows)}\n")


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    args = parse_args(argv)
    command = "python -m bench.mixed_target " + shlex.join(argv)
    rows = (json.loads(args.print_file.read_text()) if args.print_file
            else run_rounds(args))
    markdown.publish(render(rows), rows, args.json, args.write, block_name(threshold(rows)),
                     lambda: block(rows, command))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
