"""The object-store backend (``QSHAPE_STORE_URL=s3://bucket/prefix``) against a real S3-protocol
server: moto's standalone server, started by this module in a subprocess on a free port.

Covers the store's interface on its own (datasets read by ranges, publish, listing, streamed
ranges, deletion, the sweep of unpublished objects); the embedded server on S3 (upload -> job ->
artifacts downloaded whole and by Range, 206/416, nothing of the data kept on local disk, a reader
that never sees an attempt being uploaded, a failed upload that leaves nothing, deletion and
expiry removing the objects); and distributed mode with a Celery worker that shares no folder with
the API (its own data and scratch folder; the records in PostgreSQL), including a worker killed
with SIGKILL mid-job whose job is redelivered to a fresh worker and finishes exactly once.

Needs moto (``pip install -e '.[test]'``); skips without it, except under CI=true.  The
distributed tests need Redis and PostgreSQL as tests/test_integration.py does.
"""

from __future__ import annotations

import secrets
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from conftest import require
from service_helpers import (
    Stack, clean_env, decompose_locally, free_port, heavy_sequence, local_client, mid_job, npz_bytes, small_sequence,
    wait_for_job, without_timings,
)

CREDENTIALS = {"AWS_ACCESS_KEY_ID": "testing", "AWS_SECRET_ACCESS_KEY": "testing", "AWS_DEFAULT_REGION": "us-east-1"}


def _moto_available() -> bool:
    try:
        import boto3  # noqa: F401
        import moto.server  # noqa: F401
        import flask  # noqa: F401  (moto[server])
    except ImportError:
        return False
    return True


@pytest.fixture(scope="module")
def s3_endpoint(tmp_path_factory):
    """A moto S3 server on 127.0.0.1:<free port> for this module."""
    require(_moto_available(), "moto[server] and boto3 are not installed (pip install -e '.[test]')")
    import httpx

    port = free_port()
    log = tmp_path_factory.mktemp("moto") / "moto.log"
    with open(log, "wb") as fh:
        proc = subprocess.Popen([sys.executable, "-m", "moto.server", "-H", "127.0.0.1", "-p", str(port)],
                                stdout=fh, stderr=subprocess.STDOUT, start_new_session=True)
    url = f"http://127.0.0.1:{port}"
    deadline = time.monotonic() + 30
    while True:
        try:
            httpx.get(url + "/moto-api/", timeout=1)
            break
        except httpx.HTTPError:
            if proc.poll() is not None or time.monotonic() > deadline:
                raise AssertionError(f"moto server did not start: {log.read_text()[-2000:]}") from None
            time.sleep(0.1)
    yield url
    proc.terminate()
    proc.wait(timeout=10)


@pytest.fixture
def aws_env(monkeypatch):
    for name, value in CREDENTIALS.items():
        monkeypatch.setenv(name, value)
    for name in ("AWS_PROFILE", "AWS_SESSION_TOKEN", "AWS_ENDPOINT_URL"):
        monkeypatch.delenv(name, raising=False)


def s3_client(endpoint):
    import boto3

    return boto3.client("s3", endpoint_url=endpoint, region_name="us-east-1", aws_access_key_id="testing",
                        aws_secret_access_key="testing")


@pytest.fixture
def bucket(s3_endpoint, aws_env):
    """A fresh bucket (its name), with the store URL's prefix ``pre/fix``."""
    name = f"qshape-test-{secrets.token_hex(4)}"
    s3_client(s3_endpoint).create_bucket(Bucket=name)
    return name


def keys(endpoint, bucket, prefix="") -> list[str]:
    out = []
    for page in s3_client(endpoint).get_paginator("list_objects_v2").paginate(Bucket=bucket, Prefix=prefix):
        out += [o["Key"] for o in page.get("Contents", [])]
    return sorted(out)


def s3_settings(tmp_path, endpoint, bucket, **extra):
    from service.settings import Settings

    return Settings(data_dir=tmp_path / "api-data", store_url=f"s3://{bucket}/pre/fix", s3_endpoint_url=endpoint,
                    progress_interval=0, lease_seconds=2.0, log_format="json", **extra)


def local_files(folder: Path) -> list[str]:
    """Regular files under ``folder`` other than the embedded broker and database (and the scratch's
    own probe names), relative."""
    if not folder.exists():
        return []
    return sorted(str(p.relative_to(folder)) for p in folder.rglob("*") if p.is_file()
                  and not p.name.startswith(("broker.sqlite", "qshape.db")))


def check_ranges(c, url: str, size: int) -> None:
    """What a download answers, whole and by Range: the same for both stores."""
    whole = c.get(url)
    assert whole.status_code == 200 and whole.headers["accept-ranges"] == "bytes"
    assert whole.headers["content-type"] == "model/gltf-binary"
    assert whole.headers["content-disposition"] == 'attachment; filename="basis.glb"'
    assert len(whole.content) == size == int(whole.headers["content-length"])
    r = c.get(url, headers={"Range": "bytes=0-11"})
    assert r.status_code == 206 and r.content == whole.content[:12] and r.content[:4] == b"glTF"
    assert r.headers["content-range"] == f"bytes 0-11/{size}" and r.headers["content-length"] == "12"
    r = c.get(url, headers={"Range": "bytes=-10"})
    assert r.status_code == 206 and r.content == whole.content[-10:]
    r = c.get(url, headers={"Range": f"bytes=100-{size + 50}"})
    assert r.status_code == 206 and r.content == whole.content[100:]
    assert r.headers["content-range"] == f"bytes 100-{size - 1}/{size}"
    r = c.get(url, headers={"Range": f"bytes={size}-"})
    assert r.status_code == 416 and r.headers["content-range"] == f"bytes */{size}"
    assert c.get(url, headers={"Range": "lines=1-2"}).status_code == 400
    r = c.get(url, headers={"Range": "bytes=0-3", "If-Range": whole.headers["etag"]})
    assert r.status_code == 206 and r.content == b"glTF"
    r = c.get(url, headers={"Range": "bytes=0-3", "If-Range": '"another-version"'})
    assert r.status_code == 200 and r.content == whole.content
    head = c.head(url)  # a GET's headers without its body
    assert head.status_code == 200 and head.content == b""
    for name in ("content-length", "content-type", "content-disposition", "etag", "accept-ranges"):
        assert head.headers.get(name) == whole.headers.get(name), name


# -------------------------------------------------------------------------------------------------
# the store's interface alone
# -------------------------------------------------------------------------------------------------


def test_s3_store_interface(tmp_path, s3_endpoint, bucket):
    from qcore.io import MeshSequence, load_sequence
    from service import retention
    from service.db import Database
    from service.store_s3 import S3Store

    store = S3Store(f"s3://{bucket}/pre/fix", scratch=tmp_path / "scratch", endpoint_url=s3_endpoint)
    store.ensure()
    store.check()
    assert keys(s3_endpoint, bucket) == []  # the probe is gone

    v, f = small_sequence(1)
    rel = store.put_dataset("ds_one", MeshSequence(vertices=v, faces=f, names=[f"f{i}" for i in range(len(v))]))
    assert rel == "datasets/ds_one/sequence.npz"
    assert keys(s3_endpoint, bucket) == ["pre/fix/datasets/ds_one/sequence.npz"]
    assert np.array_equal(store.dataset_faces(rel), f)  # read by ranges
    assert store.dataset_names(rel) == [f"f{i}" for i in range(len(v))]
    with store.local_copy(rel) as path:
        copy = path
        assert np.array_equal(load_sequence(path).vertices, v)
    assert not copy.exists() and local_files(tmp_path / "scratch") == []

    staging = store.staging_dir("job_x", 1)
    staging.mkdir(parents=True)
    payload = bytes(range(256)) * 1000
    (staging / "big.npy").write_bytes(payload)
    (staging / "result.json").write_text("{}")
    (staging / ".hidden").write_text("not published")
    published = store.publish(staging, "job_x", 1)
    assert published == "jobs/job_x/a1" and not staging.exists()
    assert store.artifact_names(published) == ["big.npy", "result.json"]
    info = store.artifact_info(published, "big.npy")
    assert info.size == len(payload) and info.path is None and info.etag
    assert b"".join(store.artifact_stream(published, "big.npy")) == payload
    assert b"".join(store.artifact_stream(published, "big.npy", 1000, 1999, chunk=100)) == payload[1000:2000]
    assert b"".join(store.artifact_stream(published, "big.npy", len(payload) - 5)) == payload[-5:]
    with pytest.raises(FileNotFoundError):
        store.artifact_stream(published, "absent.bin")

    # what no record points at goes once older than the grace period; a record's attempt stays
    db = Database(f"sqlite:///{tmp_path / 'records.db'}")
    (db.upgrade if hasattr(db, "upgrade") else db.create_all)()  # the migrations, or the tables of older trees
    stray = store.staging_dir("job_gone", 3)
    stray.mkdir(parents=True)
    (stray / "weights.npy").write_bytes(b"x")
    store.publish(stray, "job_gone", 3)  # a job without a record: killed between upload and record
    assert retention.sweep_unpublished(db, store, grace=3600) == []  # too recent
    assert sorted(retention.sweep_unpublished(db, store, grace=0)) == ["datasets/ds_one", "jobs/job_gone/a3", "jobs/job_x/a1"]
    assert keys(s3_endpoint, bucket) == []

    # deletion removes a job's every attempt and a dataset's file
    for attempt in (1, 2):
        staging = store.staging_dir("job_y", attempt)
        staging.mkdir(parents=True)
        (staging / "result.json").write_text("{}")
        store.publish(staging, "job_y", attempt)
    rel = store.put_dataset("ds_two", MeshSequence(vertices=v, faces=f, names=[]))
    assert len(keys(s3_endpoint, bucket)) == 3
    store.delete_job("job_y")
    store.delete_dataset("ds_two")
    assert keys(s3_endpoint, bucket) == [] and store.artifact_names("jobs/job_y/a2") == []


def test_settings_name_the_store(tmp_path, s3_endpoint, bucket):
    from service.settings import Settings, SettingsError
    from service.store import Store, open_store
    from service.store_s3 import S3Store

    assert isinstance(open_store(Settings(data_dir=tmp_path)), Store)  # the default: the local folder
    store = open_store(Settings.from_env({"QSHAPE_DATA_DIR": str(tmp_path), "QSHAPE_STORE_URL": f"s3://{bucket}/p",
                                          "QSHAPE_S3_ENDPOINT_URL": s3_endpoint}))
    assert isinstance(store, S3Store) and store.tmp == tmp_path / "scratch" and store.addressing_style == "path"
    assert (store.bucket, store.prefix) == (bucket, "p")
    with pytest.raises(SettingsError, match="QSHAPE_STORE_URL"):
        Settings.from_env({"QSHAPE_STORE_URL": "ftp://x/y"})


# -------------------------------------------------------------------------------------------------
# the embedded server on S3
# -------------------------------------------------------------------------------------------------


def test_embedded_upload_job_and_ranged_downloads(tmp_path, s3_endpoint, bucket):
    from service.app import create_app

    settings = s3_settings(tmp_path, s3_endpoint, bucket)
    v, f = small_sequence(3)
    data = npz_bytes(v, f)
    with local_client(create_app(settings)) as c:
        assert c.get("/readyz").json()["checks"]["store"] == "ok"
        d = c.post("/v1/datasets", files={"file": ("seq.npz", data)}).json()
        assert keys(s3_endpoint, bucket, "pre/fix/datasets/") == [f"pre/fix/datasets/{d['id']}/sequence.npz"]
        assert c.get(f"/v1/datasets/{d['id']}/frames").content[:64] == np.ascontiguousarray(v, "<f4").tobytes()[:64]
        job = c.post("/v1/jobs", json={"dataset_id": d["id"], "method": "qpca", "n_components": 5, "folds": 4}).json()
        job = wait_for_job(c.get, job["id"], timeout=120)
        assert job["state"] == "succeeded", job
        prefix = f"pre/fix/jobs/{job['id']}/a1/"
        stored = keys(s3_endpoint, bucket, f"pre/fix/jobs/{job['id']}/")
        figures = {"error_curves.png", "variance.png", "rate_distortion.png", "components.png"}
        assert stored == sorted(prefix + name for name in set(job["artifacts"]) - figures)  # drawn on request
        png = c.get(f"/v1/jobs/{job['id']}/artifacts/variance.png")
        assert png.status_code == 200 and png.headers["content-disposition"].startswith("inline")
        assert prefix + "variance.png" in keys(s3_endpoint, bucket, prefix)
        listing = {a["name"]: a["size_bytes"] for a in c.get(f"/v1/jobs/{job['id']}/artifacts").json()["items"]}
        assert set(listing) == set(job["artifacts"]) >= {"result.json", "weights.npy", "basis.glb", "model.npz"} | figures
        assert keys(s3_endpoint, bucket, prefix) == sorted(prefix + name for name in job["artifacts"])

        check_ranges(c, f"/v1/jobs/{job['id']}/artifacts/basis.glb", listing["basis.glb"])
        assert c.get(f"/v1/jobs/{job['id']}/artifacts/nothing.bin").status_code == 404
        result = c.get(f"/v1/jobs/{job['id']}/artifacts/result.json").json()
        weights = c.get(f"/v1/jobs/{job['id']}/artifacts/weights.npy").content

        # encode with the stored model.npz (fetched from the store)
        enc = c.post(f"/v1/jobs/{job['id']}/encode", files={"file": ("f.npz", npz_bytes(v[:3], f))})
        assert enc.status_code == 200 and enc.json()["n_frames"] == 3

        # nothing of the data on local disk: only the embedded database and broker
        assert local_files(settings.data_dir) == []

        # deleting the job and the dataset deletes their objects
        assert c.delete(f"/v1/jobs/{job['id']}").status_code == 204
        assert keys(s3_endpoint, bucket, f"pre/fix/jobs/{job['id']}/") == []
        assert c.delete(f"/v1/datasets/{d['id']}").status_code == 204
        assert keys(s3_endpoint, bucket) == []
    local, local_weights = decompose_locally(tmp_path, data, "seq.npz", ["--method", "qpca", "-k", "5", "--folds", "4"])
    assert without_timings(result) == without_timings(local) and weights == local_weights


def test_local_store_answers_ranges_the_same(tmp_path):
    """The embedded default (local disk, no QSHAPE_STORE_URL): the same answers, from FileResponse."""
    from service.app import create_app
    from service.settings import Settings

    settings = Settings(data_dir=tmp_path / "data", progress_interval=0, log_format="json")
    with local_client(create_app(settings)) as c:
        d = c.post("/v1/datasets", files={"file": ("seq.npz", npz_bytes(*small_sequence(3)))}).json()
        job = c.post("/v1/jobs", json={"dataset_id": d["id"], "method": "pca", "n_components": 3}).json()
        job = wait_for_job(c.get, job["id"], timeout=120)
        assert job["state"] == "succeeded", job
        size = (settings.resolved_store_dir / "jobs" / job["id"] / "a1" / "basis.glb").stat().st_size
        check_ranges(c, f"/v1/jobs/{job['id']}/artifacts/basis.glb", size)


def test_reader_never_sees_an_attempt_being_uploaded(tmp_path, s3_endpoint, bucket, monkeypatch):
    """The worker uploads artifacts one by one; until the last one is stored and the record points
    at the attempt, the job is running with no artifacts (409 on download), even though some of
    its objects exist.  An upload that fails leaves no object and fails the job."""
    from service.app import create_app
    from service.store_s3 import S3Store

    uploaded, release = threading.Event(), threading.Event()
    fail = {"on": None}
    real = S3Store._upload

    def slow_upload(self, path, relative):
        if relative.startswith("jobs/"):
            if fail["on"] == path.name:
                raise OSError("object store: injected failure")
            real(self, path, relative)
            uploaded.set()
            assert release.wait(60)
            return
        real(self, path, relative)

    monkeypatch.setattr(S3Store, "_upload", slow_upload)
    settings = s3_settings(tmp_path, s3_endpoint, bucket)
    v, f = small_sequence(4)
    with local_client(create_app(settings)) as c:
        d = c.post("/v1/datasets", files={"file": ("seq.npz", npz_bytes(v, f))}).json()
        job = c.post("/v1/jobs", json={"dataset_id": d["id"], "method": "pca", "n_components": 3}).json()
        assert uploaded.wait(120), c.get(f"/v1/jobs/{job['id']}").json()
        some = keys(s3_endpoint, bucket, f"pre/fix/jobs/{job['id']}/a1/")
        assert len(some) == 1  # one artifact is stored ...
        seen = c.get(f"/v1/jobs/{job['id']}").json()
        assert seen["state"] == "running" and seen["artifacts"] == []  # ... and nobody sees it
        assert c.get(f"/v1/jobs/{job['id']}/artifacts").status_code == 409
        name = some[0].rsplit("/", 1)[-1]
        assert c.get(f"/v1/jobs/{job['id']}/artifacts/{name}").status_code == 409
        release.set()
        done = wait_for_job(c.get, job["id"], timeout=60)
        assert done["state"] == "succeeded"
        drawn_later = {"error_curves.png", "variance.png", "rate_distortion.png", "components.png"}
        assert len(keys(s3_endpoint, bucket, f"pre/fix/jobs/{job['id']}/a1/")) == len(set(done["artifacts"]) - drawn_later) > 1

        # an upload failing halfway: the job fails, and what was uploaded is deleted
        release.clear()
        uploaded.clear()
        fail["on"] = "weights.npy"
        release.set()
        bad = c.post("/v1/jobs", json={"dataset_id": d["id"], "method": "pca", "n_components": 2}).json()
        bad = wait_for_job(c.get, bad["id"], timeout=60)
        assert bad["state"] == "failed" and "injected failure" in bad["error"]
        assert keys(s3_endpoint, bucket, f"pre/fix/jobs/{bad['id']}/") == []
        assert c.get(f"/v1/jobs/{bad['id']}/artifacts").status_code == 409


def test_expiry_sweep_deletes_objects(tmp_path, s3_endpoint, bucket):
    from service import retention
    from service.app import create_app
    from service.db import Expiry

    settings = s3_settings(tmp_path, s3_endpoint, bucket)
    v, f = small_sequence(5)
    with local_client(create_app(settings)) as c:
        svc = c.app.state.services
        d = c.post("/v1/datasets?expires_in=60", files={"file": ("seq.npz", npz_bytes(v, f))}).json()
        job = c.post("/v1/jobs", json={"dataset_id": d["id"], "method": "pca", "n_components": 3, "expires_in": 60}).json()
        assert wait_for_job(c.get, job["id"], timeout=120)["state"] == "succeeded"
        assert keys(s3_endpoint, bucket, f"pre/fix/jobs/{job['id']}/") and keys(s3_endpoint, bucket, "pre/fix/datasets/")
        assert retention.sweep(svc.db, svc.store) == []  # nothing is due yet
        with svc.db.session() as s:
            for row in s.query(Expiry).all():
                row.expires_at = row.expires_at.replace(year=2000)
            s.commit()
        assert sorted(retention.sweep(svc.db, svc.store)) == sorted([("job", job["id"]), ("dataset", d["id"])])
        assert keys(s3_endpoint, bucket) == []


# -------------------------------------------------------------------------------------------------
# distributed: a worker that shares no folder with the API
# -------------------------------------------------------------------------------------------------

LEASE = 2.0


@pytest.fixture(scope="module")
def s3_stack(tmp_path_factory, s3_endpoint, redis_url, throwaway_postgres):
    import redis

    base = tmp_path_factory.mktemp("s3-stack")
    name = f"qshape-test-{secrets.token_hex(4)}"
    s3_client(s3_endpoint).create_bucket(Bucket=name)
    prefix = f"qshape-test-{secrets.token_hex(4)}:"
    env = clean_env(
        QSHAPE_DATA_DIR=base / "worker-0", QSHAPE_BROKER_URL=redis_url, QSHAPE_BROKER_KEY_PREFIX=prefix,
        QSHAPE_DATABASE_URL=throwaway_postgres(), QSHAPE_STORE_URL=f"s3://{name}/stack",
        QSHAPE_S3_ENDPOINT_URL=s3_endpoint, QSHAPE_LEASE_SECONDS=LEASE, QSHAPE_VISIBILITY_TIMEOUT=3,
        QSHAPE_PROGRESS_INTERVAL=0, QSHAPE_LOG_LEVEL="INFO", QSHAPE_LOG_FORMAT="json", **CREDENTIALS,
    )
    logs = base / "logs"
    logs.mkdir()
    st = Stack(env, logs)
    st.bucket, st.base = name, base
    st.api_dir = base / "api"
    st.start_worker()
    yield st
    st.stop_all()
    r = redis.Redis.from_url(redis_url)
    for key in r.scan_iter(match=f"{prefix}*"):
        r.delete(key)


def test_distributed_worker_shares_no_folder(s3_stack, s3_endpoint, aws_env, tmp_path):
    stack = s3_stack
    v, f = small_sequence(6)
    data = npz_bytes(v, f)
    with stack.client(data_dir=stack.api_dir) as c:
        assert c.get("/readyz").json()["checks"] == {"database": "ok", "broker": "ok", "store": "ok"}
        d = c.post("/v1/datasets", files={"file": ("seq.npz", data)}).json()
        job = c.post("/v1/jobs", json={"dataset_id": d["id"], "method": "qpca", "n_components": 4, "folds": 4}).json()
        job = wait_for_job(c.get, job["id"], timeout=120)
        assert job["state"] == "succeeded", job
        result = c.get(f"/v1/jobs/{job['id']}/artifacts/result.json").json()
        weights = c.get(f"/v1/jobs/{job['id']}/artifacts/weights.npy")
        part = c.get(f"/v1/jobs/{job['id']}/artifacts/weights.npy", headers={"Range": "bytes=0-5"})
        assert part.status_code == 206 and part.content == b"\x93NUMPY" == weights.content[:6]
    local, local_weights = decompose_locally(tmp_path, data, "seq.npz", ["--method", "qpca", "-k", "4", "--folds", "4"])
    assert without_timings(result) == without_timings(local) and weights.content == local_weights
    # neither side kept the data on its own disk; the worker never saw the API's folder
    assert local_files(stack.api_dir) == [] and local_files(stack.base / "worker-0") == []
    assert keys(s3_endpoint, stack.bucket, f"stack/jobs/{job['id']}/") == sorted(  # the figures are drawn on request
        f"stack/jobs/{job['id']}/a1/{n}" for n in job["artifacts"] if not n.endswith(".png"))


def test_distributed_worker_killed_mid_job_on_s3(s3_stack, s3_endpoint, aws_env):
    from service import retention
    from service.store_s3 import S3Store

    stack = s3_stack
    v, f = heavy_sequence(4000, 40)
    with stack.client(data_dir=stack.api_dir) as c:
        d = c.post("/v1/datasets", files={"file": ("heavy.npz", npz_bytes(v, f))}).json()
        job = c.post("/v1/jobs", json={"dataset_id": d["id"], "method": "qpca", "n_components": 8, "folds": 12}).json()
        wait_for_job(c.get, job["id"], where=mid_job, timeout=90, interval=0.02)
        for w in [w for w in stack.workers if w.poll() is None]:
            stack.kill(w)  # SIGKILL: no warm shutdown, no ack, no chance to clean up
        mid = c.get(f"/v1/jobs/{job['id']}").json()
        assert mid["state"] == "running" and mid["attempts"] == 1 and mid["artifacts"] == []
        # the killed attempt's upload, had it begun: objects under a1 that no record points at
        svc = c.app.state.services
        stray = svc.store.staging_dir(job["id"], 1)
        stray.mkdir(parents=True)
        (stray / "result.json").write_text("{}")
        svc.store.publish(stray, job["id"], 1)
        stack.env["QSHAPE_DATA_DIR"] = str(stack.base / "worker-1")  # a fresh worker on a fresh machine
        stack.start_worker(via="celery")
        done = wait_for_job(c.get, job["id"], timeout=150, interval=0.2)
        assert done["state"] == "succeeded", done
        assert done["attempts"] == 2
        assert [s["attempt"] for s in stack.events("job_started", job["id"])] == [1, 2]
        assert len(stack.events("job_finished", job["id"])) == 1
        prefix = f"stack/jobs/{job['id']}/"
        assert {k[len(prefix):].split("/")[0] for k in keys(s3_endpoint, stack.bucket, prefix)} == {"a1", "a2"}
        # the sweep deletes the unpublished attempt, never the published one
        assert isinstance(svc.store, S3Store)
        assert f"jobs/{job['id']}/a1" in retention.sweep_unpublished(svc.db, svc.store, grace=0)
        assert {k[len(prefix):].split("/")[0] for k in keys(s3_endpoint, stack.bucket, prefix)} == {"a2"}
        assert c.get(f"/v1/jobs/{job['id']}/artifacts/result.json").status_code == 200
    assert local_files(stack.api_dir) == [] and local_files(stack.base / "worker-1") == []
    # what the killed worker left in its scratch folder goes when a worker starts there again
    stack.env["QSHAPE_DATA_DIR"] = str(stack.base / "worker-0")
    stack.start_worker()
    assert local_files(stack.base / "worker-0") == []
