"""Rate against distortion: what each shippable form of a shape space costs at each K, and its error.

A pipeline downloads a basis to compress an animation at run time, so the numbers it chooses by
are the bytes of the files it would ship and the E_RMS (6.1) they reproduce.  For K = 1..K_max of
a pca/qpca model (whose components are nested, so the model at K is the first K components) and
for the one fitted K of a sparse model, :func:`rate_distortion` encodes every form and reports

* ``native``: the float32 basis, weights and what decoding needs (:meth:`ShapeSpace.compression`),
* ``glb``: ``basis.glb``, float32 morph targets,
* ``compact_glb``: ``basis.compact.glb``, quantized to the model's own error and meshopt-compressed,
* ``quaternion_glb``: ``basis.quaternion.glb`` (quaternion methods), 4 n numbers per component,

with the exact byte count of each encoded file, and (``file_erms``) the E_RMS of each quantized
file's frames, as its numbers give them, against the input frames.  The quantization of a file at K may add ``QUANTIZATION_SHARE`` of the
model's own training E_RMS at K: quantization noise is nearly orthogonal to the model's residual,
so the file's error is about ``sqrt(1 + 0.4²) = 1.08`` times the model's, inside the 1.1 promised.

**Why every K is encoded.**  The files at K cannot be assembled from components encoded once:
the quantization steps of every stored vector (and the base's, and the weights' mantissa bits)
follow the budget at K and the number of vectors sharing it (:func:`qcore.glb.choose_steps`), and
the file's JSON holds its measured E_RMS and largest error, whose decimal length moves the byte
count.  So each K is quantized, measured (one reconstruction of all frames from the quantized
numbers, as a reader would decode them) and meshopt-encoded for real.  What does not depend on K
is done once (:class:`qcore.gltf_write.NestedWork`): the morph targets of the largest model, whose
first rows are every smaller model's, their amplitudes, mean squares and per-coordinate bounds
(the accessors' min/max of the quantized integers follow by monotonic rounding), the input frames
unmoved (align="rigid") and the triangles' vertex-cache order; and each K's exact frames are the
partial sums of the largest model's (:meth:`ShapeSpace.nested_decodes`, bit for bit each K's own).  A test writes every K's files
with the plain writers and compares bytes and read-back errors.
"""

from __future__ import annotations

import time

import numpy as np

from . import glb as G
from .gltf_quaternion import encode_quaternion_glb
from .gltf_write import NestedWork, encode_basis_glb, write_indices
from .shape_space import ShapeSpace

__all__ = ["QUANTIZATION_SHARE", "rate_distortion", "encode_forms", "error_budget", "choose_k", "smallest_compact_bytes"]

#: the E_RMS a quantized file may add, as a fraction of the model's own training E_RMS
QUANTIZATION_SHARE = 0.4


def error_budget(model_erms: float) -> float:
    """The quantization budget of a file whose model reproduces its frames with ``model_erms``."""
    return QUANTIZATION_SHARE * float(model_erms)


def encode_forms(space: ShapeSpace, weights, centroids, model_erms: float, vertices=None, extras=None,
                 measure_plain: bool = True, motions=None, nested: NestedWork | None = None, exact=None) -> dict:
    """Every shippable file of ``space``: name -> (bytes, GlbInfo, seconds to encode); ``vertices``
    (the input frames) to measure the files against; ``measure_plain=False`` leaves the float32
    file's rounding error unmeasured (the table needs only its bytes); ``motions``: align="rigid",
    the frames' (rotations, translations), animated on the files' root node; ``nested``: the
    :class:`NestedWork` of the model that ``space`` truncates (the same files, sooner); ``exact``:
    ``space.decode(weights, centroids)`` when the caller has it."""
    budget = error_budget(model_erms)
    exact = space.decode(weights, centroids) if exact is None else exact
    shared = {"extras": extras, "reference": vertices, "exact": exact, "motions": motions, "nested": nested}
    encoders = {"basis.glb": lambda: encode_basis_glb(space, weights, centroids, measure=measure_plain, **shared),
                "basis.compact.glb": lambda: encode_basis_glb(space, weights, centroids, compact="meshopt",
                                                              error_budget=budget, **shared)}
    if space.quaternion:
        encoders["basis.quaternion.glb"] = lambda: encode_quaternion_glb(space, weights, centroids, error_budget=budget,
                                                                         **shared)
    out = {}
    for name, encode in encoders.items():
        t0 = time.perf_counter()
        data, info = encode()
        out[name] = (data, info, time.perf_counter() - t0)
    return out


def _entry(space, weights, train, test, files) -> dict:
    def of(name, field):
        return getattr(files[name][1], field) if name in files else None

    return {
        "components": space.n_components, "train_erms": float(train), "test_erms": None if test is None else float(test),
        "bytes": {"native": int(space.compression(len(weights))["basis"]["bytes"]), "glb": of("basis.glb", "bytes"),
                  "compact_glb": of("basis.compact.glb", "bytes"), "quaternion_glb": of("basis.quaternion.glb", "bytes")},
        "file_erms": {"compact_glb": of("basis.compact.glb", "input_e_rms"),
                      "quaternion_glb": of("basis.quaternion.glb", "input_e_rms")},
    }


def rate_distortion(space: ShapeSpace, vertices, weights, centroids, train_erms, test_erms=None, *, keep=None,
                    extras=None, motions=None) -> tuple[list, dict]:
    """The rate-distortion table of ``space`` and the encoded files at K = ``keep``.

    ``train_erms[K-1]`` is the model's training E_RMS at K (and ``test_erms`` the held-out one, or
    None); for a sparse ``space`` only its own K is encoded.  Returns (entries, files) where
    ``files`` maps each form's name to (bytes, GlbInfo) at K = ``keep`` (default the largest).
    """
    v = np.asarray(vertices, dtype=float)
    K_max = space.n_components
    keep = K_max if keep is None else int(keep)
    # every K's files are encoded for real (the quantization steps follow each K's own error);
    # what does not depend on K is done once: the targets, their statistics, the unmoved input
    nested = None if space.sparse else NestedWork(space, v, motions)
    # each K's exact frames, bit for bit its own decode, from the partial sums of the largest model's
    exacts = [(K_max, None)] if space.sparse else space.nested_decodes(weights, centroids)
    entries, kept = [], {}
    for K, exact in exacts:
        sub = space if K == K_max else space.truncated(K)
        w = weights[:, :K]
        files = encode_forms(sub, w, centroids, train_erms[K - 1], vertices=v, extras=extras, measure_plain=K == keep,
                             motions=motions, nested=nested, exact=exact)
        entries.append(_entry(sub, w, train_erms[K - 1], None if test_erms is None else test_erms[K - 1], files))
        if K == keep:
            kept = files
    return entries, kept


def choose_k(entries: list, target_error=None, max_bytes=None) -> tuple[int, str]:
    """The K a target asks for, and the rule that chose it (a sentence for ``result.json``).

    ``target_error``: the smallest K whose held-out E_RMS (training E_RMS without folds) is at
    most the target; ``max_bytes``: the largest K whose ``basis.compact.glb`` fits.  ValueError
    says what the data allows when no K meets the target.
    """
    if (target_error is None) == (max_bytes is None):
        raise ValueError("give exactly one of target_error and max_bytes")
    if target_error is not None:
        held_out = entries[0]["test_erms"] is not None
        key = "test_erms" if held_out else "train_erms"
        for e in entries:
            if e[key] <= target_error:
                return e["components"], (f"the smallest K whose {'held-out' if held_out else 'training'} E_RMS "
                                         f"{e[key]:.6g} <= target_error {target_error:.6g}")
        best = min(entries, key=lambda e: e[key])
        raise ValueError(f"target_error = {target_error:.6g} is below the best the data allows: "
                         f"{'held-out' if held_out else 'training'} E_RMS {best[key]:.6g} at K = {best['components']} "
                         f"(of K = 1..{entries[-1]['components']})")
    fitting = [e for e in entries if e["bytes"]["compact_glb"] <= max_bytes]
    if not fitting:
        smallest = min(e["bytes"]["compact_glb"] for e in entries)
        raise ValueError(f"max_bytes = {max_bytes} is too small: the smallest basis.compact.glb this data allows "
                         f"is {smallest} bytes (K = 1)")
    e = max(fitting, key=lambda e: e["components"])
    return e["components"], f"the largest K whose basis.compact.glb ({e['bytes']['compact_glb']} bytes) <= max_bytes {max_bytes}"


def smallest_compact_bytes(faces, n_vertices: int) -> int:
    """Bytes that every ``basis.compact.glb`` of this mesh holds whatever K and its error: the
    triangles as the file stores them (vertex-cache order, meshopt-compressed) and the GLB's
    headers.  A ``max_bytes`` below it is refused before any fit."""
    b = G.Builder()
    write_indices(b, np.asarray(faces), int(n_vertices), True)
    return len(G.apply_meshopt({}, b)) + 28  # GLB header (12) and two chunk headers (8 each)
