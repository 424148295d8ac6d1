"""The job specification: what a decomposition computes, and whether a dataset's sizes allow it.

One home for what the API checks before it queues a job (:func:`service.routes.jobs.job_spec`),
what ``qshape decompose`` checks before it reads its input, and what the worker runs
(:func:`worker.pipeline.decompose`): :class:`DecompositionSpec` (a job record's ``spec`` holds its
fields), the rule for the four ways of giving the number of components, and the checks against a
dataset's sizes (folds, memory, ``max_bytes``), which raise ``ValueError`` before any fitting
(:class:`qcore.params.InvalidParameterError` where a field is to blame, naming it).
:func:`sequence_digest` is the content hash of a job's input (a dataset's ``sequence_sha256``,
result.json's ``input_sha256``).

It depends on :mod:`qcore` only, so that the API and the worker both import it.
"""

from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass, field
from typing import Callable, Optional, Sequence

import numpy as np

from qcore.evaluation import kfold_splits
from qcore.io import MeshSequence
from qcore.memory import check_memory
from qcore.methods import QUATERNION_METHODS, SPARSE_METHODS, make_estimator
from qcore.params import InvalidParameterError
from qcore.rate_distortion import smallest_compact_bytes

__all__ = ["DecompositionSpec", "SIZE_FIELDS", "given_sizes", "size_count_message", "nested_only_message",
           "check_folds", "check_max_bytes", "job_memory_bytes", "check_job_memory", "check_against_dataset",
           "sequence_digest"]

#: the four ways of giving the number of components; exactly one per request
SIZE_FIELDS = ("n_components", "energy", "target_error", "max_bytes")


def given_sizes(request) -> list[str]:
    """Which of :data:`SIZE_FIELDS` ``request`` (a spec or an API request) gives."""
    return [name for name in SIZE_FIELDS if getattr(request, name, None) is not None]


def size_count_message(given: Sequence[str]) -> Optional[str]:
    """What is wrong when ``given`` (:func:`given_sizes`) is not exactly one way of giving the size, else None."""
    if len(given) == 1:
        return None
    return ("give exactly one of n_components (K), energy, target_error and max_bytes"
            + (f", not {' and '.join(given)} together" if given else ""))


def nested_only_message(method: str, names: Sequence[str]) -> str:
    """Why ``names`` (target_error, max_bytes) cannot size a job of ``method`` (a sparse method)."""
    verb = "chooses" if len(names) == 1 else "choose"
    return (f"{' and '.join(names)} {verb} K among nested components (pca, qpca); {method}'s components "
            "change with K, so give n_components")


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
        given = given_sizes(self)
        problem = size_count_message(given)
        if problem is not None:
            raise InvalidParameterError((given or ["n_components"])[-1], problem)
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
                                        nested_only_message(self.method, ("target_error", "max_bytes")))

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
    field = "n_components" if spec.n_components is not None else given_sizes(spec)[0]
    check_memory(job_memory_bytes(spec, n_frames, n_vertices),
                 f"({spec.method}, {n_frames} frames x {n_vertices} vertices) makes a job that", field,
                 "use fewer components, frames or vertices")


def check_against_dataset(spec: DecompositionSpec, n_frames: int, n_vertices: int, faces: Callable[[], np.ndarray]) -> None:
    """Everything the fit would reject about ``spec`` on a dataset of these sizes, before it runs
    (``ValueError``): K, the solver's and the job's memory, the folds, and ``max_bytes`` against
    the mesh's triangles (``faces()`` is only called when ``max_bytes`` is given)."""
    check_job_memory(spec, n_frames, n_vertices)
    check_folds(spec, n_frames)
    if spec.max_bytes is not None:
        check_max_bytes(spec, faces(), n_vertices)


def sequence_digest(sequence: MeshSequence) -> str:
    """sha256 of the vertex and face arrays (little-endian float32 / int64), a content hash."""
    h = hashlib.sha256()
    h.update(memoryview(np.ascontiguousarray(sequence.vertices, dtype="<f4")).cast("B"))
    h.update(memoryview(np.ascontiguousarray(sequence.faces, dtype="<i8")).cast("B"))
    return h.hexdigest()
