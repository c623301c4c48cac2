"""Fixed parameters (solver.fixed) and the covariance of the result (solver.covariance)."""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np
import pytest

import solver
import solver.covariance as covariance_module
from solver.bal import BALProblem, read_bal, write_bal
from solver.bundle import with_covariance
from solver.camera import residuals
from solver.cli import build_parser, main
from solver.errors import CovarianceStopped, SolverError
from solver.evaluator import BundleAdjustmentEvaluator
from solver.fixed import FixedParameters
from solver.options_cli import options_from_args
from solver.synthetic import make_synthetic

DATA = Path(__file__).parent / "data"
LADYBUG = DATA / "ladybug-problem-49-7776-pre.txt.bz2"
STEP_SOLVERS = ("dense_schur", "cholmod", "pcg", "lsmr")


def ladybug_subset(num_cameras: int = 6, num_points: int = 120) -> BALProblem:
    """A small real problem: Ladybug's first cameras and points seen 3+ times by them."""
    p = read_bal(LADYBUG)
    keep = p.camera_index < num_cameras
    ci, pi, ob = p.camera_index[keep], p.point_index[keep], p.observations[keep]
    points = np.flatnonzero(np.bincount(pi, minlength=p.num_points) >= 3)[:num_points]
    chosen = np.isin(pi, points)
    new = np.full(p.num_points, -1)
    new[points] = np.arange(len(points))
    return BALProblem(p.cameras[:num_cameras].copy(), p.points[points].copy(), ci[chosen],
                      new[pi[chosen]], ob[chosen])


@pytest.fixture(scope="module")
def subset() -> BALProblem:
    return ladybug_subset()


def finite_difference_covariance(problem: BALProblem, cameras: np.ndarray,
                                 points: np.ndarray, free: np.ndarray,
                                 h: float = 1e-6) -> np.ndarray:
    """(J^T J)^-1 over the free parameters (zero elsewhere), J by central differences of
    the whitened residual (sigma 1)."""
    x = np.concatenate([cameras.ravel(), points.ravel()])
    nc = cameras.size

    def r(v: np.ndarray) -> np.ndarray:
        return residuals(v[:nc].reshape(-1, 9), v[nc:].reshape(-1, 3), problem.camera_index,
                         problem.point_index, problem.observations).ravel()

    columns = []
    for i in np.flatnonzero(free):
        step = h * max(1.0, abs(x[i]))
        e = np.zeros_like(x)
        e[i] = step
        columns.append((r(x + e) - r(x - e)) / (2 * step))
    j = np.stack(columns, axis=1)
    full = np.zeros((len(x), len(x)))
    index = np.flatnonzero(free)
    full[np.ix_(index, index)] = np.linalg.inv(j.T @ j)
    return full


def assert_blocks_match(full: np.ndarray, cameras: np.ndarray, points: np.ndarray,
                        tol: float = 1e-3) -> None:
    """Every diagonal block of `full` against the computed ones, relative Frobenius."""
    nc = 9 * len(cameras)
    for c, block in enumerate(cameras):
        expected = full[9 * c:9 * c + 9, 9 * c:9 * c + 9]
        if not expected.any():
            assert not block.any(), f"camera {c} is fixed but has a covariance"
            continue
        err = np.linalg.norm(block - expected) / np.linalg.norm(expected)
        assert err < tol, f"camera {c}: relative error {err:.2e}"
    for p, block in enumerate(points):
        expected = full[nc + 3 * p:nc + 3 * p + 3, nc + 3 * p:nc + 3 * p + 3]
        if not expected.any():
            assert not block.any(), f"point {p} is fixed but has a covariance"
            continue
        err = np.linalg.norm(block - expected) / np.linalg.norm(expected)
        assert err < tol, f"point {p}: relative error {err:.2e}"


# -- fixed parameters -------------------------------------------------------------------


@pytest.mark.parametrize("cpu_kernels", ["numpy", "compiled"])
@pytest.mark.parametrize("linear_solver", STEP_SOLVERS)
def test_fixed_blocks_do_not_move_bit_for_bit(linear_solver: str, cpu_kernels: str,
                                              monkeypatch: pytest.MonkeyPatch) -> None:
    """Each step solver's step is exactly zero on fixed parameters: the solution's copy
    of the input values is switched off, so only the steps keep them in place."""
    monkeypatch.setattr(FixedParameters, "restore", lambda *args: None)
    # Points drawn at random: the solver renumbers them, fixed_points follow.
    problem = make_synthetic(8, 300, observations_per_point=4, seed=3).problem
    options = solver.SolverOptions(linear_solver=linear_solver, cpu_kernels=cpu_kernels,
                                   fixed_cameras="0,1", fixed_points=[3, 7, 250],
                                   refine_extra_params=False, max_iterations=10)
    summary = solver.solve(problem, options)
    assert summary.successful_iterations >= 2
    assert summary.cameras[[0, 1]].tobytes() == problem.cameras[[0, 1]].tobytes()
    assert summary.cameras[:, 7:].tobytes() == problem.cameras[:, 7:].tobytes()
    assert summary.points[[3, 7, 250]].tobytes() == problem.points[[3, 7, 250]].tobytes()
    # The free parameters did move.
    assert np.abs(summary.cameras[2:, :7] - problem.cameras[2:, :7]).max() > 1e-3
    assert np.abs(summary.points[[4, 8]] - problem.points[[4, 8]]).max() > 1e-6


@pytest.mark.parametrize("precision", ["float32", "mixed", "float32-then-float64"])
def test_fixed_values_survive_every_precision(precision: str) -> None:
    problem = make_synthetic(8, 300, observations_per_point=4, seed=5).problem
    summary = solver.solve(problem, solver.SolverOptions(
        precision=precision, fixed_cameras=[2], refine_focal_length=False,
        max_iterations=8, cpu_kernels="numpy"))
    assert summary.cameras[2].tobytes() == problem.cameras[2].tobytes()
    assert summary.cameras[:, 6].tobytes() == problem.cameras[:, 6].tobytes()
    assert summary.final_cost < summary.initial_cost


def test_fixed_parameters_cost_degrees_of_freedom(subset: BALProblem) -> None:
    free = solver.solve(subset, solver.SolverOptions(max_iterations=2))
    fixed = solver.solve(subset, solver.SolverOptions(max_iterations=2, fixed_cameras="0,1",
                                                      fixed_points="5"))
    assert fixed.degrees_of_freedom == free.degrees_of_freedom + 18 + 3


def test_index_out_of_range_names_the_option(subset: BALProblem) -> None:
    with pytest.raises(SolverError, match=r"fixed_cameras: index 6 is out of range: the "
                       r"problem has 6 cameras \(indices 0 to 5\)"):
        solver.solve(subset, solver.SolverOptions(fixed_cameras="1,6"))
    with pytest.raises(SolverError, match="fixed_points: index 120 is out of range"):
        solver.solve(subset, solver.SolverOptions(fixed_points=[120]))


def test_opencl_refuses_fixed_parameters(subset: BALProblem) -> None:
    """Refused before any device is opened: the device's Jacobian never comes back."""
    with pytest.raises(SolverError, match="cannot hold parameters fixed.*device='cpu'"):
        solver.solve(subset, solver.SolverOptions(device="opencl", fixed_cameras="0"))


def test_cli_aliases_and_bad_index(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    args = build_parser().parse_args(["solve", "x.txt", "--fix-cameras", "0,1",
                                      "--fix-points", "3,7", "--no-refine-focal-length"])
    options = options_from_args(args)
    assert options.fixed_cameras == (0, 1) and options.fixed_points == (3, 7)
    assert options.refine_focal_length is False and options.covariance is False
    path = tmp_path / "p.txt"
    write_bal(ladybug_subset(), path)
    assert main(["solve", str(path), "--fix-cameras", "0,6"]) == 2
    assert "fixed_cameras: index 6 is out of range" in capsys.readouterr().err


# -- covariance -------------------------------------------------------------------------


@pytest.mark.parametrize("dense_cameras, kernels", [(200, "auto"), (0, "auto"), (0, "numpy")],
                         ids=["dense-S", "cholmod-S-selected-inverse", "cholmod-S-solves"])
def test_covariance_matches_finite_differences(subset: BALProblem, dense_cameras: int,
                                               kernels: str,
                                               monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(covariance_module, "MAX_DENSE_CAMERAS", dense_cameras)
    # Small batches of block columns: several CHOLMOD solves, each keeping its blocks.
    monkeypatch.setattr(covariance_module, "SOLVE_BATCH_ENTRIES", 54 * 9 * 2)
    summary = solver.solve(subset, solver.SolverOptions(
        fixed_cameras="0,1", covariance=True, max_iterations=30, cpu_kernels=kernels))
    cov = summary.covariance
    assert cov.method == ("schur-dense" if dense_cameras else "schur-cholmod")
    free = np.ones(subset.cameras.size + subset.points.size, dtype=bool)
    free[:18] = False
    full = finite_difference_covariance(subset, summary.cameras, summary.points, free)
    assert cov.cameras.shape == (6, 9, 9) and cov.points.shape == (120, 3, 3)
    assert not cov.cameras[:2].any()
    assert_blocks_match(full, cov.cameras, cov.points)
    assert cov.rank == 4 * 9 + 120 * 3
    assert summary.variance_factor == pytest.approx(
        summary.chi2 / (2 * subset.num_observations - cov.rank))
    assert summary.covariance_info["degrees_of_freedom"] == 2 * subset.num_observations - cov.rank
    std = cov.point_std()
    assert np.allclose(std ** 2, np.diagonal(full[54:, 54:]).reshape(-1, 3), rtol=1e-3)


def test_covariance_npz_from_the_cli(subset: BALProblem, tmp_path: Path) -> None:
    """--covariance FILE.npz, with fixed points and columns: fixed entries are zero, the
    rest matches finite differences, in the file's numbering of points."""
    path, out = tmp_path / "p.txt", tmp_path / "cov.npz"
    write_bal(subset, path)
    solved = tmp_path / "solved.txt"
    assert main(["solve", str(path), "--fix-cameras", "0,1", "--fix-points", "4,90",
                 "--no-refine-extra-params", "--max-iterations", "30",
                 "--covariance", str(out), "--out", str(solved), "--report", "jsonl"]) == 0
    result = read_bal(solved)
    with np.load(io.BytesIO(out.read_bytes())) as npz:
        cameras, points = npz["cameras"], npz["points"]
    free = ~FixedParameters.from_options(solver.SolverOptions(
        fixed_cameras="0,1", fixed_points="4,90", refine_extra_params=False),
        6, 120).parameter_mask
    full = finite_difference_covariance(subset, result.cameras, result.points, free)
    assert not points[[4, 90]].any() and not cameras[:, 7:, :].any()
    assert_blocks_match(full, cameras, points)


@pytest.mark.parametrize("dense_cameras", [200, 0], ids=["dense-S", "cholmod-S"])
@pytest.mark.parametrize("fixed", ["", "0"])
def test_free_gauge_is_refused(subset: BALProblem, fixed: str, dense_cameras: int,
                               monkeypatch: pytest.MonkeyPatch) -> None:
    """No camera fixed (7 free directions) or one (scale still free): refused."""
    monkeypatch.setattr(covariance_module, "MAX_DENSE_CAMERAS", dense_cameras)
    with pytest.raises(SolverError, match=r"rank deficient.*the gauge is free\. Fix "
                       r"cameras, e\.g\. fixed_cameras=0,1.*pseudo-inverse"):
        solver.solve(subset, solver.SolverOptions(fixed_cameras=fixed, covariance=True,
                                                  max_iterations=5))


def test_cli_refusal_keeps_the_solution(subset: BALProblem, tmp_path: Path,
                                        capsys: pytest.CaptureFixture) -> None:
    path, solved = tmp_path / "p.txt", tmp_path / "solved.txt"
    write_bal(subset, path)
    code = main(["solve", str(path), "--max-iterations", "3", "--covariance",
                 str(tmp_path / "c.npz"), "--out", str(solved)])
    assert code == 2
    assert "the gauge is free" in capsys.readouterr().err
    assert solved.exists() and not (tmp_path / "c.npz").exists()


def test_pseudo_inverse_matches_numpy_pinv() -> None:
    """A tiny problem with its whole 7-dof gauge free: the minimum-norm covariance."""
    problem = make_synthetic(3, 12, observations_per_point=3, seed=2).problem
    summary = solver.solve(problem, solver.SolverOptions(
        covariance=True, covariance_gauge="pseudo-inverse", max_iterations=20))
    cov = summary.covariance
    evaluator = BundleAdjustmentEvaluator(problem)
    x = np.concatenate([summary.cameras.ravel(), summary.points.ravel()])
    _, _, jacobian = evaluator.linearize(x)
    j = jacobian.to_sparse().toarray()
    pinv = np.linalg.pinv(j.T @ j, rcond=1e-14, hermitian=True)
    assert cov.method == "pseudo-inverse"
    assert cov.rank == 27 + 36 - 7
    # The kept part's condition number is ~3e9 here (unscaled BAL parameters): two
    # decompositions of it agree to ~eps * 3e9.
    assert cov.reciprocal_condition_number < 1e-14
    for c in range(3):
        block = pinv[9 * c:9 * c + 9, 9 * c:9 * c + 9]
        assert np.linalg.norm(cov.cameras[c] - block) < 1e-4 * np.linalg.norm(block)
    for p in range(12):
        block = pinv[27 + 3 * p:30 + 3 * p, 27 + 3 * p:30 + 3 * p]
        assert np.linalg.norm(cov.points[p] - block) < 1e-4 * np.linalg.norm(block)


def test_pseudo_inverse_size_limit(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(covariance_module, "MAX_PSEUDO_INVERSE_PARAMETERS", 50)
    problem = make_synthetic(3, 12, observations_per_point=3, seed=2).problem
    with pytest.raises(SolverError, match="63 is more than its limit of 50; fix cameras"):
        solver.solve(problem, solver.SolverOptions(
            covariance=True, covariance_gauge="pseudo-inverse", max_iterations=2))


@pytest.mark.parametrize("dense_cameras, kernels, min_parts", [
    (200, "auto", 3), (0, "auto", 3), (0, "numpy", 6)],
    ids=["dense-S", "cholmod-S-selected-inverse", "cholmod-S-solves"])
def test_the_covariance_stops_when_asked_between_its_parts(
        subset: BALProblem, dense_cameras: int, kernels: str, min_parts: int,
        monkeypatch: pytest.MonkeyPatch) -> None:
    """`keep_going` is asked between the parts (every CHOLMOD solve batch among them where
    solves form S^-1); the first False raises CovarianceStopped naming the cancel, and the
    summary is left as it was."""
    monkeypatch.setattr(covariance_module, "MAX_DENSE_CAMERAS", dense_cameras)
    monkeypatch.setattr(covariance_module, "SOLVE_BATCH_ENTRIES", 54 * 9 * 2)
    options = solver.SolverOptions(fixed_cameras="0,1", max_iterations=10,
                                   cpu_kernels=kernels)
    summary = solver.solve(subset, options)
    asked = []

    def count(limit: int):
        asked.clear()
        return lambda: asked.append(1) is None and len(asked) <= limit

    with_covariance(summary, subset, options, keep_going=count(10 ** 6))
    parts = len(asked)
    assert parts >= min_parts
    for limit in (0, parts - 1):
        with pytest.raises(CovarianceStopped,
                           match=r"^the covariance computation was cancelled$") as stopped:
            with_covariance(summary, subset, options, keep_going=count(limit))
        assert stopped.value.cancelled and len(asked) == limit + 1
    assert summary.covariance is None


def test_the_covariance_gets_what_the_solve_left_of_its_wall_time(subset: BALProblem) -> None:
    options = solver.SolverOptions(fixed_cameras="0,1", max_iterations=10)
    summary = solver.solve(subset, options)
    late = options.model_copy(update={"max_wall_time_s": summary.wall_time_s})
    with pytest.raises(CovarianceStopped,
                       match=r"did not finish within max_wall_time_s \(\d") as stopped:
        with_covariance(summary, subset, late)
    assert not stopped.value.cancelled
    assert with_covariance(summary, subset, options).covariance.rank == 4 * 9 + 120 * 3


def test_cli_covariance_past_the_time_limit_keeps_the_solution(
        subset: BALProblem, tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    path, solved, npz = tmp_path / "p.txt", tmp_path / "solved.txt", tmp_path / "c.npz"
    write_bal(subset, path)
    code = main(["solve", str(path), "--fix-cameras", "0,1", "--max-wall-time-s", "1e-9",
                 "--covariance", str(npz), "--out", str(solved)])
    assert code == 2
    assert ("error: the covariance computation did not finish within max_wall_time_s (1e-09 s)"
            in capsys.readouterr().err)
    assert read_bal(solved).num_cameras == 6 and not npz.exists()
