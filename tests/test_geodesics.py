"""Heat-method geodesics against exact distances, over the range the support maps (5.5) use.

The sparse methods build ``HeatGeodesics(rest, faces, reach=d_max)`` on the rest shape scaled into
the [-0.5, 0.5] box (section 5.6), and Λ of (5.5) only reads the distances up to d_max: those
must be accurate, and no vertex far beyond d_max may come out inside it (its support map would
reach it).  Checked on shapes whose distances are known analytically (always) and against
libigl's exact geodesics (``igl.exact_geodesic``, Mitchell-Mount-Papadimitriou) on the real
sequences (when ``../shared/datasets`` is present; always under CI=true).
"""

from __future__ import annotations

import igl
import numpy as np
import pytest
import trimesh

from conftest import datasets_dir, require
from qcore import operators as ops
from qcore import synthetic as syn

#: (d_min, d_max): the sparse methods' defaults, and the benchmark's (the reference's)
RANGES = [(0.2, 0.6), (0.1, 0.7)]


def errors(D, E, d_min, d_max):
    """``(median |relative error|, worst band bias, far share)`` of heat distances D against exact
    ones E (both (K, n)): the median of |D - E| / E over the vertices with E in [d_min, d_max];
    the largest |median of (D - E) / E| over the deciles of E within that range; and the share
    of the vertices with E > 1.1 d_max that D puts inside d_max."""
    inside = (E >= d_min) & (E <= d_max)
    rel, e = (D[inside] - E[inside]) / E[inside], E[inside]
    edges = np.quantile(e, np.linspace(0.0, 1.0, 11))
    band = np.clip(np.searchsorted(edges, e, side="right") - 1, 0, 9)
    bias = max(abs(float(np.median(rel[band == b]))) for b in range(10))
    far = E > 1.1 * d_max
    return float(np.median(np.abs(rel))), bias, float(np.mean(D[far] < d_max)) if far.any() else 0.0


def check(D, E, d_min, d_max, what):
    median, bias, far = errors(D, E, d_min, d_max)
    assert median <= 0.05, f"{what}: median relative error {median:.1%} in [{d_min}, {d_max}]"
    assert bias <= 0.10, f"{what}: a decile of the exact distance in [{d_min}, {d_max}] is biased by {bias:.1%}"
    assert far == 0.0, f"{what}: {far:.1%} of the vertices beyond 1.1 d_max = {1.1 * d_max:g} come out inside d_max"


# ---------------------------------------------------------------------------------------------
# shapes with known distances


@pytest.mark.parametrize("d_min, d_max", RANGES)
def test_flat_square_distances_are_euclidean(d_min, d_max):
    """A flat unit square (boundary: the Neumann/Dirichlet average): geodesic = Euclidean."""
    V, F = syn.grid(60, 60, (-0.5, 0.5), (-0.5, 0.5))
    V = V[0]
    sources = np.array([0, 30 * 61 + 30, 12 * 61 + 47])  # corner, centre, off-centre
    D = ops.HeatGeodesics(V, F, reach=d_max).distances(sources)
    E = np.linalg.norm(V[None] - V[sources][:, None], axis=2)
    check(D, E, d_min, d_max, "flat square")


@pytest.mark.parametrize("d_min, d_max", RANGES)
def test_sphere_distances_are_great_circle_arcs(d_min, d_max):
    """A sphere of radius 0.5 (the box's scale, closed, curved): geodesic = 0.5 arccos(p . q)."""
    sphere = trimesh.creation.icosphere(subdivisions=4, radius=0.5)
    V, F = np.asarray(sphere.vertices, dtype=float), np.asarray(sphere.faces, dtype=np.int64)
    sources = np.array([0, 11, 500, len(V) - 1])
    P = V / np.linalg.norm(V, axis=1, keepdims=True)
    E = 0.5 * np.arccos(np.clip(P[sources] @ P.T, -1.0, 1.0))
    D = ops.HeatGeodesics(V, F, reach=d_max).distances(sources)
    check(D, E, d_min, d_max, "sphere")


def test_heat_time_from_the_reach():
    """t = max(6 h^2, (reach / ln 1e10)^2); a reach beyond the mesh is cut to a bound of its
    diameter; t and reach are exclusive; without either, libigl's t = h^2."""
    V, F = syn.grid(100, 100, (-0.5, 0.5), (-0.5, 0.5))
    V = V[0]
    h = igl.avg_edge_length(V, F)
    assert ops.HeatGeodesics(V, F).t == pytest.approx(h**2)
    assert ops.HeatGeodesics(V, F, reach=0.05).t == pytest.approx(ops.HEAT_TIME_FLOOR * h**2)
    assert ops.HeatGeodesics(V, F, reach=0.7).t == pytest.approx((0.7 / np.log(1e10)) ** 2)
    # cut to twice the longest edge path from a vertex: at least the diameter sqrt(2), at most 2 * 2
    cut = np.sqrt(ops.HeatGeodesics(V, F, reach=1e300).t) * np.log(1e10)
    assert np.sqrt(2.0) <= cut <= 4.0
    with pytest.raises(ValueError, match="not both"):
        ops.HeatGeodesics(V, F, t=0.1, reach=0.5)
    for bad in (0.0, -1.0, np.inf, np.nan):
        with pytest.raises(ValueError, match="reach"):
            ops.HeatGeodesics(V, F, reach=bad)


def test_other_pieces_are_infinitely_far_at_any_heat_time():
    """Two separate squares: from a source on one, the other is at distance inf (its Poisson
    solve is pinned on its own, so its finite numbers would mean nothing) -- with the default t
    and with t chosen for a reach that spans both pieces."""
    V1, F1 = syn.grid(6, 6)
    n1 = V1.shape[1]
    V = np.concatenate([V1[0], V1[0] + [3.0, 0.0, 0.0]])
    F = np.concatenate([F1, F1 + n1])
    for kwargs in ({}, {"reach": 10.0}):
        D = ops.HeatGeodesics(V, F, **kwargs).distances([0, n1 + 5])
        assert np.all(np.isinf(D[0, n1:])) and np.all(np.isfinite(D[0, :n1]))
        assert np.all(np.isinf(D[1, :n1])) and np.all(np.isfinite(D[1, n1:]))


# ---------------------------------------------------------------------------------------------
# the real sequences against exact geodesics


def box_scaled_rest(vertices: np.ndarray) -> np.ndarray:
    """The first frame as the sparse methods measure it (section 5.6, ``SPLOCS.fit``): centred on
    its box and divided by the largest extent of any frame's box."""
    rest = vertices[0].astype(float)
    extent = float((vertices.max(axis=1) - vertices.min(axis=1)).max())
    return (rest - (rest.min(axis=0) + rest.max(axis=0)) / 2) / extent


@pytest.fixture(scope="module", params=["horse-gallop", "pcow"])
def exact(request):
    """(name, rest shape, faces, sources, exact distances (K, n)) of a real sequence, four sources."""
    path = datasets_dir() / f"{request.param}.npz"
    require(path.exists(), f"dataset {path} is absent (set QSHAPE_DATASETS)")
    with np.load(path) as data:
        V, F = box_scaled_rest(data["vertices"]), data["faces"].astype(np.int64)
    sources = np.random.default_rng(0).choice(len(V), 4, replace=False)
    E = np.stack([igl.exact_geodesic(V, F, np.array([s]), VT=np.arange(len(V))) for s in sources])
    return request.param, V, F, sources, E


@pytest.mark.parametrize("d_min, d_max", RANGES)
def test_support_map_distances_match_exact_geodesics(exact, d_min, d_max):
    name, V, F, sources, E = exact
    D = ops.HeatGeodesics(V, F, reach=d_max).distances(sources)
    check(D, E, d_min, d_max, name)
