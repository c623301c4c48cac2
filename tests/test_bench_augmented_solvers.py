"""bench.augmented_solvers: each measurement runs on a small fixture and prints its lines."""

from __future__ import annotations

from pathlib import Path

from bench.augmented_solvers import main

FIXTURE = str(Path(__file__).parent / "data" / "fixture-gtsam-dubrovnik-3-7-pre.txt.bz2")


def test_minres_loop_matches_scipy(capsys):
    assert main(["minres-loop", FIXTURE, "--iterations", "5", "--rounds", "1"]) == 0
    line = capsys.readouterr().out.strip()
    assert line.startswith("5 iterations: minres.minres")
    assert float(line.rsplit(" ", 1)[1]) < 1e-8


def test_qr_and_preconditioners_print_each_variant(capsys):
    assert main(["qr", FIXTURE, "--rounds", "1"]) == 0
    out = capsys.readouterr().out
    for label in ("C API, analysis kept, COLAMD", "sparseqr.solve, DEFAULT",
                  "first step, with the analysis, METIS"):
        assert label in out
    assert main(["preconditioners", FIXTURE]) == 0
    out = capsys.readouterr().out
    assert out.startswith("schur: cost ") and "\nblock_jacobi: cost " in out
