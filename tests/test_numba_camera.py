"""The compiled (numba) CPU kernels against the numpy reference, and their disk cache."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("numba")


from solver.backends import numba_camera  # noqa: E402
from solver.bal import BALProblem, read_bal  # noqa: E402
from solver.evaluator import BundleAdjustmentEvaluator  # noqa: E402
from solver.jacobian import BAJacobian  # noqa: E402
from solver.loss import correct, make_loss  # noqa: E402
from solver.options import SolverOptions  # noqa: E402
from solver.synthetic import make_synthetic  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
LADYBUG = ROOT / "tests" / "data" / "ladybug-problem-49-7776-pre.txt.bz2"
LOSSES = ["trivial", "huber:2", "cauchy:1", "soft_l1:3", "two_gaussian:20:9.21"]


def relative(a: np.ndarray, b: np.ndarray) -> float:
    """max |a - b| / max |b|: the error relative to the array's scale."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return float(np.max(np.abs(a - b)) / max(float(np.max(np.abs(b))), 1e-300))


@pytest.fixture(scope="module")
def ladybug() -> BALProblem:
    return read_bal(LADYBUG)


def synthetic(seed: int = 2, shuffle: bool = True) -> BALProblem:
    """A random problem with outliers; shuffled, its observations are not point-major."""
    problem = make_synthetic(12, 400, outlier_fraction=0.05, seed=seed).problem
    if shuffle:
        order = np.random.default_rng(seed).permutation(problem.num_observations)
        problem = BALProblem(problem.cameras, problem.points, problem.camera_index[order],
                             problem.point_index[order], problem.observations[order])
    return problem


def pair(problem: BALProblem, **options) -> tuple[BundleAdjustmentEvaluator, ...]:
    numpy = BundleAdjustmentEvaluator(problem, SolverOptions(cpu_kernels="numpy", **options))
    compiled = BundleAdjustmentEvaluator(problem, SolverOptions(cpu_kernels="compiled",
                                                                **options))
    assert compiled.compiled and not numpy.compiled
    return numpy, compiled


def errors(problem: BALProblem, x: np.ndarray | None = None, **options) -> dict[str, float]:
    """Every kernel's result against the numpy reference, at x (default x0)."""
    numpy, compiled = pair(problem, **options)
    x = numpy.x0() if x is None else x
    cost_n, r_n, j_n = numpy.linearize(x)
    cost_c, r_c, j_c = compiled.linearize(x)
    assert j_c.kernels is not None and j_n.kernels is None
    v = np.random.default_rng(0).standard_normal(len(x)).astype(x.dtype)
    out = {
        "cost": relative(compiled.cost(x), numpy.cost(x)),
        "linearize cost": relative(cost_c, cost_n),
        "residual": relative(r_c, r_n),
        "camera blocks": relative(j_c.camera_blocks, j_n.camera_blocks),
        "point blocks": relative(j_c.point_blocks, j_n.point_blocks),
        "J x": relative(j_c.matvec(v), j_n.matvec(v)),
        "J^T r": relative(j_c.rmatvec(r_n), j_n.rmatvec(r_n)),
        "column norms": relative(j_c.column_norms_sq(), j_n.column_norms_sq()),
    }
    scale = (1 + np.abs(v)).astype(x.dtype)
    j_c.scale_columns(scale)
    j_n.scale_columns(scale)
    out["scaled blocks"] = max(relative(j_c.camera_blocks, j_n.camera_blocks),
                               relative(j_c.point_blocks, j_n.point_blocks))
    return out


@pytest.mark.parametrize("loss", LOSSES)
@pytest.mark.parametrize("sigma", [1.0, 1.7])
def test_float64_kernels_match_numpy_on_ladybug(ladybug, loss, sigma):
    found = errors(ladybug, loss=loss, observation_sigma_px=sigma)
    assert max(found.values()) <= 1e-12, found


@pytest.mark.parametrize("loss", LOSSES)
def test_float64_kernels_match_numpy_on_random_problems(loss):
    problem = synthetic()
    problem.observation_sigma = np.random.default_rng(4).uniform(0.5, 3.0,
                                                                 problem.num_observations)
    x = BundleAdjustmentEvaluator(problem, SolverOptions()).x0()
    # Away from x0 too, where the robust losses see large residuals.
    for at in (x, x + 1e-3 * np.random.default_rng(5).standard_normal(len(x))):
        found = errors(problem, at, loss=loss)
        assert max(found.values()) <= 1e-12, found


@pytest.mark.parametrize("loss", ["trivial", "huber:2", "cauchy:1"])
def test_float32_kernels_are_as_accurate_as_numpy_float32(ladybug, loss):
    """Both float32 paths against float64: the kernels (float64 arithmetic, float32
    storage) err no more than numpy's float32 does, with a margin."""
    reference = BundleAdjustmentEvaluator(ladybug, SolverOptions(cpu_kernels="numpy",
                                                                  loss=loss))
    numpy, compiled = pair(ladybug, loss=loss, precision="float32")
    x32 = numpy.x0()
    x64 = x32.astype(np.float64)
    cost, r, jac = reference.linearize(x64)
    got = {}
    for name, e in (("numpy", numpy), ("compiled", compiled)):
        c, r32, j32 = e.linearize(x32)
        assert r32.dtype == j32.camera_blocks.dtype == np.float32
        got[name] = [relative(c, cost), relative(e.cost(x32), cost), relative(r32, r),
                     relative(j32.camera_blocks, jac.camera_blocks),
                     relative(j32.point_blocks, jac.point_blocks),
                     relative(j32.rmatvec(r32), jac.rmatvec(r)),
                     relative(j32.column_norms_sq(), jac.column_norms_sq())]
    for mine, theirs in zip(got["compiled"], got["numpy"], strict=True):
        assert mine <= 2 * theirs + 1e-6, got


def test_mixed_dtype_products_run_the_numpy_reference(ladybug):
    """float32 blocks with a float64 vector: numpy's result (no compiled signature)."""
    _, compiled = pair(ladybug, precision="float32")
    _, r, jac = compiled.linearize(compiled.x0())
    plain = BAJacobian(jac.camera_blocks, jac.point_blocks, jac.camera_index,
                       jac.point_index, jac.num_cameras, jac.num_points)
    r64 = r.astype(np.float64)
    got = jac.rmatvec(r64)
    assert got.dtype == np.float64
    np.testing.assert_array_equal(got, plain.rmatvec(r64))


def test_thread_count_does_not_change_the_cost(ladybug):
    one = BundleAdjustmentEvaluator(ladybug, SolverOptions(num_threads=1, loss="huber"))
    two = BundleAdjustmentEvaluator(ladybug, SolverOptions(num_threads=2, loss="huber"))
    x = one.x0()
    assert one.cost(x) == two.cost(x)
    assert one.linearize(x)[0] == two.linearize(x)[0]


def _correct_all(r, jc, jp, s, rho1, rho2):
    """The helpers row by row, called from Python: JIT dispatchers, or the plain functions
    the ahead-of-time build compiled into its kernels."""
    for i in range(r.shape[0]):
        factor, scaling, alpha_sq = numba_camera._corrector(s[i], rho1[i], rho2[i])
        numba_camera._correct_row(r, jc, jp, i, r[i, 0], r[i, 1], factor, scaling, alpha_sq)


@pytest.mark.filterwarnings("ignore:invalid value encountered in sqrt:RuntimeWarning")
def test_corrector_with_positive_curvature_matches_numpy():
    """rho'' > 0 (no built-in loss has it): the alpha term of Ceres' Corrector."""
    rng = np.random.default_rng(7)
    n = 50
    r, jc, jp = rng.standard_normal((n, 2)), rng.standard_normal((n, 2, 9)), \
        rng.standard_normal((n, 2, 3))
    s = np.sum(r * r, axis=1)
    rho1, rho2 = rng.uniform(0.2, 1.0, n), rng.uniform(-0.5, 0.5, n)
    expected = [a.copy() for a in (r, jc, jp)]
    correct(expected[0], (expected[1], expected[2]), s, rho1, rho2)
    _correct_all(r, jc, jp, s, rho1, rho2)
    for got, want in zip((r, jc, jp), expected, strict=True):
        assert relative(got, want) <= 1e-12


def test_loss_parameters_cover_every_loss():
    for spec in LOSSES:
        code, _, _ = numba_camera.loss_parameters(make_loss(spec))
        assert code == numba_camera._LOSS_CODES[spec.split(":")[0]]


# This module's kernels in float64 (the Schur kernels' own warm-up is theirs to test; all
# of them and float32 would only make the cold process slower).
LOAD = """
import json, time
import numpy as np
from numba.core import event
from solver.backends import numba_camera, numba_jacobian
start = time.perf_counter()
with event.install_recorder("numba:compile") as recorder:
    numba_camera.warm_up((np.float64,))
    numba_jacobian.warm_up((np.float64,))
compiled = sum(1 for _, e in recorder.buffer if e.is_start)
print(json.dumps({"seconds": time.perf_counter() - start, "compiled": compiled}))
"""


def _load_in_fresh_process(cache: Path) -> dict:
    env = {**os.environ, "NUMBA_CACHE_DIR": str(cache), "FAISCEAU_KERNELS": "jit"}
    done = subprocess.run([sys.executable, "-c", LOAD], cwd=ROOT, env=env, check=True,
                          capture_output=True, text=True, timeout=600)
    return json.loads(done.stdout.strip().splitlines()[-1])


def test_warm_up_fills_an_empty_cache_and_a_fresh_process_loads_without_compiling(tmp_path):
    cold = _load_in_fresh_process(tmp_path)
    assert cold["compiled"] > 0
    assert any(tmp_path.rglob("*.nbi")) and any(tmp_path.rglob("*.nbc"))
    warm = _load_in_fresh_process(tmp_path)
    assert warm["compiled"] == 0
    assert warm["seconds"] < cold["seconds"]
