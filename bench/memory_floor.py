"""Where a CLI solve's peak memory goes on small problems: the interpreter and its imports
(Python; numpy; one pydantic model, as `SolverOptions` is one; everything the solver CLI
imports) against the whole `python -m solver solve` and Ceres' `bundle_adjuster` on the
same plain-text BAL files, 20 iterations each.

Every command runs in its own process from `bench.process_stats`' launcher (peak RSS from
`wait4`, the command's own), `--rounds` times interleaved; the table shows medians. A
problem's data is a few MiB, so on Ladybug and Trafalgar the imports are most of our peak:
what is left is the solve's own.

    python -m bench.memory_floor --files /work/shared/bal/ladybug-problem-49-7776-pre.txt.bz2 \
        /work/shared/bal/trafalgar-problem-21-11315-pre.txt.bz2 --doc docs/benchmarks.md
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
from pathlib import Path
from typing import Any

from bench import bundle_adjuster
from bench.markdown import machine_info, write_block
from bench.process_stats import run_measured

ROOT = Path(__file__).resolve().parent.parent
BLOCK = "memory-floor"
ITERATIONS = 20
ONE_MODEL = ("import numpy\nfrom pydantic import BaseModel\n"
             "class M(BaseModel):\n    x: int = 0\nM(x=1)")
# The stages of the floor: (label, python -c code), each importing what the one before did.
IMPORTS = [
    ("Python (`python -c pass`)", "pass"),
    ("+ numpy", "import numpy"),
    ("+ one pydantic model", ONE_MODEL),
    ("+ everything the solver CLI imports", "import numpy, solver.cli, solver.bundle"),
]
# As the solver CLI runs (it skips pydantic's plugin scan).
ENV = {"PYDANTIC_DISABLE_PLUGINS": "1"}


def _peak(cmd: list[str]) -> float:
    proc = run_measured(cmd, env={**os.environ, **ENV}, cwd=ROOT, timeout_s=600)
    if proc.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd[:4])}…: exit {proc.returncode}: "
                           f"{proc.stderr.strip()[-200:]}")
    return proc.peak_rss_mb


def measure(files: list[Path], builds: list[bundle_adjuster.Build], rounds: int,
            work: Path) -> dict[str, Any]:
    """Median peak RSS (MiB) of each import stage, and per file of our solve and of each
    bundle_adjuster build."""
    plains = [bundle_adjuster.plain_text(f, work) for f in files]
    commands: dict[str, list[str]] = {label: [sys.executable, "-c", code]
                                      for label, code in IMPORTS}
    for plain in plains:
        commands[f"solve:{plain.name}"] = [sys.executable, "-m", "solver", "solve", str(plain),
                                           "--max-iterations", str(ITERATIONS)]
        for build in builds:
            commands[f"ba:{build.name}:{plain.name}"] = bundle_adjuster.command(
                build, plain, ITERATIONS)
    samples: dict[str, list[float]] = {key: [] for key in commands}
    for _ in range(rounds):
        for key, cmd in commands.items():
            samples[key].append(_peak(cmd))
    medians = {key: statistics.median(v) for key, v in samples.items()}
    return {"medians": medians, "files": [p.name for p in plains],
            "builds": [b.name for b in builds], "rounds": rounds}


def table(result: dict[str, Any]) -> str:
    """The floor (import stages) and, per file, ours against the smallest bundle_adjuster."""
    med = result["medians"]
    lines = ["| what runs | peak RSS MiB |", "| --- | ---: |"]
    lines += [f"| {label} | {med[label]:.1f} |" for label, _ in IMPORTS]
    out = ["\n".join(lines), ""]
    rows = ["| problem | bundle_adjuster MiB (build) | faisceau solve MiB | × Ceres "
            "| floor (one pydantic model) × Ceres | solve above the CLI's imports MiB |",
            "| --- | ---: | ---: | ---: | ---: | ---: |"]
    floor, imports = med[IMPORTS[2][0]], med[IMPORTS[3][0]]
    for name in result["files"]:
        ours = med[f"solve:{name}"]
        ba = min((med[f"ba:{b}:{name}"], b) for b in result["builds"])
        rows.append(f"| {name} | {ba[0]:.1f} ({ba[1]}) | {ours:.1f} | {ours / ba[0]:.2f} "
                    f"| {floor / ba[0]:.2f} | {ours - imports:.1f} |")
    out.append("\n".join(rows))
    return "\n".join(out)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--files", nargs="+", type=Path, required=True)
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--doc", type=Path, help="write the block into this markdown file")
    args = parser.parse_args(argv)
    builds = bundle_adjuster.find_builds()
    if not builds:
        print("no bundle_adjuster build found (see bench/bundle_adjuster.py)", file=sys.stderr)
        return 2
    with tempfile.TemporaryDirectory() as work:
        result = measure(args.files, builds, args.rounds, Path(work))
    rendered = table(result)
    print(rendered)
    if args.doc:
        command = ("python -m bench.memory_floor --files "
                   + " ".join(str(f) for f in args.files)
                   + (f" --rounds {args.rounds}" if args.rounds != 3 else "")
                   + f" --doc {args.doc}")
        write_block(args.doc, BLOCK, "\n".join([
            f"Command: `{command}`; medians of {args.rounds} interleaved rounds, "
            f"{ITERATIONS} iterations each.", "", machine_info(), "", rendered]))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
