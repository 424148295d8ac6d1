"""qcore.plots: the figures of a result.json (from the result alone), and components.png (from the
shape space and the training weights too)."""

from __future__ import annotations

import io
import json

import numpy as np
import pytest
from PIL import Image
from shape_cases import SPARSE_PARAMS, data

from qcore.io import MeshSequence
from qcore.mesh_render import MeshView
from qcore.methods import SPARSE_METHODS
from qcore.plots import (
    MODE_SIGMAS,
    component_shapes,
    plot_components,
    plot_convergence,
    plot_error_curves,
    plot_rate_distortion,
    plot_variance,
    write_plots,
)
from qcore.shape_space import ShapeSpace
from qcore.synthetic import grid, tube
from worker.pipeline import DecompositionSpec, dataset_name, decompose

PNG = b"\x89PNG\r\n\x1a\n"
METHODS = ("pca", "qpca", "qsplocs_combined", "splocs")


@pytest.fixture(scope="module")
def folders(tmp_path_factory):
    """The pipeline's output folders of pca, qpca (3 folds), qsplocs_combined and splocs (no folds)."""
    out = {}
    for method in METHODS:
        v, f = data(method)
        if method in SPARSE_METHODS:
            spec = DecompositionSpec(method, n_components=3, params=dict(SPARSE_PARAMS))
        else:
            spec = DecompositionSpec(method, n_components=4, folds=3)
        folder = tmp_path_factory.mktemp(method)
        decompose(MeshSequence(v, f), spec, folder, name=f"synthetic-{method}")
        out[method] = folder
    return out


@pytest.fixture(scope="module")
def results(folders):
    """result.json of each, read back from the file: a result alone."""
    return {m: json.loads((folder / "result.json").read_text()) for m, folder in folders.items()}


def space_and_weights(folder):
    return ShapeSpace.load(folder / "model.npz"), np.load(folder / "weights.npy")


def pixels(path) -> np.ndarray:
    return np.asarray(Image.open(io.BytesIO(path.read_bytes())).convert("RGB"), dtype=np.float64)


def is_png(path) -> bool:
    data = path.read_bytes()
    return len(data) > 1000 and data.startswith(PNG)


@pytest.mark.parametrize("method", ["pca", "qpca", "qsplocs_combined"])
def test_write_plots_writes_the_figures_that_apply(method, results, folders, tmp_path):
    paths = write_plots(results[method], tmp_path)
    names = sorted(p.name for p in paths)
    expected = sorted((["convergence.png"] if method in SPARSE_METHODS else ["variance.png"])
                      + ["error_curves.png", "rate_distortion.png"])
    assert names == expected
    assert sorted(p.name for p in tmp_path.iterdir()) == expected  # nothing else (no temporaries)
    assert all(is_png(p) for p in paths)
    # with the shape space and the weights: components.png too
    space, weights = space_and_weights(folders[method])
    paths = write_plots(results[method], tmp_path / "all", space=space, weights=weights)
    assert sorted(p.name for p in paths) == sorted(expected + ["components.png"])
    assert sorted(p.name for p in (tmp_path / "all").iterdir()) == sorted(expected + ["components.png"])


@pytest.mark.parametrize("method", METHODS)
def test_the_pipeline_writes_components_png(method, folders, results):
    path = folders[method] / "components.png"
    assert is_png(path)
    image = Image.open(path)
    assert image.format == "PNG" and 600 <= image.width <= 1600 and 300 <= image.height <= 4000, image.size
    rgb = pixels(path)
    assert rgb.std() > 20  # not blank
    # the heat colour map is there: clearly red-orange pixels (moved vertices), and plain grey ones
    red = (rgb[..., 0] - rgb[..., 2] > 80) & (rgb[..., 0] > 150)
    assert red.sum() > 200
    assert results[method]["dataset_name"] == f"synthetic-{method}"
    assert results[method]["timings"]["plots_seconds"] > 0


@pytest.mark.parametrize("method", ["pca", "qpca"])
def test_component_shapes_are_the_mean_moved_by_sigma_along_one_component(method, folders):
    """mean +- s σ_k U_k is the decoding of the mean weights with only entry k moved by +- s σ_k,
    σ_k the standard deviation of the training weights along k (not a square root of an eigenvalue)."""
    space, weights = space_and_weights(folders[method])
    w = weights.astype(np.float64)
    quaternion = method == "qpca"
    for k in range(space.n_components):
        for part in (range(4) if quaternion else [None]):
            shapes, sigma = component_shapes(space, weights, k, part)
            assert shapes.shape == (3, space.n_vertices, 3)
            column = w[:, k, part] if quaternion else w[:, k]
            assert sigma == pytest.approx(column.std(), rel=1e-6)
            mean = w.mean(axis=0)
            np.testing.assert_allclose(shapes[1], space.decode(mean[None])[0], atol=1e-9)
            step = np.zeros_like(mean)
            step[(k, part) if quaternion else k] = MODE_SIGMAS * sigma
            zero = space.decode(np.zeros_like(mean)[None])[0]
            moved = space.decode(step[None])[0] - zero  # the decoding is linear (plus a fixed mean frame)
            np.testing.assert_allclose(shapes[2] - shapes[1], moved, atol=1e-9)
            np.testing.assert_allclose(shapes[0] - shapes[1], -moved, atol=1e-9)
            if not quaternion:  # pca: s σ_k U_k itself
                np.testing.assert_allclose(moved, MODE_SIGMAS * sigma * space.components[k], atol=1e-9)
            elif part == 0:  # qpca, real part of the weight: s σ Im(U_k)
                np.testing.assert_allclose(moved, MODE_SIGMAS * sigma * space.components[k][:, 1:], atol=1e-9)
            if sigma > 1e-6:
                assert np.abs(shapes[2] - shapes[1]).max() > 1e-6


@pytest.mark.parametrize("method", ["pca", "qpca"])
def test_the_sigma_panels_differ_from_the_mean_panel(method, folders):
    """Drawn like components.png: the +-2σ pictures of a component are not the mean's picture."""
    space, weights = space_and_weights(folders[method])
    shapes, _ = component_shapes(space, weights, 1, 3 if method == "qpca" else None)
    view = MeshView(shapes[1], space.faces)
    bounds = view.bounds(shapes)
    images = [view.raster(s, size=(2.0, 1.5), bounds=bounds, dpi=100).astype(np.float64) for s in shapes]
    assert images[1][..., 3].sum() > 0.02 * 255 * images[1][..., 3].size  # the mesh covers the panel
    for moved in (images[0], images[2]):
        assert np.abs(moved - images[1]).mean() > 1.0
    assert np.abs(images[0] - images[2]).mean() > 1.0


def test_components_need_a_matching_shape_space(results, folders, tmp_path):
    space, weights = space_and_weights(folders["pca"])
    with pytest.raises(ValueError, match="the result is of qpca, the shape space of pca"):
        plot_components(results["qpca"], space, weights, tmp_path / "c.png")
    with pytest.raises(ValueError, match="weight shape"):
        plot_components(results["pca"], space, weights[:, :2], tmp_path / "c.png")
    sparse, sparse_weights = space_and_weights(folders["splocs"])
    with pytest.raises(ValueError, match="sparse components are heat maps"):
        component_shapes(sparse, sparse_weights, 0)
    assert not list(tmp_path.iterdir())


def test_mesh_view_frames_the_largest_extent_horizontally():
    v, f = grid(8, 4, x_range=(-4.0, 4.0), y_range=(-1.0, 1.0))  # long along x, flat
    v = v[0]
    view = MeshView(v, f, azimuth=0.0, elevation=0.0)
    x0, x1, y0, y1 = view.bounds([v])
    assert x1 - x0 == pytest.approx(8.0) and y1 - y0 == pytest.approx(2.0)
    assert view.closed == 0  # an open grid: both sides drawn
    v, f = tube(n_around=12, n_along=6, caps=True)
    v = v[0]
    assert MeshView(v, f).closed == 1  # closed, wound outward: back faces dropped
    assert MeshView(v, f[:, ::-1]).closed == -MeshView(v, f).closed  # wound inward: the other sign


def test_large_meshes_are_drawn_simplified():
    v, f = grid(120, 120)
    v = v[0]
    view = MeshView(v, f, max_faces=5000)
    assert len(view.faces) <= 5000 and view.n < len(v)
    from matplotlib.colors import Normalize

    from qcore.mesh_render import heat_cmap

    values = np.linalg.norm(v, axis=1)
    image = view.raster(v, values, heat_cmap(), Normalize(0, values.max()), size=(2.0, 2.0),
                        bounds=view.bounds([v]), dpi=100)
    assert image[..., 3].mean() > 40 and image[..., :3].std() > 10


def test_dataset_names():
    assert dataset_name("../shared/datasets/horse-gallop.npz") == "horse-gallop"
    assert dataset_name("C:\\data\\walk.GLB") == "walk"
    assert dataset_name("frames/") == "frames"
    assert dataset_name("poses.v2.zip") == "poses.v2"
    assert dataset_name("notes.txt") == "notes.txt"
    assert dataset_name("bad\x00name.npz") == "bad_name"
    assert dataset_name(None) is None and dataset_name("") is None


def test_plots_are_deterministic(results, tmp_path):
    a = plot_error_curves(results["qpca"], tmp_path / "a.png").read_bytes()
    b = plot_error_curves(results["qpca"], tmp_path / "b.png").read_bytes()
    assert a == b


def test_rate_distortion_needs_its_table(results, tmp_path):
    assert is_png(plot_rate_distortion(results["qpca"], tmp_path / "rd.png"))
    with pytest.raises(ValueError, match="no rate_distortion table"):
        plot_rate_distortion({k: v for k, v in results["pca"].items() if k != "rate_distortion"}, tmp_path / "x.png")


def test_error_curves_overlay_several_results(results, tmp_path):
    assert is_png(plot_error_curves([results["pca"], results["qpca"]], tmp_path / "both.png"))


def test_plots_say_what_is_missing(results, tmp_path):
    with pytest.raises(ValueError, match="only pca and qpca"):
        plot_variance(results["qsplocs_combined"], tmp_path / "v.png")
    with pytest.raises(ValueError, match="only the sparse methods"):
        plot_convergence(results["pca"], tmp_path / "c.png")
    broken = {**results["pca"], "error_curves": {**results["pca"]["error_curves"], "train_erms": [1.0]}}
    with pytest.raises(ValueError, match="train_erms has 1 entries"):
        plot_error_curves(broken, tmp_path / "e.png")
    with pytest.raises(ValueError, match="error_curves is missing"):
        plot_error_curves({"method": "pca"}, tmp_path / "e.png")
    assert not list(tmp_path.iterdir())


def test_tick_numbers_are_short_and_say_their_value():
    """Tick labels: plain below 1000 and down to 0.001, k/M/G above, else mantissa and exponent
    (a tick of 2e-4 once read "0.0002e0")."""
    from qcore.plot_style import _number

    cases = {0: "0", 0.02: "0.02", 3: "3", 500: "500", 2e4: "20k", 1.5e6: "1.5M", 1e-4: "1e-4", 2.5e-4: "2.5e-4",
             1.5e-5: "1.5e-5", -3e-7: "-3e-7", 2e12: "2e12"}
    for x, label in cases.items():
        assert _number(x) == label, (x, _number(x))
        assert float(label.replace("k", "e3").replace("M", "e6")) == pytest.approx(x, rel=0.05)
