"""A shape space as glTF 2.0 morph targets (DESIGN.md, "glTF output"), and the independent read-back.

:func:`write_basis_glb` writes one GLB whose mesh, base POSITION plus morph targets, reproduces
every training frame, with an animation that replays the training sequence:

* **Targets.**  A real component ``u`` is one target.  A quaternion component ``u`` is four: the
  vector parts of ``u``, ``u i``, ``u j`` and ``u k``, because for a weight ``w = a + b i + c j + d k``

      Im(u w) = a Im(u) + b Im(u i) + c Im(u j) + d Im(u k),

  so a frame ``Im(Σ_k u_k w_k)`` (4.18, section 4.3) is a plain linear blend of targets with the
  four parts of each quaternion weight as morph weights.  With ``u = (u0, u1, u2, u3)``:
  ``Im(u) = (u1, u2, u3)``, ``Im(u i) = (u0, u3, -u2)``, ``Im(u j) = (-u3, u0, u1)``,
  ``Im(u k) = (u2, -u1, u0)``.  ``mesh.extras.targetNames`` names them ``c0`` ... (real) or
  ``c0.w, c0.x, c0.y, c0.z, c1.w, ...`` (quaternion; ``cK`` is ``components[K]`` and the suffix
  the part of its weight that drives the target).
* **Base POSITION.**  It must render sensibly with all morph weights at zero (the glTF default).
  For the sparse methods that is the rest shape of (5.3): frames are ``rest + U W`` (5.27), so
  the animated weights are the method's own weights.  For pca/qpca zero weights give the zero
  shape (all vertices at the origin, the mean shape lives in the first component, section 6.2.2),
  so the base is the reconstruction of training frame 0 (centred), and the animation carries the
  weights relative to frame 0's, ``w_i - w_0`` -- by linearity ``base + Σ (w_i - w_0) t = U w_i``.
  ``extras.qshape.base`` records the choice and ``w_0``, so absolute weights are ``animated + w_0``.
* **Animation.**  One clip of ``frames`` keyframes at ``fps``: the morph weights and, for
  pca/qpca, the per-frame centroid (4.21) as the translation of the node (the node's static
  translation is frame 0's centroid, so the file shows training frame 0 without the animation).
* **Sparse components** (the SPLOCS family) move few vertices: each target whose sparse accessor
  (an index and the values per moved vertex) is smaller than a dense one is stored that way; the
  four targets of a quaternion component share one index list.
* **Compact variants** (``compact=``): ``"quantized"`` stores the base and targets as integers
  (KHR_mesh_quantization): positions ``o + s q`` with the dequantization ``s, o`` as the mesh
  node's scale and translation (its parent node carries the animated centroid), target m as
  ``q_m = round(t_m / d_m)`` in 8 or 16 bits, with ``d_m / s`` folded into its animated weight.
  The steps spend an ``error_budget`` (the E_RMS the file may add to the exact reconstruction)
  equally over the base and the weighted targets (:func:`qcore.glb.choose_steps`), so a 1e-3
  model gets far fewer bits than a 1e-6 one; without a budget every range gets 16 bits.
  Integer, not normalized, attributes keep the file meaningful to readers that ignore
  ``normalized`` (trimesh).  ``"meshopt"`` additionally compresses every buffer view with
  EXT_meshopt_compression (meshoptimizer's codecs, the triangles in vertex-cache order and the
  weights through the EXPONENTIAL filter).  The E_RMS of the file's frames against the exact
  reconstruction, as measured on the quantized numbers, is in ``extras.qshape.quantization``
  and in the returned :class:`GlbInfo`.

``extras.qshape`` also holds the method, eigenvalues or sparsity, the parameters and the
preprocessing (rest shape -- the base accessor --, box scale and offset, standard deviation,
centroids).  No normals are written: morph targets would have to carry normal deltas for them to
stay right while animating, and renderers (three.js) shade a mesh without normals flat.

:func:`qcore.gltf_read.read_basis_frames` rebuilds every keyframe from the file's own accessors with pygltflib
(base + Σ weight × target, then the node transforms with the animated translation) -- the
independent check of a written file.
"""

from __future__ import annotations

import json
import math
import numbers
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from . import glb as G
from .atomic import write_bytes_atomic
from .gltf_mesh import merge_extras, write_indices, write_times  # noqa: F401  (re-exported)
from .gltf_quantize import (  # noqa: F401  (re-exported for gltf_quaternion and the tests)
    Residual, _bits, _prefix, frame_errors, input_errors, quantize_frames, vector_stats,
)
from .rigid import node_motion, unmove
from .projection import shift_frames
from .shape_space import ShapeSpace

__all__ = ["write_basis_glb", "encode_basis_glb", "basis_targets",
           "GlbInfo", "COMPACT", "check_file_args", "budget_of", "NestedWork"]

COMPACT = (None, "quantized", "meshopt")
_POINTS, _TRIANGLES = 0, 4


@dataclass(frozen=True)
class GlbInfo:
    """What :func:`write_basis_glb` (or :func:`qcore.gltf_quaternion.write_quaternion_glb`) wrote.

    ``bytes``: file size; ``n_targets``: morph targets (quaternion file: stored components);
    ``sparse_targets``: those stored as sparse accessors; ``e_rms`` / ``max_error``: E_RMS (6.1)
    and the largest vertex error of the file's frames (as the file's numbers give them) against
    ``space.decode(weights, centroids)`` -- float32 rounding for the plain file, the quantization
    error for the compact ones; ``bits``: the largest integer magnitude's bits per stored vector
    (None for float files); ``input_e_rms``: E_RMS of the file's frames against the ``reference``
    frames it was written with (the input sequence), else None.  ``path`` is None for a file
    encoded in memory.
    """

    path: Path | None
    bytes: int
    compact: str | None
    n_targets: int
    sparse_targets: int
    e_rms: float
    max_error: float
    bits: list | None = None
    input_e_rms: float | None = None


# --------------------------------------------------------------------------------------------
# targets


def basis_targets(space: ShapeSpace) -> tuple[np.ndarray, list[str]]:
    """The morph target displacements (M, n, 3) of a shape space and their names.

    Real: target k is component k.  Quaternion: targets 4k..4k+3 are Im(u), Im(u i), Im(u j),
    Im(u k) of component k, driven by the w, x, y, z parts of its weight.
    """
    U = space.components
    K = space.n_components
    if not space.quaternion:
        return np.array(U, order="C"), [f"c{k}" for k in range(K)]
    return quaternion_targets(U), [f"c{k}.{p}" for k in range(K) for p in "wxyz"]


def quaternion_targets(u: np.ndarray) -> np.ndarray:
    """Im(u), Im(u i), Im(u j), Im(u k) of each quaternion vector u (K, n, 4): (4K, n, 3) in C order.

    With u = (u0, u1, u2, u3): Im(u) = (u1, u2, u3), Im(u i) = (u0, u3, -u2), Im(u j) = (-u3, u0, u1),
    Im(u k) = (u2, -u1, u0), so that Im(u w) = a Im(u) + b Im(u i) + c Im(u j) + d Im(u k) for
    w = a + b i + c j + d k (the product of section 3.1, linear in w).  C order because the
    products with the weights take the rows as one matrix.
    """
    K, n = u.shape[:2]
    T = np.empty((K, 4, n, 3), dtype=np.result_type(u.dtype, np.float32))
    for row, parts in enumerate((((1, 1), (2, 1), (3, 1)), ((0, 1), (3, 1), (2, -1)),
                                 ((3, -1), (0, 1), (1, 1)), ((2, 1), (1, -1), (0, 1)))):
        for axis, (part, sign) in enumerate(parts):  # (part of u, sign) of each coordinate
            np.multiply(u[..., part], sign, out=T[:, row, :, axis])
    return T.reshape(4 * K, n, 3)


# --------------------------------------------------------------------------------------------
# writing


def check_file_args(space, weights, centroids, fps, extras):
    """Validate what every qshape file is written from: the space, weights, centroids, fps, extras."""
    if not isinstance(space, ShapeSpace):
        raise ValueError(f"space must be a ShapeSpace, got {type(space).__name__}")
    if isinstance(fps, bool) or not isinstance(fps, numbers.Real) or not (math.isfinite(fps) and fps > 0):
        raise ValueError(f"fps must be a positive number, got {fps!r}")
    w = space.check_weights(weights)
    c = space.check_centroids(centroids, len(w))
    if extras is not None:
        if not isinstance(extras, dict):
            raise ValueError(f"extras must be a dict of JSON values, got {type(extras).__name__}")
        try:
            json.dumps(extras, allow_nan=False)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"extras must be JSON values: {exc}") from None
    return w, c


def budget_of(error_budget) -> float | None:
    """The error budget argument: None, or a finite number >= 0 (0 means the finest steps)."""
    if error_budget is None:
        return None
    if isinstance(error_budget, bool) or not isinstance(error_budget, numbers.Real) or \
            not (math.isfinite(error_budget) and error_budget >= 0):
        raise ValueError(f"error_budget must be a finite number >= 0 (an E_RMS), got {error_budget!r}")
    return float(error_budget)


def base_and_animation(space: ShapeSpace, w: np.ndarray, flat: np.ndarray, exact: np.ndarray, c):
    """The shape every file shows with zero weights, and the weights its animation plays.

    Sparse methods: the rest shape and their own weights (frames are rest + U W, 5.27).
    pca/qpca: zero weights would give the zero shape (the first component carries the mean shape,
    section 6.2.2), so the base is training frame 0 reconstructed (centred) and the animation
    holds ``w_i - w_0``; by linearity ``base + Σ (w_i - w_0) t = U w_i``.
    ``exact`` is ``space.decode(w, c)``.  Returns (base (n, 3), animated weights like ``flat``, w_0
    or None, base kind).
    """
    if space.sparse:
        return space.rest_shape, flat, None, "rest_shape"
    base_weights = flat[0].copy()
    base = exact[0] if c is None else exact[0] - c[0]  # U w_0 (+ mean): frame 0 without its centroid
    return base, flat - base_weights[None], base_weights, "frame0_reconstruction"


class NestedWork:
    """What the files of nested models share: pca/qpca at K = 1..K_max (rate_distortion).

    The model at K is the first K components of the largest, so its morph targets (and its
    quaternion components) are the first rows of the largest model's, and their statistics
    (:func:`vector_stats`) are the first rows of its statistics; the input frames need unmoving
    (align="rigid") once, and the triangles reordering once.  Pass it as ``nested=`` to
    :func:`encode_basis_glb` / :func:`qcore.gltf_quaternion.encode_quaternion_glb` for any
    ``space.truncated(K)`` of ``space`` and the same ``reference`` and ``motions``: the files are
    byte for byte those written without it.
    """

    def __init__(self, space: ShapeSpace, reference=None, motions=None):
        if space.sparse:
            raise ValueError(f"{space.method}'s components are not nested")
        self.components = space.components
        self.targets, self.names = basis_targets(space)
        self.target_stats = vector_stats(self.targets)
        self.component_stats = vector_stats(self.components) if space.quaternion else None
        self.reference, self.motions = reference, motions
        self.unmoved = None if motions is None or reference is None else unmove(reference, *motions)
        self._residual = None

    def residual(self, exact, masses) -> Residual | None:
        """The :class:`Residual` of the (unmoved) reference and ``exact``, kept for the next file
        of the same K (the compact and the quaternion files share it)."""
        if self.reference is None:
            return None
        if self._residual is None or self._residual.exact is not exact:
            self._residual = Residual(self.reference if self.unmoved is None else self.unmoved, exact, masses)
        return self._residual

    def check(self, space: ShapeSpace, reference, motions) -> int:
        """The K of ``space``, after checking that it is a truncation of the nested model."""
        K = space.n_components
        if space.quaternion != (self.component_stats is not None) or K > len(self.components) or \
                not np.array_equal(space.components, self.components[:K]):
            raise ValueError("nested: the space is not a truncation of the model the shared work was made for")
        if reference is not self.reference or motions is not self.motions:
            raise ValueError("nested: give the reference frames and motions the shared work was made with")
        return K


def encode_basis_glb(space: ShapeSpace, weights, centroids=None, *, compact=None, error_budget=None, extras=None,
                     fps: float = 24.0, reference=None, exact=None, measure: bool = True,
                     motions=None, nested: NestedWork | None = None) -> tuple[bytes, GlbInfo]:
    """The GLB of ``space`` with the training ``weights`` (and pca/qpca ``centroids``), in memory.

    See the module docstring for the layout.  ``compact``: None (float32), ``"quantized"``
    (KHR_mesh_quantization) or ``"meshopt"`` (quantized plus EXT_meshopt_compression, the
    weights EXPONENTIAL-filtered).  ``error_budget``: the E_RMS (6.1) that quantization may add
    against ``space.decode(weights, centroids)``; the integer widths follow from it (see
    :mod:`qcore.glb`); None: 16-bit integers.  ``extras``: more JSON values for
    ``mesh.extras.qshape``; they may not replace the keys written here.  ``reference``: the input
    frames (f, n, 3), to measure the file against them too (``GlbInfo.input_e_rms``); ``exact``:
    ``space.decode(weights, centroids)`` when the caller already has it.  ``measure=False`` skips
    measuring a float32 file's rounding error (``e_rms`` and ``max_error`` are then NaN) when only
    its bytes are wanted; quantized files are always measured (their steps depend on it).
    ``motions``: align="rigid" spaces, the frames' (rotations, translations) (``space.motions`` for
    the training weights); the root node's animated rotation and translation then put every frame
    back in its pose (``reference`` is the input in its own pose; ``exact`` stays the aligned decode).
    ``nested``: the :class:`NestedWork` of a larger model that ``space`` truncates (the same file,
    sooner).
    """
    K_nested = None if nested is None else nested.check(space, reference, motions)
    w, c = check_file_args(space, weights, centroids, fps, extras)
    motions = space.check_motions(motions, len(w))
    if motions is not None and reference is not None:
        # measured where the mesh node's frames are: a rigid motion keeps E_RMS
        reference = nested.unmoved if nested is not None else unmove(reference, *motions)
    if compact not in COMPACT:
        raise ValueError(f"compact must be one of {COMPACT}, got {compact!r}")
    budget = budget_of(error_budget)
    if compact == "meshopt":
        G.meshopt_module()
    f, n = len(w), space.n_vertices
    if nested is None:
        T, names = basis_targets(space)
        stats = None
    else:
        M = K_nested * (4 if space.quaternion else 1)
        T, names, stats = nested.targets[:M], nested.names[:M], _prefix(nested.target_stats, M)
    M = len(T)
    flat = w.reshape(f, M)
    quantized = compact in ("quantized", "meshopt")
    if exact is None:  # a float32 file left unmeasured needs frame 0 alone (its base shape)
        exact = space.decode(w, c) if quantized or measure else space.decode(w[:1], None if c is None else c[:1])
    base, anim, base_weights, base_kind = base_and_animation(space, w, flat, exact, c)
    trans32 = None if c is None else G.to_float32(c)

    compress = compact == "meshopt"
    b = G.Builder()
    quant_info, bits = None, None
    if quantized:
        Q = quantize_frames(base, T, anim, exact, trans32, space.masses, budget,
                            lambda a, q: (a @ q.reshape(M, -1)).reshape(f, n, 3), compress, reference=reference,
                            stats=stats, residual=None if nested is None else nested.residual(exact, space.masses))
        # a model more exact than 16-bit integers can hold keeps float32 numbers (meshopt still applies)
        quantized = Q["within_budget"]
    if quantized:
        base_store, targets_store, anim32 = Q["base_q"], Q["q"], Q["anim_local"]
        file_erms, max_error, input_erms = Q["e_rms"], Q["max_error"], Q["input_e_rms"]
        bits = Q["bits"]
    else:
        base32, T32, anim32 = G.to_float32(base), G.to_float32(T), G.to_float32(anim)
        file_erms = max_error = math.nan
        input_erms = None
        if measure:
            predicted = (anim32.astype(float) @ T32.reshape(M, -1).astype(float)).reshape(f, n, 3)
            predicted += base32[None]
            if trans32 is not None:
                shift_frames(predicted, trans32)
            file_erms, max_error = frame_errors(exact, predicted, space.masses)
            input_erms = None if reference is None else input_errors(reference, predicted, space.masses)
        base_store, targets_store = base32, T32
    bounds = None  # the targets' accessor bounds, known without a pass over them
    if stats is not None:
        bounds = (Q["lo_q"], Q["hi_q"]) if quantized else (stats["lo"].astype(np.float32), stats["hi"].astype(np.float32))

    # ---- geometry
    position = b.integer_attribute(base_store) if quantized else b.float_attribute(base_store)
    primitive = {"attributes": {"POSITION": position}, "mode": _TRIANGLES if space.faces is not None else _POINTS}
    if space.faces is not None:
        primitive["indices"] = write_indices(b, space.faces, n, compress)
    target_accessors, n_sparse = _write_targets(b, space, targets_store, quantized, bounds)
    primitive["targets"] = [{"POSITION": a} for a in target_accessors]

    # ---- animation
    mesh_node = 1 if quantized else 0
    t_acc = write_times(b, f, fps)
    # the weights as a decoder rebuilds them (EXPONENTIAL-filtered in the meshopt file)
    w_acc, _ = b.filtered_floats(anim32.reshape(-1, 1), Q["weight_bits"] if compress else 23, "Separate", compress)
    samplers = [{"input": t_acc, "output": w_acc, "interpolation": "LINEAR"}]
    channels = [{"sampler": 0, "target": {"node": mesh_node, "path": "weights"}}]
    root = {"name": "qshape"}
    root_channels(b, root, samplers, channels, t_acc, c, motions)
    nodes = [root]
    if quantized:
        root["children"] = [1]
        nodes.append({"name": "qshape-basis", "mesh": 0, "translation": [float(x) for x in Q["offset"]],
                      "scale": [float(Q["step"])] * 3})
        quant_info = {
            "scheme": "KHR_mesh_quantization",
            "position": "BYTE or SHORT (integer), position = node.translation + node.scale * value",
            "node_scale": float(Q["step"]), "node_translation": [float(x) for x in Q["offset"]],
            "target_steps": Q["steps"].tolist(), "target_bits": bits,
            "weight_factors": "animated weight = weight * target_step / node_scale",
            "weight_mantissa_bits": int(Q["weight_bits"]) if compress else 23,
            "error_budget": budget, "e_rms": file_erms, "max_error": max_error,
        }
    else:
        root["mesh"] = 0

    qshape = _extras(space, f, fps, names, base_kind, base_weights, c, quant_info, n_sparse, compact)
    if motions is not None:
        qshape["alignment"] = {
            "align": "rigid",
            "note": "the fit saw every frame rigidly aligned to the reference (Kabsch); the root node's animated "
                    "rotation R_i and translation put frame i back in its pose: frame i = R_i (mesh frame i) + "
                    "translation_i",
        }
    merge_extras(qshape, extras)
    doc = {
        "asset": {"version": "2.0", "generator": f"qshape {_version()} (qcore.gltf_write)"},
        "scene": 0,
        "scenes": [{"name": "qshape", "nodes": [0]}],
        "nodes": nodes,
        "meshes": [{"name": f"{space.method} basis", "primitives": [primitive], "weights": [0.0] * M,
                    "extras": {"targetNames": names, "qshape": qshape}}],
        "animations": [{"name": "training", "samplers": samplers, "channels": channels}],
    }
    if quantized:
        doc["extensionsUsed"] = ["KHR_mesh_quantization"]
        doc["extensionsRequired"] = ["KHR_mesh_quantization"]
    data = G.glb(doc, b, compress)
    return data, GlbInfo(path=None, bytes=len(data), compact=compact, n_targets=M, sparse_targets=n_sparse,
                         e_rms=file_erms, max_error=max_error, bits=bits, input_e_rms=input_erms)


def root_channels(b: G.Builder, root: dict, samplers: list, channels: list, t_acc: int, c, motions) -> None:
    """The root node's animated translation -- the centroid (pca/qpca), or with ``motions`` (align=
    "rigid") ``R c + t`` -- and rotation ``R`` (glTF (x, y, z, w)), as samplers and channels; the
    node's static translation and rotation are frame 0's."""
    if motions is None:
        if c is None:
            return
        rotation, translation = None, c
    else:
        rotation, translation = node_motion(motions, c)
    tr32 = G.to_float32(translation)
    tr_acc, _ = b.filtered_floats(tr32, 23, "Separate", False)
    samplers.append({"input": t_acc, "output": tr_acc, "interpolation": "LINEAR"})
    channels.append({"sampler": len(samplers) - 1, "target": {"node": 0, "path": "translation"}})
    root["translation"] = [float(x) for x in tr32[0]]
    if rotation is not None:
        rot32 = G.to_float32(rotation)
        rot_acc, _ = b.filtered_floats(rot32, 23, "Separate", False)
        samplers.append({"input": t_acc, "output": rot_acc, "interpolation": "LINEAR"})
        channels.append({"sampler": len(samplers) - 1, "target": {"node": 0, "path": "rotation"}})
        root["rotation"] = [float(x) for x in rot32[0]]


def write_basis_glb(path, space: ShapeSpace, weights, centroids=None, *, compact=None, error_budget=None,
                    extras=None, fps: float = 24.0, reference=None, motions=None, measure: bool = True) -> GlbInfo:
    """Write :func:`encode_basis_glb`'s file to ``path``, atomically; returns its :class:`GlbInfo`."""
    data, info = encode_basis_glb(space, weights, centroids, compact=compact, error_budget=error_budget,
                                  extras=extras, fps=fps, reference=reference, motions=motions, measure=measure)
    path = write_bytes_atomic(path, data)
    return GlbInfo(**{**info.__dict__, "path": Path(path)})


#: the last few meshes' triangles in vertex-cache order: digest of the faces -> indices
def _write_targets(b: G.Builder, space: ShapeSpace, T: np.ndarray, quantized: bool,
                   bounds=None) -> tuple[list[int], int]:
    """One POSITION accessor per target: dense, sparse (SPLOCS family, when smaller) or empty (zeros).

    ``bounds``: (lo, hi) (M, 3), the targets' per-coordinate min and max as stored (dense spaces)."""
    M, n = T.shape[:2]
    q = M // space.n_components
    small = n <= 65536
    out, n_sparse = [], 0
    for k in range(space.n_components):
        block = T[q * k: q * (k + 1)]  # the q targets of component k
        if bounds is None:
            kind, dtype, size = G.integer_type(block) if quantized else (G.FLOAT, "<f4", 4)
            moves = block.any()
        else:
            lo, hi = bounds[0][q * k: q * (k + 1)], bounds[1][q * k: q * (k + 1)]
            peak = max(float(-lo.min()), float(hi.max()))
            kind, dtype, size = ((G.BYTE, "<i1", 1) if peak <= 127 else (G.SHORT, "<i2", 2)) if quantized \
                else (G.FLOAT, "<f4", 4)
            moves = bool(lo.any() or hi.any())
        if not moves:
            for _ in range(q):  # no bufferView: all zeros
                out.append(b.accessor(componentType=kind, count=n, type="VEC3", min=[0] * 3 if quantized else [0.0] * 3,
                                      max=[0] * 3 if quantized else [0.0] * 3))
            continue
        if not space.sparse:
            out.extend(b.attributes(block, integer=quantized, bounds=None if bounds is None else (lo, hi)))
            continue
        moved = np.flatnonzero(np.any(block != 0, axis=(0, 2)))
        dense_row = -(-3 * size // 4) * 4
        sparse_cost = moved.size * ((2 if small else 4) + q * 3 * size)
        if sparse_cost >= q * n * dense_row:
            out.extend(b.attributes(block, integer=quantized))
            continue
        idx = moved.astype("<u2" if small else "<u4")
        i_view = b.view(idx.tobytes())
        for t in block:
            values = t[moved]
            v_view = b.view(values.astype(dtype).tobytes())
            lo, hi = values.min(axis=0), values.max(axis=0)
            if moved.size < n:  # the untouched vertices are zeros
                lo, hi = np.minimum(lo, 0), np.maximum(hi, 0)
            out.append(b.accessor(componentType=kind, count=n, type="VEC3",
                                  sparse={"count": int(moved.size),
                                          "indices": {"bufferView": i_view, "componentType": G.USHORT if small else G.UINT},
                                          "values": {"bufferView": v_view}},
                                  min=G.bound(lo, quantized), max=G.bound(hi, quantized)))
            n_sparse += 1
    return out, n_sparse


def _extras(space, f, fps, names, base_kind, base_weights, centroids, quant_info, n_sparse, compact) -> dict:
    """``mesh.extras.qshape``: what the file is and what reproduces its frames."""
    qshape = {
        "format": "qshape.basis", "version": 1,
        "method": space.method, "quaternion": space.quaternion,
        "n_components": space.n_components, "n_vertices": space.n_vertices, "n_frames": f,
        "n_targets": len(names), "sparse_targets": n_sparse, "compact": compact,
        "targets": ("cK = Im(u_K), driven by the weight of component K" if not space.quaternion else
                    "cK.w, cK.x, cK.y, cK.z = Im(u_K), Im(u_K i), Im(u_K j), Im(u_K k), driven by the w, x, y, z "
                    "parts of component K's quaternion weight: Im(u w) = a Im(u) + b Im(u i) + c Im(u j) + d Im(u k)"),
        "params": space.params,
        "animation": {"name": "training", "fps": float(fps), "frames": f,
                      "weights": "relative to base.weights" if base_weights is not None else "the method's weights"},
    }
    if base_kind == "rest_shape":
        qshape["base"] = {"kind": "rest_shape", "weights": None,
                          "why": "frames are rest + U W (5.27): zero morph weights show the rest shape"}
    else:
        qshape["base"] = {"kind": "frame0_reconstruction", "frame": 0, "weights": base_weights.tolist(),
                          "why": "zero weights would collapse the mesh to the origin (the first component carries "
                                 "the mean shape); the base is training frame 0 reconstructed (centred) and the "
                                 "animation holds w_i - w_0, so absolute weights are animated + base.weights"}
    if space.sparse:
        qshape["sparsity"] = space.params.get("sparsity")
        qshape["e_sparsity"] = space.e_sparsity
        qshape["preprocessing"] = {
            "rest_shape": "the base POSITION", "rest_shape_rule": space.params.get("rest_shape"),
            "scale": space.scale, "offset": None if space.offset is None else space.offset.tolist(), "std": space.std,
            "note": "components and weights are in input units; scale, offset and std are the fit's normalization "
                    "(section 5.6)",
        }
    else:
        qshape["eigenvalues"] = None if space.eigenvalues is None else space.eigenvalues.tolist()
        qshape["explained_variance_ratio"] = (None if space.explained_variance_ratio is None
                                              else space.explained_variance_ratio.tolist())
        qshape["preprocessing"] = {
            "center": space.center, "mass_weighted": space.masses is not None,
            "subtract_mean": space.mean is not None,
            "mean": "added into the base POSITION" if space.mean is not None else None,
            "centroids": None if centroids is None else "the root node's translation per frame (the animation, or the quaternion file's translations)",
            "note": "frame i = U w_i (+ mean) + centroid_i; the centroid is the node translation (4.21)",
        }
    qshape["quantization"] = quant_info
    return qshape


def _version() -> str:
    from . import __version__

    return __version__
