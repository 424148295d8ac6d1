"""qcore.shape_space: the persisted shape space against the estimators, for all eight methods."""

from __future__ import annotations

import json
import zipfile

import numpy as np
import pytest

from qcore.evaluation import error_curve
from qcore.methods import QUATERNION_METHODS, SPARSE_METHODS, make_estimator
from qcore.metrics import e_rms
from qcore.shape_space import Encoding, ShapeSpace
from shape_cases import ALL_METHODS, fitted, max_abs, reference

TIGHT = 1e-10  # relative: the same arithmetic as the estimator, up to rounding


def space_of(method: str) -> ShapeSpace:
    model, _, faces = fitted(method)
    return ShapeSpace.from_model(method, model, faces=faces)


def scale(a) -> float:
    return max(1.0, float(np.abs(a).max()))


@pytest.mark.parametrize("method", ALL_METHODS)
def test_save_load_round_trip(method, tmp_path):
    space = space_of(method)
    path = tmp_path / "model.npz"
    space.save(path)
    with np.load(path, allow_pickle=False) as data:  # no pickles anywhere
        kinds = {k: data[k].dtype.kind for k in data.files}
    assert all(kind in "fiubU" for kind in kinds.values()), kinds
    assert all(np.load(path)[k].dtype == np.float64 for k, kind in kinds.items() if kind == "f")
    loaded = ShapeSpace.load(path)
    assert loaded.method == method and loaded.quaternion == (method in QUATERNION_METHODS)
    assert loaded.n_vertices == space.n_vertices and loaded.n_components == space.n_components
    np.testing.assert_array_equal(loaded.components, space.components)
    np.testing.assert_array_equal(loaded.faces, space.faces)
    assert loaded.params == space.params
    for name in ("center", "masses", "mean", "rest_shape", "scale", "offset", "std", "eigenvalues", "e_sparsity"):
        a, b = getattr(loaded, name), getattr(space, name)
        assert (a is None) == (b is None), name
        if a is not None:
            np.testing.assert_array_equal(a, b)
    v = fitted(method)[1]
    np.testing.assert_array_equal(loaded.encode(v).weights, space.encode(v).weights)


@pytest.mark.parametrize("method", ALL_METHODS)
def test_encode_matches_transform(method):
    model, v, _ = fitted(method)
    space = space_of(method)
    enc = space.encode(v)
    assert isinstance(enc, Encoding)
    expected = model.transform(v)
    assert enc.weights.shape == expected.shape
    assert max_abs(enc.weights, expected) <= TIGHT * scale(expected)
    if method in SPARSE_METHODS:
        assert enc.centroids is None
    else:
        np.testing.assert_allclose(enc.centroids, model.frame_centroids(v), rtol=0, atol=1e-13)
    # new frames too (not the training ones): a perturbed copy
    w = np.random.default_rng(1).normal(scale=1e-2, size=v.shape) + v
    assert max_abs(space.encode(w).weights, model.transform(w)) <= TIGHT * scale(expected)


@pytest.mark.parametrize("method", ALL_METHODS)
def test_decode_matches_inverse_transform(method):
    weights, centroids, expected = reference(method)
    space = space_of(method)
    got = space.decode(weights, centroids)
    assert got.shape == expected.shape
    assert max_abs(got, expected) <= TIGHT * scale(expected)
    if method not in SPARSE_METHODS:  # centred frames without centroids
        model = fitted(method)[0]
        assert max_abs(space.decode(weights), model.inverse_transform(weights)) <= TIGHT * scale(expected)


@pytest.mark.parametrize("method", ALL_METHODS)
def test_e_rms_is_that_of_the_error_curve(method):
    """encode's E_RMS (6.1) equals the last point of the training error curve (K components)."""
    model, v, _ = fitted(method)
    enc = space_of(method).encode(v)
    assert enc.e_rms == pytest.approx(error_curve(model, v)[-1], rel=1e-9, abs=1e-15)
    assert enc.e_rms == pytest.approx(e_rms(v, space_of(method).decode(enc.weights, enc.centroids)), rel=1e-12)


def test_mass_weighted_space_matches_the_estimator(tmp_path):
    from shape_cases import tube

    v, f = tube()
    for method in ("pca", "qpca"):
        model = make_estimator(method, 3, {"mass": "median", "center": "mass", "subtract_mean": True}).fit(v, f)
        space = ShapeSpace.from_model(method, model, faces=f)
        space.save(tmp_path / "m.npz")
        space = ShapeSpace.load(tmp_path / "m.npz")
        assert space.masses is not None and space.mean is not None and space.center == "mass"
        enc = space.encode(v)
        np.testing.assert_allclose(enc.weights, model.transform(v), rtol=0, atol=1e-10 * scale(enc.weights))
        rec = model.inverse_transform(enc.weights, model.frame_centroids(v))
        np.testing.assert_allclose(space.decode(enc.weights, enc.centroids), rec, rtol=0, atol=1e-10)
        assert enc.e_rms == pytest.approx(error_curve(model, v)[-1], rel=1e-9)


def test_compression_counts_both_costs():
    pca, qpca, qs = space_of("pca"), space_of("qpca"), space_of("qsplocs")
    n, f = qpca.n_vertices, 12
    c = qpca.compression(f)
    K = qpca.n_components
    assert c["raw_bytes"] == f * n * 3 * 4
    assert c["basis"]["basis_floats"] == 4 * n * K  # the quaternion basis: 4n floats per component
    assert c["gltf"]["target_floats"] == 12 * n * K  # four targets of 3n floats each
    assert c["gltf"]["morph_targets"] == 4 * K and c["gltf"]["weights_floats"] == 4 * K * f
    assert c["basis"]["ratio"] == pytest.approx(c["raw_bytes"] / c["basis"]["bytes"])
    assert c["gltf"]["bytes"] > c["basis"]["bytes"]
    p = pca.compression(f)
    assert p["basis"]["basis_floats"] == p["gltf"]["target_floats"] == 3 * n * pca.n_components
    s = qs.compression(f)
    assert 0 < s["gltf"]["sparse_bytes"] < s["gltf"]["bytes"]
    assert s["gltf"]["moved_vertices"] == qs.support_sizes().tolist()
    json.dumps(c), json.dumps(s)
    with pytest.raises(ValueError, match="n_frames"):
        qpca.compression(0)


# ------------------------------------------------------------------------------------ errors


@pytest.mark.parametrize("method", ["pca", "qpca", "splocs", "qsplocs"])
def test_bad_frames_and_weights_are_refused(method):
    space = space_of(method)
    _, v, _ = fitted(method)
    with pytest.raises(ValueError, match="vertex count mismatch"):
        space.encode(v[:, :-1])
    with pytest.raises(ValueError, match=r"shape \(frames, n, 3\)"):
        space.encode(v[0])
    bad = v.copy()
    bad[3, 5, 1] = np.nan
    with pytest.raises(ValueError, match="non-finite.*frame 3"):
        space.encode(bad)
    weights, centroids, _ = reference(method)
    with pytest.raises(ValueError, match="weight shape"):
        space.decode(weights[:, :-1])
    with pytest.raises(ValueError, match="weight shape"):
        space.decode(weights[..., 0] if method in QUATERNION_METHODS else weights[..., None])
    w = np.array(weights, dtype=float)
    w[2].flat[0] = np.inf
    with pytest.raises(ValueError, match="non-finite.*frame 2"):
        space.decode(w)
    if method in SPARSE_METHODS:
        with pytest.raises(ValueError, match="takes no centroids"):
            space.decode(weights, np.zeros((len(weights), 3)))
    else:
        with pytest.raises(ValueError, match="centroids must have shape"):
            space.decode(weights, centroids[:-1])
        c = centroids.copy()
        c[0, 0] = np.nan
        with pytest.raises(ValueError, match="centroids contains non-finite"):
            space.decode(weights, c)


def test_from_model_checks_the_method_and_the_model():
    model = fitted("splocs")[0]
    with pytest.raises(ValueError, match="unknown method"):
        ShapeSpace.from_model("kpca", model)
    with pytest.raises(ValueError, match="needs a fitted QSPLOCS"):
        ShapeSpace.from_model("qsplocs", model)
    with pytest.raises(ValueError, match="are not those of splocs_lap"):
        ShapeSpace.from_model("splocs_lap", model)
    with pytest.raises(ValueError, match="not fitted"):
        ShapeSpace.from_model("pca", make_estimator("pca", 2))


def test_load_refuses_bad_files(tmp_path):
    space = space_of("qpca")
    arrays = space.to_arrays()

    def write(name, **changes):
        data = {**arrays, **changes}
        data = {k: v for k, v in data.items() if v is not None}
        path = tmp_path / name
        np.savez(path, **data)
        return path

    (tmp_path / "junk.npz").write_bytes(b"not a zip")
    with pytest.raises(ValueError, match="not a shape space"):
        ShapeSpace.load(tmp_path / "junk.npz")
    with pytest.raises(ValueError, match="missing components"):
        ShapeSpace.load(write("a.npz", components=None))
    with pytest.raises(ValueError, match="unknown method"):
        ShapeSpace.load(write("b.npz", method=np.array("kpca")))
    with pytest.raises(ValueError, match="quaternion flag"):
        ShapeSpace.load(write("c.npz", quaternion=np.array(False)))
    with pytest.raises(ValueError, match="n_vertices"):
        ShapeSpace.load(write("d.npz", n_vertices=np.array(7)))
    bad = arrays["components"].copy()
    bad[0, 0, 0] = np.nan
    with pytest.raises(ValueError, match="components contains non-finite"):
        ShapeSpace.load(write("e.npz", components=bad))
    with pytest.raises(ValueError, match="version"):
        ShapeSpace.load(write("f.npz", version=np.array(99)))
    with pytest.raises(ValueError):  # an object array needs pickles: refused
        ShapeSpace.load(write("g.npz", params_json=np.array([{"a": 1}], dtype=object)))
    with zipfile.ZipFile(write("h.npz")) as z:
        assert "components.npy" in z.namelist()
    assert ShapeSpace.load(write("h.npz")).method == "qpca"


def test_frames_are_c_ordered_and_equal_the_quaternion_product():
    """quaternion_frames is Im(Σ_k u_k w_k) (4.18, right multiplication) of each frame, in C order
    (the files' measurements pass over it); shift_frames adds each frame's own vector."""
    from qcore import projection
    from qcore.quaternion import QArray

    rng = np.random.default_rng(3)
    f, n, K = 5, 7, 3
    U, W = rng.standard_normal((n, K, 4)), rng.standard_normal((f, K, 4))
    frames = projection.quaternion_frames(W, QArray.from_array(U))
    assert frames.shape == (f, n, 3) and frames.flags.c_contiguous
    u, w = QArray.from_array(U), QArray.from_array(W)
    for t in range(f):
        for v in range(n):
            total = sum(((u[v, k:k + 1] * w[t, k:k + 1]).to_array()[0] for k in range(K)), np.zeros(4))
            assert np.allclose(frames[t, v], total[1:], atol=1e-12)
    c = rng.standard_normal((f, 3))
    assert np.array_equal(projection.shift_frames(frames.copy(), c), frames + c[:, None, :])


@pytest.mark.parametrize("method", ["pca", "qpca"])
@pytest.mark.parametrize("mean", [False, True])
def test_nested_decodes_are_each_truncations_decode_bit_for_bit(method, mean):
    """ShapeSpace.nested_decodes gives, for every K, exactly what the space truncated to K decodes
    (the rate-distortion table's files depend on the last bit), across the summation blocks."""
    from qcore.projection import FRAME_BLOCK

    rng = np.random.default_rng(5)
    v = rng.standard_normal((45, 60, 3))
    K = 2 * FRAME_BLOCK + 3
    model = make_estimator(method, K, {"subtract_mean": mean}).fit(v)
    space = ShapeSpace.from_model(method, model)
    seen = 0
    for k, frames in space.nested_decodes(model.weights_, model.centroids_):
        expected = space.truncated(k).decode(model.weights_[:, :k], model.centroids_)
        assert np.array_equal(frames, expected), k
        frames += 1.0  # what is yielded belongs to the caller
        seen += 1
    assert seen == K
