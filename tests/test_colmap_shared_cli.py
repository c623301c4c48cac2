"""`python -m solver solve MODEL_DIR` with shared intrinsics, --split-cameras, and
observation_sigmas.txt beside a model; models written read back in pycolmap where it is
installed."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import solver
from solver.colmap import read_problem, read_shared_problem
from solver.colmap_convert import bal_to_colmap
from solver.colmap_format import read_model, write_model
from solver.colmap_model import colmap_to_model, problem_to_colmap
from solver.model_problem import ModelEvaluator, ModelProblem, solve_model
from solver.synthetic import MODEL_PARAMS, synthetic_model

ROOT = Path(__file__).resolve().parents[1]
DUBROVNIK = ROOT / "tests" / "data" / "fixture-gtsam-dubrovnik-3-7-pre.txt.bz2"
OPTIONS = ("--max-iterations", "30", "--fix-cameras", "0")


def run_cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "solver", *args], cwd=ROOT,
                          capture_output=True, text=True, timeout=120)


def summary_of(done: subprocess.CompletedProcess) -> dict:
    assert done.returncode == 0, done.stderr
    return json.loads(done.stdout.splitlines()[-1])


@pytest.fixture(scope="module")
def shared(tmp_path_factory) -> tuple[Path, ModelProblem]:
    """A text and a binary model of 2 cameras (OPENCV, SIMPLE_RADIAL) shared by 12 images."""
    folder = tmp_path_factory.mktemp("shared")
    _, start = synthetic_model(images=12, points=150)
    for fmt in ("text", "binary"):
        write_model(problem_to_colmap(start), folder / fmt, fmt)
    return folder, start


def _mean_error(problem: ModelProblem) -> float:
    r = ModelEvaluator(problem).residuals(problem.x0())
    return float(np.hypot(r[:, 0], r[:, 1]).mean())


@pytest.mark.parametrize("fmt", ["text", "binary"])
def test_shared_model_keeps_its_cameras_and_reaches_solve_models_cost(shared, tmp_path, fmt):
    folder, _ = shared
    out = tmp_path / "out"
    done = run_cli("solve", str(folder / fmt), "--report", "jsonl", *OPTIONS, "--out", str(out))
    summary = summary_of(done)
    assert "path: shared intrinsics (2 cameras, 12 images; camera 1 is shared by 6 images)" \
        in done.stderr
    problem, _ = read_shared_problem(folder / fmt)
    direct = solve_model(problem, solver.SolverOptions(max_iterations=30, fixed_cameras=(0,)))
    assert summary["final_cost"] == pytest.approx(direct.final_cost, rel=1e-12)
    assert summary["final_cost"] < 0.01 * summary["initial_cost"]
    back = read_model(out)                        # written in the input's own format
    assert back.format == fmt
    assert sorted(back.cameras) == [1, 2]
    assert [c.model for c in back.cameras.values()] == ["OPENCV", "SIMPLE_RADIAL"]
    assert [im.camera_id for im in back.images.values()] == [i % 2 + 1 for i in range(12)]
    again, _ = colmap_to_model(back)
    assert ModelEvaluator(again).cost(again.x0()) == pytest.approx(direct.final_cost,
                                                                    rel=1e-9)


def test_shared_model_text_summary_and_other_outputs(shared, tmp_path):
    folder, _ = shared
    done = run_cli("solve", str(folder / "text"), "--report", "brief", *OPTIONS,
                   "--out", str(tmp_path / "refined.ply"))
    assert done.returncode == 0, done.stderr
    assert "path: shared intrinsics" in done.stdout
    ply = (tmp_path / "refined.ply").read_text()
    assert "element vertex 162" in ply                     # 150 points + 12 image centres
    for out, flag in (("refined.bal", "bal"), ("refined.npz", "npz")):
        refused = run_cli("solve", str(folder / "text"), "--out", str(tmp_path / out))
        assert refused.returncode == 2 and refused.stdout == ""
        assert f"--out-format {flag}: camera 1 is OPENCV, which a BAL camera" in refused.stderr
        assert "--split-cameras" in refused.stderr
    refused = run_cli("solve", str(folder / "text"), "--covariance", str(tmp_path / "c.npz"))
    assert refused.returncode == 2
    assert "--covariance is not available for shared intrinsics" in refused.stderr
    assert not (tmp_path / "c.npz").exists()


@pytest.mark.parametrize("flags, message", [
    (("--precision", "float32"), "precision='float32' does not run"),
    (("--linear-solver", "pcg"), "linear_solver='pcg' does not run"),
    (("--device", "opencl"), "device='opencl' does not run"),
    (("--fix-cameras", "12"), "fixed_cameras: index 12 is out of range"),
])
def test_options_the_shared_path_lacks_exit_2(shared, flags, message):
    folder, _ = shared
    done = run_cli("solve", str(folder / "text"), *flags)
    assert done.returncode == 2 and done.stdout == ""
    assert message in done.stderr


@pytest.fixture(scope="module")
def bal_like(tmp_path_factory) -> Path:
    """Two BAL-like cameras (SIMPLE_RADIAL, RADIAL) shared by 10 images."""
    _, start = synthetic_model(images=10, points=120)
    cams = [("SIMPLE_RADIAL", np.array(MODEL_PARAMS["SIMPLE_RADIAL"])),
            ("RADIAL", np.array(MODEL_PARAMS["RADIAL"]))]
    problem = ModelProblem(cams, start.poses, start.image_camera, start.points,
                           start.image_index, start.point_index, start.observations)
    folder = tmp_path_factory.mktemp("bal_like") / "model"
    write_model(problem_to_colmap(problem), folder, "text")
    return folder


def test_split_cameras_gives_the_bal_paths_result(bal_like, tmp_path):
    split = run_cli("solve", str(bal_like), "--report", "jsonl", "--split-cameras", *OPTIONS,
                    "--out", str(tmp_path / "split"))
    result = summary_of(split)
    assert "path: one BAL camera per image (--split-cameras)" in split.stderr
    problem, _ = read_problem(bal_like)
    direct = solver.solve(problem, solver.SolverOptions(max_iterations=30, fixed_cameras=(0,)))
    assert result["final_cost"] == pytest.approx(direct.final_cost, rel=1e-9)
    assert result["num_cameras"] == 10
    assert len(read_model(tmp_path / "split").cameras) > 2    # the images came apart
    default = summary_of(run_cli("solve", str(bal_like), "--report", "jsonl", *OPTIONS))
    assert default["final_cost"] != pytest.approx(result["final_cost"], rel=1e-6)


def test_one_camera_per_image_runs_the_bal_path(tmp_path):
    write_model(bal_to_colmap(solver.read_bal(DUBROVNIK)), tmp_path / "m", "text")
    done = run_cli("solve", str(tmp_path / "m"), "--report", "jsonl", "--max-iterations", "5")
    summary = summary_of(done)
    assert "path: one BAL camera per image (no camera is shared, all are BAL-like)" \
        in done.stderr
    direct = solver.solve(solver.read_bal(DUBROVNIK), solver.SolverOptions(max_iterations=5))
    assert summary["final_cost"] == pytest.approx(direct.final_cost, rel=1e-9)


def test_split_cameras_refuses_opencv_saying_what_to_do(shared):
    folder, _ = shared
    done = run_cli("solve", str(folder / "text"), "--split-cameras")
    assert done.returncode == 2
    assert "camera 1 has camera model OPENCV" in done.stderr
    assert "without it" in done.stderr and "shared intrinsics" in done.stderr


def _sigma_file(folder: Path, lines: list[str]) -> None:
    (folder / "observation_sigmas.txt").write_text("\n".join(lines) + "\n")


def _copy_model(source: Path, target: Path) -> Path:
    write_model(read_model(source), target)
    return target


def test_side_file_sigmas_weigh_the_shared_solve(tmp_path):
    # 30 observations 20 px off; the side file gives them 100 px, and one other 0.5 px;
    # the rest take the global --observation-sigma-px.
    _, start = synthetic_model(images=12, points=150)
    bad = np.random.default_rng(3).choice(start.num_observations, 30, replace=False)
    observed = start.observations.copy()
    observed[bad] += 20.0
    corrupted = ModelProblem(start.cameras, start.poses, start.image_camera, start.points,
                             start.image_index, start.point_index, observed)
    model = tmp_path / "m"
    write_model(problem_to_colmap(corrupted), model, "text")
    problem, mapping = read_shared_problem(model)
    keys = mapping.keypoints.tolist()
    good = next(k for k in range(len(keys)) if k not in set(bad.tolist()))
    lines = ["# IMAGE_ID POINT2D_IDX SIGMA_PX"] + [f"{keys[k][0]} {keys[k][1]} 100"
                                                   for k in bad.tolist()]
    lines.append(f"{keys[good][0]} {keys[good][1]} 0.5   # a better keypoint")
    _sigma_file(model, lines)
    sigma = np.full(problem.num_observations, 2.0)
    sigma[bad] = 100.0
    sigma[good] = 0.5
    weighted = ModelProblem(problem.cameras, problem.poses, problem.image_camera,
                            problem.points, problem.image_index, problem.point_index,
                            problem.observations, sigma)
    options = solver.SolverOptions(max_iterations=30, fixed_cameras=(0,))
    direct = solve_model(weighted, options)
    plain = solve_model(problem, options.model_copy(update={"observation_sigma_px": 2.0}))
    done = run_cli("solve", str(model), "--report", "jsonl", *OPTIONS,
                   "--observation-sigma-px", "2", "--out", str(tmp_path / "out"))
    summary = summary_of(done)
    assert summary["initial_cost"] == pytest.approx(direct.initial_cost, rel=1e-12)
    assert summary["final_cost"] == pytest.approx(direct.final_cost, rel=1e-12)
    # Down-weighted, the 20 px errors no longer pull the solution: the other
    # observations fit to the noise level (0.5 px), better than with one sigma for all.
    refined, _ = colmap_to_model(read_model(tmp_path / "out"))
    inliers = np.ones(problem.num_observations, dtype=bool)
    inliers[bad] = False

    def rms(p: ModelProblem) -> float:
        r = ModelEvaluator(p).residuals(p.x0())[inliers]
        return float(np.sqrt(np.mean(r ** 2)))

    assert rms(refined) < 0.55 < rms(plain.problem)


def test_side_file_sigmas_on_the_bal_path(tmp_path):
    bal = solver.read_bal(DUBROVNIK)
    write_model(bal_to_colmap(bal), tmp_path / "m", "binary")
    _, mapping = read_problem(tmp_path / "m")
    sigma = np.linspace(0.5, 3.0, bal.num_observations)
    _sigma_file(tmp_path / "m", [f"{i} {k} {s!r}" for (i, k), s in
                                 zip(mapping.keypoints.tolist(), sigma.tolist(), strict=True)])
    weighted = solver.BALProblem(bal.cameras, bal.points, bal.camera_index, bal.point_index,
                                 bal.observations, sigma)
    direct = solver.solve(weighted, solver.SolverOptions(max_iterations=5))
    summary = summary_of(run_cli("solve", str(tmp_path / "m"), "--report", "jsonl",
                                 "--max-iterations", "5"))
    assert summary["initial_cost"] == pytest.approx(direct.initial_cost, rel=1e-12)
    assert summary["final_cost"] == pytest.approx(direct.final_cost, rel=1e-9)
    plain = solver.solve(bal, solver.SolverOptions(max_iterations=5))
    assert summary["initial_cost"] != pytest.approx(plain.initial_cost, rel=1e-3)


@pytest.mark.parametrize("line, message", [
    ("1 0", "line 2: expected 3 fields 'IMAGE_ID POINT2D_IDX SIGMA_PX', found 2"),
    ("1 x 0.5", "line 2: IMAGE_ID and POINT2D_IDX must be integers, found '1' 'x'"),
    ("1 0 big", "line 2: SIGMA_PX is not a number: 'big'"),
    ("1 0 -1", "line 2: SIGMA_PX must be positive and finite, found -1"),
    ("1 0 nan", "line 2: SIGMA_PX must be positive and finite, found nan"),
    ("99 0 1", "line 2: image 99 has no observation in the model"),
    ("1 100000 1", "line 2: keypoint 100000 of image 1 observes no 3D point"),
])
def test_bad_side_file_lines_are_clear_errors(shared, tmp_path, line, message):
    folder, _ = shared
    model = _copy_model(folder / "text", tmp_path / "m")
    _sigma_file(model, ["# sigmas", line])
    done = run_cli("solve", str(model))
    assert done.returncode == 2 and done.stdout == ""
    assert f"{model / 'observation_sigmas.txt'} {message}" in done.stderr


def test_a_keypoint_given_twice_is_a_clear_error(bal_like, tmp_path):
    model = _copy_model(bal_like, tmp_path / "m")
    _, mapping = read_shared_problem(model)
    i, k = mapping.keypoints[0].tolist()
    _sigma_file(model, [f"{i} {k} 1", "", f"{i} {k} 2"])
    done = run_cli("solve", str(model), "--split-cameras")   # the BAL path reads it too
    assert done.returncode == 2
    assert (f"observation_sigmas.txt line 3: keypoint {k} of image {i} was already given "
            "on line 1") in done.stderr


def test_info_counts_a_shared_model(shared):
    folder, _ = shared
    done = run_cli("info", str(folder / "binary"), "--json")
    assert done.returncode == 0, done.stderr
    info = json.loads(done.stdout)
    assert (info["num_cameras"], info["num_images"], info["num_points"]) == (2, 12, 150)
    assert info["num_parameters"] == 6 * 12 + 8 + 4 + 3 * 150


# pycolmap is a benchmark extra (pip install 'faisceau[bench]'), not a dependency: these
# checks need it; the tests above run without it.

@pytest.mark.parametrize("fmt", ["colmap-text", "colmap-bin"])
@pytest.mark.parametrize("split", [False, True])
def test_written_models_read_back_in_pycolmap(bal_like, tmp_path, fmt, split):
    pycolmap = pytest.importorskip(
        "pycolmap", reason="pycolmap is not installed (pip install 'faisceau[bench]')")
    out = tmp_path / "out"
    flags = ("--split-cameras",) if split else ()
    done = run_cli("solve", str(bal_like), "--report", "brief", *OPTIONS, *flags,
                   "--out", str(out), "--out-format", fmt)
    assert done.returncode == 0, done.stderr
    reconstruction = pycolmap.Reconstruction(str(out))
    written = read_model(out)
    assert reconstruction.num_images() == 10 and reconstruction.num_points3D() == 120
    assert reconstruction.num_cameras() == len(written.cameras)
    if not split:
        assert reconstruction.num_cameras() == 2
    stored = reconstruction.compute_mean_reprojection_error()
    reconstruction.update_point_3d_errors()                  # pycolmap's own projection
    recomputed = reconstruction.compute_mean_reprojection_error()
    ours = _mean_error(colmap_to_model(written)[0])
    assert recomputed == pytest.approx(ours, rel=1e-9)
    assert stored == pytest.approx(ours, rel=1e-9)
    assert ours < 5.0


def test_bench_colmap_shared_agrees_at_the_start_and_at_the_end():
    pytest.importorskip("pycolmap",
                        reason="pycolmap is not installed (pip install 'faisceau[bench]')")
    from bench.colmap_shared import run, table

    result = run(images=12, points=200, cameras=3, rounds=1, seed=0)
    assert result["start_costs"]["relative_difference"] < 1e-12
    rows = {r["row"]: r for r in result["rows"]}
    assert set(rows) == {"faisceau", "pycolmap", "pycolmap-tol"}
    ours = rows["faisceau"]["final_cost"]
    for row in rows.values():
        assert row["initial_cost"] == pytest.approx(result["start_costs"]["faisceau"],
                                                    rel=1e-12)
        assert row["our_final_cost"] == pytest.approx(row["final_cost"], rel=1e-9)
        assert row["final_cost"] == pytest.approx(ours, rel=1e-5)
    assert table(result).count("\n") == 4
