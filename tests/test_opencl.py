"""The OpenCL backend on PoCL (or any OpenCL device): discovery, selection, each Schur/PCG
kernel against the numpy path, the pcg step and LM solves against the CPU path.

Skipped with a reason when pyopencl is missing or finds no device; the option checks
at the top run everywhere.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from pydantic import ValidationError

from solver import SolverError, SolverOptions, read_bal, solve
from solver.cli import main as cli_main
from solver.evaluator import BundleAdjustmentEvaluator
from solver.jacobian import BAJacobian
from solver.linear import make_step_solver
from solver.linear.base import PerSolveOptions
from solver.linear.pcg import ImplicitSchurPCGSolver
from solver.linear.preconditioners import block_jacobi_inverse
from solver.linear.schur import SchurStep, SchurStructure

DATA = Path(__file__).parent / "data"
LADYBUG = DATA / "ladybug-problem-49-7776-pre.txt.bz2"
TRAFALGAR = DATA / "trafalgar-problem-21-11315-pre.txt.bz2"


def _opencl_devices() -> list[dict]:
    try:
        from solver.backends.opencl import devices
        return devices()
    except SolverError:
        return []


DEVICES = _opencl_devices()
needs_opencl = pytest.mark.skipif(not DEVICES, reason="pyopencl finds no OpenCL device "
                                  "(pip install pyopencl pocl-binary-distribution)")
FP64 = any(d["fp64"] for d in DEVICES)
PRECISIONS = [pytest.param("float64", 1e-12, marks=pytest.mark.skipif(
    not FP64, reason="no OpenCL device with cl_khr_fp64")), ("float32", 1e-5)]


def rel(a: np.ndarray, b: np.ndarray) -> float:
    """Norm-wise relative difference."""
    return float(np.linalg.norm(np.asarray(a, np.float64) - b) / np.linalg.norm(b))


# -- options (no OpenCL needed) --------------------------------------------------------------

@pytest.mark.parametrize("value", ["cpu", "opencl", "opencl:0:0", "opencl:portable:epyc"])
def test_device_option_accepts_specs(value):
    assert SolverOptions(device=value).device == value


@pytest.mark.parametrize("value", ["gpu", "opencl:0", "opencl:0:0:0", "opencl::1", "cuda"])
def test_device_option_rejects_malformed_specs(value):
    with pytest.raises(ValidationError, match="expected cpu, opencl or opencl:PLATFORM:DEVICE"):
        SolverOptions(device=value)


def test_device_other_than_cpu_needs_pcg():
    evaluator = BundleAdjustmentEvaluator(read_bal(TRAFALGAR), SolverOptions())
    options = SolverOptions(device="opencl", linear_solver="cholmod")
    with pytest.raises(SolverError, match="runs only linear_solver='pcg'.*'cholmod'"):
        make_step_solver(options, evaluator)


def test_float64_on_a_device_without_fp64_is_a_clear_error():
    """A fake device context (no OpenCL needed): the check comes before any build."""
    from types import SimpleNamespace

    from solver.backends.opencl import DeviceContext
    ctx = DeviceContext(SimpleNamespace(name="Tiny GPU "), None, None, fp64=False)
    with pytest.raises(SolverError, match="'Tiny GPU' has no cl_khr_fp64: use "
                       "precision=float32"):
        ctx.program("__kernel void k() {}", np.float64)


# -- discovery and selection -----------------------------------------------------------------

@needs_opencl
def test_devices_describe_each_device():
    d = DEVICES[0]
    assert d["spec"] == f"opencl:{d['platform_index']}:{d['device_index']}"
    assert d["type"] in ("cpu", "gpu", "accelerator", "custom", "other")
    assert d["global_memory_bytes"] > 0 and isinstance(d["fp64"], bool)
    assert SolverOptions(device=d["spec"]).device == d["spec"]


@needs_opencl
def test_select_by_index_and_by_name_substring():
    from solver.backends.opencl import select_device
    d = DEVICES[0]
    by_index = select_device(d["spec"])
    platform_word = d["platform"].split()[0].lower()
    by_name = select_device(f"opencl:{platform_word}:{d['device'][:4].upper()}")
    assert by_index.name.strip() == by_name.name.strip() == d["device"]
    assert select_device("opencl").name.strip() == DEVICES[0]["device"]


@needs_opencl
def test_unknown_device_is_a_clear_solver_error():
    from solver.backends.opencl import select_device
    with pytest.raises(SolverError, match=r"no OpenCL device matches 'opencl:9:nosuch'; "
                       r"available: opencl:0:0 \("):
        select_device("opencl:9:nosuch")


@needs_opencl
def test_contexts_and_programs_are_cached():
    from solver.backends.opencl import get_context
    from solver.backends.schur_kernels import SCHUR_PCG_SOURCE
    ctx = get_context("opencl")
    assert get_context(DEVICES[0]["spec"]) is ctx
    assert ctx.program(SCHUR_PCG_SOURCE, np.float32) is ctx.program(SCHUR_PCG_SOURCE,
                                                                     np.float32)


@needs_opencl
def test_cli_lists_devices():
    import contextlib
    import io
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        assert cli_main(["devices", "--json"]) == 0
    listed = json.loads(out.getvalue())
    assert [d["spec"] for d in listed] == [d["spec"] for d in DEVICES]


# -- kernels against numpy -------------------------------------------------------------------

def random_linearization(dtype: str, seed: int = 0, num_points: int = 40,
                         seen_twice: bool = True):
    """A random BA Jacobian (shuffled observations; with `seen_twice`, a camera seeing one
    point twice), residual and damping: well conditioned, so float32 can meet 1e-5."""
    rng = np.random.default_rng(seed)
    num_cameras, per_point = 6, 4
    point_index = np.repeat(np.arange(num_points), per_point)
    camera_index = np.concatenate([rng.choice(num_cameras, per_point, replace=False)
                                   for _ in range(num_points)])
    if seen_twice:
        camera_index[1] = camera_index[0]           # point 0 seen twice by one camera
    order = rng.permutation(len(point_index))
    camera_index, point_index = camera_index[order], point_index[order]
    nobs = len(point_index)
    jacobian = BAJacobian(rng.standard_normal((nobs, 2, 9)).astype(dtype),
                          rng.standard_normal((nobs, 2, 3)).astype(dtype),
                          camera_index, point_index, num_cameras, num_points)
    residual = rng.standard_normal(2 * nobs).astype(dtype)
    diagonal = (0.5 + rng.random(jacobian.shape[1])).astype(dtype)
    return jacobian, residual, diagonal


def ladybug_linearization(dtype: str):
    # The numpy evaluator: the float32 bounds below were derived from its rounding.
    evaluator = BundleAdjustmentEvaluator(read_bal(LADYBUG), SolverOptions(
        precision=dtype, cpu_kernels="numpy"))
    _, residual, jacobian = evaluator.linearize(evaluator.x0())
    diagonal = np.sqrt(jacobian.column_norms_sq() / 1e4).astype(dtype)
    return jacobian, residual, diagonal


@pytest.fixture(scope="module")
def ladybug():
    return {dtype: ladybug_linearization(dtype) for dtype in ("float64", "float32")}


def device_and_numpy_steps(jacobian, residual, diagonal, ctx=None, point_major_zt=None):
    from solver.backends.opencl import get_context
    from solver.backends.opencl_schur import DeviceSchurStep, DeviceSchurStructure
    args = (jacobian.camera_index, jacobian.point_index, jacobian.num_cameras,
            jacobian.num_points)
    structure = DeviceSchurStructure(ctx or get_context("opencl"), *args, jacobian.dtype,
                                     point_major_zt=point_major_zt)
    device = DeviceSchurStep(structure, jacobian, residual, diagonal)
    host_structure = SchurStructure(*args, pairs=False)
    return device, SchurStep(host_structure, jacobian, residual, diagonal), host_structure


# One float32 Ladybug stage gets a looser bound against the float32 numpy path (it meets
# 1e-5 against the float64 reference): the CG product S x = U x - Zc (Zp x), float32 on both
# sides by design (what CG streams): |U||x| + |Zc||Zp||x| is 34 |S x|, so each evaluation is
# 3e-6 .. 7e-6 from the exact product of the same rounded inputs, and two may differ by up to
# 1.2e-5 (the kernels and scipy's BSR loops; 7e-6 with numpy's camera-major sums). The
# preconditioner, where U and S_cc = U - sum Zt^T Zt cancel (cond(S_cc) 1e7 .. 2e8), meets
# 1e-5 because both paths sum those blocks in double before inverting them.
FLOAT32_BOUNDS = {"schur_product": 2e-5}


def compare_kernels(jacobian, residual, diagonal, tolerance, reference_dtype=None,
                    bounds=None, ctx=None, point_major_zt=None):
    """Every device stage against numpy; the numpy side in reference_dtype if given;
    `bounds` overrides the tolerance of named stages; `ctx` is the device context;
    `point_major_zt` the Zt layouts (None: the structure's default for the type)."""
    if reference_dtype is not None:
        ref = BAJacobian(jacobian.camera_blocks.astype(reference_dtype),
                         jacobian.point_blocks.astype(reference_dtype),
                         jacobian.camera_index, jacobian.point_index,
                         jacobian.num_cameras, jacobian.num_points)
        host_args = (ref, residual.astype(reference_dtype), diagonal.astype(reference_dtype))
    device, _, structure = device_and_numpy_steps(jacobian, residual, diagonal, ctx,
                                                  point_major_zt)
    host = SchurStep(structure, *host_args) if reference_dtype else SchurStep(
        structure, jacobian, residual, diagonal)
    assert device.points_ok and host.points_ok
    point_major = (structure.point_order if structure.point_order is not None
                   else np.arange(structure.num_observations))
    hessian = host.camera_hessian()
    diagonal_blocks = host.schur_blocks(hessian)[structure.diagonal_block]
    operator = host.reduced_operator(hessian)
    x = np.random.default_rng(1).standard_normal(9 * jacobian.num_cameras)
    errors = {
        "point_inverse": rel(device.point_inverse_host(), host.point_inverse),
        "zt": rel(device.zt_host()[point_major], host.zt),
        # The point-major copy, where there is one, holds the same values.
        "zt_point_major": 0.0 if device.point_major_zt_host() is None else rel(
            device.point_major_zt_host(), device.zt_host()),
        "camera_hessian": rel(device.camera_hessian_host(), hessian),
        "schur_diagonal": rel(device.schur_diagonal_host(), diagonal_blocks),
        "rhs": rel(device.rhs_host(), host.rhs),
        "schur_product": rel(device.apply_host(x.astype(jacobian.dtype)),
                             operator.matvec(x.astype(host.dtype))),
    }
    assert device.invert_preconditioner()
    errors["preconditioner"] = rel(device.preconditioner_host(),
                                   block_jacobi_inverse(operator.diagonal_blocks()))
    device.st.write("x", x)
    errors["back_substitution"] = rel(device.back_substitute("x"),
                                      host.back_substitute(x.astype(host.dtype)))
    bounds = {name: tolerance for name in errors} | (bounds or {})
    bad = {name: f"{err:.2g} > {bounds[name]:g}" for name, err in errors.items()
           if not err <= bounds[name]}
    assert not bad, f"device kernels differ from numpy: {bad}"


@needs_opencl
@pytest.mark.parametrize(("dtype", "tolerance"), PRECISIONS)
@pytest.mark.parametrize("point_major_zt", [False, True])
def test_kernels_match_numpy_on_random_data(dtype, tolerance, point_major_zt):
    compare_kernels(*random_linearization(dtype), tolerance, point_major_zt=point_major_zt)


@needs_opencl
@pytest.mark.parametrize(("dtype", "tolerance"), PRECISIONS)
def test_cg_iteration_kernels_match_numpy(dtype, tolerance):
    """One CG iteration's fused kernels: camera_product's per-camera p^T S p terms summed
    by sum_partials, and cg_update (x, r, z = M r, r.r, r.z) against numpy in float64."""
    jacobian, residual, diagonal = random_linearization(dtype)
    device, host, _ = device_and_numpy_steps(jacobian, residual, diagonal)
    assert device.invert_preconditioner()
    st, n = device.st, 9 * jacobian.num_cameras
    rng = np.random.default_rng(2)
    vectors = {name: rng.standard_normal(n).astype(dtype) for name in ("p", "x", "res")}
    for name, value in vectors.items():
        st.write(name, value)
    device.apply("p", "q")
    st.sum_partials("xy", st.num_cameras, 1, 0)
    q = st.read("q", (n,)).astype(np.float64)
    p, x, r = (vectors[name].astype(np.float64) for name in ("p", "x", "res"))
    assert rel(st.read_scalars(1)[0], p @ q) <= tolerance
    alpha = 0.37
    st.cg_update(alpha)
    m = device.preconditioner_host().astype(np.float64)
    r_new = r - st.real(alpha) * q
    z = np.einsum("cij,cj->ci", m, r_new.reshape(-1, 9)).ravel()
    got = {"x": st.read("x", (n,)), "res": st.read("res", (n,)), "z": st.read("z", (n,)),
           "dots": np.array(st.read_scalars(2))}
    want = {"x": x + st.real(alpha) * p, "res": r_new, "z": z,
            "dots": np.array([r_new @ r_new, r_new @ z])}
    errors = {name: rel(got[name], want[name]) for name in got}
    assert all(err <= tolerance for err in errors.values()), errors


@needs_opencl
def test_dot_products_accumulate_in_double_where_the_device_has_it():
    """A float32 dot product whose float32 running sum loses digits (a large term, then
    many small ones) matches numpy's float64 sum of the same float32 values."""
    jacobian, residual, diagonal = random_linearization("float32")
    device, _, _ = device_and_numpy_steps(jacobian, residual, diagonal)
    st, n = device.st, 9 * jacobian.num_cameras
    a = np.full(n, 1e-4, np.float32)
    a[0] = 1e4
    st.write("p", a)
    st.write("q", np.ones(n, np.float32))
    st.dot("p", "q", n, 0)
    want = float(a.astype(np.float64).sum())
    assert st.acc_dtype == (np.float64 if FP64 else np.float32)
    assert abs(st.read_scalars(1)[0] - want) <= (1e-12 if FP64 else 1e-6) * want


@needs_opencl
def test_float32_kernels_without_fp64_accumulate_in_float():
    """A device without cl_khr_fp64 (the flag cleared on this one) builds the float32
    kernels with acc_real = float, no fp64 pragma, and they still match numpy."""
    from solver.backends.opencl import DeviceContext, get_context, program_preamble
    ctx = get_context("opencl")
    no_fp64 = DeviceContext(ctx.device, ctx.context, ctx.queue, fp64=False)
    assert program_preamble(np.float32, False) == (
        "typedef float real;\ntypedef float acc_real;\ntypedef float jac_real;\n"
        "typedef float res_real;\n")
    assert "typedef double jac_real;" in program_preamble(np.float32, True, np.float64)
    assert "typedef double res_real;" in program_preamble(np.float32, True, np.float64)
    mixed = program_preamble(np.float32, True, np.float32, np.float64)
    assert "typedef float jac_real;" in mixed and "typedef double res_real;" in mixed
    assert "typedef double acc_real;" in program_preamble(np.float32, True)
    compare_kernels(*random_linearization("float32"), 1e-5, ctx=no_fp64)


@needs_opencl
@pytest.mark.skipif(not FP64, reason="no OpenCL device with cl_khr_fp64")
def test_kernels_match_numpy_on_ladybug_float64(ladybug):
    compare_kernels(*ladybug["float64"], 1e-12)


@needs_opencl
def test_kernels_match_numpy_on_ladybug_float32(ladybug):
    """Real data in float32: both paths compute V_p, L_p^-1 and the reduced right-hand side
    in double and round what CG streams, so they agree to 1e-5 (but for FLOAT32_BOUNDS)."""
    compare_kernels(*ladybug["float32"], 1e-5, bounds=FLOAT32_BOUNDS)


@needs_opencl
def test_kernels_match_float64_reference_on_ladybug_float32(ladybug):
    """float32 kernels against a float64 evaluation of the same float32 inputs, to 1e-5:
    cond(V_p) (up to 3e4 here) and the cancelling -g_c + W V^-1 g_p cost nothing in double.
    The quantities only rounded to float32 (L_p^-1, U, b) are within 1e-6."""
    jacobian, residual, diagonal = ladybug["float32"]
    compare_kernels(jacobian, residual, diagonal, 1e-5, reference_dtype=np.float64)
    device, _, structure = device_and_numpy_steps(jacobian, residual, diagonal)
    ref = SchurStep(structure, BAJacobian(
        jacobian.camera_blocks.astype(np.float64), jacobian.point_blocks.astype(np.float64),
        jacobian.camera_index, jacobian.point_index, jacobian.num_cameras,
        jacobian.num_points), residual.astype(np.float64), diagonal.astype(np.float64))
    assert rel(device.point_inverse_host(), ref.point_inverse) <= 1e-6
    assert rel(device.camera_hessian_host(), ref.camera_hessian()) <= 1e-6
    assert rel(device.rhs_host(), ref.rhs) <= 1e-6


@needs_opencl
def test_non_positive_point_block_fails_the_step():
    jacobian, residual, diagonal = random_linearization("float32")
    jacobian.point_blocks[jacobian.point_index == 3] = 0
    diagonal[9 * jacobian.num_cameras + 9:9 * jacobian.num_cameras + 12] = 0
    solver = make_step_solver(SolverOptions(device="opencl", linear_solver="pcg",
                                            precision="float32"), jacobian)
    result = solver.solve(jacobian, residual, PerSolveOptions(diagonal, 0.1))
    assert not result.success
    assert result.message == "1 point blocks of J^T J + D^2 are not positive definite"


# -- the pcg step and LM solves ----------------------------------------------------------------

def pcg_steps(jacobian, residual, diagonal, eta):
    """(device result, numpy result) of one pcg step; the device solver solves twice and
    must reuse its device structure (buffers, kernels) and give the same step."""
    options = SolverOptions(linear_solver="pcg", precision=jacobian.dtype.name, eta=eta)
    device = make_step_solver(options.model_copy(update={"device": "opencl"}), jacobian)
    assert type(device).__name__ == "OpenCLSchurPCGSolver"
    host = ImplicitSchurPCGSolver(jacobian.camera_index, jacobian.point_index,
                                  jacobian.num_cameras, jacobian.num_points, options)
    structure = device.structure(jacobian.dtype)
    first = device.solve(jacobian, residual, PerSolveOptions(diagonal, eta))
    second = device.solve(jacobian, residual, PerSolveOptions(diagonal, eta))
    assert device.structure(jacobian.dtype) is structure
    assert np.array_equal(first.step, second.step)
    return second, host.solve(jacobian, residual, PerSolveOptions(diagonal, eta))


@needs_opencl
@pytest.mark.parametrize(("dtype", "tolerance"), PRECISIONS)
def test_pcg_step_matches_numpy_pcg(ladybug, dtype, tolerance):
    """At the default forcing term (a few CG iterations) both paths take the same steps."""
    device, host = pcg_steps(*ladybug[dtype], 0.1)
    assert device.success and device.message.startswith("converged")
    assert device.iterations == host.iterations
    assert device.step.dtype == np.dtype(dtype)
    assert rel(device.step, host.step) <= (1e-9 if dtype == "float64" else 1e-3)


@needs_opencl
@pytest.mark.skipif(not FP64, reason="no OpenCL device with cl_khr_fp64")
def test_pcg_step_meets_a_tight_forcing_tolerance(ladybug):
    """With eta = 1e-3 (~80 CG iterations, where rounding changes the path) the device
    step still solves the reduced system to eta, checked with the numpy operator."""
    jacobian, residual, diagonal = ladybug["float64"]
    device, host = pcg_steps(jacobian, residual, diagonal, 1e-3)
    assert device.success and abs(device.iterations - host.iterations) <= 8
    structure = SchurStructure(jacobian.camera_index, jacobian.point_index,
                               jacobian.num_cameras, jacobian.num_points, pairs=False)
    step = SchurStep(structure, jacobian, residual, diagonal)
    x = device.step[:9 * jacobian.num_cameras]
    residual_norm = np.linalg.norm(step.reduced_operator(step.camera_hessian()).matvec(x)
                                   - step.rhs)
    assert residual_norm <= 1.0001e-3 * np.linalg.norm(step.rhs)
    assert rel(device.step, step.back_substitute(x)) <= 1e-10


@needs_opencl
@pytest.mark.skipif(not FP64, reason="no OpenCL device with cl_khr_fp64")
@pytest.mark.parametrize(("path", "iterations"), [(LADYBUG, 15), (TRAFALGAR, 50)])
def test_lm_on_opencl_reaches_the_cpu_final_cost(path, iterations):
    problem = read_bal(path)
    options = SolverOptions(linear_solver="pcg", max_iterations=iterations)
    cpu = solve(problem, options)
    device = solve(problem, options.model_copy(update={"device": "opencl"}))
    assert device.status == cpu.status
    assert device.final_cost < 0.5 * device.initial_cost
    assert abs(device.final_cost - cpu.final_cost) <= 1e-6 * cpu.final_cost


@needs_opencl
def test_lm_float32_on_opencl_is_close_to_float64():
    problem = read_bal(TRAFALGAR)
    reference = solve(problem, SolverOptions(linear_solver="pcg"))
    single = solve(problem, SolverOptions(device="opencl", precision="float32"))
    assert single.linear_solver == "pcg" and single.precision == "float32"
    assert abs(single.final_cost - reference.final_cost) <= 1e-4 * reference.final_cost


# -- mixed precision: float32 device solves, float64 refinement --------------------------------

def mixed_solver(jacobian, options=None):
    from solver.linear.opencl_pcg import MixedPrecisionPCGSolver
    return MixedPrecisionPCGSolver(jacobian.camera_index, jacobian.point_index,
                                   jacobian.num_cameras, jacobian.num_points,
                                   options or SolverOptions(device="opencl"))


@needs_opencl
@pytest.mark.parametrize("eta", [0.1, 1e-6])
def test_mixed_step_meets_the_float64_forcing_tolerance(ladybug, eta):
    """At eta = 1e-6 a float32-only solve stops on its recurrence residual while the true
    one is ~6e-6 (measured on PoCL); the float64-checked
    corrections bring the residual (reduced, by the numpy float64 operator, and of the
    full normal equations, point rows included) under eta |b|."""
    jacobian, residual, diagonal = ladybug["float64"]
    solver = mixed_solver(jacobian)
    result = solver.solve(jacobian, residual, PerSolveOptions(diagonal, eta))
    assert result.success and result.message.startswith("converged: float64 relative")
    assert result.step.dtype == np.float64
    assert (result.timings["refinements"] >= 1) == (eta < 1e-5)
    structure = SchurStructure(jacobian.camera_index, jacobian.point_index,
                               jacobian.num_cameras, jacobian.num_points, pairs=False)
    step = SchurStep(structure, jacobian, residual, diagonal)
    x = result.step[:9 * jacobian.num_cameras]
    reduced = np.linalg.norm(step.reduced_operator(step.camera_hessian()).matvec(x)
                             - step.rhs) / np.linalg.norm(step.rhs)
    assert reduced <= 1.01 * eta
    full = (jacobian.rmatvec(jacobian.matvec(result.step)) + diagonal**2 * result.step
            + jacobian.rmatvec(residual))
    assert np.linalg.norm(full) <= 1.01 * eta * np.linalg.norm(step.rhs)


@needs_opencl
@pytest.mark.skipif(not FP64, reason="no OpenCL device with cl_khr_fp64")
@pytest.mark.parametrize(("path", "iterations"), [(LADYBUG, 15), (TRAFALGAR, 50)])
def test_lm_with_mixed_steps_ends_near_the_float64_cost(path, iterations):
    from solver.lm import minimize
    problem = read_bal(path)
    options = SolverOptions(linear_solver="pcg", max_iterations=iterations)
    reference = solve(problem, options)
    evaluator = BundleAdjustmentEvaluator(problem, options)
    _, _, jacobian = evaluator.linearize(evaluator.x0())
    result = minimize(evaluator, evaluator.x0(), mixed_solver(jacobian), options)
    assert result.x.dtype == np.float64
    assert abs(result.final_cost - reference.final_cost) <= 1e-4 * reference.final_cost


@needs_opencl
@pytest.mark.parametrize("mixed", [False, True])
def test_device_cg_stops_at_the_deadline(ladybug, mixed):
    """As the numpy pcg: a passed deadline stops the device CG after one iteration, with
    a step that lowers the LM model, and says so."""
    import time

    from solver.linear.opencl_pcg import OpenCLSchurPCGSolver

    jacobian, residual, diagonal = ladybug["float64"]
    options = SolverOptions(device="opencl", max_linear_iterations=1000)
    solver = mixed_solver(jacobian, options) if mixed else OpenCLSchurPCGSolver(
        jacobian.camera_index, jacobian.point_index, jacobian.num_cameras,
        jacobian.num_points, options)
    result = solver.solve(jacobian, residual,
                          PerSolveOptions(diagonal, 1e-12, deadline=time.perf_counter()))
    assert result.success and result.iterations == 1 and "time limit" in result.message
    g, jd = jacobian.rmatvec(residual), jacobian.matvec(result.step)
    assert -(g @ result.step) - 0.5 * (jd @ jd + np.sum((diagonal * result.step) ** 2)) > 0
