"""Quaternion arrays on numpy (thesis section 3.3).

A quaternion ``q = a + b i + c j + d k`` is stored as its Cayley–Dickson pair of complex
numbers ``q = z1 + z2 j`` with ``z1 = a + b i`` and ``z2 = c + d i``.  Because ``j w = conj(w) j``
for a complex ``w``, the Hamilton product of two pairs is

    (z1 + z2 j)(w1 + w2 j) = (z1 w1 - z2 conj(w2)) + (z1 w2 + z2 conj(w1)) j,

so a quaternion matrix product is four complex matrix products (GEMMs) and runs at BLAS speed.

The module offers the :class:`QArray` container and the operations of section 3.3: conjugate,
conjugate transpose, modulus, inverse, pure quaternions from xyz and back, the rotation
``q p conj(q)`` of (3.2), the 4x4 real representation of section 3.3.2 and the complex adjoint.
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "QArray",
    "as_qarray",
    "pure",
    "vector_part",
    "rotate",
    "real_representation",
    "complex_adjoint",
    "from_complex_adjoint_column",
    "random_unit_quaternions",
    "identity",
    "zeros",
]


class QArray:
    """An n-dimensional array of quaternions held as the complex pair ``z1 + z2 j``.

    Parameters
    ----------
    z1, z2 : array_like of complex, same shape
        ``z1 = w + x i`` and ``z2 = y + z i`` for the quaternion ``w + x i + y j + z k``.

    Arithmetic follows the quaternion algebra: ``*`` is the elementwise Hamilton product, ``@`` the
    matrix product (four complex GEMMs), ``.H`` the conjugate transpose of section 3.3.2.
    Real numpy arrays and scalars mix in as real quaternions.
    """

    __slots__ = ("z1", "z2")
    __array_priority__ = 100  # make ndarray <op> QArray defer to QArray

    def __init__(self, z1, z2=None):
        z1 = np.asarray(z1)
        if z2 is None:
            z2 = np.zeros(z1.shape, dtype=np.result_type(z1.dtype, np.complex64))
        z2 = np.asarray(z2)
        if z1.shape != z2.shape:
            raise ValueError(f"z1 and z2 must have the same shape, got {z1.shape} and {z2.shape}")
        dtype = np.result_type(z1.dtype, z2.dtype, np.complex64)
        self.z1 = z1.astype(dtype, copy=False)
        self.z2 = z2.astype(dtype, copy=False)

    # ---- construction -------------------------------------------------------------------
    @classmethod
    def from_components(cls, w, x, y, z) -> "QArray":
        """Build from the four real parts ``w + x i + y j + z k``."""
        w, x, y, z = np.broadcast_arrays(*(np.asarray(c, dtype=float) for c in (w, x, y, z)))
        return cls(w + 1j * x, y + 1j * z)

    @classmethod
    def from_array(cls, a) -> "QArray":
        """Build from a real array whose last axis holds (w, x, y, z)."""
        a = np.asarray(a)
        if a.shape[-1] != 4:
            raise ValueError(f"last axis must have length 4 (w, x, y, z), got shape {a.shape}")
        return cls.from_components(a[..., 0], a[..., 1], a[..., 2], a[..., 3])

    # ---- views of the parts --------------------------------------------------------------
    @property
    def w(self) -> np.ndarray:
        """Real (scalar) part."""
        return self.z1.real

    @property
    def x(self) -> np.ndarray:
        return self.z1.imag

    @property
    def y(self) -> np.ndarray:
        return self.z2.real

    @property
    def z(self) -> np.ndarray:
        return self.z2.imag

    def to_array(self) -> np.ndarray:
        """Real array with a trailing axis (w, x, y, z)."""
        return np.stack([self.w, self.x, self.y, self.z], axis=-1)

    @property
    def shape(self) -> tuple:
        return self.z1.shape

    @property
    def ndim(self) -> int:
        return self.z1.ndim

    @property
    def size(self) -> int:
        return self.z1.size

    @property
    def dtype(self):
        return self.z1.dtype

    def __len__(self) -> int:
        return len(self.z1)

    def __repr__(self) -> str:
        return f"QArray(shape={self.shape}, dtype={self.dtype})"

    def copy(self) -> "QArray":
        return QArray(self.z1.copy(), self.z2.copy())

    def __getitem__(self, index) -> "QArray":
        return QArray(self.z1[index], self.z2[index])

    def __setitem__(self, index, value) -> None:
        value = as_qarray(value)
        self.z1[index] = value.z1
        self.z2[index] = value.z2

    def reshape(self, *shape) -> "QArray":
        return QArray(self.z1.reshape(*shape), self.z2.reshape(*shape))

    # ---- algebra -------------------------------------------------------------------------
    def conj(self) -> "QArray":
        """Quaternion conjugate ``a - b i - c j - d k`` = ``conj(z1) - z2 j``, elementwise."""
        return QArray(self.z1.conj(), -self.z2)

    @property
    def T(self) -> "QArray":
        """Transpose of the last two axes (no conjugation)."""
        return QArray(np.swapaxes(self.z1, -1, -2), np.swapaxes(self.z2, -1, -2))

    @property
    def H(self) -> "QArray":
        """Conjugate transpose ``X* = conj(X)^T`` of the last two axes (section 3.3.2)."""
        return QArray(np.swapaxes(self.z1, -1, -2).conj(), -np.swapaxes(self.z2, -1, -2))

    def norm2(self) -> np.ndarray:
        """Squared modulus ``|q|^2 = a^2 + b^2 + c^2 + d^2``, elementwise (real)."""
        return self.z1.real**2 + self.z1.imag**2 + self.z2.real**2 + self.z2.imag**2

    def __abs__(self) -> np.ndarray:
        """Modulus ``|q| = sqrt(q conj(q))``, elementwise (real)."""
        return np.sqrt(self.norm2())

    modulus = __abs__

    def inverse(self) -> "QArray":
        """Elementwise inverse ``q^-1 = conj(q) / |q|^2``."""
        n2 = self.norm2()
        c = self.conj()
        return QArray(c.z1 / n2, c.z2 / n2)

    def __neg__(self) -> "QArray":
        return QArray(-self.z1, -self.z2)

    def __add__(self, other) -> "QArray":
        o = as_qarray(other)
        return QArray(self.z1 + o.z1, self.z2 + o.z2)

    __radd__ = __add__

    def __sub__(self, other) -> "QArray":
        o = as_qarray(other)
        return QArray(self.z1 - o.z1, self.z2 - o.z2)

    def __rsub__(self, other) -> "QArray":
        return as_qarray(other) - self

    def __mul__(self, other) -> "QArray":
        """Elementwise Hamilton product ``self * other`` (order matters)."""
        if _is_real(other):
            r = np.asarray(other)
            return QArray(self.z1 * r, self.z2 * r)
        o = as_qarray(other)
        return QArray(self.z1 * o.z1 - self.z2 * o.z2.conj(), self.z1 * o.z2 + self.z2 * o.z1.conj())

    def __rmul__(self, other) -> "QArray":
        if _is_real(other):
            return self * other
        return as_qarray(other) * self

    def __truediv__(self, other) -> "QArray":
        if _is_real(other):
            r = np.asarray(other)
            return QArray(self.z1 / r, self.z2 / r)
        return NotImplemented

    def __matmul__(self, other) -> "QArray":
        """Matrix product: four complex GEMMs (see the module docstring)."""
        if _is_real(other):
            r = np.asarray(other)
            return QArray(self.z1 @ r, self.z2 @ r)
        o = as_qarray(other)
        return QArray(self.z1 @ o.z1 - self.z2 @ o.z2.conj(), self.z1 @ o.z2 + self.z2 @ o.z1.conj())

    def __rmatmul__(self, other) -> "QArray":
        if _is_real(other):
            r = np.asarray(other)
            return QArray(r @ self.z1, r @ self.z2)
        return as_qarray(other) @ self

    def sum(self, axis=None, keepdims=False) -> "QArray":
        return QArray(self.z1.sum(axis=axis, keepdims=keepdims), self.z2.sum(axis=axis, keepdims=keepdims))

    def allclose(self, other, rtol=1e-10, atol=1e-12) -> bool:
        o = as_qarray(other)
        return bool(np.allclose(self.z1, o.z1, rtol=rtol, atol=atol) and np.allclose(self.z2, o.z2, rtol=rtol, atol=atol))


def _is_real(value) -> bool:
    if isinstance(value, QArray):
        return False
    return np.isrealobj(value)


def as_qarray(value) -> QArray:
    """Interpret ``value`` as quaternions: a QArray passes through, a real array is real quaternions."""
    if isinstance(value, QArray):
        return value
    a = np.asarray(value)
    if np.iscomplexobj(a):
        raise TypeError("complex arrays are ambiguous as quaternions; build a QArray(z1, z2) explicitly")
    return QArray(a.astype(float), np.zeros(a.shape, dtype=complex))


def identity(n: int) -> QArray:
    """The n x n quaternion identity matrix."""
    return QArray(np.eye(n, dtype=complex), np.zeros((n, n), dtype=complex))


def zeros(shape) -> QArray:
    return QArray(np.zeros(shape, dtype=complex), np.zeros(shape, dtype=complex))


def pure(xyz) -> QArray:
    """Pure quaternions ``x i + y j + z k`` from a real array whose last axis is (x, y, z) (section 4.1)."""
    xyz = np.asarray(xyz, dtype=float)
    if xyz.shape[-1] != 3:
        raise ValueError(f"last axis must have length 3 (x, y, z), got shape {xyz.shape}")
    return QArray(1j * xyz[..., 0], xyz[..., 1] + 1j * xyz[..., 2])


def vector_part(q: QArray) -> np.ndarray:
    """The (x, y, z) parts of ``q`` as a real array; the real part is dropped (section 4.3)."""
    return np.stack([q.x, q.y, q.z], axis=-1)


def rotate(q: QArray, p) -> QArray:
    """The rotation ``q p conj(q)`` of (3.2); ``p`` may be xyz points or quaternions.

    For a unit ``q = [cos t, sin t v]`` this rotates pure ``p`` by ``2t`` about ``v``.
    """
    p = pure(p) if not isinstance(p, QArray) else p
    return q * p * q.conj()


def real_representation(Q: QArray) -> np.ndarray:
    """The 4m x 4n real matrix of section 3.3.2: each entry a + bi + cj + dk becomes

        [[a, -b, -c, -d],
         [b,  a, -d,  c],
         [c,  d,  a, -b],
         [d, -c,  b,  a]]

    so that ``real_representation(X @ Y) == real_representation(X) @ real_representation(Y)`` and
    the real transpose represents the conjugate transpose ``X*``.
    """
    if Q.ndim != 2:
        raise ValueError(f"expected a matrix, got shape {Q.shape}")
    a, b, c, d = Q.w, Q.x, Q.y, Q.z
    blocks = np.array([[a, -b, -c, -d], [b, a, -d, c], [c, d, a, -b], [d, -c, b, a]])  # (4, 4, m, n)
    m, n = Q.shape
    return blocks.transpose(2, 0, 3, 1).reshape(4 * m, 4 * n)


def complex_adjoint(Q: QArray) -> np.ndarray:
    """The 2m x 2n complex adjoint ``chi(Q) = [[Z1, Z2], [-conj(Z2), conj(Z1)]]`` (section 3.4).

    ``chi`` is an injective algebra homomorphism: ``chi(X @ Y) = chi(X) @ chi(Y)`` and
    ``chi(X*) = chi(X)^H``; a Hermitian ``Q`` has a Hermitian adjoint whose eigenvalues are
    those of ``Q``, each twice.
    """
    if Q.ndim != 2:
        raise ValueError(f"expected a matrix, got shape {Q.shape}")
    return np.block([[Q.z1, Q.z2], [-Q.z2.conj(), Q.z1.conj()]])


def from_complex_adjoint_column(x: np.ndarray) -> QArray:
    """Quaternion vector(s) whose adjoint's first column is ``x = [z1; -conj(z2)]``.

    ``x`` has shape (2n,) or (2n, k); the result has shape (n,) or (n, k).  The second column
    of the adjoint, ``J x = [z2; conj(z1)]``, spans together with ``x`` the complex image of
    the quaternion line ``q H``.
    """
    n = x.shape[0] // 2
    return QArray(x[:n], -x[n:].conj())


def random_unit_quaternions(size, rng=None) -> QArray:
    """Unit quaternions uniformly distributed on the 3-sphere (normalized Gaussians)."""
    rng = np.random.default_rng(rng)
    shape = (size,) if np.isscalar(size) else tuple(size)
    g = rng.standard_normal(shape + (4,))
    g /= np.linalg.norm(g, axis=-1, keepdims=True)
    return QArray.from_array(g)
