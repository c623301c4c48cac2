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
