"""Selected inversion of a CHOLMOD factor (solver.backends.numba_inverse) against the
dense inverse, and the covariance it serves against the solve-based reference."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp
from sksparse.cholmod import cholesky

import solver
import solver.covariance as covariance_module
from solver.backends.numba_inverse import selected_inverse, supernodes
from solver.bal import BALProblem
from solver.bundle import with_covariance
from solver.synthetic import make_synthetic


def _spd(n: int, density: float, seed: int) -> sp.csc_matrix:
    a = sp.random(n, n, density=density, random_state=seed)
    return (a @ a.T + sp.eye(n)).tocsc()


def _factor_arrays(matrix: sp.csc_matrix, mode: str):
    factor = cholesky(matrix, mode=mode, ordering_method="amd")
    ld = factor.LD().tocsc()
    ld.sort_indices()
    return factor, ld.indptr.astype(np.int64), ld.indices.astype(np.int64), ld.data.copy()


@pytest.mark.parametrize("width", [1, 4, 32])
@pytest.mark.parametrize("mode", ["supernodal", "simplicial"])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_entries_on_the_factors_pattern_equal_the_dense_inverse(mode: str, seed: int,
                                                               width: int) -> None:
    matrix = _spd(200, 0.02, seed)
    factor, indptr, indices, ld = _factor_arrays(matrix, mode)
    z = np.empty(len(ld))
    assert selected_inverse(indptr, indices, ld, z, width) == -1
    p = factor.P()
    dense = np.linalg.inv(matrix.toarray())[np.ix_(p, p)]
    columns = np.repeat(np.arange(200), np.diff(indptr))
    expected = dense[indices, columns]
    assert np.abs(z - expected).max() <= 1e-12 * np.abs(dense).max()
    # The factor's pattern holds the matrix's own (permuted) entries and every diagonal.
    assert len(z) > matrix.nnz // 2


def test_camera_blocks_run_as_supernodes_and_equal_the_dense_inverse() -> None:
    """A matrix of 9x9 blocks (an S's shape): its factor's columns come in runs sharing one
    pattern, which the kernel takes together (up to the width asked), with the same entries
    as column by column and as the dense inverse."""
    rng = np.random.default_rng(4)
    blocks = sp.random(40, 40, density=0.06, random_state=5)
    pattern = sp.kron(blocks + blocks.T + sp.eye(40), np.ones((9, 9))).tocsc()
    values = pattern.copy()
    values.data = rng.standard_normal(values.nnz)
    matrix = (values @ values.T + 30 * sp.eye(360)).tocsc()
    factor, indptr, indices, ld = _factor_arrays(matrix, "supernodal")
    widths = np.diff(supernodes(indptr, indices, 32))
    assert widths.max() > 9 and widths.sum() == 360
    assert np.diff(supernodes(indptr, indices, 1)).max() == 1
    p = factor.P()
    dense = np.linalg.inv(matrix.toarray())[np.ix_(p, p)]
    expected = dense[indices, np.repeat(np.arange(360), np.diff(indptr))]
    for width in (1, 9, 32):
        z = np.empty(len(ld))
        assert selected_inverse(indptr, indices, ld, z, width) == -1
        assert np.abs(z - expected).max() <= 1e-12 * np.abs(dense).max()


def test_a_pattern_that_is_not_closed_is_declined() -> None:
    """A column whose rows name an entry missing from the pattern: the kernel returns that
    column (the covariance then forms S^-1 by solves)."""
    # 3x3, column 0 has rows 1 and 2, column 1 lacks row 2: not a Cholesky pattern.
    indptr = np.array([0, 3, 4, 5], dtype=np.int64)
    indices = np.array([0, 1, 2, 1, 2], dtype=np.int64)
    ld = np.array([2.0, 0.1, 0.2, 3.0, 4.0])
    assert selected_inverse(indptr, indices, ld, np.empty(5), 32) == 0


def test_covariance_by_selected_inversion_equals_the_solves(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """60 cameras (above the dense limit): the compiled path's camera and point blocks equal
    the solve-based reference's."""
    calls = []
    original = covariance_module._selected_inverse_blocks
    monkeypatch.setattr(covariance_module, "_selected_inverse_blocks",
                        lambda *a: calls.append(1) or original(*a))
    problem = make_synthetic(60, 3000, observations_per_point=4, seed=3).problem
    options = solver.SolverOptions(fixed_cameras="0,1", max_iterations=5)
    summary = solver.solve(problem, options)
    assert problem.num_cameras > covariance_module.MAX_DENSE_CAMERAS
    results = {}
    for kernels in ("compiled", "numpy"):
        done = with_covariance(summary, problem, options.model_copy(
            update={"cpu_kernels": kernels}))
        results[kernels] = done.covariance
        assert len(calls) == 1  # the compiled run used it, the numpy run did not
        assert done.covariance.method == "schur-cholmod"
    fast, reference = results["compiled"], results["numpy"]
    assert fast.rank == reference.rank
    for name in ("cameras", "points"):
        a, b = getattr(fast, name), getattr(reference, name)
        assert np.abs(a - b).max() <= 1e-9 * np.abs(b).max()
    assert not fast.cameras[:2].any()


def test_compiled_point_sums_equal_numpys(monkeypatch: pytest.MonkeyPatch) -> None:
    """The point blocks' pair sums: the compiled kernel (Zt from the compiled step's
    factors) against the numpy reference on that step's Zt (a 60-camera covariance),
    1e-12; a point seen twice by one camera among them."""
    problem = make_synthetic(60, 3000, observations_per_point=4, seed=5).problem
    twice = BALProblem(problem.cameras, problem.points,
                       np.r_[problem.camera_index, problem.camera_index[0]],
                       np.r_[problem.point_index, problem.point_index[0]],
                       np.r_[problem.observations, problem.observations[:1] + 0.5])
    seen = []
    original = covariance_module._point_inner_compiled

    def both(structure, step, keys, key_block, stored, ends, check, threads):
        fast = original(structure, step, keys, key_block, stored, ends, check, threads)
        seen.append((fast.copy(), covariance_module._point_inner_numpy(
            structure, step.zt, keys, key_block, stored, ends, check)))
        return fast

    monkeypatch.setattr(covariance_module, "_point_inner_compiled", both)
    options = solver.SolverOptions(fixed_cameras="0,1", max_iterations=3, num_threads=2,
                                   cpu_kernels="compiled")
    with_covariance(solver.solve(twice, options), twice, options)
    (fast, reference), = seen
    assert fast is not None and fast.shape == (3000, 3, 3)
    assert np.abs(fast - reference).max() <= 1e-12 * np.abs(reference).max()
