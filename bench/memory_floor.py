"""Where a CLI solve's peak memory goes on small problems: the interpreter and its imports
(Python; numpy; one pydantic model, as `SolverOptions` is one; everything the solver CLI
imports) against the whole `python -m solver solve` and Ceres' `bundle_adjuster` on the
same plain-text BAL files, 20 iterations each.

Every command runs in its own process from `bench.process_stats`' launcher (peak RSS from
`wait4`, the command's own), `--rounds` times interleaved; the table shows medians. A
problem's data is a few MiB, so on Ladybug and Trafalgar the imports are most of our peak:
what is left is the solve's own.

    python -m bench.memory_floor --files /work/shared/bal/ladybug-problem-49-7776-pre.txt.bz2 \
        /work/shared/bal/trafalgar-problem-21-11315-pre.txt.bz2 --synthetic 25,50,100,200 \
        --doc docs/benchmarks.md

Each side's own floor is its run on a 3-camera, 7-point problem (the test fixture
`tests/data/fixture-gtsam-dubrovnik-3-7-pre.txt.bz2`): the last columns compare what each
takes above it, the memory a problem itself costs.

`--synthetic C,...` adds `solver.synthetic` problems of C cameras (200 points per camera,
as `bench.vs_ceres`' series), written as plain BAL text: where, between the real files and
that series, the whole process crosses Ceres' memory.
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
POINTS_PER_CAMERA = 200
# A problem too small to matter: a run on it is each program's own floor.
TINY = ROOT / "tests" / "data" / "fixture-gtsam-dubrovnik-3-7-pre.txt.bz2"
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


def synthetic_file(cameras: int, work: Path) -> Path:
    """A `bench.vs_ceres`-like synthetic problem of `cameras` cameras as plain BAL text."""
    from bench.problems import load_spec, synthetic_spec
    from solver import write_bal

    out = work / f"synthetic-{cameras}-{cameras * POINTS_PER_CAMERA}.txt"
    if not out.exists():
        write_bal(load_spec(synthetic_spec(cameras, cameras * POINTS_PER_CAMERA)), out)
    return out


def measure(files: list[Path], builds: list[bundle_adjuster.Build], rounds: int,
            work: Path) -> dict[str, Any]:
    """Median peak RSS (MiB) of each import stage, and per file of our solve and of each
    bundle_adjuster build."""
    plains = [bundle_adjuster.plain_text(f, work) for f in files]
    tiny = bundle_adjuster.plain_text(TINY, work)
    commands: dict[str, list[str]] = {label: [sys.executable, "-c", code]
                                      for label, code in IMPORTS}
    for plain in [tiny, *plains]:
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
    observations = {p.name: _observations(p) for p in plains}
    return {"medians": medians, "files": [p.name for p in plains], "observations": observations,
            "builds": [b.name for b in builds], "rounds": rounds, "tiny": tiny.name}


def _observations(plain: Path) -> int:
    with open(plain, "rb") as f:
        return int(f.readline().split()[2])


def table(result: dict[str, Any]) -> str:
    """The floor (import stages, each side's run on the tiny problem) and, per file, ours
    against the smallest bundle_adjuster, whole and above each side's floor."""
    med = result["medians"]
    tiny = result["tiny"]
    lines = ["| what runs | peak RSS MiB |", "| --- | ---: |"]
    lines += [f"| {label} | {med[label]:.1f} |" for label, _ in IMPORTS]
    lines.append(f"| a whole solve of {tiny} | {med[f'solve:{tiny}']:.1f} |")
    lines += [f"| bundle_adjuster {b} on {tiny} | {med[f'ba:{b}:{tiny}']:.1f} |"
              for b in result["builds"]]
    out = ["\n".join(lines), ""]
    rows = ["| problem | observations | bundle_adjuster MiB (build) | faisceau solve MiB | × Ceres "
            "| floor (one pydantic model) × Ceres | solve above the CLI's imports MiB "
            "| above each one's tiny run: faisceau / Ceres MiB | × Ceres |",
            "| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |"]
    floor, imports = med[IMPORTS[2][0]], med[IMPORTS[3][0]]
    ours_tiny = med[f"solve:{tiny}"]
    for name in result["files"]:
        ours = med[f"solve:{name}"]
        ba = min((med[f"ba:{b}:{name}"], b) for b in result["builds"])
        ours_above = ours - ours_tiny
        ba_above = ba[0] - med[f"ba:{ba[1]}:{tiny}"]
        rows.append(f"| {name} | {result['observations'][name]} | {ba[0]:.1f} ({ba[1]}) "
                    f"| {ours:.1f} | {ours / ba[0]:.2f} "
                    f"| {floor / ba[0]:.2f} | {ours - imports:.1f} "
                    f"| {ours_above:.1f} / {ba_above:.1f} "
                    f"| {f'{ours_above / ba_above:.2f}' if ba_above > 0 else '–'} |")
    out.append("\n".join(rows))
    return "\n".join(out)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--files", nargs="*", type=Path, default=[])
    parser.add_argument("--synthetic", default="", help="camera counts, comma-separated")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--doc", type=Path, help="write the block into this markdown file")
    args = parser.parse_args(argv)
    builds = bundle_adjuster.find_builds()
    if not builds:
        print("no bundle_adjuster build found (see bench/bundle_adjuster.py)", file=sys.stderr)
        return 2
    with tempfile.TemporaryDirectory() as work:
        files = list(args.files) + [synthetic_file(int(c), Path(work))
                                    for c in args.synthetic.split(",") if c]
        result = measure(files, builds, args.rounds, Path(work))
    rendered = table(result)
    print(rendered)
    if args.doc:
        command = ("python -m bench.memory_floor --files "
                   + " ".join(str(f) for f in args.files)
                   + (f" --synthetic {args.synthetic}" if args.synthetic else "")
                   + (f" --rounds {args.rounds}" if args.rounds != 3 else "")
                   + f" --doc {args.doc}")
        write_block(args.doc, BLOCK, "\n".join([
            f"Command: `{command}`; medians of {args.rounds} interleaved rounds, "
            f"{ITERATIONS} iterations each.", "", machine_info(), "", rendered]))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
