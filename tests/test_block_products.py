"""`solver.linear.block_products` against numpy's stacked matmul / einsum."""

import numpy as np
import pytest

from solver.linear.block_products import (
    LOWER,
    lower_grams,
    lower_times_transposed,
    outer_sum,
    times_vector,
    transposed_times_vector,
)

N = 37


@pytest.fixture
def rng():
    return np.random.default_rng(3)


def test_lower_grams_are_the_lower_triangle_of_jp_t_jp(rng):
    jp = rng.standard_normal((N, 2, 3))
    full = np.matmul(jp.transpose(0, 2, 1), jp).reshape(N, 9)
    np.testing.assert_allclose(lower_grams(jp, np.empty((N, 6))), full[:, LOWER],
                               rtol=1e-14, atol=1e-14)


@pytest.mark.parametrize("width", [3, 9])
def test_transposed_times_vector(rng, width):
    a, r = rng.standard_normal((N, 2, width)), rng.standard_normal((N, 2))
    np.testing.assert_allclose(transposed_times_vector(a, r, np.empty((N, width))),
                               np.einsum("kij,ki->kj", a, r), rtol=1e-14, atol=1e-14)


@pytest.mark.parametrize("width", [3, 9])
def test_times_vector(rng, width):
    a, x = rng.standard_normal((N, 2, width)), rng.standard_normal((N, width))
    np.testing.assert_allclose(times_vector(a, x, np.empty((N, 2))),
                               np.einsum("kij,kj->ki", a, x), rtol=1e-14, atol=1e-14)


def test_lower_times_transposed_reads_only_the_lower_triangle(rng):
    lower = np.tril(rng.standard_normal((N, 3, 3)))
    noisy = lower + np.triu(rng.standard_normal((N, 3, 3)), 1)   # ignored upper part
    jp = rng.standard_normal((N, 2, 3))
    got = lower_times_transposed(noisy.reshape(N, 9), jp, np.empty((N, 3, 2)))
    np.testing.assert_allclose(got, np.matmul(lower, jp.transpose(0, 2, 1)),
                               rtol=1e-14, atol=1e-14)


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_outer_sum_is_the_block_product(rng, dtype):
    a = rng.standard_normal((N, 3, 2)).astype(dtype)
    b = rng.standard_normal((N, 2, 9)).astype(dtype)
    got = outer_sum(a, b, np.empty((N, 3, 9), dtype), np.empty((N, 3, 9), dtype))
    assert got.dtype == dtype
    np.testing.assert_allclose(got, np.matmul(a.astype(np.float64), b.astype(np.float64)),
                               rtol=1e-5 if dtype == np.float32 else 1e-14, atol=1e-6)
