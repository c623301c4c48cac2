"""`load_kernels`: a first run on an empty numba cache compiles (the evaluator's kernels in
a helper process), the next process only loads, and a float64 dense_schur load compiles
only its own kernels."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
LOAD = """
import json, sys
import numpy as np
from solver.backends.kernel_load import load_kernels
from solver.backends import numba_camera, numba_schur
load = load_kernels((np.float64,), ("dense_schur",))
print(json.dumps({"compiled": load.compiled, "seconds": load.seconds,
                  "evaluator": len(numba_camera.evaluate_kernel.signatures),
                  "schur_jacobi": len(numba_schur.schur_jacobi.signatures)}))
"""


def _load(cache: Path) -> dict:
    env = {**os.environ, "NUMBA_CACHE_DIR": str(cache), "FAISCEAU_KERNELS": "jit"}
    done = subprocess.run([sys.executable, "-c", LOAD], cwd=ROOT, env=env, check=True,
                          capture_output=True, text=True, timeout=600)
    return json.loads(done.stdout.strip().splitlines()[-1])


def test_cold_load_compiles_then_a_fresh_process_only_loads(tmp_path: Path) -> None:
    cold = _load(tmp_path)
    assert cold["compiled"] >= 12              # Schur and evaluator kernels, counted
    assert cold["evaluator"] == 1              # loaded here after the helper compiled it
    assert cold["schur_jacobi"] == 0           # a pcg-only kernel: not loaded
    assert list(tmp_path.rglob("*evaluate_kernel*.nbc"))
    warm = _load(tmp_path)
    assert warm["compiled"] == 0 and warm["evaluator"] == 1
    assert warm["seconds"] < cold["seconds"]
