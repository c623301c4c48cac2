"""The ahead-of-time kernel module: a solve on it imports no numba and gives the JIT's
results bit for bit; its exports are keyed as numba types the arguments; a stale or
missing build is never used."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from solver.backends import compiled
from solver.backends.aot_build import _type_key, build
from solver.errors import SolverError

ROOT = Path(__file__).resolve().parents[1]
DUBROVNIK = ROOT / "tests" / "data" / "fixture-gtsam-dubrovnik-3-7-pre.txt.bz2"
SOLVE = """
import json, sys
from solver import SolverOptions, read_bal, solve
from solver.backends.compiled import aot_manifest
out = {"aot": aot_manifest() is not None}
for solver in ("dense_schur", "cholmod", "pcg"):
    for precision in ("float64", "float32"):
        summary = solve(read_bal(sys.argv[1]), SolverOptions(
            linear_solver=solver, precision=precision, cpu_kernels="compiled",
            max_iterations=8))
        out[solver + ":" + precision] = [summary.final_cost, summary.iterations]
out["numba"] = "numba" in sys.modules
print(json.dumps(out))
"""


def _run(mode: str) -> dict:
    env = {**os.environ, "FAISCEAU_KERNELS": mode}
    done = subprocess.run([sys.executable, "-c", SOLVE, str(DUBROVNIK)], cwd=ROOT, env=env,
                          check=True, capture_output=True, text=True, timeout=600)
    return json.loads(done.stdout.strip().splitlines()[-1])


@pytest.fixture(scope="module")
def current_build() -> None:
    """A current ahead-of-time build (`./test.sh` makes one first; built here otherwise)."""
    compiled.aot_manifest.cache_clear()
    if compiled.aot_manifest() is None:
        built = build()
        assert not built.error, built.error
        compiled.aot_manifest.cache_clear()
    assert compiled.aot_manifest() is not None


def test_a_solve_on_the_build_imports_no_numba_and_matches_the_jit(current_build) -> None:
    ahead, jit = _run("aot"), _run("jit")
    assert ahead.pop("aot") is True and jit.pop("aot") is False
    assert ahead.pop("numba") is False and jit.pop("numba") is True
    assert ahead == jit
    assert ahead["dense_schur:float64"][0] < 2e4


def test_export_keys_are_the_keys_of_the_arguments_numba_types() -> None:
    import numba

    base = np.zeros((4, 3))
    readonly = np.zeros(5, np.int64)
    readonly.flags.writeable = False
    values = [base, base[:, 0], base.T, np.zeros(3, np.float32), np.zeros((2, 2, 9)),
              readonly, np.arange(3, dtype=np.intp), 3, 2.5, True, np.float32(1.5),
              np.int64(7), np.bool_(False)]
    for value in values:
        assert compiled.argument_key(value) == _type_key(numba.typeof(value)), value


def test_a_stale_or_missing_manifest_is_not_used(tmp_path, monkeypatch) -> None:
    stale = tmp_path / "manifest.json"
    stale.write_text(json.dumps({"digest": "0" * 64, "kernels": {}}))
    for path in (stale, tmp_path / "missing.json"):
        monkeypatch.setattr(compiled, "MANIFEST", path)
        compiled.aot_manifest.cache_clear()
        assert compiled.aot_manifest() is None
    compiled.aot_manifest.cache_clear()


def test_the_digest_follows_the_kernel_source(tmp_path, monkeypatch) -> None:
    for name in (*compiled.KERNEL_MODULES, "compiled"):
        (tmp_path / f"{name}.py").write_bytes((compiled.PACKAGE_DIR / f"{name}.py").read_bytes())
    monkeypatch.setattr(compiled, "PACKAGE_DIR", tmp_path)
    before = compiled.source_digest()
    with open(tmp_path / "numba_schur.py", "a") as source:
        source.write("\n")
    assert compiled.source_digest() != before


def test_arguments_without_an_export_are_a_clear_error() -> None:
    def add(a, b):
        return a + b

    kernel = compiled.AotKernel(add, [[["<f81Cw", "<f81Cw"], "unused"]])
    kernel._overloads = {("<f81Cw", "<f81Cw"): add}
    assert kernel(np.ones(2), np.ones(2)).tolist() == [2.0, 2.0]
    with pytest.raises(SolverError, match="python -m solver kernels"):
        kernel(np.ones(2, np.float32), np.ones(2))


DEFAULT_SOLVE = """
import json, sys
from solver import SolverOptions, read_bal, solve
summary = solve(read_bal(sys.argv[1]), SolverOptions(max_iterations=5))
print(json.dumps({"cost": summary.final_cost, "linear_solver": summary.linear_solver,
                  "loaded": sorted(m for m in ("numba", "numpy.ma", "scipy")
                                   if m in sys.modules)}))
"""


def test_a_default_solve_of_few_cameras_imports_neither_scipy_nor_numpy_ma(current_build
                                                                           ) -> None:
    # Either would be imported inside the solve's clock: numpy.ma alone costs ~40 ms.
    done = subprocess.run([sys.executable, "-c", DEFAULT_SOLVE, str(DUBROVNIK)], cwd=ROOT,
                          env={**os.environ, "FAISCEAU_KERNELS": "aot"}, check=True,
                          capture_output=True, text=True, timeout=300)
    out = json.loads(done.stdout.strip().splitlines()[-1])
    assert out["linear_solver"] == "dense_schur"
    assert out["loaded"] == []
    assert out["cost"] < 2e4
