"""Job callbacks (:mod:`service.callbacks`): a local receiver gets each ended job's JSON, signed
with the tenant's secret, retried with backoff until it answers 2xx, every attempt on the job;
non-public hosts are refused unless the operator allows them, and redirects are not followed."""

from __future__ import annotations

import contextlib
import hmac
import http.server
import json
import threading
import time

import pytest

from service import callbacks
from service.app import create_app
from service.auth import create_key
from service.settings import Settings
from service_helpers import local_client, npz_bytes, small_sequence, wait_for_job


class Receiver:
    """An HTTP server on 127.0.0.1 answering POSTs with the statuses given, in turn (then 200)."""

    def __init__(self, statuses=()):
        self.statuses, self.received = list(statuses), []
        receiver = self

        class Handler(http.server.BaseHTTPRequestHandler):
            def do_POST(self):
                body = self.rfile.read(int(self.headers["Content-Length"]))
                receiver.received.append((dict(self.headers), body, time.monotonic()))
                status = receiver.statuses.pop(0) if receiver.statuses else 200
                self.send_response(status)
                if 300 <= status < 400:
                    self.send_header("Location", "http://example.invalid/elsewhere")
                self.send_header("Content-Length", "0")
                self.end_headers()

            def log_message(self, *args):
                pass

        self.server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.url = f"http://127.0.0.1:{self.server.server_address[1]}/hook"
        threading.Thread(target=self.server.serve_forever, daemon=True).start()

    def close(self):
        self.server.shutdown()


@contextlib.contextmanager
def _service(tmp_path, **settings):
    """An embedded service that may call back to 127.0.0.1, a key of tenant acme and one dataset."""
    app = create_app(Settings(data_dir=tmp_path, auth_cache_seconds=0.0, callback_allow_hosts=("127.0.0.1",),
                              lease_seconds=1.0, progress_interval=0.0, **settings))
    with local_client(app) as client:
        _, key = create_key(app.state.services.db, "acme")
        headers = {"Authorization": f"Bearer {key}"}
        ds = client.post("/v1/datasets", files={"file": ("s.npz", npz_bytes(*small_sequence(21)))}, headers=headers).json()
        yield client, headers, ds


@pytest.fixture
def service(tmp_path):
    with _service(tmp_path) as s:
        yield s


def _get(client, headers):
    return lambda url: client.get(url, headers=headers)


def _delivered(client, headers, job_id, timeout=40.0):
    return wait_for_job(_get(client, headers), job_id, timeout=timeout, interval=0.1,
                        where=lambda j: j["callback"] and j["callback"]["state"] != "pending")


def test_an_ended_job_is_posted_signed_and_retried_until_2xx(service):
    client, headers, ds = service
    secret = client.post("/v1/callbacks/secret", headers=headers)
    assert secret.status_code == 201
    secret = secret.json()["secret"]
    receiver = Receiver(statuses=[500, 503])
    try:
        job = client.post("/v1/jobs", json={"dataset_id": ds["id"], "method": "pca", "n_components": 2,
                                            "callback_url": receiver.url}, headers=headers)
        assert job.status_code == 202 and job.json()["callback"]["state"] == "pending"
        done = _delivered(client, headers, job.json()["id"])
    finally:
        receiver.close()
    assert done["state"] == "succeeded" and done["callback"]["state"] == "delivered"
    assert [a["status"] for a in done["callback"]["attempts"]] == [500, 503, 200]
    assert len(receiver.received) == 3
    gaps = [b[2] - a[2] for a, b in zip(receiver.received, receiver.received[1:])]
    assert gaps[0] > 1.5 and gaps[1] > gaps[0]  # backoff 2 s, then 4 s
    head, body, _ = receiver.received[-1]
    sent = {k.lower(): v for k, v in head.items()}
    expected = callbacks.sign(secret, int(sent["x-qshape-timestamp"]), body)
    assert hmac.compare_digest(sent["x-qshape-signature"], expected)
    assert abs(int(sent["x-qshape-timestamp"]) - time.time()) < 120
    posted = json.loads(body)
    assert posted["id"] == done["id"] and posted["state"] == "succeeded"


def test_a_redirect_is_not_followed_and_attempts_run_out(tmp_path):
    receiver = Receiver(statuses=[302] * 10)
    try:
        with _service(tmp_path, callback_attempts=2) as (client, headers, ds):
            client.post("/v1/callbacks/secret", headers=headers)
            job = client.post("/v1/jobs", json={"dataset_id": ds["id"], "method": "pca", "n_components": 2,
                                                "callback_url": receiver.url}, headers=headers).json()
            done = _delivered(client, headers, job["id"])
    finally:
        receiver.close()
    assert done["callback"]["state"] == "failed"
    assert [(a["status"], a["error"]) for a in done["callback"]["attempts"]] == [(302, "redirects are not followed")] * 2


@pytest.mark.parametrize("url, problem", [
    ("ftp://example.com/x", "http:// or https://"), ("http://10.0.0.5/hook", "non-public"),
    ("http://localhost:9/hook", "non-public"), ("http://[::1]:9/hook", "non-public"),
    ("http://user:pw@example.com/hook", "credentials"), ("http://169.254.169.254/latest", "non-public"),
])
def test_callback_urls_that_may_not_be_called_are_422(service, url, problem):
    client, headers, ds = service
    client.post("/v1/callbacks/secret", headers=headers)
    r = client.post("/v1/jobs", json={"dataset_id": ds["id"], "method": "pca", "n_components": 2, "callback_url": url},
                    headers=headers)
    assert r.status_code == 422 and r.json()["errors"][0]["field"] == "callback_url" and problem in r.text, r.text


def test_a_callback_needs_the_tenants_secret(service):
    client, headers, ds = service
    r = client.post("/v1/jobs", json={"dataset_id": ds["id"], "method": "pca", "n_components": 2,
                                      "callback_url": "http://127.0.0.1:9/hook"}, headers=headers)
    assert r.status_code == 422 and "/v1/callbacks/secret" in r.text
