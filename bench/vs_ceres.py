"""Faisceau against Ceres' own `bundle_adjuster` (every build found), the Ceres inside
pycolmap and scipy: time to 1.001·C* and 1.0001·C*, medians of interleaved rounds, ratios to
the fastest `bundle_adjuster` build; the whole-process CLI comparison (warm and cold JIT
cache); performance profiles, cost curves and a scaling plot. Writes the blocks `vs-ceres`
and `vs-ceres-cli` of docs/benchmarks.md and the pictures into docs/img/.

The full run, on a quiet machine (about 45 minutes on 2 cores):

    .venv/bin/python -m bench.vs_ceres --json bench/results-vs-ceres.json

Quicker looks: `--rounds 1 --sizes 500 --skip-cli`; `--files X.bz2 Y.bz2` runs other BAL
files (held-out ones) instead of Ladybug and Trafalgar; `--from-json FILE` redraws tables
and pictures from a previous run's records without running anything. `--doc` and
`--img-dir` send the output elsewhere (a scratch copy while developing).

Builds: FAISCEAU_BUNDLE_ADJUSTER or /var/tmp/ceres/ (see bench/bundle_adjuster.py, which
also lists where its options differ from ours). Every problem is written once as plain BAL
text (17 significant digits, exact) and every solver reads that same file: Faisceau, pycolmap
and scipy each in a fresh `python -m bench.run_one` process (its peak RSS is that run's),
`bundle_adjuster` as its own process (peak RSS from `os.wait4`). Rows, per problem and
round, run in a fixed order A B C … A B C …. `bundle_adjuster` is stopped where Ceres'
default function tolerance would stop it (`--ba-function-tolerance`; see
`bundle_adjuster.FunctionTolerance`).
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from bench import bundle_adjuster, markdown, plots, problems, rounds, whole_process
from bench import vs_ceres_report as report
from bench.process_stats import run_measured

ROOT = Path(__file__).resolve().parent.parent
REAL_FILES = ("tests/data/ladybug-problem-49-7776-pre.txt.bz2",
              "tests/data/trafalgar-problem-21-11315-pre.txt.bz2")
PRECISIONS = ("float64", "float32", "mixed", "float32-then-float64")
OURS = (*(f"faisceau:{ls}:{p}" for ls in ("auto", "dense_schur", "cholmod", "pcg")
          for p in PRECISIONS),
        "faisceau:auto:float64@numpy", "faisceau:lsmr:float64")
REAL_ROWS = ("ba", "ceres", "scipy", *OURS)
SCALING_ROWS = ("ba", "ceres", "faisceau:auto:float64", "faisceau:auto:float64@numpy",
                "faisceau:pcg:float64", "faisceau:auto:mixed")
DEFAULT_SIZES = "500,1000,2000,3000"
POINTS_PER_CAMERA = 200
VERSION_PROBLEM = "tests/data/fixture-gtsam-dubrovnik-3-7-pre.txt.bz2"


def expand_rows(spec: str, builds: list[bundle_adjuster.Build]) -> list[str]:
    """Row specs from a comma list; `ba` stands for every build found."""
    rows: list[str] = []
    kernels = whole_process.has_cpu_kernels_flag()
    for item in (s.strip() for s in spec.split(",")):
        if item == "ba":
            rows += [f"ba:{b.name}" for b in builds]
        elif item and (kernels or "@" not in item):
            rows.append(item)
    return list(dict.fromkeys(rows))


def source_path(source: str) -> Path:
    """A file named on the command line, relative to the repository root."""
    return Path(source) if Path(source).is_absolute() else ROOT / source


def materialize(source: str, front_only: bool, folder: Path) -> Path:
    """The problem as a plain-text BAL file in `folder` (written once)."""
    synthetic = source.startswith(problems.SYNTHETIC_PREFIX)
    if not front_only and not synthetic:
        return bundle_adjuster.plain_text(source_path(source), folder)
    from solver import write_bal

    if not synthetic:
        source = str(source_path(source))

    name = problems.label(source, front_only).replace(" ", "-").replace("×", "x")
    out = folder / f"{name.replace('(', '').replace(')', '')}.txt"
    if not out.exists():
        bal = problems.load_arrays(source, front_only)
        write_bal(problems.to_solver_problem(bal), out)
    return out


def problem_list(args: argparse.Namespace, folder: Path) -> list[dict[str, Any]]:
    """Every problem: its title, kind, plain-text file, sizes and BAL initial cost."""
    from bench.bal_arrays import bal_cost, load

    specs: list[tuple[str, bool, str]] = []
    for source in args.files:
        specs.append((source, False, "file"))
        if args.front_only and problems.behind_all_cameras(load(source_path(source))).any():
            specs.append((source, True, "front-only"))
    for cams in (int(s) for s in args.sizes.split(",") if s):
        specs.append((problems.synthetic_spec(cams, cams * args.points_per_camera, args.seed),
                      False, "synthetic"))
    out = []
    for source, front_only, kind in specs:
        plain = materialize(source, front_only, folder)
        bal = load(plain)
        out.append({"title": problems.label(source, front_only), "kind": kind,
                    "source": source, "plain": str(plain), "sizes": list(bal.sizes),
                    "bal_initial_cost": bal_cost(bal)})
        print(f"{out[-1]['title']}: {plain}", file=sys.stderr, flush=True)
    return out


def run_python_row(row: str, plain: str, args: argparse.Namespace) -> dict[str, Any]:
    """Faisceau, pycolmap or scipy on a plain-text file in a fresh `bench.run_one`."""
    spec, _, kernels = row.partition("@")
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "record.json"
        cmd = [sys.executable, "-m", "bench.run_one", spec, plain, "--out", str(out),
               "--max-iterations", str(args.max_iterations), "--time-limit",
               str(args.time_limit), "--threads", str(args.threads)]
        if kernels:
            cmd += ["--cpu-kernels", kernels]
        proc = run_measured(cmd, cwd=ROOT, timeout_s=2 * args.time_limit + 120)
        if proc.returncode != 0 or not out.exists():
            tail = (proc.stderr or proc.stdout).strip().splitlines()[-1:] or ["no output"]
            return {"solver": spec, "error": f"exit {proc.returncode}: {tail[0][:160]}"}
        record = json.loads(out.read_text())
    return record | {"process_wall_s": proc.wall_s}


def run_row(row: str, problem: dict[str, Any], builds: dict[str, bundle_adjuster.Build],
            args: argparse.Namespace) -> dict[str, Any]:
    """One run of one row on one problem."""
    if row.startswith(rounds.BA_PREFIX):
        return bundle_adjuster.run(builds[row[len(rounds.BA_PREFIX):]], Path(problem["plain"]),
                                   args.max_iterations, args.threads, args.time_limit,
                                   function_tolerance=args.ba_function_tolerance or None)
    return run_python_row(row, problem["plain"], args)


def build_kernels() -> str:
    """Build the ahead-of-time kernels before any timed run, as an install does
    (`python -m solver kernels`; where that fails, it fills numba's cache): what it said."""
    # As an install does: pip byte-compiles what it installs (an editable checkout is not).
    run_measured([sys.executable, "-m", "compileall", "-q", "solver"], cwd=ROOT, timeout_s=300)
    proc = run_measured([sys.executable, "-m", "solver", "kernels"], cwd=ROOT, timeout_s=900)
    return (proc.stdout.strip() or proc.stderr.strip()[-200:]).replace("\n", "; ")


def rows_for(problem: dict[str, Any], args: argparse.Namespace,
             builds: list[bundle_adjuster.Build]) -> list[str]:
    chosen = expand_rows(args.scaling_rows if problem["kind"] == "synthetic" else args.rows,
                         builds)
    if problem["sizes"][0] > args.scipy_max_cameras:
        chosen = [r for r in chosen if r != "scipy"]
    return chosen


def run_all(args: argparse.Namespace, builds: list[bundle_adjuster.Build]) -> dict[str, Any]:
    """Every problem × row × round, and the CLI section; the raw results."""
    folder = Path(args.work_dir or tempfile.mkdtemp(prefix="faisceau-vs-ceres-"))
    folder.mkdir(parents=True, exist_ok=True)
    by_name = {b.name: b for b in builds}
    results: dict[str, Any] = {"argv": args.argv, "when": time.strftime("%Y-%m-%d %H:%M %Z"),
                               "machine": markdown.machine_info(), "rounds": args.rounds,
                               "threads": args.threads, "cpus": len(os.sched_getaffinity(0)),
                               "jit_warm_up": build_kernels(), "problems": [], "cli": None}
    for problem in problem_list(args, folder):
        rows = rows_for(problem, args, builds)
        problem["row_order"] = rows
        problem["records"] = []
        for r in range(args.rounds):
            for row in rows:
                record = run_row(row, problem, by_name, args) | {"row": row, "round": r}
                problem["records"].append(record)
                status = record.get("error") or f"final {record['final_cost']:.7e}"
                print(f"{problem['title']} round {r}: {row}: {status}", file=sys.stderr,
                      flush=True)
        results["problems"].append(problem)
    if not args.skip_cli:
        source = source_path(args.cli_file)
        plain = bundle_adjuster.plain_text(source, folder)
        results["cli"] = {"plain": str(plain), "title": problems.label(str(source)),
                          "iterations": args.cli_iterations,
                          "records": whole_process.run_section(
                              plain, builds, args.rounds, args.cli_iterations, args.threads)}
    fixture = bundle_adjuster.plain_text(ROOT / VERSION_PROBLEM, folder)
    results["builds"] = [{"name": b.name, "path": str(b.path),
                          "version": bundle_adjuster.version(b, fixture)} for b in builds]
    return results


def _kernels_used(results: dict[str, Any]) -> str:
    """Which CPU kernels the default-options row ran, and the @-suffixed rows' own."""
    used = sorted({str(rec.get("cpu_kernels_used")) for p in results["problems"]
                   for rec in p["records"] if rec.get("row") == report.DEFAULT_ROW})
    return (f"auto → {', '.join(used) or '?'} in the default-options rows, as named in "
            "the others")


def render(results: dict[str, Any], doc: Path, img_dir: Path) -> tuple[str, str | None]:
    """The two markdown blocks (the CLI one None when it did not run); draws the pictures."""
    command = "python -m bench.vs_ceres " + " ".join(shlex.quote(a) for a in results["argv"])
    command = command.strip()
    n = results["rounds"]
    for p in results["problems"]:
        p["summary"] = rounds.summarize_problem(p["records"], p["row_order"])
    entries = [(p["title"], tuple(p["sizes"]), p["summary"]) for p in results["problems"]]
    labels = {row: report.label(row) for p in results["problems"] for row in p["row_order"]}
    files = [p for p in results["problems"] if p["kind"] != "synthetic"]
    replaced = {p["source"] for p in files if p["kind"] == "front-only"}
    profile_files = [(p["title"], tuple(p["sizes"]), p["summary"]) for p in files
                     if p["kind"] == "front-only" or p["source"] not in replaced]
    synthetic = [(p["title"], tuple(p["sizes"]), p["summary"]) for p in results["problems"]
                 if p["kind"] == "synthetic"]
    files_title = ("BAL files (front-only where points lie behind cameras)" if replaced
                   else "BAL files")
    pictures = plots.performance_profiles(
        [(files_title, profile_files),
         ("synthetic series", synthetic)], labels, img_dir)
    pictures += plots.cost_curves(entries, labels, img_dir)
    if synthetic:
        pictures += plots.scaling(synthetic, labels, img_dir)
    rel = [os.path.relpath(p, doc.parent) for p in pictures if p.suffix == ".svg"]
    cli_rows = whole_process.summarize(results["cli"]["records"]) if results["cli"] else []
    parts = [f"Command: `{command}` (run {results['when']})", "", results["machine"],
             report.builds_text(results["builds"]),
             f"- kernels built before the timed runs (`python -m solver kernels`): "
             f"{results['jit_warm_up']}; Faisceau's rows ran with cpu_kernels "
             f"{_kernels_used(results)}",
             f"- threads: Ceres {results.get('threads', '?')} (`--num_threads`), Faisceau "
             f"every CPU the process may use (num_threads 0: {results.get('cpus', '?')})", "",
             f"Where the speed and memory targets stand (row `{report.DEFAULT_ROW}`, default "
             "options; medians of interleaved rounds):", "",
             *report.targets(results["problems"], cli_rows), "",
             *(f"![{Path(r).stem}]({r})" for r in rel), ""]
    if synthetic:
        parts += ["#### Synthetic series (`solver.synthetic`)", "",
                  report.scaling_table(synthetic), ""]
    for title, sizes, summary in entries:
        parts += [report.problem_table(title, sizes, summary, n), ""]
    notes = [f"- {p['title']}: bundle_adjuster {rec['build']}'s initial cost "
             f"{rec['initial_cost']:.7e} is not the BAL cost {p['bal_initial_cost']:.7e}"
             for p in results["problems"] for rec in p["records"]
             if rec.get("build") and rec.get("round") == 0 and "initial_cost" in rec
             and abs(rec["initial_cost"] / p["bal_initial_cost"] - 1) > 1e-6]
    if notes:
        parts += ["Notes:", "", *notes, ""]
    cli = None
    if results["cli"]:
        c = results["cli"]
        cli = report.cli_block(command, results["when"], Path(c["plain"]).name,
                               c["iterations"], n, cli_rows)
    return "\n".join(parts), cli


def parse_args(argv: list[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--files", nargs="*", default=list(REAL_FILES))
    parser.add_argument("--sizes", default=DEFAULT_SIZES,
                        help="synthetic camera counts, comma-separated ('' for none)")
    parser.add_argument("--points-per-camera", type=int, default=POINTS_PER_CAMERA)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--rows", default=",".join(REAL_ROWS),
                        help="rows on the files: ba (every build), ba:NAME, ceres, scipy, "
                             "faisceau:LINEAR:PRECISION[:DEVICE][@KERNELS]")
    parser.add_argument("--scaling-rows", default=",".join(SCALING_ROWS))
    parser.add_argument("--scipy-max-cameras", type=int, default=200)
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--max-iterations", type=int, default=100)
    parser.add_argument("--time-limit", type=float, default=300.0, help="seconds per run")
    parser.add_argument("--threads", type=int, default=2, help="Ceres threads")
    parser.add_argument("--ba-function-tolerance", type=float, default=1e-6,
                        help="stop bundle_adjuster where Ceres' default function tolerance "
                             "would (0: let it run to its iteration cap)")
    parser.add_argument("--no-front-only", dest="front_only", action="store_false")
    parser.add_argument("--cli-file", default=REAL_FILES[0])
    parser.add_argument("--cli-iterations", type=int, default=20)
    parser.add_argument("--skip-cli", action="store_true")
    parser.add_argument("--bundle-adjuster", help="builds (binaries or folders, ':'-separated)")
    parser.add_argument("--work-dir", help="where the plain-text problems go (kept)")
    parser.add_argument("--doc", type=Path, default=ROOT / "docs" / "benchmarks.md")
    parser.add_argument("--img-dir", type=Path, default=ROOT / "docs" / "img")
    parser.add_argument("--json", type=Path, help="write every raw record here")
    parser.add_argument("--from-json", type=Path, help="redraw from a previous run's records")
    args = parser.parse_args(argv)
    args.argv = argv
    return args


def main(argv: list[str] | None = None) -> int:
    args = parse_args(sys.argv[1:] if argv is None else argv)
    if args.from_json:
        results = json.loads(args.from_json.read_text())
    else:
        builds = bundle_adjuster.find_builds(args.bundle_adjuster)
        if not builds:
            print("error: no bundle_adjuster build found (set FAISCEAU_BUNDLE_ADJUSTER or "
                  "build one with /work/shared/ceres-anchor/build.sh into /var/tmp/ceres)",
                  file=sys.stderr)
            return 2
        results = run_all(args, builds)
        if args.json:
            args.json.write_text(json.dumps(results, indent=1))
    block, cli = render(results, args.doc, args.img_dir)
    text = args.doc.read_text() if args.doc.exists() else "# Benchmarks\n"
    text = markdown.replace_block(text, "vs-ceres", block)
    if cli:
        text = markdown.replace_block(text, "vs-ceres-cli", cli)
    args.doc.parent.mkdir(parents=True, exist_ok=True)
    args.doc.write_text(text)
    print(block + ("\n\n" + cli if cli else ""))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
