"""Mesh operators for qshape, one operator per function in the style of libigl.

Everything here acts on a single triangle mesh ``(V, F)`` with ``V`` of shape ``(n, 3)`` and
``F`` of shape ``(m, 3)``, except where a docstring says that a leading frames axis is accepted
(a mesh sequence is ``vertices`` of shape ``(frames, n, 3)`` with one shared ``faces``).

Conventions
-----------
* Sparse results are ``scipy.sparse.csr_matrix`` (libigl returns ``csc_matrix``; we convert once).
* :func:`cotangent_laplacian` returns the **positive semi-definite** matrix ``L`` of (5.13):
  ``l_ij = -1/2 (cot a_ij + cot b_ij)`` for neighbours, ``l_ii = -sum_j l_ij``.  This is
  ``-igl.cotmatrix(V, F)`` (libigl's cotmatrix is negative semi-definite).  ``u^T L u`` is the
  Dirichlet energy ``int |grad u|^2`` of the piecewise-linear function ``u``, as used by the
  ``lambda_1 / 2 Tr(U^T L U)`` term of (5.12)/(5.20) and by the D-step (5.18).
* Mass matrices are diagonal (lumped); ``"barycentric"`` gives each vertex a third of the area of
  its incident triangles (thesis section 4.2.3).
* Inputs are validated: a bad shape, a non-finite coordinate or a face index that does not name an
  existing vertex raises ``ValueError`` with a message that says what is wrong and where.

The operators live in :mod:`qcore.fem` (areas, masses, Laplacian), :mod:`qcore.geodesics` (heat
method), :mod:`qcore.refinement` (red-green refinement) and :mod:`qcore.mesh_checks`
(validation); this module is their public import path.
"""

from __future__ import annotations

from .fem import cotangent_laplacian, interleave_xyz, mass_matrix, median_area_frame, triangle_areas, vertex_masses
from .geodesics import HEAT_TIME_FLOOR, REACH_HEAT, HeatGeodesics  # noqa: F401  (constants for callers)
from .mesh_checks import check_mesh
from .refinement import apply_to_frames, refine_half, refine_region

__all__ = [
    "check_mesh",
    "triangle_areas",
    "median_area_frame",
    "mass_matrix",
    "vertex_masses",
    "cotangent_laplacian",
    "interleave_xyz",
    "HeatGeodesics",
    "refine_region",
    "refine_half",
    "apply_to_frames",
]
