"""Markdown for docs/benchmarks.md: tables of one compare run, machine info, and marked
blocks (`<!-- NAME:start -->` … `<!-- NAME:end -->`) replaced without touching the rest."""

from __future__ import annotations

import json
import os
import platform
from collections.abc import Callable
from importlib import metadata
from pathlib import Path
from typing import Any

from bench.metrics import TOLERANCES


def replace_block(text: str, name: str, content: str) -> str:
    """`text` with the block NAME replaced by `content` (appended when absent)."""
    start, end = f"<!-- {name}:start -->", f"<!-- {name}:end -->"
    block = f"{start}\n{content.rstrip()}\n{end}"
    if start in text and end in text:
        head, rest = text.split(start, 1)
        _, tail = rest.split(end, 1)
        return f"{head}{block}{tail}"
    return f"{text.rstrip()}\n\n{block}\n" if text.strip() else f"{block}\n"



def write_block(path: Path, name: str, content: str) -> None:
    """Replace (or append) the block NAME of the markdown file at `path`."""
    path.write_text(replace_block(path.read_text(), name, content))

def publish(rendered: str, rows: list, json_path: Path | None, markdown_path: Path | None,
            name: str, block: Callable[[], str]) -> None:
    """A benchmark's ending: print its tables, write its rows as JSON to `json_path` and
    its block NAME (`block()`) into the markdown file at `markdown_path`, when given."""
    print(rendered)
    if json_path:
        json_path.write_text(json.dumps(rows, indent=1))
    if markdown_path:
        write_block(markdown_path, name, block())


def machine_info() -> str:
    """nproc, CPU model and library versions, as a markdown bullet list."""
    cpu = platform.processor() or "?"
    try:
        with open("/proc/cpuinfo") as f:
            cpu = next(line.split(":", 1)[1].strip() for line in f if "model name" in line)
    except (OSError, StopIteration):
        pass
    versions = []
    for dist in ("numpy", "scipy", "scikit-sparse", "pycolmap"):
        try:
            versions.append(f"{dist} {metadata.version(dist)}")
        except metadata.PackageNotFoundError:
            versions.append(f"{dist} (not installed)")
    try:
        import pycolmap

        versions.append(f"Ceres {pycolmap.__ceres_version__} (inside pycolmap)")
    except (ImportError, AttributeError):
        pass
    return "\n".join([
        f"- CPU: {cpu}; nproc: {os.cpu_count()}",
        f"- Python {platform.python_version()} on {platform.platform()}",
        f"- {', '.join(versions)}",
    ])


def _num(value: float | None, fmt: str = ".3g") -> str:
    return "—" if value is None else format(value, fmt)


def _time(hit: tuple[float, int] | None, unit: str = "it") -> str:
    return "not reached" if hit is None else f"{hit[0]:.3g} s ({unit} {hit[1]})"


def _stages(record: dict[str, Any]) -> str:
    stages = record.get("stages", {})
    keys = ("preprocessing", "residual", "jacobian", "linear")
    return " / ".join(_num(stages.get(k), ".2f") for k in keys)


def problem_table(title: str, sizes: str, summary: dict[str, Any]) -> str:
    """One problem's table: cost, iterations, times to tolerance, ratios, memory, stages."""
    lo, hi = TOLERANCES
    lines = [
        f"#### {title}", "", f"{sizes}; C* = {summary['c_star']:.7e}", "",
        f"| solver | final cost | final/C* − 1 | iterations | to {lo}·C* | × Ceres "
        f"| to {hi}·C* | × Ceres | total s | peak RSS MiB (Δ) | × Ceres "
        f"| prep / resid / jac / linear s | status |",
        "| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | --- | --- |",
    ]
    for row in summary["rows"]:
        r = row["record"]
        if "error" in r:
            lines.append(f"| {r['solver']} | — | — | — | — | — | — | — | — | — | — | — "
                         f"| {r['error']} |")
            continue
        rel = r["final_cost"] / summary["c_star"] - 1
        unit = "eval" if r.get("trace_unit") == "evaluation" else "it"
        note = "" if row["comparable"] else " (objective differs, see notes)"
        peak, base = r.get("peak_rss_mb"), r.get("baseline_rss_mb")
        mem = "—" if peak is None else f"{peak:.0f} ({peak - (base or 0):.0f})"
        lines.append(
            f"| {r['solver']} | {r['final_cost']:.7e} | {rel:.1e} | {_num(r.get('iterations'))} "
            f"| {_time(row['times'][lo], unit) if row['comparable'] else 'n/a'} "
            f"| {_num(row['ratios'][lo], '.2f')} "
            f"| {_time(row['times'][hi], unit) if row['comparable'] else 'n/a'} "
            f"| {_num(row['ratios'][hi], '.2f')} | {_num(r.get('wall_time_s'))} | {mem} "
            f"| {_num(row['memory_ratio'], '.2f')} | {_stages(r)} | {r.get('status')}{note} |")
    return "\n".join(lines)


def scaling_table(entries: list[tuple[str, str, dict[str, Any]]]) -> str:
    """One row per problem, one column pair (time to 1.001·C*, peak RSS) per solver."""
    solvers: list[str] = []
    for _, _, summary in entries:
        for row in summary["rows"]:
            if row["record"]["solver"] not in solvers:
                solvers.append(row["record"]["solver"])
    head = "| problem | sizes | " + " | ".join(f"{s}: to {TOLERANCES[0]}·C* / peak MiB"
                                              for s in solvers) + " |"
    lines = [head, "| --- | --- |" + " ---: |" * len(solvers)]
    for title, sizes, summary in entries:
        cells = []
        by_solver = {row["record"]["solver"]: row for row in summary["rows"]}
        for s in solvers:
            row = by_solver.get(s)
            if row is None or "error" in row["record"]:
                cells.append("—" if row is None else row["record"]["error"])
                continue
            hit = row["times"][TOLERANCES[0]] if row["comparable"] else None
            t = "n/a" if not row["comparable"] else ("not reached" if hit is None
                                                     else f"{hit[0]:.3g} s")
            cells.append(f"{t} / {_num(row['record'].get('peak_rss_mb'), '.0f')}")
        lines.append(f"| {title} | {sizes} | " + " | ".join(cells) + " |")
    return "\n".join(lines)
