"""The arithmetic of the sparse methods' ADMM (Algorithms 4-6), behind one narrow interface.

:mod:`qcore.splocs` writes Algorithms 3-6 once, against :class:`SparseBackend`; this module holds
the interface, its **reference** implementation -- plain numpy and SciPy, the specification the
compiled one is tested against -- and the choice between the two:

* ``compiled`` (:class:`qcore.kernels.backend.CompiledBackend`): fused numba passes, a
  single-precision U-step and Laplacian substitution, products split over two threads;
* ``reference`` (:class:`ReferenceBackend`): each equation as numpy writes it, in double
  precision, the sparse systems factorized by SuperLU (``scipy.sparse.linalg.splu``).

``QSHAPE_KERNELS`` chooses: ``compiled``, ``reference``, or unset / ``auto`` -- the compiled
backend if its kernels compile (tried once per process, at the first use or the warm-up), else
the reference one, with a :class:`KernelFallbackWarning`.  The two agree on the final objective
to about 1e-5 relative (the compiled backend's single-precision steps; ``benchmarks/README.md``).

The matrices are those of :mod:`qcore.sparse_algebra`: a big real matrix (3n, K) with the xyz of
each vertex in consecutive rows (SPLOCS), or (n, 4K) with a quaternion's four parts in four
column blocks (QSPLOCS); ``groups`` (n, g, K) views of them, g = 3 or 4, are what the shrink
thresholds; ``columns`` (n, 3K | 4K) views are what the Laplacian (real, n x n) acts on.
"""

from __future__ import annotations

import os
import threading
import warnings
from typing import NamedTuple, Protocol

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as sla

__all__ = ["ENV_VAR", "SparseBackend", "LaplacianStep", "ShrinkSums", "ReferenceBackend", "NotPositiveDefiniteError",
           "KernelFallbackWarning", "active_backend", "cross_product"]

#: ``compiled``, ``reference`` or ``auto`` (the default): which backend the sparse fits use
ENV_VAR = "QSHAPE_KERNELS"
CHOICES = ("auto", "compiled", "reference")


class NotPositiveDefiniteError(ValueError):
    """A sparse system that must be symmetric positive definite is not (or is numerically singular)."""


class KernelFallbackWarning(RuntimeWarning):
    """The compiled kernels could not be compiled or loaded: the sparse fits use the reference backend."""


class ShrinkSums(NamedTuple):
    """What a shrink measures at its result X, for the recorded objective."""

    quadratic: float | None  #: <X* X, W W*>, or None when left to the Gram matrix
    cross: float  #: <X, Y W*>
    weighted_norms: float  #: Σ_ij threshold_ij ||x_ij||, the sparsity term over ρ
    nonzero_fraction: float  #: the share of X's groups that are not zero


class LaplacianStep(Protocol):
    """The Laplacian step (5.18) of one fit: ``λ1 L + ρ I`` factorized once, its dual V_D kept inside."""

    def reset(self, k: int) -> None:
        """Start an ADMM run on (n, k) columns: V_D = 0."""

    def step(self, U: np.ndarray, out: np.ndarray) -> None:
        """D = ρ (λ1 L + ρ I)^-1 (U + V_D), V_D <- U + V_D - D, and ``out = D - V_D`` (what the next
        U-step (5.16) needs of D); U and out are real (n, k) columns."""

    def energy(self, C: np.ndarray) -> float:
        """The Laplacian term (λ1 / 2) tr(Cᵀ L C) of (5.12)/(5.20) for real columns C (n, k)."""


class SparseBackend(Protocol):
    """What Algorithms 3-6 need beyond numpy: the products, the sparse solves, the ADMM passes."""

    name: str
    #: the precision of the U-step (5.10)/(5.16)/(5.22): its argument, S and its result U
    u_step_dtype: type

    def cross_product(self, X: np.ndarray, Z: np.ndarray | None = None) -> np.ndarray:
        """``Xᵀ Z`` (``Xᵀ X`` when Z is None) for a big X: the Gram matrices of the weight update."""

    def row_product(self, T: np.ndarray, S: np.ndarray, out: np.ndarray) -> np.ndarray:
        """``out = T S`` for a big T and a small S, in ``out``'s precision: the U-step, Y W*."""

    def factorize(self, A):
        """A factorization of a sparse SPD matrix with ``solve(B)`` (the heat method's systems, 5.5)."""

    def laplacian(self, L, weight: float, rho: float, pattern_of=None) -> LaplacianStep:
        """The Laplacian step (5.18) for ``weight`` λ1 and ``rho`` ρ; ``pattern_of`` a :meth:`factorize`
        result on L's pattern that the factorization may reuse."""

    def combine(self, G, X, V, P=None, *, out, laplacian: LaplacianStep | None = None) -> float | None:
        """The U-step's argument ``out = G + X - V`` (5.10), or ``G + P + X - V`` (5.16)/(5.22) with
        P = D - V_D; with ``laplacian``, returns the Laplacian energy of X too."""

    def shrink(self, U, V, threshold, out, M, YW, with_quadratic: bool) -> ShrinkSums:
        """The proximal step (5.11)/(5.19)/(5.23) on groups (n, g, K): ``out = prox(U + V)`` with
        ``threshold`` (n, K) = λΛ/ρ, the dual update ``V <- U + V - out``, and the sums of the
        objective at ``out`` (M = W W* as (1 | 4, K, K) parts, YW = Y W* as groups)."""

    def quadratic_next(self, sums: ShrinkSums, group: int) -> bool:
        """Whether the next shrink should give the quadratic sum itself (else the Gram matrix does)."""


# ---------------------------------------------------------------------------------- reference


class _SuperLU:
    """``A^-1 B`` through SciPy's SuperLU factorization of a sparse SPD matrix A."""

    def __init__(self, A):
        A = sp.csc_matrix(A, dtype=float)
        if not np.all(np.isfinite(A.data)):
            raise ValueError("the sparse system has NaN or infinite entries")
        try:
            self._lu = sla.splu(A)
        except RuntimeError as exc:  # "Factor is exactly singular"
            raise NotPositiveDefiniteError(f"the matrix is singular ({exc})") from None
        self.shape = A.shape

    def solve(self, B, scale: float = 1.0) -> np.ndarray:
        B = np.asarray(B, dtype=float)
        return scale * self._lu.solve(B) if B.size else np.zeros(B.shape)


class _ReferenceLaplacian:
    """(5.18) by SuperLU: D = ρ (λ1 L + ρ I)^-1 (U + V_D)."""

    def __init__(self, L, weight: float, rho: float):
        n = L.shape[0]
        self.rho = float(rho)
        self._weighted = weight * sp.csr_matrix(L, dtype=float)  # λ1 L
        self._system = _SuperLU(self._weighted + self.rho * sp.identity(n, format="csr"))
        self._dual = None

    def reset(self, k: int) -> None:
        self._dual = np.zeros((self._system.shape[0], k))

    def step(self, U, out) -> None:
        R = U + self._dual
        D = self._system.solve(R, scale=self.rho)  # (5.18)
        self._dual = R - D  # V_D <- V_D + U - D
        out[...] = D - self._dual

    def energy(self, C) -> float:
        C = np.asarray(C, dtype=float).reshape(self._system.shape[0], -1)
        return 0.5 * float(np.vdot(C, self._weighted @ C))


class ReferenceBackend:
    """The specification: each step of Algorithms 4-6 as numpy and SciPy write it, in double precision."""

    name = "reference"
    u_step_dtype = np.float64

    def cross_product(self, X, Z=None):
        return X.T @ X if Z is None else X.T @ Z

    def row_product(self, T, S, out):
        out[...] = np.asarray(T, dtype=out.dtype) @ np.asarray(S, dtype=out.dtype)
        return out

    def factorize(self, A):
        return _SuperLU(A)

    def laplacian(self, L, weight, rho, pattern_of=None):
        return _ReferenceLaplacian(L, weight, rho)

    def combine(self, G, X, V, P=None, *, out, laplacian=None):
        out[...] = G + X - V if P is None else G + P + X - V  # (5.10) / (5.16), (5.22)
        return None if laplacian is None else laplacian.energy(X)

    def shrink(self, U, V, threshold, out, M, YW, with_quadratic=False):
        X = U + V
        norm = np.sqrt((X * X).sum(axis=1))  # (n, K): |x_ij| of each group
        factor = np.maximum(1.0 - threshold / np.maximum(norm, 1e-300), 0.0)  # (5.11): (1 - t/|x|)_+
        out[...] = X * factor[:, None, :]
        V[...] = X - out  # the dual update V <- V + U - out
        nonzero = np.count_nonzero((factor > 0) & (norm > 0))
        return ShrinkSums(None, float(np.vdot(YW, out)), float(np.sum(threshold * factor * norm)),
                          nonzero / max(threshold.size, 1))

    def quadratic_next(self, sums, group):
        return False


REFERENCE = ReferenceBackend()

# ---------------------------------------------------------------------------------- the choice

_lock = threading.Lock()
_compiled = None  # the compiled backend once it has compiled
_broken: str | None = None  # why it cannot, once that is known


def _choice() -> str:
    raw = os.environ.get(ENV_VAR, "").strip().lower() or "auto"
    if raw not in CHOICES:
        raise ValueError(f"{ENV_VAR} must be one of {', '.join(CHOICES)}, got {os.environ.get(ENV_VAR)!r}")
    return raw


def compiled_backend():
    """The compiled backend, its kernels compiled (or loaded from numba's cache) on the first call;
    raises what the import or the compilation raised."""
    global _compiled
    with _lock:
        if _compiled is None:
            from .kernels.backend import CompiledBackend

            backend = CompiledBackend()
            backend.check()
            _compiled = backend
        return _compiled


def mark_broken(reason: str) -> None:
    """Record that the compiled kernels failed (the warm-up's fits call this): from now on ``auto``
    means the reference backend, with a warning."""
    global _broken, _compiled
    if _broken is None:
        warnings.warn(f"qshape: the compiled kernels are unavailable ({reason}); the sparse fits use the "
                      f"reference backend (slower, same results to about 1e-5)", KernelFallbackWarning, stacklevel=3)
    _broken, _compiled = reason, None


def active_backend() -> SparseBackend:
    """The backend a sparse fit uses now: ``QSHAPE_KERNELS``, or the compiled one if it compiles."""
    choice = _choice()
    if choice == "reference":
        return REFERENCE
    if choice == "compiled":
        return compiled_backend()
    if _broken is not None:
        return REFERENCE
    try:
        return compiled_backend()
    except Exception as exc:  # numba's errors, or an import of numba/llvmlite that fails
        mark_broken(f"{type(exc).__name__}: {exc}")
        return REFERENCE


def cross_product(X, Z=None) -> np.ndarray:
    """``Xᵀ Z`` by the active backend (:mod:`qcore.sparse_algebra`'s Gram matrices)."""
    return active_backend().cross_product(X, Z)
