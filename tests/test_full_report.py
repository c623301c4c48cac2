"""The full summary (the items of Ceres' FullReport): its counts against an independent
count at the evaluator, its times, the problem sizes and options given and used, and the
CLI's report."""

from __future__ import annotations

import json
import math
import re
from typing import Any

import numpy as np
import pytest
from conftest import DUBROVNIK

import solver.bundle as bundle
from bench.whole_process import _OURS_FINAL, _OURS_SUMMARY
from solver import SolverOptions, read_bal
from solver.bundle import solve
from solver.cli import main
from solver.report import IterationReport, SolveSummary

FULL_REPORT_FIELDS = (
    "num_parameter_blocks", "num_parameters", "num_effective_parameters",
    "num_residual_blocks", "num_residuals", "minimizer_type", "trust_region_strategy",
    "linear_solver_requested", "linear_solver", "num_threads_requested", "num_threads",
    "elimination_groups", "schur_structure", "device", "cpu_kernels_requested",
    "cpu_kernels", "precision", "initial_cost", "final_cost", "iterations",
    "successful_iterations", "unsuccessful_iterations", "num_residual_evaluations",
    "num_jacobian_evaluations", "num_linear_solves", "preprocessing_time_s",
    "residual_time_s", "jacobian_time_s", "linear_solver_time_s", "minimizer_time_s",
    "postprocessor_time_s", "wall_time_s", "status", "message")


class CountingEvaluator:
    """Passes everything to the evaluator it wraps, counting cost and linearize calls."""

    def __init__(self, inner: Any) -> None:
        self.inner = inner
        self.costs = 0
        self.linearizations = 0

    def __getattr__(self, name: str) -> Any:
        return getattr(self.inner, name)

    def cost(self, x: np.ndarray) -> float:
        self.costs += 1
        return self.inner.cost(x)

    def linearize(self, x: np.ndarray):
        self.linearizations += 1
        return self.inner.linearize(x)


@pytest.fixture(scope="module")
def problem():
    return read_bal(DUBROVNIK)


@pytest.fixture
def counted(monkeypatch) -> list[CountingEvaluator]:
    """Every evaluator `solve` makes, wrapped to count its calls."""
    made: list[CountingEvaluator] = []
    real = bundle.make_evaluator

    def make(*args: Any, **kwargs: Any) -> CountingEvaluator:
        made.append(CountingEvaluator(real(*args, **kwargs)))
        return made[-1]

    monkeypatch.setattr(bundle, "make_evaluator", make)
    return made


def solve_recording(problem, **options: Any) -> tuple[SolveSummary, list[IterationReport]]:
    reports: list[IterationReport] = []
    summary = solve(problem, SolverOptions(**options), reports.append)
    return summary, reports


def test_counts_match_the_evaluator_calls_with_rejected_steps(problem, counted):
    summary, reports = solve_recording(problem, max_iterations=10)
    [evaluator] = counted
    steps = [r for r in reports if r.iteration > 0]
    accepted = sum(r.step_accepted for r in steps)
    assert summary.iterations == len(steps) == 10
    assert summary.successful_iterations == accepted == 7
    assert summary.unsuccessful_iterations == 3
    # Without backtracking: one trial cost per iteration, one linearization at the start
    # and one per accepted point, one step solve per iteration.
    assert summary.num_residual_evaluations == evaluator.costs == 10
    assert summary.num_jacobian_evaluations == evaluator.linearizations == 1 + accepted
    assert summary.num_linear_solves == 10


def test_backtracking_trials_count_as_residual_evaluations(problem, counted):
    summary, reports = solve_recording(problem, max_iterations=10, backtracking=True,
                                       initial_trust_region_radius=1e9)
    [evaluator] = counted
    assert summary.num_residual_evaluations == evaluator.costs
    assert summary.num_residual_evaluations > summary.iterations  # shortened steps tried
    assert summary.num_jacobian_evaluations == evaluator.linearizations == (
        1 + summary.successful_iterations)
    assert summary.num_linear_solves == summary.iterations


def test_two_phases_add_their_counts(problem, counted):
    summary, _ = solve_recording(problem, max_iterations=100,
                                 precision="float32-then-float64")
    assert len(summary.phases) == 2 and len(counted) == 2
    assert summary.num_jacobian_evaluations == sum(e.linearizations for e in counted) == (
        2 + summary.successful_iterations)
    assert summary.num_linear_solves == summary.iterations
    # The summary evaluates the float64 cost at the start once more, after the minimizer.
    assert summary.num_residual_evaluations == sum(e.costs for e in counted) - 1


@pytest.mark.parametrize("options", [{}, {"precision": "float32-then-float64"},
                                     {"covariance": True, "covariance_gauge": "pseudo-inverse"}])
def test_times_add_up(problem, options):
    summary = solve(problem, SolverOptions(max_iterations=10, **options))
    parts = (summary.preprocessing_time_s, summary.minimizer_time_s,
             summary.postprocessor_time_s)
    assert all(t >= 0 and math.isfinite(t) for t in parts), parts
    assert sum(parts) <= summary.wall_time_s
    assert sum(parts) > 0.9 * summary.wall_time_s  # little falls between the three
    assert summary.minimizer_time_s >= (summary.residual_time_s + summary.jacobian_time_s
                                        + summary.linear_solver_time_s)
    if summary.covariance_info is not None:
        assert summary.postprocessor_time_s >= summary.covariance_info["wall_time_s"]


def test_sizes_and_solver_given_and_used(problem):
    summary = solve(problem, SolverOptions(max_iterations=3, fixed_cameras=(0,),
                                           fixed_points=(1, 2)))
    assert (summary.num_parameter_blocks, summary.num_parameters) == (3 + 7, 3 * 9 + 7 * 3)
    assert summary.num_effective_parameters == 48 - 9 - 2 * 3
    assert (summary.num_residual_blocks, summary.num_residuals) == (19, 38)
    assert (summary.linear_solver_requested, summary.linear_solver) == ("auto", "dense_schur")
    assert summary.elimination_groups == [7, 3] and summary.schur_structure == "2,3,9"
    assert summary.dense_linear_algebra_library == "lapack"
    assert summary.sparse_linear_algebra_library is None and summary.ordering is None
    assert summary.num_threads_requested == 0 and summary.num_threads >= 1
    assert summary.cpu_kernels_requested == "auto"
    assert summary.cpu_kernels in ("aot", "jit", "numpy")
    assert (summary.minimizer_type, summary.trust_region_strategy) == (
        "trust_region", "levenberg_marquardt")


def test_sparse_and_general_solvers_and_numpy_kernels(problem):
    cholmod = solve(problem, SolverOptions(max_iterations=3, linear_solver="cholmod",
                                           ordering="natural", num_threads=1,
                                           cpu_kernels="numpy"))
    assert cholmod.sparse_linear_algebra_library == "suite_sparse"
    assert cholmod.ordering == "natural" and cholmod.dense_linear_algebra_library is None
    assert (cholmod.num_threads_requested, cholmod.num_threads) == (1, 1)
    assert cholmod.cpu_kernels == "numpy"
    lsmr = solve(problem, SolverOptions(max_iterations=3, linear_solver="lsmr"))
    assert lsmr.elimination_groups is None and lsmr.schur_structure is None
    assert lsmr.dense_linear_algebra_library is lsmr.sparse_linear_algebra_library is None


def test_record_carries_every_item(problem):
    record = solve(problem, SolverOptions(max_iterations=3)).record()
    missing = [name for name in FULL_REPORT_FIELDS if record.get(name) is None]
    assert missing == []
    json.dumps(record)  # JSON-ready


CLI_LABELS = (
    "Solver Summary (Faisceau)", "Parameter blocks", "Parameters", "Effective parameters",
    "Residual blocks", "Residuals", "Minimizer", "Trust region strategy",
    "Dense linear algebra library", "Linear solver", "Threads", "Linear solver ordering",
    "Schur structure", "Device", "CPU kernels", "Precision", "Cost:", "Initial", "Final",
    "Change", "Minimizer iterations", "Successful steps", "Unsuccessful steps",
    "Time (in seconds):", "Preprocessor", "Residual only evaluation",
    "Jacobian & residual evaluation", "Postprocessor", "Total", "Termination:")


def cli_rows(out: str) -> dict[str, list[str]]:
    """The full report's rows: label -> the cells after it (cells are 2+ spaces apart)."""
    rows = {}
    for line in out.splitlines():
        cells = [c for c in line.split("  ") if c.strip()]
        if cells:
            rows.setdefault(cells[0].strip(), [c.strip() for c in cells[1:]])
    return rows


def test_cli_prints_every_item_after_the_table(capsys):
    assert main(["solve", str(DUBROVNIK), "--max-iterations", "10",
                 "--fixed-cameras", "0", "--linear-solver", "cholmod"]) == 0
    out = capsys.readouterr().out
    table_end = out.index("Solver Summary")
    assert out.index("  10 ") < table_end  # the report follows the last iteration's line
    rows = cli_rows(out[table_end:])
    for label in (*CLI_LABELS[:8], *CLI_LABELS[9:]):
        assert label in rows, label
    assert rows["Parameters"] == ["48"] and rows["Effective parameters"] == ["39"]
    assert rows["Residual blocks"] == ["19"] and rows["Residuals"] == ["38"]
    assert rows["Sparse linear algebra library"] == ["suite_sparse + amd"]
    assert rows["Linear solver"] == ["cholmod", "cholmod"]
    assert rows["Linear solver ordering"] == ["automatic", "7,3"]
    assert rows["Schur structure"] == ["2,3,9", "2,3,9"]
    assert rows["Minimizer iterations"] == ["10"]
    assert rows["Successful steps"] == ["7"] and rows["Unsuccessful steps"] == ["3"]
    assert rows["Residual only evaluation"][1] == "(10)"
    assert rows["Jacobian & residual evaluation"][1] == "(8)"
    assert re.search(r"^  Linear solver +[0-9.]+ +\(10\)$", out, re.MULTILINE)
    assert re.search(r"^Minimizer +[0-9.]+$", out, re.MULTILINE)  # its time
    assert rows["Termination:"][0].startswith("max_iterations (Maximum number of iterations")
    times = {k: float(rows[k][0]) for k in ("Preprocessor", "Postprocessor", "Total")}
    assert times["Preprocessor"] + times["Postprocessor"] <= times["Total"]
    # The short summary's lines stay as scripts parse them (bench/whole_process.py).
    summary = _OURS_SUMMARY.search(out)
    assert summary is not None and summary.group("it") == "10"
    final = _OURS_FINAL.search(out)
    assert final is not None and float(final.group("cost")) == pytest.approx(
        float(rows["Final"][0]), rel=1e-6)


def test_cli_brief_report_leaves_the_full_report_out(capsys):
    assert main(["solve", str(DUBROVNIK), "--max-iterations", "3", "--report", "brief"]) == 0
    out = capsys.readouterr().out
    assert "Solver Summary" not in out and _OURS_SUMMARY.search(out) is not None
