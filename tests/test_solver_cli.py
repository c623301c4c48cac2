"""`python -m solver` as a user runs it: records on stdout, messages on stderr, exit codes."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import solver

ROOT = Path(__file__).resolve().parents[1]
DUBROVNIK = ROOT / "tests" / "data" / "fixture-gtsam-dubrovnik-3-7-pre.txt.bz2"


def run_cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "solver", *args], cwd=ROOT,
                          capture_output=True, text=True, timeout=120)


def test_jsonl_report_is_the_event_schema():
    done = run_cli("solve", str(DUBROVNIK), "--report", "jsonl", "--max-iterations", "5")
    assert done.returncode == 0, done.stderr
    records = [json.loads(line) for line in done.stdout.splitlines()]
    iterations = [solver.IterationReport.model_validate(r) for r in records[:-1]]
    assert [r.iteration for r in iterations] == list(range(len(iterations)))
    summary = records[-1]
    assert summary["type"] == "summary" and summary["iterations"] <= 5
    direct = solver.solve(solver.read_bal(DUBROVNIK), solver.SolverOptions(max_iterations=5))
    assert summary["final_cost"] == pytest.approx(direct.final_cost, rel=1e-12)


@pytest.mark.parametrize("suffix", [".bal", ".ply", ".npz"])
def test_out_writes_the_solution(tmp_path, suffix):
    out = tmp_path / f"refined{suffix}"
    done = run_cli("solve", str(DUBROVNIK), "--max-iterations", "3", "--out", str(out))
    assert done.returncode == 0, done.stderr
    assert "status:" in done.stdout and "final cost" in done.stdout
    if suffix == ".bal":
        refined = solver.read_bal(out)
        assert refined.num_observations == 19
        again = solver.solve(refined, solver.SolverOptions(max_iterations=0))
        direct = solver.solve(solver.read_bal(DUBROVNIK), solver.SolverOptions(max_iterations=3))
        assert again.initial_cost == pytest.approx(direct.final_cost, rel=1e-12)
    elif suffix == ".npz":
        with np.load(out) as data:
            assert data["cameras"].shape == (3, 9) and data["points"].shape == (7, 3)
    else:
        assert out.read_text().startswith("ply\nformat ascii 1.0\n")
        assert "element vertex 10" in out.read_text()  # 7 points + 3 camera centres


def test_bad_file_exits_2_naming_the_line(tmp_path):
    bad = tmp_path / "bad.txt"
    bad.write_text("1 1 1\n0 0 1.0\n" + "0.5\n" * 12)
    done = run_cli("solve", str(bad))
    assert done.returncode == 2
    assert "line 2" in done.stderr and "4 fields" in done.stderr and "found 3" in done.stderr
    assert done.stdout == ""


def test_invalid_option_exits_2_naming_the_field():
    done = run_cli("solve", str(DUBROVNIK), "--loss", "tukey:2")
    assert done.returncode == 2
    assert "loss" in done.stderr and "tukey" in done.stderr


def test_info_reports_counts():
    done = run_cli("info", str(DUBROVNIK), "--json")
    assert done.returncode == 0, done.stderr
    info = json.loads(done.stdout)
    assert (info["num_cameras"], info["num_points"], info["num_observations"]) == (3, 7, 19)


def test_output_is_complete_in_a_file_and_a_closed_pipe_is_no_error(tmp_path):
    """The process ends without the interpreter's teardown: what it printed must still
    reach a file whole, and a reader that stops early (`| head -1`) is not a failure."""
    log = tmp_path / "report.jsonl"
    with open(log, "w") as stdout:
        done = subprocess.run([sys.executable, "-m", "solver", "solve", str(DUBROVNIK),
                               "--report", "jsonl", "--max-iterations", "4"], cwd=ROOT,
                              stdout=stdout, stderr=subprocess.PIPE, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert json.loads(log.read_text().splitlines()[-1])["type"] == "summary"
    reader_gone = subprocess.Popen([sys.executable, "-m", "solver", "solve", str(DUBROVNIK),
                                    "--max-iterations", "4"], cwd=ROOT,
                                   stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    reader_gone.stdout.close()  # before the solve prints anything
    stderr = reader_gone.stderr.read()
    assert reader_gone.wait(timeout=120) == 0, stderr
    assert "Traceback" not in stderr and "BrokenPipe" not in stderr
