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
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
import scipy.sparse.csgraph as csgraph

import igl

from .sparse_backend import active_backend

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

_MASS_TYPES = {
    "barycentric": igl.MASSMATRIX_TYPE_BARYCENTRIC,
    "voronoi": igl.MASSMATRIX_TYPE_VORONOI,
}


# ----------------------------------------------------------------------------------------------
# validation
# ----------------------------------------------------------------------------------------------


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


# ----------------------------------------------------------------------------------------------
# areas and masses
# ----------------------------------------------------------------------------------------------


def triangle_areas(V, F) -> np.ndarray:
    """Area of every triangle, ``|(b - a) x (c - a)| / 2``.

    ``V`` is ``(n, 3)`` (returns ``(m,)``) or a sequence ``(frames, n, 3)`` (returns
    ``(frames, m)``, computed for all frames at once).  Equals ``igl.doublearea(V, F) / 2``.
    """
    V = _check_vertices(V, frames=None)
    F = _check_faces(F, V.shape[-2])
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


# ----------------------------------------------------------------------------------------------
# heat-method geodesics
# ----------------------------------------------------------------------------------------------


def _factorize(A):
    """A factorization of a symmetric positive definite matrix for multi-right-hand-side solves, by
    the sparse methods' backend (:func:`qcore.sparse_backend.active_backend`)."""
    return active_backend().factorize(A)


def _boundary_vertices(F: np.ndarray) -> np.ndarray:
    e = np.sort(F[:, [1, 2, 2, 0, 0, 1]].reshape(-1, 2), axis=1)
    uniq, counts = np.unique(e, axis=0, return_counts=True)
    return np.unique(uniq[counts == 1])


#: ``t >= HEAT_TIME_FLOOR * h^2`` when :class:`HeatGeodesics` chooses its heat time for a reach
HEAT_TIME_FLOOR = 6.0
#: the heat at the reach, relative to its peak, when :class:`HeatGeodesics` chooses its heat time
REACH_HEAT = 1e-10


class HeatGeodesics:
    """Heat-method geodesic distances (Crane, Weischedel, Wardetzky 2013) on one mesh.

    The support maps of (5.5) need the geodesic distance from each component's centre vertex to
    every vertex of the rest shape, "using the heat method [13]".  All factorizations happen once,
    here in the constructor:

    1. heat flow, one implicit step ``(M + t L) u = delta_source`` with ``L`` the PSD cotangent
       Laplacian (5.13) (i.e. ``M - t L_c`` with libigl's cotmatrix ``L_c``) and ``M`` the lumped
       mass matrix.  On a mesh with boundary ``u`` is the average of the Neumann solution and the
       Dirichlet (``u = 0`` on the boundary) solution (``boundary="average"``, as in libigl and as
       Crane et al. recommend): Neumann alone bends the distances along the boundary, more so the
       larger t, while the average cancels most of it (on a flat square meshed at a hundredth of
       its side, with t = 10 h^2 the bands of exact distance 0.1-0.7 are biased by +1.2 % at
       worst with Neumann alone, by -0.7 % with the average).  The public SPLOCS reference uses
       Neumann only; on a closed mesh (pcow) the two are the same;
    2. ``X = -grad u / |grad u|`` per triangle (``igl.grad``; stable norm as in libigl);
    3. Poisson ``L phi = G^T A X`` (the integrated divergence of X), solved with one vertex per
       connected component pinned (``L`` is singular only by constants), then shifted so that the
       distance is zero at the source.

    The heat time.  One implicit step decays like ``exp(-d / sqrt(t))`` with the distance d from
    the source, and the direction of ``grad u`` is only as good as ``u``'s tail.  The cotangent
    weights of obtuse triangles are negative (on horse-gallop 18 % of the edges, down to -21.7
    beside angles of 178.7 degrees), so ``M + t L`` is not an M-matrix: its solution is not
    positive, and the share of its sign errors grows with the distance counted in decay lengths
    ``sqrt(t)``.  (It is not rounding: on a strip of non-obtuse triangles the tail stays
    accurate at 1e-60 of the peak, and two factorizations of different orderings agree on
    horse-gallop.)  libigl's ``t = h^2`` (``h`` the mean edge length, the default here) thus
    measures only the neighbourhood of the source: on horse-gallop, box-scaled as the sparse
    methods do, ``u`` is partly negative from 0.1 on (about 1e-8 of its peak there), the
    distances between 0.1 and 0.7 are off by 13 % (median), and more than half of the vertices
    farther than the support maps' ``d_max`` come out inside it.  Given ``reach``, the largest
    distance the caller needs (``d_max`` of (5.5)), the heat time is

        ``t = max(HEAT_TIME_FLOOR h^2, (reach / ln(1 / REACH_HEAT))^2)``:

    the reach is ln(1e10) = 23 decay lengths from the source, where the heat is of the order of
    ``REACH_HEAT`` = 1e-10 of its peak, and the heat spreads over a few triangles per decay
    length (``sqrt(t) >= 2.4 h``).  On horse-gallop and pcow that leaves a median error of 2-4 %
    in [d_max / 4, d_max] for d_max from 0.15 to 0.7 (5 % on a 1000-vertex coarsening of the
    horse), and no vertex beyond 1.1 d_max inside d_max; 30 decay lengths, or ``t = 4 h^2``,
    already let some through.  A larger t smooths the distances (it rounds off the level sets on a curved
    surface and lengthens them by a few percent), so t is not taken larger than that.
    ``reach`` beyond the mesh's extent is cut to twice the longest edge-graph distance from one
    vertex of each piece, a bound on the geodesic diameter.

    Connected pieces.  Heat does not flow between pieces, but steps 2 and 3 would give finite
    numbers on another piece (its Poisson solve is pinned independently, and the shift to zero at
    the source is meaningless there), so :meth:`distances` sets them to ``inf``: a support map
    (5.5) built on them has the full strength λ on every other piece.

    The same discretization as ``igl.heat_geodesics_precompute``/``solve`` with the default
    ``mass="voronoi"`` and ``t``; ``mass="barycentric"`` uses the thesis's mass matrix instead.

    Parameters
    ----------
    V, F : the mesh (rest shape), ``(n, 3)`` and ``(m, 3)``.
    t : float, optional
        Heat time; default ``igl.avg_edge_length(V, F) ** 2``, or the one above for ``reach``.
    mass : {"voronoi", "barycentric"}
    boundary : {"average", "neumann"}
        Boundary condition of the heat step on meshes with boundary (ignored for closed meshes):
        the mean of the Neumann and Dirichlet solutions (as libigl does, after Crane et al.), or
        Neumann only.  (Dirichlet alone is not offered: it is blind to sources on the boundary.)
    reach : float, optional
        The largest distance that must be accurate; chooses ``t`` as above (not with ``t``).
    """

    def __init__(self, V, F, t: float | None = None, mass: str = "voronoi", boundary: str = "average",
                 reach: float | None = None):
        V, F = check_mesh(V, F, allow_degenerate=False)
        if boundary not in ("average", "neumann"):
            raise ValueError(f"boundary must be 'average' or 'neumann', got {boundary!r}")
        if t is not None and reach is not None:
            raise ValueError("give the heat time t or the reach that chooses it, not both")
        n, m = V.shape[0], F.shape[0]

        # Poisson: L is singular by one constant per connected component -> pin one vertex each
        A = sp.csr_matrix((np.ones(3 * m), (F.ravel(), F[:, [1, 2, 0]].ravel())), shape=(n, n))
        n_comp, self._component = csgraph.connected_components(A, directed=False)
        pinned = np.unique(self._component, return_index=True)[1]

        if t is None:
            h = float(igl.avg_edge_length(V, F))
            t = h**2
            if reach is not None:
                reach = float(reach)
                if not (np.isfinite(reach) and reach > 0):
                    raise ValueError(f"reach must be a positive finite number, got {reach}")
                edges = A.tocoo()
                edges.data = np.linalg.norm(V[edges.row] - V[edges.col], axis=1)
                hops = csgraph.dijkstra(edges.tocsr(), directed=False, indices=pinned, min_only=True)
                reach = min(reach, 2.0 * float(hops[np.isfinite(hops)].max()))
                t = max(HEAT_TIME_FLOOR * h**2, (reach / np.log(1.0 / REACH_HEAT)) ** 2)
        t = float(t)
        if not (np.isfinite(t) and t > 0):
            raise ValueError(f"heat time t must be a positive finite number, got {t}")
        self.n_vertices, self.n_faces, self.t = n, m, t

        #: the PSD cotangent Laplacian (5.13) of the mesh, for callers that need it too
        self.laplacian = L = cotangent_laplacian(V, F)
        M = mass_matrix(V, F, kind=mass)
        self._G = sp.csr_matrix(igl.grad(V, F))  # (3m, n): rows [x of all faces; y; z]
        self._GtA = sp.csr_matrix(self._G.T @ sp.diags(np.tile(0.5 * igl.doublearea(V, F), 3)))

        # vertices in no face: keep Q nonsingular, they are their own component (distance inf)
        used = np.zeros(n, dtype=bool)
        used[F.ravel()] = True
        Q = sp.csr_matrix(M + t * L + sp.diags((~used).astype(float)))

        self._boundary = _boundary_vertices(F)
        self._lu_neumann = _factorize(Q)
        self._interior = None
        self._lu_dirichlet = None
        if boundary == "average" and self._boundary.size > 0:
            interior = np.ones(n, dtype=bool)
            interior[self._boundary] = False
            self._interior = np.flatnonzero(interior)
            if self._interior.size:  # else the Dirichlet solution is 0: averaging only halves u
                self._lu_dirichlet = _factorize(Q[self._interior][:, self._interior])

        free = np.ones(n, dtype=bool)
        free[pinned] = False
        self._free = np.flatnonzero(free)
        self._lu_poisson = _factorize(L[self._free][:, self._free]) if self._free.size else None
        self.n_components = int(n_comp)

    @property
    def heat_factor(self):
        """The factorization of the heat step's ``M + t L`` (Neumann), on the cotangent Laplacian's
        sparsity pattern: a system on that pattern can reuse its ordering and fill
        (:class:`~qcore.kernels.cholesky.SparseCholesky`'s ``pattern_of``)."""
        return self._lu_neumann

    def distances(self, sources) -> np.ndarray:
        """Geodesic distances from each source vertex: ``(K, n)`` for ``K`` source indices.

        Row ``k`` is the distance field from ``sources[k]`` alone (not from the set).  All K heat
        solves and all K Poisson solves are single multi-right-hand-side solves against the
        factorizations made in the constructor.  Values are ``>= 0`` (clamped: the heat method can
        dip slightly below zero next to the source), exactly 0 at the source, and ``inf`` on
        vertices in a different connected component than the source.
        """
        s = np.atleast_1d(np.asarray(sources))
        if s.ndim != 1 or s.size == 0:
            raise ValueError(f"sources must be a non-empty 1-D array of vertex indices, got shape {s.shape}")
        if not np.issubdtype(s.dtype, np.integer):
            raise ValueError(f"sources must be integer vertex indices, got dtype {s.dtype}")
        s = s.astype(np.int64)
        bad = np.flatnonzero((s < 0) | (s >= self.n_vertices))
        if bad.size:
            raise ValueError(
                f"sources[{int(bad[0])}] = {int(s[bad[0]])} is not a vertex index in 0..{self.n_vertices - 1}"
            )
        n, m, K = self.n_vertices, self.n_faces, s.size
        cols = np.arange(K)
        delta = np.zeros((n, K))
        delta[s, cols] = 1.0

        # 1. heat flow, all sources at once
        u = self._lu_neumann.solve(delta)
        if self._lu_dirichlet is not None:
            ud = np.zeros((n, K))
            ud[self._interior] = self._lu_dirichlet.solve(delta[self._interior])
            u = 0.5 * (u + ud)

        # 2. normalized negative gradient per face (stable norm: divide by the max entry first)
        X = np.asarray(self._G @ u).reshape(3, m, K)
        ma = np.abs(X).max(axis=0)
        flat = ma == 0
        ma[flat] = 1.0
        X /= ma  # scaled into [-1, 1] first, so that squaring cannot underflow or overflow
        norm = np.sqrt(np.einsum("cmk,cmk->mk", X, X))
        norm[flat] = 1.0
        X /= -norm  # X = -grad u / |grad u|, zero where the gradient vanishes

        # 3. Poisson, all sources at once
        rhs = self._GtA @ X.reshape(3 * m, K)
        phi = np.zeros((n, K))
        if self._lu_poisson is not None:
            phi[self._free] = self._lu_poisson.solve(rhs[self._free])
        phi -= phi[s, cols]
        np.maximum(phi, 0.0, out=phi)
        phi[self._component[:, None] != self._component[s][None, :]] = np.inf
        phi[s, cols] = 0.0
        return np.ascontiguousarray(phi.T)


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
    F = _check_faces(faces, X.shape[-2], allow_degenerate=False)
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
