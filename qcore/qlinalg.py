"""Quaternion Hermitian eigendecomposition (thesis equations 4.3 and 4.7).

A quaternion Hermitian matrix ``H = U Λ U*`` has real eigenvalues.  Its complex adjoint
``chi(H)`` (see :func:`qcore.quaternion.complex_adjoint`) is complex Hermitian with the same
eigenvalues, each twice: the eigenspace of a quaternion eigenvector ``u`` is spanned by the
adjoint's two columns ``x = [z1; -conj z2]`` and ``J x = [z2; conj z1]``.  :func:`qeigh` runs
LAPACK on ``chi(H)`` and turns each pair back into one quaternion eigenvector; when quaternion
eigenvalues repeat, the complex eigenvectors of a cluster are arbitrary mixtures, and a
pivoted quaternion Gram–Schmidt inside the cluster picks an orthonormal quaternion basis of it.

Only the top K eigenpairs of a large matrix (the Gram matrix of many frames, with K components
kept) come from a block Krylov method on the quaternion matrix itself (:func:`_krylov_top`):
its cost grows like f² K per cycle instead of the (2f)³ of reducing the adjoint to tridiagonal
form, and it hands back to LAPACK when it does not converge in a few cycles.
"""

from __future__ import annotations

import numpy as np
import scipy.linalg

from .quaternion import QArray, complex_adjoint, from_complex_adjoint_column

__all__ = ["qeigh", "qeigvalsh", "is_hermitian", "off_identity"]


def is_hermitian(H: QArray, rtol: float = 1e-10) -> bool:
    """True when ``H* == H`` up to ``rtol`` relative to the largest entry."""
    scale = max(float(np.abs(H.z1).max(initial=0.0)), float(np.abs(H.z2).max(initial=0.0)), 1e-300)
    Hh = H.H
    return bool(np.abs(H.z1 - Hh.z1).max(initial=0.0) <= rtol * scale and np.abs(H.z2 - Hh.z2).max(initial=0.0) <= rtol * scale)


def _cluster_tolerance(w: np.ndarray, size: int) -> float:
    """Eigenvalues closer than this are one cluster (the backward error of LAPACK's eigh)."""
    scale = float(np.abs(w).max(initial=0.0))
    return 64.0 * size * np.finfo(float).eps * max(scale, np.finfo(float).tiny)


def _cluster_bounds(w: np.ndarray, tol: float) -> np.ndarray:
    """Start indices of runs of descending ``w`` whose neighbours differ by at most ``tol``, plus len(w)."""
    breaks = np.flatnonzero(np.diff(w) < -tol) + 1
    return np.concatenate([[0], breaks, [len(w)]])


def _pivoted_quaternion_basis(X: np.ndarray, m: int) -> np.ndarray:
    """``m`` adjoint columns spanning, with their J images, the complex span of ``X`` (2n x s).

    Repeatedly takes the residual column of largest norm, normalizes it to ``x`` and removes
    both ``x`` and ``J x`` from all residuals, so the chosen quaternion vectors are orthonormal.
    """
    n = X.shape[0] // 2
    R = X.copy()
    chosen = np.empty((X.shape[0], m), dtype=X.dtype)
    for c in range(m):
        norms = np.linalg.norm(R, axis=0)
        p = int(np.argmax(norms))
        x = R[:, p] / norms[p]
        jx = np.concatenate([-x[n:].conj(), x[:n].conj()])  # J x for x = [z1; -conj z2]
        R -= np.outer(x, x.conj() @ R) + np.outer(jx, jx.conj() @ R)
        chosen[:, c] = x
    return chosen


def _quaternion_eigenvectors(w: np.ndarray, X: np.ndarray, H_adj: np.ndarray, tol: float | None = None):
    """Turn descending adjoint eigenpairs ``(w, X)`` into quaternion eigenpairs.

    Eigenvalues equal to LAPACK's accuracy (within 64 N eps max|w|) form a cluster.  An isolated
    pair gives one quaternion eigenvector (either column).  In a larger cluster the complex
    vectors are arbitrary mixtures: a pivoted quaternion Gram-Schmidt picks an orthonormal
    quaternion basis of its space, with Rayleigh quotients as eigenvalues.  (Eigenvalues only
    nearly equal are separated by LAPACK, and the few pairs it leaves slightly non-orthogonal are
    mended by :func:`_orthonormalized`.)  ``tol``: the cluster tolerance, when ``w`` is part of a
    computed spectrum whose largest magnitude it may not hold.  Returns ``(values, columns)``.
    """
    bounds = _cluster_bounds(w, _cluster_tolerance(w, X.shape[0]) if tol is None else tol)
    sizes = np.diff(bounds)
    if (sizes == 2).all():  # the generic case: every quaternion eigenvalue simple
        starts = bounds[:-1]
        return 0.5 * (w[starts] + w[starts + 1]), X[:, starts]
    values, columns = [], []
    for start, size in zip(bounds[:-1], sizes):
        if size == 2:
            values.append(np.array([0.5 * (w[start] + w[start + 1])]))
            columns.append(X[:, start : start + 1])
            continue
        m = max(1, int(round(size / 2)))
        cols = _pivoted_quaternion_basis(X[:, start : start + size], m)
        rayleigh = np.real(np.einsum("ij,ij->j", cols.conj(), H_adj @ cols))
        order = np.argsort(-rayleigh, kind="stable")
        values.append(rayleigh[order])
        columns.append(cols[:, order])
    return np.concatenate(values), np.concatenate(columns, axis=1)


#: quaternion matrices at least this large, asked for at most 1/8 of their eigenpairs, get their top
#: eigenpairs from the block Krylov solver (:func:`_krylov_top`) instead of LAPACK on the adjoint
KRYLOV_MIN_SIZE = 512
#: up to this many rows the whole spectrum is solved by LAPACK's divide and conquer, above it the
#: top eigenpairs by its subset solver: where the two cross (benchmarks/README.md, "Small eigenproblems")
FULL_SOLVE_SIZE = 160
#: Ritz pairs are accepted when every residual ``|H v - v θ|`` is at most this times ``θ_1``
KRYLOV_TOL = 1e-11
KRYLOV_MAX_CYCLES = 12


def _qcat(blocks) -> QArray:
    return QArray(np.concatenate([b.z1 for b in blocks], axis=1), np.concatenate([b.z2 for b in blocks], axis=1))


#: Cholesky QR's first pass must leave ``Y* Y`` within this of the identity: it does so when
#: the block's condition number is below about 1e5 (the pass squares it), and the second pass
#: then makes the block orthonormal to rounding; a block worse conditioned goes column by column
CHOLESKY_QR_MAX_DRIFT = 1e-6


def off_identity(S: QArray) -> float:
    """The largest entry of ``S - I`` (S quaternion, square): how far a basis' Gram matrix is from orthonormal."""
    return max(float(np.abs(S.z1 - np.eye(S.shape[0])).max()), float(np.abs(S.z2).max()))


def _cholesky_qr2(Y: QArray) -> QArray | None:
    """``Y R^-1`` with ``Y* Y = R* R``, twice (CholeskyQR2: orthonormal to rounding when ``Y`` is
    well conditioned): a handful of products instead of a Gram–Schmidt step per column.  None
    when the first pass leaves the block further than :data:`CHOLESKY_QR_MAX_DRIFT` from
    orthonormal (its condition number is too large for the second to mend) or the Cholesky
    factorization fails."""
    from .qfactor import qcholesky, qsolve_triangular

    S = Y.H @ Y
    for attempt in range(2):
        try:
            R = qcholesky(S, check_hermitian=False)
        except np.linalg.LinAlgError:
            return None
        Y = qsolve_triangular(R, Y.H, trans="C").H
        if attempt == 0:
            S = Y.H @ Y
            if not off_identity(S) <= CHOLESKY_QR_MAX_DRIFT:  # NaN included
                return None
    return Y


def _orthonormal_block(Y: QArray, Q: QArray | None, rtol: float = 1e-12) -> QArray:
    """An orthonormal quaternion basis of the part of span(Y) orthogonal to span(Q) (Q orthonormal).

    Classical Gram–Schmidt applied twice ("twice is enough": orthogonal to rounding without
    forming Y* Y, which would square the condition number) against Q as one block.  A column
    whose remaining norm is at most ``rtol`` times its own norm before is rounding, not a new
    direction, and is dropped, so a Krylov space that stops growing ends.  Within the block:
    Cholesky QR twice when the block is well conditioned (:func:`_cholesky_qr2`), else
    Gram–Schmidt column by column.
    """
    before = np.sqrt(Y.norm2().sum(axis=0))
    if Q is not None:
        for _ in range(2):
            Y = Y - Q @ (Q.H @ Y)
    if Y.shape[1] > 1 and (np.sqrt(Y.norm2().sum(axis=0)) > rtol * before).all():
        fast = _cholesky_qr2(Y)
        if fast is not None:
            return fast
    chosen: list[QArray] = []
    for c in range(Y.shape[1]):
        v = Y[:, c : c + 1]
        for _ in range(2 if chosen else 0):
            C = _qcat(chosen)
            v = v - C @ (C.H @ v)
        norm = float(np.sqrt(v.norm2().sum()))
        if norm > rtol * before[c]:
            chosen.append(v * (1.0 / norm))
    return _qcat(chosen) if chosen else Y[:, :0]


def _krylov_top(H: QArray, k: int, start: QArray | None = None):
    """The ``k`` largest eigenpairs of the quaternion Hermitian ``H`` (f x f) by a block Krylov
    method with thick restarts, in quaternion arithmetic on ``H`` itself.

    Right multiplication by quaternion scalars leaves a quaternion subspace invariant, so a
    Krylov space ``span{X, HX, H²X, ...}`` of quaternion vectors holds each quaternion eigenvector
    once (the complex adjoint would hold each eigenvalue twice).  Each cycle builds ``depth``
    orthonormal blocks of ``p = k + max(4, k/2)`` columns, diagonalizes ``T = Q* H Q``
    (Rayleigh–Ritz, with :func:`qeigh` on the small T) and restarts from the top ``p`` Ritz
    vectors, until every one of the top ``k`` residuals ``|H v - v θ|`` is at most
    :data:`KRYLOV_TOL` θ_1.  A product ``H X`` costs 16 f² p real multiply–adds against the
    16/3 (2f)³ of tridiagonalizing the adjoint.  Returns None when it has not converged within
    a few cycles (at most :data:`KRYLOV_MAX_CYCLES`); the caller then runs LAPACK.  ``start``
    (f x s): columns near the wanted eigenvectors, the first ``min(s, k)`` of the start block
    (the rest random, so that a start missing an eigenvector still finds it), so that fewer
    cycles converge.
    """
    f = H.shape[0]
    p = min(f, k + max(4, k // 2))
    depth = max(2, min(3, f // (4 * p)))
    rng = np.random.default_rng(0)

    def random_block(columns):
        return QArray(rng.standard_normal((f, columns)) + 1j * rng.standard_normal((f, columns)),
                      rng.standard_normal((f, columns)) + 1j * rng.standard_normal((f, columns)))

    scale = float(np.abs(np.real(np.diagonal(H.z1))).max(initial=0.0))  # >= |entries| of a PSD H, <= its norm
    if scale == 0.0:
        return None
    X = random_block(p)
    if start is not None:  # at most k columns: the random rest still finds what the start misses
        s = min(start.shape[1], k)
        X[:, :s] = start[:, :s]
    X = _orthonormal_block(X, None)
    if X.shape[1] < p:  # a start with dependent columns: random ones fill the block
        X = _qcat([X, _orthonormal_block(random_block(p - X.shape[1]), X)])
    # spectra that decay as shapes' do converge in a few cycles (benchmarks/README.md counts them);
    # one that does not is left to LAPACK after KRYLOV_MAX_CYCLES
    for _ in range(KRYLOV_MAX_CYCLES):
        basis, products = [X], []
        for level in range(depth):
            HX = H @ basis[-1]
            products.append(HX)
            if level == depth - 1:
                break
            nxt = _orthonormal_block(HX, _qcat(basis))
            if nxt.shape[1] == 0:  # the space is invariant: its Ritz pairs are exact
                break
            basis.append(nxt)
        Q, HQ = _qcat(basis), _qcat(products)
        T = Q.H @ HQ
        T = (T + T.H) * 0.5
        theta, S = qeigh(T, check=False)
        if len(theta) < k:
            return None
        V, HV = Q @ S[:, :p], HQ @ S[:, :p]
        residual = np.sqrt((HV[:, :k] - V[:, :k] * theta[:k]).norm2().sum(axis=0))
        if residual.max() <= KRYLOV_TOL * max(abs(theta[0]), scale):
            return theta[:k], V[:, :k]
        X = V
    return None


def qeigh(H: QArray, k: int | None = None, *, check: bool = True, start: QArray | None = None):
    """Eigendecomposition ``H = U diag(w) U*`` of a quaternion Hermitian matrix (4.3).

    Parameters
    ----------
    H : QArray, shape (f, f)
        Quaternion Hermitian matrix (e.g. the Gram matrix ``Y* Y`` of (4.7)).
    k : int, optional
        Return only the ``k`` largest eigenpairs (LAPACK computes only those).
    check : bool
        Verify that ``H`` is Hermitian.
    start : QArray, shape (f, s), optional
        Vectors near the top eigenvectors (e.g. of a matrix that ``H`` is a perturbation of):
        where the Krylov solver runs, it starts from them.  The result does not depend on them
        beyond the solver's tolerance (:data:`KRYLOV_TOL`).

    Returns
    -------
    w : ndarray, shape (k,)
        Real eigenvalues, descending.
    U : QArray, shape (f, k)
        Orthonormal quaternion eigenvectors (``U* U = I``), right eigenvectors ``H u = u w``,
        also when eigenvalues repeat.
    """
    if H.ndim != 2 or H.shape[0] != H.shape[1]:
        raise ValueError(f"qeigh needs a square matrix, got shape {H.shape}")
    if check and not is_hermitian(H):
        raise ValueError("qeigh needs a quaternion Hermitian matrix (H* == H)")
    f = H.shape[0]
    k = f if k is None else int(k)
    if not 0 < k <= f:
        raise ValueError(f"k must be in 1..{f}, got {k}")
    if k < f and f >= KRYLOV_MIN_SIZE and 8 * k <= f:
        top = _krylov_top(H, k, start)
        if top is not None:
            return top[0], _orthonormalized(top[1])
    A = complex_adjoint(H)
    N = 2 * f
    want = N if 2 * k + 4 >= N or N <= FULL_SOLVE_SIZE else 2 * k + 4
    while True:
        if want >= N:
            w, X = scipy.linalg.eigh(A, overwrite_a=False, check_finite=False,
                                     driver="evd" if N <= FULL_SOLVE_SIZE else None)
        else:
            w, X = scipy.linalg.eigh(A, subset_by_index=[N - want, N - 1], check_finite=False)
        w, X = w[::-1], X[:, ::-1]
        tol = _cluster_tolerance(w, N)
        bounds = _cluster_bounds(w, tol)
        if want >= N:  # the whole spectrum: only the clusters that reach into the top 2k are wanted
            cut = int(bounds[np.searchsorted(bounds, 2 * k)])
            w, X = w[:cut], X[:, :cut]
            break
        # the last computed cluster may continue below the computed range: it must not reach into the top 2k
        if bounds[-2] >= 2 * k:
            break
        want = min(N, 2 * want)
    values, cols = _quaternion_eigenvectors(w, X, A, tol)
    U = from_complex_adjoint_column(cols[:, :k])
    return values[:k], _orthonormalized(U)


def _orthonormalized(U: QArray, tol: float = 1e-14) -> QArray:
    """U, or its quaternion Cholesky QR when rounding left U* U visibly off the identity.

    LAPACK's vectors for two nearly equal eigenvalues (gap δ) can lose quaternion orthogonality
    by about eps ||H|| / δ; Cholesky QR mixes just those vectors by that much, which changes
    their residuals by about eps ||H||: the basis becomes orthonormal and stays accurate.
    """
    G = U.H @ U
    if off_identity(G) <= tol:
        return U
    from .qfactor import qcholesky, qsolve_triangular

    R = qcholesky(G, check_hermitian=False)
    return qsolve_triangular(R, U.H, trans="C").H


def qeigvalsh(H: QArray, *, check: bool = True) -> np.ndarray:
    """All real eigenvalues of a quaternion Hermitian matrix, descending (each once)."""
    if check and not is_hermitian(H):
        raise ValueError("qeigvalsh needs a quaternion Hermitian matrix (H* == H)")
    w = scipy.linalg.eigvalsh(complex_adjoint(H), check_finite=False)[::-1]
    return 0.5 * (w[0::2] + w[1::2])
