"""Dolan–Moré performance profiles: for each solver, the fraction of problems it solves
within a factor τ of the fastest solver on each problem (Dolan & Moré, 2002).

Input: `times[problem][solver]`, seconds to the target cost, None where the solver did not
reach it (or was not comparable there): such a pair counts as never solved.
"""

from __future__ import annotations

import math
from collections.abc import Mapping


def ratios(times: Mapping[str, Mapping[str, float | None]],
           solvers: list[str]) -> dict[str, list[float]]:
    """Per solver, its time over the fastest time on each problem (inf: not solved), sorted.
    Problems that no solver solved are left out."""
    out: dict[str, list[float]] = {s: [] for s in solvers}
    for by_solver in times.values():
        finite = [t for s in solvers if (t := by_solver.get(s)) is not None and t > 0]
        if not finite:
            continue
        best = min(finite)
        for s in solvers:
            t = by_solver.get(s)
            out[s].append(t / best if t is not None and t > 0 else math.inf)
    return {s: sorted(r) for s, r in out.items()}


def fraction_within(sorted_ratios: list[float], tau: float) -> float:
    """ρ(τ): the fraction of problems solved within τ times the fastest."""
    if not sorted_ratios:
        return 0.0
    return sum(r <= tau for r in sorted_ratios) / len(sorted_ratios)


def step_points(sorted_ratios: list[float]) -> tuple[list[float], list[float]]:
    """(τ, ρ(τ)) corners of the profile's step function, starting at τ = 1."""
    n = len(sorted_ratios)
    xs, ys = [1.0], [0.0]
    for i, r in enumerate(sorted_ratios):
        if math.isinf(r):
            break
        xs += [r, r]
        ys += [ys[-1], (i + 1) / n]
    return xs, ys
