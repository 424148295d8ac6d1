"""The parts of a glTF file both writers share that are not quantization: the triangle indices, in
meshoptimizer's vertex-cache order when the file is meshopt-compressed (remembered per mesh, as a
rate-distortion table writes the same triangles at every K), and the animation's keyframe times, and the caller's extras beside qshape's own.
"""

from __future__ import annotations

import hashlib
import threading

import numpy as np

from . import glb as G

__all__ = ["write_indices", "write_times", "merge_extras"]

_REORDERED: dict = {}
_REORDERED_LOCK = threading.Lock()


def _cache_order(faces: np.ndarray, meshopt) -> np.ndarray:
    """meshoptimizer's vertex-cache order of ``faces`` (the triangles reordered, the vertices kept),
    remembered for the last few meshes: every K of a rate-distortion table writes the same triangles."""
    idx = np.ascontiguousarray(faces.reshape(-1), dtype=np.uint32)
    key = hashlib.blake2b(idx.tobytes(), digest_size=16).digest()
    with _REORDERED_LOCK:
        found = _REORDERED.get(key)
    if found is None:
        renumbered, remap, _ = meshopt.reorder_mesh(idx, True, False)
        original = np.empty(int(remap.max()) + 1 if len(remap) else 0, dtype=np.uint32)
        used = remap < len(original)
        original[remap[used]] = np.flatnonzero(used)
        found = original[renumbered]
        found.flags.writeable = False
        with _REORDERED_LOCK:
            while len(_REORDERED) >= 4:
                _REORDERED.pop(next(iter(_REORDERED)))
            _REORDERED[key] = found
    return found


def write_indices(b: G.Builder, faces: np.ndarray, n: int, compress: bool) -> int:
    """The triangle indices (16-bit when n allows); for meshopt in the vertex cache's order
    (meshoptimizer's optimizeVertexCache, the triangles reordered, the vertices kept)."""
    meshopt = G.meshopt_module() if compress else None
    idx = faces.reshape(-1).astype(np.uint32)
    if meshopt is not None and len(idx):
        idx = _cache_order(faces, meshopt)
    small = n <= 65535  # the largest index value is reserved for primitive restart
    idx = idx.astype("<u2" if small else "<u4")
    view = b.view(idx.tobytes(), target=G.ELEMENT_ARRAY_BUFFER, meshopt=("TRIANGLES", idx.itemsize, idx.size, None))
    return b.accessor(bufferView=view, componentType=G.USHORT if small else G.UINT, count=int(idx.size), type="SCALAR")


def write_times(b: G.Builder, f: int, fps: float) -> int:
    """The animation's keyframe times, frame i at i / fps seconds."""
    times = (np.arange(f) / float(fps)).astype(np.float32)
    t_view = b.view(times.astype("<f4").tobytes(), meshopt=("ATTRIBUTES", 4, f, None))
    return b.accessor(bufferView=t_view, componentType=G.FLOAT, count=f, type="SCALAR",
                      min=[float(times[0])], max=[float(times[-1])])


def merge_extras(qshape: dict, extras) -> None:
    """Add the caller's ``extras`` to a file's ``extras.qshape``; they may not replace its own keys."""
    if extras:
        clash = sorted(set(extras) & set(qshape))
        if clash:
            raise ValueError(f"extras may not replace {', '.join(clash)}")
        qshape.update(extras)
