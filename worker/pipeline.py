"""One decomposition, start to finish: what a job runs and what `qshape decompose` runs.

``decompose`` fits the method on every frame, measures the (cross-validated) error curves and
writes the artifacts of DESIGN.md into a folder: ``result.json``, ``weights.npy`` (and for
pca/qpca the frames' ``centroids.npy``), ``basis.glb``
(and its quantized sibling ``basis.compact.glb``), ``model.npz`` (the shape space that encodes
and decodes new frames) and the figures ``error_curves.png``, ``variance.png`` or
``convergence.png``.
"""

from __future__ import annotations

import hashlib
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Optional

import numpy as np

import qcore
from qcore.evaluation import error_curve, error_curves, kfold_splits
from qcore.gltf_write import write_basis_glb
from qcore.io import MeshSequence
from qcore.methods import QUATERNION_METHODS, SPARSE_METHODS, make_estimator
from qcore.plots import write_plots
from qcore.shape_space import ShapeSpace

from .artifacts import write_json_atomic, write_npy_atomic

__all__ = ["DecompositionSpec", "decompose"]

Progress = Callable[[str, float, Optional[int]], None]


@dataclass(frozen=True)
class DecompositionSpec:
    """What to compute: a method name, K or an energy fraction, folds, seed and method parameters."""

    method: str
    n_components: Optional[int] = None
    energy: Optional[float] = None
    folds: Optional[int] = None
    seed: int = 0
    params: dict = field(default_factory=dict)

    def estimator(self):
        if (self.n_components is None) == (self.energy is None):
            raise ValueError("give exactly one of n_components (K) and energy")
        if self.energy is not None and not 0.0 < float(self.energy) <= 1.0:
            raise ValueError(f"energy must be a fraction in (0, 1], got {self.energy}")
        k = self.n_components if self.n_components is not None else float(self.energy)
        return make_estimator(self.method, k, self.estimator_params())

    def estimator_params(self) -> dict:
        """The method parameters, with ``seed`` as the sparse methods' ``random_state`` unless given."""
        params = dict(self.params)
        if self.method in SPARSE_METHODS:
            params.setdefault("random_state", self.seed)
        return params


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
        raise ValueError(f"n_components = {spec.n_components} is more than the {smallest_train} training frames of a fold "
                         f"with folds = {spec.folds}; use at most {smallest_train} components or fewer folds")


def _cv_estimator(spec: DecompositionSpec, model):
    """The estimator each fold fits: the request's energy fraction, else the K the full fit kept."""
    if spec.energy is not None:
        return make_estimator(spec.method, float(spec.energy), spec.estimator_params())
    return make_estimator(spec.method, model.n_components_, spec.estimator_params())


def decompose(sequence: MeshSequence, spec: DecompositionSpec, out_dir, progress: Progress | None = None) -> dict:
    """Run ``spec`` on ``sequence``, write the artifacts into ``out_dir`` and return result.json's content."""
    report = progress or (lambda stage, fraction, iteration=None: None)
    estimator = spec.estimator()
    v, faces = sequence.vertices, sequence.faces
    check_folds(spec, v.shape[0])
    timings = {}

    sparse = spec.method in SPARSE_METHODS
    report("fit", 0.0, None)
    t0 = time.perf_counter()
    model = estimator.fit(v, faces, progress=lambda stage, fraction, it=None: report(stage, 0.5 * fraction, it))
    timings["fit_seconds"] = time.perf_counter() - t0

    eigenvalues = None
    if not sparse:
        report("spectrum", 0.5, None)
        t0 = time.perf_counter()
        eigenvalues = model.spectrum(v, faces)
        timings["spectrum_seconds"] = time.perf_counter() - t0

    report("evaluation", 0.5, None)
    t0 = time.perf_counter()
    if spec.folds is None:
        ks = np.arange(1, model.n_components_ + 1)
        curves = {
            "components": ks.tolist(),
            "train_erms": error_curve(model, v).tolist(),
            "test_erms": None,
            "folds": None,
            "memory_floats": (ks * model.floats_per_vertex * v.shape[1]).tolist(),
        }
    else:
        curves = error_curves(_cv_estimator(spec, model), v, faces, folds=spec.folds, seed=spec.seed,
                              progress=lambda stage, fraction, fold=None: report(stage, 0.5 + 0.45 * fraction, fold))
    timings["evaluation_seconds"] = time.perf_counter() - t0

    report("writing", 0.95, None)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    write_npy_atomic(out / "weights.npy", model.weights_.astype(np.float32))
    if not sparse:  # the training frames' centroids, so that decoding weights.npy puts them back in place
        write_npy_atomic(out / "centroids.npy", model.centroids_.astype(np.float32))
    params = {k: _jsonable(val) for k, val in model.get_params().items() if k != "n_components"}
    result = {
        "method": spec.method,
        "quaternion": spec.method in QUATERNION_METHODS,
        "n_vertices": int(v.shape[1]),
        "n_frames": int(v.shape[0]),
        "n_faces": int(faces.shape[0]),
        "n_components": int(model.n_components_),
        "params": params,
        "request": {"n_components": spec.n_components, "energy": spec.energy, "folds": spec.folds, "seed": spec.seed},
        "error_curves": curves,
        "input_sha256": sequence_digest(sequence),
        "qshape_version": qcore.__version__,
    }
    space = ShapeSpace.from_model(spec.method, model, faces=faces)
    space.save(out / "model.npz")
    result["compression"] = space.compression(int(v.shape[0]))
    centroids = None if sparse else model.centroids_
    glbs = {}
    for name, compact in (("basis.glb", None), ("basis.compact.glb", "quantized")):
        info = write_basis_glb(out / name, space, model.weights_, centroids, compact=compact,
                               extras={"input_sha256": result["input_sha256"]})
        glbs[name] = {"bytes": info.bytes, "e_rms": info.e_rms, "compact": compact}
    result["artifacts"] = glbs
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
    write_plots(result, out)
    write_json_atomic(out / "result.json", result)
    report("done", 1.0, None)
    return result
