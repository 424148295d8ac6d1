"""Quaternion Hermitian eigendecomposition (thesis equations 4.3 and 4.7).

A quaternion Hermitian matrix ``H = U Λ U*`` has real eigenvalues.  Its complex adjoint
``chi(H)`` (see :func:`qcore.quaternion.complex_adjoint`) is complex Hermitian with the same
eigenvalues, each twice: the eigenspace of a quaternion eigenvector ``u`` is spanned by the
adjoint's two columns ``x = [z1; -conj z2]`` and ``J x = [z2; conj z1]``.  :func:`qeigh` runs
LAPACK on ``chi(H)`` and turns each pair back into one quaternion eigenvector; when quaternion
eigenvalues repeat, the complex eigenvectors of a cluster are arbitrary mixtures, and a
pivoted quaternion Gram–Schmidt inside the cluster picks an orthonormal quaternion basis of it.
"""

from __future__ import annotations

import numpy as np
import scipy.linalg

from .quaternion import QArray, complex_adjoint, from_complex_adjoint_column

__all__ = ["qeigh", "qeigvalsh", "is_hermitian"]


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


def _quaternion_eigenvectors(w: np.ndarray, X: np.ndarray, H_adj: np.ndarray):
    """Turn descending adjoint eigenpairs ``(w, X)`` into quaternion eigenpairs.

    Eigenvalues equal to LAPACK's accuracy (within 64 N eps max|w|) form a cluster.  An isolated
    pair gives one quaternion eigenvector (either column).  In a larger cluster the complex
    vectors are arbitrary mixtures: a pivoted quaternion Gram-Schmidt picks an orthonormal
    quaternion basis of its space, with Rayleigh quotients as eigenvalues.  (Eigenvalues only
    nearly equal are separated by LAPACK, and the few pairs it leaves slightly non-orthogonal are
    mended by :func:`_orthonormalized`.)  Returns ``(values, columns)``.
    """
    bounds = _cluster_bounds(w, _cluster_tolerance(w, X.shape[0]))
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


def qeigh(H: QArray, k: int | None = None, *, check: bool = True):
    """Eigendecomposition ``H = U diag(w) U*`` of a quaternion Hermitian matrix (4.3).

    Parameters
    ----------
    H : QArray, shape (f, f)
        Quaternion Hermitian matrix (e.g. the Gram matrix ``Y* Y`` of (4.7)).
    k : int, optional
        Return only the ``k`` largest eigenpairs (LAPACK computes only those).
    check : bool
        Verify that ``H`` is Hermitian.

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
    A = complex_adjoint(H)
    N = 2 * f
    want = N if 2 * k + 4 >= N else 2 * k + 4
    while True:
        if want >= N:
            w, X = scipy.linalg.eigh(A, overwrite_a=False, check_finite=False)
        else:
            w, X = scipy.linalg.eigh(A, subset_by_index=[N - want, N - 1], check_finite=False)
        w, X = w[::-1], X[:, ::-1]
        if want >= N:
            break
        bounds = _cluster_bounds(w, _cluster_tolerance(w, N))
        # the last computed cluster may continue below the computed range: it must not reach into the top 2k
        if bounds[-2] >= 2 * k:
            break
        want = min(N, 2 * want)
    values, cols = _quaternion_eigenvectors(w, X, A)
    U = from_complex_adjoint_column(cols[:, :k])
    return values[:k], _orthonormalized(U)


def _orthonormalized(U: QArray, tol: float = 1e-14) -> QArray:
    """U, or its quaternion Cholesky QR when rounding left U* U visibly off the identity.

    LAPACK's vectors for two nearly equal eigenvalues (gap δ) can lose quaternion orthogonality
    by about eps ||H|| / δ; Cholesky QR mixes just those vectors by that much, which changes
    their residuals by about eps ||H||: the basis becomes orthonormal and stays accurate.
    """
    G = U.H @ U
    if max(float(np.abs(G.z1 - np.eye(G.shape[0])).max()), float(np.abs(G.z2).max())) <= tol:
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
