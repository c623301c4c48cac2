"""Markdown of a `bench.vs_ceres` run: per-problem tables (medians of interleaved rounds,
ratios to the fastest `bundle_adjuster` build, named), the scaling table, where the speed and memory
targets stand, and the whole-process CLI table."""

from __future__ import annotations

from typing import Any

from bench import whole_process
from bench.metrics import TOLERANCES

DEFAULT_ROW = "faisceau:auto:float64"


def label(row: str) -> str:
    """A row's human name."""
    if row.startswith("ba:"):
        return f"bundle_adjuster {row[3:]}"
    if row == "ceres":
        return "Ceres in pycolmap"
    if row == "scipy":
        return "scipy least_squares"
    spec, _, kernels = row.partition("@")
    _, linear, precision, *device = spec.split(":", 3)
    text = f"faisceau {linear} {precision}" + (f" {device[0]}" if device else "")
    if row == DEFAULT_ROW:
        text += " (default options)"
    return text + (f" ({kernels} kernels)" if kernels else "")


def _num(value: float | None, fmt: str = ".3g") -> str:
    return "—" if value is None else format(value, fmt)


def _hit(hit: tuple[float, int] | None, unit: str) -> str:
    return "not reached" if hit is None else f"{hit[0]:.3g} s ({unit} {hit[1]})"


def _stages(row: dict[str, Any]) -> str:
    stages = row.get("stages") or {}
    return " / ".join(_num(stages.get(k), ".2f")
                      for k in ("preprocessing", "residual", "jacobian", "linear"))


def sizes_text(sizes: tuple[int, int, int] | None) -> str:
    """'N cameras, M points, K observations'."""
    if not sizes:
        return "sizes unknown"
    return f"{sizes[0]} cameras, {sizes[1]} points, {sizes[2]} observations"


def problem_table(title: str, sizes: tuple[int, int, int] | None, summary: dict[str, Any],
                  rounds: int) -> str:
    """One problem: C*, the fastest build per tolerance, one row per solver."""
    lo, hi = TOLERANCES
    fastest = summary["fastest"]
    by_row = {r["row"]: r for r in summary["rows"]}
    ref = by_row.get(f"ba:{fastest[lo]}") if fastest[lo] else None
    named = ", ".join(f"to {tol}·C*: **{fastest[tol]}**" if fastest[tol] else
                      f"to {tol}·C*: none reached it" for tol in TOLERANCES)
    lines = [f"#### {title}", "",
             f"{sizes_text(sizes)}; C* = {summary['c_star']:.7e}; medians of {rounds} "
             f"interleaved rounds. Fastest bundle_adjuster build {named}.", "",
             f"| solver | final cost | final/C* − 1 | iterations | to {lo}·C* | × fastest Ceres "
             f"| to {hi}·C* | × fastest Ceres | × pycolmap | solve s | process s "
             f"| peak RSS MiB | × Ceres | prep / resid / jac / linear s | status |",
             "| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: "
             "| ---: | --- | --- |"]
    for r in summary["rows"]:
        name = label(r["row"])
        if r is ref:
            name = f"**{name}**"
        if r.get("final_cost") is None:
            lines.append(f"| {name} |" + " — |" * 13 + f" {'; '.join(r['errors'])} |")
            continue
        unit = "eval" if r.get("trace_unit") == "evaluation" else "it"
        rel = r["final_cost"] / summary["c_star"] - 1
        comparable = r["comparable"]
        times = {t: _hit(r["times"][t], unit) if comparable else "n/a" for t in TOLERANCES}
        note = "" if comparable else " (objective differs: COLMAP zeroes points behind cameras)"
        errors = f"; {len(r['errors'])} of {r['runs']} runs failed" if r["errors"] else ""
        lines.append(
            f"| {name} | {r['final_cost']:.7e} | {rel:.1e} | {_num(r.get('iterations'), '.0f')} "
            f"| {times[lo]} | {_num(r['ratios'][lo], '.2f')} | {times[hi]} "
            f"| {_num(r['ratios'][hi], '.2f')} | {_num(r['ratios_pycolmap'][lo], '.2f')} "
            f"| {_num(r.get('wall_time_s'))} | {_num(r.get('process_wall_s'))} "
            f"| {_num(r.get('peak_rss_mb'), '.0f')} | {_num(r.get('memory_ratio'), '.2f')} "
            f"| {_stages(r)} | {r.get('status')}{note}{errors} |")
    return "\n".join(lines)


def scaling_table(entries: list[tuple[str, Any, dict[str, Any]]]) -> str:
    """One line per synthetic problem; per row: time to 1.001·C* / peak RSS MiB."""
    rows: list[str] = []
    for _, _, summary in entries:
        rows += [r["row"] for r in summary["rows"] if r["row"] not in rows]
    lines = ["| problem | observations | " + " | ".join(
                 f"{label(r)}: to {TOLERANCES[0]}·C* s / MiB" for r in rows) + " |",
             "| --- | ---: |" + " ---: |" * len(rows)]
    for title, sizes, summary in entries:
        by_row = {r["row"]: r for r in summary["rows"]}
        cells = []
        for spec in rows:
            r = by_row.get(spec)
            if r is None:
                cells.append("—")
                continue
            hit = r["times"].get(TOLERANCES[0])
            t = "not reached" if hit is None else f"{hit[0]:.3g}"
            ratio = r["ratios"].get(TOLERANCES[0])
            t += f" ({ratio:.2f}×)" if ratio is not None and not spec.startswith("ba:") else ""
            cells.append(f"{t} / {_num(r.get('peak_rss_mb'), '.0f')}")
        lines.append(f"| {title} | {sizes[2] if sizes else '?'} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _verdict(value: float | None, limit: float, unit: str = "") -> str:
    if value is None:
        return "not measured"
    return (f"{value:.2f}{unit} (target ≤ {limit}{unit}: "
            f"{'met' if value <= limit else 'not met'})")


def targets(problems: list[dict[str, Any]], cli_rows: list[dict[str, Any]]) -> list[str]:
    """Where the speed and memory targets stand in this run, for the default-options row."""
    out = []
    for p in problems:
        row = next((r for r in p["summary"]["rows"] if r["row"] == DEFAULT_ROW), None)
        if row is None:
            continue
        limit = 0.3 if p["kind"] == "synthetic" else 0.5
        lo = TOLERANCES[0]
        line = (f"- {p['title']}: time to {lo}·C* × fastest bundle_adjuster "
                f"({p['summary']['fastest'][lo] or '—'}) = {_verdict(row['ratios'][lo], limit)}"
                f"; peak RSS × that build = {_verdict(row.get('memory_ratio'), 1.0)}")
        if row["ratios_pycolmap"][lo] is not None:
            line += f"; × pycolmap's Ceres = {row['ratios_pycolmap'][lo]:.2f}"
        out.append(line)
    warm = next((r for r in cli_rows if r["kind"] == "warm"), None)
    cold = next((r for r in cli_rows if r["kind"] == "cold"), None)
    if warm:
        out.append(f"- CLI whole process, {warm['name']}: × fastest bundle_adjuster = "
                   f"{_verdict(warm['process_wall_s_ratio'], 1.0)}; peak RSS × that build = "
                   f"{_verdict(warm['peak_rss_mb_ratio'], 1.0)}")
    if cold:
        out.append(f"- CLI cold start (no ahead-of-time build, empty JIT cache), whole process: "
                   f"{_verdict(cold['process_wall_s'], 10, ' s')}")
    return out


def builds_text(builds: list[dict[str, str]]) -> str:
    """Bullets naming every build, its binary and the version its summary prints."""
    return "\n".join(f"- bundle_adjuster **{b['name']}**: `{b['path']}`, Ceres "
                     f"{b.get('version') or '(version not seen)'}" for b in builds)


def cli_block(command: str, when: str, plain_name: str, iterations: int, rounds: int,
              rows: list[dict[str, Any]]) -> str:
    """The whole-process section's markdown."""
    return "\n".join([
        "### Whole process: `python -m solver solve` against `bundle_adjuster` "
        "(`bench/whole_process.py`)", "",
        f"Command: `{command}` (run {when}). {plain_name} as plain text, {iterations} "
        f"iterations (`--max-iterations {iterations}` / `--num_iterations={iterations}`), "
        f"medians of {rounds} interleaved rounds. Ahead-of-time: the kernel module "
        "`python -m solver kernels` built (no numba imported); JIT: numba's cache filled by "
        "an untimed run; cold: no ahead-of-time build and NUMBA_CACHE_DIR an empty folder, "
        "every kernel compiles in that process. "
        "`bundle_adjuster` stops only on its iteration cap or parameter tolerance "
        "(its function and gradient tolerances are 1e-16); Faisceau stops on "
        "function_tolerance 1e-6, so compare the iteration columns.", "",
        whole_process.table(rows)])
