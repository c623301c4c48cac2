"""float32 against float64 on the normal-equation step solvers (cholmod, pcg) and the
augmented ones (lsmr, minres, sparse_qr), on real problems and deliberately
ill-conditioned synthetic ones.

    python -m bench.conditioning --bal tests/data/ladybug-problem-49-7776-pre.txt.bz2
    python -m bench.conditioning --far 100 3000 0.3 --solvers cholmod pcg lsmr minres
    python -m bench.conditioning --telephoto 60 1500 30

`--far C P F` builds `far_points_problem(C, P, F)`: `make_synthetic(C, P)` with a fraction
F of its points moved 10 to 10^decades (`--decades`, default 3) ring radii away along
their observers' mean viewing ray (re-projected, noise added), so that point columns of J
differ by orders of magnitude in scale and the far points' depths are weakly determined.
`--telephoto C P K` builds `telephoto_problem(C, P, K)`: near-affine cameras (moved K
times farther back, focal lengths K times longer). Every run is a full `solver.solve` with
default options but the precision; C* is the lowest cost reached, cholmod's float64
minimum with tight tolerances included. Reports the final cost over C*, the status, LM
iterations and wall time.
"""

from __future__ import annotations

import argparse
import shlex
import sys
import time

import numpy as np
from scipy.spatial.transform import Rotation

from solver import SolverOptions, read_bal, solve
from solver.bal import BALProblem
from solver.camera import project
from solver.synthetic import make_synthetic

SOLVERS = ("cholmod", "pcg", "lsmr", "minres")
PRECISIONS = ("float64", "float32")
TIGHT = {"function_tolerance": 1e-14, "gradient_tolerance": 1e-16,
         "parameter_tolerance": 1e-14, "max_iterations": 300}


def far_points_problem(num_cameras: int, num_points: int, fraction: float, *,
                       decades: float = 3.0, noise_px: float = 0.5, seed: int = 0
                       ) -> BALProblem:
    """A synthetic problem whose far points lie 10 to 10^decades ring radii away."""
    synthetic = make_synthetic(num_cameras, num_points, noise_px=noise_px, seed=seed)
    truth, start = synthetic.truth, synthetic.problem
    rng = np.random.default_rng(seed + 1)
    cameras = truth.cameras
    rot = Rotation.from_rotvec(cameras[:, 0:3]).as_matrix()
    centers = -np.einsum("nji,nj->ni", rot, cameras[:, 3:6])
    forward = -rot[:, 2, :]  # BAL cameras look down -z
    counts = np.bincount(truth.point_index, minlength=num_points)[:, None]
    mean_center = np.zeros((num_points, 3))
    mean_forward = np.zeros((num_points, 3))
    np.add.at(mean_center, truth.point_index, centers[truth.camera_index])
    np.add.at(mean_forward, truth.point_index, forward[truth.camera_index])
    mean_center /= counts
    mean_forward /= np.linalg.norm(mean_forward, axis=1, keepdims=True)
    radius = float(np.linalg.norm(centers, axis=1).mean())
    far = rng.random(num_points) < fraction
    distance = radius * 10.0 ** rng.uniform(1.0, decades, int(far.sum()))
    points = truth.points.copy()
    points[far] = mean_center[far] + distance[:, None] * mean_forward[far]
    depth = np.einsum("ki,ki->k", forward[truth.camera_index],
                      points[truth.point_index] - centers[truth.camera_index])
    if np.any(depth <= 0):
        raise ValueError("a far point is behind one of its cameras: use more cameras (each "
                         "point's observers must span well under 180 degrees of the ring)")
    clean = project(cameras, points, truth.camera_index, truth.point_index)
    observations = clean + rng.normal(0.0, noise_px, size=clean.shape)
    # The far points start 0.5 % of their distance off (the near ones as make_synthetic's).
    start_points = start.points.copy()
    start_points[far] = points[far] + rng.normal(0.0, 5e-3, size=(int(far.sum()), 3)) * (
        distance[:, None])
    return BALProblem(start.cameras.copy(), start_points, truth.camera_index.copy(),
                      truth.point_index.copy(), observations)


def telephoto_problem(num_cameras: int, num_points: int, factor: float, *,
                      noise_px: float = 0.5, seed: int = 0) -> BALProblem:
    """`make_synthetic(C, P)` seen through near-affine cameras: each camera moved back
    along its axis to `factor` times its distance from the ring's axis, its focal length
    multiplied by `factor` (the images keep their size). Focal length and depth, and the
    distortion terms (the normalized image radius shrinks by `factor`), become nearly
    indistinguishable."""
    synthetic = make_synthetic(num_cameras, num_points, noise_px=noise_px, seed=seed)
    truth, start = synthetic.truth, synthetic.problem
    rng = np.random.default_rng(seed + 1)
    cameras, start_cameras = truth.cameras.copy(), start.cameras.copy()
    for c in (cameras, start_cameras):  # ring cameras: t = -R c, so c -> factor c is t -> factor t
        c[:, 3:6] *= factor
        c[:, 6] *= factor
    clean = project(cameras, truth.points, truth.camera_index, truth.point_index)
    observations = clean + rng.normal(0.0, noise_px, size=clean.shape)
    return BALProblem(start_cameras, start.points.copy(), truth.camera_index.copy(),
                      truth.point_index.copy(), observations)


def run(problem: BALProblem, name: str, precision: str) -> dict:
    """One default-options solve."""
    t0 = time.perf_counter()
    summary = solve(problem, SolverOptions(linear_solver=name, precision=precision))
    return {"solver": name, "precision": precision, "cost": summary.final_cost,
            "status": summary.status, "iterations": summary.iterations,
            "wall_s": time.perf_counter() - t0}


def table(label: str, tight: float, rows: list[dict]) -> str:
    best = min(tight, *(r["cost"] for r in rows))
    lines = [f"{label}: C* = {best:.10g} (the lowest cost reached; cholmod in float64 with "
             f"tight tolerances: {tight:.10g})", "",
             "| solver | precision | cost / C* - 1 | status | iterations | wall s |",
             "| --- | --- | --- | --- | --- | --- |"]
    for r in rows:
        lines.append(f"| {r['solver']} | {r['precision']} | {r['cost'] / best - 1:.2e} | "
                     f"{r['status']} | {r['iterations']} | {r['wall_s']:.2f} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--bal", nargs="*", default=[], help="BAL files")
    parser.add_argument("--far", nargs=3, action="append", default=[],
                        metavar=("CAMERAS", "POINTS", "FRACTION"),
                        help="a far-points synthetic problem (repeatable)")
    parser.add_argument("--telephoto", nargs=3, action="append", default=[],
                        metavar=("CAMERAS", "POINTS", "FACTOR"),
                        help="a near-affine-cameras synthetic problem (repeatable)")
    parser.add_argument("--solvers", nargs="+", default=list(SOLVERS))
    parser.add_argument("--precisions", nargs="+", default=list(PRECISIONS))
    parser.add_argument("--decades", type=float, default=3.0,
                        help="far points lie 10 to 10^DECADES ring radii away")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    problems = [(path, read_bal(path)) for path in args.bal]
    for cams, pts, fraction in args.far:
        problems.append((f"far points {cams}x{pts}, fraction {fraction}, "
                         f"{args.decades:g} decades",
                         far_points_problem(int(cams), int(pts), float(fraction),
                                            decades=args.decades, seed=args.seed)))
    for cams, pts, factor in args.telephoto:
        problems.append((f"telephoto {cams}x{pts}, factor {factor}",
                         telephoto_problem(int(cams), int(pts), float(factor), seed=args.seed)))
    print("command: python -m bench.conditioning " + shlex.join(argv or sys.argv[1:]))
    for label, problem in problems:
        tight = solve(problem, SolverOptions(linear_solver="cholmod", **TIGHT)).final_cost
        rows = []
        for name in args.solvers:
            for precision in args.precisions:
                rows.append(run(problem, name, precision))
                print(f"  {label} {name} {precision}: {rows[-1]['cost'] / tight - 1:.2e}",
                      file=sys.stderr, flush=True)
        print(table(label, tight, rows), "\n", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
