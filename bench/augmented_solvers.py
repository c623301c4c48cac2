"""Measurements behind the minres and sparse_qr step solvers (docs/architecture.md, "Step
solvers").

    python -m bench.augmented_solvers accept FILE [--precisions float64 float32]
    python -m bench.augmented_solvers preconditioners FILE
    python -m bench.augmented_solvers minres-loop FILE [--iterations 100] [--rounds 3]
    python -m bench.augmented_solvers qr FILE [--rounds 4]

`accept`: C* (cholmod with tight tolerances) and each of cholmod, minres, sparse_qr with
default options, as cost / C*. `preconditioners`: default minres solves with each block
preconditioner. `minres-loop`: `minres.minres` against scipy's minres on one LM step's
augmented system (same operator and preconditioner, one BLAS thread), a fixed number of
iterations. `qr`: one LM step's QR by sparseqr's C API with the analysis kept (per
ordering), by `sparseqr.solve` (analysis redone) and by pyspqr when installed,
interleaved in rounds.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import statistics
import sys
import time
from typing import Any

import numpy as np
import scipy.sparse as sp

from solver import SolverOptions, read_bal, solve
from solver.linear import minres as minres_module
from solver.linear.base import PerSolveOptions
from solver.linear.blas import single_threaded_blas
from solver.linear.minres import MinresSolver, SplitJacobian
from solver.linear.preconditioners import AugmentedSchurPreconditioner
from solver.linear.sparse_qr import SparseQRSolver

TIGHT = {"function_tolerance": 1e-14, "gradient_tolerance": 1e-16,
         "parameter_tolerance": 1e-14, "max_iterations": 300}


def linearization(problem: Any, iterations: int) -> tuple[Any, np.ndarray, PerSolveOptions]:
    """(J, r, per-solve options) of the last step of a minres solve of `iterations`."""
    seen: list[tuple[Any, np.ndarray, PerSolveOptions]] = []
    original = MinresSolver.solve

    def record(self: MinresSolver, jacobian: Any, residual: np.ndarray,
               per_solve: PerSolveOptions) -> Any:
        seen.append((jacobian, residual.copy(), per_solve))
        return original(self, jacobian, residual, per_solve)

    MinresSolver.solve = record
    try:
        solve(problem, SolverOptions(linear_solver="minres", max_iterations=iterations))
    finally:
        MinresSolver.solve = original
    return seen[-1]


def accept(problem: Any, precisions: list[str]) -> None:
    best = solve(problem, SolverOptions(linear_solver="cholmod", **TIGHT)).final_cost
    print(f"C* = {best!r} (cholmod, tight tolerances)")
    for name in ("cholmod", "minres", "sparse_qr"):
        for precision in precisions:
            t0 = time.perf_counter()
            summary = solve(problem, SolverOptions(linear_solver=name, precision=precision))
            print(f"{name} {precision}: cost {summary.final_cost!r} = "
                  f"{summary.final_cost / best:.7f} C*, {summary.status}, "
                  f"{summary.iterations} iterations, {time.perf_counter() - t0:.2f} s",
                  flush=True)


def preconditioners(problem: Any) -> None:
    defaults = MinresSolver.__init__.__defaults__
    try:
        for name in minres_module.PRECONDITIONERS:
            MinresSolver.__init__.__defaults__ = (None, name)
            t0 = time.perf_counter()
            summary = solve(problem, SolverOptions(linear_solver="minres"))
            print(f"{name}: cost {summary.final_cost!r}, {summary.status}, "
                  f"{summary.iterations} iterations, {time.perf_counter() - t0:.2f} s",
                  flush=True)
    finally:
        MinresSolver.__init__.__defaults__ = defaults


def minres_loop(problem: Any, iterations: int, rounds: int) -> None:
    from scipy.sparse.linalg import LinearOperator
    from scipy.sparse.linalg import minres as scipy_minres

    jacobian, residual, per_solve = linearization(problem, 5)
    m, n = jacobian.shape
    split = SplitJacobian(jacobian)
    block = AugmentedSchurPreconditioner(np.float64)
    block.update(jacobian, split, per_solve.D)
    d_sq = np.square(per_solve.D)

    def operator(z: np.ndarray) -> np.ndarray:
        out = np.empty_like(z)
        out[:m] = split.matvec(z[m:]) + z[:m]
        out[m:] = split.rmatvec(z[:m]) - d_sq * z[m:]
        return out

    def precondition(z: np.ndarray) -> np.ndarray:
        return np.concatenate([z[:m], block.apply(z[m:])])

    rhs = np.zeros(m + n)
    rhs[m:] = split.rmatvec(residual)
    shape = (m + n, m + n)
    a = LinearOperator(shape, matvec=operator, dtype=np.float64)
    p = LinearOperator(shape, matvec=precondition, dtype=np.float64)
    with single_threaded_blas():
        for _ in range(rounds):
            t0 = time.perf_counter()
            ours = minres_module.minres(operator, precondition, rhs, 0.0, 0, iterations).x
            t1 = time.perf_counter()
            theirs, _ = scipy_minres(a, rhs, M=p, rtol=1e-30, maxiter=iterations)
            t2 = time.perf_counter()
            gap = np.linalg.norm(ours[m:] - theirs[m:]) / np.linalg.norm(theirs[m:])
            print(f"{iterations} iterations: minres.minres {t1 - t0:.3f} s, scipy minres "
                  f"{t2 - t1:.3f} s; steps differ by {gap:.1e}", flush=True)


def qr(problem: Any, rounds: int) -> None:
    import sparseqr
    from sparseqr import sparseqr as bindings

    jacobian, residual, per_solve = linearization(problem, 1)
    matrix = sp.vstack([jacobian.to_sparse(), sp.diags(per_solve.D)]).tocoo()
    rhs = np.concatenate([-residual, np.zeros(jacobian.shape[1])])
    kept = {name: SparseQRSolver(ordering=getattr(bindings.lib, f"SPQR_ORDERING_{name}"))
            for name in ("COLAMD", "METIS", "DEFAULT")}
    for name, solver in kept.items():
        t0 = time.perf_counter()
        solver.solve(jacobian, residual, per_solve)
        print(f"first step, with the analysis, {name}: {time.perf_counter() - t0:.2f} s")
    times: dict[str, list[float]] = {}

    def timed(label: str, run: Any) -> None:
        t0 = time.perf_counter()
        run()
        times.setdefault(label, []).append(time.perf_counter() - t0)

    try:
        import pyspqr
    except ImportError:
        pyspqr = None
    for _ in range(rounds):
        for name, solver in kept.items():
            timed(f"C API, analysis kept, {name}",
                  lambda s=solver: s.solve(jacobian, residual, per_solve))
        for name in ("DEFAULT", "COLAMD"):
            order = getattr(bindings.lib, f"SPQR_ORDERING_{name}")
            timed(f"sparseqr.solve, {name}",
                  lambda o=order: sparseqr.solve(matrix, rhs, ordering=o))
        if pyspqr is not None:
            timed("pyspqr.qr + Q^T b + triangular solve", lambda: _pyspqr_step(pyspqr, matrix,
                                                                             rhs))
    for label, values in times.items():
        print(f"{label}: min {min(values):.2f} s, median {statistics.median(values):.2f} s "
              f"of {len(values)}", flush=True)


def _pyspqr_step(pyspqr: Any, matrix: sp.coo_matrix, rhs: np.ndarray) -> np.ndarray:
    from scipy.sparse.linalg import spsolve_triangular

    with contextlib.redirect_stdout(io.StringIO()):
        q, r, e = pyspqr.qr(matrix.tocsc(), ordering="DEFAULT")
    n = matrix.shape[1]
    y = spsolve_triangular(r.tocsr()[:n, :n], (q.T @ rhs)[:n], lower=False)
    return e.T @ y


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("what", choices=("accept", "preconditioners", "minres-loop", "qr"))
    parser.add_argument("file")
    parser.add_argument("--precisions", nargs="+", default=["float64", "float32"])
    parser.add_argument("--iterations", type=int, default=100)
    parser.add_argument("--rounds", type=int, default=0, help="default: 3 (minres-loop), "
                        "4 (qr)")
    args = parser.parse_args(argv)
    problem = read_bal(args.file)
    if args.what == "accept":
        accept(problem, args.precisions)
    elif args.what == "preconditioners":
        preconditioners(problem)
    elif args.what == "minres-loop":
        minres_loop(problem, args.iterations, args.rounds or 3)
    else:
        qr(problem, args.rounds or 4)
    return 0


if __name__ == "__main__":
    sys.exit(main())
