"""Time of one implicit Schur product S x (the CG iteration's main cost), per step dtype
and thread count, on a synthetic problem's Jacobian at its start.

    python -m bench.schur_product --synthetic 1000 200000 --threads 1 2 --repeat 40
    python -m bench.schur_product --synthetic 3000 600000 --threads 2 --orders file locality

Each (point order, dtype, threads) case builds its step once, then the cases' products are
interleaved round by round (the machine is shared); prints the fastest and the median of
each. `--orders`: the generator's point numbering (`file`, points at random) and/or the
solver's (`locality`, `solver.ordering`, what `solve` works on; the default).
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from bench.schur_profile import problem_jacobian
from solver.linear.blas import single_threaded_blas
from solver.linear.pcg import ImplicitSchurPCGSolver
from solver.options import SolverOptions
from solver.synthetic import make_synthetic


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--synthetic", nargs=2, type=int, default=[1000, 200000],
                        metavar=("CAMERAS", "POINTS"))
    parser.add_argument("--threads", nargs="+", type=int, default=[1, 2])
    parser.add_argument("--repeat", type=int, default=40)
    parser.add_argument("--orders", nargs="+", choices=["file", "locality"],
                        default=["locality"])
    args = parser.parse_args(argv)
    problem = make_synthetic(*args.synthetic).problem
    cases = []
    for order in args.orders:
        jac, residual = problem_jacobian(problem, np.dtype(np.float64),
                                         locality=order == "locality")
        diagonal = np.full(jac.shape[1], 1e-2)
        for threads in args.threads:
            for dtype in (np.float32, np.float64):
                solver = ImplicitSchurPCGSolver(jac.camera_index, jac.point_index,
                                                jac.num_cameras, jac.num_points,
                                                SolverOptions(num_threads=threads))
                _, _, operator = solver._prepare(jac, residual, diagonal,
                                                 np.zeros(jac.shape[1]), "", dtype)
                x = np.random.default_rng(0).standard_normal(9 * jac.num_cameras).astype(dtype)
                cases.append((f"{order} order, {np.dtype(dtype).name}, {threads} thread(s)",
                              operator, x, []))
    with single_threaded_blas():
        for _ in range(args.repeat):
            for _, operator, x, times in cases:
                t0 = time.perf_counter()
                operator.matvec(x)
                times.append(time.perf_counter() - t0)
    print(f"S x on synthetic {args.synthetic[0]}x{args.synthetic[1]} ({jac.shape[0] // 2} "
          f"observations), {type(cases[0][1].z).__name__}, {args.repeat} rounds")
    for name, _, _, times in cases:
        print(f"  {name}: fastest {1e3 * min(times):.1f} ms, median "
              f"{1e3 * float(np.median(times)):.1f} ms")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
