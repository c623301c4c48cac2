"""Orthogonal distance regression: `solver.least_squares.odr` / `implicit` against scipy.odr.

Each NIST StRD problem with one predictor is refitted with errors in both x and y, from
NIST's start 1 (the far one), by our LM (dense QR steps) and by scipy.odr (ODRPACK) with
the same analytic derivatives and the same weights: sigma_y is the certified fit's
residual standard deviation sqrt(RSS / (n - p)), sigma_x = sigma_y / rms(∂f/∂x) at the
certified parameters, so that both coordinates' errors weigh alike. Then a synthetic line
and circle with errors in both coordinates (the circle's constraint is genuinely
implicit: scipy.odr's `implicit=True`). The table gives, per problem, the largest
relative parameter difference and the relative difference of the weighted sum of
squares (scipy.odr's `sum_square`, our `chi2`).

Not a test: `python bench/odr_report.py [DIR]`; tests/test_implicit.py asserts the rows
it names.
"""

from __future__ import annotations

import argparse
import time
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from solver.least_squares import implicit, odr
from solver.nist import MODELS, NIST_OPTIONS, NISTProblem, read_nist

with warnings.catch_warnings():
    warnings.simplefilter("ignore", DeprecationWarning)
    import scipy.odr as scipy_odr

DATA = Path(__file__).resolve().parent.parent / "tests" / "data" / "nist"
# The driver's tolerances for these fits: about what the corrections' rounding allows.
ODR_OPTIONS = NIST_OPTIONS.model_copy(update={
    "max_iterations": 1000, "function_tolerance": 1e-15, "parameter_tolerance": 1e-13})
# Problems with one predictor whose model has a complex extension (∂f/∂x by complex step).
SKIPPED = {"Nelson": "two predictors", "Roszman1": "atan2 has no complex step"}


def model_dx(name: str, b: np.ndarray, x: np.ndarray) -> np.ndarray:
    """∂f/∂x of a NIST model by complex step (exact to rounding)."""
    h = 1e-30 * np.maximum(1.0, np.abs(x))
    return MODELS[name](b, x + 1j * h)[0].imag / h


def odr_sigmas(problem: NISTProblem) -> tuple[float, float]:
    """(sigma_x, sigma_y) making the x and y errors weigh alike at the certified fit."""
    n, p = problem.y.size, problem.num_parameters
    sigma_y = float(np.sqrt(problem.certified_rss / (n - p)))
    slope = model_dx(problem.name, problem.certified, problem.x)
    return sigma_y / float(np.sqrt(np.mean(slope * slope))), sigma_y


@dataclass
class Comparison:
    """One fit by both: parameters, weighted sums of squares, statuses, times."""

    name: str
    ours_x: np.ndarray
    ours_chi2: float
    ours_status: str
    ours_iterations: int
    ours_s: float
    scipy_x: np.ndarray
    scipy_sum_square: float
    scipy_stop: str
    scipy_s: float

    @property
    def parameter_difference(self) -> float:
        return float(np.max(np.abs(self.ours_x - self.scipy_x)
                            / np.maximum(np.abs(self.scipy_x), 1e-300)))

    @property
    def sum_square_difference(self) -> float:
        return abs(self.ours_chi2 - self.scipy_sum_square) / self.scipy_sum_square


def compare_nist(problem: NISTProblem, start: int = 0) -> Comparison:
    """Fit `problem` as an ODR from NIST start `start + 1` by both solvers."""
    name = problem.name
    sx, sy = odr_sigmas(problem)
    b0 = problem.starts[start]
    t = time.perf_counter()
    with np.errstate(all="ignore"):
        ours = odr(lambda b, x: MODELS[name](b, x)[0], b0, problem.x, problem.y,
                   np.diag([sx * sx, sy * sy]), lambda b, x: MODELS[name](b, x)[1],
                   lambda b, x: model_dx(name, b, x), options=ODR_OPTIONS)
    ours_s = time.perf_counter() - t
    model = scipy_odr.Model(lambda b, x: MODELS[name](b, x)[0],
                            fjacb=lambda b, x: MODELS[name](b, x)[1].T,
                            fjacd=lambda b, x: model_dx(name, b, x))
    t = time.perf_counter()
    with np.errstate(all="ignore"):
        fit = scipy_odr.ODR(scipy_odr.RealData(problem.x, problem.y, sx=sx, sy=sy), model,
                            beta0=b0, maxit=10_000, sstol=1e-15, partol=1e-15)
        fit.set_job(deriv=3)
        out = fit.run()
    return Comparison(name, ours.x, ours.chi2, ours.status, ours.iterations, ours_s,
                      out.beta, out.sum_square, "; ".join(out.stopreason),
                      time.perf_counter() - t)


# -- synthetic fits ---------------------------------------------------------------------


def line_data(seed: int = 3, m: int = 60) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """y = 1.5 - 0.7 x with noise sigma_x = 0.4, sigma_y = 0.1 (anisotropic)."""
    rng = np.random.default_rng(seed)
    t = np.linspace(-5.0, 5.0, m)
    cov = np.diag([0.4**2, 0.1**2])
    noise = rng.multivariate_normal(np.zeros(2), cov, m)
    return t + noise[:, 0], 1.5 - 0.7 * t + noise[:, 1], cov


def compare_line(seed: int = 3) -> Comparison:
    x, y, cov = line_data(seed)
    t = time.perf_counter()
    ours = odr(lambda b, x: b[0] + b[1] * x, [0.0, 0.0], x, y, cov,
               lambda b, x: np.column_stack([np.ones_like(x), x]),
               lambda b, x: np.full_like(x, b[1]), options=ODR_OPTIONS)
    ours_s = time.perf_counter() - t
    sx, sy = np.sqrt(np.diag(cov))
    t = time.perf_counter()
    out = scipy_odr.ODR(scipy_odr.RealData(x, y, sx=sx, sy=sy), scipy_odr.unilinear,
                        beta0=[0.0, 0.0], maxit=1000, sstol=1e-15, partol=1e-15).run()
    # scipy.odr's unilinear is y = beta[0] x + beta[1].
    return Comparison("line (sx 0.4, sy 0.1)", ours.x, ours.chi2, ours.status,
                      ours.iterations, ours_s, out.beta[::-1], out.sum_square,
                      "; ".join(out.stopreason), time.perf_counter() - t)


def circle_data(seed: int = 5, m: int = 40, correlation: float = 0.3
                ) -> tuple[np.ndarray, np.ndarray]:
    """Points of the circle (1, -2), r = 3 with correlated noise sigma_x 0.1, sigma_y 0.05."""
    rng = np.random.default_rng(seed)
    theta = rng.uniform(0.0, 2.0 * np.pi, m)
    sx, sy = 0.1, 0.05
    cov = np.array([[sx * sx, correlation * sx * sy], [correlation * sx * sy, sy * sy]])
    z = np.column_stack([1.0 + 3.0 * np.cos(theta), -2.0 + 3.0 * np.sin(theta)])
    return z + rng.multivariate_normal(np.zeros(2), cov, m), cov


def circle_constraint(p: np.ndarray, z: np.ndarray) -> np.ndarray:
    """F = (x - a)² + (y - b)² - r²."""
    return (z[:, 0] - p[0]) ** 2 + (z[:, 1] - p[1]) ** 2 - p[2] ** 2


def circle_jac_params(p: np.ndarray, z: np.ndarray) -> np.ndarray:
    return np.column_stack([-2.0 * (z[:, 0] - p[0]), -2.0 * (z[:, 1] - p[1]),
                            np.full(len(z), -2.0 * p[2])])


def circle_jac_z(p: np.ndarray, z: np.ndarray) -> np.ndarray:
    return np.column_stack([2.0 * (z[:, 0] - p[0]), 2.0 * (z[:, 1] - p[1])])


CIRCLE_START = np.array([0.0, 0.0, 1.0])


def compare_circle(seed: int = 5, odrpack_scale: float = 1.0) -> Comparison:
    """The circle by `implicit` and by scipy.odr (implicit=True, weights inv(cov)).

    ODRPACK solves implicit models by a quadratic penalty, so on some samples its
    corrected points miss the circle and its sum of squares is off; F scaled by
    `odrpack_scale` (the same constraint set, a stiffer penalty) changes that.
    """
    z, cov = circle_data(seed)
    t = time.perf_counter()
    ours = implicit(circle_constraint, CIRCLE_START, z, cov, circle_jac_params,
                    circle_jac_z, options=ODR_OPTIONS)
    ours_s = time.perf_counter() - t
    model = scipy_odr.Model(
        lambda p, x: odrpack_scale * circle_constraint(p, x.T), implicit=True,
        fjacb=lambda p, x: odrpack_scale * circle_jac_params(p, x.T).T,
        fjacd=lambda p, x: odrpack_scale * circle_jac_z(p, x.T).T)
    t = time.perf_counter()
    fit = scipy_odr.ODR(scipy_odr.Data(z.T, y=1, wd=np.linalg.inv(cov)), model,
                        beta0=CIRCLE_START, maxit=1000, sstol=1e-15, partol=1e-15)
    fit.set_job(deriv=3)
    out = fit.run()
    return Comparison(f"circle (F x {odrpack_scale:g} for ODRPACK)", ours.x, ours.chi2,
                      ours.status, ours.iterations, ours_s, out.beta, out.sum_square,
                      "; ".join(out.stopreason), time.perf_counter() - t)


def _row(c: Comparison) -> str:
    return (f"| {c.name} | {c.ours_chi2:.10e} | {c.scipy_sum_square:.10e} | "
            f"{c.sum_square_difference:.1e} | {c.parameter_difference:.1e} | "
            f"{c.ours_status} ({c.ours_iterations} it) | {c.scipy_stop} | "
            f"{1e3 * c.ours_s:.0f} / {1e3 * c.scipy_s:.0f} |")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("data_dir", nargs="?", type=Path, default=DATA)
    args = parser.parse_args()
    print("| problem | our chi2 | scipy.odr sum_square | rel. diff | max rel. parameter "
          "diff | our status | scipy.odr stop | ms ours / scipy |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- |")
    for path in sorted(args.data_dir.glob("*.dat")):
        problem = read_nist(path)
        if problem.name in SKIPPED:
            continue
        print(_row(compare_nist(problem)), flush=True)
    print(_row(compare_line()))
    for seed in (5, 1, 2, 3):
        for scale in (1.0, 10.0):
            row = compare_circle(seed, scale)
            row.name = f"circle seed {seed} (F x {scale:g} for ODRPACK)"
            print(_row(row))


if __name__ == "__main__":
    main()
