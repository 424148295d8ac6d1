"""One decomposition, start to finish: what a job runs and what `qshape decompose` runs.

``decompose`` fits the method on every frame, measures the (cross-validated) error curves and
writes the artifacts of DESIGN.md into a folder: ``result.json``, ``weights.npy`` (and for
pca/qpca the frames' ``centroids.npy``), ``basis.glb``
(and its quantized sibling ``basis.compact.glb``), ``model.npz`` (the shape space that encodes
and decodes new frames) and the figures ``error_curves.png``, ``rate_distortion.png``,
``components.png`` and ``variance.png`` or ``convergence.png`` (``result.json``'s ``figures``).
A job leaves the figures out (``figures=False``): they are views of the other artifacts, drawn
when first asked for (:mod:`service.figures`), so that a job's answer does not wait for them.
"""

from __future__ import annotations

import time
import warnings
from pathlib import Path
from typing import Callable, Optional

import numpy as np

import qcore
from qcore.evaluation import error_curve, error_curves, memory_floats, supports_gram_curves
from qcore.atomic import write_bytes_atomic, write_json_atomic, write_npy_atomic
from qcore.io import MeshSequence
from qcore.methods import QUATERNION_METHODS, SPARSE_METHODS, make_estimator
from qcore.plots import figure_names, write_figure
from qcore.rate_distortion import choose_k, encode_forms, rate_distortion
from qcore.shape_space import ShapeSpace
from qcore.threads import fit_threads
from service.jobspec import DecompositionSpec, check_against_dataset, sequence_digest


#: DecompositionSpec is :mod:`service.jobspec`'s (what ``decompose`` is given), named here for callers of decompose
__all__ = ["DecompositionSpec", "decompose", "dataset_name"]

Progress = Callable[[str, float, Optional[int]], None]


def _jsonable(value):
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, (np.integer, np.floating, np.bool_)):
        return value.item()
    return value


def _cv_estimator(spec: DecompositionSpec, model):
    """The estimator each fold fits: the request's energy fraction, else the K the full fit kept."""
    if spec.energy is not None:
        return make_estimator(spec.method, float(spec.energy), spec.estimator_params())
    return make_estimator(spec.method, model.n_components_, spec.estimator_params())


def _alignment_summary(space) -> dict:
    """result.json's ``alignment`` of an align="rigid" job: what the fit removed from the frames."""
    R, t = space.motions
    cos = np.clip((np.trace(R, axis1=1, axis2=2) - 1) / 2, -1.0, 1.0)
    shift = np.linalg.norm(t - t[:1], axis=1)
    return {"align": "rigid", "reference": "rest shape" if space.sparse else "first frame",
            "mass_weighted": space.masses is not None,
            "max_rotation_degrees": float(np.degrees(np.arccos(cos)).max()),
            "max_translation": float(shift.max()),
            "artifacts": ["rotations.npy", "translations.npy"],
            "note": "frame i = R_i (aligned frame i) + t_i; rotations.npy (frames, 3, 3), translations.npy (frames, 3)"}


def _pad_to(curve, k: int) -> list:
    """A curve of a rank-limited fit, extended to K = k with its last value."""
    curve = list(curve)
    return curve + [curve[-1]] * (k - len(curve))


def _truncate_curves(curves: dict, k: int) -> dict:
    out = dict(curves)
    for key in ("components", "train_erms", "test_erms", "memory_floats"):
        if out.get(key) is not None:
            out[key] = out[key][:k]
    return out


#: file name endings that :func:`dataset_name` drops
_INPUT_SUFFIXES = (".npz", ".zip", ".glb", ".gltf", ".obj", ".ply", ".off")


def dataset_name(filename) -> str | None:
    """The name of a dataset for titles: its file (or folder) name without the folder and the
    input format's ending, e.g. ``horse-gallop`` for ``../datasets/horse-gallop.npz``; at most 100
    printable characters; None when nothing is left."""
    if filename is None:
        return None
    name = str(filename).replace("\\", "/").rstrip("/").rsplit("/", 1)[-1]
    if name.lower().endswith(_INPUT_SUFFIXES):
        name = name.rsplit(".", 1)[0]
    name = "".join(ch if ch.isprintable() else "_" for ch in name).strip()[:100]
    return name or None


def decompose(sequence: MeshSequence, spec: DecompositionSpec, out_dir, progress: Progress | None = None,
              name: str | None = None, figures: bool = True) -> dict:
    """Run ``spec`` on ``sequence``, write the artifacts into ``out_dir`` and return result.json's content.

    ``name`` is the dataset's name for result.json's ``dataset_name`` and the figures' titles (see
    :func:`dataset_name`).  ``figures``: draw the figures too (else only their names are in
    result.json).  Everything runs with the process's thread setting (:mod:`qcore.threads`)."""
    with fit_threads():
        return _decompose(sequence, spec, out_dir, progress, name, figures)


def _decompose(sequence: MeshSequence, spec: DecompositionSpec, out_dir, progress: Progress | None,
               name: str | None = None, figures: bool = True) -> dict:
    report = progress or (lambda stage, fraction, iteration=None: None)
    v, faces = sequence.vertices, sequence.faces
    estimator = spec.estimator(v.shape[0])
    check_against_dataset(spec, v.shape[0], v.shape[1], lambda: faces)
    timings = {}

    sparse = spec.method in SPARSE_METHODS
    report("fit", 0.0, None)
    t0 = time.perf_counter()
    with warnings.catch_warnings():
        if spec.chooses_k:  # K_max asks for every component; a rank-limited fit keeps what the data have
            warnings.filterwarnings("ignore", message="the data have numerical rank", category=RuntimeWarning)
        model = estimator.fit(v, faces, progress=lambda stage, fraction, it=None: report(stage, 0.5 * fraction, it))
    timings["fit_seconds"] = time.perf_counter() - t0

    eigenvalues = None
    if not sparse:
        report("spectrum", 0.5, None)
        t0 = time.perf_counter()
        # from the Gram matrix the fit kept (a covariance fit kept none: one more pass)
        eigenvalues = model.spectrum() if model.gram_ is not None else model.spectrum(v, faces)
        timings["spectrum_seconds"] = time.perf_counter() - t0

    report("evaluation", 0.5, None)
    t0 = time.perf_counter()
    cv_estimator = _cv_estimator(spec, model)
    # the model's own training E_RMS at K = 1..K_max (what its files reproduce)
    if supports_gram_curves(cv_estimator, v):
        full = error_curves(cv_estimator, v, faces, model=model)
        full_train = np.asarray(_pad_to(full["train_erms"], model.n_components_))
    else:
        full_train = error_curve(model, v)
    if spec.folds is None:
        ks = np.arange(1, model.n_components_ + 1)
        curves = {
            "components": ks.tolist(),
            "train_erms": full_train.tolist(),
            "test_erms": None,
            "folds": None,
            "fold_of_frame": None,
            "memory_floats": None,
        }
    else:
        with warnings.catch_warnings():
            if spec.chooses_k:
                warnings.filterwarnings("ignore", message="the data have numerical rank", category=RuntimeWarning)
            curves = error_curves(cv_estimator, v, faces, folds=spec.folds, seed=spec.seed, model=model,
                                  progress=lambda stage, fraction, fold=None: report(stage, 0.5 + 0.35 * fraction, fold))
    # what the shipped model's first 1..K components store (a sparse basis: its nonzero rows)
    curves["memory_floats"] = _pad_to(memory_floats(model), len(curves["components"]))[:len(curves["components"])]
    timings["evaluation_seconds"] = time.perf_counter() - t0

    report("rate_distortion", 0.85, None)
    t0 = time.perf_counter()
    digest = sequence_digest(sequence)
    extras = {"input_sha256": digest}
    space = ShapeSpace.from_model(spec.method, model, faces=faces)
    centroids = None if sparse else model.centroids_
    test = curves["test_erms"]
    if test is not None and len(test) < model.n_components_:  # a fold kept fewer components: its last value on
        test = test + [test[-1]] * (model.n_components_ - len(test))
    selection = None
    weights = model.weights_

    def select(k, rule):
        return {"rule": rule, "target_error": spec.target_error, "max_bytes": spec.max_bytes,
                "k_max": int(model.n_components_), "components": int(k)}

    if spec.target_error is not None:
        # the error curves alone choose K: the table is then the shipped model's, K = 1..k
        k, rule = choose_k([{"components": K, "train_erms": float(full_train[K - 1]),
                             "test_erms": None if test is None else float(test[K - 1])}
                            for K in range(1, space.n_components + 1)], target_error=spec.target_error)
        selection = select(k, rule)
        if k < space.n_components:
            space, weights, curves = space.truncated(k), weights[:, :k], _truncate_curves(curves, k)
            full_train, test = full_train[:k], None if test is None else test[:k]
    table, files = rate_distortion(space, v, weights, centroids, full_train, test, extras=extras,
                                   motions=space.motions)
    timings["rate_distortion_seconds"] = time.perf_counter() - t0
    if spec.max_bytes is not None:  # the bytes of every K's file choose K
        k, rule = choose_k(table, max_bytes=spec.max_bytes)
        selection = select(k, rule)
        if k < space.n_components:
            space, weights = space.truncated(k), weights[:, :k]
            curves = _truncate_curves(curves, k)
            files = encode_forms(space, weights, centroids, full_train[k - 1], vertices=v, extras=extras,
                                 motions=space.motions)

    report("writing", 0.95, None)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    write_npy_atomic(out / "weights.npy", weights.astype(np.float32))
    if not sparse:  # the training frames' centroids, so that decoding weights.npy puts them back in place
        write_npy_atomic(out / "centroids.npy", model.centroids_.astype(np.float32))
    if space.motions is not None:  # align="rigid": the motions that put decoded weights.npy back in each frame's pose
        write_npy_atomic(out / "rotations.npy", space.rotations.astype(np.float32))
        write_npy_atomic(out / "translations.npy", space.translations.astype(np.float32))
    params = {k: _jsonable(val) for k, val in model.get_params().items() if k != "n_components"}
    result = {
        "method": spec.method,
        "dataset_name": name,
        "quaternion": spec.method in QUATERNION_METHODS,
        "n_vertices": int(v.shape[1]),
        "n_frames": int(v.shape[0]),
        "n_faces": int(faces.shape[0]),
        "n_components": int(space.n_components),
        "params": params,
        "request": {"n_components": spec.n_components, "energy": spec.energy, "target_error": spec.target_error,
                    "max_bytes": spec.max_bytes, "folds": spec.folds, "seed": spec.seed},
        "selection": selection,
        "error_curves": curves,
        "rate_distortion": table,
        "input_sha256": digest,
        "qshape_version": qcore.__version__,
    }
    if space.motions is not None:
        result["alignment"] = _alignment_summary(space)
    space.save(out / "model.npz")
    result["compression"] = space.compression(int(v.shape[0]))
    artifacts = {}
    for name, (data, info, seconds) in files.items():
        write_bytes_atomic(out / name, data)
        artifacts[name] = {"bytes": info.bytes, "e_rms": info.e_rms, "input_e_rms": info.input_e_rms,
                           "compact": info.compact, "bits": info.bits}
        timings[f"encode_seconds.{name}"] = seconds
    result["artifacts"] = artifacts
    if sparse:
        result["e_sparsity"] = model.e_sparsity()
        result["laplacian_weight"] = model.laplacian_weight_
        result["history"] = [{k: _jsonable(val) for k, val in h.items()} for h in model.history_]
    else:
        total = float(np.sum(eigenvalues))
        result["solver"] = model.solver_
        result["eigenvalues"] = eigenvalues.tolist()
        result["explained_variance_ratio"] = (eigenvalues / total if total > 0 else np.zeros_like(eigenvalues)).tolist()
    timings["write_seconds"] = time.perf_counter() - t0
    result["timings"] = timings
    result["figures"] = figure_names(spec.method)
    if figures:  # drawn from the stored model and weights, as the service draws a job's (service/figures.py)
        t0 = time.perf_counter()
        stored_space, stored_weights = ShapeSpace.load(out / "model.npz"), np.load(out / "weights.npy")
        for figure in result["figures"]:
            write_figure(figure, result, out, space=stored_space, weights=stored_weights)
        timings["plots_seconds"] = time.perf_counter() - t0
    write_json_atomic(out / "result.json", result)
    report("done", 1.0, None)
    return result
