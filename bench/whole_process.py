"""What a user feels: the whole process of `python -m solver solve FILE.txt --max-iterations N`
against `bundle_adjuster --num_iterations=N` on the same plain-text BAL file.

Faisceau runs as installed (`python -m solver kernels` built the ahead-of-time kernel
module: the process imports it, no numba), warm under numba's JIT (`FAISCEAU_KERNELS=jit`,
its cache filled by one untimed run beforehand, in a folder of its own given as
NUMBA_CACHE_DIR), with the numpy kernels, and cold (the JIT on a fresh empty
NUMBA_CACHE_DIR every round: every kernel compiles inside that process, as where no
ahead-of-time build exists). Rounds are interleaved (every command once per round); the tables
show medians (`median_low`: one real run) of wall time, peak RSS and CPU time of the child,
from `os.wait4`. "solve s" is what each reports as its solve time (ours: the summary's wall
time; Ceres: `Total` of its summary); the rest of the process is start-up, reading the
file and printing.
"""

from __future__ import annotations

import os
import re
import shutil
import statistics
import sys
import tempfile
from pathlib import Path
from typing import Any

from bench import bundle_adjuster
from bench.process_stats import run_measured

ROOT = Path(__file__).resolve().parent.parent
_OURS_SUMMARY = re.compile(r"iterations (?P<it>\d+) \(\d+ successful\), wall time "
                           r"(?P<wall>[0-9.eE+-]+) s")
_OURS_FINAL = re.compile(r"final cost (?P<cost>[0-9.eE+-]+)")


def ours_command(plain: Path, iterations: int, cpu_kernels: str | None) -> list[str]:
    """`python -m solver solve FILE --max-iterations N [--cpu-kernels K]`."""
    cmd = [sys.executable, "-m", "solver", "solve", str(plain), "--max-iterations",
           str(iterations)]
    return cmd + (["--cpu-kernels", cpu_kernels] if cpu_kernels else [])


def parse_ours(stdout: str) -> dict[str, Any]:
    """Iterations, reported solve time and final cost from the CLI's summary lines."""
    summary, final = _OURS_SUMMARY.search(stdout), _OURS_FINAL.search(stdout)
    if not summary or not final:
        raise ValueError("no summary in the CLI's output")
    return {"iterations": int(summary["it"]), "wall_time_s": float(summary["wall"]),
            "final_cost": float(final["cost"])}


def has_cpu_kernels_flag() -> bool:
    """Whether this checkout's CLI takes --cpu-kernels."""
    from solver import SolverOptions

    return "cpu_kernels" in SolverOptions.model_fields


def _measure(name: str, cmd: list[str], env: dict[str, str], kind: str,
             timeout_s: float) -> dict[str, Any]:
    proc = run_measured(cmd, env=env, cwd=ROOT, timeout_s=timeout_s)
    record: dict[str, Any] = {"name": name, "kind": kind, "command": cmd,
                              "process_wall_s": proc.wall_s, "peak_rss_mb": proc.peak_rss_mb,
                              "cpu_s": proc.user_s + proc.sys_s}
    if proc.returncode != 0:
        tail = (proc.stderr or proc.stdout).strip().splitlines()[-1:] or ["no output"]
        return record | {"error": f"exit {proc.returncode}: {tail[0][:160]}"}
    try:
        parsed = (bundle_adjuster.record_from_output(proc.stdout) if kind == "ceres"
                  else parse_ours(proc.stdout))
    except ValueError as err:
        return record | {"error": str(err)}
    return record | {k: parsed[k] for k in ("iterations", "wall_time_s", "final_cost")}


def run_section(plain: Path, builds: list[bundle_adjuster.Build], rounds: int,
                iterations: int = 20, threads: int = 2,
                timeout_s: float = 600.0) -> list[dict[str, Any]]:
    """Every command once per round, `rounds` times; the raw records (with `round`)."""
    kernels = ("compiled", "numpy") if has_cpu_kernels_flag() else (None,)
    base_env = {k: v for k, v in os.environ.items()
                if k not in ("NUMBA_CACHE_DIR", "FAISCEAU_KERNELS")}
    records: list[dict[str, Any]] = []
    with tempfile.TemporaryDirectory(prefix="faisceau-jit-") as tmp:
        jit_env = base_env | {"NUMBA_CACHE_DIR": str(Path(tmp) / "warm"),
                              "FAISCEAU_KERNELS": "jit"}
        run_measured(ours_command(plain, iterations, kernels[0]), env=jit_env, cwd=ROOT,
                     timeout_s=timeout_s)   # fill the warm JIT cache, untimed
        commands = [
            (f"faisceau ({'ahead-of-time' if kernels[0] else 'default'} kernels)",
             ours_command(plain, iterations, kernels[0]), "warm", base_env),
            ("faisceau (JIT kernels, warm numba cache)",
             ours_command(plain, iterations, kernels[0]), "jit", jit_env)]
        if kernels[0]:
            commands.append(("faisceau (numpy kernels)",
                             ours_command(plain, iterations, "numpy"), "numpy", base_env))
        commands += [(f"bundle_adjuster {b.name}",
                      bundle_adjuster.command(b, plain, iterations, threads), "ceres", base_env)
                     for b in builds]
        cold_kernels = "compiled" if kernels[0] else None
        for r in range(rounds):
            for name, cmd, kind, env in commands:
                records.append(_measure(name, cmd, env, kind, timeout_s) | {"round": r})
            cold_dir = Path(tmp) / f"cold-{r}"
            cold_env = base_env | {"NUMBA_CACHE_DIR": str(cold_dir), "FAISCEAU_KERNELS": "jit"}
            records.append(_measure("faisceau cold (compiled kernels, empty JIT cache)",
                                    ours_command(plain, iterations, cold_kernels), cold_env,
                                    "cold", timeout_s) | {"round": r})
            shutil.rmtree(cold_dir, ignore_errors=True)
    return records


def _med(values: list[float]) -> float | None:
    return statistics.median_low(values) if values else None


def summarize(records: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """One row per command (in first-seen order): medians and ratios to the fastest build."""
    names = list(dict.fromkeys(r["name"] for r in records))
    rows = []
    for name in names:
        runs = [r for r in records if r["name"] == name]
        ok = [r for r in runs if "error" not in r]
        row: dict[str, Any] = {"name": name, "kind": runs[0]["kind"],
                               "command": runs[0]["command"], "runs": len(runs),
                               "errors": [r["error"] for r in runs if "error" in r]}
        for key in ("process_wall_s", "peak_rss_mb", "cpu_s", "wall_time_s", "iterations",
                    "final_cost"):
            row[key] = _med([r[key] for r in ok if r.get(key) is not None])
        rows.append(row)
    ceres = [r for r in rows if r["kind"] == "ceres" and r["process_wall_s"] is not None]
    fastest = min(ceres, key=lambda r: r["process_wall_s"]) if ceres else None
    for row in rows:
        for key in ("process_wall_s", "peak_rss_mb"):
            mine, ref = row[key], fastest and fastest[key]
            row[f"{key}_ratio"] = mine / ref if mine is not None and ref else None
        row["fastest"] = fastest is row
    return rows


def _fmt(value: float | None, fmt: str = ".3g") -> str:
    return "—" if value is None else format(value, fmt)


def table(rows: list[dict[str, Any]]) -> str:
    """The markdown table of `summarize`'s rows."""
    lines = ["| command | iterations | final cost | process s | × fastest bundle_adjuster "
             "| solve s (reported) | rest of the process s | peak RSS MiB | × that build "
             "| CPU s | errors |",
             "| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | --- |"]
    for r in rows:
        rest = (r["process_wall_s"] - r["wall_time_s"]
                if r["process_wall_s"] is not None and r["wall_time_s"] is not None else None)
        name = f"**{r['name']}**" if r["fastest"] else r["name"]
        lines.append(
            f"| {name} | {_fmt(r['iterations'], '.0f')} | {_fmt(r['final_cost'], '.7e')} "
            f"| {_fmt(r['process_wall_s'])} | {_fmt(r['process_wall_s_ratio'], '.2f')} "
            f"| {_fmt(r['wall_time_s'])} | {_fmt(rest)} | {_fmt(r['peak_rss_mb'], '.0f')} "
            f"| {_fmt(r['peak_rss_mb_ratio'], '.2f')} | {_fmt(r['cpu_s'])} "
            f"| {'; '.join(r['errors']) or ''} |")
    return "\n".join(lines)
