"""Device × precision benchmark: numpy vs each OpenCL device, × the precision
strategies, × the shared problems and a synthetic series. Every case is a full
`solver.solve` (linear_solver=pcg, the one step solver on OpenCL) in a fresh subprocess.

    python -m bench.device_bench --device opencl:0:0              # CPU + PoCL, defaults
    python -m bench.device_bench --problems ladybug --synthetic 20x2000 --max-iterations 3
    python -m bench.device_bench ... --write docs/benchmarks.md   # the `device` block
    python -m bench.device_bench --print rows.jsonl [--write docs/benchmarks.md]

Per case: final cost (re-evaluated in float64 with the benchmark's BAL cost), its gap to
C*, time to 1.001·C* (first iteration report at or below it, time from the start of
`solve`), seconds per iteration split by stage (residual / Jacobian / linear solver, from
the SolveSummary), and the child's peak RSS (host memory: it holds PoCL's device
buffers, not a GPU's). C* is the final cost of a longer float64 pcg reference run
(`--reference-iterations`, on `--reference-device`, numpy by default) or a value given by
`--reference NAME=COST`; the table says which. `--cpu-baselines auto` adds numpy float64
rows of other step solvers; the Ceres SPARSE_SCHUR row (`bench.ceres_ref`, 2 threads)
says so when pycolmap is not importable (`--no-ceres` drops it). The OpenCL context is
created before the timed solve (like pycolmap's import for Ceres), and a tiny unrecorded
solve per OpenCL device and precision builds the kernels first (the drivers cache them on
disk), so no case pays their build.

`--json FILE` writes the rows, `--append FILE` adds each as one JSON line as it finishes,
`--print FILE` renders such a file; `bench/gpu.sh` drives it on a GPU machine.
Never run as a test.
"""

from __future__ import annotations

import argparse
import importlib
import importlib.util
import json
import re
import shlex
import sys
import time
from pathlib import Path
from types import SimpleNamespace
from typing import Any

from bench import compare, markdown, metrics, problems

NAMED = {"ladybug": compare.REAL_FILES[0], "trafalgar": compare.REAL_FILES[1]}
PRECISIONS = ("float64", "float32", "mixed", "float32-then-float64")
THRESHOLD = metrics.TOLERANCES[0]
CERES = "ceres_sparse_schur"
BLOCK = "device"
WARM_UP_SPEC = problems.synthetic_spec(10, 500)
_SYNTHETIC = re.compile(r"(\d+)x(\d+)")


def problem_spec(token: str) -> str:
    """A `bench.problems` spec from `ladybug`, `trafalgar`, `CAMERASxPOINTS` or a BAL path."""
    match = _SYNTHETIC.fullmatch(token)
    if match:
        return problems.synthetic_spec(int(match[1]), int(match[2]))
    return NAMED.get(token, token)


def run_case(case: dict[str, Any]) -> dict[str, Any]:
    """One case in a fresh `python -m bench.run_one` process (`compare.run_child`)."""
    ns = SimpleNamespace(max_iterations=case["max_iterations"],
                         time_limit=case["time_limit_s"], threads=case.get("threads", 2))
    if case["solver"] == CERES:
        return {**compare.run_child("ceres", case["spec"], False, ns), **case,
                "device_type": "cpu"}
    solver = f"faisceau:{case['solver']}:{case['precision']}:{case['device']}"
    return {**compare.run_child(solver, case["spec"], False, ns), **case}


def plan(spec: str, args: argparse.Namespace) -> list[dict[str, Any]]:
    """The cases of one problem, in run (and table) order; the reference first."""
    base = {"problem": problems.label(spec), "spec": spec,
            "max_iterations": args.max_iterations, "time_limit_s": args.time_limit}
    given = reference_value(spec, args.reference)
    cases = []
    if given is None:
        cases.append({**base, "role": "reference", "device": args.reference_device,
                      "solver": "pcg", "precision": "float64",
                      "max_iterations": args.reference_iterations,
                      "time_limit_s": args.reference_time_limit})
    devices = ([] if args.no_cpu else ["cpu"]) + (args.device or [])
    for device in devices:
        cases += [{**base, "role": "case", "device": device, "solver": "pcg", "precision": p}
                  for p in args.precisions]
        if device == "cpu":
            cases += [{**base, "role": "baseline", "device": "cpu", "solver": s,
                       "precision": "float64"} for s in args.cpu_baselines]
    if not args.no_ceres:
        cases.append({**base, "role": "ceres", "device": "cpu", "solver": CERES,
                      "precision": "float64", "threads": args.ceres_threads})
    if given is not None:
        cases = [{**c, "c_star": given, "c_star_source": "given by --reference"}
                 for c in cases]
    return cases


def reference_value(spec: str, given: list[str]) -> float | None:
    """The C* given for this problem by `--reference NAME=COST` (NAME: token or label)."""
    for item in given:
        name, _, value = item.partition("=")
        if problem_spec(name) == spec or name == problems.label(spec):
            return float(value)
    return None


def c_star(rows: list[dict[str, Any]]) -> tuple[float | None, str]:
    """C* of one problem's rows and where it comes from."""
    for r in rows:
        if "c_star" in r:
            return r["c_star"], r["c_star_source"]
    ref = next((r for r in rows if r.get("role") == "reference"), None)
    if ref is None:
        return None, "no reference run"
    if "error" in ref:
        return None, f"reference run failed: {ref['error']}"
    return ref["final_cost"], (f"final cost of the float64 pcg reference run on "
                               f"{_device_label(ref)} "
                               f"(cap {ref['max_iterations']} iterations: "
                               f"{ref['iterations']}, {ref['status']})")


def time_to_threshold(row: dict[str, Any], star: float | None) -> tuple[float, int] | None:
    """(seconds, iteration) at which the row's trace first reached THRESHOLD·C*."""
    if star is None or "error" in row or not metrics.objective_matches(row):
        return None
    return metrics.time_to(row["trace"], THRESHOLD * star)


def _fmt(value: float | None, spec: str = ".3g") -> str:
    return "-" if value is None else format(value, spec)


def _device_label(r: dict[str, Any]) -> str:
    """numpy, Ceres with its threads, or the OpenCL spec with the device's name if known."""
    if r.get("role") == "ceres":
        return f"Ceres, {r.get('threads', '?')} threads"
    if r["device"] == "cpu":
        return "numpy"
    return f"{r['device']} ({r['device_name']})" if "device_name" in r else r["device"]


def _float64_row(rows: list[dict[str, Any]], row: dict[str, Any]) -> dict[str, Any] | None:
    """The pcg float64 case on the same device as `row`."""
    return next((r for r in rows if r.get("role") == "case" and r["device"] == row["device"]
                 and r["precision"] == "float64" and "error" not in r), None)


def problem_table(rows: list[dict[str, Any]]) -> str:
    """One problem's markdown table (heading with sizes and C*)."""
    star, source = c_star(rows)
    sizes = next((r["sizes"] for r in rows if "sizes" in r), None)
    size_text = ("sizes unknown" if sizes is None
                 else f"{sizes[0]} cameras, {sizes[1]} points, {sizes[2]} observations")
    lines = [f"#### {rows[0]['problem']}", "",
             f"{size_text}; C* = {_fmt(star, '.7e')}: {source}", "",
             f"| device | solver | precision | iterations | status | final cost | final/C* − 1 "
             f"| to {THRESHOLD}·C* | × float64 | × Ceres | s / it | resid / jac / linear s/it "
             f"| peak RSS MiB (Δ) |",
             "| --- | --- | --- | ---: | --- | ---: | ---: | ---: | ---: | ---: | ---: | --- "
             "| ---: |"]
    ceres = next((r for r in rows if r.get("role") == "ceres"), None)
    ceres_hit = time_to_threshold(ceres, star) if ceres else None
    for r in rows:
        device = _device_label(r)
        solver = {"reference": "pcg (reference)", "ceres": CERES}.get(r.get("role"),
                                                                       r["solver"])
        if r.get("role") != "ceres" and r.get("linear_solver_used") not in (None, r["solver"]):
            solver += f" → {r['linear_solver_used']}"
        if "error" in r:
            lines.append(f"| {device} | {solver} | {r['precision']} | - | {r['error']} |"
                         + " - |" * 8)
            continue
        hit = time_to_threshold(r, star)
        reached = ("n/a (objective differs)" if not metrics.objective_matches(r)
                   else "-" if hit is None else f"{hit[0]:.3g} s (it {hit[1]})")
        f64 = None if r.get("role") == "ceres" else _float64_row(rows, r)
        f64_hit = time_to_threshold(f64, star) if f64 else None
        per_it = max(r["iterations"], 1)
        stages = " / ".join(_fmt(r["stages"].get(k, 0.0) / per_it, ".3f")
                            for k in ("residual", "jacobian", "linear"))
        gap = None if star is None else r["final_cost"] / star - 1
        peak, base = r.get("peak_rss_mb"), r.get("baseline_rss_mb") or 0.0
        memory = "-" if peak is None else f"{peak:.0f} ({peak - base:.0f})"
        status = r["status"] + (f" ({' + '.join(r['phases'])})" if len(r.get("phases", ())) > 1
                                else "")
        lines.append(
            f"| {device} | {solver} | {r['precision']} | {r['iterations']} | {status} "
            f"| {r['final_cost']:.7e} | {_fmt(gap, '+.1e')} | {reached} "
            f"| {_fmt(metrics.ratio(hit and hit[0], f64_hit and f64_hit[0]), '.2f')} "
            f"| {_fmt(metrics.ratio(hit and hit[0], ceres_hit and ceres_hit[0]), '.2f')} "
            f"| {r['wall_time_s'] / per_it:.3f} | {stages} | {memory} |")
    if ceres and "error" not in ceres and not metrics.objective_matches(ceres):
        lines += ["", "Ceres' objective is not the BAL cost here (COLMAP zeroes the residuals "
                  "of points behind the camera): `bench.compare`'s front-only variant compares "
                  "with it."]
    return "\n".join(lines)


def group(rows: list[dict[str, Any]]) -> dict[str, list[dict[str, Any]]]:
    """Rows by problem label, in first-seen order."""
    out: dict[str, list[dict[str, Any]]] = {}
    for r in rows:
        out.setdefault(r["problem"], []).append(r)
    return out


def _synthetic_size(rows: list[dict[str, Any]]) -> int:
    """Observations of a synthetic problem's rows (0 for a file: not in the series)."""
    if not rows[0]["spec"].startswith(problems.SYNTHETIC_PREFIX):
        return 0
    return next((r["sizes"][2] for r in rows if "sizes" in r), 0)


def _cases(rows: list[dict[str, Any]], where) -> list[dict[str, Any]]:
    """The finished pcg case rows for which `where(row)` holds."""
    return [r for r in rows if r.get("role") == "case" and "error" not in r and where(r)]


def _largest(groups: list[list[dict[str, Any]]], where) -> list[dict[str, Any]] | None:
    """The largest synthetic problem with a finished case row for which `where` holds."""
    usable = [g for g in groups if _synthetic_size(g) and _cases(g, where)]
    return max(usable, key=_synthetic_size) if usable else None


def cpu_target(groups: list[list[dict[str, Any]]]) -> str:
    """mixed / float64 on numpy, largest synthetic problem (target ≤ 0.7)."""
    g = _largest(groups, lambda r: r["device"] == "cpu")
    pick = {r["precision"]: r for r in _cases(g or [], lambda r: r["device"] == "cpu")}
    if "mixed" not in pick or "float64" not in pick:
        return "- CPU (numpy): no synthetic problem with numpy mixed and float64 rows."
    star = c_star(g)[0]
    m, f = pick["mixed"], pick["float64"]
    hm, hf = time_to_threshold(m, star), time_to_threshold(f, star)
    per = metrics.ratio(m["wall_time_s"] / max(m["iterations"], 1),
                        f["wall_time_s"] / max(f["iterations"], 1))
    return (f"- CPU (numpy), {g[0]['problem']}: mixed / float64 time to {THRESHOLD}·C* = "
            f"{_fmt(metrics.ratio(hm and hm[0], hf and hf[0]), '.2f')}, per iteration = "
            f"{_fmt(per, '.2f')} (target ≤ 0.7).")


def gpu_target(groups: list[list[dict[str, Any]]]) -> str:
    """Fastest GPU row vs Ceres, largest synthetic problem with GPU rows (target ≥ 5×)."""
    g = _largest(groups, lambda r: r.get("device_type") == "gpu")
    if g is None:
        return "- GPU: no GPU rows on a synthetic problem in this run."
    star = c_star(g)[0]
    hits = [(h[0], r) for r in _cases(g, lambda r: r.get("device_type") == "gpu")
            if (h := time_to_threshold(r, star)) is not None]
    if not hits:
        return f"- GPU, {g[0]['problem']}: no GPU run reached {THRESHOLD}·C*."
    best, r = min(hits, key=lambda h: h[0])
    head = (f"- GPU, {g[0]['problem']}: fastest to {THRESHOLD}·C* {best:.3g} s "
            f"({_device_label(r)}, {r['precision']})")
    ceres = next((r for r in g if r.get("role") == "ceres"), None)
    ceres_hit = time_to_threshold(ceres, star) if ceres else None
    if ceres_hit is None:
        why = ceres["error"] if ceres and "error" in ceres else "no Ceres time in this run"
        return (f"{head}; Ceres: {why} (compare with the Ceres row of this problem in a CPU "
                "run; target 5× faster).")
    return (f"{head}, Ceres {ceres_hit[0]:.3g} s: {ceres_hit[0] / best:.1f}× faster "
            "(target ≥ 5×).")


def targets(rows: list[dict[str, Any]]) -> list[str]:
    """The issue's two targets, read off the largest synthetic problem of these rows."""
    groups = list(group(rows).values())
    return ["Targets:", "", cpu_target(groups), gpu_target(groups)]


def render(rows: list[dict[str, Any]]) -> str:
    """All problem tables and the target lines."""
    parts = [problem_table(g) for g in group(rows).values()]
    return "\n\n".join([*parts, "\n".join(targets(rows))])


def block(rows: list[dict[str, Any]], command: str) -> str:
    """The `device` block of docs/benchmarks.md: the commands and machines of the rows
    (rows collected elsewhere, e.g. by gpu.sh, keep their own), then the tables."""
    sources = dict.fromkeys((r.get("command", command), r.get("machine", "")) for r in rows)
    parts = [f"`{cmd}`\n\n{machine}" for cmd, machine in sources]
    return (f"### Device × precision (`bench/device_bench.py`)\n\nWritten by `{command}` "
            f"({time.strftime('%Y-%m-%d %H:%M %Z')}) from the rows of:\n\n"
            + "\n\n".join(parts) + f"\n\n{render(rows)}\n")


def read_rows(path: Path) -> list[dict[str, Any]]:
    """The rows of a JSON-lines file written by `--append`."""
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def parse_args(argv: list[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", action="append",
                        help="an OpenCL device option value (opencl, opencl:P:D); repeatable")
    parser.add_argument("--no-cpu", action="store_true", help="no numpy pcg/baseline rows")
    parser.add_argument("--problems", nargs="*", default=["ladybug", "trafalgar"],
                        help="ladybug, trafalgar or BAL file paths")
    parser.add_argument("--synthetic", nargs="*", default=["200x40000", "1000x200000"],
                        help="synthetic sizes CAMERASxPOINTS (6 observations per point)")
    parser.add_argument("--precisions", nargs="+", default=list(PRECISIONS),
                        choices=PRECISIONS)
    parser.add_argument("--cpu-baselines", nargs="*", default=["auto"],
                        help="extra numpy float64 rows with these linear solvers")
    parser.add_argument("--max-iterations", type=int, default=50)
    parser.add_argument("--time-limit", type=float, default=40.0,
                        help="max_wall_time_s of each case")
    parser.add_argument("--reference", action="append", default=[], metavar="NAME=COST",
                        help="C* of a problem (token or label); skips its reference run")
    parser.add_argument("--reference-iterations", type=int, default=100)
    parser.add_argument("--reference-time-limit", type=float, default=120.0)
    parser.add_argument("--reference-device", default="cpu")
    parser.add_argument("--no-ceres", action="store_true", help="no Ceres row")
    parser.add_argument("--ceres-threads", type=int, default=2)
    parser.add_argument("--budget-s", type=float, default=float("inf"),
                        help="cases not started within this many seconds are skipped")
    parser.add_argument("--no-warm-up", action="store_true",
                        help="skip the kernel-building warm-up (kernels already cached)")
    parser.add_argument("--json", type=Path, help="write the rows to this file")
    parser.add_argument("--append", type=Path, help="append each row as a JSON line")
    parser.add_argument("--print", dest="print_file", type=Path,
                        help="only render the rows of this JSON-lines file")
    parser.add_argument("--write", type=Path, help="replace the device block of this file")
    return parser.parse_args(argv)


def warm_up(devices: list[str], precisions: list[str]) -> None:
    """Solve a tiny problem once per OpenCL device and precision, unrecorded, so the
    kernels are built (and in the driver's disk cache) before the first timed case."""
    for device in dict.fromkeys(d for d in devices if d != "cpu"):
        for precision in precisions:
            row = run_case({"problem": "warm-up", "spec": WARM_UP_SPEC, "device": device,
                            "solver": "pcg", "precision": precision, "max_iterations": 2,
                            "time_limit_s": 60.0})
            if "error" in row:
                print(f"warm-up on {device}, {precision}: {row['error']}", file=sys.stderr)


def run_all(args: argparse.Namespace, command: str) -> list[dict[str, Any]]:
    """Every case of every problem, each row printed (and appended) as it finishes, each
    stamped with this command and machine."""
    start = time.monotonic()
    stamp = {"command": command, "machine": markdown.machine_info()}
    if not args.no_warm_up:
        warm_up([args.reference_device, *(args.device or [])], args.precisions)
    ceres_missing = importlib.util.find_spec("pycolmap") is None
    specs = ([problem_spec(t) for t in args.problems]
             + [problem_spec(t) for t in args.synthetic])
    rows = []
    for spec in specs:
        for case in plan(spec, args):
            left = args.budget_s - (time.monotonic() - start)
            if case["solver"] == CERES and ceres_missing:
                row = {**case, "error": "pycolmap not importable on this machine"}
            elif left < 10:
                row = {**case, "error": "skipped: --budget-s spent"}
            else:
                case["time_limit_s"] = min(case["time_limit_s"], left)
                row = run_case(case)
            row.update(stamp)
            rows.append(row)
            print(json.dumps({k: v for k, v in row.items() if k not in ("trace", "machine")}),
                  flush=True)
            if args.append:
                with args.append.open("a") as out:
                    out.write(json.dumps(row) + "\n")
    return rows


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    args = parse_args(argv)
    command = "python -m bench.device_bench " + shlex.join(argv)
    rows = read_rows(args.print_file) if args.print_file else run_all(args, command)
    markdown.publish(render(rows), rows, args.json, args.write, BLOCK,
                     lambda: block(rows, command))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
