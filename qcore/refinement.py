"""Red-green refinement of a region of a triangle mesh: the sparse subdivision matrix ``S`` that maps
the coarse vertices to the refined ones, applied to every frame of a sequence.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from .mesh_checks import _check_vertices, check_faces, check_mesh


# ----------------------------------------------------------------------------------------------
# red-green refinement
# ----------------------------------------------------------------------------------------------

# local edge k of a face is the edge opposite its corner k
_EDGE_CORNERS = np.array([[1, 2], [2, 0], [0, 1]])
_KEY = np.int64(1) << np.int64(32)


class _Midpoints:
    """Edge -> midpoint vertex table (sorted int64 codes, vectorised look-ups)."""

    def __init__(self):
        self.codes = np.zeros(0, dtype=np.int64)
        self.mids = np.zeros(0, dtype=np.int64)

    @staticmethod
    def code(u, v):
        return np.minimum(u, v) * _KEY + np.maximum(u, v)

    def lookup(self, u, v):
        c = self.code(u, v)
        if self.codes.size == 0:
            return np.full(c.shape, -1, dtype=np.int64)
        pos = np.minimum(np.searchsorted(self.codes, c), self.codes.size - 1)
        return np.where(self.codes[pos] == c, self.mids[pos], -1)

    def add(self, codes, mids):
        c = np.concatenate([self.codes, codes])
        m = np.concatenate([self.mids, mids])
        order = np.argsort(c)
        self.codes, self.mids = c[order], m[order]


def _red_split(F, depth, sel, faces, table, S):
    """Split ``faces`` 1-to-4 (creating missing edge midpoints); returns the updated leaf arrays."""
    v = F[faces]
    u, w = v[:, _EDGE_CORNERS[:, 0]], v[:, _EDGE_CORNERS[:, 1]]  # (r, 3) edge ends
    mm = table.lookup(u, w)
    missing = mm < 0
    if missing.any():
        codes, first = np.unique(table.code(u[missing], w[missing]), return_index=True)
        n = S.shape[0]
        new = n + np.arange(codes.size)
        eu, ew = u[missing][first], w[missing][first]
        S = sp.vstack([S, 0.5 * (S[eu] + S[ew])], format="csr")  # midpoint of (possibly new) ends
        table.add(codes, new)
        mm = table.lookup(u, w)
    children = np.stack(
        [
            np.stack([v[:, 0], mm[:, 2], mm[:, 1]], 1),
            np.stack([mm[:, 2], v[:, 1], mm[:, 0]], 1),
            np.stack([mm[:, 1], mm[:, 0], v[:, 2]], 1),
            np.stack([mm[:, 0], mm[:, 1], mm[:, 2]], 1),
        ],
        axis=1,
    ).reshape(-1, 3)
    keep = np.ones(len(F), dtype=bool)
    keep[faces] = False
    F = np.concatenate([F[keep], children])
    depth = np.concatenate([depth[keep], np.repeat(depth[faces] + 1, 4)])
    sel = np.concatenate([sel[keep], np.repeat(sel[faces], 4)])
    return F, depth, sel, S


def _split_state(F, table):
    """Per leaf face: midpoints of its edges (-1: none) and whether a half-edge is split again."""
    u, w = F[:, _EDGE_CORNERS[:, 0]], F[:, _EDGE_CORNERS[:, 1]]
    mm = table.lookup(u, w)
    has = mm >= 0
    deep = np.zeros(len(F), dtype=bool)
    if has.any():
        m_safe = np.where(has, mm, 0)
        deep = (has & ((table.lookup(u, m_safe) >= 0) | (table.lookup(m_safe, w) >= 0))).any(axis=1)
    return mm, has, deep


def refine_region(V, F, mask_faces, levels: int = 1) -> tuple[sp.csr_matrix, np.ndarray]:
    """Refine the selected faces by midpoint (1-to-4) subdivision with a conforming closure.

    Red-green refinement (Bank, Sherman, Weiser 1983): each level splits every selected face
    1-to-4 at its edge midpoints ("red"); a face with two or three split edges, or next to an
    edge that is split twice, is split red as well, repeated until stable (the red mesh stays
    1-irregular).  Finally each face with exactly one split edge is bisected ("green"), so the
    result has no T-junctions (hanging vertices).  With ``levels > 1`` the red children of the
    selected faces are refined again; green bisections are made only once, at the end (the same
    as undoing them before each level), so no triangle is bisected twice.

    The refinement is linear in the vertex positions and the same for every frame: returns
    ``S`` (scipy.sparse csr, ``n_new x n``) and ``F_new`` (``m_new x 3``, int64, orientation
    preserved) so that a frame refines as ``S @ V_frame`` (for a sequence use
    :func:`apply_to_frames`).  The original vertices keep their indices ``0..n-1`` (the first ``n``
    rows of ``S`` are the identity); every new vertex is the midpoint of an edge of the mesh
    before its level (so each row of ``S`` sums to 1), appended after them.

    Where the new vertices lie: with ``levels=1``, on edges of the selected faces and of faces
    promoted by the closure (a face outside the region with two or more edges on it); for a region
    whose border is a simple edge path, e.g. the faces left of a grid line, that is only the
    region and its border.  With ``levels > 1`` the red mesh must stay 1-irregular, so a thin
    grading band just outside the region is refined too (on a grid cut along a grid line: half a
    cell for ``levels=2``, one cell for ``levels`` 3 to 5).

    ``mask_faces`` is a boolean array over the faces or an array of face indices.  ``V`` is the
    ``(n, 3)`` mesh (only ``n`` and validation use it: the operator depends on topology alone).
    """
    V, F = check_mesh(V, F, allow_degenerate=False)
    n, m = V.shape[0], F.shape[0]
    mask_faces = np.asarray(mask_faces)
    if mask_faces.dtype == bool:
        if mask_faces.shape != (m,):
            raise ValueError(f"boolean mask_faces must have shape ({m},) (one per face), got {mask_faces.shape}")
        sel = mask_faces.copy()
    else:
        if mask_faces.ndim != 1 or not (mask_faces.size == 0 or np.issubdtype(mask_faces.dtype, np.integer)):
            raise ValueError("mask_faces must be a boolean mask over the faces or a 1-D array of face indices")
        bad = np.flatnonzero((mask_faces < 0) | (mask_faces >= m))
        if bad.size:
            raise ValueError(f"mask_faces[{int(bad[0])}] = {int(mask_faces[bad[0]])} is not a face index in 0..{m - 1}")
        sel = np.zeros(m, dtype=bool)
        sel[mask_faces.astype(np.int64)] = True
    if isinstance(levels, bool) or not isinstance(levels, (int, np.integer)) or levels < 0:
        raise ValueError(f"levels must be a non-negative integer, got {levels!r}")

    S = sp.identity(n, format="csr")
    table = _Midpoints()
    depth = np.zeros(m, dtype=np.int64)
    for level in range(int(levels)):
        faces = np.flatnonzero(sel & (depth == level))
        while faces.size:
            F, depth, sel, S = _red_split(F, depth, sel, faces, table, S)
            _, has, deep = _split_state(F, table)
            faces = np.flatnonzero((has.sum(axis=1) >= 2) | deep)

    # green closure: bisect the one split edge, rotated to lie opposite corner 0
    mm, has, _ = _split_state(F, table)
    green = has.sum(axis=1) == 1
    gi = np.flatnonzero(green)
    loc = np.argmax(has[gi], axis=1)
    rot = (loc[:, None] + np.arange(3)[None, :]) % 3
    abc = np.take_along_axis(F[gi], rot, axis=1)
    gm = mm[gi, loc]
    halves = np.stack(
        [np.stack([abc[:, 0], abc[:, 1], gm], 1), np.stack([abc[:, 0], gm, abc[:, 2]], 1)], axis=1
    ).reshape(-1, 3)
    F_new = np.concatenate([F[~green], halves])
    return sp.csr_matrix(S), np.ascontiguousarray(F_new, dtype=np.int64)


def apply_to_frames(S, vertices) -> np.ndarray:
    """Apply a linear vertex operator ``S`` (n_new x n) to every frame at once.

    ``vertices`` is ``(frames, n, 3)`` (or ``(n, 3)``); one sparse product on the ``(n, frames*3)``
    reshape.  Returns ``(frames, n_new, 3)`` (or ``(n_new, 3)``).
    """
    X = _check_vertices(vertices, name="vertices", frames=None)
    if X.shape[-2] != S.shape[1]:
        raise ValueError(f"operator has {S.shape[1]} columns but vertices has {X.shape[-2]} vertices")
    if X.ndim == 2:
        return np.asarray(S @ X)
    f, n, _ = X.shape
    Y = np.asarray(S @ X.transpose(1, 0, 2).reshape(n, f * 3))
    return np.ascontiguousarray(Y.reshape(-1, f, 3).transpose(1, 0, 2))


def refine_half(vertices, faces, axis: int = 0, side: str = "negative", levels: int = 1, threshold: float | None = None):
    """Refine one half of a mesh sequence, as in the irregular-triangulation experiment (6.4).

    Selects the faces whose centroid in the first frame lies on ``side`` (``"negative"``:
    coordinate ``< threshold``, ``"positive"``: ``> threshold``) of the plane ``x[axis] =
    threshold`` (default: the middle of the first frame's bounding box along ``axis``), refines
    them with :func:`refine_region` and applies the operator to every frame.

    Returns ``(vertices_refined (frames, n_new, 3), faces_new (m_new, 3))``; ``(n, 3)`` input gives
    ``(n_new, 3)``.  Original vertices keep indices ``0..n-1``.
    """
    X = _check_vertices(vertices, name="vertices", frames=None)
    F = check_faces(faces, X.shape[-2], allow_degenerate=False)
    if axis not in (0, 1, 2):
        raise ValueError(f"axis must be 0, 1 or 2, got {axis!r}")
    if side not in ("negative", "positive"):
        raise ValueError(f"side must be 'negative' or 'positive', got {side!r}")
    V0 = X if X.ndim == 2 else X[0]
    if threshold is None:
        threshold = 0.5 * (V0[:, axis].min() + V0[:, axis].max())
    c = V0[F].mean(axis=1)[:, axis]
    mask = c < threshold if side == "negative" else c > threshold
    S, F_new = refine_region(V0, F, mask, levels=levels)
    return apply_to_frames(S, X), F_new
