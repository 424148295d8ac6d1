"""SparseCholesky and the compiled sparse kernels against SciPy's reference solves."""

import threading

import numpy as np
import pytest
import scipy.sparse as sp
import scipy.sparse.linalg as sla

from qcore.kernels import sparse as sparse_kernels
from qcore.kernels.cholesky import NotPositiveDefiniteError, SparseCholesky
from qcore.operators import cotangent_laplacian
from qcore.synthetic import grid


def _laplacian(nx, ny):
    V, F = grid(nx, ny)
    return cotangent_laplacian(V[0], F)


def _spd(shift=1.0):
    L = _laplacian(14, 11)
    return sp.csc_matrix(3.0 * L + shift * sp.identity(L.shape[0]))


@pytest.mark.parametrize("k", [None, 1, 5, 32, 70])
def test_solve_matches_scipy(k):
    A = _spd()
    n = A.shape[0]
    rng = np.random.default_rng(k or 0)
    B = rng.standard_normal(n if k is None else (n, k))
    x = SparseCholesky(A).solve(B)
    assert x.shape == B.shape
    np.testing.assert_allclose(x, sla.spsolve(A, B).reshape(B.shape), rtol=1e-10, atol=1e-12)
    assert np.abs(A @ x - B).max() < 1e-10 * np.abs(B).max()


def test_one_factor_solves_any_column_counts_in_turn():
    """The scratch space kept between solves follows the column count (and the block width)."""
    A = _spd()
    chol = SparseCholesky(A)
    rng = np.random.default_rng(3)
    for k in (150, 5, 200, 150, 1):
        B = rng.standard_normal((A.shape[0], k))
        np.testing.assert_allclose(chol.solve(B), sla.spsolve(A, B).reshape(B.shape), rtol=1e-10, atol=1e-12)


def test_solve_into_out_and_in_place():
    A = _spd()
    B = np.random.default_rng(1).standard_normal((A.shape[0], 40))
    chol = SparseCholesky(A)
    expected = sla.spsolve(A, B)
    out = np.empty_like(B)
    assert chol.solve(B, out=out) is out
    np.testing.assert_allclose(out, expected, rtol=1e-10, atol=1e-12)
    same = B.copy()
    chol.solve(same, out=same)  # B and out alike: the right-hand side is copied first
    np.testing.assert_allclose(same, expected, rtol=1e-10, atol=1e-12)
    with pytest.raises(ValueError, match="C-contiguous float64"):
        chol.solve(B, out=np.empty((B.shape[1], B.shape[0])).T)


@pytest.mark.parametrize("k", [1, 5, 32, 150])
def test_single_precision_substitution_agrees_with_double(k):
    """dtype=float32 rounds the factor and substitutes in single precision: the result is still
    double, within a few single-precision roundings of the double solve (cond(A) is about 25)."""
    A = _spd()
    B = np.random.default_rng(k).standard_normal((A.shape[0], k))
    single = SparseCholesky(A, dtype=np.float32)
    x = single.solve(B)
    assert x.dtype == np.float64 and single.dtype == np.float32
    exact = SparseCholesky(A).solve(B)
    error = np.linalg.norm(x - exact, axis=0) / np.linalg.norm(exact, axis=0)
    assert error.max() < 1e-6
    assert error.max() > 1e-10  # it did run in single precision
    with pytest.raises(ValueError, match="float32 or float64"):
        SparseCholesky(A, dtype=np.float16)


# the factor's dtype, and of B and out: double throughout, and the Laplacian step's single
# precision with double or (the single-precision U-step's) single B and out
@pytest.mark.parametrize("dtype, rtol, b_dtype", [(np.float64, 1e-9, np.float64), (np.float32, 2e-6, np.float64),
                                                  (np.float32, 2e-6, np.float32)])
@pytest.mark.parametrize("k", [3, 75, 150, 230])
def test_admm_step_solves_updates_the_dual_and_gives_d_minus_v(k, dtype, rtol, b_dtype):
    """Two ADMM steps D = s A^-1 (B + V), V <- B + V - D, out = D - V (the Laplacian step 5.18),
    the dual V kept by the factor between them, against spsolve; in double precision and with a
    single-precision substitution and dual variable (the Laplacian step's), B and out in double or
    in single precision (the single-precision U-step's result and argument)."""
    A = _spd()
    chol = SparseCholesky(A, dtype=dtype)
    rng = np.random.default_rng(k)
    V, out = chol.dual_variable(k), np.empty((A.shape[0], k), dtype=b_dtype)
    tol = rtol if b_dtype == np.float64 else max(rtol, 2e-6)  # a single-precision out is rounded once more
    expected_V = np.zeros((A.shape[0], k))
    for _ in range(2):
        B = rng.standard_normal((A.shape[0], k)).astype(b_dtype)
        chol.admm_step(B, V, out, scale=2.5)
        D = 2.5 * sla.spsolve(A, B.astype(float) + expected_V).reshape(B.shape)
        expected_V = B.astype(float) + expected_V - D
        np.testing.assert_allclose(out, D - expected_V, rtol=tol, atol=10 * tol)
    with pytest.raises(ValueError, match="overlap"):
        chol.admm_step(out, V, out)
    with pytest.raises(ValueError, match="C-contiguous float64"):
        chol.admm_step(B, V, out[:, :1])
    with pytest.raises(ValueError, match="out must be a C-contiguous float64 or float32 array"):
        chol.admm_step(B, V, out.astype(np.int32))
    with pytest.raises(ValueError, match="dual variable"):
        chol.admm_step(B, np.zeros((1, 2, 3)), out)
    with pytest.raises(ValueError, match="the factor's"):  # the dual variable has the factor's dtype
        chol.admm_step(B, V.astype(np.float32 if dtype == np.float64 else np.float64), out)


def test_rejects_matrices_that_are_not_spd():
    A = _spd()
    with pytest.raises(NotPositiveDefiniteError, match="not positive definite"):
        SparseCholesky(A - 50.0 * sp.identity(A.shape[0]))  # symmetric indefinite
    with pytest.raises(NotPositiveDefiniteError, match="not symmetric"):
        SparseCholesky(A + sp.random(A.shape[0], A.shape[0], density=0.01, random_state=0))
    with pytest.raises(NotPositiveDefiniteError):  # the Laplacian alone is singular
        SparseCholesky(_laplacian(5, 4))
    with pytest.raises(ValueError, match="square"):
        SparseCholesky(sp.identity(3, format="csr")[:2])
    with pytest.raises(ValueError, match="right-hand side"):
        SparseCholesky(A).solve(np.ones(A.shape[0] + 1))


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_factor_on_a_known_pattern_matches_a_fresh_one(dtype):
    """Another matrix on the Laplacian's pattern (as λ1 L + ρ I after the heat step's M + t L)
    reuses the ordering and fill of the first factor: same order, same pattern, same solves."""
    L = _laplacian(14, 11)
    first = SparseCholesky(sp.diags(np.linspace(0.5, 2.0, L.shape[0])) + 0.1 * L)
    A = sp.csc_matrix(7.5 * L + 10.0 * sp.identity(L.shape[0]))
    fresh, reused = SparseCholesky(A, dtype=dtype), SparseCholesky(A, dtype=dtype, pattern_of=first)
    assert reused.reused_pattern and not fresh.reused_pattern
    np.testing.assert_array_equal(reused._order, first._order)
    assert reused._L.dtype == reused._U.dtype == reused._inv_pivots.dtype == dtype
    B = np.random.default_rng(4).standard_normal((A.shape[0], 30))
    tol = 1e-12 if dtype == np.float64 else 2e-6
    expected = sla.spsolve(A, B)
    np.testing.assert_allclose(reused.solve(B), expected, rtol=0, atol=tol * np.abs(expected).max())
    if dtype == np.float64:  # the same factor, up to rounding, whichever way it was computed
        np.testing.assert_allclose(reused._inv_pivots, fresh._inv_pivots, rtol=1e-12)


def test_factor_on_a_pattern_that_does_not_hold_the_matrix_starts_afresh():
    L = _laplacian(9, 8)
    n = L.shape[0]
    A = sp.csc_matrix(2.0 * L + sp.identity(n))
    B = np.random.default_rng(5).standard_normal((n, 3))
    # a pattern without A's off-diagonal entries
    diagonal = SparseCholesky(sp.identity(n, format="csc"))
    chol = SparseCholesky(A, pattern_of=diagonal)
    assert not chol.reused_pattern
    np.testing.assert_allclose(chol.solve(B), sla.spsolve(A, B), rtol=1e-10, atol=1e-12)
    # a factor that lost one entry of its fill: its pattern is not closed under elimination
    full = SparseCholesky(A)
    fill = sp.csr_matrix(full._L)
    fill.data[:] = 1.0
    structural = sp.tril(sp.csr_matrix(A[full._order][:, full._order]), k=-1).astype(bool)
    fill_only = (fill - fill.multiply(structural)).tocoo()
    assert fill_only.nnz > 0
    i, j = int(fill_only.row[0]), int(fill_only.col[0])
    broken = SparseCholesky(A)
    keep_l = sp.csr_matrix(broken._L.copy())
    keep_l[i, j] = 0.0
    keep_l.eliminate_zeros()
    keep_u = sp.csr_matrix(broken._U.copy())
    keep_u[j, i] = 0.0
    keep_u.eliminate_zeros()
    broken._L, broken._U = sparse_kernels.csr64(keep_l), sparse_kernels.csr64(keep_u)
    chol = SparseCholesky(A, pattern_of=broken)
    assert not chol.reused_pattern
    np.testing.assert_allclose(chol.solve(B), sla.spsolve(A, B), rtol=1e-10, atol=1e-12)
    # a matrix of another size ignores the pattern
    assert not SparseCholesky(sp.identity(4, format="csc"), pattern_of=full).reused_pattern


def test_factor_on_a_known_pattern_rejects_matrices_that_are_not_positive_definite():
    L = _laplacian(9, 8)
    first = SparseCholesky(L + sp.identity(L.shape[0]))
    with pytest.raises(NotPositiveDefiniteError, match="not positive definite"):
        SparseCholesky(L - 0.5 * sp.identity(L.shape[0]), pattern_of=first)
    with pytest.raises(NotPositiveDefiniteError, match="not positive definite"):
        SparseCholesky(L, pattern_of=first)  # singular by the constants


def test_quadratic_form_is_the_trace():
    A = _spd()
    C = np.random.default_rng(2).standard_normal((A.shape[0], 9))
    assert sparse_kernels.SymmetricForm(A)(C) == pytest.approx(float(np.vdot(C, A @ C)), rel=1e-12)


def test_concurrent_solves_from_threads_are_correct():
    A = _spd()
    chol = SparseCholesky(A)
    rng = np.random.default_rng(3)
    rhs = [rng.standard_normal((A.shape[0], 20)) for _ in range(4)]
    results = [None] * len(rhs)

    def work(i):
        for _ in range(5):
            results[i] = chol.solve(rhs[i])

    threads = [threading.Thread(target=work, args=(i,)) for i in range(len(rhs))]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    for B, x in zip(rhs, results):
        np.testing.assert_allclose(x, sla.spsolve(A, B), rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize("k, threads, width", [(1, 2, 1), (2, 2, 8), (150, 2, 80), (200, 2, 104), (201, 2, 104), (150, 1, 80),
                                              (300, 2, 80), (7, 4, 8), (25, 2, 16), (50, 2, 48), (36, 2, 48)])
def test_block_width_shares_the_columns_evenly(k, threads, width):
    """Whole vector registers, as few blocks as fit, then a multiple of the threads; no width
    in the slow range between 16 and 48; one column alone is a block of width 1."""
    assert sparse_kernels.block_width(k, threads) == width
    blocks = -(-k // width)
    assert (width % sparse_kernels.LANES == 0 or k == width == 1) and width <= sparse_kernels.MAX_BLOCK_COLUMNS
    assert not 2 * sparse_kernels.LANES < width < sparse_kernels.NARROWEST_WIDE_BLOCK
    assert blocks % threads == 0 or width in (1, sparse_kernels.LANES, sparse_kernels.NARROWEST_WIDE_BLOCK)


def test_compiled_kernels_close_over_numbers_only():
    """numba's disk cache keys a closure on its pickled cells.  A compiled function in a cell pickles
    differently in every process, and the solve kernel that held its three phases that way was
    compiled anew in every process (2-8 s per block width); closing over the width alone, it is
    found in the cache again.  The shrink kernels close over their algebra's flag alone."""
    from qcore.kernels import admm as admm_kernels

    for width in (1, 8, 48, 80):
        kernel = sparse_kernels._make_lu_solve(width)
        assert [cell.cell_contents for cell in kernel.py_func.__closure__] == [width]
    for kernel in admm_kernels._SHRINK.values():
        assert all(isinstance(cell.cell_contents, bool) for cell in kernel.py_func.__closure__)


@pytest.mark.parametrize("backend", ["compiled", "reference"])
def test_the_backends_factorizations_and_laplacian_steps(backend):
    """Through the backend interface: the heat method's factorization solves A X = B, and the
    Laplacian step (5.18) from V_D = 0 gives D - V_D = 2 D - U with D = ρ (λ1 L + ρ I)^-1 U, and
    the Laplacian energy (λ1 / 2) tr(Uᵀ L U); the compiled step's single-precision substitution
    to 1e-5 of the largest entry."""
    from qcore.kernels.backend import CompiledBackend
    from qcore.sparse_backend import REFERENCE

    be = CompiledBackend() if backend == "compiled" else REFERENCE
    (V,), F = grid(12, 12)
    L = cotangent_laplacian(V, F)
    n = L.shape[0]
    rng = np.random.default_rng(3)
    A = sp.csc_matrix(L + 0.5 * sp.identity(n))
    B = rng.standard_normal((n, 5))
    np.testing.assert_allclose(be.factorize(A).solve(B), sla.spsolve(A, B), rtol=1e-9, atol=1e-10)
    lam1, rho, k = 2.0, 3.0, 6
    step = be.laplacian(L, lam1, rho, pattern_of=be.factorize(A))
    step.reset(k)
    U, out = rng.standard_normal((n, k)), np.empty((n, k))
    step.step(U, out)
    D = rho * sla.spsolve(sp.csc_matrix(lam1 * L + rho * sp.identity(n)), U)
    tol = 1e-5 if backend == "compiled" else 1e-10
    np.testing.assert_allclose(out, 2 * D - U, rtol=tol, atol=tol * np.abs(U).max())
    assert step.energy(U) == pytest.approx(0.5 * lam1 * float(np.vdot(U, L @ U)), rel=1e-10)
