"""Reading Ceres' `bundle_adjuster` output (bench.bundle_adjuster): logs captured from the
real binary (Ceres 2.1 example, sparse_schur, 2 threads), and finding its builds."""

from __future__ import annotations

import bz2
import os
from pathlib import Path

import pytest

from bench import bundle_adjuster
from bench.ceres_ref import parse_progress
from bench.metrics import time_to

DATA = Path(__file__).parent / "data"
DUBROVNIK_LOG = DATA / "bundle_adjuster-2.1-dubrovnik-3-7.log"  # 4 rejected steps, 30 its
TRAFALGAR_LOG = DATA / "bundle_adjuster-2.1-trafalgar-21-11315.log"  # parameter tolerance


def test_progress_lines_and_rejected_steps() -> None:
    iterations = parse_progress(DUBROVNIK_LOG.read_text())
    assert [it.iteration for it in iterations] == list(range(31))
    rejected = [it.iteration for it in iterations if not it.accepted]
    assert rejected == [3, 4, 6, 9]
    third = iterations[3]
    assert (third.cost, third.cost_change, third.relative_decrease) == (3.065979, -2.83, -14.5)
    assert third.trust_region_radius == 4.5e4 and third.linear_solver_iterations == 1
    # A step with a small but positive ratio above min_relative_decrease is kept.
    assert iterations[7].relative_decrease == pytest.approx(7.34e-2) and iterations[7].accepted


def test_trace_keeps_the_accepted_cost_on_rejected_steps() -> None:
    record = bundle_adjuster.record_from_output(DUBROVNIK_LOG.read_text())
    costs = [c for c, _ in record["trace"]]
    assert costs[2:7] == [0.235047, 0.235047, 0.235047, 0.07000826, 0.07000826]
    assert costs[9] == costs[8] == 0.05206344
    assert all(b <= a for a, b in zip(costs, costs[1:], strict=False))
    times = [t for _, t in record["trace"]]
    assert times[0] == 4.68e-4 and times[-1] == 3.20e-3
    assert time_to(record["trace"], 0.24) == (7.97e-4, 2)


def test_summary_fields() -> None:
    text = DUBROVNIK_LOG.read_text()
    summary = bundle_adjuster.parse_summary(text)
    assert summary["version"].startswith("2.1.0-eigen-(3.4.0)-lapack-suitesparse-(5.12.0)")
    assert summary["version"].endswith("-no_openmp")
    assert (summary["initial_cost"], summary["final_cost"]) == (2.764220e3, 1.894766e-2)
    assert (summary["minimizer_iterations"], summary["successful_steps"],
            summary["unsuccessful_steps"]) == (31, 27, 4)
    assert (summary["threads_given"], summary["threads_used"]) == (2, 2)
    assert summary["linear_solver_used"] == "SPARSE_SCHUR"
    assert summary["termination"] == "NO_CONVERGENCE"
    times = summary["times"]
    assert times["Linear solver"] == 0.001190 and times["Total"] == 0.003219
    assert times["Residual only evaluation"] == 0.000074


def test_record_of_a_converged_run() -> None:
    record = bundle_adjuster.record_from_output(TRAFALGAR_LOG.read_text())
    assert record["status"] == "convergence"
    assert record["message"].startswith("Parameter tolerance reached")
    assert record["iterations"] == 11 and record["successful_iterations"] == 11
    assert record["initial_cost"] == 4.413239e6 and record["final_cost"] == 3.037864e4
    assert record["stages"] == {"preprocessing": 0.113669, "residual": 0.146180,
                                "jacobian": 0.454951, "linear": 0.298529}
    assert record["wall_time_s"] == 1.069086
    assert time_to(record["trace"], 1.001 * 3.037864e4) == (0.612, 5)


def test_output_without_a_summary_is_an_error() -> None:
    head = "\n".join(TRAFALGAR_LOG.read_text().splitlines()[:5])
    with pytest.raises(ValueError, match="no progress lines or no summary"):
        bundle_adjuster.record_from_output(head)


def _executable(path: Path) -> Path:
    path.write_text("#!/bin/sh\n")
    path.chmod(0o755)
    return path


def test_find_builds_in_folders_and_files(tmp_path: Path) -> None:
    folder = tmp_path / "ceres"
    folder.mkdir()
    native = _executable(folder / "bundle_adjuster-2.2-native")
    debian = _executable(folder / "bundle_adjuster-2.1-debian")
    (folder / "bundle_adjuster-notes.txt").write_text("not executable")
    (folder / "bundle_adjuster-src").mkdir()
    other = tmp_path / "mine"
    other.mkdir()
    bare = _executable(other / "bundle_adjuster")
    builds = bundle_adjuster.find_builds(f"{folder}:{bare}:{tmp_path / 'missing'}")
    assert [(b.name, b.path) for b in builds] == [
        ("2.1-debian", debian.resolve()), ("2.2-native", native.resolve()),
        ("mine", bare.resolve())]


def test_find_builds_reads_the_environment(tmp_path: Path,
                                           monkeypatch: pytest.MonkeyPatch) -> None:
    one = _executable(tmp_path / "bundle_adjuster-x")
    monkeypatch.setenv(bundle_adjuster.ENV_VAR, str(one))
    assert [b.name for b in bundle_adjuster.find_builds()] == ["x"]
    monkeypatch.setenv(bundle_adjuster.ENV_VAR, str(tmp_path / "nothing-here"))
    assert bundle_adjuster.find_builds() == []


def test_plain_text_decompresses_once(tmp_path: Path) -> None:
    src = tmp_path / "p-pre.txt.bz2"
    src.write_bytes(bz2.compress(b"1 1 1\n0 0 1.0 2.0\n"))
    out_dir = tmp_path / "plain"
    out_dir.mkdir()
    plain = bundle_adjuster.plain_text(src, out_dir)
    assert plain == out_dir / "p-pre.txt" and plain.read_bytes() == b"1 1 1\n0 0 1.0 2.0\n"
    stamp = os.stat(plain).st_mtime_ns
    assert bundle_adjuster.plain_text(src, out_dir) == plain
    assert os.stat(plain).st_mtime_ns == stamp
    already = tmp_path / "q.txt"
    already.write_text("x")
    assert bundle_adjuster.plain_text(already, out_dir) == already


def test_command_line() -> None:
    build = bundle_adjuster.Build("b", Path("/opt/ba"))
    assert bundle_adjuster.command(build, Path("/d/p.txt"), 20, 2, 30.0) == [
        "/opt/ba", "--input=/d/p.txt", "--linear_solver=sparse_schur", "--num_threads=2",
        "--num_iterations=20", "--nonmonotonic_steps=false", "--max_solver_time=30.0"]


def _first_stop(text: str, tolerance: float) -> int | None:
    stop = bundle_adjuster.FunctionTolerance(tolerance)
    for number, line in enumerate(text.splitlines()):
        if stop(line):
            return number
    return None


def test_function_tolerance_stops_where_ceres_default_would() -> None:
    lines = TRAFALGAR_LOG.read_text().splitlines()
    # Line 9 is iteration 8: |8.06e-03| <= 1e-6 * 3.037864e4 (iteration 7's 6.96e-01 is not).
    assert _first_stop("\n".join(lines), 1e-6) == 9
    stopped = bundle_adjuster.record_from_output("\n".join(lines[:10]), complete=False)
    assert stopped["iterations"] == 7 and stopped["final_cost"] == 3.037864e4
    assert stopped["wall_time_s"] == 0.730 and stopped["status"].startswith("function_tol")
    assert stopped["initial_cost"] == 4.413239e6 and len(stopped["trace"]) == 8
    # At 1e-3: iteration 5 (3.37e1 > 3.04e1) goes on, iteration 6 (5.54 <= 3.04e1) stops.
    assert _first_stop("\n".join(lines), 1e-3) == 7
    assert _first_stop(DUBROVNIK_LOG.read_text(), 1e-6) is None  # rejected steps never stop it


def test_function_tolerance_skips_invalid_steps() -> None:
    stop = bundle_adjuster.FunctionTolerance(1e-6)
    head = "   0  1.000000e+02    0.00e+00    1.00e+01   0.00e+00   0.00e+00  1.00e+04        0" \
           "    1.00e-03    1.00e-02"
    invalid = "   1  1.000000e+02    0.00e+00    1.00e+01   0.00e+00   0.00e+00  5.00e+03" \
              "        0    1.00e-03    2.00e-02"
    tiny = "   2  9.999999e+01    1.00e-05    1.00e+01   1.00e-01   1.00e+00  1.00e+04" \
           "        1    1.00e-03    3.00e-02"
    assert [stop(line) for line in (head, invalid, tiny)] == [False, False, True]


def test_a_ceres_2_2_log() -> None:
    text = (DATA / "bundle_adjuster-2.2-dubrovnik-3-7.log").read_text()
    summary = bundle_adjuster.parse_summary(text)
    assert summary["version"] == "2.2.0-eigen-(3.4.0)-lapack-suitesparse-(5.12.0)-eigensparse"
    assert summary["linear_solver_used"] == "SPARSE_SCHUR" and summary["threads_used"] == 2
    record = bundle_adjuster.record_from_output(text)
    assert record["iterations"] == 30 and record["successful_iterations"] == 26
    assert record["final_cost"] == 1.894766e-2 and record["wall_time_s"] == 0.001733
    assert record["stages"]["linear"] == 0.000687
