"""Projection onto a shape space and reconstruction from it: the one implementation that the
estimators (``transform`` / ``inverse_transform``) and :class:`qcore.shape_space.ShapeSpace`
(``encode`` / ``decode``) share, so that the two agree by construction.

* pca (4.19): ``W = Uᵀ M Y`` over the centred frames, ``Y = U W`` (4.18).
* qpca (4.17): ``W = U* M Y`` with the frames as pure quaternions, ``Y = U W`` with the real
  parts dropped (4.3).
* the sparse methods (5.24-5.28): ``W = (U* U)^+ U* (Y - rest)``, ``Y = rest + U W``, in the
  big-matrix layout of :mod:`qcore.sparse_algebra` (real or quaternion).

The pca/qpca functions take one block of vertices, so that the estimators can sum them over
blocks (a bounded working set) while a shape space passes all vertices at once.
"""

from __future__ import annotations

import numpy as np

from .quaternion import QArray

__all__ = ["real_weights", "quaternion_weights", "pure_quaternions", "real_frames", "quaternion_frames",
           "sparse_weights", "sparse_frames", "shift_frames"]


def real_weights(Y: np.ndarray, components: np.ndarray, masses=None) -> np.ndarray:
    """``Uᵀ M Y`` (4.19) of centred frames ``Y`` (frames, b, 3) on components (K, b, 3): (frames, K)."""
    if masses is not None:
        Y = Y * masses[:, None]
    return Y.reshape(len(Y), -1) @ components.reshape(len(components), -1).T


def pure_quaternions(Y: np.ndarray) -> QArray:
    """Coordinate-major frames (3 | 4, frames, b) as the (b, frames) quaternion matrix of (4.1)."""
    if Y.shape[0] == 3:
        return QArray(1j * Y[0].T, Y[1].T + 1j * Y[2].T)
    return QArray(Y[0].T + 1j * Y[1].T, Y[2].T + 1j * Y[3].T)


def quaternion_weights(Y: np.ndarray, basis: QArray, masses=None) -> QArray:
    """``U* M Y`` (4.17) of coordinate-major centred frames ``Y`` (3 | 4, frames, b) on the
    quaternion basis ``U`` (b, K): the (K, frames) quaternion weights."""
    if masses is not None:
        Y = Y * masses
    return basis.H @ pure_quaternions(Y)


def real_frames(weights: np.ndarray, components: np.ndarray) -> np.ndarray:
    """``U W`` (4.18): (frames, n, 3) from weights (frames, K) and components (K, n, 3)."""
    K, n = components.shape[:2]
    return (weights @ components.reshape(K, -1)).reshape(len(weights), n, 3)


def quaternion_frames(weights: np.ndarray, basis: QArray) -> np.ndarray:
    """The vector part of ``U W`` (4.18, 4.3): (frames, n, 3) from weights (frames, K, 4), in C order.

    Computed frame-major as ``conj(U W)^T = conj(W)^T conj(U)^T`` (conjugation reverses a
    product), whose vector part is minus that of ``U W``: the (frames, n) parts then stack
    into C order, which every later pass over the frames reads fastest."""
    Y = QArray.from_array(weights).conj() @ basis.conj().T  # (frames, n)
    out = np.stack([Y.x, Y.y, Y.z], axis=-1)
    return np.negative(out, out=out)


def shift_frames(frames: np.ndarray, t: np.ndarray) -> np.ndarray:
    """``frames += t[:, None, :]`` in place: a vector ``t_i`` (frames, 3) added to every vertex of
    frame i (frames, n, 3).  One coordinate at a time: numpy runs the broadcast over the last
    axis with an inner loop of length 3, several times slower than three strided passes."""
    t = np.asarray(t, dtype=frames.dtype)
    for axis in range(frames.shape[-1]):
        frames[..., axis] += t[:, axis, None]
    return frames


def sparse_weights(algebra, U, Y, projector=None):
    """Least-squares weights (K, frames) of (5.26): ``(U* U)^+ U* Y`` for ``Y`` = frames minus the
    rest shape in the big-matrix layout; ``projector``: ``(U* U)^+`` when already made."""
    if projector is None:
        projector = algebra.pinvh(algebra.gram(U))
    return projector @ algebra.gram(U, Y)


def sparse_frames(algebra, U, W, rest: np.ndarray) -> np.ndarray:
    """``rest + U W`` (5.27, 5.28), real parts dropped for quaternions: (frames, n, 3)."""
    return algebra.frames(algebra.rmul(U, W)) + rest[None]
