"""One decomposition, start to finish: what a job runs and what `qshape decompose` runs.

``decompose`` fits the method on every frame, measures the (cross-validated) error curves and
writes the artifacts of DESIGN.md into a folder: ``result.json``, ``weights.npy`` (and for
pca/qpca the frames' ``centroids.npy``), ``basis.glb``
(and its quantized sibling ``basis.compact.glb``), ``model.npz`` (the shape space that encodes
and decodes new frames) and the figures ``error_curves.png``, ``rate_distortion.png``,
``components.png`` and ``variance.png`` or ``convergence.png``.
"""

from __future__ import annotations

import hashlib
import math
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Optional

import numpy as np

import qcore
from qcore.evaluation import error_curve, error_curves, kfold_splits, memory_floats, supports_gram_curves
from qcore.atomic import write_bytes_atomic, write_json_atomic, write_npy_atomic
from qcore.io import MeshSequence
from qcore.methods import QUATERNION_METHODS, SPARSE_METHODS, make_estimator
from qcore.plots import write_plots
from qcore.rate_distortion import choose_k, encode_forms, rate_distortion, smallest_compact_bytes
from qcore.memory import check_memory
from qcore.params import InvalidParameterError
from qcore.shape_space import ShapeSpace
from qcore.threads import fit_threads


__all__ = ["DecompositionSpec", "decompose", "dataset_name", "job_memory_bytes", "check_job_memory"]

Progress = Callable[[str, float, Optional[int]], None]


@dataclass(frozen=True)
class DecompositionSpec:
    """What to compute: a method, how many components, folds, seed and method parameters.

    The number of components is given one of four ways: ``n_components`` (K), ``energy`` (the
    fewest components explaining this variance fraction, 4.6), ``target_error`` (the smallest K
    whose held-out E_RMS, or training E_RMS without folds, is at most this, in input units) or
    ``max_bytes`` (the largest K whose ``basis.compact.glb`` fits in this many bytes).  The last
    two are chosen from the rate-distortion table of every K (pca/qpca, whose components nest).
    """

    method: str
    n_components: Optional[int] = None
    energy: Optional[float] = None
    folds: Optional[int] = None
    seed: int = 0
    params: dict = field(default_factory=dict)
    target_error: Optional[float] = None
    max_bytes: Optional[int] = None

    def check(self) -> None:
        """The request's own consistency (:class:`~qcore.params.InvalidParameterError` naming the field);
        sizes are checked against the data later."""
        given = [name for name in SIZE_FIELDS if getattr(self, name) is not None]
        if len(given) != 1:
            raise InvalidParameterError((given or ["n_components"])[-1],
                                        "give exactly one of n_components (K), energy, target_error and max_bytes"
                                        + (f", not {' and '.join(given)} together" if given else ""))
        if self.energy is not None and not 0.0 < float(self.energy) <= 1.0:
            raise InvalidParameterError("energy", f"energy must be a fraction in (0, 1], got {self.energy}")
        if self.target_error is not None:
            if isinstance(self.target_error, bool) or not (math.isfinite(float(self.target_error)) and self.target_error > 0):
                raise InvalidParameterError("target_error", f"target_error must be a positive E_RMS in input units, got "
                                                            f"{self.target_error}")
        if self.max_bytes is not None:
            if isinstance(self.max_bytes, bool) or int(self.max_bytes) != self.max_bytes or self.max_bytes < 1:
                raise InvalidParameterError("max_bytes", f"max_bytes must be a positive whole number of bytes, got "
                                                         f"{self.max_bytes}")
        if self.chooses_k and self.method in SPARSE_METHODS:
            raise InvalidParameterError("target_error" if self.target_error is not None else "max_bytes",
                                        f"target_error and max_bytes choose K among nested components (pca, qpca); "
                                        f"{self.method}'s components change with K, so give n_components")

    @property
    def chooses_k(self) -> bool:
        return self.target_error is not None or self.max_bytes is not None

    def k_max(self, n_frames: int) -> int:
        """The K a target search fits: every component the frames (or a fold's training frames) allow."""
        if self.folds is None:
            return int(n_frames)
        return min(len(train) for train, _ in kfold_splits(n_frames, self.folds, self.seed))

    def estimator(self, n_frames: Optional[int] = None):
        self.check()
        if self.chooses_k:
            if n_frames is None:
                raise ValueError("target_error and max_bytes need the number of frames to choose K from")
            k = self.k_max(n_frames)
        else:
            k = self.n_components if self.n_components is not None else float(self.energy)
        return make_estimator(self.method, k, self.estimator_params())

    def estimator_params(self) -> dict:
        """The method parameters, with ``seed`` as the sparse methods' ``random_state`` unless given."""
        params = dict(self.params)
        if self.method in SPARSE_METHODS:
            params.setdefault("random_state", self.seed)
        return params


#: the four ways of giving the number of components; exactly one per request
SIZE_FIELDS = ("n_components", "energy", "target_error", "max_bytes")


def _jsonable(value):
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, (np.integer, np.floating, np.bool_)):
        return value.item()
    return value


def sequence_digest(sequence: MeshSequence) -> str:
    """sha256 of the vertex and face arrays (little-endian float32 / int64), a content hash."""
    h = hashlib.sha256()
    h.update(memoryview(np.ascontiguousarray(sequence.vertices, dtype="<f4")).cast("B"))
    h.update(memoryview(np.ascontiguousarray(sequence.faces, dtype="<i8")).cast("B"))
    return h.hexdigest()


def check_folds(spec: DecompositionSpec, n_frames: int) -> None:
    """Reject, before any fitting, folds that the frames cannot support or a K no fold can fit."""
    if spec.folds is None:
        return
    smallest_train = min(len(train) for train, _ in kfold_splits(n_frames, spec.folds, spec.seed))
    if spec.n_components is not None and spec.method not in SPARSE_METHODS and spec.n_components > smallest_train:
        raise InvalidParameterError("n_components", f"n_components = {spec.n_components} is more than the "
                                    f"{smallest_train} training frames of a fold with folds = {spec.folds}; use at most "
                                    f"{smallest_train} components or fewer folds")


def check_max_bytes(spec: DecompositionSpec, faces, n_vertices: int) -> None:
    """Reject, before any fitting, a ``max_bytes`` below what any basis.compact.glb of the mesh holds."""
    if spec.max_bytes is None:
        return
    floor = smallest_compact_bytes(faces, n_vertices)
    if spec.max_bytes < floor:
        raise InvalidParameterError("max_bytes", f"max_bytes = {spec.max_bytes} is less than the {floor} bytes that "
                                    "the mesh's triangles take in any basis.compact.glb (meshopt-compressed), before "
                                    "any component")


def job_memory_bytes(spec: DecompositionSpec, n_frames: int, n_vertices: int) -> int:
    """Bytes a job's working set takes at its peak, stated before it runs: the frames in double
    precision, the fit's own working set (``memory_bytes`` of the estimator), and the files'
    encoding, which holds the exact, the predicted and the difference frames (f x n x 3 each)
    beside the morph targets of K components (3 or 12 numbers per vertex each) in three forms.
    Folds add nothing: pca/qpca evaluate every fold from the fit's Gram matrix, the sparse methods
    fit one fold after another."""
    f, n = int(n_frames), int(n_vertices)
    estimator = spec.estimator(f)
    k = estimator.n_components if isinstance(estimator.n_components, int) else min(f, n)
    per_component = 12 if spec.method in QUATERNION_METHODS else 3
    frames = f * n * 3 * 8
    return frames + estimator.memory_bytes(f, n) + 3 * frames + 3 * k * per_component * n * 8


def check_job_memory(spec: DecompositionSpec, n_frames: int, n_vertices: int) -> None:
    """Refuse, before any work, a job whose working set (:func:`job_memory_bytes`) exceeds the memory
    budget (:mod:`qcore.memory`), and a fit whose own solver would (``check_sizes``)."""
    estimator = spec.estimator(n_frames)
    estimator.check_sizes(n_frames, n_vertices)
    field = "n_components" if spec.n_components is not None else next(
        name for name in SIZE_FIELDS if getattr(spec, name) is not None)
    check_memory(job_memory_bytes(spec, n_frames, n_vertices),
                 f"({spec.method}, {n_frames} frames x {n_vertices} vertices) makes a job that", field,
                 "use fewer components, frames or vertices")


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
              name: str | None = None) -> dict:
    """Run ``spec`` on ``sequence``, write the artifacts into ``out_dir`` and return result.json's content.

    ``name`` is the dataset's name for result.json's ``dataset_name`` and the figures' titles (see
    :func:`dataset_name`).  Everything runs with the process's thread setting (:mod:`qcore.threads`)."""
    with fit_threads():
        return _decompose(sequence, spec, out_dir, progress, name)


def _decompose(sequence: MeshSequence, spec: DecompositionSpec, out_dir, progress: Progress | None,
               name: str | None = None) -> dict:
    report = progress or (lambda stage, fraction, iteration=None: None)
    v, faces = sequence.vertices, sequence.faces
    estimator = spec.estimator(v.shape[0])
    check_job_memory(spec, v.shape[0], v.shape[1])
    check_folds(spec, v.shape[0])
    check_max_bytes(spec, faces, v.shape[1])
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
    table, files = rate_distortion(space, v, model.weights_, centroids, full_train, test, extras=extras,
                                   motions=space.motions)
    timings["rate_distortion_seconds"] = time.perf_counter() - t0
    selection = None
    weights = model.weights_
    if spec.chooses_k:
        k, rule = choose_k(table, spec.target_error, spec.max_bytes)
        selection = {"rule": rule, "target_error": spec.target_error, "max_bytes": spec.max_bytes,
                     "k_max": int(model.n_components_), "components": int(k)}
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
    t0 = time.perf_counter()
    write_plots(result, out, space=space, weights=weights)
    timings["plots_seconds"] = time.perf_counter() - t0
    write_json_atomic(out / "result.json", result)
    report("done", 1.0, None)
    return result
