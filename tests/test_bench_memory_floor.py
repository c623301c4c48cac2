"""The memory-floor benchmark (bench.memory_floor) end to end on the smallest fixture: real
processes measured by the launcher, with /bin/true standing in for a bundle_adjuster build
(the real binary is not part of the test set-up)."""

from __future__ import annotations

from pathlib import Path

from bench import memory_floor
from bench.bundle_adjuster import Build

DATA = Path(__file__).parent / "data"


def test_floor_stages_grow_and_the_table_compares_with_the_build(tmp_path: Path) -> None:
    fixture = DATA / "fixture-gtsam-dubrovnik-3-7-pre.txt.bz2"
    result = memory_floor.measure([fixture], [Build("true", Path("/bin/true"))], 1, tmp_path)
    med = result["medians"]
    stages = [med[label] for label, _ in memory_floor.IMPORTS]
    # Each stage imports what the one before did, and numpy alone is several MiB.
    assert stages[1] > stages[0] + 5
    assert stages[2] > stages[1] and stages[3] > stages[2]
    solve = med["solve:fixture-gtsam-dubrovnik-3-7-pre.txt"]
    assert solve >= stages[3] - 1
    table = memory_floor.table(result)
    assert "| fixture-gtsam-dubrovnik-3-7-pre.txt |" in table
    cells = table.splitlines()[-1].split("|")
    assert int(cells[2]) == 19  # the fixture's observations, from its header
    ratio = float(cells[5])
    true_rss = med["ba:true:fixture-gtsam-dubrovnik-3-7-pre.txt"]
    assert abs(ratio - solve / true_rss) < 0.01
    # Each side's floor is its run on the same fixture, so nothing is left above it.
    assert "| a whole solve of fixture-gtsam-dubrovnik-3-7-pre.txt |" in table
    assert cells[8].strip() == "0.0 / 0.0" and cells[9].strip() == "–"


def test_above_the_floor_columns_subtract_each_sides_tiny_run() -> None:
    tiny, name = "tiny.txt", "big.txt"
    med = {label: 10.0 + i for i, (label, _) in enumerate(memory_floor.IMPORTS)}
    med |= {f"solve:{tiny}": 50.0, f"solve:{name}": 80.0, f"ba:a:{tiny}": 10.0,
            f"ba:a:{name}": 50.0, f"ba:b:{tiny}": 5.0, f"ba:b:{name}": 60.0}
    table = memory_floor.table({"medians": med, "files": [name], "observations": {name: 7},
                                "builds": ["a", "b"], "rounds": 1, "tiny": tiny})
    cells = [c.strip() for c in table.splitlines()[-1].split("|")]
    # The smaller build (a) is the reference: 30 MiB above our floor, 40 above its own.
    assert cells[3] == "50.0 (a)" and cells[8] == "30.0 / 40.0" and cells[9] == "0.75"
