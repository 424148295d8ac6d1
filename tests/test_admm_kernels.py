"""The fused ADMM passes and the row-split products against the numpy expressions they replace."""

import numpy as np
import pytest

from qcore import admm_kernels as kernels
from qcore.row_threads import cross_product, row_product


@pytest.fixture
def arrays():
    rng = np.random.default_rng(0)
    return [rng.standard_normal((12, 4, 7)) for _ in range(6)]


def test_combine_and_offset(arrays):
    D, VD, E, VE, U, F = arrays
    np.testing.assert_allclose(kernels.combine(D, VD), D - VD, rtol=1e-15)
    np.testing.assert_allclose(kernels.combine(D, VD, E, VE), D - VD + E - VE, rtol=1e-14, atol=1e-15)
    X, XE = np.empty_like(U), np.empty_like(U)
    kernels.offset(U, F, VD, X)
    np.testing.assert_allclose(X, U + F + VD, rtol=1e-14, atol=1e-15)
    kernels.offset(U, F, VD, X, VE, XE)
    np.testing.assert_allclose(XE, U + F + VE, rtol=1e-14, atol=1e-15)


@pytest.mark.parametrize("group", [3, 4])
def test_shrink_is_the_group_soft_threshold(group):
    rng = np.random.default_rng(group)
    X = rng.standard_normal((30, group, 5))
    X[3, :, 2] = 0.0  # a zero group stays zero
    threshold = rng.uniform(0.0, 2.0, size=(30, 5))
    norms = np.linalg.norm(X, axis=1)
    expected = X * np.maximum(1.0 - threshold / np.maximum(norms, 1e-300), 0.0)[:, None, :]
    out, dual = np.empty_like(X), np.empty_like(X)
    got_norms = kernels.shrink(X, threshold, out, dual)
    np.testing.assert_allclose(out, expected, rtol=1e-13, atol=1e-15)
    np.testing.assert_allclose(dual, X - expected, rtol=1e-13, atol=1e-15)
    np.testing.assert_allclose(got_norms, np.linalg.norm(expected, axis=1), rtol=1e-13, atol=1e-15)
    small = norms <= threshold
    assert np.all(out.transpose(0, 2, 1)[small] == 0.0)
    assert np.all(out.transpose(0, 2, 1)[~small] != 0.0)


@pytest.mark.parametrize("rows", [1, 2, 3, 101, 200_001])
def test_row_product_matches_matmul(rows):
    rng = np.random.default_rng(rows)
    T, S = rng.standard_normal((rows, 6)), rng.standard_normal((6, 6))
    out = np.empty((rows, 6))
    np.testing.assert_allclose(row_product(T, np.asfortranarray(S), out), T @ S, rtol=1e-13, atol=1e-14)


@pytest.mark.parametrize("rows", [7, 200_001])
def test_cross_product_matches_matmul(rows):
    rng = np.random.default_rng(rows)
    X, Z = rng.standard_normal((rows, 6)), rng.standard_normal((rows, 3))
    np.testing.assert_allclose(cross_product(X), X.T @ X, rtol=1e-10)
    np.testing.assert_allclose(cross_product(X, Z), X.T @ Z, rtol=1e-10, atol=1e-9)


def test_buffers_must_be_contiguous(arrays):
    D, VD, E, VE = arrays[:4]
    with pytest.raises(ValueError, match="C-contiguous"):
        kernels.combine(D, VD, E, VE, out=np.empty((7, 4, 12)).T)
    with pytest.raises(ValueError, match="C-contiguous"):
        kernels.offset(D, VD, D, np.empty((7, 4, 12)).T)
