"""Embedded mode, started as a user would: `qshape serve --data-dir TMP --port P`, then plain HTTP.

No QSHAPE_* variable is set (a fresh machine): records in SQLite, artifacts in a folder, and the
worker inside the server.  Jobs give the artifacts `qshape decompose` gives; queued and running
jobs survive a server killed with SIGKILL and a graceful stop; the server refuses to listen
beyond loopback without API keys and requires them once they exist.
"""

from __future__ import annotations

import io
import json
import signal
import subprocess

import numpy as np
import pytest

from service_helpers import (
    REPO, Server, clean_env, free_port, heavy_sequence, mid_job, npz_bytes, qshape_command, small_sequence, wait_for_job, without_timings,
)


@pytest.fixture
def servers():
    started = []

    def start(*args, **kw):
        s = Server(*args, **kw)
        started.append(s)
        return s

    yield start
    for s in started:
        s.stop(signal.SIGKILL)


def test_one_command_gives_a_working_service(tmp_path, servers):
    data_dir = tmp_path / "data"
    server = servers(data_dir).wait()
    assert "no API keys configured" in server.text() and "loopback only" in server.text()
    ready = server.get("/readyz").json()
    assert ready["mode"] == "embedded" and ready["status"] == "ready" and ready["checks"]["worker"] == "ok"

    seq = small_sequence(7)
    data = npz_bytes(*seq)
    r = server.http.post("/v1/datasets", files={"file": ("seq.npz", data)})
    assert r.status_code == 201, r.text
    body = {"dataset_id": r.json()["id"], "method": "qpca", "n_components": 4, "folds": 4, "mass": "first"}
    r = server.http.post("/v1/jobs", json=body)
    assert r.status_code == 202 and r.headers["location"].startswith("/v1/jobs/")
    job = wait_for_job(server.get, r.json()["id"], timeout=60)
    assert job["state"] == "succeeded", job
    result = server.get(f"/v1/jobs/{job['id']}/artifacts/result.json").json()
    weights = server.get(f"/v1/jobs/{job['id']}/artifacts/weights.npy").content

    src = tmp_path / "seq.npz"
    src.write_bytes(data)
    out = tmp_path / "local"
    subprocess.run(qshape_command("decompose", str(src), "--method", "qpca", "-k", "4", "--folds", "4", "--mass", "first",
                                  "--out", str(out), "--quiet"), env=clean_env(), check=True, cwd=REPO)
    assert without_timings(result) == without_timings(json.loads((out / "result.json").read_text()))
    assert weights == (out / "weights.npy").read_bytes()

    assert {p.name for p in data_dir.iterdir()} >= {"qshape.db", "broker.sqlite", "store"}
    lines = [json.loads(line) for line in server.text().splitlines() if line.startswith("{")]
    assert any(rec.get("message") == "job_finished" and rec.get("job_id") == job["id"] for rec in lines)  # JSON logs with the job id
    assert "qshape_jobs{state=\"succeeded\"} 1.0" in server.get("/metrics").text


def test_jobs_survive_a_killed_server_and_a_graceful_stop(tmp_path, servers):
    data_dir = tmp_path / "data"
    env = clean_env(QSHAPE_LEASE_SECONDS=2)
    server = servers(data_dir, env=env).wait()
    v, f = heavy_sequence(4000, 40)
    heavy = server.http.post("/v1/datasets", files={"file": ("heavy.npz", npz_bytes(v, f))}).json()
    small = server.http.post("/v1/datasets", files={"file": ("small.npz", npz_bytes(*small_sequence(8)))}).json()
    a = server.http.post("/v1/jobs", json={"dataset_id": heavy["id"], "method": "qpca", "n_components": 8, "folds": 12}).json()
    b = server.http.post("/v1/jobs", json={"dataset_id": small["id"], "method": "pca", "n_components": 3}).json()
    wait_for_job(server.get, a["id"], where=mid_job, timeout=60, interval=0.02)
    assert server.get(f"/v1/jobs/{b['id']}").json()["state"] == "queued"
    server.stop(signal.SIGKILL)  # a running and a queued job, and no chance to clean up

    server = servers(data_dir, env=env).wait()
    done_a = wait_for_job(server.get, a["id"], timeout=90, interval=0.1)
    done_b = wait_for_job(server.get, b["id"], timeout=90, interval=0.1)
    assert (done_a["state"], done_a["attempts"]) == ("succeeded", 2)
    assert (done_b["state"], done_b["attempts"]) == ("succeeded", 1)

    # a graceful stop hands the running job back to the queue at its next progress report
    c = server.http.post("/v1/jobs", json={"dataset_id": heavy["id"], "method": "qpca", "n_components": 8, "folds": 12}).json()
    wait_for_job(server.get, c["id"], where=mid_job, timeout=60, interval=0.02)
    assert server.stop(signal.SIGTERM) < 25
    assert '"job_requeued"' in server.text()
    server = servers(data_dir, env=env).wait()
    done_c = wait_for_job(server.get, c["id"], timeout=90, interval=0.1)
    assert (done_c["state"], done_c["attempts"]) == ("succeeded", 2)
    weights = server.get(f"/v1/jobs/{c['id']}/artifacts/weights.npy").content
    assert np.load(io.BytesIO(weights)).shape[0] == 40


def test_api_keys_and_public_binding(tmp_path, servers):
    data_dir = tmp_path / "data"
    port = free_port()
    refused = subprocess.run(qshape_command("serve", "--data-dir", str(data_dir), "--host", "0.0.0.0", "--port", str(port)),
                             env=clean_env(), capture_output=True, text=True, timeout=60, cwd=REPO)
    assert refused.returncode == 2 and "refusing to listen on 0.0.0.0" in refused.stderr and "qshape keys create" in refused.stderr

    made = subprocess.run(qshape_command("keys", "create", "--tenant", "me", "--data-dir", str(data_dir)), env=clean_env(),
                          capture_output=True, text=True, check=True, cwd=REPO)
    key = made.stdout.strip()
    server = servers(data_dir).wait()
    assert "no API keys configured" not in server.text()
    assert server.get("/v1/jobs").status_code == 401
    assert server.get("/v1/jobs", headers={"Authorization": f"Bearer {key}"}).json() == {"items": [], "next_offset": None}
