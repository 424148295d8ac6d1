"""Datasets over HTTP: the probes and metrics, uploads in every format and every way to get them
wrong (413 / 415 / 422, nothing kept), the same bytes twice, animated glTF.

Through the real ASGI app in embedded mode (in-process worker, SQLite, local store);
the fixtures are in tests/api/conftest.py.
"""

from __future__ import annotations

import hashlib
import io

import numpy as np
import pytest
from service_helpers import (
    glb_bytes,
    local_client,
    npz_bytes,
    obj_text,
    small_sequence,
    wait_for_job,
    zip_bytes,
)

from qcore.io import MeshSequence, encode_frame
from service.app import create_app
from service.auth import create_key
from service.jobspec import sequence_digest
from service.settings import Settings

from .api_support import MiB, _settings, counts, error_fields, upload


def test_health_readiness_and_metrics(client, dataset):
    assert client.get("/healthz").json()["status"] == "ok"
    r = client.get("/readyz")
    assert r.status_code == 200
    body = r.json()
    assert body["status"] == "ready" and body["mode"] == "embedded"
    assert body["checks"] == {"database": "ok", "broker": "ok", "store": "ok", "worker": "ok"}
    text = client.get("/metrics").text
    for name in ("qshape_jobs{state=\"queued\"}", "qshape_queue_depth", "qshape_http_requests_total", "qshape_upload_bytes_total",
                 "qshape_http_request_duration_seconds_bucket"):
        assert name in text
    assert client.get("/healthz").headers["x-request-id"]


def test_readiness_reports_a_broken_store(tmp_path):
    app = create_app(_settings(tmp_path))
    with local_client(app) as c:
        store = app.state.services.store
        (store.root / "tmp").rename(store.root / "moved")
        (store.root / "tmp").write_text("not a folder")  # the store can no longer write
        r = c.get("/readyz")
        assert r.status_code == 503 and r.json()["checks"]["store"].startswith("failed")


def test_dataset_upload_get_list_delete(client, svc):
    seq = small_sequence(7)  # bytes no other test uploads: the same bytes again answer 200
    data = npz_bytes(*seq)
    r = upload(client, "walk.npz", data)
    assert r.status_code == 201
    d = r.json()
    again = upload(client, "walk-again.npz", data)  # a retried upload: the same dataset, stored once
    assert again.status_code == 200 and again.json() == d and again.headers["location"] == f"/v1/datasets/{d['id']}"
    assert len(list((svc.store.root / "datasets").glob(f"{d['id']}*"))) == 1
    assert r.headers["location"] == f"/v1/datasets/{d['id']}"
    assert (d["n_frames"], d["n_vertices"], d["n_faces"]) == (16, 30, 28)
    assert d["sha256"] == hashlib.sha256(data).hexdigest() and d["size_bytes"] == len(data)
    assert d["sequence_sha256"] == sequence_digest(MeshSequence(*seq))
    assert d["filename"] == "walk.npz" and d["format"] == "npz"
    assert client.get(f"/v1/datasets/{d['id']}").json() == d
    assert d["id"] in [x["id"] for x in client.get("/v1/datasets").json()["items"]]
    page = client.get("/v1/datasets", params={"limit": 1}).json()
    assert len(page["items"]) == 1 and page["next_offset"] == 1
    assert client.delete(f"/v1/datasets/{d['id']}").status_code == 204
    assert client.get(f"/v1/datasets/{d['id']}").status_code == 404
    assert client.delete(f"/v1/datasets/{d['id']}").status_code == 404
    assert not (svc.store.root / "datasets" / d["id"]).exists()
    fresh = upload(client, "walk.npz", data)  # deleted: the same bytes make a new dataset
    assert fresh.status_code == 201 and fresh.json()["id"] != d["id"]
    assert client.delete(f"/v1/datasets/{fresh.json()['id']}").status_code == 204


def test_the_same_bytes_of_another_tenant_are_its_own_dataset(tmp_path):
    app = create_app(Settings(data_dir=tmp_path, auth_cache_seconds=0.0))
    with local_client(app) as c:
        keys = [{"Authorization": f"Bearer {create_key(app.state.services.db, name)[1]}"} for name in ("a", "b")]
        data = npz_bytes(*small_sequence(9))
        a, b = (upload(c, "s.npz", data, headers=h) for h in keys)
        assert a.status_code == b.status_code == 201 and a.json()["id"] != b.json()["id"]
        assert upload(c, "s.npz", data, headers=keys[1]).json()["id"] == b.json()["id"]


def test_upload_formats_zip_obj_ply_off_and_glb(client, seq):
    v, f = seq
    expected = sequence_digest(MeshSequence(v, f))
    # natural sort order: f2 before f10, whatever the order in the archive
    names = [f"f{k}" for k in range(len(v))]
    order = sorted(range(len(v)), key=lambda k: -k)
    for fmt in ("obj", "ply", "off"):
        members = {f"{names[k]}.{fmt}": encode_frame(v[k], f, fmt) for k in order}
        r = upload(client, f"frames-{fmt}.zip", zip_bytes(members))
        assert r.status_code == 201, r.text
        d = r.json()
        assert (d["n_frames"], d["n_vertices"], d["n_faces"]) == (16, 30, 28)
        if fmt != "obj":  # OBJ text stores 9 significant digits: the same float32 values
            assert d["sequence_sha256"] == expected
    r = upload(client, "anim.glb", glb_bytes(v, f))
    assert r.status_code == 201, r.text
    assert (r.json()["n_frames"], r.json()["n_vertices"], r.json()["format"]) == (16, 30, "glb")
    assert r.json()["frames_from"] == "morph_targets"  # no animation: the base, then one frame per target
    # a file without a name is recognised by its content
    r = upload(client, "", npz_bytes(*small_sequence(8)))
    assert r.status_code == 201 and r.json()["filename"] == "upload"


BAD_UPLOADS = {
    "garbage": ("junk.npz", b"\x00\x01 definitely not a mesh", 422, "junk.npz"),
    "empty": ("empty.obj", b"", 422, "empty.obj"),
    "missing faces": ("nofaces.npz", npz_bytes(np.zeros((2, 3, 3), np.float32), np.zeros((0, 3))), 422, "faces"),
    "nan": ("nan.npz", None, 422, "non-finite"),
    "faces out of range": ("far.npz", npz_bytes(np.zeros((2, 3, 3), np.float32), np.array([[0, 1, 7]])), 422, "faces"),
    "pickle": ("obj.npz", None, 422, "npz"),
    "zip slip": ("evil.zip", zip_bytes({"../../evil.obj": obj_text(np.eye(3), [[0, 1, 2]])}), 422, "evil.obj"),
    "absolute member": ("abs.zip", zip_bytes({"/etc/frame.obj": obj_text(np.eye(3), [[0, 1, 2]])}), 422, "frame.obj"),
    "too many members": ("many.zip", zip_bytes({f"f{k}.obj": obj_text(np.eye(3), [[0, 1, 2]]) for k in range(41)}), 413, "max_members"),
    "expansion ratio": ("bomb.zip", zip_bytes({"f0.obj": b"v 0 0 0\n" * 400_000}), 413, "ratio"),
    "too many frames": ("frames.npz", npz_bytes(np.zeros((201, 3, 3), np.float32), np.array([[0, 1, 2]])), 413, "max_frames"),
    "too many vertices": ("verts.npz", npz_bytes(np.zeros((1, 20_001, 3), np.float32), np.array([[0, 1, 2]])), 413, "max_vertices"),
}


@pytest.mark.parametrize("case", sorted(BAD_UPLOADS))
def test_bad_uploads_answer_4xx_and_keep_nothing(client, svc, case):
    name, data, status, needle = BAD_UPLOADS[case]
    if case == "nan":
        v = np.zeros((3, 3, 3), np.float32)
        v[2, 1, 0] = np.nan
        data = npz_bytes(v, np.array([[0, 1, 2]]))
    if case == "pickle":
        buf = io.BytesIO()
        np.savez(buf, vertices=np.array([object()], dtype=object), faces=np.array([[0, 1, 2]]))
        data = buf.getvalue()
    before = counts(svc)
    r = upload(client, name, data)
    assert r.status_code == status, r.text
    body = r.json()
    assert needle in body["detail"], body
    assert body["errors"][0]["field"] == "file"
    if case == "nan":
        assert "frame 2" in body["detail"]
    assert counts(svc) == before


def test_topology_that_differs_between_frames_names_the_frame(client, svc, seq):
    v, f = seq
    other = f.copy()
    other[3] = [0, 2, 5]
    members = {f"frame{k}.obj": obj_text(v[k], other if k == 7 else f) for k in range(len(v))}
    before = counts(svc)
    r = upload(client, "frames.zip", zip_bytes(members))
    assert r.status_code == 422
    assert "frame7.obj" in r.json()["detail"]
    members = {f"frame{k}.obj": obj_text(v[k][: 29 if k == 4 else 30], f[:27]) for k in range(len(v))}
    r = upload(client, "frames.zip", zip_bytes(members))
    assert r.status_code == 422 and "frame4.obj" in r.json()["detail"]
    assert counts(svc) == before


def test_upload_size_limit_is_counted_while_streaming(client, svc):
    before = counts(svc)
    big = b"\0" * (4 * MiB + 1)
    r = upload(client, "big.npz", big)  # Content-Length known: refused before reading
    assert r.status_code == 413 and "4194304 bytes" in r.json()["detail"]

    boundary = "qshapeboundary"

    def chunked():  # no Content-Length: counted as the body streams in
        yield f"--{boundary}\r\nContent-Disposition: form-data; name=\"file\"; filename=\"big.npz\"\r\n\r\n".encode()
        for _ in range(5):
            yield b"\1" * MiB
        yield f"\r\n--{boundary}--\r\n".encode()

    r = client.post("/v1/datasets", content=chunked(), headers={"content-type": f"multipart/form-data; boundary={boundary}"})
    assert r.status_code == 413
    assert counts(svc) == before


def test_upload_request_shape_errors(client, svc):
    before = counts(svc)
    r = client.post("/v1/datasets", content=b"raw bytes", headers={"content-type": "application/octet-stream"})
    assert r.status_code == 415 and r.json()["errors"][0]["field"] == "body"
    r = client.post("/v1/datasets", data={"name": "x"}, files={"other": ("a.npz", b"x")})
    assert r.status_code == 422 and error_fields(r) == ["file"]
    r = client.post("/v1/datasets", files=[("file", ("a.npz", b"1")), ("file", ("b.npz", b"2"))])
    assert r.status_code == 422 and "exactly one" in r.json()["detail"]
    r = client.post("/v1/datasets", content=b"--b\r\nbroken", headers={"content-type": "multipart/form-data; boundary=b"})
    assert r.status_code in (400, 422)
    assert counts(svc) == before


def test_a_file_under_another_field_name_says_the_file_field_is_missing(client):
    r = client.post("/v1/datasets", files={"upload": ("s.npz", npz_bytes(*small_sequence(13)))})
    assert r.status_code == 422, r.text
    (error,) = r.json()["errors"]
    assert error["field"] == "file" and error["type"] == "missing" and "'upload'" in error["message"]


def test_an_animated_glb_becomes_its_keyframes(client, dataset):
    """A job's own basis.glb, uploaded: its training frames (one per keyframe), not K + 1 frames."""
    job = wait_for_job(client.get, client.post("/v1/jobs", json={"dataset_id": dataset["id"], "method": "pca",
                                                                 "n_components": 3, "seed": 43}).json()["id"])
    glb = client.get(f"/v1/jobs/{job['id']}/artifacts/basis.glb").content
    r = upload(client, "basis.glb", glb)
    assert r.status_code == 201, r.text
    assert (r.json()["n_frames"], r.json()["frames_from"]) == (dataset["n_frames"], "animation")
    assert client.get(f"/v1/datasets/{r.json()['id']}").json()["frames_from"] == "animation"
    assert dataset["frames_from"] is None  # an .npz
