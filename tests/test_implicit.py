"""Implicit observations F(x, z) = 0 (solver.least_squares.implicit / odr) against
scipy.odr: NIST StRD problems refitted with errors in x and y, a line with anisotropic
errors and a circle (a genuinely implicit constraint) with correlated ones."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from bench.odr_report import (
    CIRCLE_START,
    DATA,
    ODR_OPTIONS,
    circle_constraint,
    circle_data,
    circle_jac_params,
    circle_jac_z,
    compare_circle,
    compare_line,
    compare_nist,
)
from solver.least_squares import implicit, odr
from solver.nist import read_nist

with warnings.catch_warnings():
    warnings.simplefilter("ignore", DeprecationWarning)
    import scipy.odr as scipy_odr

MATCH = 1e-6


@pytest.mark.parametrize("name", ["Misra1a", "Chwirut2", "Thurber", "BoxBOD", "DanWood"])
def test_nist_odr_matches_scipy_odr_from_start_1(name):
    c = compare_nist(read_nist(DATA / f"{name}.dat"), start=0)
    assert c.parameter_difference < MATCH, c
    assert c.sum_square_difference < MATCH, c
    assert c.ours_status in ("function_tolerance", "parameter_tolerance",
                             "gradient_tolerance"), c


def test_anisotropic_line_matches_scipy_odr():
    c = compare_line()
    assert c.parameter_difference < MATCH and c.sum_square_difference < MATCH, c
    # Errors in x matter: the fit differs from ordinary least squares in y.
    from bench.odr_report import line_data
    x, y, _ = line_data()
    ols = np.polyfit(x, y, 1)[::-1]
    assert np.max(np.abs(c.ours_x - ols)) > 1e-3


def test_correlated_circle_matches_scipy_odr_implicit():
    c = compare_circle(odrpack_scale=1.0)
    assert c.parameter_difference < MATCH and c.sum_square_difference < MATCH, c


def test_circle_corrections_lie_on_the_circle():
    z, cov = circle_data()
    r = implicit(circle_constraint, CIRCLE_START, z, cov, circle_jac_params, circle_jac_z,
                 options=ODR_OPTIONS)
    assert r.projection_converged and r.dof == z.shape[0] - 3
    assert np.max(np.abs(circle_constraint(r.x, r.z_hat))) < 1e-12
    e = z - r.z_hat
    assert r.chi2 == pytest.approx(np.einsum("mi,ij,mj->", e, np.linalg.inv(cov), e),
                                   rel=1e-12)


def test_line_parameter_covariance_matches_scipy_odr_cov_beta():
    from bench.odr_report import line_data
    x, y, cov = line_data()
    r = odr(lambda b, x: b[0] + b[1] * x, [0.0, 0.0], x, y, cov, options=ODR_OPTIONS)
    sx, sy = np.sqrt(np.diag(cov))
    out = scipy_odr.ODR(scipy_odr.RealData(x, y, sx=sx, sy=sy), scipy_odr.unilinear,
                        beta0=[0.0, 0.0], maxit=1000, sstol=1e-15, partol=1e-15).run()
    np.testing.assert_allclose(r.covariance, out.cov_beta[::-1, ::-1], rtol=1e-5)


def test_finite_difference_jacobians_reach_the_same_circle():
    z, cov = circle_data()
    exact = implicit(circle_constraint, CIRCLE_START, z, cov, circle_jac_params,
                     circle_jac_z, options=ODR_OPTIONS)
    fd = implicit(circle_constraint, CIRCLE_START, z, cov, options=ODR_OPTIONS)
    np.testing.assert_allclose(fd.x, exact.x, rtol=1e-8)
    assert fd.chi2 == pytest.approx(exact.chi2, rel=1e-10)


def test_per_observation_covariance_and_two_constraints():
    """z = (u, v, w) with two constraints each, u = a + b t... here: a point on a known
    line through the origin in 3-D: F = (v - x0 u, w - x1 u); per-observation z_cov."""
    rng = np.random.default_rng(7)
    m, truth = 30, np.array([0.5, -2.0])
    u = rng.uniform(-3, 3, m)
    sig = rng.uniform(0.05, 0.2, (m, 3))
    z = np.column_stack([u, truth[0] * u, truth[1] * u]) + rng.normal(size=(m, 3)) * sig
    cov = np.einsum("mi,ij->mij", sig**2, np.eye(3))

    def fun(x, z):
        return np.column_stack([z[:, 1] - x[0] * z[:, 0], z[:, 2] - x[1] * z[:, 0]])

    r = implicit(fun, [0.0, 0.0], z, cov, options=ODR_OPTIONS)
    assert r.status in ("function_tolerance", "parameter_tolerance")
    assert r.dof == 2 * m - 2
    np.testing.assert_allclose(fun(r.x, r.z_hat), 0.0, atol=1e-12)
    np.testing.assert_allclose(r.x, truth, atol=0.05)


def test_odr_finite_differences_match_analytic_nist():
    from bench.odr_report import model_dx, odr_sigmas
    from solver.nist import MODELS
    p = read_nist(DATA / "Misra1a.dat")
    sx, sy = odr_sigmas(p)
    analytic = compare_nist(p)
    fd = odr(lambda b, x: MODELS["Misra1a"](b, x)[0], p.starts[0], p.x, p.y,
             np.diag([sx * sx, sy * sy]), options=ODR_OPTIONS)
    np.testing.assert_allclose(fd.x, analytic.ours_x, rtol=1e-7)
    assert model_dx("Misra1a", p.certified, p.x).shape == p.x.shape


# -- errors -----------------------------------------------------------------------------


def line_fun(b, z):
    return z[:, 1] - b[0] - b[1] * z[:, 0]


Z = np.column_stack([np.arange(5.0), 2.0 * np.arange(5.0) + 1.0])


@pytest.mark.parametrize(("kwargs", "message"), [
    ({"z_cov": np.eye(3)}, r"z_cov has shape \(3, 3\), expected \(2, 2\) or \(5, 2, 2\)"),
    ({"z_cov": np.ones((4, 2, 2))}, r"z_cov has shape \(4, 2, 2\)"),
    ({"z_cov": np.array([[1.0, 0.5], [0.0, 1.0]])}, "z_cov is not symmetric at observation 0"),
    ({"z_cov": np.diag([1.0, -1.0])}, "z_cov is not positive definite at observation 0"),
    ({"z": np.zeros((0, 2))}, r"z has shape \(0, 2\)"),
    ({"x0": np.zeros((2, 1))}, r"x0 has shape \(2, 1\)"),
    ({"fun": lambda b, z: np.zeros(3)}, r"F\(x, z\) has shape \(3,\), expected \(5,\) or \(5, p\)"),
    ({"fun": lambda b, z: np.zeros((5, 3))}, "3 constraints per observation but z has only 2"),
    ({"jac_x": lambda b, z: np.zeros((5, 3))}, r"jac_x\(x, z\) has shape \(5, 3\), expected "
     r"\(5, 2\) or \(5, 1, 2\)"),
    ({"jac_z": lambda b, z: np.zeros((2, 5))}, r"jac_z\(x, z\) has shape \(2, 5\)"),
    ({"jac_z": lambda b, z: np.zeros((5, 2))}, "singular at observation 0: F must depend"),
])
def test_bad_inputs_are_named(kwargs, message):
    args = {"fun": line_fun, "x0": np.zeros(2), "z": Z, "z_cov": np.eye(2)} | kwargs
    with pytest.raises(ValueError, match=message):
        implicit(**args)


def test_odr_checks_x_and_y_shapes():
    with pytest.raises(ValueError, match=r"x has shape \(5,\) and y \(4,\)"):
        odr(lambda b, x: b[0] * x, [1.0], np.arange(5.0), np.arange(4.0), np.eye(2))


def test_sparse_jac_x_with_lsmr_steps_matches_dense():
    import scipy.sparse as sparse

    from bench.odr_report import line_data
    x, y, cov = line_data()
    z = np.column_stack([x, y])

    def jac_z(b, z):
        return np.column_stack([np.full(len(z), -b[1]), np.ones(len(z))])

    def jac_dense(b, z):
        return np.column_stack([-np.ones(len(z)), -z[:, 0]])

    dense = implicit(line_fun, [0.0, 0.0], z, cov, jac_dense, jac_z, options=ODR_OPTIONS)
    options = ODR_OPTIONS.model_copy(update={"eta": 1e-12, "max_linear_iterations": 100})
    sparse_fit = implicit(line_fun, [0.0, 0.0], z, cov,
                          lambda b, z: sparse.csr_array(jac_dense(b, z)), jac_z,
                          options=options, linear_solver="lsmr")
    np.testing.assert_allclose(sparse_fit.x, dense.x, rtol=1e-9)
    assert sparse_fit.chi2 == pytest.approx(dense.chi2, rel=1e-12)
