"""Mesh operators: mass matrix, cotangent Laplacian (5.13), heat geodesics, red-green refinement."""

import igl
import numpy as np
import pytest
import scipy.sparse as sp

from qcore import operators as ops
from qcore import synthetic as syn


def _edges(F):
    e = np.sort(F[:, [1, 2, 2, 0, 0, 1]].reshape(-1, 2), axis=1)
    return np.unique(e, axis=0, return_counts=True)


def _assert_manifold_oriented(F):
    _, counts = _edges(F)
    assert set(np.unique(counts)) <= {1, 2}, "an edge is in more than two faces"
    directed = F[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2)
    _, dcounts = np.unique(directed, axis=0, return_counts=True)
    assert dcounts.max() == 1, "orientation is inconsistent"


def _euler(n_vertices, F):
    edges, _ = _edges(F)
    return n_vertices - len(edges) + len(F)


@pytest.fixture(scope="module")
def flat_grid():
    V, F = syn.grid(10, 8)
    return V[0], F


@pytest.fixture(scope="module")
def capsule():
    V, F = syn.tube(12, 9, radius=0.5, length=3.0, caps=True)
    return V[0], F


# ---------------------------------------------------------------------------------------------
# areas and masses


def test_triangle_areas_single_and_sequence(capsule):
    V, F = capsule
    a = ops.triangle_areas(V, F)
    np.testing.assert_allclose(a, igl.doublearea(V, F) / 2, rtol=1e-12)
    seq = np.stack([V, 2 * V, 3 * V])
    A = ops.triangle_areas(seq, F)
    assert A.shape == (3, len(F))
    np.testing.assert_allclose(A, a[None] * np.array([1, 4, 9])[:, None], rtol=1e-12)


def test_median_area_frame_picks_median_total_area(capsule):
    V, F = capsule
    scales = np.array([1.0, 3.0, 0.5, 2.0, 1.5])  # totals ordered 0.5, 1, 1.5, 2, 3 -> median 1.5
    assert ops.median_area_frame(scales[:, None, None] * V[None], F) == 4
    assert ops.median_area_frame(scales[:4, None, None] * V[None], F) == 0  # lower median (1 of 0.5,1,2,3)


@pytest.mark.parametrize("kind", ["barycentric", "voronoi"])
def test_mass_matrix_diagonal_positive_sums_to_area(capsule, kind):
    V, F = capsule
    M = ops.mass_matrix(V, F, kind=kind)
    assert sp.issparse(M) and M.shape == (len(V), len(V))
    assert (M - sp.diags(M.diagonal())).count_nonzero() == 0
    assert np.all(M.diagonal() > 0)
    assert M.sum() == pytest.approx(ops.triangle_areas(V, F).sum(), rel=1e-12)


def test_barycentric_mass_is_a_third_of_incident_area(capsule):
    V, F = capsule
    expected = np.zeros(len(V))
    np.add.at(expected, F.ravel(), np.repeat(ops.triangle_areas(V, F) / 3, 3))
    np.testing.assert_allclose(ops.vertex_masses(V, F), expected, rtol=1e-12)
    np.testing.assert_allclose(ops.mass_matrix(V, F).diagonal(), expected, rtol=1e-12)


@pytest.mark.parametrize(
    "V, F, message",
    [
        (np.zeros((3, 3)), np.array([[0, 1, 3]]), "outside 0..2"),
        (np.zeros((3, 3)), np.array([[0, -1, 2]]), "outside 0..2"),
        (np.zeros((3, 2)), np.array([[0, 1, 2]]), r"shape \(n, 3\)"),
        (np.zeros((3, 3)), np.array([0, 1, 2]), r"shape \(m, 3\)"),
        (np.array([[0, 0, 0], [1, 0, np.nan], [0, 1, 0.0]]), np.array([[0, 1, 2]]), "vertex 1"),
        (np.zeros((3, 3)), np.array([[0.5, 1, 2]]), "integer"),
    ],
)
def test_mass_matrix_rejects_bad_input(V, F, message):
    with pytest.raises(ValueError, match=message):
        ops.mass_matrix(V, F)


def test_mass_matrix_is_n_by_n_with_unused_vertices(flat_grid):
    V, F = flat_grid
    V2 = np.vstack([V, [[5.0, 5.0, 5.0]]])  # a trailing vertex in no face
    M = ops.mass_matrix(V2, F)
    assert M.shape == (len(V2), len(V2)) and M.diagonal()[-1] == 0
    assert ops.cotangent_laplacian(V2, F).shape == (len(V2), len(V2))


def test_mass_matrix_rejects_unknown_kind(capsule):
    with pytest.raises(ValueError, match="kind"):
        ops.mass_matrix(*capsule, kind="full")


# ---------------------------------------------------------------------------------------------
# cotangent Laplacian (5.13)


def test_laplacian_is_psd_symmetric_zero_row_sums(capsule):
    V, F = capsule
    L = ops.cotangent_laplacian(V, F)
    assert abs(L - L.T).max() < 1e-12
    np.testing.assert_allclose(np.asarray(L.sum(axis=1)).ravel(), 0, atol=1e-12)
    assert np.all(L.diagonal() > 0)
    ev = np.linalg.eigvalsh(L.toarray())
    assert ev.min() > -1e-10 * ev.max()
    assert abs(ev[0]) < 1e-10 * ev.max()  # one constant null vector (connected mesh)
    assert ev[1] > 1e-8
    # the sign convention: (5.13) is minus libigl's (negative semi-definite) cotmatrix
    assert abs(L + igl.cotmatrix(V, F)).max() < 1e-12


def test_laplacian_off_diagonal_is_minus_half_cot_sum():
    V, F = syn.grid(6, 6)  # square cells: right isosceles triangles
    V = V[0]
    L = ops.cotangent_laplacian(V, F)
    cot45, cot90 = 1.0, 0.0
    a, b = 3 * 7 + 2, 4 * 7 + 2  # vertices (3, 2) and (4, 2): an interior axis edge, two 45 deg
    assert L[a, b] == pytest.approx(-0.5 * (cot45 + cot45))
    diag = F[0][[0, 2]]  # the diagonal of cell (0, 0), opposite two right angles
    assert abs(V[diag[0]] - V[diag[1]])[:2].min() > 0 and L[diag[0], diag[1]] == pytest.approx(-cot90, abs=1e-12)
    assert L[a, a] == pytest.approx(-(L[a].sum() - L[a, a]))


def test_laplacian_linear_precision_on_flat_grid(flat_grid):
    V, F = flat_grid
    L = ops.cotangent_laplacian(V, F)
    g = np.array([0.7, -1.3, 0.0])
    u = V @ g + 0.25
    interior = (np.abs(V[:, 0]) < 1 - 1e-9) & (np.abs(V[:, 1]) < 1 - 1e-9)
    Lu = L @ u
    np.testing.assert_allclose(Lu[interior], 0, atol=1e-12)
    # the quadratic form on interior-supported test functions vanishes: v^T L u = 0
    v = np.random.default_rng(0).standard_normal(len(V)) * interior
    assert abs(v @ Lu) < 1e-11
    # and u^T L u is the Dirichlet energy |g|^2 * area
    assert u @ Lu == pytest.approx(g @ g * ops.triangle_areas(V, F).sum(), rel=1e-12)


def test_laplacian_rejects_degenerate_faces():
    V = np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0], [0, 1, 0.0]])
    with pytest.raises(ValueError, match="zero area"):
        ops.cotangent_laplacian(V, np.array([[0, 1, 2], [0, 1, 3]]))
    with pytest.raises(ValueError, match="repeats a vertex"):
        ops.cotangent_laplacian(V, np.array([[0, 1, 1], [0, 1, 3]]))


def test_interleave_xyz_acts_per_coordinate(capsule):
    V, F = capsule
    L = ops.cotangent_laplacian(V, F)
    L3 = ops.interleave_xyz(L)
    assert L3.shape == (3 * len(V), 3 * len(V))
    np.testing.assert_allclose(L3 @ V.ravel(), (L @ V).ravel(), atol=1e-12)


# ---------------------------------------------------------------------------------------------
# heat geodesics


def _igl_heat(V, F, sources):
    data = igl.HeatGeodesicsData()
    igl.heat_geodesics_precompute(V, F, data)
    return np.stack([igl.heat_geodesics_solve(data, np.array([s], dtype=np.int64)) for s in sources])


@pytest.mark.parametrize("mesh", ["flat_grid", "capsule"])
def test_heat_geodesics_match_libigl(mesh, request):
    # Same discretization as libigl (voronoi mass, t = mean edge length^2, Neumann/Dirichlet
    # average on boundaries, same gradient and divergence), so the two differ only by the
    # factorizations' rounding: ~1e-13 relative in practice; 1e-9 of the diameter leaves margin.
    V, F = request.getfixturevalue(mesh)
    sources = np.array([0, len(V) // 3, len(V) // 2, len(V) - 1])
    D = ops.HeatGeodesics(V, F).distances(sources)
    ref = np.maximum(_igl_heat(V, F, sources), 0.0)
    assert D.shape == (len(sources), len(V))
    np.testing.assert_allclose(D, ref, atol=1e-9 * ref.max())


def test_heat_geodesics_close_to_euclidean_on_flat_grid():
    V, F = syn.grid(40, 40)
    V = V[0]
    sources = np.array([0, 20 * 41 + 20, 5 * 41 + 30, len(V) - 1])  # corner, centre, off-centre
    D = ops.HeatGeodesics(V, F).distances(sources)
    E = np.linalg.norm(V[None] - V[sources][:, None], axis=2)
    far = E > 0.2  # beyond four edge lengths from the source
    rel = np.abs(D - E)[far] / E[far]
    # the heat method with t = h^2 is first-order accurate: ~1.5% mean error here
    assert rel.mean() < 0.03
    assert np.abs(D - E).max() < 0.06 * E.max()


def test_heat_geodesics_nonnegative_zero_at_source_and_batched(capsule):
    V, F = capsule
    H = ops.HeatGeodesics(V, F, mass="barycentric")
    sources = np.array([5, 17, 40, 5])
    D = H.distances(sources)
    assert np.all(D >= 0) and np.all(np.isfinite(D))
    np.testing.assert_array_equal(D[np.arange(4), sources], 0.0)
    # batched solves equal one-at-a-time solves; the factorizations are reused
    for k, s in enumerate(sources):
        np.testing.assert_allclose(H.distances([s])[0], D[k], atol=1e-12)
    # the two poles of the capsule are about (half circumference of the cap + length) apart
    poles = len(V) - 2, len(V) - 1
    assert H.distances([poles[0]])[0, poles[1]] == pytest.approx(3.0 + np.pi * 0.5, rel=0.05)


def test_heat_geodesics_other_component_is_inf():
    V1, F1 = syn.grid(4, 4)
    V = np.concatenate([V1[0], V1[0] + [5.0, 0, 0]])
    F = np.concatenate([F1, F1 + len(V1[0])])
    D = ops.HeatGeodesics(V, F).distances([0, len(V) - 1])
    n1 = len(V1[0])
    assert np.all(np.isinf(D[0, n1:])) and np.all(np.isfinite(D[0, :n1]))
    assert np.all(np.isinf(D[1, :n1])) and np.all(np.isfinite(D[1, n1:]))


def test_heat_geodesics_rejects_bad_sources(capsule):
    H = ops.HeatGeodesics(*capsule)
    with pytest.raises(ValueError, match="not a vertex index"):
        H.distances([0, len(capsule[0])])
    with pytest.raises(ValueError, match="integer"):
        H.distances([0.5])
    with pytest.raises(ValueError, match="1-D"):
        H.distances([[0, 1]])


# ---------------------------------------------------------------------------------------------
# red-green refinement


def _boundary_length(P, F):
    edges, counts = _edges(F)
    b = edges[counts == 1]
    return np.linalg.norm(P[b[:, 0]] - P[b[:, 1]], axis=1).sum()


def test_refine_region_single_level_no_hanging_vertices(flat_grid):
    V, F = flat_grid
    mask = V[F].mean(axis=1)[:, 0] < 0
    S, Fn = ops.refine_region(V, F, mask)
    n = len(V)
    assert sp.issparse(S) and S.shape[1] == n and Fn.dtype == np.int64
    assert abs(S[:n] - sp.identity(n)).max() == 0  # original vertices keep their indices
    P = S @ V
    _assert_manifold_oriented(Fn)
    # every new vertex is the midpoint of an edge (a, b) that no longer exists: all faces that
    # had (a, b) were split at it
    new_edges, _ = _edges(Fn)
    edge_set = set(map(tuple, new_edges))
    S = S.tocsr()
    for row in range(n, S.shape[0]):
        cols = S.indices[S.indptr[row] : S.indptr[row + 1]]
        vals = S.data[S.indptr[row] : S.indptr[row + 1]]
        assert len(cols) == 2 and np.allclose(vals, 0.5)
        assert tuple(sorted(cols)) not in edge_set
    # planar: area preserved exactly, no flipped triangles, boundary unchanged, same topology
    assert ops.triangle_areas(P, Fn).sum() == pytest.approx(ops.triangle_areas(V, F).sum(), rel=1e-13)
    signed = np.cross(P[Fn[:, 1]] - P[Fn[:, 0]], P[Fn[:, 2]] - P[Fn[:, 0]])[:, 2]
    assert signed.min() > 0
    assert _boundary_length(P, Fn) == pytest.approx(_boundary_length(V, F), rel=1e-13)
    assert _euler(len(P), Fn) == _euler(n, F)
    # only the chosen side (the cut x = 0 is a grid line) gets new vertices
    assert len(P) > n and np.all(P[n:, 0] <= 1e-12)


@pytest.mark.parametrize("levels", [1, 2, 3])
def test_refine_region_closed_mesh_stays_closed(capsule, levels):
    V, F = capsule
    mask = np.random.default_rng(levels).random(len(F)) < 0.25  # ragged region: forces promotions
    S, Fn = ops.refine_region(V, F, mask, levels=levels)
    P = S @ V
    _, counts = _edges(Fn)
    assert np.all(counts == 2)  # closed, so any hanging vertex would leave a boundary edge
    _assert_manifold_oriented(Fn)
    assert _euler(len(P), Fn) == 2
    np.testing.assert_allclose(np.asarray(S.sum(axis=1)).ravel(), 1.0)  # affine combinations
    assert len(P) > len(V) and np.all(ops.triangle_areas(P, Fn) > 0)


@pytest.mark.parametrize("levels", [2, 3])
def test_refine_half_multilevel_planar(flat_grid, levels):
    V, F = flat_grid
    seq = np.stack([V, V * [2.0, 1.0, 1.0]])  # two frames, same topology
    out, Fn = ops.refine_half(seq, F, axis=0, side="negative", levels=levels)
    assert out.shape[0] == 2 and out.shape[2] == 3
    np.testing.assert_array_equal(out[:, : len(V)], seq)
    for P, P0 in zip(out, seq):
        assert ops.triangle_areas(P, Fn).sum() == pytest.approx(ops.triangle_areas(P0, F).sum(), rel=1e-12)
        assert _boundary_length(P, Fn) == pytest.approx(_boundary_length(P0, F), rel=1e-12)
    _assert_manifold_oriented(Fn)
    assert _euler(out.shape[1], Fn) == _euler(len(V), F)
    # deeper levels grade into one ring of cells across the cut (cell width 0.2), no further
    new = out[0, len(V) :]
    assert np.all(new[:, 0] <= 0.2 + 1e-12)
    assert (new[:, 0] < 0).sum() > 10 * (new[:, 0] > 0).sum()


def test_refine_half_positive_side_and_sequence_consistency():
    V, F = syn.two_sided_strip(3, nx=8, ny=2, seed=0)
    out, Fn = ops.refine_half(V, F, side="positive")
    n = V.shape[1]
    assert out.shape[0] == 3 and np.all(V[0, :, 0][np.unique(F)] <= 1)
    assert np.all(out[0, n:, 0] >= -1e-12)
    S, Fn2 = ops.refine_region(V[0], F, V[0][F].mean(axis=1)[:, 0] > 0)
    np.testing.assert_array_equal(Fn, Fn2)
    np.testing.assert_allclose(out, np.stack([S @ v for v in V]), atol=1e-14)


def test_refine_region_accepts_indices_and_rejects_bad_masks(flat_grid):
    V, F = flat_grid
    S1, F1 = ops.refine_region(V, F, np.array([0, 5]))
    mask = np.zeros(len(F), dtype=bool)
    mask[[0, 5]] = True
    S2, F2 = ops.refine_region(V, F, mask)
    np.testing.assert_array_equal(F1, F2)
    S0, F0 = ops.refine_region(V, F, mask, levels=0)
    np.testing.assert_array_equal(F0, F)
    with pytest.raises(ValueError, match="one per face"):
        ops.refine_region(V, F, mask[:-1])
    with pytest.raises(ValueError, match="not a face index"):
        ops.refine_region(V, F, np.array([len(F)]))
    with pytest.raises(ValueError, match="levels"):
        ops.refine_region(V, F, mask, levels=-1)
