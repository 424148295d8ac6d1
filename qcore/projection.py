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
           "nested_frames", "sparse_weights", "sparse_frames", "shift_frames", "FRAME_BLOCK"]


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


#: reconstructions sum the components' products in blocks of this many components, in order,
#: so that the frames of a model's first K components are a partial sum of its own and nested
#: models (the rate-distortion table's K = 1..K_max) share them bit for bit (:func:`nested_frames`)
FRAME_BLOCK = 16


def _real_parts(weights: np.ndarray, components: np.ndarray):
    """(product of a block of components, finish): ``W_b U_b`` as (frames, 3n), and the sum as frames."""
    K, n = components.shape[:2]
    flat = components.reshape(K, -1)
    return (lambda s: weights[:, s] @ flat[s]), (lambda total: total.reshape(len(weights), n, 3))


def _quaternion_parts(weights: np.ndarray, basis: QArray):
    """The same for quaternion frames, computed frame-major as ``conj(U W)^T = conj(W)^T conj(U)^T``
    (conjugation reverses a product), whose vector part is minus that of ``U W``: the (frames, n)
    parts then stack into C order, which every later pass over the frames reads fastest."""
    W, Ut = QArray.from_array(weights).conj(), basis.conj().T  # (frames, K), (K, n)

    def finish(Y):
        out = np.stack([Y.x, Y.y, Y.z], axis=-1)
        return np.negative(out, out=out)

    return (lambda s: W[:, s] @ Ut[s]), finish


def _frames(parts, K: int) -> np.ndarray:
    product, finish = parts
    total = None
    for lo in range(0, K, FRAME_BLOCK):
        part = product(slice(lo, min(lo + FRAME_BLOCK, K)))
        total = part if total is None else total + part
    return finish(total)


def real_frames(weights: np.ndarray, components: np.ndarray) -> np.ndarray:
    """``U W`` (4.18): (frames, n, 3) from weights (frames, K) and components (K, n, 3)."""
    return _frames(_real_parts(weights, components), len(components))


def quaternion_frames(weights: np.ndarray, basis: QArray) -> np.ndarray:
    """The vector part of ``U W`` (4.18, 4.3): (frames, n, 3) from weights (frames, K, 4), in C order."""
    return _frames(_quaternion_parts(weights, basis), basis.shape[1])


def nested_frames(weights: np.ndarray, components, quaternion: bool):
    """``(K, frames of the first K components)`` for K = 1..K_max, each bit for bit what
    :func:`real_frames` / :func:`quaternion_frames` give for the first K (``components`` the
    (K, n, 3) array or the (n, K) quaternion basis): each K adds the product of its own partial
    block to the sum of the blocks before it, O(frames x n x block) a K instead of O(frames x n x K)."""
    product, finish = (_quaternion_parts if quaternion else _real_parts)(weights, components)
    K_max = components.shape[1] if quaternion else len(components)
    before = None  # the sum of the whole blocks before K's (kept apart: what is yielded may be changed in place)
    for K in range(1, K_max + 1):
        lo = (K - 1) // FRAME_BLOCK * FRAME_BLOCK
        if K - 1 == lo and lo > 0:  # K opens a block: add the last whole one, as the sum at K - 1 did
            last = product(slice(lo - FRAME_BLOCK, lo))
            before = last if before is None else before + last
        part = product(slice(lo, K))
        yield K, finish(part if before is None else before + part)


def shift_frames(frames: np.ndarray, t: np.ndarray) -> np.ndarray:
    """``frames += t[:, None, :]`` in place: a vector ``t_i`` (frames, 3) added to every vertex of
    frame i (frames, n, 3), one coordinate at a time: three strided passes over long rows
    rather than numpy's broadcast, whose inner loop runs over the last axis of length 3."""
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
