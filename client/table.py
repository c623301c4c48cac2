"""Text rendering for the CLI: the live per-iteration table, the summary, the job list."""

from __future__ import annotations

from typing import Any

from .wire import ITERATION_COLUMNS, JOB_COLUMNS

_COLUMNS = tuple((c.label, c.width) for c in ITERATION_COLUMNS)


def iteration_header() -> str:
    """The header line of the iteration table (Ceres' column order, plus `accepted`)."""
    return "".join(name.rjust(width) for name, width in _COLUMNS)


def iteration_row(event: dict[str, Any]) -> str:
    """One IterationReport record as a table row aligned with `iteration_header()`."""
    cells = (
        str(event["iteration"]),
        f"{float(event['cost']):.6e}",
        f"{float(event['cost_change']):.2e}",
        f"{float(event['gradient_max_norm']):.2e}",
        f"{float(event['step_norm']):.2e}",
        f"{float(event['trust_region_radius']):.2e}",
        "yes" if event.get("step_accepted") else "no",
        str(event.get("linear_solver_iterations", "")),
        f"{float(event.get('iteration_time_s', 0.0)):.2e}",
        f"{float(event.get('wall_time_s', 0.0)):.2e}",
    )
    return "".join(cell.rjust(width) for cell, (_, width) in zip(cells, _COLUMNS, strict=True))


_SUMMARY_FIELDS = (
    ("status", "status", None),
    ("message", "message", None),
    ("initial cost", "initial_cost", ".6e"),
    ("final cost", "final_cost", ".6e"),
    ("iterations", "iterations", None),
    ("successful iterations", "successful_iterations", None),
    ("RMS reprojection error (px)", "rms_reprojection_error_px", ".6g"),
    ("linear solver", "linear_solver", None),
    ("precision", "precision", None),
    ("wall time (s)", "wall_time_s", ".3f"),
)


def summary_lines(summary: dict[str, Any]) -> list[str]:
    """The SolveSummary record as aligned `name: value` lines (missing fields skipped)."""
    width = max(len(label) for label, _, _ in _SUMMARY_FIELDS)
    lines = []
    for label, key, spec in _SUMMARY_FIELDS:
        value = summary.get(key)
        if value is None:
            continue
        text = format(value, spec) if spec else str(value)
        lines.append(f"{label.ljust(width)}  {text}")
    return lines


_JOB_COLUMNS = tuple((c.label, c.width) for c in JOB_COLUMNS)


def job_rows(jobs: list[dict[str, Any]]) -> list[str]:
    """Lines of the `list` command: id, name, status (`/partial` when the result is the
    last iterate of a stopped solve), problem size, final cost, iterations, duration."""
    lines = ["  ".join(name.ljust(width) for name, width in _JOB_COLUMNS).rstrip()]
    for job in jobs:
        cells = (str(job.get("id")), _clip(job.get("name") or "-", 24), _status(job),
                 _size(job.get("problem") or {}), _number(job.get("final_cost"), ".6e"),
                 _text(job.get("iterations")), _duration(job.get("duration_s")))
        lines.append("  ".join(cell.ljust(width) for cell, (_, width)
                               in zip(cells, _JOB_COLUMNS, strict=True)).rstrip())
    return lines


def _status(job: dict[str, Any]) -> str:
    status = str(job.get("status"))
    return f"{status}/partial" if job.get("partial") else status


def _size(problem: dict[str, Any]) -> str:
    return "/".join(str(problem.get(k, "?")) for k in
                    ("num_cameras", "num_points", "num_observations"))


def _clip(text: str, width: int) -> str:
    return text if len(text) <= width else text[:width - 1] + "…"


def _text(value: Any) -> str:
    return "-" if value is None else str(value)


def _number(value: Any, spec: str) -> str:
    return "-" if value is None else format(float(value), spec)


def _duration(seconds: Any) -> str:
    """`12.3 s`, `4 min 05 s`, `2 h 03 min`; `-` before the job started."""
    if seconds is None:
        return "-"
    s = float(seconds)
    if s < 60:
        return f"{s:.1f} s"
    if s < 3600:
        return f"{int(s // 60)} min {int(s % 60):02d} s"
    return f"{int(s // 3600)} h {int(s % 3600 // 60):02d} min"
