"""``basis.quaternion.glb``: a quaternion shape space at its native cost, 4 n numbers per component.

In standard glTF a quaternion component u costs four morph targets (12 n floats, see
:mod:`qcore.gltf_write`).  This file stores u itself, for a runtime that does the quaternion
product: the layout is the contract of DESIGN.md ("glTF output")::

    mesh.primitives[0].attributes.POSITION        the base shape (what any viewer shows)
    mesh.primitives[0].extensions.QSHAPE_quaternion_basis = {
      "components":   [a_0, ..., a_{K-1}],  accessor per component: VEC4, count n, (w, x, y, z)
      "scales":       [s_0, ..., s_{K-1}],  u_k = s_k * value (the accessors hold integers)
      "weights":      a_w,                  VEC4, count f*K, frame-major: element t*K + k is w_{t,k}
      "times":        a_t,                  SCALAR, count f, seconds
      "translations": a_c                   optional VEC3, count f: the frame's centroid, added last
      "rotations":    a_r                   optional VEC4, count f, (x, y, z, w): align="rigid" only
    }
    frame t = node(POSITION + Σ_k Im(u_k ⊗ w_{t,k})) + c_t            (R_t node(...) + c_t with rotations)

With ``align="rigid"`` the frames were fitted rigidly aligned to a reference: ``rotations`` holds
each frame's rotation R_t (also the root node's animated rotation in basis.glb) and
``translations`` ``R_t c + t`` (the centroid c, if any, carried by the motion), so the file
replays the original global motion.

with the Hamilton product of section 3.1 and the basis on the left as in (4.17); ``node`` is the
mesh node's dequantization (translation and uniform scale, as in the compact file), applied to
the summed positions before the centroid.  The base and the weights are those of the compact
file (:func:`qcore.gltf_write.base_and_animation`): for qpca the base is training frame 0
reconstructed and the weights are ``w_t - w_0`` (``extras.qshape.base.weights`` holds ``w_0``);
for the quaternion SPLOCS family the base is the rest shape and the weights are the method's.

The numbers are quantized to an error budget exactly like the compact file's (one step per
component, :func:`qcore.glb.choose_steps`: a quaternion weight w moves a frame by
``|Im(δu ⊗ w)|``, whose mean square is ``d² |w|² / 4`` for a step d, the same as a real target's)
and every view is EXT_meshopt_compression-compressed, the weights through the EXPONENTIAL filter
with one exponent per quaternion.  The extension is listed in ``extensionsUsed`` only, so a
viewer that does not know it shows the base shape.

:func:`read_quaternion_basis` reads a file back with pygltflib and meshoptimizer's decoder,
checking the layout, and :func:`decode_quaternion_frames` replays it (the reference decoder; the
GPU one is ``clients/three/quaternion-basis.js``).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from . import glb as G
from .atomic import write_bytes_atomic
from .gltf_write import (GlbInfo, NestedWork, _extras, _prefix, _version, base_and_animation, budget_of,
                         check_file_args, frame_errors, input_errors, quantize_frames, quaternion_targets,
                         write_indices)
from .gltf_mesh import merge_extras
from .rigid import node_motion, unmove
from .projection import shift_frames
from .shape_space import ShapeSpace, float_array

__all__ = ["EXTENSION", "encode_quaternion_glb", "write_quaternion_glb", "read_quaternion_basis",
           "decode_quaternion_frames", "QuaternionBasisFile", "im_products"]

EXTENSION = "QSHAPE_quaternion_basis"


def im_products(u: np.ndarray, w: np.ndarray) -> np.ndarray:
    """``Σ_k Im(u_k ⊗ w_{t,k})`` for components u (K, n, 4) and weights w (f, K, 4): (f, n, 3).

    The Hamilton product's vector part, linear in w = a + b i + c j + d k:
    ``Im(u w) = a Im(u) + b Im(u i) + c Im(u j) + d Im(u k)`` with ``Im(u i) = (u0, u3, -u2)``,
    ``Im(u j) = (-u3, u0, u1)``, ``Im(u k) = (u2, -u1, u0)`` (:func:`qcore.gltf_write.quaternion_targets`)
    -- one real GEMM.
    """
    K, n = u.shape[:2]
    f = len(w)
    return (w.reshape(f, 4 * K) @ quaternion_targets(u).reshape(4 * K, n * 3)).reshape(f, n, 3)


def encode_quaternion_glb(space: ShapeSpace, weights, centroids=None, *, error_budget=None, extras=None,
                          fps: float = 24.0, reference=None, exact=None, motions=None,
                          nested: NestedWork | None = None) -> tuple[bytes, GlbInfo]:
    """The ``basis.quaternion.glb`` of a quaternion ``space`` and its training ``weights``, in memory.

    ``error_budget``: the E_RMS (6.1) the file may add to ``space.decode(weights, centroids)``
    (None: 16-bit integers).  ``extras``: more JSON values for ``mesh.extras.qshape``;
    ``reference``: the input frames, to measure the file against them (``GlbInfo.input_e_rms``);
    ``exact``: ``space.decode(weights, centroids)`` when the caller already has it; ``motions``:
    align="rigid", the frames' (rotations, translations), written as ``rotations``/``translations``;
    ``nested``: the :class:`qcore.gltf_write.NestedWork` of a larger model that ``space`` truncates
    (the same file, sooner).
    """
    K_nested = None if nested is None else nested.check(space, reference, motions)
    w, c = check_file_args(space, weights, centroids, fps, extras)
    motions = space.check_motions(motions, len(w))
    if motions is not None and reference is not None:
        reference = nested.unmoved if nested is not None else unmove(reference, *motions)
    if not space.quaternion:
        raise ValueError(f"{space.method} is a real method: basis.quaternion.glb holds quaternion components")
    budget = budget_of(error_budget)
    f, n, K = len(w), space.n_vertices, space.n_components
    flat = w.reshape(f, 4 * K)
    exact = space.decode(w, c) if exact is None else exact
    base, anim, base_weights, base_kind = base_and_animation(space, w, flat, exact, c)
    anim = anim.reshape(f, K, 4)
    trans32 = None if c is None else G.to_float32(c)
    stats = None if nested is None else _prefix(nested.component_stats, K_nested)
    Q = quantize_frames(base, space.components, anim, exact, trans32, space.masses, budget,
                        lambda a, u: im_products(u, a), True, fold_steps=False, reference=reference, stats=stats,
                        residual=None if nested is None else nested.residual(exact, space.masses))
    bounds = None if stats is None else (Q["lo_q"], Q["hi_q"])
    if not Q["within_budget"]:  # more exact than 16-bit integers: float32 numbers, still meshopt-compressed
        Q = _float_numbers(base, space.components, anim, exact, trans32, space.masses, reference)
        bounds = None if stats is None else (stats["lo"].astype(np.float32), stats["hi"].astype(np.float32))

    b = G.Builder()
    attribute = b.integer_attribute if Q["integer"] else b.float_attribute
    primitive = {"attributes": {"POSITION": attribute(Q["base_q"])},
                 "mode": 4 if space.faces is not None else 0}
    if space.faces is not None:
        primitive["indices"] = write_indices(b, space.faces, n, True)
    components = b.attributes(Q["q"], integer=Q["integer"], vertex=False, bounds=bounds)
    w_acc, _ = b.filtered_floats(Q["anim_local"].reshape(-1, 4), Q["weight_bits"], "SharedVector", True)
    times = (np.arange(f) / float(fps)).astype(np.float32)
    t_view = b.view(times.tobytes(), meshopt=("ATTRIBUTES", 4, f, None))
    t_acc = b.accessor(bufferView=t_view, componentType=G.FLOAT, count=f, type="SCALAR",
                       min=[float(times[0])], max=[float(times[-1])])
    ext = {"components": components, "scales": [float(d / Q["step"]) for d in Q["steps"]],
           "weights": w_acc, "times": t_acc}
    root = {"name": "qshape", "children": [1]}
    if motions is not None:
        rotation, translation = node_motion(motions, c)
        rot32, tr32 = G.to_float32(rotation), G.to_float32(translation)
        ext["translations"], _ = b.filtered_floats(tr32, 23, "Separate", False)
        ext["rotations"], _ = b.filtered_floats(rot32, 23, "Separate", False)
        root["translation"] = [float(x) for x in tr32[0]]
        root["rotation"] = [float(x) for x in rot32[0]]
    elif trans32 is not None:
        ext["translations"], _ = b.filtered_floats(trans32, 23, "Separate", False)
        root["translation"] = [float(x) for x in trans32[0]]
    primitive["extensions"] = {EXTENSION: ext}
    bits = Q["bits"] if Q["integer"] else None

    names = [f"c{k}" for k in range(K)]
    qshape = _extras(space, f, fps, names, base_kind, base_weights, c, None, 0, "meshopt")
    qshape.update({
        "format": "qshape.quaternion_basis", "n_targets": 0,
        "targets": f"none: the components are in primitive.extensions.{EXTENSION} (DESIGN.md, glTF output); "
                   "frame t = node(POSITION + sum_k Im(u_k * w_tk)) + c_t, Hamilton product, basis on the left",
        "animation": {"name": None, "fps": float(fps), "frames": f,
                      "weights": "relative to base.weights" if base_weights is not None else "the method's weights"},
        "quantization": {"scheme": "KHR_mesh_quantization + EXT_meshopt_compression",
                         "node_scale": float(Q["step"]), "node_translation": [float(x) for x in Q["offset"]],
                         "component_bits": bits, "weight_mantissa_bits": int(Q["weight_bits"]),
                         "error_budget": budget, "e_rms": Q["e_rms"], "max_error": Q["max_error"]},
    })
    merge_extras(qshape, extras)
    doc = {
        "asset": {"version": "2.0", "generator": f"qshape {_version()} (qcore.gltf_quaternion)"},
        "scene": 0,
        "scenes": [{"name": "qshape", "nodes": [0]}],
        "nodes": [root, {"name": "qshape-basis", "mesh": 0, "translation": [float(x) for x in Q["offset"]],
                         "scale": [float(Q["step"])] * 3}],
        "meshes": [{"name": f"{space.method} quaternion basis", "primitives": [primitive],
                    "extras": {"qshape": qshape}}],
        "extensionsUsed": ["KHR_mesh_quantization", EXTENSION],
        "extensionsRequired": ["KHR_mesh_quantization"],
    }
    data = G.glb(doc, b, True)
    return data, GlbInfo(path=None, bytes=len(data), compact="quaternion", n_targets=K, sparse_targets=0,
                         e_rms=Q["e_rms"], max_error=Q["max_error"], bits=bits, input_e_rms=Q["input_e_rms"])


def write_quaternion_glb(path, space: ShapeSpace, weights, centroids=None, *, error_budget=None, extras=None,
                         fps: float = 24.0, reference=None, motions=None) -> GlbInfo:
    """Write :func:`encode_quaternion_glb`'s file to ``path``, atomically."""
    data, info = encode_quaternion_glb(space, weights, centroids, error_budget=error_budget, extras=extras, fps=fps,
                                       reference=reference, motions=motions)
    path = write_bytes_atomic(path, data)
    return GlbInfo(**{**info.__dict__, "path": Path(path)})


def _float_numbers(base, u, anim, exact, translations, masses, reference) -> dict:
    """The numbers of :func:`quantize_frames` stored as float32 (scales 1, an identity mesh node)."""
    base32, u32, w32 = G.to_float32(base), G.to_float32(u), G.to_float32(anim)
    predicted = base32[None].astype(float) + im_products(u32.astype(float), w32.astype(float))
    if translations is not None:
        shift_frames(predicted, translations)
    err, max_error = frame_errors(exact, predicted, masses)
    return {"offset": np.zeros(3), "step": 1.0, "base_q": base32, "q": u32, "steps": np.ones(len(u)),
            "anim_local": w32, "weight_bits": 23, "bits": None, "integer": False, "e_rms": err, "within_budget": False,
            "max_error": max_error,
            "input_e_rms": None if reference is None else input_errors(reference, predicted, masses)}


# --------------------------------------------------------------------------------------------
# reading


@dataclass(frozen=True)
class QuaternionBasisFile:
    """A ``basis.quaternion.glb`` as numbers: everything :func:`decode_quaternion_frames` needs.

    ``base`` (n, 3) and ``components`` (K, n, 4, scales applied) in the mesh node's local units;
    ``weights`` (f, K, 4) as stored; ``times`` (f,); ``translations`` (f, 3) or None; ``local``
    (4, 4): the mesh node's own transform and the ones below the root; ``root`` the root node
    (its translation is replaced by c_t); ``extras``: ``mesh.extras``.
    """

    base: np.ndarray
    components: np.ndarray
    weights: np.ndarray
    times: np.ndarray
    translations: np.ndarray | None
    chain: list
    extras: dict
    faces: np.ndarray | None
    rotations: np.ndarray | None = None


def read_quaternion_basis(path) -> QuaternionBasisFile:
    """Read and check a ``basis.quaternion.glb``; ValueError names what is wrong."""
    r = G.Reader(path)
    g = r.gltf
    mesh_node = r.mesh_node()
    mesh = g.meshes[G.get(g.nodes[mesh_node], "mesh")]
    prim = mesh.primitives[0]
    ext = (G.get(prim, "extensions") or {}).get(EXTENSION)
    if not isinstance(ext, dict):
        raise ValueError(f"{path}: not a quaternion basis: the first primitive has no {EXTENSION} extension")
    base = r.accessor(G.get(G.get(prim, "attributes"), "POSITION"))
    n = len(base)
    comps = ext.get("components")
    if not isinstance(comps, list) or not comps:
        raise ValueError(f"{path}: {EXTENSION}.components must be a non-empty list of accessors")
    K = len(comps)
    scales = ext.get("scales", [1.0] * K)
    if not isinstance(scales, list) or len(scales) != K or \
            not all(isinstance(s, (int, float)) and not isinstance(s, bool) and np.isfinite(s) for s in scales):
        raise ValueError(f"{path}: {EXTENSION}.scales must hold {K} finite numbers, one per component")
    u = []
    for k, a in enumerate(comps):
        arr = r.accessor(a)
        if arr.shape != (n, 4):
            raise ValueError(f"{path}: component {k} (accessor {a}) must be VEC4 with count {n} (the POSITION "
                             f"count), got {arr.shape[1]} values per element and count {arr.shape[0]}")
        u.append(arr * float(scales[k]))
    for key in ("weights", "times"):
        if key not in ext:
            raise ValueError(f"{path}: {EXTENSION} has no {key!r} accessor")
    times = r.accessor(ext["times"])
    if times.shape[1] != 1 or len(times) < 1:
        raise ValueError(f"{path}: {EXTENSION}.times must be a SCALAR accessor with at least one frame")
    f = len(times)
    w = r.accessor(ext["weights"])
    if w.shape != (f * K, 4):
        raise ValueError(f"{path}: {EXTENSION}.weights must be VEC4 with count frames x components = {f} x {K} = "
                         f"{f * K}, got {w.shape[1]} values per element and count {w.shape[0]}")
    translations = None
    if "translations" in ext:
        translations = r.accessor(ext["translations"])
        if translations.shape != (f, 3):
            raise ValueError(f"{path}: {EXTENSION}.translations must be VEC3 with count {f} (one per frame), "
                             f"got {translations.shape[1]} values per element and count {translations.shape[0]}")
    rotations = None
    if "rotations" in ext:
        rotations = r.accessor(ext["rotations"])
        if rotations.shape != (f, 4) or not np.isfinite(rotations).all() or (np.linalg.norm(rotations, axis=1) == 0).any():
            raise ValueError(f"{path}: {EXTENSION}.rotations must be VEC4 with count {f} (one non-zero quaternion "
                             f"per frame), got {rotations.shape[1]} values per element and count {rotations.shape[0]}")
    faces = None
    if G.get(prim, "indices") is not None:
        faces = r.accessor(G.get(prim, "indices")).astype(np.int64).reshape(-1, 3)
    for name, arr in (("base", base), ("weights", w), ("times", times)):
        if not np.isfinite(arr).all():
            raise ValueError(f"{path}: the {name} accessor holds non-finite values")
    chain = [g.nodes[i] for i in r.node_chain(mesh_node)]
    return QuaternionBasisFile(base=base, components=np.stack(u), weights=w.reshape(f, K, 4), times=times[:, 0],
                               translations=translations, chain=chain, extras=dict(G.get(mesh, "extras") or {}),
                               faces=faces, rotations=rotations)


def decode_quaternion_frames(path_or_file, weights=None, centroids=None) -> np.ndarray:
    """Frames (f, n, 3) of a ``basis.quaternion.glb``: ``node(POSITION + Σ Im(u_k ⊗ w_tk)) + c_t``.

    Without ``weights`` the file's own frames.  ``weights`` (f, K, 4) are the model's absolute
    weights (as in ``weights.npy``): the file's ``base.weights`` are subtracted first, and
    ``centroids`` (f, 3) (default: none, the frames stay centred) take the place of c_t (and the
    file's rotations, of align="rigid", are not applied: they belong to the file's own frames).
    """
    qf = path_or_file if isinstance(path_or_file, QuaternionBasisFile) else read_quaternion_basis(path_or_file)
    K, n = qf.components.shape[:2]
    rot = None
    if weights is None:
        w, c, rot = qf.weights, qf.translations, qf.rotations
    else:
        w = np.asarray(weights)
        if w.ndim != 3 or w.shape[1:] != (K, 4):
            raise ValueError(f"weight shape: the file has {K} quaternion components, so weights must have shape "
                             f"(frames, {K}, 4), got {w.shape}")
        w = float_array(w, "weights", (None, K, 4))  # real and finite, as a shape space's weights
        base_weights = ((qf.extras.get("qshape") or {}).get("base") or {}).get("weights")
        if base_weights is not None:
            w = w - np.asarray(base_weights, dtype=float).reshape(1, K, 4)
        c = None if centroids is None else np.asarray(centroids)
        if c is not None and c.shape != (len(w), 3):
            raise ValueError(f"centroids must have shape ({len(w)}, 3), one per frame of the weights, got {c.shape}")
        c = None if c is None else float_array(c, "centroids", (len(w), 3))
        if c is None:
            c = np.zeros((len(w), 3))
        if qf.rotations is not None:  # the root's static rotation is frame 0's: not these frames'
            rot = np.tile([0.0, 0.0, 0.0, 1.0], (len(w), 1))
    local = qf.base[None] + im_products(qf.components, w)
    f = len(w)
    world = np.broadcast_to(np.eye(4), (f, 4, 4))
    for i, node in enumerate(qf.chain):
        move = c if (i == 0 and c is not None and len(qf.chain) > 1) else None
        world = world @ G.node_matrix(node, move, rot if i == 0 else None)
    return np.einsum("fij,fnj->fni", world[:, :3, :3], local) + world[:, None, :3, 3]
