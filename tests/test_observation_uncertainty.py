"""Per-observation uncertainty: BAL lines with sigma (5 fields) or a 2x2 covariance (7),
the whitening W = L^-1 (Sigma = L L^T) in the numpy and compiled evaluators, and the
value's way through solve, the CLI, the client's BAL writer and the upload check."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import solver.bal
from client.bal import to_bal_bytes
from service.ingest import UploadCheck
from service.problems import Problem
from solver import SolverOptions, solve
from solver.bal import BALFormatError, BALProblem, BALReader, bal_bytes, read_bal, whitening
from solver.camera import residuals
from solver.errors import SolverError
from solver.evaluator import BundleAdjustmentEvaluator
from solver.synthetic import make_synthetic
from worker.settings import Settings

ROOT = Path(__file__).resolve().parents[1]
DUBROVNIK = ROOT / "tests" / "data" / "fixture-gtsam-dubrovnik-3-7-pre.txt.bz2"

# A small file: lines 1 header, 2-5 observations, 6-23 cameras, 24-32 points.
OBS = ["0 0 1.5 2.5", "1 0 -3.0 4.0", "0 1 5.0 6.0", "1 2 7.0 8.0"]
CAMS = [f"{0.01 * i:.2f}" for i in range(9)] + [f"{0.02 * i:.2f}" for i in range(9)]
PTS = ["0.1", "0.2", "-5.0", "0.3", "0.4", "-6.0", "0.5", "0.6", "-7.0"]
SIGMAS = ["0.5", "2", "1e-3", "7.25"]
COVS = ["1 0 1", "4 1.5 2", "0.25 -0.1 0.5", "9 0 16"]


def text(extra: list[str] | None = None, obs: list[str] = OBS) -> bytes:
    lines = obs if extra is None else [f"{o} {e}" for o, e in zip(obs, extra, strict=True)]
    return ("\n".join(["2 3 4", *lines, *CAMS, *PTS]) + "\n").encode()


def random_covariances(n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    a = rng.normal(size=(n, 2, 2))
    cov = a @ a.transpose(0, 2, 1) + 0.3 * np.eye(2)
    cov[:, 1, 0] = cov[:, 0, 1]
    return cov


def with_uncertainty(p: BALProblem, sigma=None, covariance=None) -> BALProblem:
    return BALProblem(p.cameras, p.points, p.camera_index, p.point_index, p.observations,
                      observation_sigma=sigma, observation_covariance=covariance)


@pytest.fixture(scope="module")
def dubrovnik() -> BALProblem:
    return read_bal(DUBROVNIK)


# ------------------------------------------------------------------ reading and writing


def test_five_and_seven_field_lines_are_read() -> None:
    plain = read_bal(text())
    sigma = read_bal(text(SIGMAS))
    cov = read_bal(text(COVS))
    assert plain.observation_sigma is None and plain.observation_covariance is None
    assert sigma.observation_sigma.tolist() == [0.5, 2.0, 1e-3, 7.25]
    assert sigma.observation_covariance is None and cov.observation_sigma is None
    assert cov.observation_covariance.shape == (4, 2, 2)
    assert cov.observation_covariance[1].tolist() == [[4.0, 1.5], [1.5, 2.0]]
    for p in (sigma, cov):
        assert np.array_equal(p.observations, plain.observations)
        assert np.array_equal(p.cameras, plain.cameras)
        assert np.array_equal(p.points, plain.points)
    assert (plain.observation_width, sigma.observation_width, cov.observation_width) == (4, 5, 7)
    assert [p.info()["observation_uncertainty"] for p in (plain, sigma, cov)] == [
        "none", "sigma", "covariance"]


@pytest.mark.parametrize("extra", [SIGMAS, COVS])
def test_writer_writes_the_form_it_read_exactly(extra) -> None:
    p = read_bal(text(extra))
    written = bal_bytes(p)
    assert len(written.splitlines()[1].split()) == 4 + len(extra[0].split())
    q = read_bal(written)
    for name in ("observations", "cameras", "points", "camera_index", "point_index"):
        assert np.array_equal(getattr(q, name), getattr(p, name))
    for name in ("observation_sigma", "observation_covariance"):
        a, b = getattr(p, name), getattr(q, name)
        assert (a is None and b is None) or np.array_equal(a, b)


BAD = [
    ("4 then 5", text(obs=[OBS[0], OBS[1] + " 1", *OBS[2:]]), 3,
     "must have 4 fields 'camera point x y', found 5"),
    ("5 then 4", text(obs=[OBS[0] + " 1", OBS[1] + " 1", OBS[2], OBS[3] + " 1"]), 4,
     "must have 5 fields 'camera point x y sigma' as the first observation line has, found 4"),
    ("7 then 5", text(obs=[OBS[0] + " 1 0 1", OBS[1] + " 1", *OBS[2:]]), 3,
     "must have 7 fields 'camera point x y sxx sxy syy' as the first observation line has, "
     "found 5"),
    ("5 then 7", text(obs=[OBS[0] + " 1", OBS[1] + " 1 0 1", *OBS[2:]]), 3, "found 7"),
    ("first has 6", text(obs=[OBS[0] + " 1 0", *OBS[1:]]), 2,
     "5 'camera point x y sigma' or 7 'camera point x y sxx sxy syy', found 6"),
    ("sigma zero", text(["1", "1", "0", "1"]), 4, "observation 2 sigma must be positive"),
    ("sigma negative", text(["1", "-2", "1", "1"]), 3, "observation 1 sigma must be positive"),
    ("sigma subnormal", text(["1", "1", "1", "1e-320"]), 5, "1/sigma overflows"),
    ("sigma nan", text(["1", "nan", "1", "1"]), 3, "observation 1 sigma is not finite"),
    ("sigma word", text(["1", "1", "x", "1"]), 4, "observation 2 sigma is not a number"),
    ("covariance indefinite", text(["1 0 1", "1 2 1", "1 0 1", "1 0 1"]), 3,
     "observation 1 covariance 'sxx sxy syy' = '1.0 2.0 1.0' is not positive definite"),
    ("covariance singular", text(["1 0 1", "1 0 1", "4 2 1", "1 0 1"]), 4,
     "observation 2 covariance"),
    ("covariance negative", text(["1 0 1", "1 0 1", "1 0 1", "-1 0 -1"]), 5,
     "observation 3 covariance"),
    ("covariance inf", text(["1 0 1", "1 0 inf", "1 0 1", "1 0 1"]), 3,
     "observation 1 syy is not finite"),
    ("truncated in a covariance line", b"2 3 4\n0 0 1 2 1 0 1\n1 0 1 2 1 0", 3,
     "the file ends after 1 and 6 field(s) of the next"),
    ("extra data", text(SIGMAS) + b"1.0\n", 33, "extra data after the last point"),
]


@pytest.mark.parametrize(("data", "line", "reason"), [c[1:] for c in BAD],
                         ids=[c[0] for c in BAD])
def test_bad_uncertainty_lines_name_the_line(data: bytes, line: int, reason: str) -> None:
    with pytest.raises(BALFormatError) as info:
        read_bal(data)
    assert info.value.line == line, info.value
    assert reason in info.value.reason, info.value


@pytest.mark.parametrize("block", [5, 7, 13, 64, 1 << 20])
def test_blocks_of_any_size_give_the_same_values_and_errors(monkeypatch, block: int) -> None:
    """Covariances split between blocks (mid-line, mid-token) read and fail as whole."""
    p = make_synthetic(6, 30, seed=5).problem
    good = bal_bytes(with_uncertainty(p, covariance=random_covariances(p.num_observations)))
    lines = good.splitlines(keepends=True)
    bad = b"".join([*lines[:40], b"0 1 1.0 2.0 1.0 3.0 1.0\n", *lines[41:]])
    sigma = bal_bytes(with_uncertainty(p, sigma=np.linspace(0.5, 3, p.num_observations)))
    reference = (read_bal(good), read_bal(sigma))
    with pytest.raises(BALFormatError) as expected:
        read_bal(bad)
    monkeypatch.setattr(solver.bal, "_BLOCK", block)
    for data, ref in zip((good, sigma), reference, strict=True):
        got = read_bal(data)
        for name in ("observations", "observation_sigma", "observation_covariance",
                     "cameras", "points"):
            a, b = getattr(got, name), getattr(ref, name)
            assert (a is None and b is None) or np.array_equal(a, b), name
    with pytest.raises(BALFormatError) as info:
        read_bal(bad)
    assert (info.value.line, info.value.reason) == (expected.value.line, expected.value.reason)
    assert info.value.line == 41


def test_header_budget_counts_the_extra_fields() -> None:
    """The text allowed follows the values the first line implies (7 per observation)."""
    reader = BALReader(keep=False)
    reader.feed(text(COVS))
    reader.finish()
    assert reader._expected == 7 * 4 + 9 * 2 + 3 * 3


def test_problem_checks_its_covariance() -> None:
    p = read_bal(text())
    with pytest.raises(ValueError, match="not both"):
        with_uncertainty(p, sigma=np.ones(4), covariance=np.tile(np.eye(2), (4, 1, 1)))
    with pytest.raises(ValueError, match="symmetric"):
        with_uncertainty(p, covariance=np.tile([[1.0, 0.2], [0.1, 1.0]], (4, 1, 1)))
    with pytest.raises(ValueError, match=r"observation_covariance has shape \(4, 3\)"):
        with_uncertainty(p, covariance=np.ones((4, 3)))
    indefinite = np.tile(np.eye(2), (4, 1, 1))
    indefinite[2] = [[1.0, 2.0], [2.0, 1.0]]
    with pytest.raises(ValueError, match="observation 2 is not positive definite"):
        BundleAdjustmentEvaluator(with_uncertainty(p, covariance=indefinite))


# ------------------------------------------------------------------ whitening


def test_whitening_is_the_inverse_cholesky_factor() -> None:
    cov = random_covariances(50, seed=3)
    w = whitening(cov[:, 0, 0], cov[:, 0, 1], cov[:, 1, 1])
    lower = np.zeros((50, 2, 2))
    lower[:, 0, 0], lower[:, 1, 0], lower[:, 1, 1] = w[:, 0], w[:, 1], w[:, 2]
    # W Sigma W^T = I, hence W^T W = Sigma^-1.
    np.testing.assert_allclose(lower @ cov @ lower.transpose(0, 2, 1),
                               np.tile(np.eye(2), (50, 1, 1)), atol=1e-12)
    sigma = np.array([0.1, 0.3, 1.7, 1e-3, 123.456])
    iso = whitening(sigma**2, np.zeros(5), sigma**2)
    assert np.array_equal(iso[:, 0], 1.0 / sigma) and np.array_equal(iso[:, 2], 1.0 / sigma)
    assert not np.any(iso[:, 1])


@pytest.mark.parametrize("cpu_kernels", ["numpy", "compiled"])
@pytest.mark.parametrize("loss", ["trivial", "huber:1"])
def test_chi2_is_r_sigma_inverse_r(dubrovnik: BALProblem, cpu_kernels: str, loss: str) -> None:
    cov = random_covariances(dubrovnik.num_observations, seed=1)
    p = with_uncertainty(dubrovnik, covariance=cov)
    evaluator = BundleAdjustmentEvaluator(p, SolverOptions(cpu_kernels=cpu_kernels, loss=loss))
    x = evaluator.x0()
    r = residuals(p.cameras, p.points, p.camera_index, p.point_index, p.observations)
    direct = np.einsum("ki,ki->k", r, np.linalg.solve(cov, r[:, :, None])[:, :, 0])
    stats = evaluator.statistics(x)
    assert stats["chi2"] == pytest.approx(float(direct.sum()), rel=1e-12)
    expected_cost = 0.5 * float(np.sum(evaluator.loss.rho(direct)))
    assert evaluator.cost(x) == pytest.approx(expected_cost, rel=1e-12)
    cost, residual, _ = evaluator.linearize(x)
    assert cost == pytest.approx(expected_cost, rel=1e-12)
    if loss == "trivial":  # the whitened residual's squared norms are the chi2 terms
        np.testing.assert_allclose(np.sum(residual.reshape(-1, 2) ** 2, axis=1), direct,
                                   rtol=1e-12)


@pytest.mark.parametrize("loss", ["trivial", "huber:2", "cauchy:1", "soft_l1:3",
                                  "two_gaussian:20:9.21"])
@pytest.mark.parametrize("precision", ["float64", "float32"])
def test_compiled_kernels_agree_with_numpy(dubrovnik: BALProblem, loss: str,
                                           precision: str) -> None:
    p = with_uncertainty(dubrovnik, covariance=random_covariances(dubrovnik.num_observations))
    numpy = BundleAdjustmentEvaluator(p, SolverOptions(cpu_kernels="numpy", loss=loss,
                                                       precision=precision))
    compiled = BundleAdjustmentEvaluator(p, SolverOptions(cpu_kernels="compiled", loss=loss,
                                                          precision=precision))
    assert compiled.compiled and not numpy.compiled
    x = numpy.x0()
    x = x + (1e-3 * np.random.default_rng(2).standard_normal(len(x))).astype(x.dtype)
    cost_n, r_n, j_n = numpy.linearize(x)
    cost_c, r_c, j_c = compiled.linearize(x)
    tol = 1e-12 if precision == "float64" else 1e-5

    def rel(a, b) -> float:
        a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
        return float(np.max(np.abs(a - b)) / max(float(np.max(np.abs(b))), 1e-300))

    assert rel(cost_c, cost_n) <= tol and rel(compiled.cost(x), numpy.cost(x)) <= tol
    assert rel(r_c, r_n) <= tol
    assert rel(j_c.camera_blocks, j_n.camera_blocks) <= tol
    assert rel(j_c.point_blocks, j_n.point_blocks) <= tol


@pytest.mark.parametrize("cpu_kernels", ["numpy", "compiled"])
def test_isotropic_covariance_is_exactly_the_sigma_result(dubrovnik: BALProblem,
                                                          cpu_kernels: str) -> None:
    sigma = np.random.default_rng(7).uniform(0.3, 4.0, dubrovnik.num_observations)
    cov = np.zeros((len(sigma), 2, 2))
    cov[:, 0, 0] = cov[:, 1, 1] = sigma * sigma
    by_sigma = with_uncertainty(dubrovnik, sigma=sigma)
    by_cov = with_uncertainty(dubrovnik, covariance=cov)
    options = SolverOptions(cpu_kernels=cpu_kernels, loss="huber:1")
    a = BundleAdjustmentEvaluator(by_sigma, options)
    b = BundleAdjustmentEvaluator(by_cov, options)
    x = a.x0()
    assert a.cost(x) == b.cost(x)
    cost_a, r_a, j_a = a.linearize(x)
    cost_a, r_a = cost_a, r_a.copy()
    blocks_a = j_a.camera_blocks.copy(), j_a.point_blocks.copy()
    cost_b, r_b, j_b = b.linearize(x)
    assert cost_a == cost_b and np.array_equal(r_a, r_b)
    assert np.array_equal(blocks_a[0], j_b.camera_blocks)
    assert np.array_equal(blocks_a[1], j_b.point_blocks)
    run = SolverOptions(cpu_kernels=cpu_kernels, loss="huber:1", max_iterations=10)
    solved_a, solved_b = solve(by_sigma, run), solve(by_cov, run)
    assert solved_a.final_cost == solved_b.final_cost
    assert np.array_equal(solved_a.points, solved_b.points)
    assert solved_a.chi2 == pytest.approx(solved_b.chi2, rel=1e-13)


def test_gradient_matches_finite_differences(dubrovnik: BALProblem) -> None:
    p = with_uncertainty(dubrovnik, covariance=random_covariances(dubrovnik.num_observations))
    evaluator = BundleAdjustmentEvaluator(p, SolverOptions(cpu_kernels="numpy", loss="cauchy:2"))
    x = evaluator.x0()
    _, r, jacobian = evaluator.linearize(x)
    gradient = jacobian.rmatvec(r)
    rng = np.random.default_rng(0)
    for _ in range(5):
        v = rng.standard_normal(len(x))
        h = 1e-6 / np.linalg.norm(v)
        fd = (evaluator.cost(x + h * v) - evaluator.cost(x - h * v)) / (2 * h)
        assert fd == pytest.approx(float(gradient @ v), rel=1e-5)


def test_opencl_device_refuses_covariances(dubrovnik: BALProblem) -> None:
    p = with_uncertainty(dubrovnik, covariance=random_covariances(dubrovnik.num_observations))
    with pytest.raises(SolverError, match="supported on the CPU only, not on device 'opencl'"):
        BundleAdjustmentEvaluator(p, SolverOptions(device="opencl"))


# ------------------------------------------------------------------ solving


def test_a_large_sigma_on_outliers_lowers_their_influence() -> None:
    """Ten times the sigma on the outliers: the solution follows the inliers' clean
    observations better than the unit-sigma solve (a gauge-free measure)."""
    synthetic = make_synthetic(8, 150, noise_px=0.3, outlier_fraction=0.1, outlier_px=40.0,
                               seed=11)
    p, truth, outliers = synthetic.problem, synthetic.truth, synthetic.outlier_mask
    assert 50 < outliers.sum() < 100
    sigma = np.where(outliers, 10.0, 1.0)
    options = SolverOptions(max_iterations=50)
    unit = solve(p, options)
    weighted = solve(read_bal(bal_bytes(with_uncertainty(p, sigma=sigma))), options)
    covariance = np.zeros((p.num_observations, 2, 2))
    covariance[:, 0, 0] = covariance[:, 1, 1] = sigma**2
    by_cov = solve(with_uncertainty(p, covariance=covariance), options)
    inliers = ~outliers

    def inlier_error(summary) -> float:
        r = residuals(summary.cameras, summary.points, p.camera_index, p.point_index,
                      truth.observations)
        return float(np.sqrt(np.mean(r[inliers] ** 2)))

    error_unit, error_weighted = inlier_error(unit), inlier_error(weighted)
    assert error_weighted < 0.5 * error_unit, (error_unit, error_weighted)
    assert by_cov.final_cost == pytest.approx(weighted.final_cost, rel=1e-10)
    # The chi2 of the weighted solve counts each outlier coordinate at 1/100 of its weight.
    r = residuals(weighted.cameras, weighted.points, p.camera_index, p.point_index,
                  p.observations)
    assert weighted.chi2 == pytest.approx(float(np.sum((r / sigma[:, None]) ** 2)), rel=1e-10)
    assert weighted.degrees_of_freedom == unit.degrees_of_freedom


# ------------------------------------------------------------------ interfaces


def test_cli_solves_a_file_with_sigma_and_writes_it_back(tmp_path: Path,
                                                         dubrovnik: BALProblem) -> None:
    sigma = np.random.default_rng(3).uniform(0.5, 2.0, dubrovnik.num_observations)
    problem = with_uncertainty(dubrovnik, sigma=sigma)
    path, out = tmp_path / "with_sigma.txt", tmp_path / "out.txt"
    path.write_bytes(bal_bytes(problem))
    done = subprocess.run([sys.executable, "-m", "solver", "solve", str(path), "--report",
                           "jsonl", "--max-iterations", "5", "--out", str(out)],
                          capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert done.returncode == 0, done.stderr
    summary = json.loads(done.stdout.splitlines()[-1])
    direct = solve(problem, SolverOptions(max_iterations=5))
    assert summary["type"] == "summary"
    assert summary["final_cost"] == pytest.approx(direct.final_cost, rel=1e-9)
    assert summary["chi2"] == pytest.approx(direct.chi2, rel=1e-9)
    unit = solve(dubrovnik, SolverOptions(max_iterations=5))
    assert abs(summary["initial_cost"] / unit.initial_cost - 1) > 0.01
    written = read_bal(out)
    assert np.array_equal(written.observation_sigma, sigma)


def test_cli_names_the_line_of_a_bad_covariance(tmp_path: Path) -> None:
    path = tmp_path / "bad.txt"
    path.write_bytes(text(["1 0 1", "1 0 1", "1 0 1", "1 5 1"]))
    done = subprocess.run([sys.executable, "-m", "solver", "solve", str(path)],
                          capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert done.returncode == 2
    assert "line 5" in done.stderr and "not positive definite" in done.stderr


def test_client_writes_sigma_and_covariance(dubrovnik: BALProblem) -> None:
    cov = random_covariances(dubrovnik.num_observations)
    for problem in (with_uncertainty(dubrovnik, sigma=np.full(dubrovnik.num_observations, 0.7)),
                    with_uncertainty(dubrovnik, covariance=cov)):
        back = read_bal(to_bal_bytes(problem))
        for name in ("observation_sigma", "observation_covariance", "observations"):
            a, b = getattr(problem, name), getattr(back, name)
            assert (a is None and b is None) or np.array_equal(a, b), name
    assert to_bal_bytes(dubrovnik).splitlines()[1].count(b" ") == 3


@pytest.mark.parametrize("extra", [SIGMAS, COVS])
def test_upload_check_accepts_the_extension(extra) -> None:
    check = UploadCheck(Settings(redis_url=None))
    check.feed(text(extra))
    assert check.finish() == {"num_cameras": 2, "num_points": 3, "num_observations": 4}


def test_upload_check_refuses_a_bad_sigma_naming_the_line() -> None:
    check = UploadCheck(Settings(redis_url=None))
    with pytest.raises(Problem) as info:
        check.feed(text(["1", "1", "1", "-1"]))
        check.finish()
    assert info.value.status == 400 and info.value.extra["line"] == 5
    assert "observation 3 sigma must be positive" in info.value.detail
