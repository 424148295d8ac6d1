"""Mesh validation: the one home for checking vertices and triangle faces.

* :func:`check_faces` -- an (m, 3) array of triangles indexing ``n`` vertices: the shape, at least
  one triangle, integer indices (integral floats are accepted), every index in ``0..n-1`` and, on
  request, three distinct corners per triangle.  The estimators (:mod:`qcore.preprocessing`), the
  mesh operators (:mod:`qcore.operators`) and the readers (:mod:`qcore.io`, through
  :func:`check_face_range`, with the file and frame in front) all raise its messages.
* :func:`check_vertices` -- a (frames, n, 3) sequence of finite positions within
  :data:`MAX_COORDINATE`, as the estimators take it.
* :func:`check_mesh` -- one mesh ``(V, F)``, returned as contiguous ``(float64 (n, 3), int64 (m, 3))``.

Every problem raises ``ValueError`` (or the ``error`` class a reader passes, a subclass of it) with
a message that says what is wrong and where.
"""

from __future__ import annotations

import numpy as np

__all__ = ["MAX_COORDINATE", "check_face_range", "check_faces", "check_mesh", "check_vertices", "first_non_finite",
           "non_finite_message"]

#: the largest coordinate magnitude a fit accepts: beyond it the weights and files, stored in
#: single precision (largest 3.4e38), could overflow to infinity
MAX_COORDINATE = 1e30


def check_faces(faces, n_vertices: int, *, allow_degenerate: bool = True, where: str | None = None,
                error: type[ValueError] = ValueError) -> np.ndarray:
    """Validate an (m, 3) array of triangles indexing ``n_vertices`` vertices; return it as
    contiguous int64.  ``where`` (a file, a frame) is put in front of the message, ``error`` is the
    exception raised (a :class:`ValueError` subclass)."""
    prefix = "" if where is None else f"{where}: "
    F = np.asarray(faces)
    if F.ndim != 2 or F.shape[1] != 3:
        raise error(f"{prefix}faces must have shape (m, 3), got {F.shape}")
    if F.shape[0] == 0:
        raise error(f"{prefix}faces is empty: the mesh needs at least one triangle")
    if not np.issubdtype(F.dtype, np.integer):
        if F.dtype == bool or not np.issubdtype(F.dtype, np.number):
            raise error(f"{prefix}faces must hold integer vertex indices, got dtype {F.dtype}")
        if not np.all(np.isfinite(F)) or np.any(F != np.round(F)):
            raise error(f"{prefix}faces must hold integer vertex indices, got non-integral {F.dtype} values")
    F = np.ascontiguousarray(F, dtype=np.int64)
    check_face_range(F, n_vertices, where=where, error=error)
    if not allow_degenerate:
        rep = np.flatnonzero((F[:, 0] == F[:, 1]) | (F[:, 1] == F[:, 2]) | (F[:, 2] == F[:, 0]))
        if rep.size:
            f = int(rep[0])
            raise error(
                f"{prefix}face {f} = {F[f].tolist()} repeats a vertex ({rep.size} such faces); "
                "every triangle needs three distinct vertices"
            )
    return F


def check_face_range(faces: np.ndarray, n_vertices: int, *, where: str | None = None,
                     error: type[ValueError] = ValueError) -> None:
    """Every index of the integer (m, 3) ``faces`` names one of ``n_vertices`` vertices; the message
    names the first face that does not, its indices, how many such faces there are and the range."""
    bad = np.flatnonzero(((faces < 0) | (faces >= n_vertices)).any(axis=1))
    if bad.size:
        f = int(bad[0])
        prefix = "" if where is None else f"{where}: "
        raise error(
            f"{prefix}face {f} = {faces[f].tolist()} indexes a vertex outside 0..{n_vertices - 1}, a missing vertex "
            f"({bad.size} such faces; the mesh has {n_vertices} vertices)"
        )


def first_non_finite(V: np.ndarray) -> tuple | None:
    """The index of the first vertex of ``V`` ((n, d), or (frames, n, d): its frame first) with a
    NaN or infinite coordinate, or None."""
    bad = ~np.isfinite(V).all(axis=-1)
    return tuple(int(i) for i in np.argwhere(bad)[0]) if bad.any() else None


def non_finite_message(index: tuple) -> str:
    """The one wording of a non-finite vertex, from :func:`first_non_finite`'s index."""
    *frame, vertex = index
    return f"non-finite coordinate at {f'frame {frame[0]}, ' if frame else ''}vertex {vertex}"


def check_vertices(vertices, *, last_axis=(3,), name="vertices") -> np.ndarray:
    """Validate a (frames, n, 3) array of finite vertex positions (``last_axis`` may allow 4) of
    magnitude at most :data:`MAX_COORDINATE`."""
    v = np.asarray(vertices)
    if v.ndim != 3 or v.shape[-1] not in last_axis:
        want = " or ".join(f"(frames, n, {d})" for d in last_axis)
        raise ValueError(f"{name} must have shape {want}, got {v.shape}")
    if v.shape[0] < 1 or v.shape[1] < 1:
        raise ValueError(f"{name} must hold at least one frame and one vertex, got shape {v.shape}")
    if not np.issubdtype(v.dtype, np.number) or np.iscomplexobj(v):
        raise ValueError(f"{name} must be real numbers, got dtype {v.dtype}")
    bad = first_non_finite(v)
    if bad is not None:
        raise ValueError(f"{name}: {non_finite_message(bad)}")
    largest = float(np.abs(v).max())
    if largest > MAX_COORDINATE:
        raise ValueError(f"{name} contain a coordinate of magnitude {largest:.3g}, beyond {MAX_COORDINATE:.0e}: "
                         "the weights and files (single precision) would overflow; scale the input")
    return v


def _check_vertices(V, *, name: str = "V", frames: bool | None = False) -> np.ndarray:
    """The vertices of one mesh as contiguous float64, finite; frames=False: (n, 3); True: (frames, n, 3); None: either."""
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
    bad = first_non_finite(V)
    if bad is not None:
        raise ValueError(f"{name}: {non_finite_message(bad)}")
    return V


def check_mesh(V, F, *, allow_degenerate: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Validate a single mesh and return it as contiguous ``(float64 (n, 3), int64 (m, 3))``.

    Raises ``ValueError`` naming the problem: wrong shapes, non-finite coordinates, face indices
    outside ``0..n-1`` and, when ``allow_degenerate`` is False, faces that repeat a vertex.
    """
    V = _check_vertices(V)
    F = check_faces(F, V.shape[0], allow_degenerate=allow_degenerate)
    return V, F
