"""Non-monotonic steps (Ceres' use_nonmonotonic_steps) on a real BA problem: steps that
raise the cost are accepted while the run descends against its reference iterate, and the
solve returns its lowest-cost point, as Ceres returns its best parameters."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from solver import SolverOptions, read_bal, solve
from solver.evaluator import BundleAdjustmentEvaluator

LADYBUG = Path(__file__).parent / "data" / "ladybug-problem-49-7776-pre.txt.bz2"


@pytest.fixture(scope="module")
def problem():
    return read_bal(LADYBUG)


def run(problem, **options):
    reports = []
    summary = solve(problem, SolverOptions(max_iterations=20, **options), reports.append)
    return summary, reports


def test_a_zero_window_retraces_the_monotonic_run(problem):
    monotonic, plain = run(problem)
    zero, windowed = run(problem, use_nonmonotonic_steps=True,
                         max_consecutive_nonmonotonic_steps=0)
    assert [r.cost for r in windowed] == [r.cost for r in plain]
    assert zero.final_cost == monotonic.final_cost


def test_nonmonotonic_steps_raise_the_cost_and_the_best_point_is_returned(problem):
    summary, reports = run(problem, use_nonmonotonic_steps=True)
    raised = [r for r in reports if r.step_accepted and r.cost_change < 0]
    assert raised, "no accepted step raised the cost"
    best = min(r.cost for r in reports)
    assert summary.final_cost == best
    assert best < reports[-1].cost  # the run ended above its best point
    evaluator = BundleAdjustmentEvaluator(problem)
    x = np.concatenate([summary.cameras.ravel(), summary.points.ravel()])
    assert evaluator.cost(x) == pytest.approx(best, rel=1e-9)
    monotonic, _ = run(problem)
    assert summary.final_cost < monotonic.final_cost
