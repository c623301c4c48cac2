"""The one CG loop (`solver.linear.cg`) on small SPD systems with fake operators, and the
preconditioners (`solver.linear.preconditioners`) on their own (unit tests: fakes)."""

from __future__ import annotations

import time

import numpy as np
import pytest

from solver.linear.base import FAILURE, MAX_ITERATIONS, SUCCESS, TIME_LIMIT
from solver.linear.cg import HostCGVectors, conjugate_gradients
from solver.linear.preconditioners import (
    DeviceSchurJacobiPreconditioner,
    JacobiPreconditioner,
    SchurJacobiPreconditioner,
)


class DenseOperator:
    """S as a dense matrix (unit-test fake of the implicit-Schur operator)."""

    def __init__(self, matrix):
        self.matrix = matrix
        self.products = 0

    def matvec(self, x):
        self.products += 1
        return self.matrix @ x


def spd(n, seed=0, condition=1e3):
    rng = np.random.default_rng(seed)
    q, _ = np.linalg.qr(rng.standard_normal((n, n)))
    return (q * np.geomspace(1.0, condition, n)) @ q.T


def jacobi(matrix):
    preconditioner = JacobiPreconditioner(1)
    assert preconditioner.update(np.diag(matrix).copy())
    return preconditioner


def test_cg_solves_a_small_spd_system_to_the_forcing_tolerance():
    matrix = spd(30)
    b = np.random.default_rng(1).standard_normal(30)
    operator = DenseOperator(matrix)
    result = conjugate_gradients(HostCGVectors(operator, b, jacobi(matrix)), 1e-10, 0, 200)
    assert result.termination == SUCCESS and result.ok
    assert np.linalg.norm(matrix @ result.x - b) <= 1.0001e-10 * np.linalg.norm(b)
    assert result.relative_residual <= 1e-10
    assert result.rhs_norm == pytest.approx(np.linalg.norm(b), rel=1e-15)
    assert result.iterations == operator.products <= 60


def test_cg_stops_at_the_cap_the_deadline_and_runs_the_minimum():
    matrix = spd(30)
    b = np.ones(30)
    capped = conjugate_gradients(HostCGVectors(DenseOperator(matrix), b, jacobi(matrix)),
                                 1e-12, 0, 3)
    assert (capped.termination, capped.iterations) == (MAX_ITERATIONS, 3)
    assert "reached 3 iterations" in capped.message and capped.x is not None
    stopped = conjugate_gradients(HostCGVectors(DenseOperator(matrix), b, jacobi(matrix)),
                                  1e-12, 0, 100, deadline=time.perf_counter())
    assert (stopped.termination, stopped.iterations) == (TIME_LIMIT, 1)
    loose = conjugate_gradients(HostCGVectors(DenseOperator(matrix), b, jacobi(matrix)),
                                0.9, 0, 100)
    minimum = loose.iterations + 3
    forced = conjugate_gradients(HostCGVectors(DenseOperator(matrix), b, jacobi(matrix)),
                                 0.9, minimum, 100)
    assert forced.termination == SUCCESS and forced.iterations == minimum


def test_cg_zero_rhs_and_an_indefinite_matrix():
    matrix = spd(10)
    zero = conjugate_gradients(HostCGVectors(DenseOperator(matrix), np.zeros(10),
                                             jacobi(matrix)), 0.1, 0, 10)
    assert (zero.termination, zero.iterations) == (SUCCESS, 0)
    assert np.array_equal(zero.x, np.zeros(10))
    indefinite = -matrix
    identity = JacobiPreconditioner(1)
    assert identity.update(np.ones(10))
    failed = conjugate_gradients(HostCGVectors(DenseOperator(indefinite), np.ones(10),
                                               identity), 0.1, 0, 10)
    assert failed.termination == FAILURE and failed.x is None and not failed.ok
    assert "not positive definite" in failed.message


class ScalarVectors:
    """CGVectors of a 1x1 system s x = b with m = 1/s (unit-test fake), recording calls."""

    def __init__(self, s, b):
        self.s, self.b, self.calls = s, b, []

    def rhs_dot(self):
        self.calls.append("rhs_dot")
        self.x = 0.0
        return self.b * self.b

    def start(self):
        self.calls.append("start")
        self.r = self.b
        self.z = self.p = self.r / self.s
        return self.r * self.z

    def matvec(self):
        self.calls.append("matvec")
        self.q = self.s * self.p
        return self.p * self.q

    def update(self, alpha):
        self.calls.append("update")
        self.x += alpha * self.p
        self.r -= alpha * self.q
        self.z = self.r / self.s
        return self.r * self.r, self.r * self.z

    def update_direction(self, beta):
        self.calls.append("update_direction")
        self.p = self.z + beta * self.p

    def solution(self):
        return self.x


def test_cg_loop_only_calls_the_vector_operations():
    vectors = ScalarVectors(4.0, 2.0)
    result = conjugate_gradients(vectors, 1e-12, 0, 10)
    assert result.x == pytest.approx(0.5) and result.iterations == 1
    assert vectors.calls == ["rhs_dot", "start", "matvec", "update"]


def test_jacobi_preconditioner_inverts_blocks_and_refuses_an_indefinite_one():
    rng = np.random.default_rng(2)
    blocks = np.stack([spd(3, seed) for seed in range(4)])
    preconditioner = JacobiPreconditioner(3, np.float32)
    assert preconditioner.update(blocks.reshape(4, 9))
    r = rng.standard_normal(12)
    expected = np.concatenate([np.linalg.solve(b, r[3 * i:3 * i + 3])
                               for i, b in enumerate(blocks)])
    z = preconditioner.apply(r.astype(np.float32))
    assert preconditioner.dtype == np.float32 and z.dtype == np.float32
    np.testing.assert_allclose(z, expected, rtol=1e-4)
    out = np.empty(12, np.float32)
    assert preconditioner.apply(r.astype(np.float32), out) is out
    blocks[2] = -blocks[2]
    assert not preconditioner.update(blocks)


class BlocksOperator:
    """An operator handing S's diagonal blocks (the numpy implicit-Schur one's way)."""

    def __init__(self, blocks):
        self.blocks = blocks

    def diagonal_blocks(self):
        return self.blocks.reshape(len(self.blocks), -1)


class InvertingOperator(BlocksOperator):
    """An operator that inverts its diagonal blocks itself (the compiled one's way)."""

    def __init__(self, blocks, inverse):
        super().__init__(blocks)
        self.inverse = inverse

    def preconditioner(self):
        return self.inverse


def test_schur_jacobi_reads_blocks_or_the_operators_own_inverses():
    blocks = np.stack([spd(9, seed) for seed in range(3)])
    from_blocks = SchurJacobiPreconditioner(np.float64)
    assert from_blocks.update(BlocksOperator(blocks))
    np.testing.assert_allclose(from_blocks.inverse, np.linalg.inv(blocks), rtol=1e-9)
    own = SchurJacobiPreconditioner(np.float32)
    assert own.update(InvertingOperator(blocks, np.linalg.inv(blocks)))
    assert own.dtype == np.float32
    assert not SchurJacobiPreconditioner().update(InvertingOperator(blocks, None))
    blocks[1] = -blocks[1]
    assert not SchurJacobiPreconditioner().update(BlocksOperator(blocks))


class FakeDeviceStep:
    """Records the device preconditioner's calls (unit-test fake of DeviceSchurStep)."""

    def __init__(self, ok):
        self.ok, self.calls = ok, []

    def invert_preconditioner(self):
        self.calls.append("invert")
        return self.ok

    def precondition(self, r, z):
        self.calls.append(("precondition", r, z))


def test_device_schur_jacobi_runs_the_steps_kernels():
    step = FakeDeviceStep(True)
    preconditioner = DeviceSchurJacobiPreconditioner()
    assert preconditioner.update(step)
    assert preconditioner.apply("res", "z") == "z"
    assert step.calls == ["invert", ("precondition", "res", "z")]
    assert not DeviceSchurJacobiPreconditioner().update(FakeDeviceStep(False))
