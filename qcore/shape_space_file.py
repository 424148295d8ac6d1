"""The file format of a :class:`~qcore.shape_space.ShapeSpace`: an uncompressed ``.npz`` of float64,
int64, bool and unicode arrays (no pickles; read back with ``allow_pickle=False``), its required and
optional keys, and the validation of a file read back.
"""

from __future__ import annotations

import io
import json
import zipfile

import numpy as np

from .atomic import write_bytes_atomic
from .methods import METHODS, QUATERNION_METHODS

FORMAT = "qshape.shape_space"
FORMAT_VERSION = 1
# keys of the .npz: always present / optional (absent means None)
_REQUIRED = ("format", "version", "method", "quaternion", "components", "n_vertices", "params_json")
_OPTIONAL = ("faces", "center", "masses", "mean", "rest_shape", "scale", "offset", "std",
             "eigenvalues", "explained_variance_ratio", "e_sparsity", "reference", "rotations", "translations")


def to_arrays(space) -> dict:
    """The arrays of the ``.npz`` (float64, int64, bool or unicode; optional fields left out)."""
    arrays = {
        "format": np.array(FORMAT), "version": np.array(FORMAT_VERSION, dtype=np.int64),
        "method": np.array(space.method), "quaternion": np.array(space.quaternion),
        "components": space.components, "n_vertices": np.array(space.n_vertices, dtype=np.int64),
        "params_json": np.array(json.dumps(space.params, sort_keys=True, allow_nan=False)),
    }
    optional = {"faces": space.faces, "center": space.center, "masses": space.masses, "mean": space.mean,
                "rest_shape": space.rest_shape, "scale": space.scale, "offset": space.offset, "std": space.std,
                "eigenvalues": space.eigenvalues, "explained_variance_ratio": space.explained_variance_ratio,
                "e_sparsity": space.e_sparsity, "reference": space.reference, "rotations": space.rotations,
                "translations": space.translations}
    for key, value in optional.items():
        if value is None:
            continue
        if key == "faces":
            arrays[key] = np.asarray(value, dtype=np.int64)
        elif key == "center":
            arrays[key] = np.array(value)
        else:
            arrays[key] = np.asarray(value, dtype=np.float64)
    return arrays

def save(space, path) -> None:
    """Write ``space`` to ``path`` as an uncompressed ``.npz`` (no pickles), atomically."""
    buf = io.BytesIO()
    np.savez(buf, **space.to_arrays())
    write_bytes_atomic(path, buf.getvalue())

def load(cls, path):
    """Read a ``cls`` (:class:`~qcore.shape_space.ShapeSpace`) written by :func:`save`; ValueError says what is wrong with a bad file."""
    try:
        if hasattr(path, "read"):  # a file object (bytes held in memory)
            start = path.tell()
            magic = path.read(6)
            path.seek(start)
        else:
            with open(path, "rb") as fh:
                magic = fh.read(6)
        if not magic.startswith(b"PK"):  # numpy would take any other file for a pickle
            raise ValueError("one .npy array, not the arrays of a model.npz" if magic == b"\x93NUMPY"
                             else "not a zip archive of arrays")
        data = np.load(path, allow_pickle=False)
        with data:
            arrays = {k: data[k] for k in data.files}
    except FileNotFoundError:
        raise
    except (OSError, ValueError, zipfile.BadZipFile, EOFError) as exc:
        raise ValueError(f"{path}: not a shape space .npz ({type(exc).__name__}: {exc})") from None
    return from_arrays(cls, arrays, source=str(path))

def from_arrays(cls, arrays: dict, source: str = "shape space"):
    """Rebuild a ``cls`` from the arrays of :func:`to_arrays` (validated)."""
    missing = [k for k in _REQUIRED if k not in arrays]
    if missing:
        raise ValueError(f"{source}: not a shape space (missing {', '.join(missing)})")
    unknown = sorted(set(arrays) - set(_REQUIRED) - set(_OPTIONAL))
    if unknown:
        raise ValueError(f"{source}: unknown field(s) {', '.join(unknown)}")

    def text(key):
        a = arrays[key]
        if a.ndim != 0 or a.dtype.kind != "U":
            raise ValueError(f"{source}: {key} must be a string")
        return str(a)

    def scalar(key, kind):
        a = arrays[key]
        if a.ndim != 0 or a.dtype.kind not in kind:
            raise ValueError(f"{source}: {key} must be a scalar of kind {kind!r}, got {a.dtype} {a.shape}")
        return a.item()

    if text("format") != FORMAT:
        raise ValueError(f"{source}: format is {text('format')!r}, not {FORMAT!r}")
    version = scalar("version", "iu")
    if version != FORMAT_VERSION:
        raise ValueError(f"{source}: format version {version} is not supported (this qshape reads {FORMAT_VERSION})")
    method = text("method")
    if method not in METHODS:
        raise ValueError(f"{source}: unknown method {method!r}")
    if bool(scalar("quaternion", "b")) != (method in QUATERNION_METHODS):
        raise ValueError(f"{source}: quaternion flag contradicts the method {method}")
    n = scalar("n_vertices", "iu")
    components = arrays["components"]
    if components.ndim != 3 or components.shape[1] != n:
        raise ValueError(f"{source}: components of shape {components.shape} do not have n_vertices={n} vertices")
    try:
        params = json.loads(text("params_json"))
    except json.JSONDecodeError as exc:
        raise ValueError(f"{source}: params_json is not JSON ({exc})") from None
    if not isinstance(params, dict):
        raise ValueError(f"{source}: params_json must hold an object")
    kwargs = {k: arrays[k] for k in _OPTIONAL if k in arrays}
    if "center" in kwargs:
        kwargs["center"] = text("center")
    for key in ("faces",):
        if key in kwargs and kwargs[key].dtype.kind not in "iu":
            raise ValueError(f"{source}: faces must be integers, got {kwargs[key].dtype}")
    try:
        return cls(method, components, params=params, **kwargs)
    except ValueError as exc:
        raise ValueError(f"{source}: {exc}") from None
