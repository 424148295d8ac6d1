"""Mesh validation: the one home for checking vertices and triangle faces.

:func:`check_mesh` validates one mesh ``(V, F)`` and returns it as contiguous
``(float64 (n, 3), int64 (m, 3))``; a bad shape, a non-finite coordinate, a face index that does
not name an existing vertex or (on request) a face that repeats a vertex raises ``ValueError``
with a message that says what is wrong and where.
"""

from __future__ import annotations

import numpy as np


def _check_faces(F, n: int, *, allow_degenerate: bool = True) -> np.ndarray:
    F = np.asarray(F)
    if F.ndim != 2 or F.shape[1] != 3:
        raise ValueError(f"faces must have shape (m, 3), got {F.shape}")
    if F.shape[0] == 0:
        raise ValueError("faces is empty: the mesh needs at least one triangle")
    if not np.issubdtype(F.dtype, np.integer):
        if F.dtype == bool or not np.issubdtype(F.dtype, np.number):
            raise ValueError(f"faces must hold integer vertex indices, got dtype {F.dtype}")
        if not np.all(np.isfinite(F)) or np.any(F != np.round(F)):
            raise ValueError(f"faces must hold integer vertex indices, got non-integral {F.dtype} values")
    F = np.ascontiguousarray(F, dtype=np.int64)
    bad = np.flatnonzero((F < 0).any(axis=1) | (F >= n).any(axis=1))
    if bad.size:
        f = int(bad[0])
        raise ValueError(
            f"face {f} = {F[f].tolist()} indexes a vertex outside 0..{n - 1} "
            f"({bad.size} such faces; the mesh has {n} vertices)"
        )
    if not allow_degenerate:
        rep = np.flatnonzero((F[:, 0] == F[:, 1]) | (F[:, 1] == F[:, 2]) | (F[:, 2] == F[:, 0]))
        if rep.size:
            f = int(rep[0])
            raise ValueError(
                f"face {f} = {F[f].tolist()} repeats a vertex ({rep.size} such faces); "
                "every triangle needs three distinct vertices"
            )
    return F


def _check_vertices(V, *, name: str = "V", frames: bool | None = False) -> np.ndarray:
    """frames=False: (n, 3); True: (frames, n, 3); None: either."""
    V = np.asarray(V)
    if not np.issubdtype(V.dtype, np.number) or np.iscomplexobj(V) or V.dtype == bool:
        raise ValueError(f"{name} must be a real float array, got dtype {V.dtype}")
    want = {False: (2,), True: (3,), None: (2, 3)}[frames]
    if V.ndim not in want or V.shape[-1] != 3:
        shape = {False: "(n, 3)", True: "(frames, n, 3)", None: "(n, 3) or (frames, n, 3)"}[frames]
        raise ValueError(f"{name} must have shape {shape}, got {V.shape}")
    if V.shape[-2] == 0 or (V.ndim == 3 and V.shape[0] == 0):
        raise ValueError(f"{name} is empty: shape {V.shape}")
    V = np.ascontiguousarray(V, dtype=np.float64)
    finite = np.isfinite(V).all(axis=-1)
    if not finite.all():
        idx = np.argwhere(~finite)[0]
        where = f"frame {idx[0]}, vertex {idx[1]}" if V.ndim == 3 else f"vertex {idx[0]}"
        raise ValueError(f"{name} has a non-finite coordinate (NaN or inf) at {where}")
    return V


def check_mesh(V, F, *, allow_degenerate: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Validate a single mesh and return it as contiguous ``(float64 (n, 3), int64 (m, 3))``.

    Raises ``ValueError`` naming the problem: wrong shapes, non-finite coordinates, face indices
    outside ``0..n-1`` and, when ``allow_degenerate`` is False, faces that repeat a vertex.
    """
    V = _check_vertices(V)
    F = _check_faces(F, V.shape[0], allow_degenerate=allow_degenerate)
    return V, F
