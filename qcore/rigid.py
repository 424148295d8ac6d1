"""Rigid motions and the right-multiplication invariance of QPCA (thesis section 4.4).

QPCA's subspace is unchanged when every frame is right-multiplied by its own unit quaternion
(4.25); a true rotation ``q y conj(q)`` (3.2) is not of that form, but ``y q_opt`` with the
optimal right unit quaternion of (4.27) approximates it (Figures 4.2 and 4.3).
"""

from __future__ import annotations

import numpy as np

from .quaternion import QArray, pure, random_unit_quaternions, rotate, vector_part

__all__ = [
    "random_rigid_motions",
    "apply_rigid_motions",
    "right_multiply",
    "optimal_right_quaternion",
    "rotation_matrices",
]


def random_rigid_motions(frames: int, translation_scale: float = 1.0, rng=None):
    """Uniformly random rotations (unit quaternions, shape (frames,)) and Gaussian translations (frames, 3)."""
    rng = np.random.default_rng(rng)
    q = random_unit_quaternions(frames, rng)
    t = translation_scale * rng.standard_normal((frames, 3))
    return q, t


def rotation_matrices(q: QArray) -> np.ndarray:
    """The 3x3 rotation matrices of unit quaternions ``q`` (shape (k,)), acting as ``q p conj(q)``."""
    w, x, y, z = q.w, q.x, q.y, q.z
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )


def apply_rigid_motions(vertices, q: QArray, t=None) -> np.ndarray:
    """Frames rotated by ``q_i y_i conj(q_i)`` (3.2) and translated by ``t_i``: (frames, n, 3)."""
    v = np.asarray(vertices, dtype=float)
    out = vector_part(rotate(q[:, None], v))
    if t is not None:
        out = out + np.asarray(t, dtype=float)[:, None, :]
    return out


def right_multiply(vertices, q: QArray) -> np.ndarray:
    """Quaternion frames ``y_i q_i`` of (4.25) as a (frames, n, 4) array (w, x, y, z)."""
    y = pure(np.asarray(vertices, dtype=float))
    return (y * q[:, None]).to_array()


def optimal_right_quaternion(vertices, rotated) -> QArray:
    """Per frame, the unit quaternion ``q_opt = y* y_rot / |y* y_rot|`` of (4.27).

    ``vertices`` and ``rotated`` are (frames, n, 3) (or one frame (n, 3)); ``y q_opt`` is the
    right-multiple of ``y`` closest to ``y_rot`` in the least-squares sense.
    """
    y = pure(np.asarray(vertices, dtype=float))
    yr = pure(np.asarray(rotated, dtype=float))
    inner = (y.conj() * yr).sum(axis=-1)  # y* y_rot, one quaternion per frame
    return inner / np.maximum(abs(inner), np.finfo(float).tiny)
