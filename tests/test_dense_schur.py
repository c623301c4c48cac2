"""`dense_schur`: the reduced camera system factored densely, against `cholmod`'s step and a
direct solve; its failures and its place in the `auto` rule."""

from __future__ import annotations

import numpy as np
import pytest
from test_schur import damping, direct_step, make, random_jacobian, relative_error

from solver.errors import LinearSolverError
from solver.jacobian import BAJacobian
from solver.linear import dense_schur, factory
from solver.linear.base import PerSolveOptions
from solver.linear.cholmod import CholmodSchurSolver
from solver.linear.dense_schur import DenseSchurSolver
from solver.options import SolverOptions


@pytest.fixture(scope="module")
def problem() -> tuple[BAJacobian, np.ndarray, np.ndarray]:
    jac = random_jacobian(14, 400, seed=11)
    return (jac, *damping(jac, seed=12))


def test_step_agrees_with_cholmod_and_direct_solve(problem) -> None:
    jac, residual, diagonal = problem
    dense = make(DenseSchurSolver, jac).solve(jac, residual, PerSolveOptions(diagonal, 0.1))
    sparse = make(CholmodSchurSolver, jac).solve(jac, residual, PerSolveOptions(diagonal, 0.1))
    assert dense.success and dense.iterations == 1
    assert dense.step.dtype == np.float64
    assert relative_error(dense.step, sparse.step) < 1e-10
    assert relative_error(dense.step, direct_step(jac, residual, diagonal)) < 1e-10


def test_repeated_steps_reuse_the_dense_buffer(problem) -> None:
    """The factor overwrites S in place: a second step with other damping must not see it."""
    jac, residual, diagonal = problem
    solver = make(DenseSchurSolver, jac)
    solver.solve(jac, residual, PerSolveOptions(diagonal, 0.1))
    other = 3.0 * diagonal
    again = solver.solve(jac, residual, PerSolveOptions(other, 0.1))
    assert relative_error(again.step, direct_step(jac, residual, other)) < 1e-10
    assert set(again.timings) == {"build_s", "factorize", "solve", "back_substitute"}


def test_float32_step_is_float32(problem) -> None:
    jac64, residual, diagonal = problem
    jac = BAJacobian(jac64.camera_blocks.astype(np.float32),
                     jac64.point_blocks.astype(np.float32), jac64.camera_index,
                     jac64.point_index, jac64.num_cameras, jac64.num_points)
    result = make(DenseSchurSolver, jac, precision="float32").solve(
        jac, residual.astype(np.float32), PerSolveOptions(diagonal.astype(np.float32), 0.1))
    assert result.success and result.step.dtype == np.float32
    assert relative_error(result.step.astype(np.float64),
                          direct_step(jac64, residual, diagonal)) < 1e-3


def test_singular_camera_block_is_a_failed_step() -> None:
    jac = random_jacobian(5, 60, seed=6)
    jac.camera_blocks[jac.camera_index == 2] = 0.0
    residual, diagonal = damping(jac)
    diagonal[18:27] = 0.0
    result = make(DenseSchurSolver, jac).solve(jac, residual, PerSolveOptions(diagonal, 0.1))
    assert not result.success
    assert result.message.startswith("S is not positive definite (LAPACK potrf: leading minor")
    assert not result.step.any()


def test_singular_point_block_is_a_failed_step() -> None:
    jac = random_jacobian(5, 60, seed=7)
    jac.point_blocks[jac.point_index == 3] = 0.0
    residual, diagonal = damping(jac)
    diagonal[45 + 9:45 + 12] = 0.0
    result = make(DenseSchurSolver, jac).solve(jac, residual, PerSolveOptions(diagonal, 0.1))
    assert result.message == "1 point blocks of J^T J + D^2 are not positive definite"


def test_too_many_cameras_is_a_clear_error() -> None:
    n = dense_schur.MAX_DENSE_CAMERAS + 1
    with pytest.raises(LinearSolverError, match=f"{n} cameras is more than its limit"):
        DenseSchurSolver(np.arange(n), np.zeros(n, dtype=int), n, 1, SolverOptions())


@pytest.mark.parametrize("cameras,expected", [
    (1, "dense_schur"), (factory.AUTO_DENSE_SCHUR_MAX_CAMERAS, "dense_schur"),
    (factory.AUTO_DENSE_SCHUR_MAX_CAMERAS + 1, "cholmod"),
    (factory.AUTO_CHOLMOD_MAX_CAMERAS, "cholmod"),
    (factory.AUTO_CHOLMOD_MAX_CAMERAS + 1, "pcg"), (None, "dense_qr")])
def test_auto_rule(cameras, expected) -> None:
    assert factory.resolve_name(SolverOptions(), cameras) == expected
    assert factory.resolve_name(SolverOptions(linear_solver="dense_schur"), 10 ** 6) == (
        "dense_schur")


def test_dense_schur_needs_ba_structure() -> None:
    with pytest.raises(ValueError, match="needs a bundle-adjustment problem"):
        factory.make_step_solver(SolverOptions(linear_solver="dense_schur"))


def test_small_factorizations_run_on_one_blas_thread() -> None:
    from solver.linear import blas

    controller = blas.blas_controller()
    if controller is None:
        pytest.skip("threadpoolctl is not installed")
    before = [lib.num_threads for lib in controller.lib_controllers]
    with blas.factorization_blas(blas.SINGLE_THREAD_BLAS_MAX_CAMERAS)():
        assert [lib.num_threads for lib in controller.lib_controllers] == [1] * len(before)
    assert [lib.num_threads for lib in controller.lib_controllers] == before
    large = blas.factorization_blas(blas.SINGLE_THREAD_BLAS_MAX_CAMERAS + 1)()
    with large:
        assert [lib.num_threads for lib in controller.lib_controllers] == before


def _spd_with_garbage_above(n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    a = rng.standard_normal((n, n))
    spd = a @ a.T + n * np.eye(n)
    dense = np.tril(spd)
    dense[np.triu_indices(n, 1)] = rng.standard_normal(n * (n - 1) // 2) * 1e6
    return dense, spd


def test_both_factorizations_read_the_lower_triangle_and_agree() -> None:
    dense, spd = _spd_with_garbage_above(60, seed=3)
    rhs = np.random.default_rng(4).standard_normal(60)
    expected = np.linalg.solve(spd, rhs)
    factor, why = dense_schur.numpy_factor(dense.copy())
    kernel = dense_schur.kernel_solve(factor, rhs)
    factor, why = dense_schur.lapack_factor(dense.copy())
    lapack = dense_schur.lapack_solve(factor, rhs)
    assert why == ""
    assert relative_error(kernel, expected) < 1e-12
    assert relative_error(kernel, lapack) < 1e-13


@pytest.mark.parametrize("factor", [dense_schur.numpy_factor, dense_schur.lapack_factor])
def test_a_matrix_that_is_not_positive_definite_is_named(factor) -> None:
    dense, _ = _spd_with_garbage_above(20, seed=5)
    dense[7, 7] = -1e3
    result, why = factor(dense)
    assert result is None and "not positive definite" in why


def test_compiled_steps_use_numpys_factor_for_few_cameras_and_match_the_numpy_path(
        problem) -> None:
    jac, residual, diagonal = problem
    steps = {}
    for kernels in ("compiled", "numpy"):
        solver = DenseSchurSolver(jac.camera_index, jac.point_index, jac.num_cameras,
                                  jac.num_points, SolverOptions(cpu_kernels=kernels))
        assert (solver._factor is dense_schur.numpy_factor) == (kernels == "compiled")
        steps[kernels] = solver.solve(jac, residual, PerSolveOptions(diagonal, 0.1)).step
    assert relative_error(steps["compiled"], steps["numpy"]) < 1e-12
