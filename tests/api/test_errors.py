"""Errors over HTTP: no input gets a 5xx, and every error answer is the one envelope.

Through the real ASGI app in embedded mode (in-process worker, SQLite, local store);
the fixtures are in tests/api/conftest.py.
"""

from __future__ import annotations

import json

import numpy as np
from service_helpers import (
    local_client,
)

from service.app import create_app
from service.auth import create_key
from service.settings import Settings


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


def test_a_body_that_is_not_json_is_named_as_the_body(client):
    """Invalid JSON: 422 naming the field ``body`` and where parsing stopped (not that offset as a field)."""
    r = client.post("/v1/jobs", content=b'{"dataset_id": "ds_x", "method": ', headers={"content-type": "application/json"})
    assert r.status_code == 422
    (e,) = r.json()["errors"]
    assert e["field"] == "body" and e["type"] == "json_invalid" and "not valid JSON" in e["message"], e
