"""Requests generated from the committed OpenAPI document (schemathesis): no answer is a 5xx.

Every operation of ``api-schema/openapi.json`` gets a bounded number of generated requests
(valid and invalid bodies, parameters and headers) against a keyless embedded server holding one
dataset and one finished job, so that ids in paths sometimes name real resources.
"""

from __future__ import annotations

import collections
import os

import pytest

try:
    import schemathesis
    from hypothesis import HealthCheck, settings
except ImportError:  # a test extra: required under CI=true
    if os.environ.get("CI", "").lower() == "true":
        raise
    pytest.skip("schemathesis is not installed (pip install -e '.[test]')", allow_module_level=True)

from conftest import REPO  # noqa: E402
from service.app import create_app  # noqa: E402
from service.settings import Settings  # noqa: E402
from service_helpers import local_client, npz_bytes, small_sequence, wait_for_job  # noqa: E402

SCHEMA = schemathesis.openapi.from_path(str(REPO / "api-schema" / "openapi.json"))
EXAMPLES = 25
STATUSES: collections.Counter = collections.Counter()  # answers seen, for the report at the end of the module


@pytest.fixture(scope="module")
def served(tmp_path_factory):
    app = create_app(Settings(data_dir=tmp_path_factory.mktemp("fuzz"), max_active_jobs=1000,
                              auth_failures_per_minute=10**6))
    with local_client(app) as client:
        ds = client.post("/v1/datasets", files={"file": ("s.npz", npz_bytes(*small_sequence(0)))}).json()
        job = client.post("/v1/jobs", json={"dataset_id": ds["id"], "method": "pca", "n_components": 2}).json()
        wait_for_job(client.get, job["id"])
        yield client


def _items(files):
    return files.items() if isinstance(files, dict) else list(files)


def _part(value):
    """A multipart part as bytes (a file tuple keeps its name)."""
    if isinstance(value, tuple):
        return (value[0], _part(value[1])) if len(value) >= 2 else _part(value[0])
    if isinstance(value, (bytes, bytearray)):
        return bytes(value)
    return str(value).encode()


@SCHEMA.parametrize()
@settings(max_examples=EXAMPLES, deadline=None, suppress_health_check=list(HealthCheck), derandomize=True)
def test_no_generated_request_is_a_server_error(case, served):
    kwargs = case.as_transport_kwargs(base_url="http://127.0.0.1")
    kwargs = {k: v for k, v in kwargs.items() if k in ("method", "url", "headers", "params", "json", "content", "data",
                                                      "files")}
    # the server is keyless: a generated key would stop every request at the door (401)
    kwargs["headers"] = {k: v for k, v in (kwargs.get("headers") or {}).items() if k.lower() != "authorization"}
    if kwargs.get("files") is not None:  # generated parts may be numbers or None: send what a client would, their text
        kwargs["files"] = [(name, _part(value)) for name, value in _items(kwargs["files"])]
    r = served.request(**kwargs)
    STATUSES[r.status_code] += 1
    assert r.status_code < 500, (case.method, case.formatted_path, r.status_code, r.text[:500])


def test_the_generated_requests_reached_the_routes():
    """Not every generated request is stopped at the door: some are answered by the routes."""
    if not STATUSES:
        pytest.skip("the generated requests did not run (run the whole module)")
    print("generated requests by answer:", dict(sorted(STATUSES.items())))
    reached = sum(n for code, n in STATUSES.items() if code not in (400, 401, 403))
    assert sum(STATUSES.values()) >= 200 and reached >= 0.5 * sum(STATUSES.values())
    assert any(200 <= code < 300 for code in STATUSES)
    assert not any(code >= 500 for code in STATUSES)
