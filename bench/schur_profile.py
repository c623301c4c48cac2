"""Where one Schur step's time goes: S build, factorization, solve, back-substitution.

Profiles `cholmod` and `pcg` steps on a BAL file's Jacobian at its initial point, or on a
random block structure of a given size (random blocks: timings only, no convergence
meaning). Not a test. Examples:

    python -m bench.schur_profile tests/data/ladybug-problem-49-7776-pre.txt.bz2
    python -m bench.schur_profile --random 500 100000 500000 --precision float32
    python -m bench.schur_profile --synthetic 500 100000
"""

from __future__ import annotations

import argparse
import resource
import time

import numpy as np

from solver.jacobian import BAJacobian
from solver.linear.base import PerSolveOptions
from solver.linear.cholmod import CholmodSchurSolver
from solver.linear.pcg import ImplicitSchurPCGSolver
from solver.options import SolverOptions


def random_structure(num_cameras: int, num_points: int, num_observations: int,
                     rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Indices where every camera and point is observed, cameras drawn from a local window
    around each point (so S has a banded covisibility pattern, as real captures do);
    point-major order, as BAL files are."""
    extra = num_observations - num_points
    point_index = np.concatenate([np.arange(num_points), rng.integers(0, num_points, extra)])
    centre = point_index * num_cameras // num_points
    window = max(num_cameras // 20, 8)
    camera_index = (centre + rng.integers(-window, window + 1, len(point_index))) % num_cameras
    camera_index[:num_cameras] = np.arange(num_cameras)
    key = np.unique(point_index * num_cameras + camera_index)
    return key % num_cameras, key // num_cameras


def random_jacobian(num_cameras: int, num_points: int, num_observations: int,
                    dtype: np.dtype, seed: int = 0) -> tuple[BAJacobian, np.ndarray]:
    rng = np.random.default_rng(seed)
    ci, pi = random_structure(num_cameras, num_points, num_observations, rng)
    n = len(ci)
    jac = BAJacobian(rng.standard_normal((n, 2, 9)).astype(dtype),
                     rng.standard_normal((n, 2, 3)).astype(dtype), ci, pi, num_cameras,
                     num_points)
    return jac, rng.standard_normal(2 * n).astype(dtype)


def problem_jacobian(problem: object, dtype: np.dtype, locality: bool = True
                     ) -> tuple[BAJacobian, np.ndarray]:
    """Jacobian and residual of a BALProblem at its start, as the LM driver sees them: on
    the points renumbered as `solve` renumbers them (`solver.ordering`) unless `locality`
    is false."""
    from solver.evaluator import BundleAdjustmentEvaluator
    from solver.ordering import locality_order

    order = locality_order(problem) if locality else None
    if order is not None:
        problem = order.apply(problem)
    evaluator = BundleAdjustmentEvaluator(problem, SolverOptions(precision=dtype.name))
    _, residual, jac = evaluator.linearize(evaluator.x0())
    return jac, residual


def profile(jac: BAJacobian, residual: np.ndarray, repeats: int, options: SolverOptions
            ) -> None:
    """Print setup time and per-stage step times (min over repeats: the machine is shared)
    of both solvers."""
    print(f"{jac.num_cameras} cameras, {jac.num_points} points, {len(jac.camera_index)} "
          f"observations, {jac.dtype}; peak RSS before the solvers {peak_rss_mb():.0f} MB")
    diag = np.sqrt(jac.column_norms_sq() / options.initial_trust_region_radius)
    diag = np.maximum(diag, np.sqrt(options.min_lm_diagonal)).astype(jac.dtype)
    for cls in (CholmodSchurSolver, ImplicitSchurPCGSolver):
        t0 = time.perf_counter()
        solver = cls(jac.camera_index, jac.point_index, jac.num_cameras, jac.num_points,
                     options)
        setup = time.perf_counter() - t0
        stages: dict[str, list[float]] = {}
        totals, iterations = [], 0
        for _ in range(repeats):
            t0 = time.perf_counter()
            result = solver.solve(jac, residual, PerSolveOptions(diag, options.eta))
            totals.append(time.perf_counter() - t0)
            iterations = result.iterations
            for key, value in result.timings.items():
                stages.setdefault(key, []).append(value)
        extra = ""
        if isinstance(solver, CholmodSchurSolver):
            extra = f", S blocks {solver.structure.num_blocks}, pairs " \
                    f"{solver.structure.schur_pairs.num_pairs}"
        parts = ", ".join(f"{k} {min(v) * 1e3:.1f}" for k, v in stages.items())
        print(f"  {solver.name}: setup {setup * 1e3:.1f} ms; step min {min(totals) * 1e3:.1f} / "
              f"median {np.median(totals) * 1e3:.1f} ms (min per stage, ms: {parts}); "
              f"iterations {iterations}; ok {result.success}{extra}; peak RSS so far "
              f"{peak_rss_mb():.0f} MB")
        del solver, result


def peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("file", nargs="?", help="BAL file (plain, bz2 or gzip)")
    parser.add_argument("--random", nargs=3, type=int, metavar=("CAMERAS", "POINTS", "OBS"))
    parser.add_argument("--synthetic", nargs=2, type=int, metavar=("CAMERAS", "POINTS"),
                        help="solver.synthetic ring problem (5 observations per point)")
    parser.add_argument("--precision", default="float64", choices=("float64", "float32"))
    parser.add_argument("--ordering", default="amd")
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args(argv)
    dtype = np.dtype(args.precision)
    options = SolverOptions(precision=args.precision, ordering=args.ordering)
    if args.random:
        jac, residual = random_jacobian(*args.random, dtype)
    elif args.synthetic:
        from solver.synthetic import make_synthetic

        jac, residual = problem_jacobian(make_synthetic(*args.synthetic).problem, dtype)
    elif args.file:
        from solver.bal import read_bal

        jac, residual = problem_jacobian(read_bal(args.file), dtype)
    else:
        parser.error("give a BAL file, --random CAMERAS POINTS OBS or --synthetic CAMERAS POINTS")
    profile(jac, residual, args.repeats, options)


if __name__ == "__main__":
    main()
