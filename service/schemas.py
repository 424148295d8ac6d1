"""Request and response models of the HTTP API, and the per-method parameter models.

The parameter models are generated from the estimators' parameter tables
(:mod:`qcore.params`, :func:`qcore.methods.method_table`): types, bounds, defaults and
descriptions are qcore's, plus the limits a job may run (:data:`API_LIMITS`).  ``mass`` and
``center`` are top-level fields of every job request, as in ``qshape decompose``.  Adding a method
to the API is one line in :data:`METHOD_PARAMS`; ``tests/api/test_jobs.py`` fails while the table
and ``qcore.methods`` disagree.
"""

from __future__ import annotations

from datetime import datetime
from typing import Annotated, Any, Literal, Optional, Union

from pydantic import BaseModel, ConfigDict, Field, PlainValidator, StrictInt, create_model

from qcore.methods import method_table
from qcore.params import Param
from qcore.pca import PCA

from .states import State

__all__ = [
    "PCAParams", "SparseParams", "SparseLaplacianParams", "METHOD_PARAMS", "TOP_LEVEL_PARAMS", "JobCreate", "JobCreateBase", "JobOut", "JobList",
    "Progress", "Timings", "DatasetOut", "DatasetList", "ArtifactOut", "ArtifactList", "ErrorResponse", "FieldError",
    "Health", "Readiness", "EncodeOut", "Compression", "BasisCost", "GltfCost",
]

#: estimator parameters that are top-level fields of a job request (flags of `qshape decompose`)
TOP_LEVEL_PARAMS = ("mass", "center")

#: public ids: a prefix and 24 hex digits (service.db.new_id); checked at the boundary, so that no
#: malformed id (a NUL byte, a megabyte of text) reaches a database
ID_PATTERN = {"job": r"^job_[0-9a-f]{24}$", "ds": r"^ds_[0-9a-f]{24}$"}


class Strict(BaseModel):
    """A request model: unknown fields and values of the wrong JSON type (``true`` for a number,
    ``"2"`` for an integer, ``0`` for a boolean) are errors, not converted."""

    model_config = ConfigDict(extra="forbid", strict=True)


#: a float field of a request: finite (JSON's Infinity and NaN, which Python's parser accepts, are errors)
Finite = Annotated[float, Field(allow_inf_nan=False)]

#: the iteration counts a job may ask for: each, and in all over its fits (the full one and one per
#: fold); they bound its run time and the size of ``history_``
MAX_ITERATIONS = 1000
MAX_TOTAL_ITERATIONS = 100_000


# ----------------------------------------------------------------------------------------------
# per-method parameters
# ----------------------------------------------------------------------------------------------


#: what a job may ask for beyond what the estimator accepts: parameter -> extra bounds
API_LIMITS = {"n_iter": {"le": MAX_ITERATIONS}, "n_admm_iter": {"le": MAX_ITERATIONS}}
#: what the service adds to a parameter's description
API_NOTES = {"random_state": " (default: the request's seed)",
             "n_admm_iter": f"; n_iter x n_admm_iter x (1 + folds) <= {MAX_TOTAL_ITERATIONS}"}


def _field_type(p: Param):
    """The strict pydantic type of a table entry: its kind and bounds, its words, None if it defaults to None."""
    bounds = {**p.bounds, **API_LIMITS.get(p.name, {})}
    if p.kind == "bool":
        kind = bool
    elif p.kind == "choice":
        kind = Literal[p.choices]
    elif p.kind == "real":
        kind = Annotated[float, Field(allow_inf_nan=False, **bounds)]
    else:
        kind = Annotated[StrictInt, Field(**bounds)] if bounds else StrictInt
    if p.kind in ("int", "real") and p.choices:
        kind = Union[Literal[p.choices], kind]
    return Optional[kind] if p.default is None else kind


def params_model(name: str, method: str, doc: str) -> type[BaseModel]:
    """The request model of ``method``'s own parameters (all but the size and the top-level ones),
    from its table: a field per entry with the estimator's default (or the one the name fixes)."""
    fields = {}
    for p in method_table(method):
        if p.role == "top":
            continue
        fields[p.name] = (_field_type(p), Field(p.default, description=p.doc + API_NOTES.get(p.name, "")))
    return create_model(name, __base__=Strict, __doc__=doc, __module__=__name__, **fields)


PCAParams = params_model("PCAParams", "pca",
                         "Parameters of ``pca`` and ``qpca`` (qcore.PCA / qcore.QPCA) besides ``mass`` and ``center``.")
SparseParams = params_model("SparseParams", "splocs",
                            "Parameters of ``splocs`` and ``qsplocs`` (qcore.SPLOCS / qcore.QSPLOCS, thesis chapter 5).")
SparseLaplacianParams = params_model("SparseLaplacianParams", "splocs_lap",
                                     "Parameters of the ``*_lap`` and ``*_combined`` variants: those of ``splocs`` plus λ1.")


#: method name -> model of its own parameters; one entry per method of qcore.methods.METHODS.
#: A field left null means "the estimator's default" (it is not passed on).
METHOD_PARAMS: dict[str, type[BaseModel]] = {
    "pca": PCAParams,
    "qpca": PCAParams,
    "splocs": SparseParams,
    "qsplocs": SparseParams,
    "splocs_lap": SparseLaplacianParams,
    "qsplocs_lap": SparseLaplacianParams,
    "splocs_combined": SparseLaplacianParams,
    "qsplocs_combined": SparseLaplacianParams,
}


# ----------------------------------------------------------------------------------------------
# jobs
# ----------------------------------------------------------------------------------------------

def _mass_sample(value):
    if value is None or isinstance(value, bool) or value in ("first", "median"):
        return value
    if isinstance(value, int) and value >= 0:
        return value
    raise ValueError("must be true, false, null, 'first', 'median' or a frame index >= 0")


MassSample = Annotated[
    Optional[Union[bool, Literal["first", "median"], int]],
    PlainValidator(_mass_sample, json_schema_input_type=Optional[Union[bool, Literal["first", "median"], Annotated[int, Field(ge=0)]]]),
]


_CENTER = PCA.parameter("center")


class JobCreateBase(Strict):
    dataset_id: str = Field(..., pattern=ID_PATTERN["ds"], description="id of an uploaded dataset")
    n_components: Optional[int] = Field(None, ge=1, le=1_000_000,
                                        description="number of components K; n_components, energy, target_error and "
                                                    "max_bytes exclude each other (give exactly one)")
    energy: Optional[Finite] = Field(None, gt=0, le=1, description="keep the fewest components explaining this variance "
                                                                     "fraction (4.6); excludes n_components, target_error, max_bytes")
    target_error: Optional[Finite] = Field(
        None, gt=0, description="pca/qpca: choose the smallest K whose held-out E_RMS (training E_RMS without folds) is at most "
                                "this, in the dataset's units; give one of n_components, energy, target_error and max_bytes")
    max_bytes: Optional[int] = Field(None, ge=1, le=10**12,
                                     description="pca/qpca: choose the largest K whose basis.compact.glb fits in this many bytes; "
                                                 "excludes n_components, energy, target_error")
    folds: Optional[int] = Field(None, ge=2, le=1_000_000, description="k-fold cross-validation for the test error curve (2..frames)")
    seed: int = Field(0, ge=0, le=2**63 - 1, description="seed of the fold shuffling and of random initializations")
    mass: MassSample = Field(
        None, description="mass weighting (4.10): true or 'median' (frame of median area), 'first', a frame index; null/false: none")
    center: Literal[_CENTER.choices] = Field(_CENTER.default, description=_CENTER.doc)
    reuse: bool = Field(False, description="answer with a succeeded job of this tenant that ran exactly this (same "
                                           "dataset, method and parameters) instead of running it again (200)")
    expires_in: Optional[int] = Field(None, ge=60, le=10 * 365 * 24 * 3600,
                                      description="delete the job and its artifacts this many seconds from now (once it "
                                                  "has ended)")
    callback_url: Optional[str] = Field(None, min_length=8, max_length=2000,
                                        description="http(s) URL to POST the job's JSON to when it ends, signed with the "
                                                    "tenant's callback secret (POST /v1/callbacks/secret)")


def _job_model(method: str, params: type[BaseModel]) -> type[BaseModel]:
    return create_model(
        f"{''.join(p.capitalize() for p in method.split('_'))}JobCreate",
        __base__=JobCreateBase,
        method=(Literal[method], Field(..., description="decomposition method")),
        params=(params, Field(default_factory=params, description=f"parameters of {method}")),
    )


JOB_MODELS = {m: _job_model(m, p) for m, p in METHOD_PARAMS.items()}
JobCreate = Annotated[Union[tuple(JOB_MODELS.values())], Field(discriminator="method")]


class Progress(BaseModel):
    fraction: float = Field(..., ge=0, le=1)
    stage: Optional[str] = None
    iteration: Optional[int] = None


class Timings(BaseModel):
    created_at: datetime
    started_at: Optional[datetime] = None
    finished_at: Optional[datetime] = None
    queue_seconds: Optional[float] = Field(None, description="from creation to the first start")
    run_seconds: Optional[float] = Field(None, description="from the start of the final attempt to its end")


class CallbackAttemptOut(BaseModel):
    at: datetime
    status: Optional[int] = Field(None, description="the answer's HTTP status; none when no answer came")
    error: Optional[str] = None
    seconds: float


class CallbackOut(BaseModel):
    url: str
    state: Literal["pending", "delivered", "failed"] = Field(..., description="pending until the job ends and a POST is "
                                                                            "answered 2xx, or the attempts run out")
    attempts: list[CallbackAttemptOut] = Field(default_factory=list)


class JobOut(BaseModel):
    id: str
    dataset_id: str
    method: str
    state: State
    progress: Progress
    error: Optional[str] = None
    timings: Timings
    attempts: int = Field(..., description="how many times a worker started this job")
    spec: dict[str, Any] = Field(..., description="what runs: method, n_components, energy, target_error or max_bytes, folds, "
                                                  "seed, params")
    n_components: Optional[int] = Field(None, description="components kept (known once succeeded)")
    artifacts: list[str] = Field(default_factory=list, description="artifact names, once succeeded")
    callback: Optional[CallbackOut] = Field(None, description="the delivery of callback_url, when the job has one")
    expires_at: Optional[datetime] = Field(None, description="when the retention sweep deletes the job (expires_in)")


class JobList(BaseModel):
    items: list[JobOut]
    next_offset: Optional[int] = None


class ArtifactOut(BaseModel):
    name: str
    size_bytes: int
    media_type: str
    url: str


class ArtifactList(BaseModel):
    items: list[ArtifactOut]


class BasisCost(BaseModel):
    """The shape space as the method stores it (float32): basis, weights and what decoding also needs."""

    floats_per_component: int = Field(..., description="3n for a real component, 4n for a quaternion one (section 6.2.1)")
    basis_floats: int
    weights_floats: int = Field(..., description="K per frame (real) or 4K (quaternion)")
    other_floats: int = Field(..., description="pca/qpca: the centroids (3 per frame) and the mean frame if subtracted; "
                                               "sparse methods: the rest shape (3n)")
    bytes: int
    ratio: float = Field(..., description="raw bytes / bytes")


class GltfCost(BaseModel):
    """The same as glTF morph targets: a quaternion component costs four targets of 3n floats."""

    morph_targets: int
    floats_per_component: int
    target_floats: int
    weights_floats: int
    other_floats: int = Field(..., description="the base POSITION (3n) and, for pca/qpca, the node translations (3 per frame)")
    bytes: int
    ratio: float
    sparse_bytes: Optional[int] = Field(None, description="sparse methods: with sparse accessors (index + values per moved vertex)")
    sparse_ratio: Optional[float] = None
    moved_vertices: Optional[list[int]] = Field(None, description="sparse methods: vertices each component moves")


class Compression(BaseModel):
    """Bytes of basis plus weights against the raw float32 frames (``ShapeSpace.compression``)."""

    ratio: float = Field(..., description="raw_bytes / bytes: the compression ratio of basis plus weights (larger is better)")
    bytes: int = Field(..., description="float32 bytes of the basis, the weights and the centroids/mean or rest shape")
    n_frames: int
    n_vertices: int
    n_components: int
    raw_bytes: int = Field(..., description="the frames as float32: frames x n x 3 x 4 bytes")
    basis: BasisCost
    gltf: GltfCost


class EncodeOut(BaseModel):
    method: str
    n_frames: int
    n_components: int
    quaternion: bool
    weights: list = Field(..., description="(frames, K) real or (frames, K, 4) quaternion (w, x, y, z) weights")
    centroids: Optional[list[list[float]]] = Field(
        None, description="pca/qpca: (frames, 3) per-frame centroids by the job's centring rule (4.21); decode adds them "
                          "back. Null for the sparse methods (they reconstruct from their rest shape)")
    e_rms: list[float] = Field(..., description="E_RMS (6.1) of each frame's reconstruction with all K components")
    e_rms_all: float = Field(..., description="E_RMS of all frames together (mass-weighted when the job is)")
    compression_ratio: float = Field(..., description="raw float32 frames / (basis + weights + centroids or rest shape), "
                                                      "as compression.ratio")
    compression: Compression
    rotations: Optional[list[list[list[float]]]] = Field(
        None, description="align='rigid' jobs: (frames, 3, 3) each frame's rotation found by aligning it to the rest "
                          "frame (Kabsch); post it with translations to /decode to get the frames back in their pose. "
                          "Null otherwise")
    translations: Optional[list[list[float]]] = Field(
        None, description="align='rigid' jobs: (frames, 3) each frame's translation (frame = aligned @ R.T + t); null otherwise")


# ----------------------------------------------------------------------------------------------
# datasets, health, errors
# ----------------------------------------------------------------------------------------------


class DatasetOut(BaseModel):
    id: str
    filename: str
    format: str
    size_bytes: int
    sha256: str = Field(..., description="sha256 of the uploaded file")
    sequence_sha256: str = Field(..., description="sha256 of the arrays (result.json's input_sha256)")
    n_frames: int
    n_vertices: int
    n_faces: int
    frames_from: Optional[Literal["animation", "morph_targets"]] = Field(
        None, description="glTF/GLB only: 'animation' (one frame per keyframe time of the animation driving the mesh's "
                          "morph weights, node transforms applied) or 'morph_targets' (the base, then base + each "
                          "target); null for other formats")
    created_at: datetime
    expires_at: Optional[datetime] = Field(None, description="when the retention sweep deletes the dataset (expires_in)")


class DatasetList(BaseModel):
    items: list[DatasetOut]
    next_offset: Optional[int] = None


class FieldError(BaseModel):
    field: str = Field(..., description="dotted path of the field, e.g. params.solver, or file")
    message: str
    type: str


class ErrorResponse(BaseModel):
    detail: str = Field(..., description="what is wrong and where")
    errors: list[FieldError] = Field(default_factory=list)


class Health(BaseModel):
    status: Literal["ok"]
    version: str


class Readiness(BaseModel):
    status: Literal["ready", "not ready"]
    mode: Literal["embedded", "distributed"]
    checks: dict[str, str]
