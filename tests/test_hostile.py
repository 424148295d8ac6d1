"""Hostile requests answered at the boundary: each gets the exact class of answer it deserves, the
server stays responsive, and nothing is stored.

Covers the request guard (:mod:`service.guard`: host, origin, authentication before the body, the
body cap) and the bounds of ids, pages and upload formats.
"""

from __future__ import annotations

import io
import json
import time

import pytest
from sqlalchemy import func, select

from service.app import create_app
from service.auth import create_key
from service.db import Dataset, Job
from service.settings import Settings
from service_helpers import local_client, npz_bytes, small_sequence

BASE = "http://127.0.0.1"


@pytest.fixture(scope="module")
def keyless(tmp_path_factory):
    app = create_app(Settings(data_dir=tmp_path_factory.mktemp("keyless"), max_json_bytes=64 * 1024,
                              max_decode_bytes=100 * 30 * 12))  # 100 frames of the 30-vertex test mesh
    with local_client(app) as client:
        yield app, client


@pytest.fixture(scope="module")
def keyed(tmp_path_factory):
    app = create_app(Settings(data_dir=tmp_path_factory.mktemp("keyed"), auth_cache_seconds=0.0))
    with local_client(app) as client:  # the lifespan creates the tables
        _, key = create_key(app.state.services.db, "acme")
        yield app, client, {"Authorization": f"Bearer {key}"}


def _counts(app) -> tuple[int, int]:
    with app.state.services.db.session() as s:
        return (s.execute(select(func.count()).select_from(Dataset)).scalar_one(),
                s.execute(select(func.count()).select_from(Job)).scalar_one())


def _healthy(client) -> None:
    t0 = time.perf_counter()
    assert client.get("/healthz").status_code == 200 and time.perf_counter() - t0 < 1.0


def test_an_unauthenticated_body_is_never_read(keyed):
    """401 before the body: a large JSON body without a key costs the server nothing."""
    app, client, _ = keyed
    before = _counts(app)
    body = b'{"dataset_id": "' + b"x" * (8 << 20) + b'"}'
    for headers in ({}, {"Authorization": "Bearer qsk_wrong"}, {"Authorization": "Basic Zm9vOmJhcg=="},
                    {"Authorization": "Bearer " + "a" * 5000}):
        t0 = time.perf_counter()
        r = client.post("/v1/jobs", content=body, headers={"content-type": "application/json", **headers})
        assert r.status_code == 401 and r.json()["detail"].startswith("authorization:"), r.text
        assert time.perf_counter() - t0 < 2.0
    r = client.post("/v1/datasets", files={"file": ("s.npz", npz_bytes(*small_sequence(0)))})
    assert r.status_code == 401
    _healthy(client)
    assert _counts(app) == before


@pytest.mark.parametrize("size, status", [(63 * 1024, 422), (65 * 1024, 413), (4 << 20, 413)])
def test_json_bodies_are_capped(keyless, size, status):
    app, client = keyless
    before = _counts(app)
    body = json.dumps({"dataset_id": "ds_" + "0" * 24, "method": "pca", "pad": "x" * size}).encode()
    r = client.post("/v1/jobs", content=body, headers={"content-type": "application/json"})
    assert r.status_code == status, r.text
    if status == 413:
        assert "QSHAPE_MAX_JSON_BYTES" in r.json()["detail"]
    _healthy(client)
    assert _counts(app) == before


def test_a_streamed_body_without_length_is_capped(keyless):
    app, client = keyless

    def chunks():
        for _ in range(100):
            yield b"x" * 4096

    r = client.post("/v1/jobs", content=chunks(), headers={"content-type": "application/json"})
    assert r.status_code == 413
    r = client.post("/v1/jobs", content=b"{}", headers={"content-type": "application/json", "content-length": "abc"})
    assert r.status_code in (400, 413)


@pytest.mark.parametrize("host, ok", [("127.0.0.1", True), ("127.0.0.1:8000", True), ("localhost:8000", True),
                                      ("[::1]:8000", True), ("attacker.example", False), ("attacker.example:8000", False),
                                      ("127.0.0.1.attacker.example", False), ("", False)])
def test_a_loopback_server_answers_only_loopback_hosts(keyless, host, ok):
    """DNS rebinding: a page on attacker.example resolving to 127.0.0.1 sends its own Host."""
    _, client = keyless
    r = client.get("/v1/datasets", headers={"host": host})
    assert (r.status_code == 200) == ok, (host, r.text)
    if not ok:
        assert r.status_code == 400 and r.json()["errors"][0]["field"] == "host"


def test_allowed_hosts_extend_the_loopback_names(tmp_path):
    app = create_app(Settings(data_dir=tmp_path, allowed_hosts="qshape.internal, Other.Example"))
    with local_client(app) as client:
        assert client.get("/v1/datasets", headers={"host": "qshape.internal:8000"}).status_code == 200
        assert client.get("/v1/datasets", headers={"host": "other.example"}).status_code == 200
        assert client.get("/v1/datasets", headers={"host": "third.example"}).status_code == 400


@pytest.mark.parametrize("origin, status", [("http://attacker.example", 403), ("null", 403),
                                            ("http://127.0.0.1:9999", 403), ("http://127.0.0.1", 201)])
def test_cross_origin_uploads_are_refused(keyless, origin, status):
    """A form on another site POSTing to the keyless local server: refused, nothing stored."""
    app, client = keyless
    before = _counts(app)
    r = client.post("/v1/datasets", files={"file": ("s.npz", npz_bytes(*small_sequence(0)))}, headers={"origin": origin})
    assert r.status_code == status, r.text
    if status == 403:
        assert _counts(app) == before and r.json()["errors"][0]["field"] == "origin"
    assert client.get("/v1/datasets", headers={"origin": "http://attacker.example"}).status_code == 200  # reads: CORS


def test_allowed_origins_admit_a_reverse_proxys_public_origin(tmp_path):
    """A proxy that rewrites Host to the upstream's: the browser's same-origin POST carries the
    public origin, which QSHAPE_ALLOWED_ORIGINS admits; any other origin is still refused."""
    from service.settings import SettingsError

    app = create_app(Settings(data_dir=tmp_path, allowed_origins="https://QShape.example.com, http://10.0.0.5:8080"))
    assert app.state.services.settings.allowed_origins == ("https://qshape.example.com", "http://10.0.0.5:8080")
    with local_client(app) as client:
        def post(origin, seed=0):
            return client.post("/v1/datasets", files={"file": ("s.npz", npz_bytes(*small_sequence(seed)))},
                               headers={"origin": origin, "host": "127.0.0.1:8000"})

        assert post("https://qshape.example.com", 1).status_code == 201
        assert post("http://10.0.0.5:8080", 2).status_code == 201
        for refused in ("https://qshape.example.com:8443", "http://qshape.example.com", "https://evil.example"):
            r = post(refused)
            assert r.status_code == 403 and r.json()["errors"][0]["field"] == "origin", (refused, r.text)
    for bad in ("qshape.example.com", "https://qshape.example.com/app", "ftp://qshape.example.com"):
        with pytest.raises(SettingsError, match="QSHAPE_ALLOWED_ORIGINS"):
            Settings.from_env({"QSHAPE_DATA_DIR": str(tmp_path), "QSHAPE_ALLOWED_ORIGINS": bad})


@pytest.mark.parametrize("query", ["offset=1e20", "offset=9223372036854775808", "offset=9223372036854775807",
                                   "offset=-1", "offset=1000000001", "limit=0", "limit=1001", "limit=abc",
                                   "dataset_id=%00", "dataset_id=ds_x", "method=%00", "method=" + "a" * 500,
                                   "state=sleeping"])
@pytest.mark.parametrize("route", ["/v1/jobs", "/v1/datasets"])
def test_list_queries_are_bounded(keyless, route, query):
    _, client = keyless
    name = query.split("=")[0]
    r = client.get(f"{route}?{query}")
    if route == "/v1/datasets" and name not in ("offset", "limit"):
        assert r.status_code == 200  # not a parameter of this list
        return
    assert r.status_code == 422 and r.json()["errors"][0]["field"].split(".")[0] == name, r.text


@pytest.mark.parametrize("path", ["/v1/jobs/%00", "/v1/jobs/job_%00", "/v1/datasets/%00", "/v1/datasets/ds_" + "f" * 4000,
                                  "/v1/jobs/job_" + "0" * 23 + "g/artifacts", "/v1/jobs/JOB_" + "0" * 24])
def test_malformed_ids_never_reach_the_database(keyless, path):
    _, client = keyless
    for method in ("get", "delete"):
        r = getattr(client, method)(path)
        assert r.status_code in (404, 405, 422), (path, r.status_code, r.text)
    _healthy(client)


@pytest.mark.parametrize("filename", ["data.npzaaaaaaaaaaaaaaaaaaaaaaaaaaaaaa", "no-suffix", "frames.obj", "x." + "y" * 300])
def test_the_format_comes_from_the_content(keyless, filename):
    _, client = keyless
    r = client.post("/v1/datasets", files={"file": (filename, npz_bytes(*small_sequence(200 + len(filename))))})
    assert r.status_code == 201, r.text
    assert r.json()["format"] == "npz"
    assert client.delete(f"/v1/datasets/{r.json()['id']}").status_code == 204


def test_a_decode_answer_is_bounded(keyless):
    """Small weights, huge answer: (10000, K, 4) weights would decode to 10000 frames; at most
    max_decode_bytes of frames per request."""
    import io

    import numpy as np

    from service_helpers import wait_for_job

    _, client = keyless
    ds = client.post("/v1/datasets", files={"file": ("s.npz", npz_bytes(*small_sequence(0)))}).json()
    job = wait_for_job(client.get, client.post("/v1/jobs", json={"dataset_id": ds["id"], "method": "qpca",
                                                                 "n_components": 4}).json()["id"])
    assert job["state"] == "succeeded", job

    def decode(frames):
        buf = io.BytesIO()
        np.save(buf, np.zeros((frames, 4, 4), np.float32))
        return client.post(f"/v1/jobs/{job['id']}/decode", files={"weights": ("w.npy", buf.getvalue())})

    assert decode(100).status_code == 200
    r = decode(10000)
    assert r.status_code == 413 and "decode at most 100 frames" in r.json()["detail"], r.text
    _healthy(client)


def test_metrics_are_for_the_operator(tmp_path):
    """Every tenant's job counts: loopback clients, or the metrics token; anyone else 403."""
    from fastapi.testclient import TestClient

    token = "m" * 32
    app = create_app(Settings(data_dir=tmp_path, host="0.0.0.0", metrics_token=token))
    with TestClient(app, base_url="http://qshape.example", client=("203.0.113.9", 4000)) as remote:
        r = remote.get("/metrics")
        assert r.status_code == 403 and "QSHAPE_METRICS_TOKEN" in r.json()["detail"]
        assert remote.get("/metrics", headers={"Authorization": "Bearer " + "x" * 32}).status_code == 403
        assert remote.get("/metrics", headers={"Authorization": f"Bearer {token}"}).status_code == 200
        assert remote.get("/healthz").status_code == 200
    with local_client(app) as local:
        assert local.get("/metrics").status_code == 200
        for header in ("Forwarded", "X-Forwarded-For", "X-Real-IP"):  # a proxy on this machine forwarded it
            r = local.get("/metrics", headers={header: "for=203.0.113.9" if header == "Forwarded" else "203.0.113.9"})
            assert r.status_code == 403, header
        assert local.get("/metrics", headers={"X-Forwarded-For": "203.0.113.9",
                                              "Authorization": f"Bearer {token}"}).status_code == 200


def _glb(gltf: dict) -> bytes:
    """A GLB of one JSON chunk and no binary chunk."""
    import struct

    text = json.dumps(gltf).encode()
    text += b" " * (-len(text) % 4)
    return b"glTF" + struct.pack("<II", 2, 12 + 8 + len(text)) + struct.pack("<I", len(text)) + b"JSON" + text


def test_a_glb_cannot_decode_to_much_more_than_its_size(tmp_path):
    """50 accessors of 999999 VEC3 without a bufferView: zeros of 600 MB from a 4 kB file."""
    from qcore.io import LimitExceeded, ReadLimits, load_sequence

    n = 999_999
    gltf = {"asset": {"version": "2.0"}, "buffers": [], "bufferViews": [],
            "accessors": [{"componentType": 5126, "type": "VEC3", "count": n}] * 51,
            "meshes": [{"primitives": [{"attributes": {"POSITION": 0}, "targets": [{"POSITION": i} for i in range(1, 51)]}]}]}
    path = tmp_path / "bomb.glb"
    path.write_bytes(_glb(gltf))
    with pytest.raises(LimitExceeded, match="decoded size over file size"):
        load_sequence(path, ReadLimits(max_total_vertices=10**9, max_vertices=10**7))


def test_leftovers_of_dead_processes_are_removed_at_start(tmp_path):
    """A killed API or worker leaves partial uploads and staging folders in tmp/: the next start
    removes what dead processes of its host and pid namespace left, and leaves alone a live
    process's work and what other hosts or containers (another pid namespace) left."""
    import os
    import subprocess
    import sys

    from service.store import Store, _owner

    store = Store(tmp_path / "store")
    store.ensure()
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    where = _owner().rpartition(".")[0]  # host.namespace
    gone = store.tmp / f"upload~{where}.{int(dead.stdout)}~abcd"
    gone.mkdir()
    (gone / "part.npz").write_bytes(b"x" * 1000)
    mine = store.tmp / f"upload~{where}.{os.getpid()}~ef01"  # this id at start-up: an earlier life
    mine.mkdir()
    live = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(30)"])
    try:
        running = store.tmp / f"job-x~{where}.{live.pid}~2345"
        running.mkdir()
        other_host = store.tmp / "upload~elsewhere.1.1~6789"
        other_container = store.tmp / f"upload~{where.rpartition('.')[0]}.999.1~6789"  # same host, other namespace
        other_host.mkdir()
        other_container.mkdir()
        assert store.clean_tmp() == 2
        assert not gone.exists() and not mine.exists()
        assert running.exists() and other_host.exists() and other_container.exists()
        assert store.clean_tmp(everything=True) == 3  # the embedded server owns the store alone
    finally:
        live.kill()
        live.wait()
    assert store.temp_path("upload").name.startswith(f"upload~{_owner()}~")


def test_coordinates_that_would_overflow_the_files_fail_the_fit():
    from qcore.pca import PCA

    v, f = small_sequence(0)
    with pytest.raises(ValueError, match="scale the input"):
        PCA(n_components=2).fit(v * 1e35, f)


# ------------------------------------------------------------------ protocol level, against `qshape serve`


@pytest.fixture(scope="module")
def served(tmp_path_factory):
    from service_helpers import Server, clean_env

    server = Server(tmp_path_factory.mktemp("served") / "data",
                    env=clean_env(QSHAPE_HEADER_TIMEOUT="1.5", QSHAPE_MAX_HEADER_BYTES="65536",
                                  QSHAPE_BODY_TIMEOUT="1.5")).wait()
    yield server
    server.stop()


def _raw(port: int, data: bytes, timeout: float = 10.0) -> bytes:
    """Send ``data`` on a new connection and read until the server closes it (or ``timeout``)."""
    import socket

    with socket.create_connection(("127.0.0.1", port), timeout=timeout) as sock:
        sock.sendall(data)
        chunks = []
        while True:
            try:
                chunk = sock.recv(65536)
            except (TimeoutError, ConnectionResetError):
                break
            if not chunk:
                break
            chunks.append(chunk)
        return b"".join(chunks)


def test_oversized_headers_are_refused_and_the_server_stays_responsive(served):
    t0 = time.perf_counter()
    answer = _raw(served.port, b"GET /healthz HTTP/1.1\r\nHost: 127.0.0.1\r\nX-Big: " + b"a" * (1 << 20) + b"\r\n\r\n")
    assert answer.startswith(b"HTTP/1.1 400") or answer == b"", answer[:200]
    assert time.perf_counter() - t0 < 5
    many = b"".join(b"X-%d: 1\r\n" % i for i in range(20000))
    answer = _raw(served.port, b"GET /healthz HTTP/1.1\r\nHost: 127.0.0.1\r\n" + many + b"\r\n")
    assert not answer.startswith(b"HTTP/1.1 200"), answer[:200]
    assert served.get("/healthz").status_code == 200


def _body_start(kind: str) -> bytes:
    """A request's headers and the start of a body that promises far more (a JSON job, or an upload)."""
    if kind == "json":
        return (b"POST /v1/jobs HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Type: application/json\r\n"
                b"Content-Length: 60000\r\n\r\n" b'{"dataset_id": "')
    return (b"POST /v1/datasets HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Type: multipart/form-data; boundary=XyZ\r\n"
            b"Content-Length: 100000\r\n\r\n"
            b'--XyZ\r\nContent-Disposition: form-data; name="file"; filename="s.npz"\r\n\r\nPK')


@pytest.mark.parametrize("kind", ["json", "multipart"])
def test_a_stalled_body_is_answered_408(served, kind):
    """Headers complete, then the body stops: 408 after QSHAPE_BODY_TIMEOUT, nothing kept."""
    import socket

    with socket.create_connection(("127.0.0.1", served.port), timeout=10) as sock:
        t0 = time.perf_counter()
        sock.sendall(_body_start(kind))
        answer = sock.recv(65536)
        assert answer.startswith(b"HTTP/1.1 408"), answer[:300]
        assert 1.0 < time.perf_counter() - t0 < 5.0
    assert served.get("/v1/datasets").json()["items"] == []


@pytest.mark.parametrize("kind", ["json", "multipart"])
def test_a_trickled_body_is_answered_408(served, kind):
    """A few bytes every half second never pause for body_timeout, but fall behind min_body_rate:
    408 soon after body_timeout seconds, nothing kept."""
    import socket

    with socket.create_connection(("127.0.0.1", served.port), timeout=10) as sock:
        t0 = time.perf_counter()
        sock.sendall(_body_start(kind))
        sock.settimeout(0.5)
        answer = b""
        while not answer and time.perf_counter() - t0 < 8:
            try:
                sock.sendall(b"a" * 16)
                answer = sock.recv(65536)
            except (TimeoutError, socket.timeout):
                continue
            except (BrokenPipeError, ConnectionResetError):
                break
        elapsed = time.perf_counter() - t0
        while chunk := sock.recv(65536):  # the rest of the answer, until the server closes
            answer += chunk
        assert answer.startswith(b"HTTP/1.1 408") and b"QSHAPE_MIN_BODY_RATE" in answer, answer[:400]
        assert 1.5 < elapsed < 4.0
    assert served.get("/v1/datasets").json()["items"] == []


def test_slow_headers_are_cut_off(served):
    """One byte at a time never completes the request: the connection closes at the deadline,
    and meanwhile the server answers others."""
    import socket

    with socket.create_connection(("127.0.0.1", served.port), timeout=10) as sock:
        sock.sendall(b"GET /healthz HTTP/1.1\r\n")
        t0 = time.perf_counter()
        closed = False
        while time.perf_counter() - t0 < 8:
            try:
                sock.sendall(b"X")
                sock.settimeout(0.3)
                if sock.recv(1024) == b"":
                    closed = True
                    break
            except (TimeoutError, socket.timeout):
                continue
            except (BrokenPipeError, ConnectionResetError):
                closed = True
                break
        assert closed and 1.0 < time.perf_counter() - t0 < 4.0
    t0 = time.perf_counter()
    assert served.get("/healthz").status_code == 200 and time.perf_counter() - t0 < 1.0
    # a whole request on the same kind of connection is answered as usual
    assert _raw(served.port, b"GET /healthz HTTP/1.1\r\nHost: 127.0.0.1\r\nConnection: close\r\n\r\n").startswith(b"HTTP/1.1 200")


def test_failed_authentications_are_rate_limited(tmp_path):
    """500 bad keys in a burst: after auth_failures_per_minute of them, 429 with Retry-After;
    another address and a good key are not affected."""
    from fastapi.testclient import TestClient

    app = create_app(Settings(data_dir=tmp_path, auth_cache_seconds=0.0, auth_failures_per_minute=10))
    with local_client(app) as client:
        _, key = create_key(app.state.services.db, "acme")
        codes = [client.get("/v1/jobs", headers={"Authorization": f"Bearer qsk_wrong{i}"}).status_code for i in range(40)]
        assert codes[:10] == [401] * 10 and set(codes[10:]) == {429}
        r = client.get("/v1/jobs", headers={"Authorization": "Bearer qsk_wrong"})
        assert r.status_code == 429 and 1 <= int(r.headers["retry-after"]) <= 61
        with TestClient(app, base_url=BASE, client=("127.0.0.2", 5000)) as other:
            assert other.get("/v1/jobs", headers={"Authorization": f"Bearer {key}"}).status_code == 200
            assert other.get("/v1/jobs", headers={"Authorization": "Bearer qsk_wrong"}).status_code == 401


def test_a_job_whose_claim_meets_a_database_outage_is_retried(tmp_path, monkeypatch):
    """The database refuses the claim twice (an outage): the message is not dropped, the job
    starts as soon as the database answers (backoff 1 s, 2 s), and runs once."""
    from sqlalchemy.exc import OperationalError

    from service import lifecycle
    from service_helpers import wait_for_job

    real, calls = lifecycle.claim, {"n": 0}

    def flaky(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] <= 2:
            raise OperationalError("SELECT", {}, Exception("connection refused"))
        return real(*args, **kwargs)

    monkeypatch.setattr(lifecycle, "claim", flaky)
    app = create_app(Settings(data_dir=tmp_path, progress_interval=0.0))
    with local_client(app) as client:
        ds = client.post("/v1/datasets", files={"file": ("s.npz", npz_bytes(*small_sequence(0)))}).json()
        t0 = time.perf_counter()
        job = client.post("/v1/jobs", json={"dataset_id": ds["id"], "method": "pca", "n_components": 2}).json()
        done = wait_for_job(client.get, job["id"], timeout=30)
        assert done["state"] == "succeeded" and done["attempts"] == 1, done
        assert calls["n"] == 3 and 2.5 < time.perf_counter() - t0 < 20


def test_a_ply_must_hold_what_its_header_declares(tmp_path):
    from qcore.io import MeshSequenceError, load_sequence

    head = (b"ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\n"
            b"element face %d\nproperty list uchar int vertex_indices\nend_header\n0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n")
    (tmp_path / "ok.ply").write_bytes(head % 1)
    assert load_sequence(tmp_path / "ok.ply").n_faces == 1
    (tmp_path / "liar.ply").write_bytes(head % 10**9)
    with pytest.raises(MeshSequenceError, match="declares 1000000000 face entries, the file holds 1"):
        load_sequence(tmp_path / "liar.ply")


@pytest.mark.parametrize("cut", ["no closing boundary", "half a boundary", "no boundary at all"])
def test_a_truncated_multipart_body_is_not_stored(keyless, cut):
    app, client = keyless
    before = _counts(app)
    data = npz_bytes(*small_sequence(100 + len(cut)))  # bytes of its own: an earlier upload would answer 200
    body = (b"--XyZ\r\nContent-Disposition: form-data; name=\"file\"; filename=\"s.npz\"\r\n"
            b"Content-Type: application/octet-stream\r\n\r\n" + data + b"\r\n--XyZ--\r\n")
    body = {"no closing boundary": body[:-len(b"\r\n--XyZ--\r\n")], "half a boundary": body[:-6],
            "no boundary at all": data}[cut]
    r = client.post("/v1/datasets", content=body, headers={"content-type": "multipart/form-data; boundary=XyZ"})
    assert r.status_code in (400, 422) and r.json()["errors"][0]["field"] in ("body", "file"), r.text
    assert _counts(app) == before
    good = (b"--XyZ\r\nContent-Disposition: form-data; name=\"file\"; filename=\"s.npz\"\r\n\r\n" + data + b"\r\n--XyZ--\r\n")
    r = client.post("/v1/datasets", content=good, headers={"content-type": "multipart/form-data; boundary=XyZ"})
    assert r.status_code == 201, r.text
    client.delete(f"/v1/datasets/{r.json()['id']}")


def test_one_tenant_cannot_queue_without_bound(tmp_path):
    """A burst of one tenant's jobs stops at max_active_jobs (429, Retry-After); another tenant's
    job is still accepted, and the first tenant may submit again once its jobs end."""
    from service_helpers import wait_for_job

    app = create_app(Settings(data_dir=tmp_path, max_active_jobs=3, auth_cache_seconds=0.0))
    with local_client(app) as client:
        keys = {name: {"Authorization": f"Bearer {create_key(app.state.services.db, name)[1]}"} for name in ("a", "b")}
        ids = {}
        for name, headers in keys.items():
            ids[name] = client.post("/v1/datasets", files={"file": ("s.npz", npz_bytes(*small_sequence(0)))},
                                    headers=headers).json()["id"]
        body = {"dataset_id": ids["a"], "method": "qpca", "n_components": 3, "folds": 4}
        codes = [client.post("/v1/jobs", json=body, headers=keys["a"]) for _ in range(6)]
        accepted = [r.json()["id"] for r in codes if r.status_code == 202]
        refused = [r for r in codes if r.status_code == 429]
        assert len(accepted) >= 3 and refused and all(r.headers["retry-after"] for r in refused)
        assert "QSHAPE_MAX_ACTIVE_JOBS" in refused[0].json()["detail"]
        other = client.post("/v1/jobs", json={**body, "dataset_id": ids["b"]}, headers=keys["b"])
        assert other.status_code == 202
        for job_id in accepted:
            wait_for_job(lambda url: client.get(url, headers=keys["a"]), job_id, timeout=120)
        assert client.post("/v1/jobs", json=body, headers=keys["a"]).status_code == 202


def test_a_tenant_with_a_long_queue_does_not_delay_another(tmp_path):
    """Fair scheduling: tenant a queues six jobs, then tenant b one; with one worker, b's job is
    the first (or, had a claim begun as it was queued, the second) to start after it was queued,
    not the seventh, although a's jobs were still queued then."""
    from service_helpers import wait_for_job

    app = create_app(Settings(data_dir=tmp_path, auth_cache_seconds=0.0))
    with local_client(app) as client:
        keys = {name: {"Authorization": f"Bearer {create_key(app.state.services.db, name)[1]}"} for name in ("a", "b")}
        jobs = []
        sequence = npz_bytes(*small_sequence(0, frames=40, n=3000))  # jobs of a few tenths of a second each
        for name, n in (("a", 6), ("b", 1)):
            ds = client.post("/v1/datasets", files={"file": ("s.npz", sequence)}, headers=keys[name]).json()["id"]
            for _ in range(n):
                r = client.post("/v1/jobs", json={"dataset_id": ds, "method": "qpca", "n_components": 3, "folds": 4},
                                headers=keys[name])
                jobs.append((name, r.json()["id"]))
        done = [(wait_for_job(lambda url, h=keys[name]: client.get(url, headers=h), job_id, timeout=120), name)
                for name, job_id in jobs]
        assert all(job["state"] == "succeeded" for job, _ in done)
        queued_b = next(job["timings"]["created_at"] for job, name in done if name == "b")
        later = [name for job, name in sorted(done, key=lambda d: d[0]["timings"]["started_at"])
                 if job["timings"]["started_at"] >= queued_b]
        assert later.count("a") >= 2, later  # a's queue was not yet drained when b's job came
        assert later.index("b") <= 1, later


def test_the_due_job_goes_by_running_jobs_then_last_start_then_age(tmp_path):
    from datetime import timedelta

    from service import lifecycle
    from service.db import Database, Tenant, new_id, utcnow

    db = Database(f"sqlite:///{tmp_path / 'q.db'}")
    db.upgrade()
    t0 = utcnow() - timedelta(hours=1)
    with db.session() as s:
        for name in "abc":
            s.add(Tenant(id=name, name=name))
        s.flush()

        def job(tenant, state, minute, started=None):
            s.add(Job(id=new_id("job"), tenant_id=tenant, dataset_id="ds", method="pca", spec={}, state=state,
                      created_at=t0 + timedelta(minutes=minute), started_at=started, attempt=0))
        job("a", "running", 0, started=t0)
        job("a", "queued", 1)
        job("b", "succeeded", 2, started=t0 + timedelta(minutes=5))
        job("b", "queued", 3)
        job("c", "succeeded", 4, started=t0 + timedelta(minutes=4))
        job("c", "queued", 5)
        s.commit()

    def due():
        with db.session() as s:
            return s.get(Job, lifecycle.next_queued(db)[0]).tenant_id

    def start_due():
        job_id = lifecycle.next_queued(db)[0]
        claim, _ = lifecycle.claim(db, job_id, "w", lease_seconds=60, max_attempts=3)
        return claim.tenant_id

    # a runs one job; of b and c (none running) c started last the longest ago
    assert due() == "c" and start_due() == "c"
    assert start_due() == "b"  # now c runs one too, and b none
    assert lifecycle.next_queued(db, max_running=1) is None  # QSHAPE_TENANT_RUNNING_JOBS=1: a runs one already
    assert start_due() == "a"  # every tenant runs one: a's last start is the oldest
    assert lifecycle.next_queued(db) is None
    claim, why = lifecycle.claim(db, "job_nope", "w", lease_seconds=60, max_attempts=3)
    assert claim is None and why == "no job is queued"


def test_queued_jobs_whose_messages_are_lost_run_within_seconds(tmp_path):
    """A broker restarted without persistence loses queued messages: with the queue empty, the
    reaper publishes such jobs again after one lease, not after redispatch_seconds."""
    from datetime import timedelta

    from service.db import new_id, utcnow
    from service_helpers import wait_for_job

    app = create_app(Settings(data_dir=tmp_path, lease_seconds=1.0, redispatch_seconds=600.0))
    with local_client(app) as client:
        ds = client.post("/v1/datasets", files={"file": ("s.npz", npz_bytes(*small_sequence(0)))}).json()
        spec = client.post("/v1/jobs", json={"dataset_id": ds["id"], "method": "pca", "n_components": 2}).json()["spec"]
        lost = Job(id=new_id("job"), tenant_id=app.state.services.local_tenant_id(), dataset_id=ds["id"], method="pca",
                   spec=spec, state="queued", progress_fraction=0.0, progress_stage="queued", attempt=0,
                   dispatched_at=utcnow() - timedelta(seconds=30))  # published once; the message is gone
        with app.state.services.db.session() as s:
            s.add(lost)
            s.commit()
        t0 = time.perf_counter()
        done = wait_for_job(client.get, lost.id, timeout=30)
        assert done["state"] == "succeeded" and time.perf_counter() - t0 < 15, done


def test_the_body_cap_goes_by_route_not_by_content_type(keyless):
    """Calling a JSON route's body multipart does not lift the cap; early answers close the connection."""
    _, client = keyless
    r = client.post("/v1/jobs", content=b"x" * (1 << 20), headers={"content-type": "multipart/form-data; boundary=x"})
    assert r.status_code == 413 and r.headers["connection"] == "close"


@pytest.mark.parametrize("origin", ["http://[x", "http://%zz", "::::", "http://127.0.0.1:99999999999"])
def test_malformed_origins_are_refused_not_errors(keyless, origin):
    _, client = keyless
    r = client.post("/v1/jobs", json={}, headers={"origin": origin})
    assert r.status_code == 403, r.text


def test_a_known_key_passes_the_failed_authentication_limit(tmp_path):
    """Behind one address (a proxy, a NAT), a client guessing keys does not lock out a tenant whose
    key this process already knows to be valid."""
    app = create_app(Settings(data_dir=tmp_path, auth_cache_seconds=60.0, auth_failures_per_minute=5))
    with local_client(app) as client:
        _, key = create_key(app.state.services.db, "acme")
        good = {"Authorization": f"Bearer {key}"}
        assert client.get("/v1/jobs", headers=good).status_code == 200
        assert {client.get("/v1/jobs", headers={"Authorization": f"Bearer qsk_x{i}"}).status_code
                for i in range(20)} == {401, 429}
        assert client.get("/v1/jobs", headers=good).status_code == 200
        assert client.get("/v1/jobs", headers={"Authorization": "Bearer qsk_other"}).status_code == 429


def test_a_database_error_mid_job_does_not_fail_the_job(tmp_path, monkeypatch):
    """The database goes away after the claim (loading the dataset): the job is not marked failed;
    it runs again once the lease has expired, and succeeds."""
    from sqlalchemy.exc import OperationalError

    from service_helpers import wait_for_job
    from worker.tasks import Runtime

    real, calls = Runtime._load, {"n": 0}

    def flaky(self, claim):
        calls["n"] += 1
        if calls["n"] == 1:
            raise OperationalError("SELECT", {}, Exception("server closed the connection unexpectedly"))
        return real(self, claim)

    monkeypatch.setattr(Runtime, "_load", flaky)
    app = create_app(Settings(data_dir=tmp_path, lease_seconds=1.0, progress_interval=0.0))
    with local_client(app) as client:
        ds = client.post("/v1/datasets", files={"file": ("s.npz", npz_bytes(*small_sequence(0)))}).json()
        job = client.post("/v1/jobs", json={"dataset_id": ds["id"], "method": "pca", "n_components": 2}).json()
        done = wait_for_job(client.get, job["id"], timeout=40)
        assert done["state"] == "succeeded" and done["error"] is None and calls["n"] >= 2, done


@pytest.mark.parametrize("path, methods", [("/v1/jobs", {"GET", "POST"}), ("/v1/datasets", {"GET", "POST"}),
                                           ("/v1/jobs/job_" + "0" * 24, {"GET", "DELETE"}),
                                           ("/v1/jobs/job_" + "0" * 24 + "/cancel", {"POST"}), ("/healthz", {"GET"})])
def test_options_lists_every_method_of_the_path(keyless, path, methods):
    _, client = keyless
    r = client.options(path)
    assert r.status_code == 204 and set(r.headers["allow"].split(", ")) == methods | {"OPTIONS"}, r.headers
    for method in {"GET", "POST", "DELETE", "PUT"} - methods:  # what Allow leaves out is refused
        assert client.request(method, path).status_code == 405
    assert client.options("/v1/nothing").status_code == 404


# ------------------------------------------------------------------ peak memory through the worst of the above


def _peak_rss(pid: int) -> int:
    """VmHWM: the most resident memory the process has held since it started, in bytes."""
    for line in open(f"/proc/{pid}/status"):
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) * 1024
    raise AssertionError("no VmHWM")


def _raw_answer_while_sending(port: int, data: bytes, timeout: float = 30.0) -> bytes:
    """Like :func:`_raw`, but reads while a thread sends: the answer to a request the server
    refuses before reading it all (the server closes; the rest of ``data`` is not sent)."""
    import socket
    import threading

    with socket.create_connection(("127.0.0.1", port), timeout=timeout) as sock:
        def send():
            try:
                sock.sendall(data)
            except OSError:
                pass

        sender = threading.Thread(target=send, daemon=True)
        sender.start()
        chunks = []
        while True:
            try:
                chunk = sock.recv(65536)
            except (TimeoutError, OSError):
                break
            if not chunk:
                break
            chunks.append(chunk)
        sender.join(timeout)
        return b"".join(chunks)


def test_the_servers_peak_memory_stays_bounded(tmp_path):
    """`qshape serve` through the worst requests at once: a 150 MB unauthenticated body, four 64 MB
    headers, a GLB that decodes to 600 MB, six concurrent uploads of the largest size, a decode
    of the largest allowed answer (glb) and one of far more frames.  Its peak resident memory stays
    below start-up + upload_concurrency x 4 x max_upload_bytes + 64 MiB + max_decode_bytes x 6:
    an upload holds its file and its arrays (float32, and the float64 checks), a decode its frames
    in float64 and the file it answers, whatever the requests ask for."""
    import subprocess
    import threading

    import httpx
    import numpy as np

    from service_helpers import REPO, Server, clean_env, qshape_command, wait_for_job

    mib = 1 << 20
    upload, decode_cap, concurrency = 24 * mib, 16 * mib, 2
    data_dir = tmp_path / "data"
    env = clean_env(QSHAPE_MAX_UPLOAD_BYTES=upload, QSHAPE_UPLOAD_CONCURRENCY=concurrency,
                    QSHAPE_MAX_DECODE_BYTES=decode_cap, QSHAPE_AUTH_FAILURES_PER_MINUTE=1000)
    key = subprocess.run(qshape_command("keys", "create", "--tenant", "t", "--data-dir", str(data_dir)), env=env,
                         capture_output=True, text=True, check=True, cwd=REPO).stdout.strip()
    auth = {"Authorization": f"Bearer {key}"}
    server = Server(data_dir, env=env).wait()
    try:
        http = httpx.Client(base_url=server.url, timeout=120, headers=auth)
        ds = http.post("/v1/datasets", files={"file": ("s.npz", npz_bytes(*small_sequence(0, n=2000)))}).json()["id"]
        job = http.post("/v1/jobs", json={"dataset_id": ds, "method": "pca", "n_components": 4}).json()
        assert wait_for_job(http.get, job["id"], timeout=60)["state"] == "succeeded"
        start = _peak_rss(server.proc.pid)

        def unauthenticated_body():
            head = (b"POST /v1/jobs HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Type: application/json\r\n"
                    b"Content-Length: %d\r\n\r\n" % (150 * mib))
            return _raw_answer_while_sending(server.port, head + b"[" * (150 * mib))[:12]

        def huge_header():
            return _raw_answer_while_sending(
                server.port, b"GET /healthz HTTP/1.1\r\nHost: 127.0.0.1\r\nX-Big: " + b"a" * (64 * mib) + b"\r\n\r\n")[:12]

        frames = upload // (20000 * 12) - 3
        bigs = [npz_bytes(*small_sequence(10 + i, frames=frames, n=20000)) for i in range(6)]  # six different files
        assert all(upload - 2 * mib < len(big) < upload for big in bigs)

        def big_upload(i):
            return httpx.post(server.url + "/v1/datasets", files={"file": ("big.npz", bigs[i])}, headers=auth,
                              timeout=300).status_code

        def glb_bomb():
            gltf = {"asset": {"version": "2.0"}, "buffers": [{"byteLength": 4}],
                    "accessors": [{"componentType": 5126, "count": 999999, "type": "VEC3"} for _ in range(50)],
                    "meshes": [{"primitives": [{"attributes": {"POSITION": 0},
                                                "targets": [{"POSITION": k} for k in range(1, 50)]}]}]}
            return http.post("/v1/datasets", files={"file": ("b.glb", _glb(gltf))}).status_code

        def decode(n_frames):
            weights = io.BytesIO()
            np.save(weights, np.zeros((n_frames, 4), np.float32))
            r = http.post(f"/v1/jobs/{job['id']}/decode?format=glb", files={"weights": ("w.npy", weights.getvalue())})
            return r.status_code

        most = decode_cap // (2000 * 12)
        work = [unauthenticated_body, *[huge_header] * 4, glb_bomb, *[lambda i=i: big_upload(i) for i in range(6)],
                lambda: decode(most), lambda: decode(10 * most)]
        answers = [None] * len(work)

        def run(i):
            try:
                answers[i] = work[i]()
            except Exception as exc:  # noqa: BLE001 - reported by the assertion below
                answers[i] = repr(exc)

        threads = [threading.Thread(target=run, args=(i,)) for i in range(len(work))]
        for t in threads:
            t.start()
        for t in threads:
            t.join(timeout=300)
        peak = _peak_rss(server.proc.pid)
        assert answers[0] == b"HTTP/1.1 401", answers
        assert all(a == b"" or a.startswith(b"HTTP/1.1 4") for a in answers[1:5]), answers
        assert answers[5] == 413 and answers[6:12] == [201] * 6 and answers[12:] == [200, 413], answers
        bound = start + concurrency * 4 * upload + 64 * mib + 6 * decode_cap
        print(f"peak RSS {peak / mib:.0f} MiB (start-up {start / mib:.0f} MiB, bound {bound / mib:.0f} MiB)")
        assert peak < bound, (peak / mib, start / mib, bound / mib)
        _healthy(http)
    finally:
        server.stop()


def test_a_large_decode_is_streamed_in_bounded_memory(tmp_path):
    """`qshape serve` answering a 384 MiB npz decode: the frames are decoded chunk by chunk into a
    scratch file and streamed from it, so the server's peak resident memory grows by less than
    96 MiB (the whole answer held in memory, with its float64 form, would be over 1 GiB); the
    answer is the decode of every frame, and the scratch file is gone afterwards."""
    import subprocess

    import httpx
    import numpy as np

    from qcore.shape_space import ShapeSpace
    from service_helpers import REPO, Server, clean_env, qshape_command, wait_for_job

    mib, n = 1 << 20, 20000
    data_dir = tmp_path / "data"
    env = clean_env(QSHAPE_MAX_DECODE_BYTES=384 * mib)
    key = subprocess.run(qshape_command("keys", "create", "--tenant", "t", "--data-dir", str(data_dir)), env=env,
                         capture_output=True, text=True, check=True, cwd=REPO).stdout.strip()
    server = Server(data_dir, env=env).wait()
    try:
        http = httpx.Client(base_url=server.url, timeout=300, headers={"Authorization": f"Bearer {key}"})
        ds = http.post("/v1/datasets", files={"file": ("s.npz", npz_bytes(*small_sequence(0, frames=8, n=n)))}).json()["id"]
        job = http.post("/v1/jobs", json={"dataset_id": ds, "method": "pca", "n_components": 4}).json()
        assert wait_for_job(http.get, job["id"], timeout=60)["state"] == "succeeded"
        space = ShapeSpace.load(io.BytesIO(http.get(f"/v1/jobs/{job['id']}/artifacts/model.npz").content))
        frames = 384 * mib // (n * 12)
        weights = np.random.default_rng(0).normal(size=(frames, 4))
        buf = io.BytesIO()
        np.save(buf, weights)
        start = _peak_rss(server.proc.pid)
        answer = tmp_path / "frames.npz"
        with http.stream("POST", f"/v1/jobs/{job['id']}/decode", files={"weights": ("w.npy", buf.getvalue())}) as r:
            assert r.status_code == 200 and r.headers["x-qshape-frames"] == str(frames)
            with open(answer, "wb") as fh:
                for chunk in r.iter_bytes(1 << 20):
                    fh.write(chunk)
        grown = _peak_rss(server.proc.pid) - start
        print(f"decode of {answer.stat().st_size / mib:.0f} MiB: peak RSS grew {grown / mib:.0f} MiB")
        assert grown < 96 * mib, grown / mib
        with np.load(answer, mmap_mode="r") as z:
            vertices = z["vertices"]
            assert vertices.shape == (frames, n, 3) and vertices.dtype == np.float32
            for part in (slice(0, 3), slice(frames // 2, frames // 2 + 3), slice(frames - 3, frames)):
                np.testing.assert_array_equal(vertices[part], space.decode(weights[part]).astype(np.float32))
        assert not [p for p in (data_dir / "store" / "tmp").iterdir() if p.name.startswith("decode")]
        _healthy(http)
    finally:
        server.stop()


def test_tenant_quotas_on_datasets_bytes_and_upload_rate(tmp_path):
    """QSHAPE_TENANT_DATASETS and QSHAPE_TENANT_STORED_BYTES answer 413 naming the setting (nothing
    kept), QSHAPE_TENANT_UPLOADS_PER_MINUTE 429 with Retry-After; another tenant is not counted."""
    def files(seed):
        return {"file": ("s.npz", npz_bytes(*small_sequence(seed)))}

    one = len(npz_bytes(*small_sequence(0)))
    for settings, status, setting in (({"tenant_datasets": 2}, 413, "QSHAPE_TENANT_DATASETS"),
                                      ({"tenant_stored_bytes": 2 * one + one // 2}, 413, "QSHAPE_TENANT_STORED_BYTES"),
                                      ({"tenant_uploads_per_minute": 2}, 429, "QSHAPE_TENANT_UPLOADS_PER_MINUTE")):
        app = create_app(Settings(data_dir=tmp_path / setting, auth_cache_seconds=0.0, **settings))
        with local_client(app) as client:
            a, b = ({"Authorization": f"Bearer {create_key(app.state.services.db, n)[1]}"} for n in ("a", "b"))
            assert [client.post("/v1/datasets", files=files(i), headers=a).status_code for i in range(2)] == [201, 201]
            before = _counts(app)
            r = client.post("/v1/datasets", files=files(2), headers=a)
            assert r.status_code == status and setting in r.json()["detail"], (setting, r.text)
            assert r.json()["errors"][0]["field"] == "file"
            if status == 429:
                assert 1 <= int(r.headers["retry-after"]) <= 61
            assert _counts(app) == before and not list((app.state.services.store.root / "tmp").iterdir())
            assert client.post("/v1/datasets", files=files(3), headers=b).status_code == 201


def test_a_tenants_own_quota_replaces_the_setting_for_it_alone(tmp_path, capsys, monkeypatch):
    """`qshape tenants quota` gives one tenant its own limits: its refusals name that quota, other
    tenants keep the setting's, 'default' goes back to the setting and 0 means no limit."""
    from service.cli import main

    def files(seed):
        return {"file": ("s.npz", npz_bytes(*small_sequence(seed)))}

    def quota(*flags):
        assert main(["tenants", "quota", "--tenant", "a", *flags, "--data-dir", str(tmp_path), "--json"]) == 0
        return json.loads(capsys.readouterr().out)[0]

    monkeypatch.setenv("QSHAPE_TENANT_DATASETS", "3")  # the server's setting, which `qshape tenants` shows too
    app = create_app(Settings.from_env(data_dir=tmp_path, auth_cache_seconds=0.0))
    with local_client(app) as client:
        a, b = ({"Authorization": f"Bearer {create_key(app.state.services.db, n)[1]}"} for n in ("a", "b"))
        row = quota("--datasets", "1", "--active-jobs", "1")
        assert row["limits"]["datasets"] == 1 and row["own"] == ["active_jobs", "datasets"]
        ds = client.post("/v1/datasets", files=files(0), headers=a).json()["id"]
        r = client.post("/v1/datasets", files=files(1), headers=a)
        assert r.status_code == 413 and "this tenant's quota datasets=1" in r.json()["detail"], r.text
        assert [client.post("/v1/datasets", files=files(i), headers=b).status_code for i in range(3)] == [201] * 3
        r = client.post("/v1/datasets", files=files(3), headers=b)
        assert r.status_code == 413 and "QSHAPE_TENANT_DATASETS=3" in r.json()["detail"]
        slow = {"dataset_id": ds, "method": "splocs", "n_components": 3, "params": {"n_iter": 1000, "n_admm_iter": 100}}
        first = client.post("/v1/jobs", json=slow, headers=a).json()["id"]
        r = client.post("/v1/jobs", json=slow, headers=a)
        assert r.status_code == 429 and "this tenant's quota active_jobs=1" in r.json()["detail"], r.text
        client.post(f"/v1/jobs/{first}/cancel", headers=a)
        assert quota("--datasets", "default")["limits"]["datasets"] == 3
        assert [client.post("/v1/datasets", files=files(i), headers=a).status_code for i in (1, 2, 3)] == [201, 201, 413]
        row = quota("--datasets", "0", "--active-jobs", "default")
        assert row["own"] == ["datasets"] and row["usage"]["datasets"] == 3
        assert client.post("/v1/datasets", files=files(4), headers=a).status_code == 201  # 0: no limit
    assert main(["tenants", "quota", "--tenant", "nobody", "--datasets", "1", "--data-dir", str(tmp_path)]) == 2
    assert "no tenant 'nobody'" in capsys.readouterr().err


def test_a_tenants_own_running_quota_holds_its_jobs_back(tmp_path):
    from service import lifecycle, quotas
    from service.db import Database, Tenant, new_id

    db = Database(f"sqlite:///{tmp_path / 'q.db'}")
    db.upgrade()
    with db.session() as s:
        s.add_all([Tenant(id=name, name=name) for name in "ab"])
        s.flush()
        for tenant in "aab":
            s.add(Job(id=new_id("job"), tenant_id=tenant, dataset_id="ds", method="pca", spec={}, state="queued", attempt=0))
        s.commit()
    quotas.set_limits(db, "a", running_jobs=1)

    def start_due(max_running=0):
        due = lifecycle.next_queued(db, max_running)
        if due is None:
            return None
        return lifecycle.claim(db, due[0], "w", lease_seconds=60, max_attempts=3, max_running=max_running)[0].tenant_id

    assert start_due() == "a" and start_due() == "b"
    assert start_due() is None  # a runs its one; b's setting (0) is no limit but b has nothing queued
    quotas.set_limits(db, "a", running_jobs=2)
    assert start_due(max_running=1) == "a"  # its own quota, not the setting, holds for a


def test_what_expired_is_swept_with_its_files_but_not_while_a_job_reads_it(tmp_path):
    """expires_in on a dataset and a job: the sweep deletes the finished job with its artifacts and
    the dataset with its file, not before they expire, and not a dataset an active job still reads."""
    from datetime import timedelta

    from service import retention
    from service.db import Expiry, utcnow
    from service_helpers import wait_for_job

    app = create_app(Settings(data_dir=tmp_path))
    svc = app.state.services
    with local_client(app) as client:
        ds = client.post("/v1/datasets?expires_in=3600", files={"file": ("s.npz", npz_bytes(*small_sequence(31)))}).json()
        assert ds["expires_at"] is not None
        job = client.post("/v1/jobs", json={"dataset_id": ds["id"], "method": "pca", "n_components": 2,
                                            "expires_in": 60}).json()
        assert job["expires_at"] is not None
        done = wait_for_job(client.get, job["id"])
        assert retention.sweep(svc.db, svc.store) == []  # nothing is due yet
        files = svc.store.root / "jobs" / job["id"]
        assert files.exists()
        queued = Job(id="job_" + "e" * 24, tenant_id=svc.local_tenant_id(), dataset_id=ds["id"], method="pca",
                     spec=done["spec"], state="running", attempt=1)  # a job still reading the dataset
        with svc.db.session() as s:
            s.add(queued)
            for row in s.query(Expiry).all():
                row.expires_at = utcnow() - timedelta(seconds=1)
            s.commit()
        assert retention.sweep(svc.db, svc.store) == [("job", job["id"])]
        assert client.get(f"/v1/jobs/{job['id']}").status_code == 404 and not files.exists()
        assert client.get(f"/v1/datasets/{ds['id']}").status_code == 200  # the running job still reads it
        with svc.db.session() as s:
            s.get(Job, queued.id).state = "failed"
            s.commit()
        assert retention.sweep(svc.db, svc.store) == [("dataset", ds["id"])]
        assert client.get(f"/v1/datasets/{ds['id']}").status_code == 404
        assert not (svc.store.root / "datasets" / ds["id"]).exists()
        assert client.post("/v1/datasets?expires_in=10", files={"file": ("s.npz", b"x")}).status_code == 422
