"""A hostile-input corpus against one real ``qshape serve`` (issue 24).

One server runs with API keys required and small limits (set through its environment, so that
the size cases stay cheap).  Two tenants exist: ``victim`` owns a dataset and a succeeded job (the
targets of the foreign-id cases), ``attacker`` owns the same (the targets of the encode/decode
cases with bad input).  Then every case of :func:`corpus` is sent on its own connection, as raw
bytes over a socket, so that malformed requests reach the server exactly as written.

Each case is one :class:`Case`: an id ``category/what-it-does``, the request (method, path,
headers and body, or raw bytes for protocol-level abuse) and the exact status it must get, or
``CLOSED`` where the right answer is none (the connection closed, nothing sent).  After each
case ``/healthz`` must answer 200 within a second and the dataset and job ids (both tenants) must
still be exactly those of the snapshot.  After the corpus: no new or changed file under the data
directory (the SQLite databases and their journals change, nothing else), nothing in the
server's working directory or its TMPDIR, nothing new in the test's temporary root.

Categories: ``npz``, ``obj``, ``ply``, ``off``, ``glb``, ``gltf`` (upload formats), ``zip``
(archives of frames), ``multipart`` (request shapes of an upload), ``job`` (JSON job bodies),
``query`` (list and decode parameters), ``ids`` (malformed ids and artifact names in paths),
``foreign`` (the other tenant's objects), ``encode``, ``decode``, ``auth``, ``method`` (methods
and routes) and ``protocol`` (HTTP-level abuse).  Run with ``pytest -s`` to see the summary
line: cases, 4xx, 5xx, closed, hung, stored by mistake and the server's peak RSS.
"""

from __future__ import annotations

import copy
import hashlib
import io
import json
import re
import socket
import sqlite3
import struct
import subprocess
import time
import warnings
import zipfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest

from service_helpers import (Server, clean_env, glb_bytes, npz_bytes, obj_text, qshape_command, small_sequence,
                             wait_for_job, zip_bytes)

CLOSED = "closed"  # expected outcome: the server closes the connection without answering
AUTH_LIMIT = 40  # QSHAPE_AUTH_FAILURES_PER_MINUTE of the server (the corpus's own 401s stay below it)
MAX_UPLOAD = 1 << 20
MAX_FRAMES = 100
MAX_DECODE_FRAMES = 50
V, F = small_sequence(0)  # 16 frames of a 30-vertex strip, 28 triangles
N = V.shape[1]
SERVER_ENV = {
    "QSHAPE_AUTH_FAILURES_PER_MINUTE": AUTH_LIMIT, "QSHAPE_MAX_ACTIVE_JOBS": 1000,
    "QSHAPE_MAX_UPLOAD_BYTES": MAX_UPLOAD, "QSHAPE_MAX_HEADER_BYTES": 16384,
    "QSHAPE_HEADER_TIMEOUT": 1.5, "QSHAPE_BODY_TIMEOUT": 1.5,
    "QSHAPE_MAX_DECODE_BYTES": MAX_DECODE_FRAMES * N * 12,
    "QSHAPE_MAX_FRAMES": MAX_FRAMES, "QSHAPE_MAX_VERTICES": 5000, "QSHAPE_MAX_FACES": 10000,
    "QSHAPE_MAX_TOTAL_VERTICES": 100_000, "QSHAPE_MAX_MEMBERS": 200,
}
EVIL = "qshape-corpus-evil"  # the name uploads try to write outside the store
#: files under the data directory that change while the server runs (SQLite databases, journals)
TRANSIENT = re.compile(r"(^|/)(qshape\.db|broker\.sqlite)(-wal|-shm|-journal)?$")


@dataclass
class Case:
    id: str  # "category/what", unique
    expect: int | str  # the status code, or CLOSED
    method: str = "GET"
    path: str = "/healthz"
    headers: dict = field(default_factory=dict)  # added to the defaults; a None value drops a default
    body: bytes = b""
    key: str | None = "attacker"  # whose API key goes in Authorization (None: no key)
    raw: bytes | None = None  # protocol level: these bytes as they are, instead of the fields above
    half_close: bool = False  # shut down the sending side after the request
    wait: float = 10.0  # seconds to wait for an answer before the case counts as hung
    source: str = "127.0.0.1"  # client address
    warmup: int = 0  # failed authentications sent from ``source`` first (each must be 401)

    @property
    def category(self) -> str:
        return self.id.split("/")[0]


@dataclass
class Targets:
    """The objects of both tenants the cases point at."""

    port: int
    keys: dict
    ds_v: str
    job_v: str
    ds_a: str
    job_a: str


# ------------------------------------------------------------------ builders of hostile payloads


def npz(**arrays) -> bytes:
    """An .npz of these arrays, as numpy writes it (object arrays pickled)."""
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    return buf.getvalue()


def npy(array) -> bytes:
    """A .npy file as numpy.save writes it (object arrays pickled)."""
    buf = io.BytesIO()
    np.save(buf, array)
    return buf.getvalue()


def npy_raw(header: str, data: bytes = b"", version: tuple = (1, 0)) -> bytes:
    """A .npy file with a header of our choosing (it may lie about the data that follows)."""
    text = header.encode("latin-1")
    prefix = 10 if version[0] == 1 else 12
    text += b" " * (-(prefix + len(text) + 1) % 64) + b"\n"
    size = struct.pack("<H" if version[0] == 1 else "<I", len(text))
    return b"\x93NUMPY" + bytes(version) + size + text + data


def npz_members(**members: bytes) -> bytes:
    """An .npz assembled from raw .npy members (``vertices=npy_raw(...)``)."""
    return zip_bytes({f"{name}.npy": data for name, data in members.items()}, compression=zipfile.ZIP_STORED)


def raw_zip(*members, compression=zipfile.ZIP_DEFLATED, flag_bits: int = 0, symlink: bool = False) -> bytes:
    """A zip whose members (name, data) are written exactly as named, duplicates and all; ``flag_bits``
    go into the central directory (what the reader checks), ``symlink`` marks every member a link."""
    buf = io.BytesIO()
    with warnings.catch_warnings(), zipfile.ZipFile(buf, "w", compression=compression) as z:
        warnings.simplefilter("ignore")  # duplicate names
        for name, data in members:
            info = zipfile.ZipInfo(name)
            info.compress_type = compression
            if symlink:
                info.create_system, info.external_attr = 3, (0o120777 << 16)
            z.writestr(info, data)
            info.flag_bits |= flag_bits
    return buf.getvalue()


def frames_zip(n_frames: int = 3, **extra: bytes) -> bytes:
    """A valid zip of ``n_frames`` OBJ frames, plus the ``extra`` members (name=data)."""
    members = {f"frame{k}.obj": obj_text(V[k % len(V)], F) for k in range(n_frames)}
    return zip_bytes({**members, **extra})


def patch(data: bytes, needle: bytes, offset: int, value: bytes, occurrence: int = -1) -> bytes:
    """``data`` with ``value`` written at ``offset`` after the first (0) or last (-1) ``needle``."""
    at = (data.find(needle) if occurrence == 0 else data.rfind(needle)) + offset
    return data[:at] + value + data[at + len(value):]


def glb(doc, blob: bytes = b"", *, magic: bytes = b"glTF", version: int = 2, length: int | None = None) -> bytes:
    """A GLB container around a JSON document (a dict, or raw bytes) and a BIN chunk."""
    text = doc if isinstance(doc, bytes) else json.dumps(doc).encode()
    text += b" " * (-len(text) % 4)
    chunks = struct.pack("<II", len(text), 0x4E4F534A) + text
    if blob:
        blob += b"\0" * (-len(blob) % 4)
        chunks += struct.pack("<II", len(blob), 0x004E4942) + blob
    return magic + struct.pack("<II", version, 12 + len(chunks) if length is None else length) + chunks


def _split_glb(data: bytes) -> tuple[dict, bytes]:
    size = struct.unpack_from("<I", data, 12)[0]
    doc = json.loads(data[20:20 + size])
    blob_size = struct.unpack_from("<I", data, 20 + size)[0]
    return doc, data[28 + size:28 + size + blob_size]


#: a valid GLB of frames 0..2: accessor 0 the base POSITION, 1 and 2 the morph targets, 3 the indices
GLB_DOC, GLB_BIN = _split_glb(glb_bytes(V[:3], F))
DROP = object()


def glb_with(changes: dict, blob: bytes | None = None) -> bytes:
    """The valid GLB with ``changes`` applied: dotted paths (``accessors.0.count``) to values or DROP."""
    doc = copy.deepcopy(GLB_DOC)
    for dotted, value in changes.items():
        *parents, last = dotted.split(".")
        node = doc
        for part in parents:
            node = node[int(part)] if isinstance(node, list) else node.setdefault(part, {})
        if isinstance(node, list):
            node[int(last)] = value
        elif value is DROP:
            node.pop(last, None)
        else:
            node[last] = value
    return glb(doc, GLB_BIN if blob is None else blob)


def gltf_json(buffer_uri: str, byte_length: int = 360) -> bytes:
    """A .gltf (JSON) document whose one buffer has ``buffer_uri``."""
    doc = {"asset": {"version": "2.0"}, "buffers": [{"uri": buffer_uri, "byteLength": byte_length}],
           "bufferViews": [{"buffer": 0, "byteLength": byte_length}],
           "accessors": [{"bufferView": 0, "componentType": 5126, "count": byte_length // 12, "type": "VEC3"}],
           "meshes": [{"primitives": [{"attributes": {"POSITION": 0}}]}]}
    return json.dumps(doc).encode()


def ply(header_counts: tuple[int, int], body: bytes, fmt: str = "ascii") -> bytes:
    """A PLY of triangles whose header declares (vertices, faces) and whose data is ``body``."""
    nv, nf = header_counts
    return (f"ply\nformat {fmt} 1.0\nelement vertex {nv}\nproperty float x\nproperty float y\n"
            f"property float z\nelement face {nf}\nproperty list uchar int vertex_indices\nend_header\n").encode() + body


PLY_TRIANGLE = b"0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n"
BOUNDARY = "CorpusBoundary7MA4YWxk"


def multipart(*parts, boundary: str = BOUNDARY, close: bool = True) -> bytes:
    """A multipart body of (name, filename or None, data) parts."""
    out = b""
    for name, filename, data in parts:
        disposition = f'form-data; name="{name}"' + (f'; filename="{filename}"' if filename is not None else "")
        out += (f"--{boundary}\r\nContent-Disposition: {disposition}\r\n"
                "Content-Type: application/octet-stream\r\n\r\n").encode() + data + b"\r\n"
    return out + (f"--{boundary}--\r\n".encode() if close else b"")


MULTIPART = {"Content-Type": f"multipart/form-data; boundary={BOUNDARY}"}
JSON = {"Content-Type": "application/json"}


def upload(id_: str, data: bytes, expect: int, filename: str = "upload.bin", **kw) -> Case:
    return Case(id_, expect, "POST", "/v1/datasets", dict(MULTIPART), multipart(("file", filename, data)), **kw)


def chunked(body: bytes, size: int = 65536) -> bytes:
    """``body`` in the chunked transfer coding (a body without Content-Length)."""
    pieces = [body[i:i + size] for i in range(0, len(body), size)]
    return b"".join(b"%x\r\n%s\r\n" % (len(p), p) for p in pieces) + b"0\r\n\r\n"


def obj(vertex_lines: list[str], face_lines: list[str]) -> bytes:
    """An OBJ file of these lines."""
    return ("\n".join(vertex_lines + face_lines) + "\n").encode()


TRIANGLE_V = ["v 0 0 0", "v 1 0 0", "v 0 1 0"]


# ------------------------------------------------------------------ the corpus


def corpus(t: Targets) -> list[Case]:
    ds_a, job_a, ds_v, job_v = t.ds_a, t.job_a, t.ds_v, t.job_v
    hex24 = "0123456789abcdef01234567"
    good_npz = npz_bytes(V, F)
    good_weights = npy(np.zeros((4, 2)))
    nan_v = V.copy()
    nan_v[3, 7, 1] = np.nan
    inf_v = V.copy()
    inf_v[-1, -1, 2] = -np.inf

    def faces_with(value, dtype=np.int64):
        f = F.astype(dtype)
        f[5, 1] = value
        return f

    def job(id_, body, expect, headers=JSON, **kw):
        data = body if isinstance(body, bytes) else json.dumps(body).encode()
        return Case(f"job/{id_}", expect, "POST", "/v1/jobs", dict(headers), data, **kw)

    def job_with(id_, expect, **changes):
        body = {"dataset_id": ds_a, "method": "pca", "n_components": 2}
        body.update(changes)
        return job(id_, {k: v for k, v in body.items() if v is not DROP}, expect)

    def encode(id_, data, expect, filename="frames.npz", job_id=job_a, **kw):
        return Case(f"encode/{id_}", expect, "POST", f"/v1/jobs/{job_id}/encode", dict(MULTIPART),
                    multipart(("file", filename, data)), **kw)

    def decode(id_, expect, *parts, query="", job_id=job_a, **kw):
        parts = parts or (("weights", "w.npy", good_weights),)
        return Case(f"decode/{id_}", expect, "POST", f"/v1/jobs/{job_id}/decode{query}", dict(MULTIPART), multipart(*parts), **kw)

    def weights(id_, array_or_bytes, expect, **kw):
        data = array_or_bytes if isinstance(array_or_bytes, bytes) else npy(array_or_bytes)
        return decode(id_, expect, ("weights", "w.npy", data), **kw)

    def get(id_, path, expect, **kw):
        return Case(id_, expect, "GET", path, **kw)

    def raw(id_, data, expect, **kw):
        return Case(f"protocol/{id_}", expect, raw=data, key=None, **kw)

    host = b"Host: 127.0.0.1\r\nConnection: close\r\n"
    key = f"Authorization: Bearer {t.keys['attacker']}\r\n".encode()
    post_jobs = b"POST /v1/jobs HTTP/1.1\r\n" + host + key + b"Content-Type: application/json\r\n"
    big_obj = obj([f"v {i} 0 0" for i in range(5001)], ["f 1 2 3"])
    bomb_obj = b"v 0 0 0\n" * 250_000  # 2 MB that deflate to a few kB
    frame = obj_text(V[0], F)

    return [
        # npz: missing arrays, refused dtypes (object = pickle), shapes, non-finite values, faces, lying headers
        upload("npz/missing-faces", npz(vertices=V), 422),
        upload("npz/missing-vertices", npz(faces=F), 422),
        upload("npz/no-members", zip_bytes({}), 422),
        upload("npz/vertices-object-array-pickle", npz(vertices=np.array([V[0], None], dtype=object), faces=F), 422),
        upload("npz/faces-object-array-pickle", npz(vertices=V, faces=F.astype(object)), 422),
        upload("npz/vertices-complex", npz(vertices=V.astype(np.complex64), faces=F), 422),
        upload("npz/vertices-bool", npz(vertices=V > 0, faces=F), 422),
        upload("npz/vertices-strings", npz(vertices=V.astype("U8"), faces=F), 422),
        upload("npz/vertices-structured", npz(vertices=np.zeros((16, N, 3), dtype=[("a", "<f4")]), faces=F), 422),
        upload("npz/vertices-datetime", npz(vertices=np.zeros((16, N, 3), dtype="M8[s]"), faces=F), 422),
        upload("npz/vertices-2d", npz(vertices=V[0], faces=F), 422),
        upload("npz/vertices-4d", npz(vertices=V[None], faces=F), 422),
        upload("npz/vertices-last-axis-2", npz(vertices=V[..., :2], faces=F), 422),
        upload("npz/vertices-zero-frames", npz(vertices=V[:0], faces=F), 422),
        upload("npz/vertices-zero-vertices", npz(vertices=V[:, :0], faces=F), 422),
        upload("npz/faces-empty", npz(vertices=V, faces=F[:0]), 422),
        upload("npz/faces-quads", npz(vertices=V, faces=np.zeros((5, 4), np.int64)), 422),
        upload("npz/faces-1d", npz(vertices=V, faces=F.ravel()), 422),
        upload("npz/vertices-nan", npz(vertices=nan_v, faces=F), 422),
        upload("npz/vertices-minus-inf-last-frame", npz(vertices=inf_v, faces=F), 422),
        upload("npz/vertices-float16-inf", npz(vertices=np.full((2, N, 3), np.inf, np.float16), faces=F), 422),
        upload("npz/faces-out-of-range", npz(vertices=V, faces=faces_with(N)), 422),
        upload("npz/faces-negative", npz(vertices=V, faces=faces_with(-1)), 422),
        upload("npz/faces-fractional-float", npz(vertices=V, faces=faces_with(2.5, np.float64)), 422),
        upload("npz/faces-nan-float", npz(vertices=V, faces=faces_with(np.nan, np.float64)), 422),
        upload("npz/faces-huge-float", npz(vertices=V, faces=faces_with(1e300, np.float64)), 422),
        upload("npz/faces-int64-max", npz(vertices=V, faces=faces_with(2**63 - 1)), 422),
        upload("npz/faces-uint64-max", npz(vertices=V, faces=faces_with(2**64 - 1, np.uint64)), 422),
        upload("npz/names-wrong-count", npz(vertices=V, faces=F, names=np.array(["a", "b"])), 422),
        upload("npz/names-object-array", npz(vertices=V, faces=F, names=np.array(["a"] * 16, dtype=object)), 422),
        upload("npz/too-many-frames", npz(vertices=np.zeros((MAX_FRAMES + 1, N, 3), np.float32), faces=F), 413),
        upload("npz/header-declares-huge-shape",
               npz_members(vertices=npy_raw("{'descr': '<f4', 'fortran_order': False, 'shape': (1000000000000, 30, 3), }"),
                           faces=npy(F)), 413),
        upload("npz/header-declares-huge-vertex-count",
               npz_members(vertices=npy_raw("{'descr': '<f4', 'fortran_order': False, 'shape': (2, 1000000000, 3), }"),
                           faces=npy(F)), 413),
        upload("npz/header-shape-exceeds-data",
               npz_members(vertices=npy_raw("{'descr': '<f4', 'fortran_order': False, 'shape': (16, 30, 3), }", b"\0" * 100),
                           faces=npy(F)), 422),
        upload("npz/header-negative-shape",
               npz_members(vertices=npy_raw("{'descr': '<f4', 'fortran_order': False, 'shape': (-16, 30, 3), }"),
                           faces=npy(F)), 422),
        upload("npz/header-not-a-dict", npz_members(vertices=npy_raw("[1, 2, 3]"), faces=npy(F)), 422),
        upload("npz/header-python-expression",
               npz_members(vertices=npy_raw("__import__('os').system('touch pwned')"), faces=npy(F)), 422),
        upload("npz/header-version-9", npz_members(vertices=npy_raw("{}", version=(9, 0)), faces=npy(F)), 422),
        upload("npz/header-bad-magic", npz_members(vertices=b"\x93NUMPX" + npy(V)[6:], faces=npy(F)), 422),
        upload("npz/member-path-traversal", zip_bytes({"../vertices.npy": npy(V), "faces.npy": npy(F)}), 422),
        upload("npz/duplicate-members", raw_zip(("vertices.npy", npy(V)), ("vertices.npy", npy(V[:2])),
                                                ("faces.npy", npy(F))), 422),
        upload("npz/compressed-bomb", _compressed_npz_bomb(), 413),
        upload("npz/truncated", good_npz[:len(good_npz) // 2], 422, "cut.npz"),
        upload("npz/not-a-zip", b"\x89PNG\r\n\x1a\n" + b"\0" * 200, 422, "x.npz"),
        upload("npz/empty-file", b"", 422, "x.npz"),

        # obj: indices, numbers, garbage
        upload("obj/face-index-past-end", obj(TRIANGLE_V, ["f 1 2 99"]), 422, "f.obj"),
        upload("obj/face-index-zero", obj(TRIANGLE_V, ["f 0 1 2"]), 422, "f.obj"),
        upload("obj/negative-index-before-first", obj(TRIANGLE_V, ["f -1 -2 -9"]), 422, "f.obj"),
        upload("obj/fractional-face-index", obj(TRIANGLE_V, ["f 1.5 2 3"]), 422, "f.obj"),
        upload("obj/huge-face-index", obj(TRIANGLE_V, ["f 1 2 " + "9" * 40]), 422, "f.obj"),
        upload("obj/non-numeric-vertex", obj(["v a b c", "v 1 0 0", "v 0 1 0"], ["f 1 2 3"]), 422, "f.obj"),
        upload("obj/non-numeric-face", obj(TRIANGLE_V, ["f a b c"]), 422, "f.obj"),
        upload("obj/two-corner-face", obj(TRIANGLE_V, ["f 1 2"]), 422, "f.obj"),
        upload("obj/no-faces", obj(TRIANGLE_V, []), 422, "f.obj"),
        upload("obj/no-vertices", obj([], ["f 1 2 3"]), 422, "f.obj"),
        upload("obj/nan-vertex", obj(["v nan 0 0", "v 1 0 0", "v 0 1 0"], ["f 1 2 3"]), 422, "f.obj"),
        upload("obj/overflowing-vertex", obj(["v 1e999 0 0", "v 1 0 0", "v 0 1 0"], ["f 1 2 3"]), 422, "f.obj"),
        upload("obj/garbage-bytes", b"v " + bytes(range(256)) * 8, 422, "f.obj"),
        upload("obj/nul-bytes", obj(TRIANGLE_V, ["f 1 2 3"]).replace(b" ", b"\0"), 422, "f.obj"),
        upload("obj/only-comments", b"# nothing\n# here\n", 422, "f.obj"),
        upload("obj/too-many-vertices", big_obj, 413, "f.obj"),

        # ply: declared counts against the data, truncated binary, broken headers
        upload("ply/declares-more-faces", ply((3, 1000), PLY_TRIANGLE), 422, "f.ply"),
        upload("ply/declares-more-vertices", ply((1000, 1), PLY_TRIANGLE), 422, "f.ply"),
        upload("ply/declares-huge-counts-binary", ply((10**10, 10**10), b"\0" * 64, "binary_little_endian"), 422, "f.ply"),
        upload("ply/truncated-binary", ply((3, 1), struct.pack("<9f", 0, 0, 0, 1, 0, 0, 0, 1, 0)[:20],
                                           "binary_little_endian"), 422, "f.ply"),
        upload("ply/negative-count", ply((-3, 1), PLY_TRIANGLE), 422, "f.ply"),
        upload("ply/unknown-format", ply((3, 1), PLY_TRIANGLE, "banana"), 422, "f.ply"),
        upload("ply/no-end-header", b"ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\n", 422, "f.ply"),
        upload("ply/face-out-of-range", ply((3, 1), b"0 0 0\n1 0 0\n0 1 0\n3 0 1 7\n"), 422, "f.ply"),
        upload("ply/nan-vertex", ply((3, 1), b"nan 0 0\n1 0 0\n0 1 0\n3 0 1 2\n"), 422, "f.ply"),
        upload("ply/face-list-cut-short", ply((3, 1), b"0 0 0\n1 0 0\n0 1 0\n3 0 1\n"), 422, "f.ply"),

        # off
        upload("off/declares-more-vertices", b"OFF\n100 1 0\n0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n", 422, "f.off"),
        upload("off/non-numeric", b"OFF\n3 1 0\nx y z\n1 0 0\n0 1 0\n3 0 1 2\n", 422, "f.off"),
        upload("off/face-out-of-range", b"OFF\n3 1 0\n0 0 0\n1 0 0\n0 1 0\n3 0 1 5\n", 422, "f.off"),

        # glb: container, JSON chunk, accessor counts and indices, buffer views, URIs, component types
        upload("glb/bad-magic", glb(GLB_DOC, GLB_BIN, magic=b"glTX"), 422, "x.glb"),
        upload("glb/bad-magic-no-name", glb(GLB_DOC, GLB_BIN, magic=b"gLtF"), 422, "upload"),
        upload("glb/version-1", glb(GLB_DOC, GLB_BIN, version=1), 422, "x.glb"),
        upload("glb/length-past-end", glb(GLB_DOC, GLB_BIN, length=10**6), 422, "x.glb"),
        upload("glb/length-cuts-chunk", glb(GLB_DOC, GLB_BIN, length=40), 422, "x.glb"),
        upload("glb/truncated-header", glb(GLB_DOC, GLB_BIN)[:16], 422, "x.glb"),
        upload("glb/no-json-chunk", b"glTF" + struct.pack("<II", 2, 20 + 8) + struct.pack("<II", 8, 0x004E4942) + b"\0" * 8,
               422, "x.glb"),
        upload("glb/json-not-utf8", glb(b'{"asset": "\xff\xfe"}'), 422, "x.glb"),
        upload("glb/json-garbage", glb(b"this is not json"), 422, "x.glb"),
        upload("glb/json-array", glb(b"[]"), 422, "x.glb"),
        upload("glb/json-deep-nesting", glb(b"[" * 100_000), 422, "x.glb"),
        upload("glb/no-meshes", glb_with({"meshes": []}), 422, "x.glb"),
        upload("glb/mode-points", glb_with({"meshes.0.primitives.0.mode": 0}), 422, "x.glb"),
        upload("glb/count-text", glb_with({"accessors.0.count": "thirty"}), 422, "x.glb"),
        upload("glb/count-numeric-string", glb_with({f"accessors.{i}.count": "30" for i in range(3)}), 422, "x.glb"),
        upload("glb/position-index-string", glb_with({"meshes.0.primitives.0.attributes.POSITION": "0"}), 422, "x.glb"),
        upload("glb/count-negative", glb_with({"accessors.0.count": -30}), 422, "x.glb"),
        upload("glb/count-fractional", glb_with({f"accessors.{i}.count": 30.5 for i in range(3)}), 422, "x.glb"),
        upload("glb/count-boolean", glb_with({"accessors.0.count": True}), 422, "x.glb"),
        upload("glb/count-overflowing", glb_with({"accessors.0.count": 1e400}), 422, "x.glb"),
        upload("glb/position-accessor-missing", glb_with({"meshes.0.primitives.0.attributes.POSITION": 99}), 422, "x.glb"),
        upload("glb/position-accessor-negative", glb_with({"meshes.0.primitives.0.attributes.POSITION": -1}), 422, "x.glb"),
        upload("glb/accessors-without-bufferview-huge-count",
               glb_with({"accessors.0": {"componentType": 5126, "type": "VEC3", "count": 10**6},
                         "accessors.1": {"componentType": 5126, "type": "VEC3", "count": 10**6},
                         "accessors.2": {"componentType": 5126, "type": "VEC3", "count": 10**6}}), 413, "x.glb"),
        upload("glb/accessors-without-bufferview-zero-bomb",
               glb_with({"accessors": [{"componentType": 5126, "type": "VEC3", "count": 1500}] * 2,
                         "meshes.0.primitives.0": {"attributes": {"POSITION": 0}, "targets": [{"POSITION": 1}] * 50}}),
               413, "x.glb"),
        upload("glb/bufferview-past-buffer", glb_with({"bufferViews.0.byteLength": 10**6}), 422, "x.glb"),
        upload("glb/bufferview-offset-past-buffer", glb_with({"bufferViews.0.byteOffset": 10**9}), 422, "x.glb"),
        upload("glb/bufferview-negative-length", glb_with({"bufferViews.0.byteLength": -4}), 422, "x.glb"),
        upload("glb/accessor-offset-past-view", glb_with({"accessors.0.byteOffset": 4000}), 422, "x.glb"),
        upload("glb/accessor-negative-offset", glb_with({"accessors.0.byteOffset": -12}), 422, "x.glb"),
        upload("glb/stride-smaller-than-element", glb_with({"bufferViews.0.byteStride": 4}), 422, "x.glb"),
        upload("glb/buffer-index-missing", glb_with({"bufferViews.0.buffer": 7}), 422, "x.glb"),
        upload("glb/buffer-without-bin-chunk", glb_with({}, blob=b""), 422, "x.glb"),
        upload("glb/external-uri", glb_with({"buffers.0.uri": "frames.bin"}), 422, "x.glb"),
        upload("glb/file-uri", glb_with({"buffers.0.uri": "file:///etc/passwd"}), 422, "x.glb"),
        upload("glb/http-uri", glb_with({"buffers.0.uri": "http://169.254.169.254/latest/meta-data"}), 422, "x.glb"),
        upload("glb/parent-dir-uri", glb_with({"buffers.0.uri": "../../../../etc/shadow"}), 422, "x.glb"),
        upload("glb/component-type-double", glb_with({"accessors.0.componentType": 5130}), 422, "x.glb"),
        upload("glb/component-type-string", glb_with({"accessors.0.componentType": "FLOAT"}), 422, "x.glb"),
        upload("glb/position-vec2", glb_with({"accessors.0.type": "VEC2"}), 422, "x.glb"),
        upload("glb/indices-float", glb_with({"accessors.3.componentType": 5126}), 422, "x.glb"),
        upload("glb/indices-normalized", glb_with({"accessors.3.normalized": True}), 422, "x.glb"),
        upload("glb/indices-not-multiple-of-3", glb_with({"accessors.3.count": 83}), 422, "x.glb"),
        upload("glb/indices-out-of-range", glb_with({"accessors.3.bufferView": 0, "accessors.3.count": 90}), 422, "x.glb"),
        upload("glb/non-indexed-not-multiple-of-3",
               glb_with({"meshes.0.primitives.0.indices": DROP, "accessors.0.count": 29, "accessors.1.count": 29,
                         "accessors.2.count": 29}), 422, "x.glb"),
        upload("glb/required-extension", glb_with({"extensionsRequired": ["KHR_draco_mesh_compression"]}), 422, "x.glb"),
        upload("glb/extensions-required-not-a-list", glb_with({"extensionsRequired": 5}), 422, "x.glb"),
        upload("glb/target-count-mismatch", glb_with({"accessors.1.count": 20}), 422, "x.glb"),
        upload("glb/sparse-count-too-large",
               glb_with({"accessors.1.sparse": {"count": 100, "indices": {"bufferView": 3, "componentType": 5125},
                                                "values": {"bufferView": 1}}}), 422, "x.glb"),
        upload("glb/sparse-index-out-of-range",
               glb_with({"accessors.1.sparse": {"count": 3, "indices": {"bufferView": 0, "componentType": 5125},
                                                "values": {"bufferView": 1}}}), 422, "x.glb"),
        upload("glb/sparse-indices-float",
               glb_with({"accessors.1.sparse": {"count": 3, "indices": {"bufferView": 3, "componentType": 5126},
                                                "values": {"bufferView": 1}}}), 422, "x.glb"),
        upload("glb/too-many-targets", glb_with({"meshes.0.primitives.0.targets": [{"POSITION": 1}] * (MAX_FRAMES + 20)}),
               413, "x.glb"),
        upload("glb/position-nan", glb_with({}, blob=struct.pack("<f", float("nan")) + GLB_BIN[4:]), 422, "x.glb"),
        upload("glb/primitives-not-a-list", glb_with({"meshes.0.primitives": {"attributes": {}}}), 422, "x.glb"),
        upload("glb/accessors-null", glb_with({"accessors": None}), 422, "x.glb"),

        # gltf (JSON): buffers by URI
        upload("gltf/external-uri", gltf_json("frames.bin"), 422, "x.gltf"),
        upload("gltf/file-uri", gltf_json("file:///etc/passwd"), 422, "x.gltf"),
        upload("gltf/data-uri-not-base64", gltf_json("data:application/octet-stream,AAAA"), 422, "x.gltf"),
        upload("gltf/data-uri-bad-base64", gltf_json("data:application/octet-stream;base64,!!!!"), 422, "x.gltf"),
        upload("gltf/huge-data-uri", gltf_json("data:application/octet-stream;base64," + "A" * (MAX_UPLOAD + 200_000)),
               413, "x.gltf"),

        # zip: archives of frames
        upload("zip/mismatched-vertex-counts", zip_bytes({"frame0.obj": frame, "frame1.obj": obj_text(V[1][:-1], F[:-1])}),
               422, "f.zip"),
        upload("zip/mismatched-faces", zip_bytes({"frame0.obj": frame, "frame1.obj": obj_text(V[1], F[::-1])}), 422, "f.zip"),
        upload("zip/path-traversal", zip_bytes({"frame0.obj": frame, "../frame1.obj": frame}), 422, "f.zip"),
        upload("zip/deep-path-traversal", zip_bytes({"frames/../../../etc/frame1.obj": frame}), 422, "f.zip"),
        upload("zip/backslash-traversal", raw_zip(("frame0.obj", frame), ("..\\..\\frame1.obj", frame)), 422, "f.zip"),
        upload("zip/absolute-name", raw_zip(("/tmp/frame0.obj", frame)), 422, "f.zip"),
        upload("zip/drive-letter-name", raw_zip(("C:/frame0.obj", frame)), 422, "f.zip"),
        upload("zip/symlink-member", raw_zip(("frame0.obj", b"/etc/passwd"), symlink=True), 422, "f.zip"),
        upload("zip/encrypted-member", raw_zip(("frame0.obj", frame), compression=zipfile.ZIP_STORED, flag_bits=1),
               422, "f.zip"),
        upload("zip/duplicate-names", raw_zip(("frame0.obj", frame), ("frame0.obj", frame)), 422, "f.zip"),
        upload("zip/bomb-member-ratio", zip_bytes({"frame0.obj": bomb_obj}), 413, "f.zip"),
        upload("zip/nested-zip", zip_bytes({"inner.zip": frames_zip(2)}), 422, "f.zip"),
        upload("zip/no-mesh-members", zip_bytes({"readme.txt": b"hello", "data.bin": b"\0" * 10}), 422, "f.zip"),
        upload("zip/only-hidden-members", zip_bytes({".frame0.obj": frame, "__MACOSX/frame1.obj": frame}), 422, "f.zip"),
        upload("zip/empty-archive", zip_bytes({}), 422, "f.zip"),
        upload("zip/too-many-members", zip_bytes({f"n{i}.txt": b"" for i in range(201)}), 413, "f.zip"),
        upload("zip/too-many-frames", zip_bytes({f"frame{i}.obj": b"" for i in range(MAX_FRAMES + 1)}), 413, "f.zip"),
        upload("zip/end-record-claims-many-members", b"PK\x05\x06" + struct.pack("<HHHHIIH", 0, 0, 60000, 60000, 0, 0, 0),
               413, "f.zip"),
        upload("zip/truncated", frames_zip(3)[:-30], 422, "f.zip"),
        upload("zip/corrupt-member-crc",
               patch(raw_zip(("frame0.obj", frame), compression=zipfile.ZIP_STORED), b"v ", 2, b"X", occurrence=0),
               422, "f.zip"),
        upload("zip/central-directory-size-lie",
               patch(raw_zip(("frame0.obj", frame), compression=zipfile.ZIP_STORED), b"PK\x01\x02", 24,
                     struct.pack("<I", len(frame) + 100)), 422, "f.zip"),
        upload("zip/one-bad-frame", frames_zip(2, **{"frame2.obj": b"v 1 2\nf x y z\n"}), 422, "f.zip"),
        upload("zip/nan-frame", frames_zip(2, **{"frame2.obj": frame.replace(b"v ", b"v nan ", 1)}), 422, "f.zip"),

        # multipart: request shapes of an upload
        Case("multipart/no-file-field", 422, "POST", "/v1/datasets", dict(MULTIPART), multipart(("other", None, b"x"))),
        Case("multipart/wrong-field-name", 422, "POST", "/v1/datasets", dict(MULTIPART),
             multipart(("upload", "s.npz", b"PK\x05\x06" + b"\0" * 18))),
        Case("multipart/two-files", 422, "POST", "/v1/datasets", dict(MULTIPART),
             multipart(("file", "a.npz", b"garbage"), ("file", "b.npz", b"garbage"))),
        Case("multipart/no-boundary", 415, "POST", "/v1/datasets", {"Content-Type": "multipart/form-data"},
             multipart(("file", "s.npz", good_npz))),
        Case("multipart/empty-boundary", 400, "POST", "/v1/datasets", {"Content-Type": "multipart/form-data; boundary="},
             multipart(("file", "s.npz", good_npz))),
        Case("multipart/octet-stream", 415, "POST", "/v1/datasets", {"Content-Type": "application/octet-stream"}, good_npz),
        Case("multipart/json", 415, "POST", "/v1/datasets", dict(JSON), b'{"file": "x"}'),
        Case("multipart/form-urlencoded", 415, "POST", "/v1/datasets",
             {"Content-Type": "application/x-www-form-urlencoded"}, b"file=x"),
        Case("multipart/no-content-type", 415, "POST", "/v1/datasets", {}, good_npz),
        Case("multipart/mixed", 415, "POST", "/v1/datasets", {"Content-Type": f"multipart/mixed; boundary={BOUNDARY}"},
             multipart(("file", "s.npz", good_npz))),
        Case("multipart/no-closing-boundary", 400, "POST", "/v1/datasets", dict(MULTIPART),
             multipart(("file", "s.npz", good_npz), close=False)),
        Case("multipart/cut-in-part-headers", 400, "POST", "/v1/datasets", dict(MULTIPART),
             multipart(("file", "s.npz", good_npz))[:60]),
        Case("multipart/empty-body", 400, "POST", "/v1/datasets", dict(MULTIPART), b""),
        Case("multipart/other-boundary-in-body", 400, "POST", "/v1/datasets", dict(MULTIPART),
             multipart(("file", "s.npz", good_npz), boundary="SomethingElse")),
        Case("multipart/garbage-part-headers", 400, "POST", "/v1/datasets", dict(MULTIPART),
             f"--{BOUNDARY}\r\n\x00\x01\x02 no colon here\r\n\r\ndata\r\n--{BOUNDARY}--\r\n".encode()),
        Case("multipart/large-other-field", 422, "POST", "/v1/datasets", dict(MULTIPART),
             multipart(("note", None, b"x" * 5000), ("file", "s.npz", b"garbage"))),
        upload("multipart/empty-file", b"", 422, "s.npz"),
        upload("multipart/filename-traversal", b"garbage", 422, f"../../../../tmp/{EVIL}.npz"),
        upload("multipart/filename-absolute", b"garbage", 422, f"/etc/cron.d/{EVIL}"),
        upload("multipart/filename-nul", b"garbage", 422, "evil\x00.npz"),
        upload("multipart/filename-very-long", b"garbage", 400, "a" * 5000 + ".npz"),  # past the parser's part-header cap
        upload("multipart/filename-dots", b"garbage", 422, ".."),
        Case("multipart/declared-length-over-limit", 413, "POST", "/v1/datasets",
             {**MULTIPART, "Content-Length": str(10**9)}, multipart(("file", "s.npz", good_npz))[:100]),
        Case("multipart/expect-100-continue-over-limit", 413, "POST", "/v1/datasets",
             {**MULTIPART, "Content-Length": str(10**9), "Expect": "100-continue"}, b""),
        Case("multipart/streamed-over-limit", 413, "POST", "/v1/datasets", {**MULTIPART, "Transfer-Encoding": "chunked"},
             chunked(multipart(("file", "big.npz", b"\0" * (MAX_UPLOAD + 100_000))))),
        Case("multipart/streamed-huge-part-header", 400, "POST", "/v1/datasets", {**MULTIPART, "Transfer-Encoding": "chunked"},
             chunked(f"--{BOUNDARY}\r\nContent-Disposition: form-data; name=\"file\"; filename=\"".encode()
                     + b"a" * 200_000)),
        Case("multipart/streamed-huge-preamble", 413, "POST", "/v1/datasets", {**MULTIPART, "Transfer-Encoding": "chunked"},
             chunked(b"x" * (MAX_UPLOAD + 100_000) + multipart(("file", "s.npz", b"garbage")))),
        Case("multipart/stalled-body", 408, "POST", "/v1/datasets", {**MULTIPART, "Content-Length": "100000"},
             multipart(("file", "s.npz", good_npz))[:200]),

        # job: JSON bodies of POST /v1/jobs
        job("not-json", b"{", 422),
        job("empty-body", b"", 422),
        job("array", [], 422),
        job("null", b"null", 422),
        job("string", b'"pca"', 422),
        job("number", b"42", 422),
        job("deep-nesting", b"[" * 100_000, 400),
        job("deep-object-nesting", b'{"a":' * 20_000 + b"1" + b"}" * 20_000, 400),
        job("invalid-utf8", b'{"dataset_id": "\xff\xfe", "method": "pca", "n_components": 2}', 400),
        job("text-plain", json.dumps({"dataset_id": ds_a, "method": "pca", "n_components": 2}).encode(), 422,
            headers={"Content-Type": "text/plain"}),
        job("no-content-type", json.dumps({"dataset_id": ds_a, "method": "pca", "n_components": 2}).encode(), 422,
            headers={}),
        job("multipart-content-type", json.dumps({"dataset_id": ds_a, "method": "pca", "n_components": 2}).encode(), 422,
            headers=MULTIPART),
        job("body-over-cap", json.dumps({"dataset_id": ds_a, "method": "pca", "pad": "x" * 300_000}).encode(), 413),
        job("declared-length-over-cap", b"{}", 413, headers={**JSON, "Content-Length": str(10**8)}),
        job("declared-length-30-digits", b"{}", 400, headers={**JSON, "Content-Length": "9" * 30}),
        job("streamed-over-cap", chunked(b"[" + b"0," * 200_000 + b"0]"), 413, headers={**JSON, "Transfer-Encoding": "chunked"}),
        job("stalled-body", b'{"dataset_id": ', 408, headers={**JSON, "Content-Length": "1000"}),
        job("integer-5000-digits", b'{"dataset_id": "%s", "method": "pca", "n_components": %s}'
            % (ds_a.encode(), b"9" * 5000), 400),
        job_with("n-components-1e400", 422, n_components=float("inf")),
        job("n-components-1e400-literal", b'{"dataset_id": "%s", "method": "pca", "n_components": 1e400}' % ds_a.encode(), 422),
        job("energy-nan-literal", b'{"dataset_id": "%s", "method": "pca", "energy": NaN}' % ds_a.encode(), 422),
        job("energy-infinity-literal", b'{"dataset_id": "%s", "method": "pca", "energy": Infinity}' % ds_a.encode(), 422),
        job("seed-minus-infinity", b'{"dataset_id": "%s", "method": "pca", "n_components": 2, "seed": -Infinity}'
            % ds_a.encode(), 422),
        job("duplicate-keys-last-invalid", b'{"dataset_id": "%s", "method": "pca", "n_components": 2, "n_components": -1}'
            % ds_a.encode(), 422),
        job_with("n-components-zero", 422, n_components=0),
        job_with("n-components-negative", 422, n_components=-1),
        job_with("n-components-fractional", 422, n_components=2.5),
        job_with("n-components-string", 422, n_components="3"),
        job_with("n-components-true", 422, n_components=True),
        job_with("n-components-huge", 422, n_components=10**30),
        job_with("n-components-over-frames", 422, n_components=1000),
        job_with("n-components-list", 422, n_components=[2]),
        job_with("no-size-field", 422, n_components=DROP),
        job_with("n-components-null-only", 422, n_components=None),
        job_with("energy-zero", 422, n_components=DROP, energy=0),
        job_with("energy-over-one", 422, n_components=DROP, energy=1.5),
        job_with("energy-negative", 422, n_components=DROP, energy=-0.1),
        job_with("energy-string", 422, n_components=DROP, energy="0.9"),
        job_with("n-components-with-energy", 422, energy=0.9),
        job_with("target-error-zero", 422, n_components=DROP, target_error=0),
        job_with("target-error-negative", 422, n_components=DROP, target_error=-1.0),
        job_with("target-error-with-sparse-method", 422, n_components=DROP, method="splocs", target_error=0.1),
        job_with("max-bytes-zero", 422, n_components=DROP, max_bytes=0),
        job_with("max-bytes-huge", 422, n_components=DROP, max_bytes=10**13),
        job_with("max-bytes-too-small", 422, n_components=DROP, max_bytes=1),
        job_with("unknown-method", 422, method="svd"),
        job_with("method-uppercase", 422, method="PCA"),
        job_with("method-empty", 422, method=""),
        job_with("method-null", 422, method=None),
        job_with("method-number", 422, method=5),
        job_with("method-missing", 422, method=DROP),
        job_with("dataset-missing", 422, dataset_id=DROP),
        job_with("dataset-foreign", 422, dataset_id=ds_v),
        job_with("dataset-nonexistent", 422, dataset_id="ds_" + hex24),
        job_with("dataset-malformed", 422, dataset_id="ds_xyz"),
        job_with("dataset-nul", 422, dataset_id="ds_\u0000" + "0" * 23),
        job_with("dataset-number", 422, dataset_id=12345),
        job_with("dataset-very-long", 422, dataset_id="ds_" + "f" * 10_000),
        job_with("dataset-job-id", 422, dataset_id=job_a),
        job_with("dataset-sql", 422, dataset_id="ds_' OR '1'='1"),
        job_with("folds-one", 422, folds=1),
        job_with("folds-over-frames", 422, folds=17),
        job_with("folds-huge", 422, folds=10**7),
        job_with("folds-string", 422, folds="2"),
        job_with("seed-negative", 422, seed=-1),
        job_with("seed-2-to-63", 422, seed=2**63),
        job_with("seed-fractional", 422, seed=1.5),
        job_with("unknown-field", 422, evil=1),
        job_with("unknown-param", 422, params={"evil": 1}),
        job_with("param-bad-solver", 422, params={"solver": "magic"}),
        job_with("param-bool-as-string", 422, params={"subtract_mean": "yes"}),
        job_with("params-list", 422, params=[1, 2]),
        job_with("params-string", 422, params="solver=auto"),
        job_with("sparse-param-on-pca", 422, params={"sparsity": 1.0}),
        job_with("sparsity-negative", 422, method="splocs", params={"sparsity": -1.0}),
        job_with("rho-zero", 422, method="splocs", params={"rho": 0.0}),
        job_with("iterations-too-many", 422, method="splocs", params={"n_iter": 10**6}),
        job_with("iteration-product-too-large", 422, method="splocs", folds=4, params={"n_iter": 1000, "n_admm_iter": 1000}),
        job_with("laplacian-zero", 422, method="splocs_lap", params={"laplacian": 0}),
        job_with("rest-shape-string", 422, method="splocs", params={"rest_shape": "last"}),
        job_with("mass-frame-out-of-range", 422, mass=99),
        job_with("mass-negative", 422, mass=-1),
        job_with("mass-unknown-word", 422, mass="heavy"),
        job_with("center-unknown", 422, center="bogus"),
        job_with("mass-in-params", 422, params={"mass": "median"}),

        # query: list and decode parameters
        get("query/jobs-limit-zero", "/v1/jobs?limit=0", 422),
        get("query/jobs-limit-over-max", "/v1/jobs?limit=1001", 422),
        get("query/jobs-limit-negative", "/v1/jobs?limit=-1", 422),
        get("query/jobs-limit-text", "/v1/jobs?limit=abc", 422),
        get("query/jobs-limit-exponent", "/v1/jobs?limit=1e3", 422),
        get("query/jobs-limit-nul", "/v1/jobs?limit=%00", 422),
        get("query/jobs-limit-empty", "/v1/jobs?limit=", 422),
        get("query/jobs-limit-hex", "/v1/jobs?limit=0x10", 422),
        get("query/jobs-offset-negative", "/v1/jobs?offset=-1", 422),
        get("query/jobs-offset-1e20", "/v1/jobs?offset=1e20", 422),
        get("query/jobs-offset-2-to-63", "/v1/jobs?offset=9223372036854775808", 422),
        get("query/jobs-offset-int64-max", "/v1/jobs?offset=9223372036854775807", 422),
        get("query/jobs-offset-over-max", "/v1/jobs?offset=1000000001", 422),
        get("query/jobs-offset-5000-digits", "/v1/jobs?offset=" + "9" * 5000, 422),
        get("query/jobs-state-unknown", "/v1/jobs?state=sleeping", 422),
        get("query/jobs-state-uppercase", "/v1/jobs?state=QUEUED", 422),
        get("query/jobs-state-nul", "/v1/jobs?state=%00", 422),
        get("query/jobs-state-second-unknown", "/v1/jobs?state=queued&state=bogus", 422),
        get("query/jobs-dataset-malformed", "/v1/jobs?dataset_id=ds_x", 422),
        get("query/jobs-dataset-nul", "/v1/jobs?dataset_id=%00", 422),
        get("query/jobs-method-nul", "/v1/jobs?method=%00", 422),
        get("query/jobs-method-uppercase", "/v1/jobs?method=PCA", 422),
        get("query/jobs-method-long", "/v1/jobs?method=" + "a" * 500, 422),
        get("query/jobs-very-long-query", "/v1/jobs?method=" + "a" * 12_000, 422),
        get("query/datasets-limit-zero", "/v1/datasets?limit=0", 422),
        get("query/datasets-limit-over-max", "/v1/datasets?limit=1001", 422),
        get("query/datasets-offset-negative", "/v1/datasets?offset=-1", 422),
        get("query/datasets-offset-2-to-63", "/v1/datasets?offset=9223372036854775808", 422),
        get("query/datasets-limit-float", "/v1/datasets?limit=2.5", 422),
        decode("format-unknown", 422, query="?format=xml"),
        decode("format-uppercase", 422, query="?format=NPZ"),
        decode("format-nul", 422, query="?format=npz%00"),
        decode("fps-zero", 422, query="?format=glb&fps=0"),
        decode("fps-negative", 422, query="?format=glb&fps=-24"),
        decode("fps-nan", 422, query="?format=glb&fps=nan"),
        decode("fps-infinity", 422, query="?format=glb&fps=inf"),
        decode("fps-1e400", 422, query="?format=glb&fps=1e400"),
        decode("fps-over-max", 422, query="?format=glb&fps=1001"),
        decode("fps-text", 422, query="?format=glb&fps=fast"),

        # ids: malformed ids in paths, artifact names
        get("ids/job-not-hex", "/v1/jobs/job_xyz", 422),
        get("ids/job-nul", "/v1/jobs/%00", 422),
        get("ids/job-nul-inside", "/v1/jobs/job_%00" + "0" * 23, 422),
        get("ids/job-uppercase-prefix", "/v1/jobs/JOB_" + hex24, 422),
        get("ids/job-uppercase-hex", "/v1/jobs/job_" + hex24.upper(), 422),
        get("ids/job-23-digits", "/v1/jobs/job_" + hex24[:-1], 422),
        get("ids/job-25-digits", "/v1/jobs/job_" + hex24 + "0", 422),
        get("ids/job-trailing-nul", f"/v1/jobs/{job_a}%00", 422),
        get("ids/job-unicode", "/v1/jobs/job_%E2%80%8B" + hex24[1:], 422),
        get("ids/job-is-a-dataset-id", f"/v1/jobs/{ds_a}", 422),
        get("ids/dataset-is-a-job-id", f"/v1/datasets/{job_a}", 422),
        get("ids/dataset-4000-digits", "/v1/datasets/ds_" + "f" * 4000, 422),
        get("ids/dataset-sql", "/v1/datasets/ds_'%20OR%20'1'='1", 422),
        Case("ids/delete-dataset-malformed", 422, "DELETE", "/v1/datasets/ds_x"),
        Case("ids/delete-job-nul", 422, "DELETE", "/v1/jobs/%00"),
        Case("ids/cancel-malformed", 422, "POST", "/v1/jobs/job_x/cancel"),
        Case("ids/encode-malformed", 422, "POST", "/v1/jobs/job_x/encode", dict(MULTIPART),
             multipart(("file", "f.npz", good_npz))),
        get("ids/artifacts-malformed-job", "/v1/jobs/job_" + "0" * 23 + "g/artifacts", 422),
        get("ids/artifact-encoded-traversal", f"/v1/jobs/{job_a}/artifacts/..%2F..%2F..%2Fqshape.db", 404),
        get("ids/artifact-dot-dot", f"/v1/jobs/{job_a}/artifacts/%2e%2e", 404),
        get("ids/artifact-dot", f"/v1/jobs/{job_a}/artifacts/.", 404),
        get("ids/artifact-raw-traversal", f"/v1/jobs/{job_a}/artifacts/../../../../etc/passwd", 404),
        get("ids/artifact-backslash-traversal", f"/v1/jobs/{job_a}/artifacts/..%5C..%5Cqshape.db", 422),
        get("ids/artifact-absolute", f"/v1/jobs/{job_a}/artifacts/%2Fetc%2Fpasswd", 404),
        get("ids/artifact-nul", f"/v1/jobs/{job_a}/artifacts/model.npz%00", 422),
        get("ids/artifact-too-long", f"/v1/jobs/{job_a}/artifacts/" + "a" * 101, 422),
        get("ids/artifact-unknown", f"/v1/jobs/{job_a}/artifacts/secrets.txt", 404),
        get("ids/artifact-hidden", f"/v1/jobs/{job_a}/artifacts/.env", 404),
        get("ids/artifact-below-file", f"/v1/jobs/{job_a}/artifacts/result.json/more", 404),

        # foreign: the victim's objects with the attacker's key, and the reverse; ids no one has
        get("foreign/get-dataset", f"/v1/datasets/{ds_v}", 404),
        Case("foreign/delete-dataset", 404, "DELETE", f"/v1/datasets/{ds_v}"),
        get("foreign/get-job", f"/v1/jobs/{job_v}", 404),
        Case("foreign/delete-job", 404, "DELETE", f"/v1/jobs/{job_v}"),
        Case("foreign/cancel-job", 404, "POST", f"/v1/jobs/{job_v}/cancel"),
        get("foreign/list-artifacts", f"/v1/jobs/{job_v}/artifacts", 404),
        get("foreign/download-result", f"/v1/jobs/{job_v}/artifacts/result.json", 404),
        get("foreign/download-model", f"/v1/jobs/{job_v}/artifacts/model.npz", 404),
        encode("foreign-job", good_npz, 404, job_id=job_v),
        decode("foreign-job", 404, job_id=job_v),
        get("foreign/victim-reads-attacker-dataset", f"/v1/datasets/{ds_a}", 404, key="victim"),
        Case("foreign/victim-deletes-attacker-dataset", 404, "DELETE", f"/v1/datasets/{ds_a}", key="victim"),
        Case("foreign/victim-deletes-attacker-job", 404, "DELETE", f"/v1/jobs/{job_a}", key="victim"),
        get("foreign/victim-reads-attacker-weights", f"/v1/jobs/{job_a}/artifacts/weights.npy", 404, key="victim"),
        get("foreign/nonexistent-job", "/v1/jobs/job_" + hex24, 404),
        get("foreign/nonexistent-dataset", "/v1/datasets/ds_" + hex24, 404),
        get("foreign/nonexistent-artifacts", f"/v1/jobs/job_{hex24}/artifacts", 404),
        Case("foreign/nonexistent-cancel", 404, "POST", f"/v1/jobs/job_{hex24}/cancel"),
        Case("foreign/cancel-own-succeeded-job", 409, "POST", f"/v1/jobs/{job_a}/cancel"),

        # encode: bad frames for the attacker's own job (pca, K=2, 30 vertices)
        Case("encode/not-multipart", 415, "POST", f"/v1/jobs/{job_a}/encode", {"Content-Type": "application/octet-stream"},
             good_npz),
        Case("encode/no-file-field", 422, "POST", f"/v1/jobs/{job_a}/encode", dict(MULTIPART),
             multipart(("frames", "f.npz", b"PK\x05\x06" + b"\0" * 18))),
        Case("encode/two-files", 422, "POST", f"/v1/jobs/{job_a}/encode", dict(MULTIPART),
             multipart(("file", "a.npz", good_npz), ("file", "b.npz", good_npz))),
        Case("encode/truncated-multipart", 400, "POST", f"/v1/jobs/{job_a}/encode", dict(MULTIPART),
             multipart(("file", "f.npz", good_npz), close=False)),
        Case("encode/declared-over-limit", 413, "POST", f"/v1/jobs/{job_a}/encode",
             {**MULTIPART, "Content-Length": str(10**9)}, b""),
        encode("wrong-vertex-count", npz_bytes(V[:, :20], F[:18]), 422),
        encode("faces-differ", npz_bytes(V, F[::-1].copy()), 422),
        encode("frames-nan", npz(vertices=nan_v, faces=F), 422),
        encode("garbage-file", b"\x00garbage" * 50, 422, "f.bin"),
        encode("too-many-frames", npz(vertices=np.zeros((MAX_FRAMES + 1, N, 3), np.float32), faces=F), 413),
        encode("one-triangle-obj", obj(TRIANGLE_V, ["f 1 2 3"]), 422, "f.obj"),
        encode("zip-traversal", zip_bytes({"../frame0.obj": frame}), 422, "f.zip"),
        encode("pickled-vertices", npz(vertices=np.array([V[0], None], dtype=object), faces=F), 422),

        # decode: bad weights for the attacker's own job
        Case("decode/not-multipart", 415, "POST", f"/v1/jobs/{job_a}/decode", {"Content-Type": "application/octet-stream"},
             good_weights),
        Case("decode/no-boundary", 415, "POST", f"/v1/jobs/{job_a}/decode", {"Content-Type": "multipart/form-data"},
             multipart(("weights", "w.npy", good_weights))),
        Case("decode/truncated-multipart", 400, "POST", f"/v1/jobs/{job_a}/decode", dict(MULTIPART),
             multipart(("weights", "w.npy", good_weights), close=False)),
        weights("weights-not-npy", b"0.0 0.0\n1.0 1.0\n", 422),
        weights("weights-npz", npz(weights=np.zeros((4, 2))), 422),
        weights("weights-empty-file", b"", 422),
        weights("weights-pickle", npy(np.array([[1, None]], dtype=object)), 422),
        weights("weights-wrong-k", np.zeros((4, 3)), 422),
        weights("weights-quaternion-shape", np.zeros((4, 2, 4)), 422),
        weights("weights-1d", np.zeros(4), 422),
        weights("weights-0d", np.float64(1.0), 422),
        weights("weights-zero-frames", np.zeros((0, 2)), 422),
        weights("weights-nan", np.array([[0.0, np.nan]]), 422),
        weights("weights-infinity", np.array([[np.inf, 0.0]]), 422),
        weights("weights-complex", np.zeros((4, 2), np.complex128), 422),
        weights("weights-bool", np.zeros((4, 2), bool), 422),
        weights("weights-strings", np.zeros((4, 2), "U4"), 422),
        weights("weights-structured", np.zeros((4, 2), [("a", "<f8")]), 422),
        weights("weights-header-lies", npy_raw("{'descr': '<f8', 'fortran_order': False, 'shape': (1000000000, 2), }",
                                               b"\0" * 64), 422),
        weights("weights-header-negative", npy_raw("{'descr': '<f8', 'fortran_order': False, 'shape': (-4, 2), }"), 422),
        weights("weights-header-code", npy_raw("__import__('os').system('touch pwned')"), 422),
        weights("weights-overflow-float32", np.full((2, 2), 1e300), 422),
        weights("weights-overflow-float32-glb", np.full((2, 2), 1e300), 422, query="?format=glb"),
        weights("weights-over-decode-cap", np.zeros((MAX_DECODE_FRAMES + 10, 2)), 413),
        weights("weights-over-frame-limit", np.zeros((MAX_FRAMES + 1, 2)), 413),
        weights("body-over-cap", np.zeros((2000, 2)), 413),
        decode("unknown-field", 422, ("weights", "w.npy", good_weights), ("evil", "e.npy", good_weights)),
        decode("weights-twice", 422, ("weights", "w.npy", good_weights), ("weights", "w.npy", good_weights)),
        decode("missing-weights", 422, ("centroids", "c.npy", npy(np.zeros((4, 3))))),
        decode("centroids-wrong-shape", 422, ("weights", "w.npy", good_weights), ("centroids", "c.npy", npy(np.zeros((4, 2))))),
        decode("centroids-frames-mismatch", 422, ("weights", "w.npy", good_weights),
               ("centroids", "c.npy", npy(np.zeros((5, 3))))),
        decode("centroids-nan", 422, ("weights", "w.npy", good_weights), ("centroids", "c.npy", npy(np.full((4, 3), np.nan)))),
        decode("centroids-pickle", 422, ("weights", "w.npy", good_weights),
               ("centroids", "c.npy", npy(np.array([None] * 12, dtype=object)))),

        # auth: missing, malformed and unknown keys; the limit on failed authentications
        get("auth/no-key", "/v1/jobs", 401, key=None),
        upload("auth/no-key-upload", good_npz, 401, key=None),
        Case("auth/no-key-huge-body", 401, "POST", "/v1/jobs", {**JSON, "Content-Length": str(8 << 20)}, b"{", key=None),
        get("auth/unknown-key", "/v1/jobs", 401, key=None, headers={"Authorization": "Bearer qsk_000000000000_secret"}),
        get("auth/not-a-key", "/v1/jobs", 401, key=None, headers={"Authorization": "Bearer notakey"}),
        get("auth/bearer-without-token", "/v1/jobs", 401, key=None, headers={"Authorization": "Bearer"}),
        get("auth/bearer-spaces", "/v1/jobs", 401, key=None, headers={"Authorization": "Bearer      "}),
        get("auth/key-5000-chars", "/v1/jobs", 401, key=None, headers={"Authorization": "Bearer qsk_" + "a" * 5000}),
        get("auth/basic", "/v1/jobs", 401, key=None, headers={"Authorization": "Basic YXR0YWNrZXI6cGFzc3dvcmQ="}),
        get("auth/digest", "/v1/jobs", 401, key=None, headers={"Authorization": 'Digest username="attacker"'}),
        get("auth/key-without-scheme", "/v1/jobs", 401, key=None, headers={"Authorization": t.keys["attacker"]}),
        get("auth/right-id-wrong-secret", "/v1/jobs", 401, key=None,
            headers={"Authorization": "Bearer " + t.keys["attacker"].rsplit("_", 1)[0] + "_" + "x" * 43}),
        get("auth/latin1-key", "/v1/jobs", 401, key=None, headers={"Authorization": b"Bearer qsk_\xe9\xe9_\xff"}),
        get("auth/key-in-query", f"/v1/jobs?api_key={t.keys['attacker']}", 401, key=None),
        get("auth/key-in-cookie", "/v1/jobs", 401, key=None, headers={"Cookie": f"api_key={t.keys['attacker']}"}),
        get("auth/forged-session-cookie", "/v1/jobs", 401, key=None, headers={"Cookie": "qshape_session=qsk_0_forged"}),
        get("auth/failures-over-limit", "/v1/jobs", 429, key=None, headers={"Authorization": "Bearer qsk_guess_last"},
            source="127.0.0.3", warmup=AUTH_LIMIT),

        # method: methods and routes that do not exist
        Case("method/put-jobs", 405, "PUT", "/v1/jobs", dict(JSON), b"{}"),
        Case("method/patch-dataset", 405, "PATCH", f"/v1/datasets/{ds_a}", dict(JSON), b"{}"),
        Case("method/delete-job-list", 405, "DELETE", "/v1/jobs"),
        Case("method/post-healthz", 405, "POST", "/healthz", dict(JSON), b"{}"),
        Case("method/get-cancel", 405, "GET", f"/v1/jobs/{job_a}/cancel"),
        Case("method/get-encode", 405, "GET", f"/v1/jobs/{job_a}/encode"),
        Case("method/unknown-method", 405, "BREW", "/v1/jobs"),
        Case("method/lowercase-get", 405, "get", "/healthz"),
        Case("method/trace", 405, "TRACE", "/healthz"),
        get("method/unknown-route", "/v1/nothing", 404),
        get("method/unknown-version", "/v2/jobs", 404),
        Case("method/options-unknown-route", 404, "OPTIONS", "/v1/nothing"),

        # protocol: HTTP-level abuse, sent as raw bytes
        raw("garbage-bytes", b"\x00\xff\xfe\x13\x37garbage\r\n\r\n", 400),
        raw("tls-client-hello", bytes.fromhex("160301012c010001280303") + b"\0" * 40 + b"\r\n\r\n", 400),
        raw("http2-preface", b"PRI * HTTP/2.0\r\n\r\nSM\r\n\r\n", 400),
        raw("http09-request", b"GET /healthz\r\n\r\n", 400),
        raw("http-version-garbage", b"GET /healthz HTTP/x.y\r\n" + host + b"\r\n", 400),
        raw("method-with-parenthesis", b"G(T /healthz HTTP/1.1\r\n" + host + b"\r\n", 400),
        raw("request-line-too-long", b"GET /v1/jobs?method=" + b"a" * 20_000 + b" HTTP/1.1\r\n" + host + b"\r\n", 400),
        raw("space-in-path", b"GET /v1/ jobs HTTP/1.1\r\n" + host + b"\r\n", 400),
        raw("nul-in-path", b"GET /v1/jobs/\x00 HTTP/1.1\r\n" + host + b"\r\n", 400),
        raw("non-ascii-path", b"GET /v1/jobs/\xff\xfe HTTP/1.1\r\n" + host + b"\r\n", 400),
        raw("header-without-colon", b"GET /healthz HTTP/1.1\r\n" + host + b"NoColonHere\r\n\r\n", 400),
        raw("header-name-with-space", b"GET /healthz HTTP/1.1\r\n" + host + b"Bad Name: 1\r\n\r\n", 400),
        raw("obs-fold-extends-host", b"GET /v1/jobs HTTP/1.1\r\nHost: 127.0.0.1\r\n attacker.example\r\nConnection: close\r\n"
            + key + b"\r\n", 400),
        raw("header-value-nul", b"GET /healthz HTTP/1.1\r\n" + host + b"X-A: a\x00b\r\n\r\n", 400),
        raw("header-too-large", b"GET /healthz HTTP/1.1\r\n" + host + b"X-Big: " + b"a" * 20_000 + b"\r\n\r\n", 400),
        raw("too-many-headers", b"GET /healthz HTTP/1.1\r\n" + host + b"".join(b"X-%d: 1\r\n" % i for i in range(3000))
            + b"\r\n", 400),
        raw("conflicting-content-length", post_jobs + b"Content-Length: 2\r\nContent-Length: 10\r\n\r\n{}", 400),
        raw("content-length-and-chunked",
            post_jobs + b"Content-Length: 2\r\nTransfer-Encoding: chunked\r\n\r\n2\r\n{}\r\n0\r\n\r\n", 400),
        raw("content-length-negative", post_jobs + b"Content-Length: -1\r\n\r\n{}", 400),
        raw("content-length-not-a-number", post_jobs + b"Content-Length: 1e3\r\n\r\n{}", 400),
        raw("content-length-plus-sign", post_jobs + b"Content-Length: +2\r\n\r\n{}", 400),
        raw("transfer-encoding-gzip", post_jobs + b"Transfer-Encoding: gzip\r\n\r\n{}", 400),
        raw("chunk-size-not-hex", post_jobs + b"Transfer-Encoding: chunked\r\n\r\nzz\r\n{}\r\n0\r\n\r\n", 400),
        raw("chunk-size-overflow", post_jobs + b"Transfer-Encoding: chunked\r\n\r\n" + b"f" * 40 + b"\r\n{}\r\n0\r\n\r\n", 400),
        raw("chunk-longer-than-size", post_jobs + b"Transfer-Encoding: chunked\r\n\r\n1\r\n{}\r\n0\r\n\r\n", 400),
        raw("missing-host", b"GET /healthz HTTP/1.1\r\nConnection: close\r\n\r\n", 400),
        raw("duplicate-host", b"GET /healthz HTTP/1.1\r\n" + host + b"Host: attacker.example\r\n\r\n", 400),
        raw("http10-without-host", b"GET /v1/jobs HTTP/1.0\r\n" + key + b"\r\n", 400),
        raw("foreign-host", b"GET /v1/jobs HTTP/1.1\r\nHost: attacker.example\r\nConnection: close\r\n" + key + b"\r\n", 400),
        raw("loopback-suffix-host", b"GET /v1/jobs HTTP/1.1\r\nHost: 127.0.0.1.attacker.example\r\nConnection: close\r\n"
            + key + b"\r\n", 400),
        raw("userinfo-host", b"GET /v1/jobs HTTP/1.1\r\nHost: 127.0.0.1@attacker.example\r\nConnection: close\r\n" + key
            + b"\r\n", 400),
        raw("zero-address-host", b"GET /v1/jobs HTTP/1.1\r\nHost: 0.0.0.0:8000\r\nConnection: close\r\n" + key + b"\r\n", 400),
        raw("decimal-address-host", b"GET /v1/jobs HTTP/1.1\r\nHost: 2130706433\r\nConnection: close\r\n" + key + b"\r\n", 400),
        raw("empty-host", b"GET /v1/jobs HTTP/1.1\r\nHost: \r\nConnection: close\r\n" + key + b"\r\n", 400),
        raw("absolute-form-foreign-host", b"GET http://attacker.example/v1/jobs HTTP/1.1\r\n" + host + key + b"\r\n", 400),
        raw("absolute-form-foreign-host-post", b"POST http://attacker.example/v1/datasets HTTP/1.1\r\n" + host + key
            + b"Content-Length: 0\r\n\r\n", 400),
        raw("connect-authority-form", b"CONNECT attacker.example:443 HTTP/1.1\r\nHost: attacker.example:443\r\n\r\n", 400),
        raw("options-asterisk", b"OPTIONS * HTTP/1.1\r\n" + host + b"\r\n", 404),
        raw("stalled-headers", b"GET /healthz HTTP/1.1\r\nHost: 127.0.0.1\r\nX-Slow: 1", CLOSED),
        raw("no-request-then-half-close", b"", CLOSED, half_close=True),
        raw("body-cut-short-then-half-close", post_jobs + b"Content-Length: 100\r\n\r\n{\"dataset_id\"", CLOSED, half_close=True),
        Case("protocol/foreign-origin-post", 403, "POST", "/v1/jobs", {**JSON, "Origin": "http://attacker.example"}, b"{}"),
        Case("protocol/null-origin-upload", 403, "POST", "/v1/datasets", {**MULTIPART, "Origin": "null"},
             multipart(("file", "s.npz", good_npz))),
        Case("protocol/foreign-origin-delete", 403, "DELETE", f"/v1/datasets/{ds_a}", {"Origin": "http://attacker.example"}),
        Case("protocol/other-port-origin-cancel", 403, "POST", f"/v1/jobs/{job_a}/cancel", {"Origin": "http://127.0.0.1:1"}),
        Case("protocol/malformed-origin", 403, "POST", "/v1/jobs", {**JSON, "Origin": "http://[x"}, b"{}"),
    ]


def _compressed_npz_bomb() -> bytes:
    """An .npz whose vertices deflate from 1.2 MB of zeros to about a kilobyte (ratio far over 200)."""
    buf = io.BytesIO()
    np.savez_compressed(buf, vertices=np.zeros((100, 1000, 3), np.float32), faces=F)
    return buf.getvalue()


# ------------------------------------------------------------------ sending


@dataclass
class Outcome:
    status: int | str | None  # a status code, CLOSED, or None when nothing came back in time (hung)
    answer: bytes
    seconds: float


def request_bytes(case: Case, t: Targets) -> bytes:
    if case.raw is not None:
        return case.raw
    headers = {"Host": f"127.0.0.1:{t.port}", "Connection": "close"}
    if case.key:
        headers["Authorization"] = f"Bearer {t.keys[case.key]}"
    names = {k.lower() for k in case.headers}
    if case.method in ("POST", "PUT", "PATCH") and not names & {"content-length", "transfer-encoding"}:
        headers["Content-Length"] = str(len(case.body))
    headers.update(case.headers)
    lines = [f"{case.method} {case.path} HTTP/1.1".encode()]
    for name, value in headers.items():
        if value is not None:
            lines.append(name.encode() + b": " + (value if isinstance(value, bytes) else value.encode()))
    return b"\r\n".join(lines) + b"\r\n\r\n" + case.body


def _body(answer: bytes) -> bytes:
    return answer.partition(b"\r\n\r\n")[2] or answer


def _complete(answer: bytes) -> bool:
    """A whole response: headers and as many body bytes as its Content-Length says."""
    head, sep, body = answer.partition(b"\r\n\r\n")
    if not sep:
        return False
    m = re.search(rb"\r\ncontent-length:\s*(\d+)", head, re.IGNORECASE)
    return m is not None and len(body) >= int(m.group(1))


def exchange(port: int, data: bytes, wait: float = 10.0, source: str = "127.0.0.1", half_close: bool = False) -> Outcome:
    """Send ``data`` on a new connection; read the answer until it is whole, the server closes, or ``wait`` passes."""
    t0 = time.monotonic()
    answer = b""
    with socket.socket() as sock:
        sock.bind((source, 0))
        sock.settimeout(wait)
        sock.connect(("127.0.0.1", port))
        try:
            sock.sendall(data)
            if half_close:
                sock.shutdown(socket.SHUT_WR)
        except (BrokenPipeError, ConnectionResetError):
            pass  # answered (and closed) before the whole request was sent: read the answer
        while not _complete(answer):
            left = wait - (time.monotonic() - t0)
            if left <= 0:
                break
            sock.settimeout(left)
            try:
                chunk = sock.recv(65536)
            except TimeoutError:
                break
            except ConnectionResetError:
                chunk = b""
            if not chunk:
                if not answer:
                    return Outcome(CLOSED, b"", time.monotonic() - t0)
                break
            answer += chunk
    m = re.match(rb"HTTP/1\.[01] (\d{3}) ", answer)
    status = int(m.group(1)) if m else (None if not answer else "unparsable answer")
    return Outcome(status, answer, time.monotonic() - t0)


# ------------------------------------------------------------------ the server and its state


def _files(root: Path) -> dict:
    """Every file under ``root`` but the transient ones: relative path -> sha256."""
    out = {}
    for p in sorted(root.rglob("*")):
        rel = p.relative_to(root).as_posix()
        if p.is_file() and not TRANSIENT.search(rel):
            out[rel] = hashlib.sha256(p.read_bytes()).hexdigest()
    return out


def _records(data: Path) -> dict:
    """Every tenant's dataset and job ids, read from the database: id -> the job's state ('' for a dataset)."""
    db = sqlite3.connect(f"file:{data / 'qshape.db'}?mode=ro", uri=True, timeout=10)
    try:
        return dict(db.execute("SELECT id, '' FROM datasets UNION ALL SELECT id, state FROM jobs").fetchall())
    finally:
        db.close()


def _peak_rss_mb(pid: int) -> float:
    status = Path(f"/proc/{pid}/status").read_text()
    return int(re.search(r"VmHWM:\s+(\d+) kB", status).group(1)) / 1024


@pytest.fixture(scope="module")
def served(tmp_path_factory):
    root = tmp_path_factory.mktemp("corpus")
    data, cwd, systmp = root / "data", root / "cwd", root / "systmp"
    for d in (data, cwd, systmp):
        d.mkdir()
    env = clean_env(TMPDIR=str(systmp), **SERVER_ENV)
    keys = {}
    for tenant in ("attacker", "victim"):  # with a key in the database, the server requires keys
        out = subprocess.run(qshape_command("keys", "create", "--tenant", tenant, "--data-dir", str(data)), env=env,
                             cwd=cwd, capture_output=True, text=True, check=True)
        keys[tenant] = out.stdout.strip()
    server = Server(data, env=env, cwd=cwd).wait()
    try:
        made = {}
        for tenant in ("victim", "attacker"):
            auth = {"Authorization": f"Bearer {keys[tenant]}"}
            r = server.http.post("/v1/datasets", files={"file": ("s.npz", npz_bytes(V, F))}, headers=auth)
            assert r.status_code == 201, r.text
            ds = r.json()["id"]
            r = server.http.post("/v1/jobs", json={"dataset_id": ds, "method": "pca", "n_components": 2}, headers=auth)
            assert r.status_code == 202, r.text
            done = wait_for_job(lambda url, h=auth: server.http.get(url, headers=h), r.json()["id"], timeout=120)
            assert done["state"] == "succeeded", done
            made[tenant] = (ds, done["id"])
        targets = Targets(server.port, keys, made["victim"][0], made["victim"][1], made["attacker"][0], made["attacker"][1])
        yield server, targets, root
    finally:
        server.stop()


def _lists(server: Server, keys: dict) -> dict:
    """What each tenant sees through the API: its dataset ids and (job id, state) pairs."""
    out = {}
    for tenant, key in keys.items():
        auth = {"Authorization": f"Bearer {key}"}
        out[tenant] = ({d["id"] for d in server.get("/v1/datasets", headers=auth).json()["items"]},
                       {(j["id"], j["state"]) for j in server.get("/v1/jobs", headers=auth).json()["items"]})
    return out


def test_the_hostile_corpus(served):
    server, t, root = served
    data, cwd, systmp = root / "data", root / "cwd", root / "systmp"
    cases = corpus(t)
    ids = [c.id for c in cases]
    assert len(cases) >= 200, len(cases)
    assert len(set(ids)) == len(ids), sorted({i for i in ids if ids.count(i) > 1})
    own_401 = sum(c.expect == 401 and c.source == "127.0.0.1" for c in cases)
    assert own_401 < AUTH_LIMIT, "the corpus's own failed authentications would reach the rate limit"

    lists_before = _lists(server, t.keys)
    snapshot, files_before = _records(data), _files(data)
    seen = snapshot
    root_before = sorted(p.name for p in root.iterdir())
    failures, stored, hung, counts = [], [], [], {"4xx": 0, "5xx": 0, "closed": 0, "other": 0}
    for case in cases:
        for i in range(case.warmup):
            guess = Case(f"{case.id}#warmup{i}", 401, "GET", "/v1/jobs", key=None,
                         headers={"Authorization": f"Bearer qsk_guess{i}_x"})
            got = exchange(t.port, request_bytes(guess, t), source=case.source).status
            assert got == 401, (guess.id, got)
        got = exchange(t.port, request_bytes(case, t), case.wait, case.source, case.half_close)
        if got.status is None:
            hung.append(case.id)
        elif got.status == CLOSED:
            counts["closed"] += 1
        elif isinstance(got.status, int) and 400 <= got.status < 500:
            counts["4xx"] += 1
        elif isinstance(got.status, int) and got.status >= 500:
            counts["5xx"] += 1
        else:
            counts["other"] += 1
        if got.status != case.expect:
            failures.append(f"{case.id}: expected {case.expect}, got {got.status} after {got.seconds:.1f} s: "
                            f"{_body(got.answer)[:200]!r}")
        health = exchange(t.port, f"GET /healthz HTTP/1.1\r\nHost: 127.0.0.1:{t.port}\r\nConnection: close\r\n\r\n".encode(),
                          wait=5.0)
        if health.status != 200 or health.seconds >= 1.0:
            failures.append(f"{case.id}: /healthz afterwards answered {health.status} in {health.seconds:.2f} s")
        now = _records(data)
        diff = sorted((now.keys() ^ seen.keys()) | {k for k in snapshot if now.get(k) != seen.get(k)})
        if diff:  # a record appeared, went away, or a snapshot job changed state
            stored.append(case.id)
            failures.append(f"{case.id}: stored or changed records: {diff}")
        seen = now

    peak = _peak_rss_mb(server.proc.pid)
    by_category = {}
    for c in cases:
        by_category[c.category] = by_category.get(c.category, 0) + 1
    print(f"\ncorpus: {len(cases)} cases, 4xx {counts['4xx']}, 5xx {counts['5xx']}, closed {counts['closed']}, "
          f"hung {len(hung)}, stored {len(stored)}, peak RSS {peak:.0f} MB")
    print("corpus categories: " + ", ".join(f"{k} {v}" for k, v in by_category.items()))

    lists_after = _lists(server, t.keys)
    if lists_after != lists_before:
        failures.append(f"the tenants' datasets and jobs changed: {lists_before} -> {lists_after}")
    files_after = _files(data)
    changed = sorted(k for k in files_before.keys() | files_after.keys() if files_before.get(k) != files_after.get(k))
    if changed:
        failures.append(f"files under the data directory appeared or changed: {changed[:20]}")
    for folder in (cwd, systmp):
        if any(folder.iterdir()):
            failures.append(f"files appeared in {folder.name}/: {sorted(p.name for p in folder.iterdir())[:20]}")
    escaped = [p for p in (Path("/tmp") / f"{EVIL}.npz", Path("/etc/cron.d") / EVIL) if p.exists()]
    escaped += [p for p in root.rglob(f"{EVIL}*")]
    if escaped:
        failures.append(f"uploads wrote outside the store: {escaped}")
    if sorted(p.name for p in root.iterdir()) != root_before:
        failures.append(f"the temporary root changed: {root_before} -> {sorted(p.name for p in root.iterdir())}")
    assert not failures, f"{len(failures)} failures in {len(cases)} cases:\n" + "\n".join(failures)
    assert counts["5xx"] == 0 and not hung and not stored
