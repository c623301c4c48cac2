"""Device-resident evaluation for device=opencl: `DeviceJacobian` against `BAJacobian`, the
`OpenCLEvaluator` against the host evaluator (robust losses, observation sigma), the
Schur/PCG and mixed-precision steps reading the device blocks in place, and solves that
never move a Jacobian block between host and device.

float64 is compared to 1e-12 and float32 to 1e-5 (relative, norm-wise). float32
evaluations are compared with the float64 host evaluator of the same float32-rounded
inputs (as tests/test_opencl_camera.py does). With a robust loss the Corrector's factor
sqrt(rho'(s)) inherits the conditioning of s: one Ladybug observation (blocks ~8e4) has a
residual that two float64 implementations evaluate 1.7e-11 apart, which moves its
corrected block by 5e-12 relative; so the correction stage is checked on identical inputs
(device kernel against `solver.loss.correct`), and the end-to-end float64 comparison
with a robust loss gets 1e-10.
"""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
from test_opencl import FP64, LADYBUG, TRAFALGAR, needs_opencl, random_linearization, rel

from solver import SolverError, SolverOptions, read_bal, solve
from solver.bal import BALProblem
from solver.evaluator import BundleAdjustmentEvaluator
from solver.jacobian import BAJacobian
from solver.linear.base import PerSolveOptions
from solver.loss import correct, make_loss

PRECISIONS = [pytest.param("float64", 1e-12, marks=pytest.mark.skipif(
    not FP64, reason="no OpenCL device with cl_khr_fp64")), ("float32", 1e-5)]
# (loss, observation_sigma_px): trivial, robust, whitened and both.
LOSSES = [("trivial", 1.0), ("trivial", 2.5), ("huber", 1.0), ("huber", 2.5),
          ("cauchy", 0.5)]
_PROBLEMS: dict[str, BALProblem] = {}


def ladybug(rounded_to: str = "float64") -> BALProblem:
    """Ladybug, its numbers rounded to `rounded_to` (kept in float64)."""
    if rounded_to not in _PROBLEMS:
        p = read_bal(LADYBUG)

        def r(a: np.ndarray) -> np.ndarray:
            return np.asarray(a).astype(rounded_to).astype(np.float64)
        _PROBLEMS[rounded_to] = BALProblem(r(p.cameras), r(p.points), p.camera_index,
                                           p.point_index, r(p.observations))
    return _PROBLEMS[rounded_to]


def options(dtype: str, loss: str = "trivial", sigma: float = 1.0, **more) -> SolverOptions:
    return SolverOptions(device="opencl", precision=dtype, loss=loss,
                         observation_sigma_px=sigma, linear_solver="pcg", **more)


def device_evaluator(dtype: str, loss: str = "trivial", sigma: float = 1.0):
    from solver.backends.opencl_evaluator import OpenCLEvaluator
    return OpenCLEvaluator(ladybug(), options(dtype, loss, sigma))


def host_reference(dtype: str, loss: str = "trivial", sigma: float = 1.0):
    """The host evaluator in float64, on the inputs rounded to `dtype`."""
    return BundleAdjustmentEvaluator(ladybug(dtype), options("float64", loss, sigma))


def host_copy(jacobian) -> BAJacobian:
    """A float64 BAJacobian of the device blocks (the same numbers as the device holds)."""
    j = jacobian.to_host()
    return BAJacobian(j.camera_blocks.astype(np.float64), j.point_blocks.astype(np.float64),
                      j.camera_index, j.point_index, j.num_cameras, j.num_points)


# -- DeviceJacobian ------------------------------------------------------------------------

@needs_opencl
@pytest.mark.parametrize(("dtype", "tol"), PRECISIONS)
@pytest.mark.parametrize(("loss", "sigma"), LOSSES)
def test_device_jacobian_products_match_bajacobian(dtype, tol, loss, sigma):
    """The evaluator's DeviceJacobian against a BAJacobian of the same blocks: products,
    column norms, then both column-scaled and compared again."""
    evaluator = device_evaluator(dtype, loss, sigma)
    _, residual, jacobian = evaluator.linearize(evaluator.x0())
    host = host_copy(jacobian)
    assert (jacobian.shape, jacobian.dtype) == (host.shape, np.dtype(dtype))
    rng = np.random.default_rng(0)
    x = rng.standard_normal(host.shape[1]).astype(dtype)
    checks = {"matvec": (jacobian.matvec(x), host.matvec(x.astype(np.float64))),
              "rmatvec": (jacobian.rmatvec(residual), host.rmatvec(residual.astype(np.float64))),
              "column_norms_sq": (jacobian.column_norms_sq(), host.column_norms_sq())}
    scale = (0.5 + rng.random(host.shape[1])).astype(dtype)
    jacobian.scale_columns(scale)
    host.scale_columns(scale.astype(np.float64))
    checks.update({"scaled camera blocks": (jacobian.camera_blocks, host.camera_blocks),
                   "scaled point blocks": (jacobian.point_blocks, host.point_blocks),
                   "scaled matvec": (jacobian.matvec(x), host.matvec(x.astype(np.float64)))})
    errors = {name: rel(got, want) for name, (got, want) in checks.items()}
    assert all(got.dtype == np.dtype(dtype) for got, _ in checks.values())
    assert all(err <= tol for err in errors.values()), errors


@needs_opencl
@pytest.mark.parametrize(("dtype", "tol"), PRECISIONS)
@pytest.mark.parametrize("attached", [True, False])
def test_model_terms_and_defect_on_the_device_match_the_host(dtype, tol, attached):
    """The LM model terms and the normal-equations defect kept on the device (J d and
    r + J d never downloaded) against the host formulas on the same blocks, with the
    linearization's attached residual and with a residual that must be uploaded."""
    from solver.linear.base import model_terms
    from solver.linear.mixed_pcg import normal_equations_defect

    evaluator = device_evaluator(dtype, "huber", 2.5)
    _, residual, jacobian = evaluator.linearize(evaluator.x0())
    if not attached:
        residual = residual * 0.5
        assert jacobian.residual_buffer(residual) is None
    host = host_copy(jacobian)
    rng = np.random.default_rng(1)
    step = rng.standard_normal(host.shape[1]).astype(dtype)
    d2 = rng.random(host.shape[1]).astype(dtype)
    r64, d64 = residual.astype(np.float64), step.astype(np.float64)
    jd = host.matvec(d64)
    want_terms = (-(jd @ r64), jd @ jd)
    want_defect = -host.rmatvec(r64 + jd) - d2 * d64
    got_terms = model_terms(jacobian, step, residual)
    defect, terms = normal_equations_defect(jacobian, residual, d2, step)
    assert got_terms == pytest.approx(want_terms, rel=tol)
    assert terms == pytest.approx(want_terms, rel=tol)
    assert rel(defect, want_defect) <= tol
    # The host path (a BAJacobian has neither method) gives the same numbers.
    assert normal_equations_defect(host, r64, d2.astype(np.float64), d64)[1] == pytest.approx(
        want_terms, rel=1e-12)


@needs_opencl
@pytest.mark.parametrize(("dtype", "tol"), PRECISIONS)
@pytest.mark.parametrize("loss", ["trivial", "huber"])
def test_linearization_residual_stays_on_the_device(dtype, tol, loss):
    """linearize attaches its residual's device copy (the corrected one with a robust loss)
    to the Jacobian: J^T r from it equals J^T r uploaded, also after a cost evaluation at
    another point."""
    evaluator = device_evaluator(dtype, loss, 2.5)
    x0 = evaluator.x0()
    _, residual, jacobian = evaluator.linearize(x0)
    assert jacobian.residual_buffer(residual) is not None
    assert jacobian.residual_buffer(residual.copy()) is None
    assert not residual.flags.writeable
    uploaded = jacobian.rmatvec(residual.copy())
    evaluator.cost(x0 * 1.01)
    assert rel(jacobian.rmatvec(residual), uploaded) <= tol
    _, again, _ = evaluator.linearize(x0)
    assert jacobian.residual_buffer(residual) is None
    assert jacobian.residual_buffer(again) is not None


@needs_opencl
@pytest.mark.parametrize(("dtype", "tol"), PRECISIONS)
def test_correction_kernel_matches_the_host_corrector(dtype, tol):
    """With rho'' > 0 (alpha != 0, which no built-in loss reaches) and without."""
    from solver.backends.device_jacobian import DeviceJacobian, ObservationLayout
    from solver.backends.opencl import get_context
    from solver.loss import corrector
    host, residual, _ = random_linearization(dtype)
    rng = np.random.default_rng(2)
    r = residual.reshape(-1, 2)
    s = np.einsum("kd,kd->k", r, r)
    rho1 = (0.2 + rng.random(len(s))).astype(dtype)
    for rho2 in (np.zeros_like(s), (0.05 * rng.random(len(s))).astype(dtype)):
        layout = ObservationLayout(get_context("opencl"), host.camera_index, host.point_index,
                                   host.num_cameras, host.num_points)
        device = DeviceJacobian(layout, np.dtype(dtype))
        device.write_blocks(host.camera_blocks, host.point_blocks)
        factor, _, alpha_sq = corrector(s, rho1, rho2)
        device.correct(layout.upload(r), factor, alpha_sq if np.any(alpha_sq) else None)
        want = [host.camera_blocks.copy(), host.point_blocks.copy()]
        correct(r.copy(), want, s, rho1, rho2)
        assert rel(device.camera_blocks, want[0]) <= tol
        assert rel(device.point_blocks, want[1]) <= tol


# -- OpenCLEvaluator -------------------------------------------------------------------------

@needs_opencl
@pytest.mark.parametrize(("dtype", "tol"), PRECISIONS)
@pytest.mark.parametrize(("loss", "sigma"), LOSSES)
def test_evaluator_cost_and_statistics_match_host(dtype, tol, loss, sigma):
    device, host = device_evaluator(dtype, loss, sigma), host_reference(dtype, loss, sigma)
    x = device.x0()
    x_moved = x + np.random.default_rng(3).normal(0, 1e-4, x.shape).astype(dtype)
    for point in (x, x_moved):
        assert device.cost(point) == pytest.approx(host.cost(point.astype(np.float64)),
                                                   rel=tol)
    got, want = device.statistics(x), host.statistics(x.astype(np.float64))
    # In float32 an s within rounding of the loss' threshold may count either way.
    slack = 0 if dtype == "float64" else 1e-4 * device.num_observations
    assert abs(got["num_outliers"] - want["num_outliers"]) <= slack
    for key in ("cost", "chi2", "rms_reprojection_error_px"):
        assert got[key] == pytest.approx(want[key], rel=tol)


@needs_opencl
@pytest.mark.parametrize(("dtype", "tol"), PRECISIONS)
@pytest.mark.parametrize("sigma", [1.0, 2.5])
def test_whitened_linearization_matches_host(dtype, tol, sigma):
    device, host = device_evaluator(dtype, "trivial", sigma), host_reference(dtype, "trivial",
                                                                             sigma)
    cost, residual, jacobian = device.linearize(device.x0())
    want_cost, want_residual, want = host.linearize(host.x0())
    assert type(jacobian).__name__ == "DeviceJacobian"
    assert cost == pytest.approx(want_cost, rel=tol)
    assert residual.dtype == np.dtype(dtype) and residual.shape == want_residual.shape
    assert rel(residual, want_residual) <= tol
    assert rel(jacobian.camera_blocks, want.camera_blocks) <= tol
    assert rel(jacobian.point_blocks, want.point_blocks) <= tol


@needs_opencl
@pytest.mark.parametrize(("dtype", "tol"), PRECISIONS)
@pytest.mark.parametrize(("loss", "sigma"), [("huber", 1.0), ("huber", 2.5), ("cauchy", 0.5),
                                             ("soft_l1", 1.0), ("two_gaussian", 1.0)])
def test_robust_linearization_is_the_host_correction_of_the_device_values(dtype, tol, loss,
                                                                          sigma):
    """The robust device linearization equals `solver.loss.correct` applied on the host to
    the device's own uncorrected (whitened) residual and blocks."""
    robust = device_evaluator(dtype, loss, sigma)
    cost, residual, jacobian = robust.linearize(robust.x0())
    plain = device_evaluator(dtype, "trivial", sigma)
    _, r, uncorrected = plain.linearize(plain.x0())
    r = r.reshape(-1, 2).copy()
    blocks = [uncorrected.camera_blocks, uncorrected.point_blocks]
    s = np.einsum("kd,kd->k", r, r)
    values, rho1, rho2 = make_loss(loss).evaluate(s)
    correct(r, blocks, s, rho1, rho2)
    assert cost == pytest.approx(0.5 * float(np.sum(values, dtype=np.float64)), rel=tol)
    assert rel(residual, r.ravel()) <= tol
    assert rel(jacobian.camera_blocks, blocks[0]) <= tol
    assert rel(jacobian.point_blocks, blocks[1]) <= tol


@needs_opencl
@pytest.mark.skipif(not FP64, reason="no OpenCL device with cl_khr_fp64")
@pytest.mark.parametrize(("loss", "sigma"), [("huber", 2.5), ("cauchy", 0.5)])
def test_robust_float64_linearization_matches_host_end_to_end(loss, sigma):
    device, host = device_evaluator("float64", loss, sigma), host_reference("float64", loss,
                                                                            sigma)
    cost, residual, jacobian = device.linearize(device.x0())
    want_cost, want_residual, want = host.linearize(host.x0())
    assert cost == pytest.approx(want_cost, rel=1e-12)
    assert rel(residual, want_residual) <= 1e-12
    assert rel(jacobian.camera_blocks, want.camera_blocks) <= 1e-10
    assert rel(jacobian.point_blocks, want.point_blocks) <= 1e-10


def test_float64_evaluator_on_a_device_without_fp64_is_a_clear_error(monkeypatch):
    pytest.importorskip("pyopencl")
    from solver.backends import opencl_evaluator
    from solver.backends.opencl import DeviceContext
    ctx = DeviceContext(SimpleNamespace(name="Tiny GPU "), None, None, fp64=False)
    monkeypatch.setattr(opencl_evaluator, "get_context", lambda spec: ctx)
    with pytest.raises(SolverError, match="'Tiny GPU' has no cl_khr_fp64: use "
                       "precision=float32"):
        opencl_evaluator.OpenCLEvaluator(read_bal(TRAFALGAR), options("float64"))


# -- step solvers reading the device blocks ---------------------------------------------------

def damping(jacobian) -> np.ndarray:
    return np.sqrt(jacobian.column_norms_sq() / 1e4).astype(jacobian.dtype)


@needs_opencl
@pytest.mark.parametrize(("dtype", "tol"), PRECISIONS)
def test_pcg_step_reads_device_blocks_and_matches_the_host_jacobian_step(dtype, tol):
    from solver.linear import make_step_solver
    evaluator = device_evaluator(dtype, "huber", 2.5)
    _, residual, jacobian = evaluator.linearize(evaluator.x0())
    diagonal = damping(jacobian)
    solver = make_step_solver(evaluator.options, evaluator)
    structure = solver.structure(jacobian.dtype)
    on_device = solver.solve(jacobian, residual, PerSolveOptions(diagonal, 0.1))
    assert structure.block_uploads == 0
    from_host = solver.solve(jacobian.to_host(), residual, PerSolveOptions(diagonal, 0.1))
    assert structure.block_uploads == 1
    assert on_device.success and on_device.iterations == from_host.iterations
    assert np.array_equal(on_device.step, from_host.step)


@needs_opencl
@pytest.mark.skipif(not FP64, reason="no OpenCL device with cl_khr_fp64")
@pytest.mark.parametrize("eta", [0.1, 1e-6])
def test_mixed_step_from_a_device_jacobian_matches_the_host_one(eta):
    """The float32 copy made on the device is the host's astype(float32), so without
    corrections (eta 0.1) the steps coincide; at eta 1e-6 the corrections' right-hand
    sides differ by float64 rounding, which float32 CG amplifies, so the device step is
    checked against the float64 forcing rule with host products instead."""
    from solver.linear.opencl_pcg import MixedPrecisionPCGSolver
    evaluator = device_evaluator("float64", "cauchy", 0.5)
    _, residual, jacobian = evaluator.linearize(evaluator.x0())
    diagonal = damping(jacobian)
    solver = MixedPrecisionPCGSolver(evaluator.camera_index, evaluator.point_index,
                                     evaluator.num_cameras, evaluator.num_points,
                                     evaluator.options)
    on_device = solver.solve(jacobian, residual, PerSolveOptions(diagonal, eta))
    b_norm = on_device.rhs_norm
    assert solver.structure(np.float32, np.float64, np.float64).block_uploads == 0
    assert on_device.success and on_device.message.startswith("converged: float64")
    host = jacobian.to_host()
    d = on_device.step
    defect = host.rmatvec(host.matvec(d) + residual) + diagonal**2 * d
    assert np.linalg.norm(defect) <= 1.01 * eta * b_norm
    jd = host.matvec(d)
    a, b = on_device.model_terms
    assert a == pytest.approx(-jd @ residual, rel=1e-12)
    assert b == pytest.approx(jd @ jd, rel=1e-12)
    if eta == 0.1:
        from_host = solver.solve(host, residual, PerSolveOptions(diagonal, eta))
        assert on_device.iterations == from_host.iterations
        assert rel(d, from_host.step) <= 1e-10


@needs_opencl
@pytest.mark.skipif(not FP64, reason="no OpenCL device with cl_khr_fp64")
def test_mixed_solves_evaluate_float32_blocks_that_the_step_reads_in_place():
    """Under `mixed` the OpenCL evaluator stores the blocks in float32 beside the float64
    residual (`precision.jacobian_block_dtype`): they are the float64 blocks rounded, the
    mixed step reads them and the attached float64 residual without an upload, and it
    meets the float64 forcing rule for the Jacobian of those blocks."""
    from solver.bundle import make_evaluator
    from solver.linear.opencl_pcg import MixedPrecisionPCGSolver
    from solver.precision import jacobian_block_dtype, phases
    problem = read_bal(LADYBUG)
    (phase,) = phases(SolverOptions(linear_solver="pcg", precision="mixed", device="opencl",
                                    loss="cauchy:0.5"))
    assert jacobian_block_dtype(phase, problem.num_cameras) == np.float32
    assert jacobian_block_dtype(phases(SolverOptions(precision="mixed"))[0],
                                problem.num_cameras) is None   # numpy: float64 blocks
    evaluator = make_evaluator(problem, phase.options, np.float32)
    _, residual, jacobian = evaluator.linearize(evaluator.x0())
    assert (jacobian.dtype, jacobian.block_dtype, residual.dtype) == (
        np.float64, np.float32, np.float64)
    wide = make_evaluator(problem, phase.options)
    _, wide_residual, wide_jacobian = wide.linearize(wide.x0())
    assert np.array_equal(residual, wide_residual)
    assert rel(jacobian.camera_blocks, wide_jacobian.camera_blocks) <= 1e-7
    diagonal = damping(jacobian)
    solver = MixedPrecisionPCGSolver(evaluator.camera_index, evaluator.point_index,
                                     evaluator.num_cameras, evaluator.num_points,
                                     phase.options)
    result = solver.solve(jacobian, residual, PerSolveOptions(diagonal, 1e-6))
    assert solver.structure(np.float32, np.float32, np.float64).block_uploads == 0
    assert result.success and result.message.startswith("converged: float64")
    host = jacobian.to_host()
    d = result.step
    defect = host.rmatvec(host.matvec(d) + residual) + diagonal**2 * d
    assert np.linalg.norm(defect) <= 1.01 * 1e-6 * result.rhs_norm


# -- solves ------------------------------------------------------------------------------------

@pytest.fixture
def block_transfer_spy(monkeypatch):
    """Fails on any Jacobian block crossing between host and device; records the types of
    the Jacobians the OpenCL step solvers receive."""
    from solver.backends.device_jacobian import DeviceJacobian
    from solver.backends.opencl_schur import DeviceSchurStructure
    from solver.linear.opencl_pcg import OpenCLSchurPCGSolver
    seen: list[str] = []

    def no_download(self):
        raise AssertionError("a Jacobian block was downloaded")

    def upload(self, name, array, dtype=None):
        raise AssertionError(f"{name} was uploaded to the Schur step")

    def prepare_spy(self, structure, jacobian, *args, original=OpenCLSchurPCGSolver._prepare):
        seen.append(type(jacobian).__name__)
        return original(self, structure, jacobian, *args)

    monkeypatch.setattr(DeviceJacobian, "camera_blocks", property(no_download))
    monkeypatch.setattr(DeviceJacobian, "point_blocks", property(no_download))
    monkeypatch.setattr(DeviceSchurStructure, "_upload_jacobian", upload)
    monkeypatch.setattr(OpenCLSchurPCGSolver, "_prepare", prepare_spy)
    return seen


@needs_opencl
@pytest.mark.skipif(not FP64, reason="no OpenCL device with cl_khr_fp64")
@pytest.mark.parametrize(("path", "precision", "tolerance"), [
    (LADYBUG, "float64", 1e-6), (TRAFALGAR, "float64", 1e-6), (LADYBUG, "mixed", 1e-4),
    (TRAFALGAR, "float32-then-float64", 1e-4)])
def test_opencl_solve_keeps_the_jacobian_on_the_device(block_transfer_spy, path, precision,
                                                       tolerance):
    problem = read_bal(path)
    cpu = solve(problem, SolverOptions(linear_solver="pcg", max_iterations=10,
                                       loss="huber:2"))
    device = solve(problem, SolverOptions(linear_solver="pcg", max_iterations=10,
                                          loss="huber:2", device="opencl",
                                          precision=precision))
    assert block_transfer_spy and set(block_transfer_spy) == {"DeviceJacobian"}
    assert device.final_cost < 0.5 * device.initial_cost
    assert abs(device.final_cost - cpu.final_cost) <= tolerance * cpu.final_cost
