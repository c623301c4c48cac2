"""The Schur step solvers (`cholmod`, `pcg`) against a direct sparse solve of the full
damped normal equations (J^T J + D^2) d = -J^T r."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import scipy.sparse as sp
import scipy.sparse.linalg as sla

from solver.jacobian import BAJacobian
from solver.linear.base import PerSolveOptions
from solver.linear.cholmod import CholmodSchurSolver
from solver.linear.pcg import ImplicitSchurPCGSolver
from solver.linear.schur import SchurStep, SchurStructure, batched_cholesky_inverse
from solver.options import SolverOptions

DATA = Path(__file__).parent / "data"
LADYBUG = DATA / "ladybug-problem-49-7776-pre.txt.bz2"


def random_indices(num_cameras: int, num_points: int, rng: np.random.Generator,
                   max_views: int = 5) -> tuple[np.ndarray, np.ndarray]:
    """Every camera and point observed; some points by one camera only; shuffled order."""
    views = rng.integers(1, min(max_views, num_cameras) + 1, num_points)
    views[: num_points // 5] = 1
    ci = np.concatenate([rng.choice(num_cameras, v, replace=False) for v in views])
    pi = np.repeat(np.arange(num_points), views)
    unseen = np.setdiff1d(np.arange(num_cameras), ci)
    ci = np.concatenate([ci, unseen])
    pi = np.concatenate([pi, rng.integers(0, num_points, len(unseen))])
    order = rng.permutation(len(ci))
    return ci[order], pi[order]


def random_jacobian(num_cameras: int, num_points: int, seed: int = 0,
                    dtype: type = np.float64) -> BAJacobian:
    rng = np.random.default_rng(seed)
    ci, pi = random_indices(num_cameras, num_points, rng)
    n = len(ci)
    return BAJacobian(rng.standard_normal((n, 2, 9)).astype(dtype),
                      rng.standard_normal((n, 2, 3)).astype(dtype), ci, pi, num_cameras,
                      num_points)


def damping(jac: BAJacobian, seed: int = 1) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    residual = rng.standard_normal(jac.shape[0]).astype(jac.dtype)
    diagonal = rng.uniform(0.1, 1.0, jac.shape[1]).astype(jac.dtype)
    return residual, diagonal


def direct_step(jac: BAJacobian, residual: np.ndarray, diagonal: np.ndarray) -> np.ndarray:
    a = jac.to_sparse().astype(np.float64)
    d = diagonal.astype(np.float64)
    h = (a.T @ a + sp.diags(d * d)).tocsc()
    return sla.spsolve(h, -(a.T @ residual.astype(np.float64)))


def reduced_system(jac: BAJacobian, diagonal: np.ndarray, residual: np.ndarray
                   ) -> tuple[np.ndarray, np.ndarray]:
    """(S, b) of the camera system, formed densely from the full matrix (small problems)."""
    a = jac.to_sparse().toarray()
    h = a.T @ a + np.diag(diagonal.astype(np.float64) ** 2)
    g = a.T @ residual
    nc = 9 * jac.num_cameras
    hpp_inv = np.linalg.inv(h[nc:, nc:])
    s = h[:nc, :nc] - h[:nc, nc:] @ hpp_inv @ h[nc:, :nc]
    b = -g[:nc] + h[:nc, nc:] @ hpp_inv @ g[nc:]
    return s, b


def make(cls: type, jac: BAJacobian, **options: object) -> object:
    """A step solver on the numpy path unless `cpu_kernels` says otherwise: these tests
    check the reference; tests/test_numba_schur.py checks the compiled path against it."""
    options.setdefault("cpu_kernels", "numpy")
    return cls(jac.camera_index, jac.point_index, jac.num_cameras, jac.num_points,
               SolverOptions(**options))


def relative_error(x: np.ndarray, ref: np.ndarray) -> float:
    return float(np.linalg.norm(x - ref) / np.linalg.norm(ref))


@pytest.fixture(scope="module")
def problem() -> tuple[BAJacobian, np.ndarray, np.ndarray, np.ndarray]:
    jac = random_jacobian(12, 300)
    residual, diagonal = damping(jac)
    return jac, residual, diagonal, direct_step(jac, residual, diagonal)


def test_random_structure_has_single_view_points(problem) -> None:
    jac = problem[0]
    views = np.bincount(jac.point_index, minlength=jac.num_points)
    assert views.min() == 1 and views.max() > 1
    assert np.all(np.bincount(jac.camera_index, minlength=jac.num_cameras) > 0)


@pytest.mark.parametrize("ordering", ["amd", "metis", "nesdis", "colamd", "natural"])
def test_cholmod_matches_direct_solve(problem, ordering: str) -> None:
    jac, residual, diagonal, ref = problem
    solver = make(CholmodSchurSolver, jac, ordering=ordering)
    result = solver.solve(jac, residual, PerSolveOptions(diagonal, 0.1))
    assert result.success and result.iterations == 1
    assert result.step.dtype == np.float64
    assert relative_error(result.step, ref) < 1e-10
    if ordering == "metis":  # the option reaches CHOLMOD: METIS permutes, AMD does not here
        amd = make(CholmodSchurSolver, jac, ordering="amd").factor.P()
        assert not np.array_equal(solver.factor.P(), amd)


def test_pcg_with_tiny_eta_matches_direct_solve(problem) -> None:
    jac, residual, diagonal, ref = problem
    result = make(ImplicitSchurPCGSolver, jac).solve(jac, residual,
                                                     PerSolveOptions(diagonal, 1e-10))
    assert result.success, result.message
    assert 1 < result.iterations <= 9 * jac.num_cameras
    assert relative_error(result.step, ref) < 1e-6


def test_pcg_meets_forcing_criterion(problem) -> None:
    jac, residual, diagonal, _ = problem
    s, b = reduced_system(jac, diagonal, residual)
    solver = make(ImplicitSchurPCGSolver, jac)
    loose = solver.solve(jac, residual, PerSolveOptions(diagonal, 0.1))
    tight = solver.solve(jac, residual, PerSolveOptions(diagonal, 1e-10))
    assert loose.success
    x = loose.step[: 9 * jac.num_cameras]
    assert np.linalg.norm(s @ x - b) <= 0.1 * np.linalg.norm(b)
    assert 1 <= loose.iterations < tight.iterations
    assert loose.message.startswith("converged")


def test_pcg_iteration_cap_and_minimum(problem) -> None:
    jac, residual, diagonal, _ = problem
    capped = make(ImplicitSchurPCGSolver, jac, max_linear_iterations=2)
    result = capped.solve(jac, residual, PerSolveOptions(diagonal, 1e-12))
    assert result.iterations == 2 and "reached 2 iterations" in result.message
    forced = make(ImplicitSchurPCGSolver, jac, min_linear_iterations=6)
    assert forced.solve(jac, residual, PerSolveOptions(diagonal, 0.9)).iterations == 6


def test_back_substitution_gives_the_point_step(problem) -> None:
    """Points of the cholmod step satisfy the point rows of the full system exactly."""
    jac, residual, diagonal, _ = problem
    step = make(CholmodSchurSolver, jac).solve(jac, residual, PerSolveOptions(diagonal, 0.1)).step
    a = jac.to_sparse()
    h = a.T @ a + sp.diags(diagonal**2)
    nc = 9 * jac.num_cameras
    rows = (h @ step + a.T @ residual)[nc:]
    assert np.abs(rows).max() < 1e-10 * np.abs(a.T @ residual).max()


def test_repeated_observation_of_a_point_by_one_camera() -> None:
    jac = random_jacobian(6, 40, seed=3)
    ci = np.concatenate([jac.camera_index, jac.camera_index[:5]])
    pi = np.concatenate([jac.point_index, jac.point_index[:5]])
    rng = np.random.default_rng(4)
    dup = BAJacobian(rng.standard_normal((len(ci), 2, 9)), rng.standard_normal((len(ci), 2, 3)),
                     ci, pi, 6, 40)
    residual, diagonal = damping(dup)
    ref = direct_step(dup, residual, diagonal)
    for cls, tol, eta in ((CholmodSchurSolver, 1e-10, 0.1),
                          (ImplicitSchurPCGSolver, 1e-6, 1e-12)):
        result = make(cls, dup).solve(dup, residual, PerSolveOptions(diagonal, eta))
        assert relative_error(result.step, ref) < tol, cls.name


@pytest.mark.parametrize("cls", [CholmodSchurSolver, ImplicitSchurPCGSolver])
def test_float32_runs_in_float32(cls: type) -> None:
    jac64 = random_jacobian(8, 150, seed=5)
    residual, diagonal = damping(jac64)
    ref = direct_step(jac64, residual, diagonal)
    jac = BAJacobian(jac64.camera_blocks.astype(np.float32),
                     jac64.point_blocks.astype(np.float32), jac64.camera_index,
                     jac64.point_index, 8, 150)
    result = make(cls, jac, precision="float32").solve(
        jac, residual.astype(np.float32), PerSolveOptions(diagonal.astype(np.float32), 1e-6))
    assert result.success
    assert result.step.dtype == np.float32
    assert relative_error(result.step.astype(np.float64), ref) < 1e-3


@pytest.mark.parametrize("cls", [CholmodSchurSolver, ImplicitSchurPCGSolver])
def test_singular_camera_block_is_a_failed_step(cls: type) -> None:
    """A camera with zero Jacobian and zero damping: S is not positive definite."""
    jac = random_jacobian(5, 60, seed=6)
    jac.camera_blocks[jac.camera_index == 2] = 0.0
    residual, diagonal = damping(jac)
    diagonal[18:27] = 0.0
    result = make(cls, jac).solve(jac, residual, PerSolveOptions(diagonal, 0.1))
    assert not result.success
    assert "not positive definite" in result.message


@pytest.mark.parametrize("cls", [CholmodSchurSolver, ImplicitSchurPCGSolver])
def test_singular_point_block_is_a_failed_step(cls: type) -> None:
    jac = random_jacobian(5, 60, seed=7)
    jac.point_blocks[jac.point_index == 3] = 0.0
    residual, diagonal = damping(jac)
    diagonal[45 + 9:45 + 12] = 0.0
    result = make(cls, jac).solve(jac, residual, PerSolveOptions(diagonal, 0.1))
    assert not result.success
    assert result.message == "1 point blocks of J^T J + D^2 are not positive definite"


def test_batched_cholesky_inverse_matches_numpy() -> None:
    rng = np.random.default_rng(8)
    m = rng.standard_normal((50, 3, 3))
    v = m @ m.transpose(0, 2, 1) + 0.1 * np.eye(3)
    linv, ok = batched_cholesky_inverse(v)
    assert ok.all()
    assert np.allclose(linv.transpose(0, 2, 1) @ linv, np.linalg.inv(v), rtol=1e-9, atol=1e-9)
    v[4, 0, 0] = -1.0
    assert list(np.flatnonzero(~batched_cholesky_inverse(v)[1])) == [4]


def test_batched_cholesky_inverse_of_float32_blocks_is_float64_accurate() -> None:
    """cond(V) 1e6: float32 arithmetic would be ~0.1 off; the float64 result is not."""
    rng = np.random.default_rng(10)
    q = np.linalg.qr(rng.standard_normal((40, 3, 3)))[0]
    v = ((q * np.array([1.0, 1e-3, 1e-6])) @ q.transpose(0, 2, 1)).astype(np.float32)
    linv, ok = batched_cholesky_inverse(v)
    assert ok.all() and linv.dtype == np.float64
    exact = np.linalg.inv(v.astype(np.float64))
    assert relative_error(linv.transpose(0, 2, 1) @ linv, exact) < 1e-8


def cast(jac: BAJacobian, dtype: type) -> BAJacobian:
    return BAJacobian(jac.camera_blocks.astype(dtype), jac.point_blocks.astype(dtype),
                      jac.camera_index, jac.point_index, jac.num_cameras, jac.num_points)


def test_float32_step_is_the_rounded_float64_elimination(ladybug) -> None:
    """On Ladybug in float32, L_p^-1, L_p^-1 g_p and b = -g_c + W V^-1 g_p are the float64
    elimination of the same float32 inputs, rounded: within 1e-7, where float32 arithmetic
    is 1.1e-4 off for L_p^-1 (cond(V_p)) and 9e-6 for b (it cancels). Zt, formed in
    float32 from the rounded L_p^-1, within 1e-6 (float32 arithmetic throughout: 8e-6)."""
    jac, residual, diagonal, _ = ladybug
    jac32, r32, d32 = cast(jac, np.float32), residual.astype(np.float32), diagonal.astype(
        np.float32)
    structure = SchurStructure(jac.camera_index, jac.point_index, jac.num_cameras,
                               jac.num_points, pairs=False)
    single = SchurStep(structure, jac32, r32, d32)
    double = SchurStep(structure, cast(jac32, np.float64), r32.astype(np.float64),
                       d32.astype(np.float64))
    assert single.points_ok
    for name in ("point_inverse", "scaled_gp", "rhs", "zt"):
        value, ref = getattr(single, name), getattr(double, name)
        assert value.dtype == np.float32, name
        assert relative_error(value.astype(np.float64), ref) < (
            1e-6 if name == "zt" else 1e-7), name


def test_float32_step_from_float64_blocks(ladybug) -> None:
    """A float32 step of the float64 Jacobian (`mixed` pcg, no float32 copy of J): L_p^-1,
    L_p^-1 g_p and b are the float64 step's, rounded (exactly); U + D^2 within float32
    rounding of it; Zt within 1e-6, as for float32 inputs. The step of the rounded blocks
    (what a float32 copy of J gave) is within 2e-6 of it (6e-7 measured), and S x agrees
    to float32 products (FLOAT32_BOUNDS in test_opencl)."""
    jac, residual, diagonal, _ = ladybug
    structure = SchurStructure(jac.camera_index, jac.point_index, jac.num_cameras,
                               jac.num_points, pairs=False)
    double = SchurStep(structure, jac, residual, diagonal)
    reference = {name: getattr(double, name).copy()
                 for name in ("point_inverse", "scaled_gp", "rhs", "zt")}
    reference["camera_hessian"] = double.camera_hessian()
    mixed = SchurStep(structure, jac, residual, diagonal, np.float32)
    single = SchurStep(SchurStructure(jac.camera_index, jac.point_index, jac.num_cameras,
                                      jac.num_points, pairs=False),
                       cast(jac, np.float32), residual.astype(np.float32),
                       diagonal.astype(np.float32))
    assert mixed.points_ok and mixed.dtype == np.float32
    values = {name: getattr(mixed, name) for name in ("point_inverse", "scaled_gp", "rhs",
                                                      "zt")}
    values["camera_hessian"] = mixed.camera_hessian()
    for name in ("point_inverse", "scaled_gp", "rhs"):
        assert values[name].dtype == np.float32, name
        assert np.array_equal(values[name], reference[name].astype(np.float32)), name
    assert relative_error(values["zt"].astype(np.float64), reference["zt"]) < 1e-6
    assert relative_error(values["camera_hessian"].astype(np.float64),
                          reference["camera_hessian"]) < 1e-7
    single_values = {name: getattr(single, name) for name in values if name != "camera_hessian"}
    single_values["camera_hessian"] = single.camera_hessian()
    for name, value in values.items():
        assert relative_error(value.astype(np.float64),
                              single_values[name].astype(np.float64)) < 2e-6, name
    x = np.random.default_rng(5).standard_normal(9 * jac.num_cameras).astype(np.float32)
    product = mixed.reduced_operator(values["camera_hessian"]).matvec(x)
    assert product.dtype == np.float32
    assert relative_error(product.astype(np.float64), single.reduced_operator(
        single_values["camera_hessian"]).matvec(x).astype(np.float64)) < 2e-5


def test_structure_pattern_counts() -> None:
    """Two cameras sharing one point: blocks (0,0), (1,1), (1,0); pairs 3; 1 pair only
    on the diagonal-only structure per observation."""
    ci, pi = np.array([0, 1, 1]), np.array([0, 0, 1])
    full = SchurStructure(ci, pi, 2, 2)
    assert full.num_blocks == 3
    assert sorted(zip(full.block_rows.tolist(), full.block_cols.tolist(), strict=True)) == [
        (0, 0), (1, 0), (1, 1)]
    assert full.schur_pairs.num_pairs == 4
    assert SchurStructure(ci, pi, 2, 2, pairs=False).schur_pairs.num_pairs == 3


def test_bad_indices_are_rejected() -> None:
    with pytest.raises(ValueError, match="camera index out of range"):
        SchurStructure(np.array([0, 3]), np.array([0, 1]), 3, 2)


def test_unknown_ordering_gives_a_clear_error() -> None:
    from solver.errors import LinearSolverError
    from solver.linear import cholmod

    jac = random_jacobian(3, 10, seed=9)
    options = SolverOptions().model_copy(update={"ordering": "bogus"})
    with pytest.raises(LinearSolverError, match="ordering 'bogus' is not supported"):
        cholmod.CholmodSchurSolver(jac.camera_index, jac.point_index, 3, 10, options)


@pytest.fixture(scope="module")
def ladybug() -> tuple[BAJacobian, np.ndarray, np.ndarray, np.ndarray]:
    camera = pytest.importorskip("solver.camera")
    bal = pytest.importorskip("solver.bal")
    problem = bal.read_bal(LADYBUG)
    r, jc, jp = camera.residuals_and_jacobian(problem.cameras, problem.points,
                                              problem.camera_index, problem.point_index,
                                              problem.observations)
    jac = BAJacobian(jc, jp, problem.camera_index, problem.point_index, problem.num_cameras,
                     problem.num_points)
    jac.scale_columns(1.0 / (1.0 + np.sqrt(jac.column_norms_sq())))
    diagonal = np.sqrt(np.clip(jac.column_norms_sq() / 1e4, 1e-6, 1e32))
    residual = r.ravel()
    return jac, residual, diagonal, direct_step(jac, residual, diagonal)


def test_cholmod_on_ladybug(ladybug) -> None:
    jac, residual, diagonal, ref = ladybug
    result = make(CholmodSchurSolver, jac).solve(jac, residual, PerSolveOptions(diagonal, 0.1))
    assert result.success
    assert relative_error(result.step, ref) < 1e-8


def test_pcg_on_ladybug(ladybug) -> None:
    jac, residual, diagonal, ref = ladybug
    result = make(ImplicitSchurPCGSolver, jac).solve(jac, residual,
                                                     PerSolveOptions(diagonal, 1e-10))
    assert result.success, result.message
    assert relative_error(result.step, ref) < 1e-6


@pytest.mark.parametrize("threads", [1, 3])
def test_chunking_does_not_change_the_step(problem, monkeypatch, threads: int) -> None:
    """Many small pair chunks and observation chunks give the same S and right-hand side,
    also when runs of chunks are eliminated by several threads."""
    from solver.linear import schur

    jac, residual, diagonal, _ = problem
    args = (jac.camera_index, jac.point_index, jac.num_cameras, jac.num_points)
    whole = schur.SchurStep(schur.SchurStructure(*args), jac, residual, diagonal)
    blocks, rhs = whole.schur_blocks(), whole.rhs.copy()
    monkeypatch.setattr(schur, "OBSERVATION_CHUNK", 64)
    small = schur.SchurStructure(*args, chunk=50, threads=threads)
    assert len(small.observation_chunks) > 5 and len(small.schur_pairs._chunks) > 5
    assert len(small.chunk_parts) == threads
    step = schur.SchurStep(small, jac, residual, diagonal)
    assert np.allclose(step.schur_blocks(), blocks, rtol=1e-12, atol=1e-12)
    assert np.allclose(step.rhs, rhs, rtol=1e-12, atol=1e-12)


def duplicated_jacobian(dtype: type = np.float64) -> BAJacobian:
    """A random Jacobian where five observations are repeated (a camera sees a point twice)."""
    jac = random_jacobian(6, 40, seed=3)
    ci = np.concatenate([jac.camera_index, jac.camera_index[:5]])
    pi = np.concatenate([jac.point_index, jac.point_index[:5]])
    rng = np.random.default_rng(4)
    return BAJacobian(rng.standard_normal((len(ci), 2, 9)).astype(dtype),
                      rng.standard_normal((len(ci), 2, 3)).astype(dtype), ci, pi, 6, 40)


@pytest.mark.parametrize(("layout", "threads"), [("CameraMajorZ", 1), ("CameraMajorZ", 3),
                                                 ("BlockSparseZ", 1)])
@pytest.mark.parametrize("duplicates", [False, True])
def test_implicit_schur_products_match_the_dense_reduced_system(layout, threads, duplicates,
                                                                monkeypatch) -> None:
    """S x, Zc y and the diagonal blocks of S from either product layout against S formed
    densely from the full matrix, with and without a camera seeing a point twice, and with
    the camera-major loops split over threads."""
    from solver.linear import schur

    monkeypatch.setattr(schur, "CAMERA_MAJOR_MIN_OBSERVATIONS",
                        0 if layout == "CameraMajorZ" else 10**9)
    jac = duplicated_jacobian() if duplicates else random_jacobian(7, 200, seed=11)
    residual, diagonal = damping(jac)
    dense, _ = reduced_system(jac, diagonal, residual)
    structure = schur.SchurStructure(jac.camera_index, jac.point_index, jac.num_cameras,
                                     jac.num_points, pairs=False, threads=threads)
    assert len(structure.camera_parts) == threads
    step = schur.SchurStep(structure, jac, residual, diagonal)
    operator = step.reduced_operator(step.camera_hessian())
    assert type(operator.z).__name__ == layout
    x = np.random.default_rng(2).standard_normal(dense.shape[0])
    assert relative_error(operator.matvec(x), dense @ x) < 1e-12
    blocks = operator.diagonal_blocks().reshape(-1, 9, 9)
    for c, block in enumerate(blocks):
        assert np.allclose(block, dense[9 * c:9 * c + 9, 9 * c:9 * c + 9], rtol=1e-12,
                           atol=1e-12)
    # The pair lists are built only where a product layout needs them.
    assert ("schur_pairs" in vars(structure)) == (layout == "BlockSparseZ" or duplicates)
    assert ("camera_pairs" in vars(structure)) == (layout == "BlockSparseZ")
    # Zc y = sum over observations of Zt_k^T y[point k]: the transpose of Zp.
    y = np.random.default_rng(3).standard_normal(3 * jac.num_points)
    zp = step.zp.toarray()
    assert relative_error(operator.camera_sums(y), zp.T @ y) < 1e-12
    assert relative_error(operator.point_sums(x), zp @ x) < 1e-12
    # The back-substitution through the operator's point sums is the BSR one.
    assert relative_error(step.back_substitute(x, operator), step.back_substitute(x)) < 1e-12
    # A float32 step of the float64 blocks: U + D^2 rounded (cast while gathered).
    single = schur.SchurStep(structure, jac, residual, diagonal, np.float32)
    hessian = single.camera_hessian()
    assert hessian.dtype == np.float32
    assert relative_error(hessian.astype(np.float64), step.camera_hessian()) < 1e-6


def test_pcg_steps_agree_across_product_layouts(ladybug, monkeypatch) -> None:
    """The same pcg step (to rounding) from the camera-major and the BSR products."""
    from solver.linear import schur

    jac, residual, diagonal, ref = ladybug
    steps = {}
    for layout, threshold in (("camera-major", 0), ("bsr", 10**9)):
        monkeypatch.setattr(schur, "CAMERA_MAJOR_MIN_OBSERVATIONS", threshold)
        result = make(ImplicitSchurPCGSolver, jac).solve(jac, residual,
                                                         PerSolveOptions(diagonal, 1e-10))
        assert result.success, result.message
        steps[layout] = result.step
    assert relative_error(steps["camera-major"], steps["bsr"]) < 1e-8
    assert relative_error(steps["camera-major"], ref) < 1e-6


@pytest.mark.parametrize("threads", [1, 3])
@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_chunked_jacobian_products_match_the_assembled_matrix(dtype, threads) -> None:
    """BAJacobian's chunked J x, J^T r, column norms and column scaling against its sparse
    matrix, with chunks smaller than the problem and unsorted observations, the chunks
    run by one thread or by three."""
    from solver.jacobian import ObservationGrouping

    base = random_jacobian(7, 300, seed=6, dtype=dtype)
    grouping = ObservationGrouping(base.camera_index, base.point_index, 7, 300, chunk=37,
                                   threads=threads)
    assert len(grouping.bounds) > 10 and len(grouping.parts) == threads
    jac = BAJacobian(base.camera_blocks.copy(), base.point_blocks.copy(), base.camera_index,
                     base.point_index, 7, 300, grouping)
    a = jac.to_sparse().toarray().astype(np.float64)
    rng = np.random.default_rng(7)
    x, r = rng.standard_normal(a.shape[1]), rng.standard_normal(a.shape[0])
    tol = 1e-13 if dtype == np.float64 else 1e-5
    assert jac.matvec(x.astype(dtype)).dtype == dtype
    assert relative_error(jac.matvec(x.astype(dtype)), a @ x) < tol
    assert relative_error(jac.rmatvec(r.astype(dtype)), a.T @ r) < tol
    assert relative_error(jac.column_norms_sq(), (a * a).sum(axis=0)) < tol
    s = rng.uniform(0.5, 2.0, a.shape[1])
    jac.scale_columns(s)
    assert relative_error(jac.to_sparse().toarray(), a * s.astype(dtype)) < tol


@pytest.mark.parametrize("precision", ["float64", "mixed"])
def test_pcg_stops_at_the_deadline_with_its_iterate(ladybug, precision: str) -> None:
    """A deadline already passed: CG stops after its first iteration (a usable step that
    lowers the LM model), and says why; without one it runs on."""
    import time

    from solver.linear.mixed_pcg import MixedImplicitSchurPCGSolver

    jac, residual, diagonal, ref = ladybug
    cls = MixedImplicitSchurPCGSolver if precision == "mixed" else ImplicitSchurPCGSolver
    solver = make(cls, jac, max_linear_iterations=1000)
    stopped = solver.solve(jac, residual,
                           PerSolveOptions(diagonal, 1e-12, deadline=time.perf_counter()))
    assert stopped.success and stopped.iterations == 1
    assert "time limit" in stopped.message
    g = jac.rmatvec(residual)
    jd = jac.matvec(stopped.step)
    model = -(g @ stopped.step) - 0.5 * (jd @ jd + np.sum((diagonal * stopped.step) ** 2))
    assert model > 0
    free = solver.solve(jac, residual,
                        PerSolveOptions(diagonal, 1e-12, deadline=time.perf_counter() + 3600))
    assert free.iterations > 10 and "time limit" not in free.message


def test_camera_groups_bound_the_padding() -> None:
    """Runs of sorted observation counts, each count within the waste of its run's first,
    every camera in exactly one run, width the run's largest count."""
    from solver.linear.schur import camera_groups

    counts = np.sort(np.array([0, 0, 3, 100, 101, 104, 106, 200, 205, 1000]))
    groups = camera_groups(counts, 0.05)
    assert [(a, b) for a, b, _ in groups] == [(0, 2), (2, 3), (3, 6), (6, 7), (7, 9), (9, 10)]
    for a, b, width in groups:
        assert width == counts[b - 1] and width <= max(counts[a], 1) * 1.05
    assert camera_groups(np.array([], dtype=np.intp), 0.05) == []


def test_camera_major_products_pad_cameras_of_different_sizes(monkeypatch) -> None:
    """Cameras of very different observation counts land in several padded groups, split
    into parts over threads, and the products still match the BSR ones."""
    from solver.linear import schur

    monkeypatch.setattr(schur, "CAMERA_MAJOR_MIN_OBSERVATIONS", 0)
    jac = random_jacobian(9, 300, seed=5)
    keep = (jac.camera_index != 4) | (np.arange(len(jac.camera_index)) % 3 == 0)
    jac = BAJacobian(jac.camera_blocks[keep], jac.point_blocks[keep], jac.camera_index[keep],
                     jac.point_index[keep], 9, 300)
    residual, diagonal = damping(jac)
    structure = schur.SchurStructure(jac.camera_index, jac.point_index, 9, 300, pairs=False,
                                     threads=2)
    step = schur.SchurStep(structure, jac, residual, diagonal)
    z = step.reduced_operator(step.camera_hessian()).z
    assert isinstance(z, schur.CameraMajorZ) and len(z.groups) > 1
    assert len(z.row_points) > structure.num_observations  # some padding
    bsr = schur.BlockSparseZ(structure, np.float64)
    bsr.load(step)
    x = np.random.default_rng(6).standard_normal(9 * 9)
    y = np.random.default_rng(7).standard_normal(3 * 300)
    assert relative_error(z.point_sums(x), bsr.point_sums(x)) < 1e-12
    assert relative_error(z.camera_sums(y), bsr.camera_sums(y)) < 1e-12
