"""Medians over interleaved rounds of benchmark records, and ratios to the fastest build of
Ceres' `bundle_adjuster`.

A record is what `bench.run_one` or `bench.bundle_adjuster.run` writes, plus `row` (the
row's spec, e.g. `ba:2.2-native`, `ceres`, `faisceau:auto:float64`) and `round`. Medians
are `median_low` over the rounds, so each median is one real run (its iteration number at
the hit is that run's); a run that never reached a tolerance counts as infinitely slow.
"""

from __future__ import annotations

import math
import statistics
from collections import Counter
from typing import Any

from bench import metrics

BA_PREFIX = "ba:"


def _median(values: list[float | None]) -> float | None:
    known = [v for v in values if v is not None]
    return statistics.median_low(known) if known else None


def _median_hit(hits: list[tuple[float, int] | None]) -> tuple[float, int] | None:
    """The median-low hit, a miss counting as +inf; None when that median is a miss."""
    if not hits:
        return None
    keyed = sorted(hits, key=lambda h: math.inf if h is None else h[0])
    return keyed[(len(keyed) - 1) // 2]


def row_summary(runs: list[dict[str, Any]], c_star: float) -> dict[str, Any]:
    """Medians of one row's runs on one problem."""
    ok = [r for r in runs if "error" not in r]
    out: dict[str, Any] = {"row": runs[0]["row"], "solver": runs[0].get("solver"),
                           "runs": len(runs), "errors": [r["error"] for r in runs
                                                        if "error" in r]}
    if not ok:
        return out | {"comparable": False, "times": {t: None for t in metrics.TOLERANCES}}
    comparable = all(metrics.objective_matches(r) for r in ok)
    out["comparable"] = comparable
    out["times"] = {tol: _median_hit([metrics.time_to(r["trace"], tol * c_star) for r in ok])
                    if comparable else None for tol in metrics.TOLERANCES}
    first = ok[0]
    for key in ("final_cost", "wall_time_s", "process_wall_s", "peak_rss_mb",
                "baseline_rss_mb", "iterations"):
        out[key] = _median([r.get(key) for r in ok])
    out["stages"] = {k: _median([r.get("stages", {}).get(k) for r in ok])
                     for k in ("preprocessing", "residual", "jacobian", "linear")}
    out["status"] = Counter(str(r.get("status")) for r in ok).most_common(1)[0][0]
    out["trace"] = _median_run(ok, c_star)["trace"]
    out["trace_unit"] = first.get("trace_unit", "iteration")
    for key in ("build", "ceres_version", "linear_solver_used", "cpu_kernels", "phases"):
        if key in first:
            out[key] = first[key]
    return out


def _median_run(runs: list[dict[str, Any]], c_star: float) -> dict[str, Any]:
    """The run whose time to the first tolerance is the median (for its cost curve)."""
    def key(r: dict[str, Any]) -> float:
        hit = metrics.time_to(r["trace"], metrics.TOLERANCES[0] * c_star)
        return math.inf if hit is None else hit[0]

    return sorted(runs, key=key)[(len(runs) - 1) // 2]


def fastest_ba(rows: list[dict[str, Any]], tol: float) -> dict[str, Any] | None:
    """The `bundle_adjuster` row with the shortest median time to tol·C*."""
    timed = [r for r in rows if r["row"].startswith(BA_PREFIX) and r["times"].get(tol)]
    return min(timed, key=lambda r: r["times"][tol][0]) if timed else None


def summarize_problem(records: list[dict[str, Any]], row_order: list[str]) -> dict[str, Any]:
    """C* over every run, each row's medians, and ratios to the fastest Ceres build
    (time per tolerance; peak memory against the build fastest to the first tolerance)."""
    c_star = metrics.best_cost(r for r in records if "error" not in r)
    rows = [row_summary([r for r in records if r["row"] == spec], c_star)
            for spec in row_order if any(r["row"] == spec for r in records)]
    fastest = {tol: fastest_ba(rows, tol) for tol in metrics.TOLERANCES}
    pycolmap = next((r for r in rows if r["row"] == "ceres" and r["comparable"]), None)
    for row in rows:
        row["ratios"] = {}
        row["ratios_pycolmap"] = {}
        for tol in metrics.TOLERANCES:
            mine = row["times"].get(tol)
            ref = fastest[tol]["times"][tol] if fastest[tol] else None
            row["ratios"][tol] = metrics.ratio(mine and mine[0], ref and ref[0])
            ref_p = pycolmap["times"][tol] if pycolmap else None
            row["ratios_pycolmap"][tol] = metrics.ratio(mine and mine[0], ref_p and ref_p[0])
        ref_mem = fastest[metrics.TOLERANCES[0]]
        row["memory_ratio"] = metrics.ratio(row.get("peak_rss_mb"),
                                            ref_mem and ref_mem.get("peak_rss_mb"))
    return {"c_star": c_star, "rows": rows,
            "fastest": {tol: f and f["build"] for tol, f in fastest.items()}}
