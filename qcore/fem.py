"""Piecewise-linear operators on one triangle mesh: triangle areas, the lumped mass matrix (thesis
section 4.2.3) and the positive semi-definite cotangent Laplacian of (5.13), in the style of libigl.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

import igl

from .mesh_checks import _check_vertices, check_faces, check_mesh

_MASS_TYPES = {
    "barycentric": igl.MASSMATRIX_TYPE_BARYCENTRIC,
    "voronoi": igl.MASSMATRIX_TYPE_VORONOI,
}


# ----------------------------------------------------------------------------------------------
# areas and masses
# ----------------------------------------------------------------------------------------------


def triangle_areas(V, F) -> np.ndarray:
    """Area of every triangle, ``|(b - a) x (c - a)| / 2``.

    ``V`` is ``(n, 3)`` (returns ``(m,)``) or a sequence ``(frames, n, 3)`` (returns
    ``(frames, m)``, computed for all frames at once).  Equals ``igl.doublearea(V, F) / 2``.
    """
    V = _check_vertices(V, frames=None)
    F = check_faces(F, V.shape[-2])
    a = V[..., F[:, 0], :]
    e1 = V[..., F[:, 1], :] - a
    e2 = V[..., F[:, 2], :] - a
    return 0.5 * np.linalg.norm(np.cross(e1, e2), axis=-1)


def median_area_frame(vertices, faces) -> int:
    """Index of the frame whose total surface area is the median over the sequence.

    This is the automatic choice of the sample on which the mass matrix is computed (thesis
    section 4.2.3: "the sample that has the median triangle areas").  With an even number of
    frames the lower median is taken; ties go to the earliest frame (stable sort).
    """
    V = _check_vertices(vertices, name="vertices", frames=True)
    total = triangle_areas(V, faces).sum(axis=1)
    order = np.argsort(total, kind="stable")
    return int(order[(len(order) - 1) // 2])


def mass_matrix(V, F, kind: str = "barycentric") -> sp.csr_matrix:
    """Lumped (diagonal) mass matrix ``M`` (n x n) of the mesh, via ``igl.massmatrix``.

    ``kind="barycentric"`` (default, thesis section 4.2.3): ``M_ii`` is a third of the total area
    of the triangles containing vertex ``i``.  ``kind="voronoi"``: the mixed Voronoi areas of
    Meyer et al. (libigl's default for triangles; barycentric-like split for obtuse triangles).
    Either way ``M.sum()`` is the total surface area; vertices in no triangle get mass 0.
    """
    if kind not in _MASS_TYPES:
        raise ValueError(f"kind must be one of {sorted(_MASS_TYPES)}, got {kind!r}")
    V, F = check_mesh(V, F)
    d = np.zeros(V.shape[0])
    diag = np.asarray(igl.massmatrix(V, F, _MASS_TYPES[kind]).diagonal())
    d[: diag.size] = diag  # libigl sizes M by the largest face index, not by len(V)
    return sp.diags(d, format="csr")


def vertex_masses(V, F, kind: str = "barycentric") -> np.ndarray:
    """The diagonal of :func:`mass_matrix` as an ``(n,)`` array (a third of the incident area)."""
    return mass_matrix(V, F, kind=kind).diagonal()


# ----------------------------------------------------------------------------------------------
# Laplacian
# ----------------------------------------------------------------------------------------------


def cotangent_laplacian(V, F) -> sp.csr_matrix:
    """Cotangent Laplacian ``L`` (n x n) of (5.13), **positive semi-definite**.

    ``l_ij = -1/2 (cot(alpha_ij) + cot(beta_ij))`` for each edge ``ij`` (alpha, beta the angles
    opposite the edge; a boundary edge has one), ``l_ii = -sum_{j != i} l_ij``, zero elsewhere.
    So rows sum to zero, ``L`` is symmetric and ``u^T L u = int |grad u|^2 >= 0`` for the
    piecewise-linear ``u``.  This is ``-igl.cotmatrix(V, F)``: libigl's cotmatrix is the negative
    semi-definite version (positive off-diagonals), the one the heat method writes ``M - t L_c``.

    The thesis's 3n x 3n matrix acts on x, y, z of every vertex at once; for components stored as
    ``(n, 3)`` (or ``(n, 3 d)``) blocks just use ``L @ U``; for a flattened vertex-major vector
    ``[x0, y0, z0, x1, ...]`` use :func:`interleave_xyz`.

    Raises ``ValueError`` for faces that repeat a vertex or have zero area (cotangents undefined).
    """
    V, F = check_mesh(V, F, allow_degenerate=False)
    dbl = igl.doublearea(V, F)
    zero = np.flatnonzero(~(dbl > 0))
    if zero.size:
        raise ValueError(
            f"face {int(zero[0])} = {F[zero[0]].tolist()} has zero area ({zero.size} such faces); "
            "cotangent weights are undefined on degenerate triangles"
        )
    return sp.csr_matrix(-igl.cotmatrix(V, F))


def interleave_xyz(A) -> sp.csr_matrix:
    """``kron(A, I_3)``: the (3n x 3n) version of an (n x n) vertex operator.

    It acts on vertex-major flattened coordinates ``[x0, y0, z0, x1, y1, z1, ...]``, i.e. on
    ``U.reshape(3 n, ...)`` for ``U`` of shape ``(n, 3, ...)``: each row of (5.13) "repeated three
    times and shifted right".
    """
    return sp.csr_matrix(sp.kron(sp.csr_matrix(A), sp.identity(3), format="csr"))
