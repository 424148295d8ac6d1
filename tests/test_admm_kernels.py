"""The fused ADMM passes and the row-split products against the numpy expressions they replace;
the passes of the backend interface (qcore.sparse_backend) on both backends."""

import numpy as np
import pytest

from qcore.kernels import admm as kernels
from qcore.kernels.backend import CompiledBackend
from qcore.kernels.row_threads import cross_product, row_product
from qcore.sparse_algebra import QuaternionAlgebra, RealAlgebra
from qcore.sparse_backend import REFERENCE

BACKENDS = {"compiled": CompiledBackend(np.float64, np.float64), "reference": REFERENCE}


@pytest.fixture
def arrays():
    rng = np.random.default_rng(0)
    return [rng.standard_normal((12, 4, 7)) for _ in range(6)]


def test_combine(arrays):
    D, VD, E, VE, G, _ = arrays
    np.testing.assert_allclose(kernels.combine(G, D, VD), G + D - VD, rtol=1e-14, atol=1e-15)
    P = D - VD  # with the Laplacian, D - V_D comes whole from its step
    np.testing.assert_allclose(kernels.combine(G, E, VE, P), G + P + E - VE, rtol=1e-14, atol=1e-15)


@pytest.mark.parametrize("backend", sorted(BACKENDS))
def test_the_backends_combine(arrays, backend):
    """The U-step's argument through the interface: G + D - V_D (5.10), G + P + E - V_E (5.16)."""
    D, VD, E, VE, G, _ = arrays
    out = np.empty_like(D)
    assert BACKENDS[backend].combine(G, D, VD, out=out) is None
    np.testing.assert_allclose(out, G + D - VD, rtol=1e-14, atol=1e-15)
    P = D - VD
    BACKENDS[backend].combine(G, E, VE, P, out=out)
    np.testing.assert_allclose(out, G + P + E - VE, rtol=1e-14, atol=1e-15)


def test_combine_writes_the_single_precision_u_step_argument(arrays):
    """The U-step's side in single precision: a float32 G and out, the rest double; the sum is
    formed in double and rounded once."""
    D, VD, E, VE, G, _ = arrays
    G32, P = G.astype(np.float32), D - VD
    out = np.empty(D.shape, dtype=np.float32)
    kernels.combine(G32, E, VE, P, out=out)
    exact = G32.astype(float) + P + E - VE
    assert out.dtype == np.float32
    np.testing.assert_allclose(out, exact, rtol=1e-7, atol=1e-7 * np.abs(exact).max())
    assert np.abs(out - exact).max() > 0  # it was rounded to single precision


def _objective_inputs(group, n, m, rng):
    """W W* as the shrink takes it, Y W*, and the algebra that gives the reference sums."""
    A = RealAlgebra() if group == 3 else QuaternionAlgebra()
    W = A.small_random(m, 6, rng)
    Y = A.random(n, 6, rng)
    M = W @ A.adj(W)
    return A, M, A.small_parts(M), A.groups(A.cross(Y, W)).copy()


@pytest.mark.parametrize("backend", sorted(BACKENDS))
@pytest.mark.parametrize("group", [3, 4])
def test_shrink_is_the_group_soft_threshold(group, backend):
    """out = prox(X) and V <- X - out for X = U + V, X never stored."""
    rng = np.random.default_rng(group)
    U, V = (rng.standard_normal((30, group, 5)) for _ in range(2))
    U[3, :, 2], V[3, :, 2] = 0.0, 0.0  # a zero group stays zero
    U[4, :, 2], V[4, :, 2] = 0.0, 0.0  # also with a zero threshold
    X = U + V
    threshold = rng.uniform(0.0, 2.0, size=(30, 5))
    threshold[4:6, :] = 0.0  # nothing shrinks: out = X
    norms = np.linalg.norm(X, axis=1)
    expected = X * np.maximum(1.0 - threshold / np.maximum(norms, 1e-300), 0.0)[:, None, :]
    out, dual = np.empty_like(X), V.copy()
    BACKENDS[backend].shrink(U, dual, threshold, out, *_objective_inputs(group, 30, 5, rng)[2:], with_quadratic=True)
    np.testing.assert_allclose(out, expected, rtol=1e-13, atol=1e-15)
    np.testing.assert_allclose(dual, X - expected, rtol=1e-13, atol=1e-15)
    small = (norms <= threshold) & (threshold > 0)
    assert np.all(out.transpose(0, 2, 1)[small] == 0.0)
    assert np.all(out.transpose(0, 2, 1)[~small & (norms > 0)] != 0.0)
    np.testing.assert_array_equal(out[4:6], X[4:6])  # a zero threshold leaves X as it is
    assert np.all(dual[4:6] == 0.0)


@pytest.mark.parametrize("group", [3, 4])
def test_shrink_of_a_single_precision_u_step(group):
    """U (the U-step's result) may be float32: the same shrink as of U in double precision."""
    rng = np.random.default_rng(10 + group)
    U, V = (rng.standard_normal((40, group, 6)) for _ in range(2))
    U32 = U.astype(np.float32)
    threshold = rng.uniform(0.0, 2.0, size=(40, 6))
    inputs = _objective_inputs(group, 40, 6, rng)[2:]
    out, dual = np.empty_like(U), V.copy()
    got = kernels.shrink(U32, dual, threshold, out, *inputs)
    ref_out, ref_dual = np.empty_like(U), V.copy()
    expected = kernels.shrink(U32.astype(float), ref_dual, threshold, ref_out, *inputs)
    assert out.dtype == dual.dtype == np.float64
    np.testing.assert_array_equal(out, ref_out)
    np.testing.assert_array_equal(dual, ref_dual)
    np.testing.assert_allclose(got, expected, rtol=1e-14)


@pytest.mark.parametrize("backend", sorted(BACKENDS))
@pytest.mark.parametrize("group", [3, 4])
@pytest.mark.parametrize("rows", [1, 30, 1000])
def test_shrink_gives_the_objective_sums_at_its_result(group, rows, backend):
    """<X* X, W W*>, <X, Y W*> and Σ t_ij ||x_ij|| at the shrunk X, against the Gram matrix of
    the algebra: the compiled shrink's quadratic sum goes over each row's nonzero groups only (the
    reference shrink leaves it to the Gram matrix)."""
    rng = np.random.default_rng(rows + group)
    m = 7
    U, V = (rng.standard_normal((rows, group, m)) for _ in range(2))
    threshold = rng.uniform(0.0, 2.5, size=(rows, m))  # most groups become zero, not all
    A, M, parts, YW = _objective_inputs(group, rows, m, rng)
    out = np.empty_like(U)
    U2, V2 = U.copy(), V.copy()
    shrink = BACKENDS[backend].shrink
    quadratic, cross, weighted, fraction = shrink(U, V, threshold, out, parts, YW, with_quadratic=True)
    X = out.reshape(-1, m) if group == 3 else out.reshape(rows, group * m)  # the algebra's layout
    assert 0 < np.count_nonzero(A.norms(X)) < A.norms(X).size or rows == 1
    assert fraction == np.count_nonzero(A.norms(X)) / A.norms(X).size
    skipped = shrink(U2, V2, threshold, np.empty_like(out), parts, YW, with_quadratic=False)
    assert skipped.quadratic is None and skipped[1:] == (cross, weighted, fraction)
    if backend == "compiled":
        np.testing.assert_allclose(quadratic, A.inner(A.gram(X), M), rtol=1e-12, atol=1e-12)
    else:
        assert quadratic is None
    np.testing.assert_allclose(cross, float(np.vdot(out, YW)), rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(weighted, float(np.vdot(threshold, A.norms(X))), rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("dtype, rtol", [(np.float64, 1e-13), (np.float32, 1e-5)])
@pytest.mark.parametrize("rows", [1, 2, 3, 101, 200_001])
def test_row_product_matches_matmul(rows, dtype, rtol):
    """In the precision of out: float32 out takes float32 products (the single-precision U-step)."""
    rng = np.random.default_rng(rows)
    T, S = rng.standard_normal((rows, 6)), rng.standard_normal((6, 6))
    out = np.empty((rows, 6), dtype=dtype)
    expected = T.astype(dtype).astype(float) @ S.astype(dtype).astype(float)
    got = row_product(T.astype(dtype), np.asfortranarray(S), out)
    assert got is out
    np.testing.assert_allclose(out, expected, rtol=rtol, atol=rtol)
    with pytest.raises(ValueError, match="float64 or float32 out"):
        row_product(T, S, np.empty((rows, 6), dtype=np.int64))


def test_combine_with_form_gives_the_quadratic_form_in_the_same_pass(arrays):
    """The Laplacian fits' U-step argument G + P + E - V_E, with the energy tr(Eᵀ A E) of the
    shrink's last result E as n rows (here 12 rows of 4 x 7): the sum as :func:`combine` makes
    it, and the form as SymmetricForm and the dense trace give it."""
    import scipy.sparse as sp

    from qcore.kernels.sparse import SymmetricForm

    D, VD, E, VE, G, _ = arrays
    B = sp.random(12, 12, density=0.3, random_state=2)
    A = (B + B.T + 5.0 * sp.identity(12)).tocsr()
    G32, P = G.astype(np.float32), (D - VD).astype(np.float32)
    out, expected = np.empty(D.shape, dtype=np.float32), np.empty(D.shape, dtype=np.float32)
    form = kernels.combine_with_form(G32, E, VE, P, SymmetricForm(A), out)
    kernels.combine(G32, E, VE, P, out=expected)
    np.testing.assert_array_equal(out, expected)
    rows = E.reshape(12, -1)
    assert form == pytest.approx(float(np.vdot(rows, A @ rows)), rel=1e-12)
    assert form == pytest.approx(SymmetricForm(A)(rows), rel=1e-13)
    with pytest.raises(ValueError, match="rows of the quadratic form"):
        kernels.combine_with_form(G32, E, VE, P, SymmetricForm(sp.identity(5)), out)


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
        kernels.shrink(D, VD, np.zeros((12, 7)), np.empty((7, 4, 12)).T, np.zeros((4, 7, 7)), E)
    with pytest.raises(ValueError, match="threshold"):
        kernels.shrink(D, VD, np.zeros((12, 4)), VE, np.zeros((4, 7, 7)), E)
    with pytest.raises(ValueError, match="neither real nor quaternion"):
        kernels.shrink(D, VD, np.zeros((12, 7)), VE, np.zeros((1, 7, 7)), E)
