"""Heat-method geodesic distances (Crane, Weischedel, Wardetzky 2013) on one mesh: the distances
from each component's centre vertex that the support maps of (5.5) need, with the cotangent
Laplacian of (5.13) and the lumped mass matrix.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
import scipy.sparse.csgraph as csgraph

import igl

from .fem import cotangent_laplacian, mass_matrix
from .mesh_checks import check_mesh
from .sparse_backend import active_backend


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
       larger t, while the average cancels most of it (figures in benchmarks/README.md, "Heat
       geodesics").  The public SPLOCS reference uses Neumann only; on a closed mesh (pcow) the two are the same;
    2. ``X = -grad u / |grad u|`` per triangle (``igl.grad``; stable norm as in libigl);
    3. Poisson ``L phi = G^T A X`` (the integrated divergence of X), solved with one vertex per
       connected component pinned (``L`` is singular only by constants), then shifted so that the
       distance is zero at the source.

    The heat time.  One implicit step decays like ``exp(-d / sqrt(t))`` with the distance d from
    the source, and the direction of ``grad u`` is only as good as ``u``'s tail.  The cotangent
    weights of obtuse triangles are negative, so ``M + t L`` is not an M-matrix: its solution is
    not positive, and the share of its sign errors grows with the distance counted in decay
    lengths ``sqrt(t)`` (not rounding: on non-obtuse triangles the tail stays accurate far below
    the peak).  libigl's ``t = h^2`` (``h`` the mean edge length, the default here) thus measures
    only the neighbourhood of the source, too little for support maps reaching ``d_max``.  Given
    ``reach``, the largest distance the caller needs (``d_max`` of (5.5)), the heat time is

        ``t = max(HEAT_TIME_FLOOR h^2, (reach / ln(1 / REACH_HEAT))^2)``:

    the reach is ln(1e10) = 23 decay lengths from the source, where the heat is of the order of
    ``REACH_HEAT`` = 1e-10 of its peak, and the heat spreads over a few triangles per decay
    length (``sqrt(t) >= 2.4 h``); fewer decay lengths let far vertices through, and a larger t
    smooths the distances (it rounds off the level sets on a curved surface and lengthens them),
    so t is not taken larger than that.  tests/test_geodesics.py checks the result against
    libigl's exact geodesics (benchmarks/README.md, "Heat geodesics", has the figures).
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
