"""Rigid motions, the right-multiplication invariance of QPCA (thesis section 4.4), and the
rigid alignment (Kabsch) behind every estimator's ``align`` option (:class:`RigidAlignment`).

QPCA's subspace is unchanged when every frame is right-multiplied by its own unit quaternion
(4.25); a true rotation ``q y conj(q)`` (3.2) is not of that form, but ``y q_opt`` with the
optimal right unit quaternion of (4.27) approximates it (Figures 4.2 and 4.3).
"""

from __future__ import annotations

import numpy as np

from .params import Estimator, Param, check_value
from .quaternion import QArray, pure, random_unit_quaternions, rotate, vector_part

__all__ = [
    "random_rigid_motions",
    "apply_rigid_motions",
    "right_multiply",
    "optimal_right_quaternion",
    "rotation_matrices",
    "ALIGNS",
    "kabsch",
    "move",
    "unmove",
    "check_align",
    "ALIGN",
    "check_motions",
    "node_motion",
    "RigidAlignment",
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


# ----------------------------------------------------------------------------------------------
# rigid alignment of frames to a reference (Kabsch), the ``align`` option of every estimator
# ----------------------------------------------------------------------------------------------

#: the values of the estimators' ``align`` parameter
ALIGNS = ("none", "rigid")

#: the ``align`` parameter of every estimator
ALIGN = Param("align", "choice", "none",
              "'rigid': align every frame to the rest frame (Kabsch: a proper rotation and a translation) before "
              "fitting, and put the motions back in the reconstructions and the glTF animation (node rotation and "
              "translation); 'none': fit the frames as given", choices=ALIGNS)


def kabsch(frames, reference, weights=None):
    """The proper rigid motion carrying ``reference`` onto each frame, weighted least squares.

    ``frames`` (f, n, 3) or one frame (n, 3); ``reference`` (n, 3); ``weights`` (n,) positive
    vertex weights (e.g. the masses of a mass-weighted fit) or None for equal ones.  Returns
    ``R`` (f, 3, 3) with det +1 (a reflection never: the smallest singular direction is flipped
    instead) and ``t`` (f, 3) minimizing ``Σ_v w_v |R p_v + t - q_v|²``, so ``frame ≈ reference @
    R.T + t`` (shapes (3, 3) and (3,) for one frame).
    """
    q = np.asarray(frames, dtype=float)
    single = q.ndim == 2
    q = q[None] if single else q
    p = np.asarray(reference, dtype=float)
    if q.ndim != 3 or q.shape[2] != 3 or p.shape != q.shape[1:]:
        raise ValueError(f"kabsch needs frames (f, n, 3) and a reference (n, 3) of the same n, got "
                         f"{np.shape(frames)} and {np.shape(reference)}")
    w = np.full(p.shape[0], 1.0 / p.shape[0]) if weights is None else np.asarray(weights, dtype=float)
    w = w / w.sum()
    p_bar = w @ p                                        # (3,)
    q_bar = np.einsum("v,fvd->fd", w, q)                 # (f, 3)
    # H = Σ w (q - q̄)(p - p̄)^T = Σ w q (p - p̄)^T; R = U diag(1, 1, det) V^T of H = U S V^T
    H = np.einsum("fva,vb->fab", q, w[:, None] * (p - p_bar))
    U, _, Vt = np.linalg.svd(H)
    d = np.sign(np.linalg.det(U @ Vt))
    d[d == 0] = 1.0
    U[:, :, 2] *= d[:, None]
    R = U @ Vt
    t = q_bar - np.einsum("fab,b->fa", R, p_bar)
    return (R[0], t[0]) if single else (R, t)


def move(frames, rotations, translations) -> np.ndarray:
    """Frames ``x @ R_i.T + t_i`` (f, n, 3): the per-frame rigid motions applied."""
    x = np.asarray(frames, dtype=float)
    return np.einsum("fab,fnb->fna", rotations, x) + np.asarray(translations, dtype=float)[:, None, :]


def unmove(frames, rotations, translations) -> np.ndarray:
    """Frames ``(x - t_i) @ R_i`` (f, n, 3): the inverse of :func:`move`."""
    x = np.asarray(frames, dtype=float) - np.asarray(translations, dtype=float)[:, None, :]
    return np.einsum("fba,fnb->fna", rotations, x)


def check_align(value) -> str:
    """The ``align`` parameter, validated: "none" or "rigid" (:class:`~qcore.params.InvalidParameterError`)."""
    check_value(ALIGN, value)
    return value


def check_motions(motions, n_frames: int):
    """``motions`` = (rotations (f, 3, 3), translations (f, 3)) for ``n_frames`` frames, as floats;
    the rotations must be proper (orthonormal, det +1) to 1e-6."""
    try:
        R, t = motions
    except (TypeError, ValueError):
        raise ValueError("motions must be a pair (rotations (frames, 3, 3), translations (frames, 3))") from None
    R, t = np.asarray(R, dtype=float), np.asarray(t, dtype=float)
    if R.shape != (n_frames, 3, 3) or t.shape != (n_frames, 3):
        raise ValueError(f"motions must have shapes ({n_frames}, 3, 3) and ({n_frames}, 3), one per frame, "
                         f"got {R.shape} and {t.shape}")
    if not (np.isfinite(R).all() and np.isfinite(t).all()):
        raise ValueError("motions contain non-finite values")
    off = np.abs(np.einsum("fab,fcb->fac", R, R) - np.eye(3)).max(axis=(1, 2))
    bad = np.flatnonzero((off > 1e-6) | (np.linalg.det(R) < 0))
    if len(bad):
        raise ValueError(f"rotations must be proper rotation matrices (orthonormal, det +1); frame {int(bad[0])} is not")
    return R, t


def rotation_quaternions_xyzw(rotations) -> np.ndarray:
    """Unit quaternions (f, 4) as glTF's (x, y, z, w) of rotation matrices (f, 3, 3), w >= 0."""
    R = np.asarray(rotations, dtype=float)
    # Shepperd's method, the branch of the largest diagonal term per matrix
    tr = np.trace(R, axis1=1, axis2=2)
    cand = np.stack([tr, R[:, 0, 0], R[:, 1, 1], R[:, 2, 2]], axis=1)
    k = cand.argmax(axis=1)
    q = np.empty((len(R), 4))  # (w, x, y, z)
    for i in range(len(R)):
        m = R[i]
        if k[i] == 0:
            s = 2.0 * np.sqrt(1.0 + tr[i])
            q[i] = (s / 4, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s)
        elif k[i] == 1:
            s = 2.0 * np.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
            q[i] = ((m[2, 1] - m[1, 2]) / s, s / 4, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s)
        elif k[i] == 2:
            s = 2.0 * np.sqrt(1.0 - m[0, 0] + m[1, 1] - m[2, 2])
            q[i] = ((m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, s / 4, (m[1, 2] + m[2, 1]) / s)
        else:
            s = 2.0 * np.sqrt(1.0 - m[0, 0] - m[1, 1] + m[2, 2])
            q[i] = ((m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, s / 4)
    q *= np.where(q[:, :1] < 0, -1.0, 1.0)
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    return q[:, [1, 2, 3, 0]]


def node_motion(motions, centroids=None):
    """The root node's animated (rotation (f, 4) as (x, y, z, w), translation (f, 3)) that places a
    mesh in its frame's pose: world = R (local + c) + t = R local + (R c + t)."""
    R, t = motions
    trans = np.asarray(t, dtype=float)
    if centroids is not None:
        trans = trans + np.einsum("fab,fb->fa", R, np.asarray(centroids, dtype=float)[:, -3:])
    return rotation_quaternions_xyzw(R), trans


class RigidAlignment(Estimator):
    """The ``align`` option shared by every estimator (pca, qpca and the SPLOCS family), and their
    scikit-learn base (:class:`~qcore.params.Estimator`); its table entry is :data:`ALIGN`.

    ``align="rigid"``: before fitting, every frame is rigidly aligned to the reference frame
    (:meth:`_alignment_reference`: the first frame, or the sparse methods' rest shape) by
    :func:`kabsch` -- weighted by the vertex masses when the fit is mass-weighted -- and the fit
    sees the aligned frames; ``rotations_`` (f, 3, 3) and ``translations_`` (f, 3) hold each
    training frame's motion (``frame = aligned @ R.T + t``), ``reference_`` (n, 3) the pose new
    frames are aligned to.  ``transform`` aligns new frames the same way (their motions:
    :meth:`frame_motions`), and ``inverse_transform(..., motions=(R, t))`` puts the motions back.
    ``align="none"`` (the default) changes nothing.
    """

    @property
    def motions_(self):
        """(rotations_, translations_) of the training frames, or None when ``align="none"``."""
        R = getattr(self, "rotations_", None)
        return None if R is None else (R, self.translations_)

    def _align_fit(self, v, reference, weights=None, store=True):
        """Training frames aligned to ``reference`` (unchanged for align="none"); with ``store`` the
        motions and the reference are kept as fitted attributes."""
        if self.align == "none":
            if store:
                self.rotations_ = self.translations_ = self.reference_ = None
            return v
        if v.shape[-1] != 3:
            raise ValueError("align='rigid' needs (frames, n, 3) positions, not general quaternion frames")
        reference = np.array(reference, dtype=float)
        R, t = kabsch(v, reference, weights)
        if store:
            self.rotations_, self.translations_, self.reference_ = R, t, reference
            self._alignment_weights_ = None if weights is None else np.asarray(weights, dtype=float)
        return unmove(v, R, t)

    def frame_motions(self, vertices):
        """(rotations (f, 3, 3), translations (f, 3)) of frames relative to the fitted reference:
        what align="rigid" removes before projecting them (identities and zeros for align="none")."""
        self._check_fitted()
        v = np.asarray(vertices, dtype=float)
        if self.align == "none":
            return np.broadcast_to(np.eye(3), (len(v), 3, 3)).copy(), np.zeros((len(v), 3))
        return kabsch(v[..., -3:], self.reference_, self._alignment_weights_)

    def _align_new(self, v):
        """New frames aligned to the fitted reference, and their motions (None for align="none")."""
        if self.align == "none":
            return v, None
        if v.shape[-1] != 3:
            raise ValueError("align='rigid' needs (frames, n, 3) positions, not general quaternion frames")
        R, t = kabsch(v, self.reference_, self._alignment_weights_)
        return unmove(v, R, t), (R, t)

    @staticmethod
    def _restore(frames, motions):
        """``frames`` moved by ``motions`` (R, t), or as they are when ``motions`` is None."""
        if motions is None:
            return frames
        R, t = check_motions(motions, len(frames))
        return move(frames, R, t)
