"""Hostile requests answered at the boundary: each gets the exact class of answer it deserves, the
server stays responsive, and nothing is stored.

Covers the request guard (:mod:`service.guard`: host, origin, authentication before the body, the
body cap) and the bounds of ids, pages and upload formats.
"""

from __future__ import annotations

import json
import time

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import func, select

from service.app import create_app
from service.auth import create_key
from service.db import Dataset, Job
from service.settings import Settings
from service_helpers import npz_bytes, small_sequence

BASE = "http://127.0.0.1"


@pytest.fixture(scope="module")
def keyless(tmp_path_factory):
    app = create_app(Settings(data_dir=tmp_path_factory.mktemp("keyless"), max_json_bytes=64 * 1024))
    with TestClient(app, base_url=BASE) as client:
        yield app, client


@pytest.fixture(scope="module")
def keyed(tmp_path_factory):
    app = create_app(Settings(data_dir=tmp_path_factory.mktemp("keyed"), auth_cache_seconds=0.0))
    with TestClient(app, base_url=BASE) as client:  # the lifespan creates the tables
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
    with TestClient(app, base_url=BASE) as client:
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
    r = client.post("/v1/datasets", files={"file": (filename, npz_bytes(*small_sequence(0)))})
    assert r.status_code == 201, r.text
    assert r.json()["format"] == "npz"
    assert client.delete(f"/v1/datasets/{r.json()['id']}").status_code == 204
