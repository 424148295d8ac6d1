"""Synthetic mesh sequences: shapes, validity, determinism and their planted structure."""

import numpy as np
import pytest

from qcore import operators as ops
from qcore import synthetic as syn


def _assert_valid_sequence(vertices, faces, frames=None):
    assert vertices.dtype == np.float64 and vertices.ndim == 3 and vertices.shape[2] == 3
    assert faces.dtype == np.int64 and faces.ndim == 2 and faces.shape[1] == 3
    if frames is not None:
        assert vertices.shape[0] == frames
    assert faces.min() >= 0 and faces.max() < vertices.shape[1]
    assert np.all(np.isfinite(vertices))
    assert np.all(ops.triangle_areas(vertices, faces) > 0)  # no frame degenerates a triangle
    e = np.sort(faces[:, [1, 2, 2, 0, 0, 1]].reshape(-1, 2), axis=1)
    _, counts = np.unique(e, axis=0, return_counts=True)
    assert set(np.unique(counts)) <= {1, 2}
    directed = faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2)
    assert np.unique(directed, axis=0).shape[0] == len(directed)  # consistently oriented
    return counts


def _signed_volume(V, F):
    return np.einsum("ij,ij->i", V[F[:, 0]], np.cross(V[F[:, 1]], V[F[:, 2]])).sum() / 6


def test_grid_and_open_tube():
    V, F = syn.grid(4, 3)
    counts = _assert_valid_sequence(V, F, frames=1)
    assert V.shape[1] == 20 and len(F) == 24 and (counts == 1).sum() == 2 * (4 + 3)
    V, F = syn.tube(10, 5, radius=0.5, length=2.0)
    counts = _assert_valid_sequence(V, F, frames=1)
    assert V.shape[1] == 50 and (counts == 1).sum() == 20  # two boundary loops of 10 edges
    np.testing.assert_allclose(np.linalg.norm(V[0, :, 1:], axis=1), 0.5)


def test_capped_tube_is_closed_and_outward():
    V, F = syn.tube(12, 6, radius=0.5, length=2.0, caps=True)
    counts = _assert_valid_sequence(V, F, frames=1)
    assert np.all(counts == 2) and V.shape[1] == 12 * 6 + 2
    assert _signed_volume(V[0], F) > 0.9 * np.pi * 0.25 * 2.0


@pytest.mark.parametrize(
    "make",
    [
        lambda seed: syn.articulated_tube(4, n_around=8, n_along=12, joints=2, seed=seed),
        lambda seed: syn.two_sided_strip(4, nx=8, ny=2, seed=seed),
        lambda seed: syn.planted_deformations(4, nx=10, ny=10, seed=seed)[:2],
        lambda seed: syn.rigid_copies(syn.tube(6, 4, caps=True)[0], syn.tube(6, 4, caps=True)[1], 4, seed=seed),
    ],
    ids=["articulated_tube", "two_sided_strip", "planted_deformations", "rigid_copies"],
)
def test_generators_are_valid_and_deterministic(make):
    V1, F1 = make(7)
    V2, F2 = make(7)
    V3, F3 = make(8)
    _assert_valid_sequence(V1, F1, frames=4)
    np.testing.assert_array_equal(V1, V2)
    np.testing.assert_array_equal(F1, F2)
    np.testing.assert_array_equal(F1, F3)  # topology does not depend on the seed
    assert not np.allclose(V1, V3)
    V4, _ = make(np.random.default_rng(7))
    np.testing.assert_array_equal(V1, V4)  # a Generator seeded alike gives the same sequence


def test_articulated_tube_bends_smoothly_and_root_stays():
    V, F = syn.articulated_tube(6, n_around=10, n_along=30, joints=2, seed=1)
    _assert_valid_sequence(V, F, frames=6)
    rest, _ = syn.articulated_tube(1, n_around=10, n_along=30, joints=0)
    root_ring = np.arange(10)
    assert np.abs(V[:, root_ring] - rest[0, root_ring]).max() < 1e-12  # root bone never moves
    tip = V[:, 29 * 10 : 30 * 10].mean(axis=1)
    assert np.ptp(tip, axis=0).max() > 0.5  # the tip moves a lot between frames
    # skinning keeps edge lengths close to the rest ones (no tearing)
    e = F[:, :2]
    rest_len = np.linalg.norm(rest[0, e[:, 0]] - rest[0, e[:, 1]], axis=1)
    ratio = np.linalg.norm(V[:, e[:, 0]] - V[:, e[:, 1]], axis=2) / rest_len
    assert 0.3 < ratio.min() and ratio.max() < 2.0


@pytest.mark.parametrize("n", [10, 11, 12, 37, 8431])
def test_articulated_tube_with_exact_vertex_count(n):
    V, F = syn.articulated_tube_with_n_vertices(n, 2, seed=0)
    counts = _assert_valid_sequence(V, F, frames=2)
    assert V.shape[1] == n
    assert np.all(counts == 2)  # closed
    assert _signed_volume(V[0], F) > 0
    assert len(np.unique(F)) == n  # every vertex is used


def test_articulated_tube_with_n_vertices_rejects_tiny_n():
    with pytest.raises(ValueError, match="n must be"):
        syn.articulated_tube_with_n_vertices(9, 2)


def test_rigid_copies_preserve_distances_and_handedness():
    V0, F = syn.tube(8, 5, caps=True)
    V, F2 = syn.rigid_copies(V0[0], F, copies=5, seed=3)
    _assert_valid_sequence(V, F2, frames=5)
    d0 = np.linalg.norm(V0[0][:, None] - V0[0][None], axis=2)
    vol0 = _signed_volume(V0[0], F)
    for Vk in V:
        np.testing.assert_allclose(np.linalg.norm(Vk[:, None] - Vk[None], axis=2), d0, atol=1e-12)
        assert _signed_volume(Vk, F) == pytest.approx(vol0, rel=1e-10)  # rotations, not reflections
    assert np.linalg.norm(V.mean(axis=1) - V0[0].mean(axis=0), axis=1).min() > 1e-3  # translated


def test_random_rotations_are_rotations():
    R = syn.random_rotations(50, seed=0)
    np.testing.assert_allclose(R @ R.transpose(0, 2, 1), np.broadcast_to(np.eye(3), R.shape), atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-12)


def test_two_sided_strip_sides_move_independently():
    V, F = syn.two_sided_strip(30, nx=10, ny=2, seed=2)
    rest = syn.grid(10, 2, y_range=(-0.15, 0.15))[0][0]
    np.testing.assert_allclose(V[:, :, 0], np.broadcast_to(rest[:, 0], V.shape[:2]))
    centre = np.abs(rest[:, 0]) < 1e-12
    np.testing.assert_allclose(V[:, centre], np.broadcast_to(rest[centre], V[:, centre].shape), atol=1e-12)
    tip_left = V[:, np.argmin(rest[:, 0] + 10 * rest[:, 1]), 2]  # the z of one vertex at x = -1
    tip_right = V[:, np.argmin(-rest[:, 0] + 10 * rest[:, 1]), 2]  # ... and its mirror at x = +1
    assert abs(np.corrcoef(tip_left, tip_right)[0, 1]) < 0.6
    assert tip_left.std() > 0.1 and tip_right.std() > 0.1
    # refining the left half adds vertices only there
    out, _ = ops.refine_half(V, F, axis=0, side="negative")
    assert np.all(out[0, V.shape[1] :, 0] <= 1e-12)


def test_planted_deformations_supports_and_weights():
    V, F, masks, w = syn.planted_deformations(8, regions=3, nx=20, ny=20, seed=4, return_weights=True)
    _assert_valid_sequence(V, F, frames=8)
    assert masks.shape == (3, V.shape[1]) and masks.dtype == bool
    assert masks.sum(axis=0).max() == 1  # pairwise disjoint supports
    assert np.all(masks.sum(axis=1) > 5)
    rest = V[0]
    np.testing.assert_allclose(rest[:, 2], 0)  # frame 0 is the flat rest grid
    disp = V - rest
    np.testing.assert_array_equal(disp[:, ~masks.any(axis=0)], 0)  # nothing moves outside supports
    assert w.shape == (8, 3) and np.all(w[0] == 0) and np.all(np.abs(w) <= 1)
    for r in range(3):
        peak = np.argmax(np.where(masks[r], -np.linalg.norm(rest[:, :2] - rest[masks[r], :2].mean(0), axis=1), -np.inf))
        # each region follows its own weight: displacement at its peak is proportional to w[:, r]
        z = disp[:, peak, 2]
        assert np.corrcoef(z[1:], w[1:, r])[0, 1] > 0.999
