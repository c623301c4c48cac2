"""The compiled Schur kernels (`solver.backends.numba_schur` through
`solver.linear.compiled_schur`) against the numpy reference (`solver.linear.schur`): each
quantity, each whole step (dense_schur, cholmod, pcg, mixed pcg) and a whole solve."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("numba")

from solver.bundle import solve  # noqa: E402
from solver.jacobian import BAJacobian  # noqa: E402
from solver.linear.base import PerSolveOptions  # noqa: E402
from solver.linear.cholmod import CholmodSchurSolver, block_pattern  # noqa: E402
from solver.linear.compiled_schur import (  # noqa: E402
    CompiledSchurLayout,
    CompiledSchurStep,
    warm_up_problem,
)
from solver.linear.dense_schur import DenseSchurSolver, dense_positions  # noqa: E402
from solver.linear.mixed_pcg import MixedImplicitSchurPCGSolver  # noqa: E402
from solver.linear.pcg import ImplicitSchurPCGSolver  # noqa: E402
from solver.linear.preconditioners import block_jacobi_inverse  # noqa: E402
from solver.linear.schur import SchurStep, SchurStructure  # noqa: E402
from solver.options import SolverOptions  # noqa: E402
from solver.synthetic import make_synthetic  # noqa: E402

LADYBUG = Path(__file__).parent / "data" / "ladybug-problem-49-7776-pre.txt.bz2"
F64 = 1e-12


def rel(x: np.ndarray, ref: np.ndarray) -> float:
    x, ref = np.asarray(x, np.float64), np.asarray(ref, np.float64)
    return float(np.linalg.norm(x - ref) / np.linalg.norm(ref))


def random_case(num_cameras: int, num_points: int, seed: int, duplicates: bool = False
                ) -> tuple[BAJacobian, np.ndarray, np.ndarray]:
    """Random blocks on a random structure in shuffled observation order (some points seen
    once; with `duplicates`, some seen twice by one camera)."""
    rng = np.random.default_rng(seed)
    views = rng.integers(1, min(5, num_cameras) + 1, num_points)
    ci = np.concatenate([rng.choice(num_cameras, v, replace=False) for v in views])
    pi = np.repeat(np.arange(num_points), views)
    ci = np.concatenate([ci, np.arange(num_cameras)])
    pi = np.concatenate([pi, rng.integers(0, num_points, num_cameras)])
    if duplicates:
        ci, pi = np.r_[ci, ci[:7]], np.r_[pi, pi[:7]]
    order = rng.permutation(len(ci))
    ci, pi = ci[order], pi[order]
    n = len(ci)
    jac = BAJacobian(rng.standard_normal((n, 2, 9)), rng.standard_normal((n, 2, 3)), ci, pi,
                     num_cameras, num_points)
    residual = rng.standard_normal(2 * n)
    diagonal = rng.uniform(0.1, 1.0, jac.shape[1])
    return jac, residual, diagonal


def ladybug_case() -> tuple[BAJacobian, np.ndarray, np.ndarray]:
    """Ladybug's Jacobian at its start, Jacobi-scaled, with the first LM diagonal."""
    from solver.bal import read_bal
    from solver.evaluator import BundleAdjustmentEvaluator

    problem = read_bal(LADYBUG)
    evaluator = BundleAdjustmentEvaluator(problem, SolverOptions(cpu_kernels="numpy"))
    _, residual, jac = evaluator.linearize(evaluator.x0())
    jac.scale_columns(1.0 / (1.0 + np.sqrt(jac.column_norms_sq())))
    diagonal = np.sqrt(np.clip(jac.column_norms_sq() / 1e4, 1e-6, 1e32))
    return jac, residual, diagonal


def synthetic_case() -> tuple[BAJacobian, np.ndarray, np.ndarray]:
    from solver.evaluator import BundleAdjustmentEvaluator

    problem = make_synthetic(20, 400, seed=3).problem
    evaluator = BundleAdjustmentEvaluator(problem, SolverOptions(cpu_kernels="numpy"))
    _, residual, jac = evaluator.linearize(evaluator.x0())
    diagonal = np.sqrt(np.clip(jac.column_norms_sq() / 1e3, 1e-6, 1e32))
    return jac, residual, diagonal


CASES = {
    "random": lambda: random_case(9, 200, 0),
    "duplicates": lambda: random_case(6, 120, 1, duplicates=True),
    "synthetic": synthetic_case,
    "ladybug": ladybug_case,
}


@pytest.fixture(scope="module", params=list(CASES))
def case(request):
    return CASES[request.param]()


def as_dtype(jac: BAJacobian, residual: np.ndarray, diagonal: np.ndarray, dtype: type
             ) -> tuple[BAJacobian, np.ndarray, np.ndarray]:
    cast = BAJacobian(jac.camera_blocks.astype(dtype), jac.point_blocks.astype(dtype),
                      jac.camera_index, jac.point_index, jac.num_cameras, jac.num_points)
    return cast, residual.astype(dtype), diagonal.astype(dtype)


def steps(jac: BAJacobian, residual: np.ndarray, diagonal: np.ndarray, threads: int = 2,
          dtype: type | None = None) -> tuple[SchurStep, CompiledSchurStep]:
    structure = SchurStructure(jac.camera_index, jac.point_index, jac.num_cameras,
                               jac.num_points, threads=threads)
    layout = CompiledSchurLayout(structure, pattern=True)
    return (SchurStep(structure, jac, residual, diagonal, dtype),
            CompiledSchurStep(layout, jac, residual, diagonal, dtype))


@pytest.mark.parametrize("threads", [1, 2])
def test_elimination_matches_numpy(case, threads: int) -> None:
    ref, got = steps(*case, threads=threads)
    assert got.points_ok and ref.points_ok
    assert rel(got.point_inverse, ref.point_inverse) <= F64
    assert rel(got.scaled_gp, ref.scaled_gp) <= F64
    assert rel(got.zt, ref.zt) <= F64
    assert rel(got.rhs, ref.rhs) <= F64
    u = ref.camera_hessian()
    assert rel(got.camera_hessian().reshape(u.shape), u) <= F64


@pytest.mark.parametrize("threads", [1, 2])
def test_reduced_system_storage_matches_numpy(case, threads: int) -> None:
    ref, got = steps(*case, threads=threads)
    st, layout = ref.structure, got.layout
    blocks = ref.schur_blocks()
    n = 9 * st.num_cameras
    dense_ref = np.zeros((n, n))
    dense_ref.ravel()[dense_positions(st).ravel()] = blocks.ravel()
    dense = np.full((n, n), np.nan)
    got.write_dense(dense)
    lower = np.tril(np.ones((n, n), bool))
    assert rel(dense[lower], dense_ref[lower]) <= F64
    # The sparse pattern is the numpy structure's, and so is every value written into it.
    assert np.array_equal(layout.block_rows, st.block_rows)
    assert np.array_equal(layout.block_cols, st.block_cols)
    matrix, gather = block_pattern(st)
    values = np.full(len(matrix.data), np.nan)
    got.write_values(values)
    assert rel(values, blocks.ravel()[gather]) <= F64


def test_implicit_products_match_numpy(case) -> None:
    ref, got = steps(*case)
    op_ref = ref.reduced_operator(ref.camera_hessian())
    op = got.reduced_operator()
    rng = np.random.default_rng(5)
    x = rng.standard_normal(9 * ref.structure.num_cameras)
    y = rng.standard_normal(3 * ref.structure.num_points)
    assert rel(op.matvec(x), op_ref.matvec(x)) <= F64
    assert rel(op.point_sums(x), op_ref.point_sums(x)) <= F64
    assert rel(op.camera_sums(y), op_ref.camera_sums(y)) <= F64
    blocks = op_ref.diagonal_blocks()
    assert rel(op.diagonal_blocks(), blocks) <= F64
    assert rel(op.preconditioner(), block_jacobi_inverse(blocks)) <= 1e-10
    assert rel(got.back_substitute(x), ref.back_substitute(x)) <= F64
    assert rel(got.back_substitute(x, op), ref.back_substitute(x, op_ref)) <= F64


@pytest.mark.parametrize("solver_class,eta", [(DenseSchurSolver, 0.0),
                                              (CholmodSchurSolver, 0.0),
                                              (ImplicitSchurPCGSolver, 0.1),
                                              (ImplicitSchurPCGSolver, 1e-2)])
def test_whole_steps_match_numpy(case, solver_class: type, eta: float) -> None:
    jac, residual, diagonal = case
    results = []
    for kernels in ("numpy", "compiled"):
        solver = solver_class(jac.camera_index, jac.point_index, jac.num_cameras,
                              jac.num_points, SolverOptions(cpu_kernels=kernels))
        results.append(solver.solve(jac, residual, PerSolveOptions(diagonal, eta)))
    ref, got = results
    assert got.success and ref.success, got.message
    assert got.iterations == ref.iterations
    assert rel(got.step, ref.step) <= F64


def test_long_pcg_runs_meet_the_same_tolerance(case) -> None:
    """Over ~200 CG iterations (Ladybug at eta 1e-6) rounding differences grow to ~1e-7 of
    the step, as between any two orders of summation; both iterates meet the tolerance."""
    jac, residual, diagonal = case
    results = [ImplicitSchurPCGSolver(jac.camera_index, jac.point_index, jac.num_cameras,
                                      jac.num_points, SolverOptions(cpu_kernels=kernels)
                                      ).solve(jac, residual, PerSolveOptions(diagonal, 1e-6))
               for kernels in ("numpy", "compiled")]
    assert all(r.success and r.message.startswith("converged") for r in results)
    assert abs(results[1].iterations - results[0].iterations) <= 2
    assert rel(results[1].step, results[0].step) <= 1e-5


@pytest.mark.parametrize("jacobian_dtype", [np.float32, np.float64])
def test_float32_steps_match_numpy(case, jacobian_dtype: type) -> None:
    """float32 steps (of float32 blocks, or float64 blocks rounded: the mixed pcg's)."""
    jac, residual, diagonal = as_dtype(*case, jacobian_dtype)
    ref, got = steps(jac, residual, diagonal, dtype=np.float32)
    for name in ("point_inverse", "scaled_gp", "zt", "rhs"):
        assert getattr(got, name).dtype == np.float32
        assert rel(getattr(got, name), getattr(ref, name)) <= 1e-5, name
    op_ref, op = ref.reduced_operator(ref.camera_hessian()), got.reduced_operator()
    x = np.random.default_rng(2).standard_normal(9 * jac.num_cameras).astype(np.float32)
    assert op.matvec(x).dtype == np.float32
    assert rel(op.matvec(x), op_ref.matvec(x)) <= 1e-4
    assert rel(op.diagonal_blocks(), op_ref.diagonal_blocks()) <= 1e-4
    assert rel(got.back_substitute(x, op), ref.back_substitute(x, op_ref)) <= 1e-4


def test_float32_whole_steps_match_numpy(case) -> None:
    jac, residual, diagonal = as_dtype(*case, np.float32)
    for solver_class in (DenseSchurSolver, CholmodSchurSolver, ImplicitSchurPCGSolver):
        steps_ = [solver_class(jac.camera_index, jac.point_index, jac.num_cameras,
                               jac.num_points, SolverOptions(cpu_kernels=kernels)
                               ).solve(jac, residual, PerSolveOptions(diagonal, 1e-4)).step
                  for kernels in ("numpy", "compiled")]
        assert steps_[1].dtype == np.float32
        assert rel(steps_[1], steps_[0]) <= 1e-3, solver_class.name


def test_mixed_pcg_step_matches_numpy(case) -> None:
    jac, residual, diagonal = case
    results = [MixedImplicitSchurPCGSolver(jac.camera_index, jac.point_index,
                                           jac.num_cameras, jac.num_points,
                                           SolverOptions(cpu_kernels=kernels)
                                           ).solve(jac, residual, PerSolveOptions(diagonal, 1e-6))
               for kernels in ("numpy", "compiled")]
    assert all(r.success and r.message.startswith("converged") for r in results)
    assert results[1].step.dtype == np.float64
    # Both meet the float64 forcing tolerance 1e-6 (Ladybug's S is ill-conditioned, so
    # the steps may differ by more); the LM model decreases agree closely.
    assert rel(results[1].step, results[0].step) <= 1e-3
    assert rel(results[1].model_terms, results[0].model_terms) <= 1e-6


def test_singular_point_block_fails_the_step() -> None:
    jac, residual, diagonal = random_case(5, 40, 4)
    diagonal = diagonal.copy()
    point = int(jac.point_index[0])
    jac.point_blocks[jac.point_index == point] = 0.0
    diagonal[9 * jac.num_cameras + 3 * point:9 * jac.num_cameras + 3 * point + 3] = 0.0
    for solver_class in (DenseSchurSolver, CholmodSchurSolver, ImplicitSchurPCGSolver):
        result = solver_class(jac.camera_index, jac.point_index, jac.num_cameras,
                              jac.num_points, SolverOptions(cpu_kernels="compiled")
                              ).solve(jac, residual, PerSolveOptions(diagonal, 0.1))
        assert not result.success
        assert "1 point blocks" in result.message


def test_singular_camera_block_fails_the_pcg_preconditioner() -> None:
    jac, residual, diagonal = random_case(5, 40, 6)
    diagonal = diagonal.copy()
    jac.camera_blocks[jac.camera_index == 2] = 0.0
    diagonal[18:27] = 0.0
    result = ImplicitSchurPCGSolver(jac.camera_index, jac.point_index, jac.num_cameras,
                                    jac.num_points, SolverOptions(cpu_kernels="compiled")
                                    ).solve(jac, residual, PerSolveOptions(diagonal, 0.1))
    assert not result.success
    assert "preconditioner" in result.message


def test_warm_up_runs_every_kernel() -> None:
    warm_up_problem()


@pytest.mark.parametrize("linear_solver", ["dense_schur", "cholmod", "pcg"])
def test_solve_reaches_the_same_cost(linear_solver: str) -> None:
    problem = make_synthetic(12, 300, seed=2).problem
    costs = [solve(problem, SolverOptions(linear_solver=linear_solver, cpu_kernels=kernels,
                                          max_iterations=15)).final_cost
             for kernels in ("numpy", "compiled")]
    assert abs(costs[1] - costs[0]) <= 1e-10 * costs[0]


def test_ladybug_solve_reaches_the_same_cost() -> None:
    from solver.bal import read_bal

    problem = read_bal(LADYBUG)
    costs = [solve(problem, SolverOptions(cpu_kernels=kernels, max_iterations=10)).final_cost
             for kernels in ("numpy", "compiled")]
    assert abs(costs[1] - costs[0]) <= 1e-10 * costs[0]
