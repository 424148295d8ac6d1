"""The HTTP API through the real ASGI app (embedded mode: in-process worker, SQLite, local store).

Every route and every bad input of the issue: uploads in every format and every way to get them
wrong (413 / 415 / 422, nothing kept), job validation naming the field, the job life cycle
(progress, cancellation, failure, artifacts equal to `qshape decompose`'s), authentication and
tenant isolation, probes and metrics.
"""

from __future__ import annotations

import hashlib
import io
import json

import numpy as np
import pytest
from sqlalchemy import func, select

from qcore.io import encode_frame
from qcore.methods import METHODS, method_parameters
from service.app import create_app
from service.auth import create_key, revoke_key
from service.db import Dataset, Job
from service.schemas import METHOD_PARAMS, TOP_LEVEL_PARAMS
from service.settings import Settings
from service_helpers import (
    glb_bytes, heavy_sequence, local_client, npz_bytes, obj_text, small_sequence, wait_for_job, without_timings, zip_bytes, decompose_locally,
)
from worker.pipeline import MeshSequence, sequence_digest

MiB = 1 << 20
LIMITS = {"max_frames": 200, "max_vertices": 20_000, "max_members": 40, "max_total_bytes": 16 * MiB, "max_member_ratio": 50.0}


def _settings(tmp, **kw) -> Settings:
    base = dict(data_dir=tmp, max_upload_bytes=4 * MiB, read_limits=LIMITS, lease_seconds=5, progress_interval=0.0,
                auth_cache_seconds=0.0)
    base.update(kw)
    return Settings(**base)


@pytest.fixture(scope="module")
def app_and_client(tmp_path_factory):
    app = create_app(_settings(tmp_path_factory.mktemp("api")))
    with local_client(app) as client:
        yield app, client


@pytest.fixture
def client(app_and_client):
    return app_and_client[1]


@pytest.fixture
def svc(app_and_client):
    return app_and_client[0].state.services


@pytest.fixture(scope="module")
def seq():
    return small_sequence(0)


@pytest.fixture(scope="module")
def dataset(app_and_client, seq):
    _, client = app_and_client
    r = client.post("/v1/datasets", files={"file": ("seq.npz", npz_bytes(*seq))})
    assert r.status_code == 201, r.text
    return r.json()


def upload(client, name, data, **kw):
    return client.post("/v1/datasets", files={"file": (name, data)}, **kw)


def counts(svc):
    """(dataset rows, files under datasets/, entries under tmp/): all unchanged by a rejected upload."""
    with svc.db.session() as s:
        rows = s.execute(select(func.count()).select_from(Dataset)).scalar_one()
    root = svc.store.root
    return rows, len(list((root / "datasets").iterdir())), len(list((root / "tmp").iterdir()))


def error_fields(r) -> list[str]:
    return [e["field"] for e in r.json()["errors"]]


# ------------------------------------------------------------------------------------------------
# probes and metrics
# ------------------------------------------------------------------------------------------------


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


# ------------------------------------------------------------------------------------------------
# datasets
# ------------------------------------------------------------------------------------------------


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


# ------------------------------------------------------------------------------------------------
# jobs
# ------------------------------------------------------------------------------------------------


def test_method_table_matches_qcore():
    """One entry per qcore method; its model plus the top-level fields are exactly the estimator's parameters."""
    assert set(METHOD_PARAMS) == set(METHODS)
    for method, model in METHOD_PARAMS.items():
        accepted = set(method_parameters(method))
        assert set(model.model_fields) | (set(TOP_LEVEL_PARAMS) & accepted) == accepted, method


@pytest.mark.parametrize("method", ["pca", "qpca"])
def test_job_end_to_end_matches_qshape_decompose(client, dataset, seq, tmp_path, method):
    r = client.post("/v1/jobs", json={"dataset_id": dataset["id"], "method": method, "n_components": 4, "folds": 4,
                                      "mass": True, "center": "mass", "params": {"solver": "snapshots"}})
    assert r.status_code == 202, r.text
    job = r.json()
    assert r.headers["location"] == f"/v1/jobs/{job['id']}"
    assert job["state"] in ("queued", "running") and job["progress"]["fraction"] <= 1
    done = wait_for_job(client.get, job["id"])
    assert done["state"] == "succeeded", done
    assert done["progress"] == {"fraction": 1.0, "stage": "done", "iteration": None}
    assert done["attempts"] == 1 and done["n_components"] == 4 and done["error"] is None
    t = done["timings"]
    assert t["queue_seconds"] >= 0 and t["run_seconds"] > 0 and t["finished_at"] >= t["started_at"] >= t["created_at"]
    figures = {"error_curves.png", "variance.png", "rate_distortion.png", "components.png"}
    assert set(done["artifacts"]) >= {"result.json", "weights.npy", "model.npz", "basis.glb"} | figures
    listing = client.get(f"/v1/jobs/{job['id']}/artifacts").json()["items"]
    assert {a["name"] for a in listing} == set(done["artifacts"])
    assert {a["name"] for a in listing if a["media_type"] == "image/png"} == figures
    result = client.get(f"/v1/jobs/{job['id']}/artifacts/result.json")
    assert result.headers["content-type"].startswith("application/json")
    assert result.headers["content-disposition"].startswith("attachment")
    for name in sorted(figures):  # the figures open in a browser: image/png, inline
        png = client.get(f"/v1/jobs/{job['id']}/artifacts/{name}")
        assert png.status_code == 200 and png.content.startswith(b"\x89PNG\r\n\x1a\n"), name
        assert png.headers["content-type"] == "image/png"
        assert png.headers["content-disposition"].startswith("inline") and name in png.headers["content-disposition"]
    assert result.json()["dataset_name"] == "seq"  # the uploaded file's name, in the figures' titles
    weights = client.get(f"/v1/jobs/{job['id']}/artifacts/weights.npy").content
    local, local_weights = decompose_locally(tmp_path, npz_bytes(*seq), "seq.npz",
                                             ["--method", method, "-k", "4", "--folds", "4", "--mass", "--center", "mass",
                                              "--solver", "snapshots"])
    assert without_timings(result.json()) == without_timings(local)
    assert weights == local_weights


@pytest.mark.parametrize("method, params, flags", [
    ("qsplocs", {"n_iter": 2, "sparsity": 2.0}, ["--iterations", "2", "--sparsity", "2.0"]),
    ("splocs_combined", {"n_iter": 1, "laplacian": 2.0, "init": "random"}, ["--iterations", "1", "--laplacian", "2.0", "--init", "random"]),
])
def test_sparse_job_matches_qshape_decompose(client, tmp_path, method, params, flags):
    from qcore.synthetic import planted_deformations

    v, f, _ = planted_deformations(12, regions=2, support_radius=0.3, seed=1)
    data = npz_bytes(v.astype(np.float32), f)
    d = upload(client, "planted.npz", data).json()
    r = client.post("/v1/jobs", json={"dataset_id": d["id"], "method": method, "n_components": 2, "seed": 3, "params": params})
    assert r.status_code == 202, r.text
    done = wait_for_job(client.get, r.json()["id"], timeout=120)
    assert done["state"] == "succeeded", done
    result = client.get(f"/v1/jobs/{done['id']}/artifacts/result.json").json()
    weights = client.get(f"/v1/jobs/{done['id']}/artifacts/weights.npy").content
    local, local_weights = decompose_locally(tmp_path, data, "planted.npz", ["--method", method, "-k", "2", "--seed", "3", *flags])
    assert without_timings(result) == without_timings(local) and weights == local_weights
    assert result["history"] and "e_sparsity" in result and result["params"]["random_state"] == 3


def test_jobs_choose_k_by_target_error_or_max_bytes(client, dataset):
    """pca/qpca jobs pick K from their rate-distortion table; a target the data cannot meet fails the job, saying
    the best it allows."""
    first = wait_for_job(client.get, client.post("/v1/jobs", json={"dataset_id": dataset["id"], "method": "qpca",
                                                                   "n_components": 8}).json()["id"])
    table = client.get(f"/v1/jobs/{first['id']}/artifacts/result.json").json()["rate_distortion"]
    target = table[2]["train_erms"] * 1.0001
    r = client.post("/v1/jobs", json={"dataset_id": dataset["id"], "method": "qpca", "target_error": target})
    assert r.status_code == 202, r.text
    done = wait_for_job(client.get, r.json()["id"])
    assert done["state"] == "succeeded" and done["n_components"] <= 3 and done["spec"]["target_error"] == target
    result = client.get(f"/v1/jobs/{done['id']}/artifacts/result.json").json()
    assert result["selection"]["components"] == done["n_components"] and "basis.quaternion.glb" in done["artifacts"]
    budget = table[4]["bytes"]["compact_glb"]
    done = wait_for_job(client.get, client.post("/v1/jobs", json={"dataset_id": dataset["id"], "method": "qpca",
                                                                  "max_bytes": budget}).json()["id"])
    assert done["state"] == "succeeded" and done["n_components"] >= 4
    assert len(client.get(f"/v1/jobs/{done['id']}/artifacts/basis.compact.glb").content) <= budget
    own = client.get(f"/v1/jobs/{done['id']}/artifacts/result.json").json()["rate_distortion"]
    assert all(e["bytes"]["compact_glb"] > budget for e in own[done["n_components"]:])  # the largest K that fits
    failed = wait_for_job(client.get, client.post("/v1/jobs", json={"dataset_id": dataset["id"], "method": "pca",
                                                                    "target_error": 1e-30, "folds": 2}).json()["id"])
    assert failed["state"] == "failed" and "below the best the data allows" in failed["error"]


def test_energy_job_and_list_filters(client, dataset):
    r = client.post("/v1/jobs", json={"dataset_id": dataset["id"], "method": "qpca", "energy": 0.9})
    assert r.status_code == 202
    done = wait_for_job(client.get, r.json()["id"])
    assert done["state"] == "succeeded" and done["spec"]["energy"] == 0.9
    ids = [j["id"] for j in client.get("/v1/jobs", params={"state": "succeeded", "method": "qpca"}).json()["items"]]
    assert done["id"] in ids
    assert done["id"] not in [j["id"] for j in client.get("/v1/jobs", params={"state": ["failed", "cancelled"]}).json()["items"]]
    assert done["id"] not in [j["id"] for j in client.get("/v1/jobs", params={"method": "pca"}).json()["items"]]
    assert done["id"] in [j["id"] for j in client.get("/v1/jobs", params={"dataset_id": dataset["id"]}).json()["items"]]
    page = client.get("/v1/jobs", params={"limit": 1}).json()
    assert len(page["items"]) == 1 and page["next_offset"] == 1
    assert client.get("/v1/jobs", params={"state": "sleeping"}).status_code == 422
    assert client.get("/v1/jobs", params={"limit": 0}).status_code == 422


BAD_JOBS = [
    ({"method": "nope"}, "method", "unknown method 'nope'"),
    ({"method": "splocs", "n_components": None, "energy": 0.5}, "energy", "needs a number of components"),
    ({"method": "splocs", "mass": True}, "mass", "does not take mass"),
    ({"method": "splocs", "center": "none"}, "center", "does not take center"),
    ({"method": "splocs", "params": {"laplacian": 1.0}}, "params.laplacian", "unknown parameter 'laplacian' for method splocs"),
    ({"method": "splocs_lap", "params": {"laplacian": -1}}, "params.laplacian", ""),
    ({"method": "qsplocs", "params": {"d_min": 0.7}}, "params.d_min", "d_min must be smaller than d_max"),
    ({"method": "qsplocs_combined", "params": {"init": "zeros"}}, "params.init", "greedy"),
    ({"method": "splocs", "params": {"n_iter": -1}}, "params.n_iter", "greater than or equal to 0"),
    ({"method": "splocs", "params": {"solver": "auto"}}, "params.solver", "unknown parameter 'solver' for method splocs"),
    ({"method": None}, "method", "choose one of"),
    ({"method": "qpca", "n_components": None}, "n_components", "exactly one"),
    ({"method": "qpca", "energy": 0.5}, "n_components", "exactly one"),
    ({"method": "qpca", "n_components": 0}, "n_components", "greater than or equal to 1"),
    ({"method": "qpca", "n_components": "four"}, "n_components", "integer"),
    ({"method": "qpca", "n_components": None, "energy": 1.5}, "energy", "less than or equal to 1"),
    ({"method": "qpca", "folds": 1}, "folds", "greater than or equal to 2"),
    ({"method": "qpca", "folds": 17}, "folds", "number of frames (16)"),
    ({"method": "qpca", "mass": 16}, "mass", "outside 0..15"),
    ({"method": "qpca", "mass": "heaviest"}, "mass", ""),
    ({"method": "qpca", "center": "middle"}, "center", "centroid"),
    ({"method": "qpca", "params": {"solver": "magic"}}, "params.solver", "snapshots"),
    ({"method": "qpca", "params": {"sparsity": 2}}, "params.sparsity", "unknown parameter 'sparsity' for method qpca; allowed: solver"),
    ({"method": "qpca", "params": {"mass": "first"}}, "params.mass", "top-level field"),
    # choosing K by a target (pca/qpca)
    ({"method": "qpca", "n_components": None, "target_error": 0}, "target_error", "greater than 0"),
    ({"method": "qpca", "n_components": None, "target_error": -1e-3}, "target_error", "greater than 0"),
    ({"method": "qpca", "n_components": None, "target_error": "small"}, "target_error", "valid number"),
    ({"method": "qpca", "n_components": None, "target_error": float("nan")}, "target_error", "finite number"),
    ({"method": "qpca", "target_error": 0.1}, "target_error", "not n_components and target_error together"),
    ({"method": "pca", "n_components": None, "target_error": 0.1, "max_bytes": 10**6}, "max_bytes",
     "not target_error and max_bytes together"),
    ({"method": "pca", "n_components": None, "energy": 0.9, "max_bytes": 10**6}, "energy", "exactly one"),
    ({"method": "pca", "n_components": None, "max_bytes": 0}, "max_bytes", "greater than or equal to 1"),
    ({"method": "pca", "n_components": None, "max_bytes": 1.5}, "max_bytes", "valid integer"),
    ({"method": "pca", "n_components": None, "max_bytes": 20}, "max_bytes", "bytes that the mesh's triangles take"),
    ({"method": "splocs", "n_components": None, "target_error": 0.1}, "target_error", "nested components"),
    ({"method": "qsplocs", "n_components": None, "max_bytes": 10**6}, "max_bytes", "nested components"),
    ({"method": "qpca", "params": {"subtract_mean": "maybe"}}, "params.subtract_mean", "boolean"),
    ({"method": "qpca", "colour": "red"}, "colour", "unknown field"),
    ({"method": "qpca", "dataset_id": "ds_" + "0" * 24}, "dataset_id", "no dataset ds_000"),
    ({"method": "qpca", "dataset_id": "ds_missing"}, "dataset_id", "should match pattern"),
    ({"method": "splocs", "params": {"nonnegative_weights": "yes"}}, "params.nonnegative_weights", "boolean"),
    ({"method": "qsplocs", "params": {"nonnegative_weights": True}}, "params.nonnegative_weights", "no sign"),
    ({"method": "qpca", "params": {"align": "affine"}}, "params.align", "'none' or 'rigid'"),
    ({"method": "splocs", "params": {"align": 1}}, "params.align", "'none' or 'rigid'"),
    ({"method": "qpca", "dataset_id": "ds_a\u0000b"}, "dataset_id", "should match pattern"),
    ({"method": "qpca", "dataset_id": None}, "dataset_id", ""),
    # values of the wrong JSON type are errors, not converted
    ({"method": "qpca", "n_components": 3.0}, "n_components", "valid integer"),
    ({"method": "splocs_lap", "params": {"laplacian": True}}, "params.laplacian", ""),
    ({"method": "splocs", "params": {"sparsity": True}}, "params.sparsity", "valid number"),
    ({"method": "splocs", "params": {"n_iter": "2"}}, "params.n_iter", "valid integer"),
    ({"method": "splocs", "params": {"scale_to_box": "no"}}, "params.scale_to_box", "valid boolean"),
    ({"method": "splocs", "params": {"normalize": 0}}, "params.normalize", "valid boolean"),
    # numbers outside what the fit can represent, or than a job may run
    ({"method": "splocs", "params": {"sparsity": float("inf")}}, "params.sparsity", "finite number"),
    ({"method": "splocs", "params": {"rho": 1e-300}}, "params.rho", "greater than or equal to 0.00000001"),
    ({"method": "splocs_combined", "params": {"laplacian": 1e300}}, "params.laplacian", "less than or equal to 100000000"),
    ({"method": "splocs", "params": {"n_iter": 1001}}, "params.n_iter", "less than or equal to 1000"),
    ({"method": "splocs", "params": {"n_iter": 500, "n_admm_iter": 500}}, "params.n_admm_iter",
     "n_iter x n_admm_iter x fits (1: 1 + folds) is 250000; a job runs at most 100000 ADMM iterations"),
    ({"method": "qsplocs", "folds": 4, "params": {"n_iter": 1000, "n_admm_iter": 25}}, "params.n_admm_iter",
     "n_iter x n_admm_iter x fits (5: 1 + folds) is 125000"),
    # what the fit would reject about the dataset (16 frames), found before the job is queued
    ({"method": "splocs", "n_components": 100_000}, "n_components", "at most the number of vertices"),
    ({"method": "qsplocs", "params": {"rest_shape": 16}}, "params.rest_shape", "frame index 16 is outside -16..15"),
    ({"method": "splocs", "params": {"rest_shape": -17}}, "params.rest_shape", "frame index -17 is outside -16..15"),
    ({"method": "qpca", "n_components": 17}, "n_components", "between 1 and 16 (the largest possible rank)"),
    ({"method": "pca", "n_components": 16, "folds": 4}, "n_components", "more than the 12 training frames of a fold"),
]


@pytest.mark.parametrize("patch, field, needle", BAD_JOBS)
def test_bad_job_requests_name_the_field(client, svc, dataset, patch, field, needle):
    body = {"dataset_id": dataset["id"], "method": "qpca", "n_components": 3}
    body.update(patch)
    body = {k: v for k, v in body.items() if v is not None}
    with svc.db.session() as s:
        before = s.execute(select(func.count()).select_from(Job)).scalar_one()
    # json.dumps writes Infinity, as some clients do (httpx's json= refuses it); Python's parser reads it
    r = client.post("/v1/jobs", content=json.dumps(body), headers={"content-type": "application/json"})
    assert r.status_code == 422, r.text
    assert field in error_fields(r), r.json()
    assert needle in r.json()["detail"]
    with svc.db.session() as s:
        assert s.execute(select(func.count()).select_from(Job)).scalar_one() == before


def test_jobs_beyond_the_memory_budget_are_refused(client, svc, dataset, monkeypatch):
    """A solver or a job whose working set exceeds QSHAPE_MEMORY_BUDGET is a 422 naming the field and
    the bytes, before anything is queued."""
    monkeypatch.setenv("QSHAPE_MEMORY_BUDGET", "4K")
    with svc.db.session() as s:
        before = s.execute(select(func.count()).select_from(Job)).scalar_one()
    r = client.post("/v1/jobs", json={"dataset_id": dataset["id"], "method": "pca", "n_components": 2,
                                      "params": {"solver": "covariance"}})
    assert r.status_code == 422 and error_fields(r) == ["params.solver"], r.text
    assert "bytes" in r.json()["detail"] and "QSHAPE_MEMORY_BUDGET" in r.json()["detail"]
    r = client.post("/v1/jobs", json={"dataset_id": dataset["id"], "method": "splocs", "n_components": 2})
    assert r.status_code == 422 and error_fields(r) == ["n_components"], r.text
    with svc.db.session() as s:
        assert s.execute(select(func.count()).select_from(Job)).scalar_one() == before


@pytest.mark.parametrize("raw", [b"not json", b"[1, 2]", b"null", b"{\"method\": "])
def test_malformed_job_bodies(client, raw):
    r = client.post("/v1/jobs", content=raw, headers={"content-type": "application/json"})
    assert r.status_code == 422 and r.json()["detail"]


def test_failing_job_records_its_error(client, seq):
    """What only the data can tell fails in the worker: frames that all equal the rest shape."""
    vertices, faces = seq
    still = np.repeat(vertices[:1], 4, axis=0)
    r = client.post("/v1/datasets", files={"file": ("still.npz", npz_bytes(still, faces))})
    assert r.status_code == 201, r.text
    r = client.post("/v1/jobs", json={"dataset_id": r.json()["id"], "method": "splocs", "n_components": 2})
    assert r.status_code == 202
    done = wait_for_job(client.get, r.json()["id"])
    assert done["state"] == "failed" and "do not move away from the rest shape" in done["error"]
    assert done["timings"]["finished_at"] and done["artifacts"] == []
    r = client.get(f"/v1/jobs/{done['id']}/artifacts/result.json")
    assert r.status_code == 409 and "do not move" in r.json()["detail"]


def test_unknown_ids_and_artifact_names(client, dataset):
    """A well-formed id that names nothing is a 404; a malformed one (wrong prefix or length, a NUL
    byte, a megabyte) a 422 naming the path field, before any database sees it."""
    job, ds = "job_" + "0" * 24, "ds_" + "0" * 24
    routes = [("get", "/v1/jobs/{job}"), ("post", "/v1/jobs/{job}/cancel"), ("get", "/v1/jobs/{job}/artifacts"),
              ("get", "/v1/jobs/{job}/artifacts/result.json"), ("delete", "/v1/jobs/{job}"),
              ("get", "/v1/datasets/{ds}"), ("delete", "/v1/datasets/{ds}")]
    for method, url in routes:
        r = getattr(client, method)(url.format(job=job, ds=ds))
        assert r.status_code == 404 and "not found" in r.json()["detail"], (url, r.text)
        for bad in ("0", "x%00y", "0" * 25, "a" * 5000):
            r = getattr(client, method)(url.format(job="job_" + bad, ds="ds_" + bad))
            assert r.status_code == 422 and error_fields(r)[0] in ("job_id", "dataset_id"), (url, bad, r.text)
    r = client.post("/v1/jobs", json={"dataset_id": dataset["id"], "method": "pca", "n_components": 2})
    job = wait_for_job(client.get, r.json()["id"])
    for name, status in (("model.pkl", 404), (".hidden", 404), ("%2e%2e%2f%2e%2e%2fqshape.db", 404),
                         ("..%5cqshape.db", 422), ("a%00b", 422)):  # (plain ../ is resolved by the client)
        r = client.get(f"/v1/jobs/{job['id']}/artifacts/{name}")
        assert r.status_code == status, (name, r.text)
    assert "result.json" in client.get(f"/v1/jobs/{job['id']}/artifacts/model.pkl").json()["detail"]
    assert client.get("/v1/nothing").status_code == 404


def test_cancel_queued_and_running_jobs(client, svc):
    v, f = heavy_sequence(5000, 50)
    heavy = client.post("/v1/datasets", files={"file": ("heavy.npz", npz_bytes(v, f))}).json()
    spec = {"dataset_id": heavy["id"], "method": "qpca", "n_components": 6, "folds": 10}  # the data have rank 7
    running = client.post("/v1/jobs", json=spec).json()
    queued = client.post("/v1/jobs", json=spec).json()  # one worker: waits behind the first
    wait_for_job(client.get, running["id"], where=lambda j: j["progress"]["stage"] == "evaluation", timeout=30, interval=0.01)
    r = client.post(f"/v1/jobs/{queued['id']}/cancel")
    assert r.status_code == 200 and r.json()["state"] == "cancelled"
    r = client.post(f"/v1/jobs/{running['id']}/cancel")
    assert r.status_code == 200 and r.json()["state"] == "cancelled"
    assert client.post(f"/v1/jobs/{running['id']}/cancel").status_code == 409
    # the worker stops at the job's next progress report and goes on with the next job
    after = client.post("/v1/jobs", json={**spec, "folds": None, "n_components": 2}).json()
    assert wait_for_job(client.get, after["id"], timeout=60)["state"] == "succeeded"
    for j in (running, queued):
        final = client.get(f"/v1/jobs/{j['id']}").json()
        assert final["state"] == "cancelled" and final["artifacts"] == []
        assert not (svc.store.root / "jobs" / j["id"]).exists()
        assert client.get(f"/v1/jobs/{j['id']}/artifacts").status_code == 409
    assert client.get(f"/v1/jobs/{queued['id']}").json()["attempts"] == 0  # never started


def test_delete_rules_for_jobs_and_datasets(client, svc, seq):
    d = upload(client, "del.npz", npz_bytes(*small_sequence(11))).json()  # its own bytes: it is deleted below
    job = client.post("/v1/jobs", json={"dataset_id": d["id"], "method": "pca", "n_components": 2}).json()
    r = client.delete(f"/v1/datasets/{d['id']}")
    if r.status_code == 409:  # still queued or running
        assert job["id"] in r.json()["detail"]
        assert client.delete(f"/v1/jobs/{job['id']}").status_code == 409
    done = wait_for_job(client.get, job["id"])
    assert done["state"] == "succeeded"
    assert client.delete(f"/v1/datasets/{d['id']}").status_code in (204, 404)
    assert client.get(f"/v1/jobs/{job['id']}/artifacts/result.json").status_code == 200  # outlives its dataset
    assert client.delete(f"/v1/jobs/{job['id']}").status_code == 204
    assert client.get(f"/v1/jobs/{job['id']}").status_code == 404
    assert not (svc.store.root / "jobs" / job["id"]).exists()


def test_encode_new_frames(client, dataset, seq):
    job = client.post("/v1/jobs", json={"dataset_id": dataset["id"], "method": "qpca", "n_components": 4}).json()
    done = wait_for_job(client.get, job["id"])
    assert done["state"] == "succeeded"
    v, f = seq
    r = client.post(f"/v1/jobs/{job['id']}/encode", files={"file": ("new.npz", npz_bytes(v[:3], f))})
    assert r.status_code == 200, r.text
    body = r.json()
    assert body["quaternion"] and body["n_frames"] == 3 and np.asarray(body["weights"]).shape == (3, 4, 4)
    result = client.get(f"/v1/jobs/{job['id']}/artifacts/result.json").json()
    trained = np.load(io.BytesIO(client.get(f"/v1/jobs/{job['id']}/artifacts/weights.npy").content))
    np.testing.assert_allclose(np.asarray(body["weights"]), trained[:3], atol=1e-4)
    assert 0 <= body["e_rms_all"] < result["error_curves"]["train_erms"][0]
    r = client.post(f"/v1/jobs/{job['id']}/encode", files={"file": ("other.npz", npz_bytes(*small_sequence(1, n=31)))})
    assert r.status_code == 422 and "vertices" in r.json()["detail"]
    g = f.copy()
    g[0] = [0, 2, 4]
    r = client.post(f"/v1/jobs/{job['id']}/encode", files={"file": ("topo.npz", npz_bytes(v[:2], g))})
    assert r.status_code == 422 and "faces" in r.json()["detail"]


def npy(array) -> bytes:
    buf = io.BytesIO()
    np.save(buf, np.asarray(array))
    return buf.getvalue()


def npy_header(shape, descr="<f8") -> bytes:
    buf = io.BytesIO()
    np.lib.format.write_array_header_1_0(buf, {"descr": descr, "fortran_order": False, "shape": shape})
    return buf.getvalue()


@pytest.fixture(scope="module")
def coded(app_and_client, dataset):
    """A succeeded qpca job (mass-weighted, K = 4) and its stored shape space."""
    from qcore.shape_space import ShapeSpace

    _, client = app_and_client
    r = client.post("/v1/jobs", json={"dataset_id": dataset["id"], "method": "qpca", "n_components": 4, "mass": "first"})
    done = wait_for_job(client.get, r.json()["id"])
    assert done["state"] == "succeeded", done
    space = ShapeSpace.load(io.BytesIO(client.get(f"/v1/jobs/{done['id']}/artifacts/model.npz").content))
    return done["id"], space


def test_encode_reports_centroids_and_compression_and_needs_no_dataset(client, svc, seq):
    d = upload(client, "gone.npz", npz_bytes(*small_sequence(12))).json()  # its own bytes: it is deleted below
    done = wait_for_job(client.get, client.post("/v1/jobs", json={"dataset_id": d["id"], "method": "pca", "n_components": 3}).json()["id"])
    assert client.delete(f"/v1/datasets/{d['id']}").status_code == 204  # the model is the job's model.npz: no refit
    v, f = small_sequence(12)
    r = client.post(f"/v1/jobs/{done['id']}/encode", files={"file": ("all.npz", npz_bytes(v, f))})
    assert r.status_code == 200, r.text
    body = r.json()
    result = client.get(f"/v1/jobs/{done['id']}/artifacts/result.json").json()
    assert body["method"] == "pca" and not body["quaternion"] and np.shape(body["centroids"]) == (16, 3)
    assert body["e_rms_all"] == pytest.approx(result["error_curves"]["train_erms"][-1], rel=1e-9)
    assert body["compression"]["basis"] == pytest.approx(result["compression"]["basis"])
    assert body["compression_ratio"] == body["compression"]["ratio"] == pytest.approx(16 * 30 * 3 / (3 * 30 * 3 + 16 * 3 + 16 * 3))
    assert any(key[0] == done["id"] for key in svc.spaces.keys())
    assert client.delete(f"/v1/jobs/{done['id']}").status_code == 204
    assert not any(key[0] == done["id"] for key in svc.spaces.keys())


def test_decode_round_trip_npz_and_glb(client, coded, seq, tmp_path):
    from qcore.gltf_write import read_basis_frames
    from qcore.metrics import e_rms

    job_id, space = coded
    v, f = seq
    enc = client.post(f"/v1/jobs/{job_id}/encode", files={"file": ("new.npz", npz_bytes(v[:5], f))}).json()
    files = {"weights": ("w.npy", npy(enc["weights"])), "centroids": ("c.npy", npy(enc["centroids"]))}
    r = client.post(f"/v1/jobs/{job_id}/decode", files=files)
    assert r.status_code == 200, r.text
    assert r.headers["content-type"] == "application/octet-stream" and "frames.npz" in r.headers["content-disposition"]
    assert float(r.headers["x-qshape-compression-ratio"]) == pytest.approx(enc["compression_ratio"])
    assert int(r.headers["x-qshape-raw-bytes"]) == 5 * 30 * 3 * 4 and r.headers["x-qshape-frames"] == "5"
    with np.load(io.BytesIO(r.content), allow_pickle=False) as z:
        frames, faces = z["vertices"], z["faces"]
    assert frames.dtype == np.float32 and frames.shape == (5, 30, 3)
    np.testing.assert_array_equal(faces, f)
    assert e_rms(v[:5], frames, space.masses) == pytest.approx(enc["e_rms_all"], rel=1e-5)
    # the decoded .npz is a mesh sequence of the job's mesh (not a fixed point: quaternion frames drop their real parts, 4.3)
    again = client.post(f"/v1/jobs/{job_id}/encode", files={"file": ("again.npz", r.content)})
    assert again.status_code == 200 and again.json()["n_frames"] == 5

    r = client.post(f"/v1/jobs/{job_id}/decode", params={"format": "glb", "fps": 30}, files=files)
    assert r.status_code == 200 and r.headers["content-type"] == "model/gltf-binary" and r.content[:4] == b"glTF"
    (tmp_path / "frames.glb").write_bytes(r.content)
    np.testing.assert_allclose(read_basis_frames(tmp_path / "frames.glb"), frames, atol=1e-4)
    # the job's own weights.npy decodes to its training reconstruction (centred: no centroids)
    trained = client.get(f"/v1/jobs/{job_id}/artifacts/weights.npy").content
    r = client.post(f"/v1/jobs/{job_id}/decode", files={"weights": ("weights.npy", trained)})
    with np.load(io.BytesIO(r.content)) as z:
        np.testing.assert_allclose(z["vertices"], space.decode(np.load(io.BytesIO(trained))), atol=1e-5)


def test_decode_of_a_sparse_job(client):
    from qcore.shape_space import ShapeSpace
    from qcore.synthetic import planted_deformations

    v, f, _ = planted_deformations(10, regions=2, support_radius=0.3, seed=2)
    d = upload(client, "planted-decode.npz", npz_bytes(v.astype(np.float32), f)).json()
    r = client.post("/v1/jobs", json={"dataset_id": d["id"], "method": "splocs", "n_components": 2, "params": {"n_iter": 2}})
    job_id = wait_for_job(client.get, r.json()["id"], timeout=120)["id"]
    weights = client.get(f"/v1/jobs/{job_id}/artifacts/weights.npy").content
    space = ShapeSpace.load(io.BytesIO(client.get(f"/v1/jobs/{job_id}/artifacts/model.npz").content))
    r = client.post(f"/v1/jobs/{job_id}/decode", files={"weights": ("w.npy", weights)})
    assert r.status_code == 200, r.text
    with np.load(io.BytesIO(r.content)) as z:
        np.testing.assert_allclose(z["vertices"], space.decode(np.load(io.BytesIO(weights))), atol=1e-5)
    r = client.post(f"/v1/jobs/{job_id}/decode", files={"weights": ("w.npy", weights), "centroids": ("c.npy", npy(np.zeros((10, 3))))})
    assert r.status_code == 422 and error_fields(r) == ["centroids"] and "takes no centroids" in r.json()["detail"]
    r = client.post(f"/v1/jobs/{job_id}/decode", params={"format": "glb"}, files={"weights": ("w.npy", weights)})
    assert r.status_code == 200 and r.content[:4] == b"glTF"


def _npz(**arrays) -> bytes:
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    return buf.getvalue()


@pytest.mark.parametrize("parts, status, field, needle", [
    ({"weights": b"hello"}, 422, "weights", "not a .npy file"),
    ({"weights": _npz(weights=np.zeros((2, 4, 4)))}, 422, "weights", "zip/.npz archive"),
    ({"weights": npy(np.zeros((2, 4, 4)))[:-8]}, 422, "weights", "truncated"),
    ({"weights": npy(np.zeros((2, 4, 4), dtype=complex))}, 422, "weights", "real numbers"),
    ({"weights": npy(np.array([1, "a"], dtype=object))}, 422, "weights", "real numbers"),  # a pickle
    ({"weights": npy(np.zeros((3, 4)))}, 422, "weights", "(frames, 4, 4), got (3, 4)"),
    ({"weights": npy(np.zeros((0, 4, 4)))}, 422, "weights", "got (0, 4, 4)"),
    ({"weights": npy(np.where(np.arange(32).reshape(2, 4, 4) == 17, np.nan, 0.0))}, 422, "weights", "non-finite values (first in frame 1)"),
    ({"weights": npy(np.zeros((2, 4, 4))), "centroids": npy(np.zeros((3, 3)))}, 422, "centroids", "(2, 3)"),
    ({"weights": npy(np.zeros((2, 4, 4))), "centroids": npy(np.full((2, 3), np.inf))}, 422, "centroids", "non-finite"),
    ({"centroids": npy(np.zeros((2, 3)))}, 422, "weights", "field required"),
    ({"weights": npy(np.zeros((2, 4, 4))), "extra": b"1"}, 422, "extra", "unknown field"),
    ({"weights": npy(np.zeros((201, 4, 4)))}, 413, "weights", "max_frames=200"),
    ({"weights": npy_header((10**11, 4, 4)) + b"\0" * 64}, 422, "weights", "bytes follow it"),  # no allocation from the header
])
def test_bad_decode_requests_name_the_field(client, coded, parts, status, field, needle):
    job_id, _ = coded
    r = client.post(f"/v1/jobs/{job_id}/decode", files={k: (f"{k}.npy", v) for k, v in parts.items()})
    assert r.status_code == status, r.text
    assert error_fields(r) == [field] and needle in r.json()["detail"], r.text


def test_decode_request_shape_errors(client, coded):
    job_id, _ = coded
    files = {"weights": ("w.npy", npy(np.zeros((2, 4, 4))))}
    r = client.post(f"/v1/jobs/{job_id}/decode", json={"weights": [[0.0]]})
    assert r.status_code == 415 and "multipart/form-data" in r.json()["detail"]
    r = client.post(f"/v1/jobs/{job_id}/decode", params={"format": "obj"}, files=files)
    assert r.status_code == 422 and error_fields(r) == ["format"]
    r = client.post(f"/v1/jobs/{job_id}/decode", params={"fps": 0}, files=files)
    assert r.status_code == 422 and error_fields(r) == ["fps"]
    assert client.post("/v1/jobs/job_" + "0" * 24 + "/decode", files=files).status_code == 404
    big = b"\x93NUMPY" + b"\0" * (5 * MiB)
    r = client.post(f"/v1/jobs/{job_id}/decode", files={"weights": ("w.npy", big)})
    assert r.status_code == 413 and "larger than the limit" in r.json()["detail"]


def test_jobs_without_a_model_answer_409(client, svc, dataset):
    done = wait_for_job(client.get, client.post("/v1/jobs", json={"dataset_id": dataset["id"], "method": "pca", "n_components": 2}).json()["id"])
    (model,) = (svc.store.root / "jobs" / done["id"]).glob("a*/model.npz")
    model.unlink()  # as a job written before model.npz existed
    r = client.post(f"/v1/jobs/{done['id']}/decode", files={"weights": ("w.npy", npy(np.zeros((1, 2))))})
    assert r.status_code == 409 and "no model.npz" in r.json()["detail"]
    v, f = small_sequence(0)
    r = client.post(f"/v1/jobs/{done['id']}/encode", files={"file": ("x.npz", npz_bytes(v[:1], f))})
    assert r.status_code == 409 and "no model.npz" in r.json()["detail"]
    model.write_bytes(b"PK\x03\x04 not a zip")  # a damaged one
    r = client.post(f"/v1/jobs/{done['id']}/decode", files={"weights": ("w.npy", npy(np.zeros((1, 2))))})
    assert r.status_code == 409 and "cannot be read" in r.json()["detail"]


def test_lru_cache_loads_once_under_concurrency_and_evicts():
    import threading
    import time

    from service.deps import LRUCache

    cache, calls = LRUCache(2), []

    def load(key):
        def run():
            calls.append(key)
            time.sleep(0.05)
            return key * 10
        return run

    results = []
    threads = [threading.Thread(target=lambda: results.append(cache.get(1, load(1)))) for _ in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert results == [10] * 8 and calls == [1]
    cache.get(2, load(2))
    cache.get(1, load(1))  # 1 is now the most recent
    cache.get(3, load(3))  # evicts 2
    assert cache.keys() == [1, 3] and calls == [1, 2, 3]

    def fail():
        raise RuntimeError("boom")

    with pytest.raises(RuntimeError):
        cache.get(4, fail)
    assert cache.keys() == [1, 3]
    cache.discard(lambda k: k == 1)
    assert cache.keys() == [3]


# ------------------------------------------------------------------------------------------------
# authentication and tenants
# ------------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def keyed(tmp_path_factory):
    app = create_app(_settings(tmp_path_factory.mktemp("keys")))
    with local_client(app) as client:
        db = app.state.services.db
        keys = {name: create_key(db, name)[1] for name in ("alice", "bob")}
        yield app, client, keys


def bearer(key):
    return {"Authorization": f"Bearer {key}"}


def test_keys_are_required_once_they_exist(keyed, seq):
    app, client, keys = keyed
    assert client.get("/v1/datasets").status_code == 401
    r = client.get("/v1/jobs", headers={"Authorization": "Basic YWxpY2U6eA=="})
    assert r.status_code == 401 and r.headers["www-authenticate"] == "Bearer"
    for bad in ("nope", "qsk_abc_def", keys["alice"] + "x", keys["alice"].replace("qsk_", "qsx_")):
        assert client.get("/v1/datasets", headers=bearer(bad)).status_code == 401
    assert client.get("/v1/datasets", headers=bearer(keys["alice"])).status_code == 200
    assert upload(client, "x.npz", npz_bytes(*seq)).status_code == 401  # refused before the body is read
    assert client.get("/healthz").status_code == 200 and client.get("/metrics").status_code == 200
    db = app.state.services.db
    key_id, key = create_key(db, "carol")
    assert client.get("/v1/datasets", headers=bearer(key)).status_code == 200
    revoke_key(db, key_id)
    assert client.get("/v1/datasets", headers=bearer(key)).status_code == 401
    with db.session() as s:
        from service.db import ApiKey

        stored = s.get(ApiKey, key_id).secret_sha256
    assert key.split("_", 2)[2] not in stored and len(stored) == 64  # only the hash is kept


def test_tenants_see_only_their_own(keyed, seq):
    _, client, keys = keyed
    a, b = bearer(keys["alice"]), bearer(keys["bob"])
    d = upload(client, "a.npz", npz_bytes(*seq), headers=a).json()
    job = client.post("/v1/jobs", json={"dataset_id": d["id"], "method": "pca", "n_components": 2}, headers=a).json()
    wait_for_job(lambda url: client.get(url, headers=a), job["id"])
    for method, url in [("get", f"/v1/datasets/{d['id']}"), ("delete", f"/v1/datasets/{d['id']}"), ("get", f"/v1/jobs/{job['id']}"),
                        ("post", f"/v1/jobs/{job['id']}/cancel"), ("get", f"/v1/jobs/{job['id']}/artifacts"),
                        ("get", f"/v1/jobs/{job['id']}/artifacts/result.json"), ("delete", f"/v1/jobs/{job['id']}")]:
        assert getattr(client, method)(url, headers=b).status_code == 404, url
    r = client.post("/v1/jobs", json={"dataset_id": d["id"], "method": "pca", "n_components": 2}, headers=b)
    assert r.status_code == 422 and error_fields(r) == ["dataset_id"]
    assert client.get("/v1/datasets", headers=b).json()["items"] == []
    assert client.get("/v1/jobs", headers=b).json()["items"] == []
    assert client.get(f"/v1/jobs/{job['id']}/artifacts/result.json", headers=a).status_code == 200


def test_no_anonymous_access_beyond_loopback(tmp_path):
    app = create_app(_settings(tmp_path, host="0.0.0.0"))
    with local_client(app) as client:
        r = client.get("/v1/datasets")
        assert r.status_code == 401 and "API key is required" in r.json()["detail"]


def test_api_key_cli_prints_the_key_once(tmp_path, capsys):
    from service.cli import main

    assert main(["keys", "create", "--tenant", "acme", "--name", "ci", "--data-dir", str(tmp_path)]) == 0
    out = capsys.readouterr()
    key = out.out.strip()
    assert key.startswith("qsk_") and "shown only now" in out.err
    key_id = key.split("_")[1]
    assert main(["keys", "list", "--json", "--data-dir", str(tmp_path)]) == 0
    listed = json.loads(capsys.readouterr().out)
    assert listed == [{"id": key_id, "tenant": "acme", "name": "ci", "created_at": listed[0]["created_at"], "revoked_at": None}]
    assert key not in json.dumps(listed)
    assert main(["keys", "revoke", key_id, "--data-dir", str(tmp_path)]) == 0
    assert main(["keys", "revoke", "nosuchkey", "--data-dir", str(tmp_path)]) == 2
    assert "no API key" in capsys.readouterr().err
    assert main(["keys", "list", "--data-dir", str(tmp_path)]) == 0
    assert key_id in capsys.readouterr().out


def test_decompose_refuses_parameters_of_the_other_family(tmp_path, seq, capsys):
    from service.cli import main

    src = tmp_path / "seq.npz"
    src.write_bytes(npz_bytes(*seq))
    assert main(["decompose", str(src), "--method", "qpca", "-k", "2", "--iterations", "3", "--out", str(tmp_path / "a")]) == 2
    assert "--iterations: parameters of the sparse methods, not of qpca" in capsys.readouterr().err
    assert main(["decompose", str(src), "--method", "splocs", "-k", "2", "--mass", "--out", str(tmp_path / "b")]) == 2
    assert "--mass: not parameters of splocs" in capsys.readouterr().err
    assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists()


# ------------------------------------------------------------------------------------------------
# settings
# ------------------------------------------------------------------------------------------------


def test_settings_from_environment_name_the_variable(tmp_path):
    from service.settings import SettingsError

    s = Settings.from_env({"QSHAPE_DATA_DIR": str(tmp_path), "QSHAPE_MAX_FRAMES": "12", "QSHAPE_LEASE_SECONDS": "2.5"})
    assert s.limits().max_frames == 12 and s.lease_seconds == 2.5 and s.embedded
    assert s.resolved_database_url == f"sqlite:///{tmp_path}/qshape.db"
    assert Settings.from_env({"QSHAPE_BROKER_URL": "redis://h:6379/0"}, broker_url=None).broker_url == "redis://h:6379/0"
    with pytest.raises(SettingsError, match="QSHAPE_LEASE_SECONDS"):
        Settings.from_env({"QSHAPE_LEASE_SECONDS": "-1"})
    with pytest.raises(SettingsError, match="QSHAPE_MAX_FRAMES"):
        Settings.from_env({"QSHAPE_MAX_FRAMES": "many"})
    with pytest.raises(SettingsError, match="QSHAPE_PORT"):
        Settings.from_env({"QSHAPE_PORT": "http"})


def test_no_input_gets_a_5xx(client, dataset):
    """Garbage in every shape to every route: always a 4xx (or a success), never a 5xx."""
    job = client.post("/v1/jobs", json={"dataset_id": dataset["id"], "method": "pca", "n_components": 2}).json()["id"]
    routes = [("post", "/v1/datasets"), ("post", "/v1/jobs"), ("get", "/v1/jobs"), ("get", f"/v1/jobs/{job}"),
              ("post", f"/v1/jobs/{job}/cancel"), ("post", f"/v1/jobs/{job}/encode"), ("post", f"/v1/jobs/{job}/decode"),
              ("get", f"/v1/jobs/{job}/artifacts/x"),
              ("get", "/v1/datasets"), ("delete", "/v1/datasets/%00"), ("get", "/v1/jobs/" + "j" * 5000)]
    bodies = [b"", b"\xff\xfe\x00", b"{" * 10000, json.dumps({"method": "qpca", "n_components": 10**40}).encode(),
              json.dumps({"dataset_id": dataset["id"], "method": "qpca", "n_components": 2, "seed": -1}).encode(),
              json.dumps({"dataset_id": dataset["id"], "method": "qpca", "energy": "nan"}).encode()]
    types = ["application/json", "multipart/form-data; boundary=x", "multipart/form-data", "text/plain", "multipart/form-data; boundary="]
    rng = np.random.default_rng(0)
    for method, url in routes:
        for body in bodies + [rng.bytes(300)]:
            for ctype in types:
                if method == "get" or method == "delete":
                    r = getattr(client, method)(url, params={"limit": body[:20].decode("latin-1")})
                else:
                    r = client.request(method.upper(), url, content=body, headers={"content-type": ctype})
                assert r.status_code < 500, (method, url, body[:40], ctype, r.status_code, r.text[:300])


def test_every_error_names_a_field_and_a_type(client, tmp_path):
    """401, 404 and 409 answers carry the same envelope as 422s: an entry with a field and a type."""
    r = client.get(f"/v1/jobs/job_{'0' * 24}")
    assert r.status_code == 404 and r.json()["errors"] == [{"field": "job", "message": r.json()["detail"], "type": "not_found"}]
    keyed = create_app(Settings(data_dir=tmp_path, auth_cache_seconds=0.0))
    with local_client(keyed) as c:
        create_key(keyed.state.services.db, "t")
        r = c.get("/v1/jobs")
        assert r.status_code == 401 and r.json()["errors"][0]["field"] == "authorization"
        assert r.json()["errors"][0]["type"] == "unauthorized"


def test_a_file_under_another_field_name_says_the_file_field_is_missing(client):
    r = client.post("/v1/datasets", files={"upload": ("s.npz", npz_bytes(*small_sequence(13)))})
    assert r.status_code == 422, r.text
    (error,) = r.json()["errors"]
    assert error["field"] == "file" and error["type"] == "missing" and "'upload'" in error["message"]


def test_an_idempotency_key_makes_a_retry_return_the_same_job(client, svc, dataset):
    body = {"dataset_id": dataset["id"], "method": "pca", "n_components": 2, "seed": 41}
    key = {"Idempotency-Key": "retry-41"}
    first = client.post("/v1/jobs", json=body, headers=key)
    assert first.status_code == 202
    again = client.post("/v1/jobs", json={**dict(reversed(body.items()))}, headers=key)  # the same body, other key order
    assert again.status_code == 200 and again.json()["id"] == first.json()["id"]
    assert again.headers["x-qshape-earlier-job"] == "idempotency-key"
    with svc.db.session() as s:
        assert s.execute(select(func.count()).select_from(Job).where(Job.spec["seed"].as_integer() == 41)).scalar_one() == 1
    other = client.post("/v1/jobs", json={**body, "n_components": 3}, headers=key)
    assert other.status_code == 409 and other.json()["errors"][0]["field"] == "idempotency-key"
    assert first.json()["id"] in other.json()["detail"]
    assert client.post("/v1/jobs", json=body, headers={"Idempotency-Key": "has space"}).status_code == 422
    assert client.post("/v1/jobs", json=body, headers={"Idempotency-Key": "k" * 201}).status_code == 422
    wait_for_job(client.get, first.json()["id"])


def test_reuse_answers_with_a_succeeded_job_that_ran_exactly_this(client, dataset):
    body = {"dataset_id": dataset["id"], "method": "qpca", "n_components": 2, "seed": 42}
    done = wait_for_job(client.get, client.post("/v1/jobs", json=body).json()["id"])
    assert done["state"] == "succeeded"
    same = client.post("/v1/jobs", json={**body, "reuse": True})
    assert same.status_code == 200 and same.json()["id"] == done["id"] and same.headers["x-qshape-earlier-job"] == "reuse"
    changed = client.post("/v1/jobs", json={**body, "n_components": 3, "reuse": True})
    assert changed.status_code == 202 and changed.json()["id"] != done["id"]
    fresh = client.post("/v1/jobs", json=body)  # reuse is asked for, never assumed
    assert fresh.status_code == 202 and fresh.json()["id"] != done["id"]
    for job in (changed, fresh):
        wait_for_job(client.get, job.json()["id"])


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
