"""Pictures of a `bench.vs_ceres` run (matplotlib, SVG and PNG): Dolan–Moré performance
profiles, cost against time per problem, and time and memory against observations.

Each function takes the summaries `bench.rounds.summarize_problem` returns, as
`[(title, sizes, summary)]`, writes `NAME.svg` and `NAME.png` into a folder and returns
the two paths. SVGs are written without a date and with a fixed hash salt, so the same
numbers give the same file.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

from bench import profiles
from bench.metrics import TOLERANCES

Entry = tuple[str, tuple[int, int, int] | None, dict[str, Any]]

_CERES_COLORS = ("black", "dimgray", "darkgray", "silver")
_LINEAR_COLORS = {"auto": "tab:blue", "dense_schur": "tab:orange", "cholmod": "tab:green",
                  "pcg": "tab:red", "lsmr": "tab:purple"}
_PRECISION_STYLES = {"float64": "-", "float32": "--", "mixed": "-.",
                     "float32-then-float64": ":"}


def _pyplot() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    matplotlib.rcParams["svg.hashsalt"] = "faisceau"
    import matplotlib.pyplot as plt

    return plt


def style(row: str, index: int = 0) -> dict[str, Any]:
    """Line style of a row: Ceres builds in greys, pycolmap brown, scipy olive, ours
    coloured by step solver with a dash per precision (numpy kernels: thinner)."""
    if row.startswith("ba:"):
        return {"color": _CERES_COLORS[index % len(_CERES_COLORS)], "linestyle": "-",
                "linewidth": 2.2}
    if row == "ceres":
        return {"color": "tab:brown", "linestyle": "-", "linewidth": 1.8}
    if row == "scipy":
        return {"color": "tab:olive", "linestyle": "-", "linewidth": 1.5}
    spec, _, kernels = row.partition("@")
    parts = spec.split(":")
    linear, precision = (parts[1], parts[2]) if len(parts) >= 3 else ("auto", "float64")
    return {"color": _LINEAR_COLORS.get(linear, "tab:cyan"),
            "linestyle": _PRECISION_STYLES.get(precision, "-"),
            "linewidth": 0.9 if kernels == "numpy" else 1.4}


def _save(fig: Any, folder: Path, name: str) -> list[Path]:
    folder.mkdir(parents=True, exist_ok=True)
    paths = [folder / f"{name}.svg", folder / f"{name}.png"]
    fig.savefig(paths[0], metadata={"Date": None}, bbox_inches="tight")
    fig.savefig(paths[1], dpi=110, bbox_inches="tight")
    _pyplot().close(fig)
    return paths


def _rows_in(entries: list[Entry]) -> list[str]:
    seen: dict[str, None] = {}
    for _, _, summary in entries:
        for row in summary["rows"]:
            seen.setdefault(row["row"], None)
    return list(seen)


def _styled(rows: list[str]) -> dict[str, dict[str, Any]]:
    ba = [r for r in rows if r.startswith("ba:")]
    return {r: style(r, ba.index(r) if r in ba else 0) for r in rows}


def performance_profiles(groups: list[tuple[str, list[Entry]]], labels: dict[str, str],
                         folder: Path, name: str = "vs-ceres-profile") -> list[Path]:
    """One panel per group of problems: ρ(τ) of time to 1.001·C* for every row run on it."""
    plt = _pyplot()
    groups = [(g, e) for g, e in groups if e]
    fig, axes = plt.subplots(1, len(groups), figsize=(7.2 * len(groups), 5.2), squeeze=False)
    tol = TOLERANCES[0]
    for ax, (group, entries) in zip(axes[0], groups, strict=True):
        rows = _rows_in(entries)
        styles = _styled(rows)
        times = {title: {r["row"]: (r["times"].get(tol) or (None,))[0]
                         for r in summary["rows"]}
                 for title, _, summary in entries}
        ratios = profiles.ratios(times, rows)
        finite = [x for rs in ratios.values() for x in rs if math.isfinite(x)]
        right = max(finite + [2.0]) * 1.15
        for row in rows:
            xs, ys = profiles.step_points(ratios[row])
            xs, ys = xs + [right], ys + [ys[-1]]
            ax.plot(xs, ys, label=labels.get(row, row), drawstyle="default", **styles[row])
        ax.set_xscale("log", base=2)
        ax.set_xlim(1.0, right)
        ax.set_ylim(-0.02, 1.02)
        ax.set_xlabel(f"τ (time to {tol}·C* over the fastest on that problem)")
        ax.set_ylabel("fraction of problems within τ")
        ax.set_title(f"{group}: {len(times)} problem{'s' * (len(times) != 1)}")
        ax.grid(True, which="both", alpha=0.3)
    fig.tight_layout()
    _figure_legend(fig, axes)
    return _save(fig, folder, name)


def _figure_legend(fig: Any, axes: Any) -> None:
    """One legend for every line of every panel, right of the figure."""
    handles: dict[str, Any] = {}
    for ax in getattr(axes, "flat", axes):
        for handle, name in zip(*ax.get_legend_handles_labels(), strict=True):
            handles.setdefault(name, handle)
    fig.legend(list(handles.values()), list(handles), fontsize=7, loc="center left",
               bbox_to_anchor=(1.0, 0.5))


def _count(n: int) -> str:
    """3600000 -> '3.6M', 600000 -> '600k'."""
    for scale, suffix in ((1e6, "M"), (1e3, "k")):
        if n >= scale:
            return f"{n / scale:.3g}{suffix}"
    return str(n)


def _log_axes(ax: Any) -> None:
    from matplotlib.ticker import NullFormatter

    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.xaxis.set_minor_formatter(NullFormatter())


def cost_curves(entries: list[Entry], labels: dict[str, str], folder: Path,
                name: str = "vs-ceres-cost-time") -> list[Path]:
    """Per problem: cost/C* − 1 against seconds (log–log), the median run of each row."""
    plt = _pyplot()
    cols = min(3, len(entries))
    nrows = math.ceil(len(entries) / cols)
    fig, axes = plt.subplots(nrows, cols, figsize=(5.6 * cols, 4.2 * nrows), squeeze=False)
    styles = _styled(_rows_in(entries))
    for ax, (title, _, summary) in zip(axes.flat, entries, strict=False):
        c_star = summary["c_star"]
        for row in summary["rows"]:
            trace = row.get("trace") or []
            if not row.get("comparable") or not trace:
                continue
            pts = [(t, max(c / c_star - 1, 1e-10)) for c, t in trace if t > 0]
            if pts:
                ax.plot(*zip(*pts, strict=True), label=labels.get(row["row"], row["row"]),
                        **styles[row["row"]])
        for tol in TOLERANCES:
            ax.axhline(tol - 1, color="gray", linewidth=0.6, linestyle=":")
        _log_axes(ax)
        ax.set_title(title, fontsize=10)
        ax.set_xlabel("seconds from the start of solving")
        ax.set_ylabel("cost / C* − 1")
        ax.grid(True, which="major", alpha=0.3)
    for ax in list(axes.flat)[len(entries):]:
        ax.set_visible(False)
    fig.tight_layout()
    _figure_legend(fig, axes)
    return _save(fig, folder, name)


def scaling(entries: list[Entry], labels: dict[str, str], folder: Path,
            name: str = "vs-ceres-scaling") -> list[Path]:
    """Time to 1.001·C* and peak RSS against observations (log–log), one line per row."""
    plt = _pyplot()
    fig, (ax_t, ax_m) = plt.subplots(1, 2, figsize=(12, 4.8))
    rows = _rows_in(entries)
    styles = _styled(rows)
    tol = TOLERANCES[0]
    for row in rows:
        ts, ms = [], []
        for _, sizes, summary in entries:
            found = next((r for r in summary["rows"] if r["row"] == row), None)
            if found is None or sizes is None:
                continue
            hit = found["times"].get(tol)
            if hit:
                ts.append((sizes[2], hit[0]))
            if found.get("peak_rss_mb"):
                ms.append((sizes[2], found["peak_rss_mb"]))
        label = labels.get(row, row)
        if ts:
            ax_t.plot(*zip(*ts, strict=True), marker="o", markersize=3, label=label,
                      **styles[row])
        if ms:
            ax_m.plot(*zip(*ms, strict=True), marker="o", markersize=3, label=label,
                      **styles[row])
    observations = sorted({sizes[2] for _, sizes, _ in entries if sizes})
    for ax, what in ((ax_t, f"seconds to {tol}·C*"), (ax_m, "peak RSS, MiB (whole process)")):
        _log_axes(ax)
        ax.set_xticks(observations, [_count(n) for n in observations])
        ax.set_xlabel("observations")
        ax.set_ylabel(what)
        ax.grid(True, which="both", alpha=0.3)
    fig.tight_layout()
    _figure_legend(fig, [ax_t, ax_m])
    return _save(fig, folder, name)
