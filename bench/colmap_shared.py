"""Shared intrinsics: Faisceau's `solve_model` against pycolmap's bundle adjustment on the
same COLMAP model.

The model is `solver.synthetic.synthetic_model` (OPENCV, SIMPLE_RADIAL and RADIAL cameras
shared in turn by the images of a ring, 0.5 px noise, perturbed start), written as a text
model that both sides read. Both refine poses, focal lengths, distortion and points, hold
the principal points (COLMAP's default) and the pose of the first image (Faisceau:
`fixed_cameras=(0,)`; pycolmap: its frame's rig_from_world constant), with the trivial
loss: the cost is 0.5 sum of squared pixel residuals on both sides. Before any timing the
start costs must agree (Ceres' initial_cost against Faisceau's, 1e-9 relative); pycolmap's
solution is also read back and costed by Faisceau's evaluator, beside the cost it reports.

Rows: `faisceau` (default options but the fixed pose), `pycolmap` (its
BundleAdjustmentOptions defaults: function and parameter tolerances 0, gradient 1e-4,
up to 100 iterations, all cores) and `pycolmap-tol` (Faisceau's tolerances: function
1e-6, gradient 1e-10, parameter 1e-8, up to 50 iterations). Rounds are interleaved (the
row order rotates each round); times are medians of `wall` (setup and solve, not reading
the model) over the rounds.

    .venv/bin/python -m bench.colmap_shared --images 100 --points 5000 --rounds 5
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import solver
from solver.colmap import read_shared_problem
from solver.colmap_format import write_model
from solver.colmap_model import problem_to_colmap
from solver.model_problem import ModelEvaluator, solve_model
from solver.synthetic import synthetic_model

ROWS = ("faisceau", "pycolmap", "pycolmap-tol")
START_TOLERANCE = 1e-9  # relative agreement of the two start costs required before timing


def make_model(folder: Path, images: int, points: int, cameras: int, seed: int) -> Path:
    """The synthetic start as a COLMAP text model in `folder`/model."""
    _, start = synthetic_model(seed=seed, images=images, points=points, cameras=cameras)
    model = folder / "model"
    write_model(problem_to_colmap(start), model, "text")
    return model


def our_cost(model: Path) -> float:
    """Faisceau's cost of the model in a folder (0.5 sum of squared pixel residuals)."""
    problem, _ = read_shared_problem(model)
    return ModelEvaluator(problem).cost(problem.x0())


def run_faisceau(model: Path) -> dict[str, Any]:
    problem, _ = read_shared_problem(model)
    start = time.perf_counter()
    summary = solve_model(problem, solver.SolverOptions(fixed_cameras=(0,)))
    wall = time.perf_counter() - start
    return {"wall_s": wall, "initial_cost": summary.initial_cost,
            "final_cost": summary.final_cost, "our_final_cost": summary.final_cost,
            "iterations": summary.iterations, "status": summary.status,
            "linear_solver": summary.linear_solver}


def run_pycolmap(model: Path, tolerances: bool, scratch: Path) -> dict[str, Any]:
    import pycolmap

    reconstruction = pycolmap.Reconstruction(str(model))
    options = pycolmap.BundleAdjustmentOptions()
    options.print_summary = False
    if tolerances:
        ceres = options.ceres.solver_options
        ceres.function_tolerance = 1e-6
        ceres.gradient_tolerance = 1e-10
        ceres.parameter_tolerance = 1e-8
        ceres.max_num_iterations = 50
    config = pycolmap.BundleAdjustmentConfig()
    image_ids = sorted(reconstruction.images)
    for image_id in image_ids:
        config.add_image(image_id)
    config.set_constant_rig_from_world_pose(reconstruction.images[image_ids[0]].frame_id)
    start = time.perf_counter()
    adjuster = pycolmap.create_default_bundle_adjuster(options, config, reconstruction)
    summary = adjuster.solve().ceres_summary
    wall = time.perf_counter() - start
    out = scratch / f"pycolmap-{'tol' if tolerances else 'default'}"
    out.mkdir(exist_ok=True)
    reconstruction.write_text(str(out))
    return {"wall_s": wall, "ceres_total_s": summary.total_time_in_seconds,
            "initial_cost": summary.initial_cost, "final_cost": summary.final_cost,
            "our_final_cost": our_cost(out),
            "iterations": summary.num_successful_steps + summary.num_unsuccessful_steps,
            "status": str(summary.termination_type).split(".")[-1],
            "linear_solver": str(summary.linear_solver_type_used).split(".")[-1]}


def run_row(row: str, model: Path, scratch: Path) -> dict[str, Any]:
    if row == "faisceau":
        return run_faisceau(model)
    return run_pycolmap(model, row == "pycolmap-tol", scratch)


def check_start(model: Path, scratch: Path) -> dict[str, float]:
    """Both start costs; a SystemExit where they disagree (different residuals)."""
    import pycolmap

    ours = our_cost(model)
    reconstruction = pycolmap.Reconstruction(str(model))
    options = pycolmap.BundleAdjustmentOptions()
    options.print_summary = False
    options.ceres.solver_options.max_num_iterations = 0
    config = pycolmap.BundleAdjustmentConfig()
    for image_id in reconstruction.images:
        config.add_image(image_id)
    theirs = pycolmap.create_default_bundle_adjuster(
        options, config, reconstruction).solve().ceres_summary.initial_cost
    rel = abs(ours - theirs) / theirs
    if rel > START_TOLERANCE:
        raise SystemExit(f"the start costs disagree: Faisceau {ours!r}, pycolmap {theirs!r} "
                         f"(relative {rel:.2e}): not the same residuals, nothing compared")
    return {"faisceau": ours, "pycolmap": theirs, "relative_difference": rel}


def run(images: int, points: int, cameras: int, rounds: int, seed: int) -> dict[str, Any]:
    """The start check and `rounds` interleaved rounds of every row; medians per row."""
    with tempfile.TemporaryDirectory() as tmp:
        scratch = Path(tmp)
        model = make_model(scratch, images, points, cameras, seed)
        problem, _ = read_shared_problem(model)
        start = check_start(model, scratch)
        records: dict[str, list[dict[str, Any]]] = {row: [] for row in ROWS}
        for r in range(rounds):
            order = ROWS[r % len(ROWS):] + ROWS[:r % len(ROWS)]
            for row in order:
                records[row].append(run_row(row, model, scratch))
    rows = []
    for row in ROWS:
        runs = records[row]
        walls = [x["wall_s"] for x in runs]
        last = runs[-1]
        rows.append({"row": row, "median_wall_s": statistics.median(walls),
                     "min_wall_s": min(walls), "max_wall_s": max(walls),
                     "iterations": last["iterations"], "status": last["status"],
                     "linear_solver": last["linear_solver"],
                     "initial_cost": last["initial_cost"], "final_cost": last["final_cost"],
                     "our_final_cost": last["our_final_cost"],
                     **({"median_ceres_total_s": statistics.median(
                         x["ceres_total_s"] for x in runs)} if "ceres_total_s" in last
                        else {})})
    return {"images": images, "points": points, "cameras": cameras,
            "observations": problem.num_observations, "rounds": rounds, "seed": seed,
            "start_costs": start, "rows": rows}


def table(result: dict[str, Any]) -> str:
    """The markdown table of a run's rows."""
    lines = ["| row | step solver | iterations | stop | final cost (reported) | final cost "
             "(Faisceau's evaluator) | solve time, median (min–max) |",
             "| --- | --- | --- | --- | --- | --- | --- |"]
    for r in result["rows"]:
        lines.append(
            f"| {r['row']} | {r['linear_solver']} | {r['iterations']} | {r['status']} | "
            f"{r['final_cost']:.9e} | {r['our_final_cost']:.9e} | {r['median_wall_s']:.3f} s "
            f"({r['min_wall_s']:.3f}–{r['max_wall_s']:.3f}) |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m bench.colmap_shared",
                                     description=__doc__.split("\n\n")[0])
    parser.add_argument("--images", type=int, default=100)
    parser.add_argument("--points", type=int, default=5000)
    parser.add_argument("--cameras", type=int, default=3, choices=(2, 3))
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", type=Path, help="also write the result as JSON")
    args = parser.parse_args(argv)
    try:
        import pycolmap  # noqa: F401
    except ImportError:
        print("pycolmap is not installed: pip install 'faisceau[bench]'", file=sys.stderr)
        return 2
    result = run(args.images, args.points, args.cameras, args.rounds, args.seed)
    s = result["start_costs"]
    print(f"{result['cameras']} cameras, {result['images']} images, {result['points']} "
          f"points, {result['observations']} observations; {result['rounds']} rounds")
    print(f"start cost: Faisceau {s['faisceau']:.12e}, pycolmap {s['pycolmap']:.12e} "
          f"(relative difference {s['relative_difference']:.1e})")
    print(table(result))
    if args.json:
        args.json.write_text(json.dumps(result, indent=2, default=float))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
