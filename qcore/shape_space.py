"""A persisted, framework-free shape space: what a job stores and the service encodes and decodes with.

A :class:`ShapeSpace` holds exactly what the fitted estimator needs to project and reconstruct
frames of the same mesh, for all eight methods of DESIGN.md, and nothing of the fit itself:

* ``pca`` / ``qpca`` (thesis chapter 4): the components U (real ``(K, n, 3)`` or quaternion
  ``(K, n, 4)`` as (w, x, y, z)), the centring rule of (4.21) -- the mean (4.22), the centre of
  mass (4.23) or none --, the vertex masses of (4.10) and the mean frame when it was subtracted.
  Encoding centres every frame and projects orthogonally, ``W = U* M Y`` (4.17, 4.19); decoding is
  ``Y = U W`` (4.18) plus the mean and the centroids, real parts dropped for quaternions (4.3).
* the SPLOCS family (chapter 5): the components in input units and the rest shape.  Encoding is
  the least-squares projection ``W = (U* U)^+ U* (Y - rest)`` of (5.24-5.26); decoding is
  ``rest + U W`` (5.27, 5.28), real parts dropped for quaternions (5.5).

With ``align="rigid"`` (every method) the space also holds the reference pose new frames are
aligned to (Kabsch, :func:`qcore.rigid.kabsch`, mass-weighted when the space is) and the training
frames' motions: ``encode`` aligns the frames first and returns their motions
(:attr:`Encoding.motions`), and ``decode(weights, ..., motions=(R, t))`` puts them back,
``frame @ R.T + t``.

``encode`` and ``decode`` call the functions the estimators' ``transform`` and
``inverse_transform`` call (:mod:`qcore.projection`), so the two agree by construction.  :meth:`ShapeSpace.save` writes an
``.npz`` of float64/int64/bool/unicode arrays that :meth:`ShapeSpace.load` reads back with
``allow_pickle=False`` (the format: :mod:`qcore.shape_space_file`).
"""

from __future__ import annotations

import json
import numbers
from dataclasses import dataclass

import numpy as np

from . import preprocessing as pre
from . import projection
from . import shape_space_file as _file
from .methods import METHODS, QUATERNION_METHODS, SPARSE_METHODS
from .metrics import e_rms
from .quaternion import QArray
from .rigid import check_align, check_motions, kabsch, move, unmove
from .shape_space_file import FORMAT, FORMAT_VERSION
from .sparse_algebra import QuaternionAlgebra, RealAlgebra

__all__ = ["ShapeSpace", "Encoding", "FORMAT", "FORMAT_VERSION", "float_array"]

_FLOAT32_BYTES = 4


@dataclass(frozen=True)
class Encoding:
    """Frames expressed in a shape space.

    ``weights``: real ``(frames, K)`` or quaternion ``(frames, K, 4)`` as (w, x, y, z);
    ``centroids``: ``(frames, 3)`` for pca/qpca (the centring rule applied to the input), else None;
    ``e_rms``: E_RMS of (6.1) of the input against ``decode(weights, centroids)``, mass-weighted
    when the space is (as the error curves of ``result.json`` are); ``motions``: with
    ``align="rigid"``, (rotations (frames, 3, 3), translations (frames, 3)) that carry the aligned
    frames back to the input (``decode(weights, centroids, motions)`` gives the input's pose), else None.
    """

    weights: np.ndarray
    centroids: np.ndarray | None
    e_rms: float
    motions: tuple | None = None


def _jsonable(value):
    """Numpy scalars and arrays as plain JSON values (the estimators' parameters)."""
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, (np.integer, np.floating, np.bool_)):
        return value.item()
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    return value


def float_array(value, name: str, shape: tuple) -> np.ndarray:
    """A finite float64 array of exactly ``shape`` (None entries match any length): the one check of
    the numbers a shape space is made of and decodes, here and in
    :func:`qcore.gltf_quaternion.decode_quaternion_frames`."""
    a = np.asarray(value)
    if not (np.issubdtype(a.dtype, np.floating) or np.issubdtype(a.dtype, np.integer)) or a.dtype == bool:
        raise ValueError(f"{name} must be real numbers, got dtype {a.dtype}")
    a = a.astype(np.float64, copy=False)
    if a.ndim != len(shape) or any(want is not None and got != want for got, want in zip(a.shape, shape)):
        want = "(" + ", ".join("any" if s is None else str(s) for s in shape) + ")"
        raise ValueError(f"{name} must have shape {want}, got {a.shape}")
    if not np.isfinite(a).all():
        raise ValueError(f"{name} contains non-finite values")
    return a


class ShapeSpace:
    """The components and preprocessing of one fitted decomposition; see the module docstring.

    Build one with :meth:`from_model` (from a fitted estimator) or :meth:`load` (from ``save``);
    the constructor validates every field.

    Parameters
    ----------
    method : str
        One of the eight method names of DESIGN.md.
    components : array (K, n, 3) or (K, n, 4)
        Real, or quaternion (w, x, y, z), components in input units.
    faces : array (m, 3) of int, optional
        The mesh (for glTF export); not needed to encode or decode.
    center : {"centroid", "mass", "none"}
        pca/qpca: the per-frame centring rule (4.21-4.23).
    masses : array (n,), optional
        pca/qpca: the lumped vertex masses of (4.10) (None: no mass weighting).
    mean : array (n, 3), optional
        pca/qpca: the mean centred frame, when the model subtracted it.
    rest_shape : array (n, 3)
        Sparse methods: the rest shape of (5.3).
    scale, offset, std : float, array (3,), float
        Sparse methods: the preprocessing of section 5.6 (box scale and centre, standard
        deviation), kept as metadata (the components are already in input units).
    eigenvalues, explained_variance_ratio : array (K,), optional
        pca/qpca: the kept eigenvalues and their share of the variance (4.6).
    e_sparsity : float, optional
        Sparse methods: E_sparsity of (7.1)/(7.2).
    params : dict, optional
        The estimator's parameters (JSON values); ``params["align"]`` ("none" when absent) says
        whether frames are rigidly aligned before they are encoded.
    reference : array (n, 3), optional
        align="rigid" (needed then): the pose frames are aligned to (Kabsch).
    rotations, translations : arrays (f, 3, 3) and (f, 3), optional
        align="rigid": the training frames' motions (``frame = aligned @ R.T + t``).
    """

    def __init__(self, method, components, *, faces=None, center=None, masses=None, mean=None, rest_shape=None,
                 scale=None, offset=None, std=None, eigenvalues=None, explained_variance_ratio=None,
                 e_sparsity=None, params=None, reference=None, rotations=None, translations=None):
        if method not in METHODS:
            raise ValueError(f"unknown method {method!r}; choose one of {', '.join(METHODS)}")
        self.method = str(method)
        self.quaternion = method in QUATERNION_METHODS
        self.sparse = method in SPARSE_METHODS
        d = 4 if self.quaternion else 3
        comps = float_array(components, "components", (None, None, d))
        if comps.shape[0] < 1 or comps.shape[1] < 1:
            raise ValueError(f"components must hold at least one component of at least one vertex, got {comps.shape}")
        self.components = comps
        K, n = comps.shape[:2]
        self.faces = None if faces is None else pre.check_faces(faces, n)
        self.params = _jsonable(dict(params or {}))
        try:
            json.dumps(self.params, allow_nan=False)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"params must be JSON values: {exc}") from None
        self.align = check_align(self.params.get("align", "none"))
        self.reference = self.rotations = self.translations = None
        if self.align == "rigid":
            if reference is None:
                raise ValueError("align='rigid' needs the reference pose (n, 3) that frames are aligned to")
            self.reference = float_array(reference, "reference", (n, 3))
            if (rotations is None) != (translations is None):
                raise ValueError("rotations and translations go together (the training frames' motions)")
            if rotations is not None:
                R = float_array(rotations, "rotations", (None, 3, 3))
                self.rotations, self.translations = check_motions((R, float_array(translations, "translations", (len(R), 3))), len(R))
        elif reference is not None or rotations is not None or translations is not None:
            raise ValueError("reference, rotations and translations belong to align='rigid'")

        self.center = self.masses = self.mean = None
        self.rest_shape = self.scale = self.offset = self.std = None
        self.eigenvalues = self.explained_variance_ratio = self.e_sparsity = None
        if self.sparse:
            for name, value in (("center", center), ("masses", masses), ("mean", mean), ("eigenvalues", eigenvalues),
                                ("explained_variance_ratio", explained_variance_ratio)):
                if value is not None:
                    raise ValueError(f"{name} belongs to pca/qpca, not to the sparse method {method}")
            if rest_shape is None:
                raise ValueError(f"{method} needs its rest shape (n, 3)")
            self.rest_shape = float_array(rest_shape, "rest_shape", (n, 3))
            self.scale = None if scale is None else float(float_array(scale, "scale", ()))
            self.offset = None if offset is None else float_array(offset, "offset", (3,))
            self.std = None if std is None else float(float_array(std, "std", ()))
            self.e_sparsity = None if e_sparsity is None else float(float_array(e_sparsity, "e_sparsity", ()))
        else:
            for name, value in (("rest_shape", rest_shape), ("scale", scale), ("offset", offset), ("std", std),
                                ("e_sparsity", e_sparsity)):
                if value is not None:
                    raise ValueError(f"{name} belongs to the sparse methods, not to {method}")
            center = "centroid" if center is None else center
            if center not in pre.CENTERS:
                raise ValueError(f"center must be one of {pre.CENTERS}, got {center!r}")
            self.center = str(center)
            if masses is not None:
                self.masses = float_array(masses, "masses", (n,))
                if (self.masses <= 0).any():
                    raise ValueError("masses must be positive")
            if self.center == "mass" and self.masses is None:
                raise ValueError("center='mass' needs the vertex masses")
            if mean is not None:
                self.mean = float_array(mean, "mean", (n, 3))
            if eigenvalues is not None:
                self.eigenvalues = float_array(eigenvalues, "eigenvalues", (K,))
            if explained_variance_ratio is not None:
                self.explained_variance_ratio = float_array(explained_variance_ratio, "explained_variance_ratio", (K,))
        self._cache = {}

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_model(cls, method: str, model, faces=None) -> "ShapeSpace":
        """The shape space of a fitted estimator of ``method`` (as made by :func:`qcore.methods.make_estimator`).

        ``faces`` default to the sparse models' own; pca/qpca models do not keep them.
        """
        if method not in METHODS:
            raise ValueError(f"unknown method {method!r}; choose one of {', '.join(METHODS)}")
        est_cls, fixed = METHODS[method]
        if type(model) is not est_cls:
            raise ValueError(f"method {method} needs a fitted {est_cls.__name__}, got {type(model).__name__}")
        model._check_fitted()  # sklearn's NotFittedError, a ValueError
        params = {k: v for k, v in model.get_params().items() if k != "n_components"}
        if method in SPARSE_METHODS:
            if not isinstance(params["rest_shape"], (str, numbers.Integral)):
                params["rest_shape"] = "positions"  # given as an array: the rest_shape field holds them
            if bool(model.support_maps) != fixed.get("support_maps", True) or \
                    (model.laplacian is not None) != ("laplacian" in fixed):
                raise ValueError(f"the model's support_maps={model.support_maps}, laplacian={model.laplacian!r} "
                                 f"are not those of {method}")
            return cls(method, model.components_, faces=model.faces_ if faces is None else faces,
                       rest_shape=model.rest_shape_, scale=model.scale_, offset=model.offset_, std=model.std_,
                       e_sparsity=model.e_sparsity(), params=params, **cls._alignment_of(model))
        mean = model.mean_
        if mean is not None and np.shape(mean)[-1] != 3:
            raise ValueError("the model was fitted on general quaternion frames (a mean of 4 parts); "
                             "a shape space holds positions")
        return cls(method, model.components_, faces=faces, center=model.center, masses=model.masses_, mean=mean,
                   eigenvalues=model.eigenvalues_, explained_variance_ratio=model.explained_variance_ratio_,
                   params=params, **cls._alignment_of(model))

    @staticmethod
    def _alignment_of(model) -> dict:
        """The reference and training motions of a fitted model with align="rigid" (else nothing)."""
        if getattr(model, "align", "none") == "none":
            return {}
        return {"reference": model.reference_, "rotations": model.rotations_, "translations": model.translations_}

    @property
    def motions(self):
        """align="rigid": the training frames' (rotations, translations); else None."""
        return None if self.rotations is None else (self.rotations, self.translations)

    # ------------------------------------------------------------------ sizes
    @property
    def n_components(self) -> int:
        return int(self.components.shape[0])

    @property
    def n_vertices(self) -> int:
        return int(self.components.shape[1])

    @property
    def floats_per_vertex(self) -> int:
        """Floats of one component per vertex: 3 real, 4 quaternion (section 6.2.1)."""
        return 4 if self.quaternion else 3

    def __repr__(self) -> str:
        return f"ShapeSpace(method={self.method!r}, n_components={self.n_components}, n_vertices={self.n_vertices})"

    def truncated(self, n_components: int) -> "ShapeSpace":
        """pca/qpca: the space of the first ``n_components`` components (nested, section 4.1.1)."""
        if self.sparse:
            raise ValueError(f"{self.method}'s components are not nested: refit with fewer components instead")
        K = self.n_components
        if isinstance(n_components, bool) or not isinstance(n_components, numbers.Integral) or \
                not 1 <= n_components <= K:
            raise ValueError(f"n_components must be a whole number in 1..{K}, got {n_components!r}")
        k = int(n_components)
        return ShapeSpace(self.method, self.components[:k], faces=self.faces, center=self.center, masses=self.masses,
                          mean=self.mean,
                          eigenvalues=None if self.eigenvalues is None else self.eigenvalues[:k],
                          explained_variance_ratio=(None if self.explained_variance_ratio is None
                                                    else self.explained_variance_ratio[:k]),
                          params=self.params, reference=self.reference, rotations=self.rotations,
                          translations=self.translations)

    # ------------------------------------------------------------------ validation
    def check_frames(self, vertices) -> np.ndarray:
        """Validate frames (frames, n, 3) of this mesh: finite, right vertex count."""
        v = pre.check_vertices(vertices)
        if v.shape[1] != self.n_vertices:
            raise ValueError(f"vertex count mismatch: frames have {v.shape[1]} vertices but the shape space has "
                             f"{self.n_vertices}")
        return v

    def check_weights(self, weights) -> np.ndarray:
        """Validate weights: (frames, K) real or (frames, K, 4) quaternion, finite; float64."""
        if isinstance(weights, QArray):
            weights = weights.to_array()
        w = np.asarray(weights)
        K = self.n_components
        want = (K, 4) if self.quaternion else (K,)
        if w.ndim != 1 + len(want) or w.shape[1:] != want or w.shape[0] < 1:
            shape = "(frames, " + ", ".join(map(str, want)) + ")"
            raise ValueError(f"weight shape: {self.method} weights must have shape {shape}, got {w.shape}")
        if not (np.issubdtype(w.dtype, np.floating) or np.issubdtype(w.dtype, np.integer)) or w.dtype == bool:
            raise ValueError(f"weights must be real numbers, got dtype {w.dtype}")
        w = w.astype(np.float64, copy=False)
        if not np.isfinite(w).all():
            frame = int(np.flatnonzero(~np.isfinite(w).reshape(len(w), -1).all(axis=1))[0])
            raise ValueError(f"weights contain non-finite values (first in frame {frame})")
        return w

    def check_centroids(self, centroids, n_frames: int) -> np.ndarray | None:
        """Validate per-frame centroids (frames, 3) for pca/qpca; the sparse methods have none."""
        if centroids is None:
            return None
        if self.sparse:
            raise ValueError(f"{self.method} reconstructs from its rest shape and takes no centroids")
        c = np.asarray(centroids)
        if c.shape != (n_frames, 3):
            raise ValueError(f"centroids must have shape ({n_frames}, 3), one per frame of the weights, got {c.shape}")
        return float_array(c, "centroids", (n_frames, 3))

    def check_motions(self, motions, n_frames: int):
        """Validate per-frame motions (rotations (frames, 3, 3), translations (frames, 3)) or None."""
        if motions is None:
            return None
        if self.align == "none":
            raise ValueError(f"this {self.method} space was fitted with align='none' and takes no motions")
        return check_motions(motions, n_frames)

    def align_frames(self, vertices):
        """Frames aligned to the reference pose and their motions (align="rigid"), or as they are and None."""
        v = self.check_frames(vertices)
        if self.align == "none":
            return v, None
        R, t = kabsch(v, self.reference, self.masses)
        return unmove(v, R, t), (R, t)

    # ------------------------------------------------------------------ the projection
    def _basis(self) -> QArray:
        """qpca: the components as the (n, K) quaternion matrix U of the estimator."""
        if "basis" not in self._cache:
            self._cache["basis"] = QArray.from_array(self.components).T
        return self._cache["basis"]

    def _algebra(self):
        return QuaternionAlgebra() if self.quaternion else RealAlgebra()

    def _sparse_matrix(self) -> np.ndarray:
        """Sparse methods: the components in the estimator's big-matrix layout (3n, K) or (n, 4K)."""
        if "U" not in self._cache:
            n, K = self.n_vertices, self.n_components
            layout = self.components.transpose(1, 2, 0)  # (n, d, K)
            # quaternion: X[v, p K + k] = part p of u_k[v] (parts side by side); real: X[3 v + c, k]
            shape = (n, 4 * K) if self.quaternion else (3 * n, K)
            self._cache["U"] = np.ascontiguousarray(layout.reshape(shape))
        return self._cache["U"]

    def _sparse_projector(self):
        """(U* U)^+, the least-squares system of (5.26); made once."""
        if "pinv" not in self._cache:
            A = self._algebra()
            self._cache["pinv"] = A.pinvh(A.gram(self._sparse_matrix()))
        return self._cache["pinv"]

    def encode(self, vertices) -> Encoding:
        """Weights (and centroids) of frames (frames, n, 3) of this mesh, and their E_RMS (6.1).

        pca: ``W = U^T M (Y - c)`` (4.19); qpca: ``W = U* M (Y - c)`` (4.17) with pure quaternion
        frames; sparse methods: least squares (5.24-5.26).  Equal to the estimator's ``transform``.
        With align="rigid" the frames are aligned to the reference first (the centroids are those
        of the aligned frames) and ``motions`` holds what puts them back; ``e_rms`` is against the input.
        """
        v, motions = self.align_frames(vertices)
        c = None
        if self.sparse:
            A = self._algebra()
            Y = A.data(v - self.rest_shape[None])
            W = A.weights_array(projection.sparse_weights(A, self._sparse_matrix(), Y, self._sparse_projector()))
        else:
            c = pre.centroids(v, self.center, self.masses)
            Y = v - c[:, None, :]
            if self.mean is not None:
                Y -= self.mean
            if self.quaternion:
                W = projection.quaternion_weights(Y.transpose(2, 0, 1), self._basis(), self.masses).T.to_array()
            else:
                W = projection.real_weights(Y, self.components, self.masses)
        rec = self.decode(W, c)  # in the aligned pose, where ``v`` is too: a rigid motion keeps the error
        return Encoding(weights=W, centroids=c, e_rms=e_rms(v, rec, self.masses), motions=motions)

    def decode(self, weights, centroids=None, motions=None) -> np.ndarray:
        """Frames (frames, n, 3) from weights: ``U W`` (+ mean) (+ centroids) for pca/qpca (4.18),
        ``rest + U W`` for the sparse methods (5.27, 5.28); real parts dropped for quaternions;
        with align="rigid" and ``motions`` = (rotations, translations), each frame then moved back
        to its pose, ``frame @ R.T + t`` (:attr:`motions` for the training weights).

        Equal to the estimator's ``inverse_transform``.
        """
        w = self.check_weights(weights)
        c = self.check_centroids(centroids, len(w))
        m = self.check_motions(motions, len(w))
        frames = self._decode(w, c)
        return frames if m is None else move(frames, *m)

    def nested_decodes(self, weights, centroids=None):
        """pca/qpca: ``(K, self.truncated(K).decode(weights[:, :K], centroids))`` for K = 1..K,
        bit for bit, each K at the cost of its own block of components rather than all K of them
        (:func:`qcore.projection.nested_frames`; the frames in the aligned pose, without motions)."""
        if self.sparse:
            raise ValueError(f"{self.method}'s components are not nested")
        w = self.check_weights(weights)
        c = self.check_centroids(centroids, len(w))
        components = self._basis() if self.quaternion else self.components
        for K, frames in projection.nested_frames(w, components, self.quaternion):
            yield K, self._placed(frames, c)

    def _decode(self, w, c) -> np.ndarray:
        K = self.n_components
        if self.sparse:
            A = self._algebra()
            return projection.sparse_frames(A, self._sparse_matrix(), A.from_weights_array(w, K), self.rest_shape)
        if self.quaternion:
            frames = projection.quaternion_frames(w, self._basis())
        else:
            frames = projection.real_frames(w, self.components)
        return self._placed(frames, c)

    def _placed(self, frames, c) -> np.ndarray:
        """pca/qpca: the reconstructed centred ``frames`` plus the mean frame and the centroids ``c``, in place."""
        if self.mean is not None:  # in place: the frames are the largest array here (same numbers)
            frames += self.mean
        if c is not None:
            projection.shift_frames(frames, c)
        return frames

    # ------------------------------------------------------------------ sizes and compression
    def support_sizes(self) -> np.ndarray:
        """Per component, the number of vertices it moves (nonzero entries), (K,)."""
        return np.count_nonzero(np.any(self.components != 0, axis=-1), axis=1)

    def compression(self, n_frames: int) -> dict:
        """The compression ratio: bytes of basis plus weights against raw float32 frames.

        Everything is counted as float32.  Two costs are reported (DESIGN.md, "glTF output"):

        * ``basis``: the dense components as stored by the method -- 3n floats per real
          component, 4n per quaternion component (section 6.2.1) --, the weights (K or 4K per
          frame) and what decoding also needs: the centroids (3 per frame) and the mean frame for
          pca/qpca, the rest shape (3n) for the sparse methods;
        * ``gltf``: the same as morph targets, where a quaternion component costs four targets of
          3n floats each (12n floats) and four weights per frame, plus the base POSITION (3n) and
          the per-frame node translation (pca/qpca).  For the sparse methods ``gltf.sparse_bytes``
          is the cost with sparse accessors (an index and the values per moved vertex).

        ``ratio`` is raw bytes / compressed bytes (larger is better).
        """
        if isinstance(n_frames, bool) or not isinstance(n_frames, numbers.Integral) or n_frames < 1:
            raise ValueError(f"n_frames must be a positive integer, got {n_frames!r}")
        f, n, K = int(n_frames), self.n_vertices, self.n_components
        q = 4 if self.quaternion else 1
        raw = f * n * 3 * _FLOAT32_BYTES
        if self.sparse:
            other = 3 * n
        else:
            other = 3 * f + (3 * n if self.mean is not None else 0)
        basis_floats = K * n * self.floats_per_vertex
        weight_floats = f * K * q
        basis_bytes = _FLOAT32_BYTES * (basis_floats + weight_floats + other)
        target_floats = K * q * 3 * n
        gltf_other = 3 * n + (0 if self.sparse else 3 * f)
        gltf_bytes = _FLOAT32_BYTES * (target_floats + weight_floats + gltf_other)
        out = {
            "n_frames": f, "n_vertices": n, "n_components": K, "raw_bytes": raw,
            "basis": {"floats_per_component": self.floats_per_vertex * n, "basis_floats": basis_floats,
                      "weights_floats": weight_floats, "other_floats": other, "bytes": basis_bytes,
                      "ratio": raw / basis_bytes},
            "gltf": {"morph_targets": K * q, "floats_per_component": 3 * n * q, "target_floats": target_floats,
                     "weights_floats": weight_floats, "other_floats": gltf_other, "bytes": gltf_bytes,
                     "ratio": raw / gltf_bytes},
        }
        if self.sparse:
            index_bytes = 2 if n <= 65536 else 4
            nnz = self.support_sizes()
            per_component = np.minimum(nnz * (index_bytes + q * 3 * _FLOAT32_BYTES), q * 3 * n * _FLOAT32_BYTES)
            sparse_bytes = int(per_component.sum()) + _FLOAT32_BYTES * (weight_floats + gltf_other)
            out["gltf"]["sparse_bytes"] = sparse_bytes
            out["gltf"]["sparse_ratio"] = raw / sparse_bytes
            out["gltf"]["moved_vertices"] = nnz.tolist()
        return out

    # ------------------------------------------------------------------ persistence (qcore.shape_space_file)
    def to_arrays(self) -> dict:
        """The arrays of the ``.npz`` (float64, int64, bool or unicode; optional fields left out)."""
        return _file.to_arrays(self)

    def save(self, path) -> None:
        """Write the space to ``path`` as an uncompressed ``.npz`` (no pickles), atomically."""
        _file.save(self, path)

    @classmethod
    def load(cls, path) -> "ShapeSpace":
        """Read a space written by :meth:`save`; ValueError says what is wrong with a bad file."""
        return _file.load(cls, path)

    @classmethod
    def from_arrays(cls, arrays: dict, source: str = "shape space") -> "ShapeSpace":
        """Rebuild from the arrays of :meth:`to_arrays` (validated)."""
        return _file.from_arrays(cls, arrays, source)
