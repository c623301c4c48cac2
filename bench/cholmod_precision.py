"""Would `precision="mixed"` gain from float32 Schur assembly with `cholmod`?

Times one LM step at the initial point (Jacobian column-scaled and damped as the LM driver
does, radius 1e4) of the float64 `cholmod` step, split into its stages, against a variant:
float32 Jacobian copy, point elimination and S assembly, S cast to float64 for CHOLMOD,
then iterative refinement with the factor (float64 defect of the full normal equations,
float32 reduction and back-substitution) until the step's relative defect
|(J^T J + D^2) d + J^T r| / |J^T r| is at most the float64 step's. Fastest of `--repeat`
interleaved runs. Not a test.

    python -m bench.cholmod_precision --repeat 3
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from solver import SolverOptions, read_bal
from solver.evaluator import BundleAdjustmentEvaluator
from solver.jacobian import BAJacobian
from solver.linear.base import PerSolveOptions, StepSummary
from solver.linear.cholmod import CholmodSchurSolver
from solver.linear.mixed_pcg import _set_gradient, normal_equations_defect
from solver.linear.schur import BLOCK, SchurStep
from solver.synthetic import make_synthetic

LADYBUG = Path(__file__).parent.parent / "tests/data/ladybug-problem-49-7776-pre.txt.bz2"
MAX_REFINEMENTS = 6


def single_precision_copy(jacobian: BAJacobian, into: BAJacobian | None = None) -> BAJacobian:
    """The same Jacobian with float32 copies of its blocks (structure shared).

    With `into` (an earlier copy of a Jacobian of the same problem) the blocks are written
    into its arrays, and it is returned: no fresh 100 MB allocation (and page faults) per
    step on a 10^6-observation problem.
    """
    if into is None or into.grouping is not jacobian.grouping:
        return BAJacobian(jacobian.camera_blocks.astype(np.float32),
                          jacobian.point_blocks.astype(np.float32), jacobian.camera_index,
                          jacobian.point_index, jacobian.num_cameras, jacobian.num_points,
                          jacobian.grouping)
    np.copyto(into.camera_blocks, jacobian.camera_blocks)
    np.copyto(into.point_blocks, jacobian.point_blocks)
    return into


def relative_defect(jacobian: BAJacobian, residual: np.ndarray, diagonal: np.ndarray,
                    step: np.ndarray) -> float:
    """|(J^T J + D^2) d + J^T r| / |J^T r| in float64."""
    defect, _ = normal_equations_defect(jacobian, residual, np.square(diagonal), step)
    return float(np.linalg.norm(defect) / np.linalg.norm(jacobian.rmatvec(residual)))


class Float32AssemblyCholmod(CholmodSchurSolver):
    """float32 elimination and assembly, float64 factorization, refined in float64."""

    def __init__(self, *args: object) -> None:
        super().__init__(*args)
        self.target = 0.0
        self._single: BAJacobian | None = None

    def solve(self, jacobian: BAJacobian, residual: np.ndarray,
              per_solve: PerSolveOptions) -> StepSummary:
        diagonal = per_solve.D
        t0 = time.perf_counter()
        self._single = single_precision_copy(jacobian, self._single)
        step = SchurStep(self.structure, self._single, residual, diagonal)
        t1 = time.perf_counter()
        blocks = step.schur_blocks()
        self.matrix.data[:] = blocks.ravel()[self._gather]
        t2 = time.perf_counter()
        with self._blas():
            self.factor.cholesky_inplace(self.matrix)
        t3 = time.perf_counter()
        d = step.back_substitute(self.factor(step.rhs.astype(np.float64)).astype(np.float32))
        d = d.astype(np.float64)
        d2 = np.square(diagonal)
        b_norm = float(np.linalg.norm(jacobian.rmatvec(residual)))
        operator, refinements = None, 0
        while True:
            defect, _ = normal_equations_defect(jacobian, residual, d2, d)
            if np.linalg.norm(defect) <= self.target * b_norm or refinements == MAX_REFINEMENTS:
                break
            if operator is None:  # only its Zc products are used
                operator = step.reduced_operator(np.zeros((jacobian.num_cameras, BLOCK),
                                                          np.float32))
            reduced = _set_gradient(step, operator, (-defect).astype(np.float32))
            correction = self.factor(reduced.astype(np.float64)).astype(np.float32)
            d += step.back_substitute(correction)
            refinements += 1
        return StepSummary(d, timings={"eliminate": t1 - t0, "assemble": t2 - t1,
                                       "factorize": t3 - t2,
                                       "solve + refine": time.perf_counter() - t3,
                                       "refinements": refinements})


def linearization(problem: object) -> tuple[BAJacobian, np.ndarray, np.ndarray]:
    """(scaled Jacobian, residual, LM diagonal) at the start, as the LM driver's first step."""
    options = SolverOptions()
    evaluator = BundleAdjustmentEvaluator(problem, options)
    _, residual, jacobian = evaluator.linearize(evaluator.x0())
    col_sq = jacobian.column_norms_sq()
    scale = 1.0 / (1.0 + np.sqrt(col_sq))
    jacobian.scale_columns(scale)
    lm_sq = np.clip(col_sq * scale * scale, options.min_lm_diagonal, options.max_lm_diagonal)
    return jacobian, residual, np.sqrt(lm_sq / options.initial_trust_region_radius)


def measure(name: str, problem: object, repeat: int) -> None:
    jacobian, residual, diagonal = linearization(problem)
    args = (jacobian.camera_index, jacobian.point_index, jacobian.num_cameras,
            jacobian.num_points, SolverOptions(linear_solver="cholmod"))
    solvers = {"float64": CholmodSchurSolver(*args),
               "float32 assembly": Float32AssemblyCholmod(*args)}
    best: dict[str, tuple[float, dict, float]] = {}
    for _ in range(repeat):
        for label, solver in solvers.items():
            t0 = time.perf_counter()
            result = solver.solve(jacobian, residual, PerSolveOptions(diagonal))
            wall = time.perf_counter() - t0
            accuracy = relative_defect(jacobian, residual, diagonal, result.step)
            if label == "float64":
                solvers["float32 assembly"].target = accuracy
            if label not in best or wall < best[label][0]:
                best[label] = (wall, dict(result.timings), accuracy)
    print(f"\n{name}: {jacobian.num_cameras} cameras, {jacobian.num_points} points, "
          f"{len(jacobian.camera_index)} observations")
    base = best["float64"][0]
    for label, (wall, timings, accuracy) in best.items():
        stages = ", ".join(f"{k} {v:.3f}" if isinstance(v, float) else f"{k} {v}"
                           for k, v in timings.items() if k != "build_s")
        print(f"  {label:17s} step {wall:.3f} s ({wall / base:.2f}x), relative defect "
              f"{accuracy:.1e}: {stages}")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--repeat", type=int, default=3)
    args = parser.parse_args(argv)
    problems = {"ladybug-49-7776": lambda: read_bal(LADYBUG),
                "synthetic 200 x 40000": lambda: make_synthetic(200, 40000).problem,
                "synthetic 1000 x 200000": lambda: make_synthetic(1000, 200000).problem}
    for name, load in problems.items():
        measure(name, load(), args.repeat)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
