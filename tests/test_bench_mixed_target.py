"""bench/mixed_target.py: per-round ratios of mixed to float64 time to 1.001·C*, their
median and the count at or under the 0.7 target (the benchmark itself is never a test)."""

from __future__ import annotations

from bench import mixed_target


def row(index: int, precision: str, hit: list | None, device: str = "cpu") -> dict:
    return {"problem": "synthetic 10×200", "round": index, "device": device,
            "device_name": "pthread-cpu", "precision": precision, "c_star": 10.0,
            "to_threshold": hit, "sizes": [10, 200, 1200]}


ROWS = [row(1, "float64", [10.0, 5]), row(1, "mixed", [6.0, 5]),
        row(2, "mixed", [9.0, 5]), row(2, "float64", [10.0, 5]),
        row(3, "float64", [8.0, 5]), row(3, "mixed", None)]


def test_device_table_lists_each_round_and_the_median_of_the_reached_ones():
    table = mixed_target.device_table(ROWS, "cpu")
    assert "| 1 | 10 s (it 5) | 6 s (it 5) | 0.60 |" in table
    assert "| 2 | 10 s (it 5) | 9 s (it 5) | 0.90 |" in table
    assert "| 3 | 8 s (it 5) | not reached | - |" in table
    assert "Median 0.75 (range 0.60–0.90); 1 of 2 rounds at or under 0.7." in table
    # The fastest of each precision, whichever rounds they come from.
    assert "Fastest runs: float64 8 s, mixed 6 s, ratio 0.75." in table


def test_render_gives_one_table_per_device_in_run_order():
    rows = ROWS + [{**r, "device": "opencl:0:0"} for r in ROWS[:2]]
    text = mixed_target.render(rows)
    assert text.index("numpy:") < text.index("opencl:0:0 (pthread-cpu):")
    assert text.count("Median") == 2
    assert mixed_target.block(rows, "python -m bench.mixed_target x").startswith(
        "### `mixed` vs float64 pcg, synthetic 10×200 (10 cameras, 200 points, 1200 "
        "observations), time to 1.001·C* (C* = 1.0000000e+01)")


def test_another_threshold_is_named_in_the_tables_and_gets_its_own_block():
    rows = [{**r, "threshold": 1.0001} for r in ROWS]
    assert "| round | float64 to 1.0001·C* | mixed to 1.0001·C* |" in mixed_target.device_table(
        rows, "cpu")
    assert "time to 1.0001·C*" in mixed_target.block(rows, "cmd")
    assert mixed_target.block_name(mixed_target.threshold(rows)) == "mixed-target-1.0001"
    assert mixed_target.block_name(mixed_target.threshold(ROWS)) == "mixed-target"
