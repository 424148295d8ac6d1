"""Runtime compression with a stored shape space: encode frames to weights, decode weights to frames.

One implementation behind ``POST /v1/jobs/{id}/encode``, ``POST /v1/jobs/{id}/decode`` and the
local ``qshape encode --model`` / ``qshape decode --model``, so the server and the CLI answer the
same numbers and write the same files.  The shape space is the job's ``model.npz``
(:class:`qcore.shape_space.ShapeSpace`).

* **encode**: frames of the space's mesh (same vertex count; same faces when the space stores
  them) -> weights (real ``(frames, K)`` or quaternion ``(frames, K, 4)`` as (w, x, y, z)), the
  per-frame centroids of pca/qpca, E_RMS (6.1) per frame and over all frames, and the compression.
* **decode**: weights (and, for pca/qpca, optional centroids; without them the frames are centred
  at the origin) -> frames, written as a mesh-sequence ``.npz`` (``vertices`` float32
  ``(frames, n, 3)``, ``faces``) that every qshape reader accepts, or as a ``.glb``: the shape
  space as morph targets with an animation of the given weights (:func:`qcore.gltf_write.write_basis_glb`).
* **compression**: :meth:`ShapeSpace.compression` -- bytes of the basis plus the weights (plus
  the centroids and mean, or the rest shape, that decoding needs) against the raw float32 frames,
  and the same as glTF morph targets.  ``ratio`` = raw bytes / compressed bytes.

Every problem with an input raises :class:`CodecError` naming the field (``file``, ``weights``,
``centroids``) and, for size limits, status 413.
"""

from __future__ import annotations

import io
import itertools
import zipfile
from collections.abc import Iterator
from pathlib import Path
from typing import BinaryIO

import numpy as np
import numpy.lib.format as npy_format

from qcore.atomic import atomic_file
from qcore.metrics import squared_errors
from qcore.preprocessing import MAX_COORDINATE
from qcore.shape_space import ShapeSpace

__all__ = ["CodecError", "FORMATS", "check_frames", "encode", "decode_inputs", "decoded_frames", "load_npy",
           "write_decoded", "compression", "check_decode_size", "load_space", "write_frames"]

#: output formats of decode: file suffix -> media type
FORMATS = {"npz": "application/octet-stream", "glb": "model/gltf-binary"}

_NPY_MAGIC = b"\x93NUMPY"


class CodecError(ValueError):
    """A bad input: ``field`` names it (file, weights, centroids), ``status`` is 422 or 413."""

    def __init__(self, field: str, message: str, status: int = 422, type_: str = "value_error"):
        super().__init__(f"{field}: {message}")
        self.field, self.message, self.status, self.type = field, message, status, type_


def load_space(path) -> ShapeSpace:
    """The shape space of a ``model.npz`` (ValueError naming the file when it is not one)."""
    p = Path(path)
    if not p.is_file():
        raise ValueError(f"{p}: no such file (a job's model.npz: `qshape download JOB model.npz`)")
    return ShapeSpace.load(p)


# ------------------------------------------------------------------------------------------------
# encode
# ------------------------------------------------------------------------------------------------


def check_frames(space: ShapeSpace, vertices, faces=None) -> np.ndarray:
    """The frames as float64 ``(frames, n, 3)``, checked against the space's mesh."""
    v = np.asarray(vertices)
    if v.ndim != 3 or v.shape[-1] != 3:
        raise CodecError("file", f"frames must have shape (frames, n, 3), got {v.shape}")
    if v.shape[1] != space.n_vertices:
        raise CodecError("file", f"vertex count mismatch: the frames have {v.shape[1]} vertices; the job's mesh has "
                                 f"{space.n_vertices}")
    if faces is not None and space.faces is not None:
        f = np.asarray(faces)
        if f.shape != space.faces.shape or not np.array_equal(f, space.faces):
            raise CodecError("file", f"the frames' faces differ from the job's mesh (a different topology: "
                                     f"{len(f)} triangles against {len(space.faces)}, or the same count in another order)")
    try:
        return space.check_frames(v).astype(np.float64, copy=False)
    except ValueError as exc:
        raise CodecError("file", str(exc)) from None


def encode(space: ShapeSpace, vertices, faces=None) -> dict:
    """Weights, centroids, E_RMS (per frame and overall) and compression of frames of the space's mesh."""
    v = check_frames(space, vertices, faces)
    enc = space.encode(v)
    rec = space.decode(enc.weights, enc.centroids, enc.motions)
    total_mass = space.n_vertices if space.masses is None else float(np.sum(space.masses))
    per_frame = np.sqrt(squared_errors(v, rec, space.masses) / total_mass)
    return {
        "method": space.method,
        "n_frames": int(v.shape[0]),
        "n_components": space.n_components,
        "quaternion": space.quaternion,
        "weights": np.asarray(enc.weights, dtype=np.float64),
        "centroids": None if enc.centroids is None else np.asarray(enc.centroids, dtype=np.float64),
        # align="rigid": each frame's motion, which /decode takes back (frame = aligned @ R.T + t)
        "rotations": None if enc.motions is None else np.asarray(enc.motions[0], dtype=np.float64),
        "translations": None if enc.motions is None else np.asarray(enc.motions[1], dtype=np.float64),
        "e_rms": [float(x) for x in per_frame],
        "e_rms_all": float(enc.e_rms),
        "compression": compression(space, int(v.shape[0])),
    }


# ------------------------------------------------------------------------------------------------
# decode
# ------------------------------------------------------------------------------------------------


def load_npy(data: bytes, field: str) -> np.ndarray:
    """A numeric array from the bytes of a ``.npy`` file (``numpy.save``), without pickles.

    The header is checked before any allocation: the data must hold exactly the bytes its shape
    and dtype announce.
    """
    if not data.startswith(_NPY_MAGIC):
        what = "a zip/.npz archive" if data[:2] == b"PK" else f"{len(data)} bytes starting {data[:8]!r}"
        raise CodecError(field, f"not a .npy file (got {what}); send the output of numpy.save", type_="invalid_npy")
    fh = io.BytesIO(data)
    try:
        version = np.lib.format.read_magic(fh)
        if version == (1, 0):
            shape, fortran, dtype = np.lib.format.read_array_header_1_0(fh)
        elif version in ((2, 0), (3, 0)):
            shape, fortran, dtype = np.lib.format.read_array_header_2_0(fh)
        else:
            raise ValueError(f"unsupported .npy version {version}")
    except ValueError as exc:
        raise CodecError(field, f"not a readable .npy file ({exc})", type_="invalid_npy") from None
    if dtype.kind not in "fiu" or dtype.fields is not None or dtype.subdtype is not None:
        raise CodecError(field, f"must hold real numbers (float or int), got dtype {dtype}", type_="invalid_npy")
    expected = int(np.prod(shape, dtype=np.int64)) * dtype.itemsize
    remaining = len(data) - fh.tell()
    if remaining != expected:
        raise CodecError(field, f"the .npy header announces shape {shape} ({expected} bytes of data) but {remaining} "
                                f"bytes follow it (a truncated or altered file)", type_="invalid_npy")
    fh.seek(0)
    try:
        return np.load(fh, allow_pickle=False)
    except (ValueError, OSError, EOFError) as exc:
        raise CodecError(field, f"not a readable .npy file ({exc})", type_="invalid_npy") from None


def check_decode_size(space: ShapeSpace, n_frames: int, limits, max_bytes: int | None = None) -> None:
    """413 when decoding ``n_frames`` frames would pass the read limits (frames, frames x vertices)
    or make more than ``max_bytes`` of float32 frames in one answer (written to the scratch folder
    chunk by chunk, then streamed from there: the bound is on disk and on the time an answer takes,
    not memory, which :data:`DECODE_CHUNK_BYTES` bounds)."""
    if max_bytes is not None and n_frames * space.n_vertices * 12 > max_bytes:
        most = max(1, max_bytes // (space.n_vertices * 12))
        raise CodecError("weights", f"{n_frames} frames of {space.n_vertices} vertices would be "
                                    f"{n_frames * space.n_vertices * 12} bytes; decode at most {most} frames per request "
                                    f"(QSHAPE_MAX_DECODE_BYTES={max_bytes})", 413, "limit_exceeded")
    if n_frames > limits.max_frames:
        raise CodecError("weights", f"{n_frames} frames exceed the limit max_frames={limits.max_frames}", 413, "limit_exceeded")
    total = n_frames * space.n_vertices
    if total > limits.max_total_vertices:
        raise CodecError("weights", f"{n_frames} frames of {space.n_vertices} vertices ({total}) exceed the limit "
                                    f"max_total_vertices={limits.max_total_vertices}", 413, "limit_exceeded")


def check_motions(space: ShapeSpace, rotations, translations, n_frames: int):
    """align="rigid": the (rotations (frames, 3, 3), translations (frames, 3)) given to decode, or None."""
    if rotations is None and translations is None:
        return None
    if rotations is None or translations is None:
        missing = "rotations" if rotations is None else "translations"
        raise CodecError(missing, "rotations and translations go together (as /encode answers them)")
    try:
        return space.check_motions((rotations, translations), n_frames)
    except ValueError as exc:
        raise CodecError("rotations", str(exc)) from None


#: float64 bytes of frames that one decode step holds: a decode of any length holds one chunk of
#: its frames (and their float32 copy) at a time, and the answer is written chunk by chunk
DECODE_CHUNK_BYTES = 16 << 20


def decode_inputs(space: ShapeSpace, weights, centroids=None, rotations=None, translations=None):
    """(weights, centroids, motions) validated for :func:`decoded_frames`: the shapes the space
    takes, finite, and within the single-precision files' range (|x| <= MAX_COORDINATE).
    ``rotations``/``translations``: align="rigid" spaces, the frames' motions (put back last)."""
    try:
        w = space.check_weights(weights)
    except ValueError as exc:
        raise CodecError("weights", str(exc).removeprefix("weight shape: ")) from None
    try:
        c = space.check_centroids(centroids, len(w))
    except ValueError as exc:
        raise CodecError("centroids", str(exc)) from None
    motions = check_motions(space, rotations, translations, len(w))
    for name, values in (("weights", w), ("centroids", c)):
        _check_magnitude(name, name, values)
    return w, c, motions


def _check_magnitude(name: str, blamed: str, values) -> None:
    largest = 0.0 if values is None or values.size == 0 else float(np.abs(values).max())
    if not largest <= MAX_COORDINATE:  # also NaN, from inf - inf
        raise CodecError(blamed, f"the {name} reach a magnitude of {largest:.3g}, beyond {MAX_COORDINATE:.0e}: the "
                                 "single-precision frames would overflow")


def decoded_frames(space: ShapeSpace, w, c=None, motions=None) -> Iterator[np.ndarray]:
    """The frames of :func:`decode_inputs`' values, ``(chunk, n, 3)`` float64, a chunk of at most
    :data:`DECODE_CHUNK_BYTES` at a time (:meth:`ShapeSpace.decode` of those frames), each checked
    to fit the single-precision files."""
    step = max(1, DECODE_CHUNK_BYTES // (space.n_vertices * 3 * 8))
    for s in range(0, len(w), step):
        part = slice(s, s + step)
        m = None if motions is None else (motions[0][part], motions[1][part])
        with np.errstate(over="ignore", invalid="ignore"):
            frames = space.decode(w[part], None if c is None else c[part], m)
        _check_magnitude("frames", "weights", frames)
        yield frames


def write_decoded(fh: BinaryIO, space: ShapeSpace, weights, centroids=None, fmt: str = "npz", *, fps: float = 24.0,
                  rotations=None, translations=None) -> dict:
    """Decode into the open binary file ``fh`` as an ``.npz`` or a ``.glb``; returns the compression.

    ``npz``: ``vertices`` float32 (frames, n, 3) and ``faces`` int64 (m, 3) -- a mesh sequence
    that ``qshape decompose``, uploads and ``encode`` read -- written as it is decoded, chunk by
    chunk (:func:`decoded_frames`), so that memory does not grow with the frames.  ``glb``: the
    space as morph targets animated by ``weights`` (and the centroids as node translation),
    float32; its size is the basis plus the weights, and the frames are decoded only to check
    that they fit single precision.  Nothing is written when an input is refused.
    """
    if fmt not in FORMATS:
        raise CodecError("format", f"unknown output format {fmt!r}; choose one of {', '.join(FORMATS)}")
    w, c, motions = decode_inputs(space, weights, centroids, rotations, translations)
    if fmt == "glb":
        from qcore.gltf_write import encode_basis_glb

        for _ in decoded_frames(space, w, c, motions):
            pass
        try:
            data, _ = encode_basis_glb(space, w, c, fps=fps, measure=False, motions=motions,
                                       extras={"decoded": {"n_frames": int(len(w)), "fps": float(fps)}})
        except ValueError as exc:  # float32 overflow of huge weights, a bad fps
            raise CodecError("weights", str(exc)) from None
        fh.write(data)
        return compression(space, int(len(w)))
    chunks = decoded_frames(space, w, c, motions)
    first = next(chunks)  # a refused first chunk leaves the file empty
    with zipfile.ZipFile(fh, "w", zipfile.ZIP_STORED, allowZip64=True) as zf:  # as numpy.savez writes it
        with zf.open("vertices.npy", "w", force_zip64=True) as member:
            npy_format.write_array_header_1_0(member, {"descr": "<f4", "fortran_order": False,
                                                       "shape": (len(w), space.n_vertices, 3)})
            for frames in itertools.chain([first], chunks):
                member.write(frames.astype("<f4").tobytes())
        if space.faces is not None:
            with zf.open("faces.npy", "w") as member:
                np.save(member, np.asarray(space.faces, dtype=np.int64), allow_pickle=False)
    return compression(space, int(len(w)))


def write_frames(path, space: ShapeSpace, weights, centroids=None, *, fps: float = 24.0, rotations=None,
                 translations=None) -> dict:
    """Decode into ``path`` (``.npz`` or ``.glb`` by its suffix), atomically; returns the compression."""
    p = Path(path)
    fmt = p.suffix.lower().lstrip(".")
    if fmt not in FORMATS:
        raise ValueError(f"{p}: the output must end in .npz (frames) or .glb (glTF morph targets and animation)")
    with atomic_file(p) as fh:
        return write_decoded(fh, space, weights, centroids, fmt, fps=fps, rotations=rotations, translations=translations)


# ------------------------------------------------------------------------------------------------
# compression
# ------------------------------------------------------------------------------------------------


def compression(space: ShapeSpace, n_frames: int) -> dict:
    """:meth:`ShapeSpace.compression` for ``n_frames`` frames, with ``ratio`` and ``bytes`` on top:
    raw float32 frames against the basis plus weights (plus centroids/mean or rest shape)."""
    c = space.compression(int(n_frames))
    return {"ratio": c["basis"]["ratio"], "bytes": c["basis"]["bytes"], **c}
