"""bench/device_bench.py: problem tokens, C* and time to 1.001·C* from traces, the targets,
and one tiny end-to-end run through its subprocesses (the benchmark itself is never a test)."""

from __future__ import annotations

import json

import pytest

from bench import compare, device_bench


def row(precision: str, trace: list[list[float]], *, role: str = "case", device: str = "cpu",
        device_type: str = "cpu", final: float | None = None, iterations: int = 4,
        wall: float = 4.0, problem: str = "synthetic 10×200",
        spec: str = "synthetic:10:200:0:6") -> dict:
    return {"problem": problem, "spec": spec, "role": role, "device": device,
            "device_name": "numpy" if device == "cpu" else "GPU", "device_type": device_type,
            "solver": "pcg", "precision": precision, "max_iterations": 10,
            "status": "max_iterations", "iterations": iterations,
            "final_cost": trace[-1][0] if final is None else final, "wall_time_s": wall,
            "stages": {"residual": 0.4, "jacobian": 0.8, "linear": 2.0},
            "sizes": [10, 200, 1200], "trace": trace, "peak_rss_mb": 150.0,
            "baseline_rss_mb": 100.0}


REFERENCE = row("float64", [[100.0, 0.1], [10.5, 1.0], [10.0, 3.0]], role="reference",
                iterations=20)


def test_problem_tokens_name_the_files_synthetic_sizes_and_paths():
    assert device_bench.problem_spec("ladybug") == compare.REAL_FILES[0]
    assert device_bench.problem_spec("trafalgar") == compare.REAL_FILES[1]
    assert device_bench.problem_spec("20x2000") == "synthetic:20:2000:0:6"
    assert device_bench.problem_spec("data/x.bal") == "data/x.bal"


def test_time_to_threshold_is_the_first_trace_entry_within_1_001_c_star():
    assert device_bench.time_to_threshold(row("float64", [[20.0, 0.5], [10.009, 1.5],
                                                          [10.0, 2.5]]), 10.0) == (1.5, 1)
    assert device_bench.time_to_threshold(row("float64", [[20.0, 0.5], [10.02, 1.5]]),
                                          10.0) is None
    assert device_bench.time_to_threshold(row("float64", [[10.0, 0.5]]), None) is None


def test_c_star_comes_from_the_reference_run_or_the_given_value():
    star, source = device_bench.c_star([REFERENCE, row("float64", [[11.0, 1.0]])])
    assert star == 10.0 and "reference run on numpy (cap 10 iterations: 20" in source
    given = [{**r, "c_star": 9.0, "c_star_source": "given by --reference"}
             for r in (row("float64", [[11.0, 1.0]]),)]
    assert device_bench.c_star(given) == (9.0, "given by --reference")
    failed = {**REFERENCE, "error": "exit 1: boom"}
    assert device_bench.c_star([failed]) == (None, "reference run failed: exit 1: boom")


def test_reference_value_matches_a_token_or_a_label():
    spec = device_bench.problem_spec("20x2000")
    assert device_bench.reference_value(spec, ["20x2000=12.5"]) == 12.5
    assert device_bench.reference_value(spec, ["synthetic 20×2000=7"]) == 7.0
    assert device_bench.reference_value(spec, ["ladybug=1"]) is None


def test_table_shows_gap_times_ratios_and_errors():
    rows = [REFERENCE,
            row("float64", [[100.0, 0.2], [10.005, 2.0]]),
            row("mixed", [[100.0, 0.2], [10.005, 1.2]], wall=2.8),
            row("float32", [[100.0, 0.2], [10.2, 1.0]]),
            {**row("float32-then-float64", [[1.0, 0.0]]), "error": "exit 1: no fp64"}]
    lines = device_bench.problem_table(rows).splitlines()
    assert "C* = 1.0000000e+01: final cost of the float64 pcg reference run" in lines[2]
    by_precision = {line.split(" | ")[2]: line for line in lines if line.startswith("| numpy")}
    mixed = by_precision["mixed"].split(" | ")
    assert mixed[6:10] == ["+5.0e-04", "1.2 s (it 1)", "0.60", "-"]
    assert mixed[10:12] == ["0.700", "0.100 / 0.200 / 0.500"]
    assert by_precision["float32"].split(" | ")[7] == "-"
    assert "exit 1: no fp64" in by_precision["float32-then-float64"]


def test_targets_read_the_largest_synthetic_problem():
    small = [REFERENCE, row("float64", [[10.0, 9.0]]), row("mixed", [[10.0, 1.0]])]
    big = [{**r, "problem": "synthetic 20×400", "spec": "synthetic:20:400:0:6",
            "sizes": [20, 400, 2400]} for r in
           (REFERENCE, row("float64", [[100.0, 0.1], [10.0, 2.0]]),
            row("mixed", [[100.0, 0.1], [10.0, 1.5]], wall=3.0),
            row("float64", [[100.0, 0.1], [10.0, 0.5]], device="opencl:0:0",
                device_type="gpu"),
            {**row("float64", [[100.0, 0.1], [10.0, 3.0]], role="ceres"),
             "solver": device_bench.CERES})]
    lines = device_bench.targets(small + big)
    assert lines[2] == ("- CPU (numpy), synthetic 20×400: mixed / float64 time to 1.001·C* "
                        "= 0.75, per iteration = 0.75 (target ≤ 0.7).")
    assert lines[3] == ("- GPU, synthetic 20×400: fastest to 1.001·C* 0.5 s (opencl:0:0 (GPU), "
                        "float64), Ceres 3 s: 6.0× faster (target ≥ 5×).")
    no_ceres = device_bench.targets(big[:4] + [{**big[4], "error": "pycolmap not importable"}])
    assert no_ceres[3].endswith("Ceres: pycolmap not importable (compare with the Ceres row of "
                                "this problem in a CPU run; target 5× faster).")


@pytest.mark.timeout(120)
def test_a_tiny_run_writes_rows_prints_them_and_fills_the_doc_block(tmp_path, capsys):
    rows_file, doc = tmp_path / "rows.jsonl", tmp_path / "benchmarks.md"
    doc.write_text("# Benchmarks\n\n<!-- device:start -->\n<!-- device:end -->\n\nafter\n")
    assert device_bench.main(["--problems", "--synthetic", "10x200", "--precisions", "float64",
                              "mixed", "--cpu-baselines", "--no-ceres", "--max-iterations",
                              "2", "--reference-iterations", "5", "--append", str(rows_file),
                              "--write", str(doc)]) == 0
    rows = device_bench.read_rows(rows_file)
    assert [(r["role"], r["precision"]) for r in rows] == [
        ("reference", "float64"), ("case", "float64"), ("case", "mixed")]
    assert all("error" not in r and r["sizes"] == [10, 200, 1200] for r in rows)
    assert [r["iterations"] for r in rows[1:]] == [2, 2]
    assert rows[0]["final_cost"] <= min(r["final_cost"] for r in rows[1:]) * (1 + 1e-9)
    text = doc.read_text()
    assert "#### synthetic 10×200" in text and text.endswith("<!-- device:end -->\n\nafter\n")
    assert "`python -m bench.device_bench --problems --synthetic 10x200" in text
    capsys.readouterr()
    assert device_bench.main(["--print", str(rows_file), "--write", str(doc)]) == 0
    assert device_bench.render(rows) in capsys.readouterr().out
    rewritten = doc.read_text()
    assert f"Written by `python -m bench.device_bench --print {rows_file}" in rewritten
    assert "`python -m bench.device_bench --problems --synthetic 10x200" in rewritten
    assert json.loads(rows_file.read_text().splitlines()[0])["trace"][0][1] >= 0
