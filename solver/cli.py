"""`python -m solver`: solve a BAL file or a COLMAP model, or print its statistics.

Exit codes: 0 finished solve, 2 bad file or bad options, 1 other failures.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from .backends.compiled import aot_manifest, numba_available
from .backends.kernel_load import PRECISION_DTYPES, KernelLoad, load_kernels
from .bal import BALProblem, read_bal, write_bal
from .colmap_format import ColmapFormatError
from .errors import BALFormatError, DeviceError, SolverError
from .options_cli import add_option_flags, options_from_args
from .report import IterationReport, SolveSummary

if TYPE_CHECKING:
    from .colmap_convert import ColmapMapping
    from .colmap_format import ColmapModel
    from .colmap_model import ModelMapping
    from .model_problem import ModelSolveSummary

TABLE_HEADER = (f"{'iter':>4} {'cost':>13} {'cost_change':>11} {'|gradient|':>10} {'|step|':>10} "
                f"{'tr_ratio':>9} {'tr_radius':>9} {'ls_iter':>7} {'iter_time':>9} "
                f"{'total_time':>10}")


def table_line(r: IterationReport) -> str:
    """A Ceres-like progress line for one iteration."""
    return (f"{r.iteration:>4} {r.cost:>13.6e} {r.cost_change:>11.2e} "
            f"{r.gradient_max_norm:>10.2e} {r.step_norm:>10.2e} {r.relative_decrease:>9.2e} "
            f"{r.trust_region_radius:>9.2e} {r.linear_solver_iterations:>7d} "
            f"{r.iteration_time_s:>9.2e} {r.wall_time_s:>10.2e}"
            + ("" if r.step_accepted or r.iteration == 0 else "  (rejected)"))


def summary_text(s: SolveSummary) -> str:
    """A short human summary of a solve."""
    lines = [
        f"status: {s.status} ({s.message})",
        f"cameras {s.num_cameras}, points {s.num_points}, observations {s.num_observations}",
        f"linear solver {s.linear_solver}, precision {s.precision}",
        f"initial cost {s.initial_cost:.6e}, final cost {s.final_cost:.6e}",
        f"iterations {s.iterations} ({s.successful_iterations} successful), "
        f"wall time {s.wall_time_s:.3f} s",
        f"time: preprocessing {s.preprocessing_time_s:.3f} s, residuals {s.residual_time_s:.3f} s, "
        f"jacobians {s.jacobian_time_s:.3f} s, linear solver {s.linear_solver_time_s:.3f} s",
    ]
    if s.kernel_load_time_s is not None:
        lines.append(KernelLoad(s.kernel_load_time_s, s.kernels_compiled or 0,
                                ahead_of_time=aot_manifest() is not None).describe())
    if s.rms_reprojection_error_px is not None:
        lines.append(f"RMS reprojection error {s.rms_reprojection_error_px:.4f} px, "
                     f"chi2 {s.chi2:.6e}, dof {s.degrees_of_freedom}, outliers {s.num_outliers}")
    if s.covariance_info is not None:
        info = s.covariance_info
        lines.append(f"covariance ({info['method']}, rank {info['rank']}) in "
                     f"{info['wall_time_s']:.3f} s; variance factor {s.variance_factor:.6g} "
                     "(not applied)")
    return "\n".join(lines)


OUT_FORMATS = ("bal", "ply", "npz", "colmap-text", "colmap-bin")


def out_format(out: Path, given: str | None,
               mapping: ColmapMapping | ModelMapping | None) -> str:
    """The format to write: `given`, else from the suffix (.ply, .npz, .bal/.txt/.bz2/.gz:
    BAL), else a COLMAP model in the input's own format for a COLMAP input, else BAL."""
    if given:
        return given
    suffixes = "".join(out.suffixes).lower()
    for suffix, fmt in ((".ply", "ply"), (".npz", "npz")):
        if suffixes.endswith(suffix):
            return fmt
    if mapping is None or suffixes.endswith((".bal", ".txt", ".bz2", ".gz")):
        return "bal"
    return "colmap-bin" if mapping.model.format == "binary" else "colmap-text"


def write_solution(problem: BALProblem, summary: SolveSummary, out: Path,
                   fmt: str | None = None, mapping: ColmapMapping | None = None) -> None:
    """Write the solution to `out` in `fmt` (see out_format): a file for bal, ply and npz,
    a folder of cameras, images and points3D for colmap-text and colmap-bin (written back
    into the model it came from when the input was one)."""
    fmt = out_format(out, fmt, mapping)
    if fmt in ("colmap-text", "colmap-bin"):
        from .colmap import solution_model, write_model

        write_model(solution_model(problem, summary.cameras, summary.points, mapping,
                                   "text" if fmt == "colmap-text" else "binary"), out)
        return
    from .export import npz_bytes, ply_bytes  # scipy.spatial: ~0.3 s, only for --out

    if fmt == "ply":
        out.write_bytes(ply_bytes(summary.points, summary.cameras))
    elif fmt == "npz":
        out.write_bytes(npz_bytes(summary.cameras, summary.points))
    else:
        write_bal(problem.with_solution(summary.cameras, summary.points), out)


def _warn_behind(behind: int, total: int) -> None:
    if behind:
        print(f"warning: {behind} of {total} observations have their point behind the "
              "camera: COLMAP counts their residuals as zero, Faisceau counts them "
              "(docs/colmap.md)", file=sys.stderr)


def read_problem(path: str, observation_sigma_px: float = 1.0, *,
                 model: ColmapModel | None = None
                 ) -> tuple[BALProblem, ColmapMapping | None]:
    """A BAL file, or the COLMAP model in a folder with its mapping back (one BAL camera
    per image; per-observation sigmas from its observation_sigmas.txt, if any)."""
    if not Path(path).is_dir():
        return read_bal(path), None
    from .colmap import read_problem as read_colmap
    from .colmap_convert import behind_camera

    problem, mapping = read_colmap(path, observation_sigma_px, model=model)
    _warn_behind(int(behind_camera(problem).sum()), problem.num_observations)
    return problem, mapping


def shared_path_reason(args: argparse.Namespace) -> tuple[ColmapModel | None, str | None]:
    """For a COLMAP model folder: the model, and why it takes the shared-intrinsics path
    (None: the per-image BAL path, because no camera needs sharing or --split-cameras)."""
    if not Path(args.file).is_dir():
        return None, None
    from .colmap import read_model, shared_intrinsics_reason

    model = read_model(args.file)
    return model, None if args.split_cameras else shared_intrinsics_reason(model)


def _emitter(report: str):
    if report == "jsonl":
        def emit(r: IterationReport) -> None:
            print(r.model_dump_json(), flush=True)
    else:
        print(TABLE_HEADER)

        def emit(r: IterationReport) -> None:
            print(table_line(r), flush=True)
    return emit


def _print_summary(args: argparse.Namespace, summary: SolveSummary, path: str | None) -> None:
    """The summary record (jsonl, with the path on stderr) or text, with the path line."""
    if args.report == "jsonl":
        print(json.dumps(summary.record()), flush=True)
        if path:
            print(path, file=sys.stderr)
        return
    if args.report == "table":
        print(f"\n{summary.full_report()}\n")
    print(summary_text(summary) + (f"\n{path}" if path else ""))


SPLIT_HINT = "use --split-cameras to solve one BAL camera per image"


def _solve_shared(args: argparse.Namespace, options, model: ColmapModel, reason: str) -> int:
    """A COLMAP model with shared intrinsics: solve_model, cameras kept shared."""
    from .colmap import read_shared_problem
    from .model_problem import check_model_solve, fixed_mask, solve_model

    if args.covariance_file:
        print(f"error: --covariance is not available for shared intrinsics ({reason}): "
              f"{SPLIT_HINT}", file=sys.stderr)
        return 2
    problem, mapping = read_shared_problem(args.file, options.observation_sigma_px,
                                           model=model)
    fmt = out_format(Path(args.out), args.out_format, mapping) if args.out else None
    try:
        fixed_mask(problem, options)
    except SolverError as err:
        print(f"error: invalid options: {err}", file=sys.stderr)
        return 2
    what = "invalid options"
    try:
        check_model_solve(problem, options)
        if fmt in ("bal", "npz"):
            what = f"--out-format {fmt}"
            problem.to_bal(mapping.camera_ids)
    except SolverError as err:
        print(f"error: {what}: {err} (shared intrinsics, because {reason}; {SPLIT_HINT}, "
              "or see docs/camera-models.md)", file=sys.stderr)
        return 2
    _warn_behind(int(problem.behind_camera().sum()), problem.num_observations)
    summary = solve_model(problem, options, _emitter(args.report))
    path = (f"path: shared intrinsics ({problem.num_cameras} cameras, {problem.num_images} "
            f"images; {reason}); --split-cameras gives one BAL camera per image")
    _print_summary(args, summary, path)
    if args.out:
        write_shared_solution(summary, Path(args.out), fmt, mapping)
    return 1 if summary.status == "failure" else 0


def write_shared_solution(summary: ModelSolveSummary, out: Path, fmt: str,
                          mapping: ModelMapping) -> None:
    """Write a shared-intrinsics solution: colmap-text/colmap-bin with cameras kept
    shared, bal and npz through one BAL camera per image (BAL-like camera models only),
    ply with the points and the images' centres."""
    solution = summary.problem
    if fmt in ("colmap-text", "colmap-bin"):
        from .colmap_format import write_model
        from .colmap_model import model_to_colmap

        write_model(model_to_colmap(mapping, solution), out,
                    "text" if fmt == "colmap-text" else "binary")
        return
    from .export import npz_bytes, ply_bytes

    if fmt == "ply":
        cams = np.zeros((solution.num_images, 9))
        cams[:, :6] = solution.bal_poses()  # the centres: ply_bytes reads only the pose
        out.write_bytes(ply_bytes(solution.points, cams))
        return
    bal = solution.to_bal(mapping.camera_ids)
    if fmt == "npz":
        out.write_bytes(npz_bytes(bal.cameras, bal.points))
    else:
        write_bal(bal, out)


def _solve(args: argparse.Namespace) -> int:
    try:
        options = options_from_args(args, **(
            {"covariance": True} if args.covariance_file else {}))
    except ValueError as err:
        print(f"error: invalid options: {err}", file=sys.stderr)
        return 2
    model, reason = shared_path_reason(args)
    if reason is not None:
        return _solve_shared(args, options.model_copy(update={"covariance": False}), model,
                             reason)
    if options.device != "cpu":
        from .backends.opencl import select_device
        select_device(options.device)  # a DeviceError before any output, not mid-table
    try:
        problem, mapping = read_problem(args.file, options.observation_sigma_px, model=model)
    except ColmapFormatError as err:
        if args.split_cameras and ("camera model" in err.reason or "fx" in err.reason):
            print(f"error: {err} (with --split-cameras; without it, SIMPLE_PINHOLE, PINHOLE, "
                  "SIMPLE_RADIAL, RADIAL and OPENCV cameras are refined with shared "
                  "intrinsics)", file=sys.stderr)
            return 2
        raise
    from .backends.compiled import use_compiled
    from .bundle import fixed_parameters, solve, with_covariance

    try:
        fixed_parameters(problem, options)
    except SolverError as err:
        print(f"error: invalid options: {err}", file=sys.stderr)
        return 2
    from .linear.factory import resolve_name

    # The kernels of this precision and step solver load (or compile, on an empty cache)
    # before the solve's clock starts; the summary reports it, so a cold start reads apart
    # from a warm one.
    load = (load_kernels(PRECISION_DTYPES[options.precision],
                         (resolve_name(options, problem.num_cameras),))
            if options.device == "cpu" and use_compiled(options.cpu_kernels) else None)

    emit = _emitter(args.report)
    summary = solve(problem, options.model_copy(update={"covariance": False}), emit)
    refused = None
    if options.covariance:
        # After the solve, so that a refused covariance still leaves the solution.
        try:
            summary = with_covariance(summary, problem, options)
        except SolverError as err:
            refused = err
    if load is not None:
        summary = summary.model_copy(update={"kernel_load_time_s": load.seconds,
                                             "kernels_compiled": load.compiled})
    path = None if mapping is None else (
        "path: one BAL camera per image" + (" (--split-cameras)" if args.split_cameras
                                            else " (no camera is shared, all are BAL-like)"))
    _print_summary(args, summary, path)
    if args.out:
        write_solution(problem, summary, Path(args.out), args.out_format, mapping)
    if refused is not None:
        print(f"error: {refused}", file=sys.stderr)
        return 2
    if args.covariance_file:
        Path(args.covariance_file).write_bytes(summary.covariance.npz_bytes())
    return 1 if summary.status == "failure" else 0


def _info(args: argparse.Namespace) -> int:
    model, reason = shared_path_reason(args)
    if reason is not None:
        from .colmap import read_shared_problem

        info = read_shared_problem(args.file, model=model)[0].info()
    else:
        info = read_problem(args.file, model=model)[0].info()
    print(json.dumps(info, indent=2) if args.json else "\n".join(
        f"{key}: {value}" for key, value in info.items()))
    return 0


def _kernels(args: argparse.Namespace) -> int:
    """Build the ahead-of-time kernel module; where that fails, or with FAISCEAU_KERNELS=jit,
    also fill numba's disk cache."""
    if not numba_available():
        print("numba is not installed: the CPU runs the numpy kernels (pip install numba)")
        return 0
    from .backends.aot_build import build

    built = build()
    print(built.describe())
    aot_manifest.cache_clear()
    if aot_manifest() is None:    # not built, or FAISCEAU_KERNELS=jit: fill numba's cache
        load = load_kernels()
        print(load.describe() if load else "no compiled kernels can run here")
    return 0


def _devices(args: argparse.Namespace) -> int:
    from .backends.opencl import devices, unusable_devices

    found = devices()
    for d in unusable_devices():
        print(f"left out {d['spec']} ({d['platform']} / {d['device']}): it cannot build "
              f"OpenCL kernels: {d['error']}", file=sys.stderr)
    if args.json:
        print(json.dumps(found, indent=2))
    elif not found:
        print("no OpenCL devices (pip install 'faisceau[opencl]' for pyopencl and PoCL); "
              "device=cpu is always available")
    else:
        for d in found:
            print(f"{d['spec']:<12} {d['type']:<12} fp64={'yes' if d['fp64'] else 'no':<3} "
                  f"{d['global_memory_bytes'] / 2**30:7.1f} GiB  {d['platform']} / "
                  f"{d['device']}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m solver", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    p_solve = sub.add_parser("solve", help="bundle-adjust a BAL file (plain, .bz2 or .gz) "
                             "or a COLMAP model (a folder of cameras, images, points3D)")
    p_solve.add_argument("file", help="a BAL file or a COLMAP model folder (.txt or .bin)")
    p_solve.add_argument("--out", help="write the solution: a file (.bal/.txt, .ply, .npz) "
                         "or a COLMAP model folder")
    p_solve.add_argument("--out-format", choices=OUT_FORMATS, default=None,
                         help="format of --out (default: from its suffix; a COLMAP input "
                         "without one is written back as a model in its own format)")
    p_solve.add_argument(
        "--report", choices=["table", "brief", "jsonl"], default="table",
        help="table: the iteration table, the full report (the items of Ceres' "
        "FullReport) and a short summary; brief: the table and the short summary; jsonl: "
        "the iteration and summary records, one per line")
    p_solve.add_argument(
        "--covariance", dest="covariance_file", metavar="FILE.npz",
        help="compute the covariance of the solution (options.covariance) and write it: "
        "cameras (n, 9, 9) and points (m, 3, 3), see docs/covariance.md")
    p_solve.add_argument(
        "--split-cameras", action="store_true",
        help="COLMAP input: solve one BAL camera per image (the covariance and every "
        "output; a shared camera is split where its images' intrinsics come apart) "
        "instead of shared intrinsics, which a model takes by default when a camera is "
        "shared by several images or is not BAL-like (OPENCV, PINHOLE with fx != fy); "
        "see docs/camera-models.md")
    add_option_flags(p_solve, exclude=("covariance",))
    p_solve.set_defaults(run=_solve)
    p_info = sub.add_parser("info", help="counts and observation statistics of a BAL file")
    p_info.add_argument("file", help="a BAL file or a COLMAP model folder")
    p_info.add_argument("--split-cameras", action="store_true",
                        help="COLMAP input: count one BAL camera per image")
    p_info.add_argument("--json", action="store_true")
    p_info.set_defaults(run=_info)
    p_kernels = sub.add_parser(
        "kernels", help="compile the CPU kernels ahead of time now (an install, an image "
        "build, a CI step), so that no solve or worker start pays for it")
    p_kernels.set_defaults(run=_kernels)
    p_devices = sub.add_parser("devices", help="OpenCL platforms and devices (for --device)")
    p_devices.add_argument("--json", action="store_true")
    p_devices.set_defaults(run=_devices)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Run the solver CLI; returns the exit code."""
    args = build_parser().parse_args(argv)
    try:
        return args.run(args)
    except BALFormatError as err:
        print(f"error: {getattr(args, 'file', '')}: {err}", file=sys.stderr)
        return 2
    except (ColmapFormatError, DeviceError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    except BrokenPipeError:
        # The reader went away (`... | head`): not an error; keep Python from reporting the
        # failed flush of stdout at exit.
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0
    except OSError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    except Exception as err:  # noqa: BLE001 - the CLI reports any failure as exit 1
        print(f"error: {type(err).__name__}: {err}", file=sys.stderr)
        return 1
