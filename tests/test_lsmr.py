"""LSMR and dense-QR step solvers against a direct solve of (J.T J + D^2) d = -J.T r."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp
from scipy.sparse.linalg import spsolve

from solver.jacobian import BAJacobian, MatrixJacobian
from solver.linear.base import PerSolveOptions
from solver.linear.dense_qr import DenseQRSolver
from solver.linear.lsmr import LSMRSolver
from solver.options import SolverOptions


def random_problem(seed=0, m=400, n=120, density=0.03):
    rng = np.random.default_rng(seed)
    j = sp.random(m, n, density=density, random_state=seed, format="csr")
    j = (j @ sp.diags(np.logspace(0, 1, n))).tocsr()
    r = rng.standard_normal(m)
    d = rng.uniform(0.05, 0.5, n)
    return j, r, d


def direct_step(j, r, d):
    h = (j.T @ j + sp.diags(d * d)).tocsc()
    return spsolve(h, -(j.T @ r))


def normal_residual(j, r, d, step):
    """|S ((J.T J + D^2) step + J.T r)| / |S J.T r| with S the Jacobi preconditioner
    1 / sqrt(diag(J.T J + D^2)), the quantity LSMRSolver's forcing term bounds."""
    s = 1 / np.sqrt(np.asarray(j.multiply(j).sum(axis=0)).ravel() + d * d)
    g = j.T @ r
    return np.linalg.norm(s * (j.T @ (j @ step) + d * d * step + g)) / np.linalg.norm(s * g)


@pytest.mark.parametrize("matrix_kind", ["sparse", "dense"])
def test_dense_qr_matches_direct_solve(matrix_kind):
    j, r, d = random_problem()
    matrix = j if matrix_kind == "sparse" else j.toarray()
    result = DenseQRSolver(SolverOptions()).solve(MatrixJacobian(matrix), r,
                                                  PerSolveOptions(d, 0.1))
    assert result.success
    np.testing.assert_allclose(result.step, direct_step(j, r, d), rtol=1e-10, atol=1e-12)


def test_lsmr_tight_eta_matches_direct_solve():
    j, r, d = random_problem(seed=1)
    result = LSMRSolver(SolverOptions(max_linear_iterations=2000)).solve(
        MatrixJacobian(j), r, PerSolveOptions(d, 1e-10))
    assert result.success and result.message == ""
    assert result.iterations > 1
    np.testing.assert_allclose(result.step, direct_step(j, r, d), rtol=1e-7, atol=1e-9)


@pytest.mark.parametrize("eta", [0.1, 1e-2, 1e-4])
def test_lsmr_stops_at_the_forcing_term(eta):
    j, r, d = random_problem(seed=2)
    loose = LSMRSolver(SolverOptions()).solve(MatrixJacobian(j), r, PerSolveOptions(d, eta))
    assert normal_residual(j, r, d, loose.step) <= eta
    tight = LSMRSolver(SolverOptions()).solve(MatrixJacobian(j), r, PerSolveOptions(d, eta / 100))
    assert tight.iterations > loose.iterations


def test_lsmr_respects_the_iteration_cap():
    j, r, d = random_problem(seed=3)
    result = LSMRSolver(SolverOptions(max_linear_iterations=3)).solve(
        MatrixJacobian(j), r, PerSolveOptions(np.full(d.size, 1e-6), 1e-12))
    assert result.iterations == 3
    assert result.success and "after 3 iterations" in result.message


def test_lsmr_and_dense_qr_on_a_bundle_adjustment_jacobian():
    rng = np.random.default_rng(4)
    num_cameras, num_points, num_obs = 4, 30, 100
    cam = rng.integers(0, num_cameras, num_obs)
    pt = np.concatenate([np.arange(num_points), rng.integers(0, num_points, num_obs - num_points)])
    jac = BAJacobian(rng.standard_normal((num_obs, 2, 9)), rng.standard_normal((num_obs, 2, 3)),
                     cam, pt, num_cameras, num_points)
    r = rng.standard_normal(2 * num_obs)
    d = rng.uniform(0.1, 1.0, jac.shape[1])
    exact = direct_step(jac.to_sparse(), r, d)
    qr = DenseQRSolver().solve(jac, r, PerSolveOptions(d, 0.1))
    np.testing.assert_allclose(qr.step, exact, rtol=1e-9, atol=1e-11)
    krylov = LSMRSolver(SolverOptions(max_linear_iterations=5000)).solve(jac, r,
                                                                         PerSolveOptions(d, 1e-11))
    np.testing.assert_allclose(krylov.step, exact, rtol=1e-6, atol=1e-8)


def test_float32_steps_stay_float32():
    j, r, d = random_problem(seed=5)
    j32, r32, d32 = j.astype(np.float32), r.astype(np.float32), d.astype(np.float32)
    exact = direct_step(j, r, d)
    for solver, eta in ((DenseQRSolver(), 0.1), (LSMRSolver(), 1e-6)):
        result = solver.solve(MatrixJacobian(j32), r32, PerSolveOptions(d32, eta))
        assert result.step.dtype == np.float32
        np.testing.assert_allclose(result.step, exact, rtol=1e-3, atol=1e-4)


def test_dense_qr_reports_rank_deficiency():
    j = np.array([[1.0, 0.0], [2.0, 0.0], [3.0, 0.0]])
    result = DenseQRSolver().solve(MatrixJacobian(j), np.ones(3), PerSolveOptions(np.zeros(2), 0.1))
    assert not result.success
    assert "rank deficient" in result.message


def test_lsmr_block_preconditioner_falls_back_on_a_singular_block():
    rng = np.random.default_rng(6)
    num_cameras, num_points, num_obs = 3, 20, 60
    cam = rng.integers(0, 2, num_obs)  # camera 2 is never observed
    pt = np.concatenate([np.arange(num_points), rng.integers(0, num_points, num_obs - num_points)])
    jac = BAJacobian(rng.standard_normal((num_obs, 2, 9)), rng.standard_normal((num_obs, 2, 3)),
                     cam, pt, num_cameras, num_points)
    r = rng.standard_normal(2 * num_obs)
    d = rng.uniform(0.1, 1.0, jac.shape[1])
    d[18:27] = 0.0  # camera 2: zero column block and no damping, its 9x9 block is singular
    result = LSMRSolver(SolverOptions(max_linear_iterations=5000)).solve(jac, r,
                                                                         PerSolveOptions(d, 1e-11))
    assert result.success
    np.testing.assert_array_equal(result.step[18:27], 0.0)
    keep = np.r_[0:18, 27:jac.shape[1]]
    exact = direct_step(jac.to_sparse()[:, keep], r, d[keep])
    np.testing.assert_allclose(result.step[keep], exact, rtol=1e-6, atol=1e-8)
