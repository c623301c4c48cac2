"""Ceres' own `bundle_adjuster` example, the benchmark's reference: find its builds, run one
on a BAL file in its own process, and read its progress log and summary.

Builds: `FAISCEAU_BUNDLE_ADJUSTER` (binaries or folders, separated by ':'), else every
executable `bundle_adjuster*` in /var/tmp/ceres/, where /work/shared/ceres-anchor/build.sh
puts them. A build is named by its file name after `bundle_adjuster-` (`2.2-native`).

How it is run: `--input=PLAIN.txt --linear_solver=sparse_schur --num_threads=T
--num_iterations=N --nonmonotonic_steps=false` (it reads plain-text BAL only: `plain_text`
decompresses once). Everything else is Ceres' `Solver::Options` default, which Faisceau's
defaults follow (Levenberg–Marquardt, initial radius 1e4, Jacobi scaling, min relative
decrease 1e-3, LM diagonal clamps 1e-6/1e32, no inner iterations, trivial loss). Where the
example departs from those defaults, and so from us:

- it sets function_tolerance and gradient_tolerance to 1e-16 (2.2 also parameter_tolerance):
  it stops on the iteration cap or the parameter tolerance (1e-8, 2.1 only), where Faisceau
  stops on function_tolerance 1e-6. Times to a cost are unaffected; its final cost and
  iteration count come from running longer.
- it normalizes the problem first (points' median at the origin, their median absolute
  deviation scaled to 100). The cost is unchanged (projection is scale invariant; the
  initial costs agree to the 7 digits printed), the iterates differ slightly.
- `--robustify` is HuberLoss(1.0) (Faisceau: `--loss huber:1`); `--eta` (0.01) and
  `--preconditioner` (jacobi) only matter for iterative_schur.

Its progress lines print the cost with 7 significant digits and times with 3; the last
column counts from the start of `Solve()`, preprocessing included (as Faisceau's
`wall_time_s`). Reading the file is outside that clock but inside the whole-process time.
"""

from __future__ import annotations

import bz2
import gzip
import os
import re
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from bench.ceres_ref import accepted_trace, parse_progress
from bench.process_stats import ProcessRun, run_measured

ENV_VAR = "FAISCEAU_BUNDLE_ADJUSTER"
DEFAULT_DIR = Path("/var/tmp/ceres")
PREFIX = "bundle_adjuster"

_VERSION = re.compile(r"^Solver Summary \(v (?P<version>.*)\)\s*$", re.M)
_TERMINATION = re.compile(r"^Termination:\s+(?P<type>\w+)\s*\((?P<message>.*)\)\s*$", re.M)
_FIELD = re.compile(r"^\s*(?P<key>[A-Za-z][A-Za-z &/-]*?)\s{2,}(?P<value>\S.*?)\s*$")
_TIMED = re.compile(r"^(?P<seconds>[-+0-9.e]+)(?:\s+\((?P<count>\d+)\))?$")


@dataclass(frozen=True)
class Build:
    """One `bundle_adjuster` binary and its short name."""

    name: str
    path: Path


def build_name(path: Path) -> str:
    """`bundle_adjuster-2.2-native` -> `2.2-native` (a bare `bundle_adjuster`: its folder)."""
    stem = path.name
    if stem.startswith(PREFIX + "-"):
        return stem[len(PREFIX) + 1:]
    return stem if stem != PREFIX else path.parent.name


def _executables(folder: Path) -> list[Path]:
    return sorted(p for p in folder.glob(PREFIX + "*")
                  if p.is_file() and os.access(p, os.X_OK))


def find_builds(spec: str | None = None) -> list[Build]:
    """Every build present: `spec` (or the environment variable) lists binaries or folders
    separated by ':'; without either, the executables `bundle_adjuster*` in /var/tmp/ceres."""
    spec = os.environ.get(ENV_VAR) if spec is None else spec
    entries = [Path(s) for s in spec.split(":") if s] if spec else [DEFAULT_DIR]
    found: list[Path] = []
    for entry in entries:
        if entry.is_dir():
            found += _executables(entry)
        elif entry.is_file() and os.access(entry, os.X_OK):
            found.append(entry)
    builds, names = [], set()
    for path in found:
        name = build_name(path)
        while name in names:
            name += "'"
        names.add(name)
        builds.append(Build(name, path.resolve()))
    return builds


def plain_text(path: str | Path, folder: str | Path) -> Path:
    """A plain-text copy of a BAL file in `folder` (the file itself when already plain)."""
    path = Path(path)
    opener = {".bz2": bz2.open, ".gz": gzip.open}.get(path.suffix)
    if opener is None:
        return path
    out = Path(folder) / path.with_suffix("").name
    if not out.exists():
        with opener(path, "rb") as src, open(out, "wb") as dst:
            shutil.copyfileobj(src, dst, 1 << 20)
    return out


def command(build: Build, plain: Path, num_iterations: int = 100, num_threads: int = 2,
            time_limit_s: float | None = None, extra: tuple[str, ...] = ()) -> list[str]:
    """The command line of one run, options as in this module's docstring."""
    cmd = [str(build.path), f"--input={plain}", "--linear_solver=sparse_schur",
           f"--num_threads={num_threads}", f"--num_iterations={num_iterations}",
           "--nonmonotonic_steps=false"]
    if time_limit_s is not None:
        cmd.append(f"--max_solver_time={time_limit_s}")
    return cmd + list(extra)


def _seconds(value: str) -> float | None:
    match = _TIMED.match(value)
    return float(match["seconds"]) if match else None


def parse_summary(text: str) -> dict[str, Any]:
    """The fields of `Solver::Summary::FullReport()` that the benchmark uses."""
    out: dict[str, Any] = {"times": {}}
    version = _VERSION.search(text)
    out["version"] = version["version"] if version else None
    termination = _TERMINATION.search(text)
    if termination:
        out["termination"] = termination["type"]
        out["message"] = termination["message"]
    section = None
    for line in text.splitlines():
        stripped = line.strip()
        if stripped in ("Cost:", "Time (in seconds):"):
            section = stripped
            continue
        match = _FIELD.match(line)
        if not match:
            continue
        key, value = match["key"], match["value"]
        if section == "Time (in seconds):":
            seconds = _seconds(value)
            if seconds is not None:
                out["times"][key] = seconds
            continue
        words = value.split()
        if section == "Cost:" and key in ("Initial", "Final", "Change"):
            out[key.lower() + "_cost"] = float(words[0])
        elif key == "Minimizer iterations":
            out["minimizer_iterations"] = int(words[0])
        elif key == "Successful steps":
            out["successful_steps"] = int(words[0])
        elif key == "Unsuccessful steps":
            out["unsuccessful_steps"] = int(words[0])
        elif key == "Threads" and len(words) == 2:
            out["threads_given"], out["threads_used"] = int(words[0]), int(words[1])
        elif key == "Linear solver" and len(words) == 2 and section is None:
            out["linear_solver_given"], out["linear_solver_used"] = words
    return out


class FunctionTolerance:
    """Ceres' default stopping test, applied to the progress lines as they come:
    |cost change| <= tolerance · cost before the step. `bundle_adjuster` sets its own
    function tolerance to 1e-16; the harness stops it where Ceres' default (1e-6, Faisceau's
    too) would, instead of letting it run to the iteration cap."""

    def __init__(self, tolerance: float) -> None:
        self.tolerance = tolerance
        self.cost: float | None = None

    def __call__(self, line: str) -> bool:
        parsed = parse_progress(line)
        if not parsed:
            return False
        it = parsed[0]
        if self.cost is None or it.iteration == 0:
            self.cost = it.cost
            return False
        if it.step_norm == 0.0:  # an invalid step: Ceres does not test tolerances on it
            return False
        if abs(it.cost_change) <= self.tolerance * self.cost:
            return True
        if it.accepted:
            self.cost = it.cost
        return False


def record_from_output(text: str, complete: bool = True) -> dict[str, Any]:
    """A benchmark record (the shape `bench.metrics` reads) from the binary's stdout.
    `complete=False`: a run the harness stopped at its last line, without a summary. Ceres
    stopping on that test would not have taken that line's step, so the line is dropped;
    costs, iterations and times come from the lines before it."""
    iterations = parse_progress(text)
    summary = parse_summary(text)
    if not complete:
        iterations = iterations[:-1]
    if not iterations or (complete and "final_cost" not in summary):
        raise ValueError("no progress lines or no summary in bundle_adjuster's output")
    trace = accepted_trace(iterations)
    times = summary["times"]
    return {
        "status": summary.get("termination", "function_tolerance (stopped by the harness)")
        .lower(),
        "message": summary.get("message"),
        "initial_cost": summary.get("initial_cost", iterations[0].cost),
        "final_cost": summary.get("final_cost", trace[-1][0]),
        "iterations": iterations[-1].iteration,
        "successful_iterations": sum(it.accepted for it in iterations[1:]),
        "wall_time_s": times.get("Total", trace[-1][1]),
        "stages": {
            "preprocessing": times.get("Preprocessor"),
            "residual": times.get("Residual only evaluation"),
            "jacobian": times.get("Jacobian & residual evaluation"),
            "linear": times.get("Linear solver"),
        },
        "threads_used": summary.get("threads_used"),
        "linear_solver_used": summary.get("linear_solver_used"),
        "ceres_version": summary.get("version"),
        "trace": trace,
    }


def run(build: Build, plain: Path, num_iterations: int = 100, num_threads: int = 2,
        time_limit_s: float | None = None, extra: tuple[str, ...] = (),
        function_tolerance: float | None = None) -> dict[str, Any]:
    """Run one build on a plain-text BAL file; its record plus whole-process wall time,
    CPU time and peak RSS. `function_tolerance`: stop it as `FunctionTolerance` says (its
    process time is then not a whole run's and is left out). A failed run: {"error": ...}."""
    cmd = command(build, plain, num_iterations, num_threads, time_limit_s, extra)
    limit = None if time_limit_s is None else 2 * time_limit_s + 60
    stop = FunctionTolerance(function_tolerance) if function_tolerance else None
    proc: ProcessRun = run_measured(cmd, timeout_s=limit, stop_when=stop)
    base = {"solver": f"bundle_adjuster {build.name}", "build": build.name,
            "binary": str(build.path), "command": cmd}
    if proc.returncode != 0 and not proc.stopped:
        tail = (proc.stderr or proc.stdout).strip().splitlines()[-1:] or ["no output"]
        why = "killed after the time limit" if proc.timed_out else f"exit {proc.returncode}"
        return {**base, "error": f"{why}: {tail[0][:160]}"}
    try:
        record = record_from_output(proc.stdout, complete=not proc.stopped)
    except ValueError as err:
        return {**base, "error": str(err)}
    return {**base, **record, "process_wall_s": None if proc.stopped else proc.wall_s,
            "peak_rss_mb": proc.peak_rss_mb, "cpu_s": proc.user_s + proc.sys_s,
            "stopped_by_harness": proc.stopped}


def version(build: Build, plain: Path) -> str | None:
    """The version string a build's summary prints (one iteration on a small problem)."""
    proc = run_measured(command(build, plain, 1, 1), timeout_s=120)
    return parse_summary(proc.stdout).get("version")
